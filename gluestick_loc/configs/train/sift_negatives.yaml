# Second training stage of the shipped model: the first stage's weights (init_from) fine-tuned on
# synthetic RGB-D pairs (tiny overlaps included), homography pairs from the training photos and
# procedural images (a quarter of them heavily occluded), and negative pairs (different scenes /
# photos, every feature labelled UNMATCHED) so that the dustbins learn to reject. The pool sizes
# are what a shared 2-core CPU extracted in the time available; a longer run wants far more.
#   python -m pipelines.train --config configs/train/sift_negatives.yaml [key=value ...]
# The 2-block model of the model card (its first two blocks taken from the shipped model):
#   ... output_dir=outputs/train/sift_negatives_2blocks init_from_prefix=true 'model.GNN_layers=[self,cross,self,cross]'
# See docs/model_card.md for the data split and the results.
seed: 0
device: auto
threads: 1
workers: 2
output_dir: outputs/train/sift_negatives
cache_dir: outputs/train/cache
max_nodes: 512
export_half: true
autocast: auto                 # the network under torch.autocast(cpu, bfloat16) where the CPU runs bf16 natively; loss and dual-softmax in fp32
extractor:
  max_num_keypoints: 512
  max_n_lines: 128
model:
  input_dim: 128
  input_projection: true
  descriptor_dim: 128
  keypoint_encoder: [32, 64, 128]
  GNN_layers: [self, cross, self, cross, self, cross, self, cross]
  filter_threshold: 0.4        # validation at the shipped thresholds
  line_filter_threshold: 0.05
init: random                   # then overwritten by init_from
init_from: gluestick_loc/assets/gluestick_sift_small.pt
data:
  depth:
    kind: depth
    weight: 0.5
    data_dir: outputs/train/data
    generate: true
    # room seed 0 (matching evaluation, localization) and room seed 5 (validation) are held out
    scenes: [{name: room, seed: 1}, {name: room, seed: 2}, {name: room, seed: 3}, {name: room, seed: 4},
             {name: room, seed: 6}, {name: room, seed: 7}, {name: room, seed: 8}, {name: room, seed: 9},
             {name: room, seed: 10}, {name: room, seed: 11}, {name: room, seed: 12}, {name: room, seed: 13},
             {name: room, seed: 14}, {name: room, seed: 15}, {name: room, seed: 16}, {name: room, seed: 17},
             {name: room, seed: 18}, {name: room, seed: 19}, {name: room, seed: 20}, {name: room, seed: 21},
             {name: room, seed: 22}, {name: room, seed: 23}, {name: room, seed: 24}, {name: room, seed: 25},
             {name: room, seed: 26}, {name: room, seed: 27}, {name: room, seed: 28}, {name: room, seed: 29},
             {name: room, seed: 30}, {name: room, seed: 31}, {name: room, seed: 32}, {name: room, seed: 33},
             {name: room, seed: 34}, {name: room, seed: 35}, {name: stairs, seed: 1},
             {name: stairs, seed: 2}, {name: stairs, seed: 3}, {name: stairs, seed: 4},
             {name: stairs, seed: 6}, {name: stairs, seed: 7}, {name: stairs, seed: 8},
             {name: stairs, seed: 9}, {name: stairs, seed: 10}, {name: stairs, seed: 11},
             {name: stairs, seed: 12}, {name: stairs, seed: 13}, {name: stairs, seed: 14},
             {name: stairs, seed: 15}, {name: stairs, seed: 16}, {name: stairs, seed: 17},
             {name: stairs, seed: 18}, {name: stairs, seed: 19}, {name: stairs, seed: 20},
             {name: stairs, seed: 21}, {name: stairs, seed: 22}, {name: stairs, seed: 23},
             {name: stairs, seed: 24}, {name: stairs, seed: 25}]
    num_frames: 24
    scale: 0.75
    pairs_per_scene: 12
    min_overlap: 0.02          # tiny overlaps too: most features there are UNMATCHED
    max_overlap: 0.9
  homography:
    kind: homography
    weight: 0.35
    images: gluestick_loc/assets/train_images
    select: [2, 7]             # the five Sacre-Coeur training photos (the facade pair validates)
    max_size: 640
    procedural_fraction: 0.4
    occlusion: 0.25            # a quarter of the pairs: 30-65 % of image 1 hidden by an occluder
    num_pairs: 600
    crop_size: [384, 288]
    difficulty: [0.0, 1.0]
  negatives:
    kind: negative             # image 0 of one pair, image 1 of a pair of another place; all UNMATCHED
    weight: 0.15
    sources: [depth, homography]
    num_pairs: 3000
val:
  every: 250
  pools:
    homography_val:
      kind: homography
      images: gluestick_loc/assets/train_images
      select: [0, 2]           # the facade pair (another place than every training photo)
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
    photos_for_negatives:      # not scored: crops of the training photos, so that negative_val
      kind: homography         # also pairs photos of two different places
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
      sources: [homography_val, depth_val, photos_for_negatives]
      num_pairs: 30
      seed: 1001
train:
  steps: 4800
  lr: 5.0e-5
  lr_schedule: cosine
  lr_min_factor: 0.2
  warmup_steps: 100
  clip_grad: 1.0
  curriculum: null
  loss_balancing: null
  swap_prob: 0.5
  log_every: 25
  checkpoint_every: 250
  max_minutes: 70              # the time the 2-core CPU had for it; resumable (train.max_minutes=null runs to the end)
