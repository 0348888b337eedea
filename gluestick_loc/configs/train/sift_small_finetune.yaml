# An experiment, NOT the shipped model (docs/model_card.md, "A second stage that was tried"):
# fine-tuning configs/train/sift_small.yaml's best checkpoint on
# 30 more synthetic scenes at the evaluation's resolution (640 x 480), with point labels without the
# IGNORE ring (a keypoint more than 3 px from its reprojection is UNMATCHED, as in the matching
# evaluation), plus some pairs of the first stage's pools.
#   python -m pipelines.train --config configs/train/sift_small_finetune.yaml
seed: 0
device: auto
threads: 1
workers: 2
output_dir: outputs/train/sift_small_finetune
cache_dir: outputs/train/cache
max_nodes: 512
export_half: true
extractor:
  max_num_keypoints: 512
  max_n_lines: 128
model:
  input_dim: 128
  input_projection: true
  descriptor_dim: 128
  keypoint_encoder: [32, 64, 128]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  filter_threshold: 0.2
init_from: outputs/train/sift_small/model.pt
data:
  depth_strict:
    kind: depth
    weight: 0.7
    data_dir: outputs/train/data
    generate: true
    point_ignore_radius: null    # no IGNORE ring
    # room / stairs seeds 0 and 5 stay held out (evaluation, validation)
    scenes: [{name: room, seed: 14}, {name: room, seed: 15}, {name: room, seed: 16}, {name: room, seed: 17}, {name: room, seed: 18}, {name: room, seed: 19}, {name: room, seed: 20}, {name: room, seed: 21}, {name: room, seed: 22}, {name: room, seed: 23}, {name: room, seed: 24}, {name: room, seed: 25}, {name: room, seed: 26}, {name: room, seed: 27}, {name: room, seed: 28}, {name: stairs, seed: 8}, {name: stairs, seed: 9}, {name: stairs, seed: 10}, {name: stairs, seed: 11}, {name: stairs, seed: 12}, {name: stairs, seed: 13}, {name: stairs, seed: 14}, {name: stairs, seed: 15}, {name: stairs, seed: 16}, {name: stairs, seed: 17}, {name: stairs, seed: 18}, {name: stairs, seed: 19}, {name: stairs, seed: 20}, {name: stairs, seed: 21}, {name: stairs, seed: 22}]
    num_frames: 24
    scale: 1.0
    pairs_per_scene: 50
    min_overlap: 0.1
    max_overlap: 0.9
  depth:
    kind: depth
    weight: 0.15
    data_dir: outputs/train/data
    generate: true
    # room seed 0 (matching evaluation, localization demo) and room seed 5 (validation) are held out
    scenes: [{name: room, seed: 1}, {name: room, seed: 2}, {name: room, seed: 3}, {name: room, seed: 4},
             {name: room, seed: 6}, {name: room, seed: 7}, {name: room, seed: 8}, {name: room, seed: 9},
             {name: room, seed: 10}, {name: room, seed: 11}, {name: room, seed: 12}, {name: room, seed: 13},
             {name: stairs, seed: 1}, {name: stairs, seed: 2}, {name: stairs, seed: 3}, {name: stairs, seed: 4},
             {name: stairs, seed: 6}, {name: stairs, seed: 7}]
    num_frames: 36
    scale: 0.75
    pairs_per_scene: 80
    min_overlap: 0.1
    max_overlap: 0.9
  homography:
    kind: homography
    weight: 0.15
    images: gluestick_loc/assets/train_images
    max_size: 640
    procedural_fraction: 0.3
    num_pairs: 500
    crop_size: [384, 288]
    difficulty: [0.0, 1.0]
val:
  every: 250
  pools:
    homography_val:
      kind: homography
      images: tests/data/sacre_coeur
      select: [5, 10]
      procedural_fraction: 0.0
      num_pairs: 20
      crop_size: [384, 288]
      difficulty: [0.3, 0.8]
      seed: 1000
    depth_val:
      kind: depth
      data_dir: outputs/train/data
      scenes: [{name: room, seed: 5}]
      num_frames: 24
      scale: 0.75
      pairs_per_scene: 18
      min_overlap: 0.1
      max_overlap: 0.9
    depth_val_strict:                          # the same pairs, labelled without the IGNORE ring
      kind: depth
      data_dir: outputs/train/data
      scenes: [{name: room, seed: 5}]
      num_frames: 24
      scale: 0.75
      pairs_per_scene: 18
      min_overlap: 0.1
      max_overlap: 0.9
      point_ignore_radius: null
train:
  steps: 5000
  lr: 5.0e-5
  lr_schedule: cosine
  lr_min_factor: 0.1
  warmup_steps: 200
  clip_grad: 1.0
  curriculum: null
  loss_balancing: null
  swap_prob: 0.5
  log_every: 25
  checkpoint_every: 100
  max_minutes: null
