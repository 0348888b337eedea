# Homography pre-training of a small GlueStick for the weight-free front-end (RootSIFT + LSD wireframe).
#   python -m pipelines.train --config configs/train/homography.yaml [key=value ...]
# Paper Sec. 4: Adam 1e-4, homographies of increasing difficulty, capped keypoints / lines.
# Sized for a few CPU cores (about 0.3-0.5 s per step on 2 cores); see docs/model_card.md.
seed: 0
reserved_images: allow          # made before the corpus: it trains and validates on the project's photos,
                                # which are reserved for evaluation now (a warning; new configs refuse them)
device: auto                 # cuda when present, else cpu
threads: 1                   # torch CPU threads (1 is fastest on a shared CPU; null: torch default)
workers: 2                   # feature-extraction processes
output_dir: outputs/train/homography
cache_dir: outputs/train/cache
max_nodes: 512               # keypoints + junctions per image (junctions always kept)
extractor:                   # SIFTWireframe conf (gluestick_loc/models/sift.py)
  max_num_keypoints: 512
  max_n_lines: 128
model:                       # GlueStick conf: any width / depth
  input_dim: 128             # RootSIFT
  descriptor_dim: 64
  keypoint_encoder: [32, 64]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  filter_threshold: 0.2
init_from: null
data:
  homography:
    kind: homography
    images: gluestick_loc/assets/train_images   # 5 Sacre-Coeur photos + the facade pair, 640 px
    max_size: 640
    procedural_fraction: 0.3                   # share of procedurally generated source images
    num_pairs: 500
    crop_size: [384, 288]
    difficulty: [0.0, 1.0]                     # pair i of n has difficulty i / (n - 1)
val:
  every: 250
  pools:
    homography_val:                            # the 5 Sacre-Coeur photos NOT in train_images
      kind: homography
      images: tests/data/sacre_coeur
      select: [5, 10]
      procedural_fraction: 0.0
      num_pairs: 20
      crop_size: [384, 288]
      difficulty: [0.3, 0.8]
      seed: 1000
    depth_val:                                 # a synthetic room not used for training
      kind: depth
      data_dir: outputs/train/data
      scenes: [{name: room, seed: 5}]
      num_frames: 24
      scale: 0.75
      pairs_per_scene: 18
      min_overlap: 0.1
      max_overlap: 0.9
train:
  steps: 5000
  lr: 1.0e-4
  clip_grad: 1.0
  curriculum: [0.3, 0.5]     # start on the easiest 30 % of the pool, whole pool after half the steps
  loss_balancing: null       # null: mean over all NLL terms; a float b: b * matched + (1 - b) * dustbin
  swap_prob: 0.5
  log_every: 25
  checkpoint_every: 100
  max_minutes: null
