# InLoc localization with points and lines (LIMAP's settings on hloc conventions).
# 3D from the cutouts' XYZcut; thresholds hloc's 48 px at the iPhone queries' 4032 px width,
# scaled to the query's width (12 px for the synthetic layout's 1008 px queries).
features: sift_gluestick
extractor:
  resize_max: 1600      # hloc's InLoc setting: the 4032 px iPhone queries are detected at 1600 px
                        # (the cutouts' size); the synthetic layout's 1008 / 640 px images are kept
dataset: {}
retrieval:              # weight-free global descriptor, used when no --pairs is given
  num_pairs: 40
lifting: {}             # gluestick_loc.lifting.LineLiftConfig overrides
localization_matcher:   # over the features config's localization_matcher
  # Early abstention alone (docs/adaptive.md): after the first block, a cutout whose expected support
  # is below 20 stops with no match. Most of a query's 40 retrieved cutouts show another part of the
  # building; the others run every block and get the network's matches bit for bit. 20: the largest
  # threshold that cut no pair passing the support on any validation scene (seed 5, default and hard).
  adaptive: {enabled: true, exit_confidence: null, prune_threshold: null, abstain_below: 20}
localization:
  num_db: 40            # top-k retrieved cutouts per query (hloc: netvlad40)
  min_matches: 15       # hloc skips cutouts with fewer matches
  min_match_score: 0.0
  dedup: best
  query_line_key: orig_lines
  threshold_width: 4032   # the thresholds below are pixels at this query width
  ransac:
    point_threshold: 48.0
    line_threshold: 48.0
    min_inliers: 10        # a random pose gathers ~7 inliers by chance among outliers
    seed: 0
  pose_verification:    # choose among RANSAC's hypotheses by rendering the database into each
    enabled: true       # (gluestick_loc.localization.pose_verification; hybrid variants only)
    num_hypotheses: 3
variants:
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
  thresholds: [[0.25, 10.0], [0.5, 10.0], [1.0, 10.0]]   # (metres, degrees)
figures:
  num_queries: 2
  queries: []
