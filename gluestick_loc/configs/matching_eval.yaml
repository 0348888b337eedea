# Matching evaluations of `python -m pipelines.matching_eval` (gluestick_loc/evaluation/suite.py; its
# MatchingEvalConf declares the keys: a key it does not know is refused, here and in `--set`).
# Default sizes run in a few minutes on 2 CPU cores for the weight-free configuration;
# `--quick` merges the `quick:` block below over them (a smoke test, numbers not meaningful).
seed: 0

# Evaluation 1: line PR/AP on synthetic RGB-D pairs (ETH3D protocol of Sec. 4.2).
depth:
  scene: room          # synthetic scene (room | stairs)
  num_frames: 36       # frames generated (2/3 database sequences, 1/3 query sequences)
  scale: 1.0           # 1.0 = 640x480
  num_pairs: 24        # pairs kept, balanced over the overlap bins small/medium/large
  min_overlap: 0.1
  max_overlap: 0.9

# Evaluation 2: homographies on the landmark photos warped by fixed random homographies.
homography:
  images: tests/data/sacre_coeur   # folder of .jpg, relative to the repository root
  skip_images: 5                   # leave out the first photos (sorted by name): the first 5 are
                                   # training photos; the last 5 are the held-out split, used for no
                                   # training and no threshold (the first training stage chose its
                                   # checkpoint on them, docs/model_card.md)
  num_images: null                 # null = all photos (sorted by name)
  max_size: 512                    # photos downscaled to this longer side
  num_warps: 2                     # upright warps per photo
  rotated: true                    # also one rotated warp per photo (90/180/270 deg), rotations 1 and 4
  threshold: 3.0                   # RANSAC inlier threshold (px)

# Evaluation 3: pure rotations from perspective crops of one synthetic scene.
rotation:
  scene: room
  num_pairs: 20
  width: 640
  height: 480
  fov_deg: 80
  threshold_px: 2.0    # RANSAC inlier threshold, converted to an angle with the focal length

# Evaluation 4: unrelated pairs (different places; every match is wrong). The held-out photos are
# those of the homography block; the synthetic room and stairs are rendered with the global seed.
unrelated:
  other_photos: tests/data/gluestick_pair   # photos of another place (the facade pair)
  num_frames: 24       # frames rendered per synthetic scene
  scale: 1.0
  num_synthetic: 6     # frames per scene used (room/stairs pairs, photo/synthetic pairs)
  num_procedural: 4    # procedural/photo pairs
  num_no_overlap: 8    # same-room pairs with zero overlap (reported apart)

quick:
  depth: {num_frames: 9, scale: 0.5, num_pairs: 3, min_overlap: 0.05, max_overlap: 0.95}
  homography: {num_images: 2, max_size: 320}
  rotation: {num_pairs: 2, width: 320, height: 240}
  unrelated: {num_frames: 9, scale: 0.5, num_synthetic: 2, num_procedural: 1, num_no_overlap: 1}
