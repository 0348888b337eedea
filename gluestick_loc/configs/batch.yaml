# Batch over datasets, scenes and method variants: python -m pipelines.run --config configs/batch.yaml
# Paths are relative to the working directory. Synthetic datasets are generated when absent.
# Seeds 0-2 of the 7-Scenes layout (room, stairs: 40 database / 20 query frames) and of the
# InLoc-layout stairs (36 cutouts / 10 queries), and the InLoc-layout room. The same on hard
# scenes: configs/batch_hard.yaml.
outputs: outputs/batch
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
  - name: 7scenes_s0
    type: sevenscenes
    path: outputs/data/7scenes_s0
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 0, num_query: 20}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: 7scenes_s1
    type: sevenscenes
    path: outputs/data/7scenes_s1
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 1, num_query: 20}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: 7scenes_s2
    type: sevenscenes
    path: outputs/data/7scenes_s2
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 2, num_query: 20}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: inloc_room_s0
    type: inloc
    path: outputs/data/inloc_room
    generate: {layout: inloc, scene: room, seed: 0, num_db: 36, num_query: 10}
    config: localization/inloc
    pairs: null
    gt: null                    # default: {path}/query_poses_gt.txt
    overrides: []
  - name: inloc_stairs_s0
    type: inloc
    path: outputs/data/inloc_stairs_s0
    generate: {layout: inloc, scene: stairs, seed: 0, num_db: 36, num_query: 10}
    config: localization/inloc
    pairs: null
    gt: null
    overrides: []
  - name: inloc_stairs_s1
    type: inloc
    path: outputs/data/inloc_stairs_s1
    generate: {layout: inloc, scene: stairs, seed: 1, num_db: 36, num_query: 10}
    config: localization/inloc
    pairs: null
    gt: null
    overrides: []
  - name: inloc_stairs_s2
    type: inloc
    path: outputs/data/inloc_stairs_s2
    generate: {layout: inloc, scene: stairs, seed: 2, num_db: 36, num_query: 10}
    config: localization/inloc
    pairs: null
    gt: null
    overrides: []
