# The paper's configuration: SuperPoint + LSD wireframe, matched by GlueStick.
# Needs superpoint_v1.pth and checkpoint_GlueStick_MD.tar: an explicit path below, or in the
# directory $GLUESTICK_LOC_WEIGHTS, or in ~/.cache/gluestick_loc
# (`python -m gluestick_loc.weights download`).
extractor:
  name: superpoint_wireframe
  weights: null
  resize_max: null
matcher:
  name: gluestick
  weights: null
