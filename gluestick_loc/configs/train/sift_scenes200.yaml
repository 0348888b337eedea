# The second stage of sift_negatives.yaml with 3.5 times the RGB-D scenes: 203 synthetic scenes
# (room seeds 1-4 and 6-105, stairs seeds 1-4 and 6-100; room seeds 0 and 5 stay held out), the
# same homography and negative pools, 3000 steps. It tests whether more scenes of the same two
# generators move the first stage's optimum; docs/model_card.md has the outcome.
#   python -m pipelines.train --config configs/train/sift_scenes200.yaml
seed: 0
device: auto
threads: 1
workers: 2
output_dir: outputs/train/sift_scenes200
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
    scenes: [{name: room, seed: 1}, {name: room, seed: 2}, {name: room, seed: 3},
             {name: room, seed: 4}, {name: room, seed: 6}, {name: room, seed: 7},
             {name: room, seed: 8}, {name: room, seed: 9}, {name: room, seed: 10},
             {name: room, seed: 11}, {name: room, seed: 12}, {name: room, seed: 13},
             {name: room, seed: 14}, {name: room, seed: 15}, {name: room, seed: 16},
             {name: room, seed: 17}, {name: room, seed: 18}, {name: room, seed: 19},
             {name: room, seed: 20}, {name: room, seed: 21}, {name: room, seed: 22},
             {name: room, seed: 23}, {name: room, seed: 24}, {name: room, seed: 25},
             {name: room, seed: 26}, {name: room, seed: 27}, {name: room, seed: 28},
             {name: room, seed: 29}, {name: room, seed: 30}, {name: room, seed: 31},
             {name: room, seed: 32}, {name: room, seed: 33}, {name: room, seed: 34},
             {name: room, seed: 35}, {name: room, seed: 36}, {name: room, seed: 37},
             {name: room, seed: 38}, {name: room, seed: 39}, {name: room, seed: 40},
             {name: room, seed: 41}, {name: room, seed: 42}, {name: room, seed: 43},
             {name: room, seed: 44}, {name: room, seed: 45}, {name: room, seed: 46},
             {name: room, seed: 47}, {name: room, seed: 48}, {name: room, seed: 49},
             {name: room, seed: 50}, {name: room, seed: 51}, {name: room, seed: 52},
             {name: room, seed: 53}, {name: room, seed: 54}, {name: room, seed: 55},
             {name: room, seed: 56}, {name: room, seed: 57}, {name: room, seed: 58},
             {name: room, seed: 59}, {name: room, seed: 60}, {name: room, seed: 61},
             {name: room, seed: 62}, {name: room, seed: 63}, {name: room, seed: 64},
             {name: room, seed: 65}, {name: room, seed: 66}, {name: room, seed: 67},
             {name: room, seed: 68}, {name: room, seed: 69}, {name: room, seed: 70},
             {name: room, seed: 71}, {name: room, seed: 72}, {name: room, seed: 73},
             {name: room, seed: 74}, {name: room, seed: 75}, {name: room, seed: 76},
             {name: room, seed: 77}, {name: room, seed: 78}, {name: room, seed: 79},
             {name: room, seed: 80}, {name: room, seed: 81}, {name: room, seed: 82},
             {name: room, seed: 83}, {name: room, seed: 84}, {name: room, seed: 85},
             {name: room, seed: 86}, {name: room, seed: 87}, {name: room, seed: 88},
             {name: room, seed: 89}, {name: room, seed: 90}, {name: room, seed: 91},
             {name: room, seed: 92}, {name: room, seed: 93}, {name: room, seed: 94},
             {name: room, seed: 95}, {name: room, seed: 96}, {name: room, seed: 97},
             {name: room, seed: 98}, {name: room, seed: 99}, {name: room, seed: 100},
             {name: room, seed: 101}, {name: room, seed: 102}, {name: room, seed: 103},
             {name: room, seed: 104}, {name: room, seed: 105}, {name: stairs, seed: 1},
             {name: stairs, seed: 2}, {name: stairs, seed: 3}, {name: stairs, seed: 4},
             {name: stairs, seed: 6}, {name: stairs, seed: 7}, {name: stairs, seed: 8},
             {name: stairs, seed: 9}, {name: stairs, seed: 10}, {name: stairs, seed: 11},
             {name: stairs, seed: 12}, {name: stairs, seed: 13}, {name: stairs, seed: 14},
             {name: stairs, seed: 15}, {name: stairs, seed: 16}, {name: stairs, seed: 17},
             {name: stairs, seed: 18}, {name: stairs, seed: 19}, {name: stairs, seed: 20},
             {name: stairs, seed: 21}, {name: stairs, seed: 22}, {name: stairs, seed: 23},
             {name: stairs, seed: 24}, {name: stairs, seed: 25}, {name: stairs, seed: 26},
             {name: stairs, seed: 27}, {name: stairs, seed: 28}, {name: stairs, seed: 29},
             {name: stairs, seed: 30}, {name: stairs, seed: 31}, {name: stairs, seed: 32},
             {name: stairs, seed: 33}, {name: stairs, seed: 34}, {name: stairs, seed: 35},
             {name: stairs, seed: 36}, {name: stairs, seed: 37}, {name: stairs, seed: 38},
             {name: stairs, seed: 39}, {name: stairs, seed: 40}, {name: stairs, seed: 41},
             {name: stairs, seed: 42}, {name: stairs, seed: 43}, {name: stairs, seed: 44},
             {name: stairs, seed: 45}, {name: stairs, seed: 46}, {name: stairs, seed: 47},
             {name: stairs, seed: 48}, {name: stairs, seed: 49}, {name: stairs, seed: 50},
             {name: stairs, seed: 51}, {name: stairs, seed: 52}, {name: stairs, seed: 53},
             {name: stairs, seed: 54}, {name: stairs, seed: 55}, {name: stairs, seed: 56},
             {name: stairs, seed: 57}, {name: stairs, seed: 58}, {name: stairs, seed: 59},
             {name: stairs, seed: 60}, {name: stairs, seed: 61}, {name: stairs, seed: 62},
             {name: stairs, seed: 63}, {name: stairs, seed: 64}, {name: stairs, seed: 65},
             {name: stairs, seed: 66}, {name: stairs, seed: 67}, {name: stairs, seed: 68},
             {name: stairs, seed: 69}, {name: stairs, seed: 70}, {name: stairs, seed: 71},
             {name: stairs, seed: 72}, {name: stairs, seed: 73}, {name: stairs, seed: 74},
             {name: stairs, seed: 75}, {name: stairs, seed: 76}, {name: stairs, seed: 77},
             {name: stairs, seed: 78}, {name: stairs, seed: 79}, {name: stairs, seed: 80},
             {name: stairs, seed: 81}, {name: stairs, seed: 82}, {name: stairs, seed: 83},
             {name: stairs, seed: 84}, {name: stairs, seed: 85}, {name: stairs, seed: 86},
             {name: stairs, seed: 87}, {name: stairs, seed: 88}, {name: stairs, seed: 89},
             {name: stairs, seed: 90}, {name: stairs, seed: 91}, {name: stairs, seed: 92},
             {name: stairs, seed: 93}, {name: stairs, seed: 94}, {name: stairs, seed: 95},
             {name: stairs, seed: 96}, {name: stairs, seed: 97}, {name: stairs, seed: 98},
             {name: stairs, seed: 99}, {name: stairs, seed: 100}]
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
  steps: 3000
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
