"""The synthetic inputs tests and benchmarks share: deterministic from their seed, and true to
their conventions (junctions first; ground-truth inliers project onto their observations)."""

import numpy as np
import pytest
import torch

from gluestick_loc.datasets.synthetic_inputs import make_synthetic_query, random_pair, synthetic_image


def test_random_pair_is_a_valid_matcher_input_and_follows_its_seed():
    data = random_pair(40, 12, dim=32, seed=1)
    assert data["descriptors0"].shape == (1, 32, 40) and data["lines1"].shape == (1, 12, 2, 2)
    junc = data["lines_junc_idx0"]
    assert junc.min() >= 0 and junc.max() < 24 and (junc[..., 0] != junc[..., 1]).all()
    assert torch.equal(data["lines0"][0], data["keypoints0"][0][junc[0]])  # endpoints on their junctions
    assert torch.equal(random_pair(40, 12, dim=32, seed=1)["keypoints0"], data["keypoints0"])
    assert not torch.equal(random_pair(40, 12, dim=32, seed=2)["keypoints0"], data["keypoints0"])
    with pytest.raises(ValueError, match="junction nodes"):
        random_pair(10, 6)


def test_synthetic_image_is_deterministic_grayscale():
    image = synthetic_image(96, 64, seed=4)
    assert image.shape == (64, 96) and image.dtype == np.uint8 and image.std() > 10
    np.testing.assert_array_equal(image, synthetic_image(96, 64, seed=4))


def test_a_synthetic_query_projects_its_inliers_within_the_noise():
    q = make_synthetic_query(np.random.default_rng(0), num_points=200, num_lines=40, outlier_ratio=0.3,
                             noise_px=0.5)
    fx, fy, cx, cy = q.camera["params"]

    def project(X):
        Xc = X @ q.R_gt.T + q.t_gt
        return np.stack([fx * Xc[..., 0] / Xc[..., 2] + cx, fy * Xc[..., 1] / Xc[..., 2] + cy], -1)

    err_p = np.linalg.norm(project(q.points3D) - q.points2D, axis=-1)
    err_l = np.linalg.norm(project(q.lines3D) - q.lines2D, axis=-1).max(-1)
    assert err_p[q.inlier_points].max() < 3 and np.median(err_p[~q.inlier_points]) > 20
    assert err_l[q.inlier_lines].max() < 3
    assert 0.5 < q.inlier_points.mean() < 0.9
