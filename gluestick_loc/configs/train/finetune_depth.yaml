# Fine-tuning on RGB-D pairs (synthetic scenes, GT from depth + pose), paper Sec. 4: Adam 1e-5.
#   python -m pipelines.train --config configs/train/finetune_depth.yaml [key=value ...]
# Starts from the homography model; model settings must match it.
seed: 0
reserved_images: allow          # made before the corpus: it trains and validates on the project's photos,
                                # which are reserved for evaluation now (a warning; new configs refuse them)
device: auto
threads: 1
workers: 2
output_dir: outputs/train/finetune_depth
cache_dir: outputs/train/cache
max_nodes: 512
extractor:
  max_num_keypoints: 512
  max_n_lines: 128
model:
  input_dim: 128
  descriptor_dim: 64
  keypoint_encoder: [32, 64]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  filter_threshold: 0.2
init_from: outputs/train/homography/model.pt
data:
  depth:
    kind: depth
    weight: 0.8
    data_dir: outputs/train/data
    generate: true                             # generate missing synthetic scenes into data_dir
    scenes: [{name: room, seed: 1}, {name: room, seed: 2}, {name: stairs, seed: 1}]
    num_frames: 36
    scale: 0.75
    pairs_per_scene: 60
    min_overlap: 0.1
    max_overlap: 0.9
  homography:                                  # keep some homography pairs (same cache as pre-training)
    kind: homography
    weight: 0.2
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
train:
  steps: 2000
  lr: 1.0e-5
  clip_grad: 1.0
  curriculum: null
  loss_balancing: null
  swap_prob: 0.5
  log_every: 25
  checkpoint_every: 100
  max_minutes: null
