# The default configuration: weight-free front-end + the GlueStick trained by this project (no download).
# RootSIFT keypoints + LSD wireframe (junction descriptors from SIFT too), matched by a
# 128-d, 4-block GlueStick trained with `python -m pipelines.train --config configs/train/sift_small.yaml`,
# shipped in gluestick_loc/assets/. See docs/model_card.md for data, training and scores.
# The weights path is relative to the repository root (also found from any working directory;
# override with matcher.weights=/path/to/model.pt).
extractor:
  name: sift_wireframe
  resize_max: null
  max_num_keypoints: 2048       # the caps of `weightfree` (training used 512 / 128; see the model card)
  max_n_lines: 300
  one_per_location: true        # one keypoint per SIFT location: its orientation twins (16-28 % of the
                                # nodes on photos) are second nodes at the same pixel (docs/model_card.md)
matcher:
  name: gluestick
  weights: gluestick_loc/assets/gluestick_sift_small.pt
  input_dim: 128
  input_projection: true
  descriptor_dim: 128
  keypoint_encoder: [32, 64, 128]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  # Thresholds chosen on the validation pools only (`pipelines.train --sweep`, docs/model_card.md):
  # the lowest point threshold at which the validation pairs of different places get at most one
  # point and one line match per pair (0.2, the paper's eta, let 14 points and 22 lines through)
  filter_threshold: 0.4         # points
  line_filter_threshold: 0.05   # lines
  support:                      # pair-level abstention (gluestick_loc/abstention.py): a pair whose
    min_support: 20             # point matches + line_weight x line matches scoring >= line_threshold
    line_weight: 0.5            # (after verification: the consistent ones) fall short gets no match;
    line_threshold: 0.1         # chosen by evaluation.support_sweep on validation pools (docs/abstention.md)
  # Two-view geometric verification (gluestick_loc/verification.py), as COLMAP's two-view geometry:
  # a fundamental matrix fitted to the point matches, or a homography where one explains 80 % of
  # its inliers (planar scene, pure rotation), removes the point and line matches that disagree,
  # and the pair abstains below 15 verified point matches or 25 % of them. Guided line matching:
  # the lines (and points) of a verified pair are matched again among the candidates that geometry accepts
  # (threshold chosen on validation data only, docs/model_card.md "Guided line matching")
  # A pair whose points fail (blurred, dark, texture-poor frames) is verified again with one
  # homography fitted to its point and line matches together (joint_homography).
  verification: {model: fundamental, planar_ratio: 0.8, guided_lines: true, guided_line_threshold: 0.1,
                 guided_points: true, joint_homography: true}
# Localization's own matcher settings, over `matcher` above (the localization pipelines; no
# two-view verification there: the hybrid RANSAC against the 3D map verifies). Chosen by
# evaluation.localization_settings on validation scenes, default and hard (docs/abstention.md).
localization_matcher:
  filter_threshold: 0.3
  support: {min_support: 10, line_weight: 0.5, line_threshold: 0.3}
