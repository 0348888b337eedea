# The batch on hard scenes (gluestick_loc.datasets.difficulty, preset `hard`: motion-blurred
# database, darker and noisier queries beside its trajectory, weak and repeated textures, 24
# database frames / cutouts): python -m pipelines.run --config configs/batch_hard.yaml
outputs: outputs/batch_hard
variants:                       # applied to every dataset (replace each dataset config's own)
  points_lines:
    label: points+lines
    method: hybrid
    use_points: true
    use_lines: true
  points:
    label: points only
    method: hybrid
    use_points: true
    use_lines: false
  lines:
    label: lines only
    method: hybrid
    use_points: false
    use_lines: true
  points_colmap:
    label: points only (pycolmap)
    method: pycolmap
datasets:
  - name: 7scenes_hard_s0
    type: sevenscenes
    path: outputs/data/7scenes_hard_s0
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 0, num_query: 20, preset: hard}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: 7scenes_hard_s1
    type: sevenscenes
    path: outputs/data/7scenes_hard_s1
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 1, num_query: 20, preset: hard}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: 7scenes_hard_s2
    type: sevenscenes
    path: outputs/data/7scenes_hard_s2
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 2, num_query: 20, preset: hard}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: inloc_stairs_hard_s0
    type: inloc
    path: outputs/data/inloc_stairs_hard_s0
    generate: {layout: inloc, scene: stairs, seed: 0, num_query: 10, preset: hard}
    config: localization/inloc
    pairs: null
    gt: null
    overrides: []
  - name: inloc_stairs_hard_s1
    type: inloc
    path: outputs/data/inloc_stairs_hard_s1
    generate: {layout: inloc, scene: stairs, seed: 1, num_query: 10, preset: hard}
    config: localization/inloc
    pairs: null
    gt: null
    overrides: []
  - name: inloc_stairs_hard_s2
    type: inloc
    path: outputs/data/inloc_stairs_hard_s2
    generate: {layout: inloc, scene: stairs, seed: 2, num_query: 10, preset: hard}
    config: localization/inloc
    pairs: null
    gt: null
    overrides: []
