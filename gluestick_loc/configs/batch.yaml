# Batch over datasets, scenes and method variants: python -m pipelines.run --config configs/batch.yaml
# Paths are relative to the working directory. Synthetic datasets are generated when absent.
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
  - name: 7scenes_synthetic
    type: sevenscenes
    path: outputs/data/7scenes
    generate: {layout: 7scenes, scenes: [room, stairs], seed: 0, num_db: 40, num_query: 20}
    scenes: [room, stairs]
    config: localization/sevenscenes
    pairs: null                 # e.g. pairs/7scenes_{scene}/pairs-query-densevlad10.txt
    overrides: []
  - name: inloc_synthetic
    type: inloc
    path: outputs/data/inloc_room
    generate: {layout: inloc, scene: room, seed: 0, num_db: 36, num_query: 10}
    config: localization/inloc
    pairs: null
    gt: null                    # default: {path}/query_poses_gt.txt
    overrides: []
