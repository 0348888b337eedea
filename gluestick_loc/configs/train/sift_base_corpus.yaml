# The corpus recipe (sift_small_corpus.yaml) at the second model size: 256-d node states (the paper's
# D), still 4 blocks, so that only the width differs. RootSIFT (128-d) enters the first 128 channels
# through the input projection (init: nn, gluestick_loc/training/init.py).
#   python -m gluestick_loc.training.corpus build --out outputs/corpus
#   python -m pipelines.train --config configs/train/sift_base_corpus.yaml
# Validation: 72 corpus images never trained on and the RGB-D room of seed 5 (docs/model_card.md).
seed: 0
device: auto
threads: 1
workers: 2
output_dir: outputs/train/sift_base_corpus
cache_dir: outputs/train/cache
max_nodes: 512
export_half: true              # model.pt in float16
extractor:
  max_num_keypoints: 512
  max_n_lines: 128
model:
  input_dim: 128               # RootSIFT
  input_projection: true       # [I; 0] scaled by init: nn (see gluestick_loc/training/init.py)
  descriptor_dim: 256
  keypoint_encoder: [32, 64, 128, 256]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  filter_threshold: 0.2
init: nn
init_from: null
data:
  depth:
    kind: depth
    weight: 0.6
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
    weight: 0.4
    images: outputs/corpus/images/ufoai-textures   # photographed walls, floors, facades, streets (GPL / PD)
    select: [0, 900]           # the last 72 validate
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
      images: outputs/corpus/images/ufoai-textures
      select: [900, 972]       # corpus images never trained on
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
  steps: 18000
  lr: 1.0e-4
  lr_schedule: cosine          # 1e-4 -> 1e-5 (the paper's pre-training and fine-tuning rates)
  lr_min_factor: 0.1
  warmup_steps: 1000           # without it the first Adam steps undo the nearest-neighbour start
  clip_grad: 1.0
  curriculum: null
  loss_balancing: null
  swap_prob: 0.5
  log_every: 25
  checkpoint_every: 100
  max_minutes: 60           # about 2.5x the 128-d model's time per step
