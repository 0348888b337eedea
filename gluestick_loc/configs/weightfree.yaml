# Weight-free configuration: runs with zero downloads.
# RootSIFT keypoints + LSD lines joined into a wireframe (junction descriptors computed with
# SIFT too), matched by mutual nearest neighbours + ratio test for points and the paper's
# order-agnostic endpoint score + dual-softmax + mutual check for lines.
extractor:
  name: sift_wireframe
  resize_max: null
  one_per_location: true        # one keypoint per SIFT location: its orientation twins (16-28 % of the
                                # nodes on photos) are second nodes at the same pixel (docs/model_card.md)
matcher:
  name: nn_endpoints
  # minimum support (gluestick_loc/abstention.py): a pair with fewer than 10 mutual point matches
  # gets no match at all (points and lines): unrelated images share a few chance nearest
  # neighbours but rarely 10 (docs/model_card.md, "unrelated pairs")
  support: {min_support: 10, line_weight: 0.0, line_threshold: 0.0}
