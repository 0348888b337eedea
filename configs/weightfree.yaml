# Weight-free configuration: runs with zero downloads.
# RootSIFT keypoints + LSD lines joined into a wireframe (junction descriptors computed with
# SIFT too), matched by mutual nearest neighbours + ratio test for points and the paper's
# order-agnostic endpoint score + dual-softmax + mutual check for lines.
extractor:
  name: sift_wireframe
  resize_max: null
matcher:
  name: nn_endpoints
