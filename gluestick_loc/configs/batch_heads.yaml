# The scenes the confidence heads of the shipped matcher learn from (seeds 3 and 4, default and hard,
# 7-Scenes and InLoc layouts) and are validated on (seed 5, the validation seed of docs/abstention.md).
# Neither the evaluation seeds (0-2, configs batch.yaml / batch_hard.yaml) nor the held-out photos.
#   python -m pipelines.run --config batch_heads.yaml
#   python -m gluestick_loc.training.heads --runs outputs/heads/runs/{7scenes_s3,7scenes_s4,7scenes_hard_s3,7scenes_hard_s4}/{room,stairs} \
#       outputs/heads/runs/inloc_stairs_s3 outputs/heads/runs/inloc_stairs_hard_s4 \
#       --val-runs outputs/heads/runs/val_7scenes_s5/{room,stairs} outputs/heads/runs/val_7scenes_hard_s5/{room,stairs} \
#       outputs/heads/runs/val_inloc_stairs_s5 outputs/heads/runs/val_inloc_stairs_hard_s5 --max-pairs 80
# (see docs/adaptive.md)
outputs: outputs/heads/runs
variants:
  points_lines:
    label: points+lines
    method: hybrid
    use_points: true
    use_lines: true
datasets:
- name: 7scenes_s3
  type: sevenscenes
  path: outputs/heads/data/7scenes_s3
  generate:
    layout: 7scenes
    scenes:
    - room
    - stairs
    seed: 3
    num_query: 20
  scenes:
  - room
  - stairs
  config: localization/sevenscenes
  pairs: null
  overrides: []
- name: 7scenes_hard_s3
  type: sevenscenes
  path: outputs/heads/data/7scenes_hard_s3
  generate:
    layout: 7scenes
    scenes:
    - room
    - stairs
    seed: 3
    num_query: 20
    preset: hard
  scenes:
  - room
  - stairs
  config: localization/sevenscenes
  pairs: null
  overrides: []
- name: 7scenes_s4
  type: sevenscenes
  path: outputs/heads/data/7scenes_s4
  generate:
    layout: 7scenes
    scenes:
    - room
    - stairs
    seed: 4
    num_query: 20
  scenes:
  - room
  - stairs
  config: localization/sevenscenes
  pairs: null
  overrides: []
- name: 7scenes_hard_s4
  type: sevenscenes
  path: outputs/heads/data/7scenes_hard_s4
  generate:
    layout: 7scenes
    scenes:
    - room
    - stairs
    seed: 4
    num_query: 20
    preset: hard
  scenes:
  - room
  - stairs
  config: localization/sevenscenes
  pairs: null
  overrides: []
- name: inloc_stairs_s3
  type: inloc
  path: outputs/heads/data/inloc_stairs_s3
  generate:
    layout: inloc
    scene: stairs
    seed: 3
    num_db: 36
    num_query: 10
  config: localization/inloc
  pairs: null
  gt: null
  overrides: []
- name: inloc_stairs_hard_s4
  type: inloc
  path: outputs/heads/data/inloc_stairs_hard_s4
  generate:
    layout: inloc
    scene: stairs
    seed: 4
    num_db: 36
    num_query: 10
    preset: hard
  config: localization/inloc
  pairs: null
  gt: null
  overrides: []
- name: val_7scenes_s5
  type: sevenscenes
  path: outputs/heads/data/7scenes_s5
  generate:
    layout: 7scenes
    scenes:
    - room
    - stairs
    seed: 5
    num_query: 20
  scenes:
  - room
  - stairs
  config: localization/sevenscenes
  pairs: null
  overrides: []
- name: val_inloc_stairs_s5
  type: inloc
  path: outputs/heads/data/inloc_stairs_s5
  generate:
    layout: inloc
    scene: stairs
    seed: 5
    num_query: 10
  config: localization/inloc
  pairs: null
  gt: null
  overrides: []
- name: val_7scenes_hard_s5
  type: sevenscenes
  path: outputs/heads/data/7scenes_hard_s5
  generate:
    layout: 7scenes
    scenes:
    - room
    - stairs
    seed: 5
    num_query: 20
    preset: hard
  scenes:
  - room
  - stairs
  config: localization/sevenscenes
  pairs: null
  overrides: []
- name: val_inloc_stairs_hard_s5
  type: inloc
  path: outputs/heads/data/inloc_stairs_hard_s5
  generate:
    layout: inloc
    scene: stairs
    seed: 5
    num_query: 10
    preset: hard
  config: localization/inloc
  pairs: null
  gt: null
  overrides: []
