# Validation pools for choosing the two-view pair support (python -m gluestick_loc.evaluation.support_sweep).
# Nothing is trained with it. Features as the shipped sift_gluestick config extracts them (2048
# keypoints, 300 lines, one keypoint per SIFT location) at the localization frames' size. None of the
# matching evaluation's held-out photos (the last five Sacre-Coeur photos), and no synthetic seed
# that a reported table uses (0-2), is in these pools: the facade pair and the training photos
# under homographies, the room and stairs of the validation seed 5, default and hard.
seed: 0
reserved_images: allow          # made before the corpus: it trains and validates on the project's photos,
                                # which are reserved for evaluation now (a warning; new configs refuse them)
device: auto
threads: 1
workers: 2
output_dir: outputs/support_sweep/train
cache_dir: outputs/train/cache
max_nodes: 2648
extractor:
  max_num_keypoints: 2048
  max_n_lines: 300
  one_per_location: true
model:
  input_dim: 128
  input_projection: true
  descriptor_dim: 128
  keypoint_encoder: [32, 64, 128]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
data:                        # unused by the sweep (the schema wants one training pool)
  homography:
    kind: homography
    images: gluestick_loc/assets/train_images
    select: [2, 7]
    num_pairs: 1
val:
  pools:
    homography_val:
      kind: homography
      images: gluestick_loc/assets/train_images
      select: [0, 2]           # the facade pair
      procedural_fraction: 0.0
      num_pairs: 20
      crop_size: [384, 288]
      difficulty: [0.3, 0.8]
      seed: 1000
    homography_val_hard:     # the same photos under the strongest warps and photometric changes
      kind: homography
      images: gluestick_loc/assets/train_images
      select: [0, 7]
      procedural_fraction: 0.0
      num_pairs: 20
      crop_size: [384, 288]
      difficulty: [0.8, 1.0]
      seed: 1003
    depth_val:
      kind: depth
      data_dir: outputs/train/data
      scenes: [{name: room, seed: 5}, {name: stairs, seed: 5}]
      num_frames: 24
      scale: 1.0
      pairs_per_scene: 12
      min_overlap: 0.1
      max_overlap: 0.9
    depth_val_hard:
      kind: depth
      data_dir: outputs/train/data
      scenes: [{name: room, seed: 5, preset: hard}, {name: stairs, seed: 5, preset: hard}]
      num_frames: 24
      scale: 1.0
      pairs_per_scene: 12
      min_overlap: 0.1
      max_overlap: 0.9
    photos_for_negatives:    # not scored: crops of the training photos, another place than the facade
      kind: homography
      score: false
      images: gluestick_loc/assets/train_images
      select: [2, 7]
      procedural_fraction: 0.0
      num_pairs: 10
      crop_size: [384, 288]
      difficulty: [0.3, 0.8]
      seed: 1002
    negative_val:
      kind: negative
      sources: [homography_val, depth_val, depth_val_hard, photos_for_negatives]
      num_pairs: 40
      seed: 1001
