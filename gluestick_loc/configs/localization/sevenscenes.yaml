# 7-Scenes localization with points and lines (LIMAP's settings on hloc conventions).
# Extractor + matcher come from the `features` config (configs/<name>.yaml); the weight-free
# one runs without any download. Override anything on the command line: key=value.
features: sift_gluestick
dataset:
  scenes: null          # scene folders of --dataset; null: every folder with a TrainSplit.txt
  camera: null          # {model, width, height, params}; null: synthetic.json's, else PINHOLE f=525 c=(320,240)
  depth_dir: null       # hloc rendered depth, e.g. <data>/depth/7scenes_{scene} (train/depth/*.pose.depth.tiff)
  sfm_model: null       # COLMAP pseudo-GT, e.g. <data>/7scenes_sfm_triangulated/{scene}/triangulated
  test_list: null       # hloc query list, e.g. <data>/7scenes_sfm_triangulated/{scene}/list_test.txt
retrieval:              # weight-free global descriptor, used when no --pairs is given
  num_pairs: 10
lifting: {}             # gluestick_loc.lifting.LineLiftConfig overrides
lift_db:
  line_fill_px: 2       # lines only: fill depth holes this close to valid depth with the foreground depth
localization:
  num_db: 10            # top-k retrieved database images per query
  min_matches: 10       # skip a database image with fewer usable correspondences
  min_match_score: 0.0
  dedup: best           # best: one 3D point / line per query feature; none: keep all
  query_line_key: orig_lines
  ransac:               # gluestick_loc.localization.hybrid_ransac options
    point_threshold: 5.0
    line_threshold: 5.0
    min_inliers: 10        # a random pose gathers ~7 inliers by chance among outliers
    seed: 0
  pose_verification:    # choose among RANSAC's hypotheses by rendering the database into each
    enabled: true       # (gluestick_loc.localization.pose_verification; hybrid variants only)
    num_hypotheses: 3
variants:               # method variants, one output folder each
  points_lines:
    label: points+lines (hybrid RANSAC)
    method: hybrid
    use_points: true
    use_lines: true
  points:
    label: points only (hybrid RANSAC)
    method: hybrid
    use_points: true
    use_lines: false
  points_colmap:
    label: points only (pycolmap)
    method: pycolmap
evaluation:
  thresholds: [[0.05, 5.0]]   # (metres, degrees)
figures:
  num_queries: 2        # reprojection figures of the first N localized queries per variant
  queries: []           # and of these query names
