# Weight-free front-end + the small GlueStick trained by this project (no download needed).
# RootSIFT keypoints + LSD wireframe (junction descriptors from SIFT too), matched by a
# 64-d, 4-block GlueStick trained with `python -m pipelines.train` (configs/train/), shipped in
# gluestick_loc/assets/. See docs/model_card.md for data, training and scores.
# The weights path is relative to the repository root (run from there, or override
# matcher.weights=/path/to/gluestick_sift_small.pt).
extractor:
  name: sift_wireframe
  resize_max: null
  max_num_keypoints: 512        # the caps the model was trained with (more nodes lower its scores)
  max_n_lines: 128
matcher:
  name: gluestick
  weights: gluestick_loc/assets/gluestick_sift_small.pt
  input_dim: 128
  descriptor_dim: 64
  keypoint_encoder: [32, 64]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  filter_threshold: 0.2
