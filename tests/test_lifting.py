"""Lifting keypoints and segments to 3D on analytic scenes (planes, boxes) with known geometry."""

import warnings

import numpy as np
import pytest

from gluestick_loc.lifting import (
    LineLiftConfig,
    hloc_intrinsics,
    interpolate_bilinear,
    lift_lines,
    lift_lines_xyz,
    lift_points,
    lift_points_xyz,
)

W, H = 320, 240
F = 250.0
# COLMAP convention: the principal point of a centred camera is (W / 2, H / 2).
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])


def rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


WORLD_FROM_CAM = pose(rot("y", 20) @ rot("x", -10), [1.0, -2.0, 0.5])


def pixel_rays() -> np.ndarray:
    """(H, W, 3) camera rays with unit z through every pixel centre (hloc pixel (u, v))."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    # COLMAP pixel coordinates are hloc + 0.5.
    return np.stack([(u + 0.5 - K[0, 2]) / F, (v + 0.5 - K[1, 2]) / F, np.ones_like(u, float)], -1)


def plane_depth(n, d) -> np.ndarray:
    """z-depth of the camera-frame plane n . X = d at every pixel (NaN where not hit)."""
    den = pixel_rays() @ np.asarray(n, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = d / den
    return np.where(z > 0, z, np.nan)


def project(X_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) -> hloc pixels (..., 2) through the COLMAP-convention K."""
    x = X_cam @ K.T
    return x[..., :2] / x[..., 2:] - 0.5


def to_world(X_cam: np.ndarray) -> np.ndarray:
    return X_cam @ WORLD_FROM_CAM[:3, :3].T + WORLD_FROM_CAM[:3, 3]


# ----------------------------------------------------------------------------------------------
# Points
# ----------------------------------------------------------------------------------------------


def test_lift_points_recovers_true_points_on_a_fronto_parallel_plane():
    depth = np.full((H, W), 2.5)
    rng = np.random.default_rng(0)
    X_cam = np.stack([rng.uniform(-1.5, 1.5, 50), rng.uniform(-1.1, 1.1, 50), np.full(50, 2.5)], -1)
    kp = project(X_cam)
    points, valid = lift_points(kp, depth, K, WORLD_FROM_CAM)
    assert valid.all()
    np.testing.assert_allclose(points, to_world(X_cam), atol=1e-9)


def test_k_convention_hloc_is_the_colmap_k_shifted_by_half_a_pixel():
    depth = np.full((H, W), 2.0)
    kp = np.array([[10.25, 20.5], [300.0, 7.75]])
    p_colmap, _ = lift_points(kp, depth, K, np.eye(4))
    p_hloc, _ = lift_points(kp, depth, hloc_intrinsics(K), np.eye(4), k_convention="hloc")
    np.testing.assert_allclose(p_colmap, p_hloc, atol=1e-12)
    # Reading a COLMAP K as if it were hloc moves points by half a pixel's footprint.
    p_wrong, _ = lift_points(kp, depth, K, np.eye(4), k_convention="hloc")
    np.testing.assert_allclose(np.abs(p_wrong - p_colmap)[:, :2], 0.5 * 2.0 / F, atol=1e-12)


def test_lift_points_on_a_slanted_plane_is_accurate_to_sub_millimetre():
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, 2.5)
    rng = np.random.default_rng(1)
    kp = np.stack([rng.uniform(0, W - 1, 200), rng.uniform(0, H - 1, 200)], -1)
    rays = np.concatenate([(kp + 0.5 - K[:2, 2]) / F, np.ones((200, 1))], 1)
    X_cam = rays * (2.5 / (rays @ n))[:, None]
    points, valid = lift_points(kp, depth, K, WORLD_FROM_CAM)
    assert valid.all()
    # Bilinear interpolation of z (not 1/z) is the only approximation.
    assert np.abs(points - to_world(X_cam)).max() < 1e-4


def test_holes_and_invalid_depth_drop_keypoints():
    depth = np.full((H, W), 3.0)
    depth[100:110, 100:110] = np.nan
    depth[50, 50] = 0.0  # zero depth is missing depth
    depth[60, 60] = -1.0
    kp = np.array(
        [
            [105.0, 105.0],  # inside the hole
            [99.5, 104.0],  # one neighbour column in the hole
            [98.9, 104.0],  # neighbours 98 and 99 are valid
            [50.2, 50.2],  # zero depth neighbour
            [59.7, 59.7],  # negative depth neighbour
            [20.0, 20.0],
        ]
    )
    points, valid = lift_points(kp, depth, K, np.eye(4))
    np.testing.assert_array_equal(valid, [False, False, True, False, False, True])
    assert np.isnan(points[~valid]).all()
    np.testing.assert_allclose(points[valid, 2], 3.0)


def test_keypoints_at_the_image_border():
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    depth = 2.0 + 0.01 * u + 0.02 * v
    kp = np.array(
        [
            [0.0, 0.0],
            [-0.5, -0.5],  # corner of the image under the hloc convention
            [W - 1.0, H - 1.0],
            [W - 0.5, H - 0.5],
            [-0.6, 10.0],  # outside
            [10.0, H - 0.4],  # outside
            [np.nan, 3.0],
        ]
    )
    points, valid = lift_points(kp, depth, K, np.eye(4))
    np.testing.assert_array_equal(valid, [True, True, True, True, False, False, False])
    # In the outer half-pixel border the depth of the outermost pixel centre is used.
    z_last = 2.0 + 0.01 * (W - 1) + 0.02 * (H - 1)
    z = np.array([2.0, 2.0, z_last, z_last])
    np.testing.assert_allclose(points[:4, 2], z, atol=1e-12)
    rays = (kp[:4] + 0.5 - K[:2, 2]) / F
    np.testing.assert_allclose(points[:4, :2], rays * z[:, None], atol=1e-12)


def test_all_invalid_depth_gives_all_invalid_results_silently():
    depth = np.full((H, W), np.nan)
    lines = np.array([[[10.0, 10.0], [200.0, 150.0]], [[5.0, 200.0], [300.0, 210.0]]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        points, valid = lift_points(np.array([[10.0, 10.0], [50.5, 60.5]]), depth, K, np.eye(4))
        lines3d, lvalid, stats = lift_lines(lines, depth, K, np.eye(4))
        lines3d_xyz, xvalid, _ = lift_lines_xyz(lines, np.full((H, W, 3), np.nan))
    assert not valid.any() and np.isnan(points).all()
    assert not lvalid.any() and not xvalid.any() and np.isnan(lines3d).all()
    assert stats["dropped_few_valid_samples"] == 2 and stats["num_lifted"] == 0


def test_empty_inputs_have_correct_shapes():
    depth = np.full((H, W), 2.0)
    points, valid = lift_points(np.zeros((0, 2)), depth, K, np.eye(4))
    assert points.shape == (0, 3) and valid.shape == (0,)
    lines3d, lvalid, stats = lift_lines(np.zeros((0, 2, 2)), depth, K, np.eye(4))
    assert lines3d.shape == (0, 2, 3) and lvalid.shape == (0,) and stats["num_lines"] == 0


def test_bad_shapes_raise_clear_errors():
    depth = np.full((H, W), 2.0)
    with pytest.raises(ValueError, match="keypoints"):
        lift_points(np.zeros((4, 3)), depth, K, np.eye(4))
    with pytest.raises(ValueError, match="world_from_cam"):
        lift_points(np.zeros((4, 2)), depth, K, np.eye(3))
    with pytest.raises(ValueError, match="k_convention"):
        lift_points(np.zeros((4, 2)), depth, K, np.eye(4), k_convention="opencv")
    with pytest.raises(ValueError, match="Unknown line lifting options"):
        lift_lines(np.zeros((1, 2, 2)), depth, K, np.eye(4), {"ransac_th": 1.0})


def test_lift_points_xyz_samples_bilinearly_and_applies_the_transform():
    X_cam = pixel_rays() * 2.0  # fronto-parallel plane: XYZ is affine in the pixel coordinates
    xyz = X_cam.copy()
    xyz[30, 40] = np.nan
    T = pose(rot("z", 30), [10.0, 20.0, 30.0])
    kp = np.array([[12.3, 45.6], [40.0, 30.0], [39.5, 29.5], [200.75, 100.25]])
    points, valid = lift_points_xyz(kp, xyz, T)
    np.testing.assert_array_equal(valid, [True, False, False, True])
    rays = np.concatenate([(kp[valid] + 0.5 - K[:2, 2]) / F, np.ones((2, 1))], 1)
    expected = (rays * 2.0) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(points[valid], expected, atol=1e-9)


def test_interpolate_bilinear_on_a_linear_ramp_is_exact():
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    grid = 3 * u - 2 * v + 1
    xy = np.random.default_rng(2).uniform([0, 0], [W - 1, H - 1], (100, 2))
    values, valid = interpolate_bilinear(grid, xy)
    assert valid.all()
    np.testing.assert_allclose(values, 3 * xy[:, 0] - 2 * xy[:, 1] + 1, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Lines
# ----------------------------------------------------------------------------------------------


def slanted_plane():
    n = np.array([0.25, 0.1, 1.0])
    n /= np.linalg.norm(n)
    d = 2.5
    return n, d, plane_depth(n, d)


def on_plane(n, d, xy_cam_dirs) -> np.ndarray:
    """Points of the plane n . X = d along the camera rays (x, y, 1)."""
    rays = np.concatenate([xy_cam_dirs, np.ones((len(xy_cam_dirs), 1))], 1)
    return rays * (d / (rays @ n))[:, None]


def test_lines_on_a_plane_lift_to_the_true_3d_segments():
    n, d, depth = slanted_plane()
    rays = np.array(
        [[-0.5, -0.3], [0.4, 0.2], [-0.2, 0.35], [0.5, -0.35], [0.1, -0.1], [0.12, 0.3]]
    )
    X = on_plane(n, d, rays).reshape(3, 2, 3)  # three segments at about 2-3 m
    lines2d = project(X)
    lines3d, valid, stats = lift_lines(lines2d, depth, K, WORLD_FROM_CAM)
    assert valid.all() and stats["num_lifted"] == 3
    err = np.linalg.norm(lines3d - to_world(X), axis=-1)
    assert err.max() < 0.01  # 1 cm
    # Endpoint order follows the 2D endpoints.
    flipped, valid_f, _ = lift_lines(lines2d[:, ::-1], depth, K, WORLD_FROM_CAM)
    np.testing.assert_allclose(flipped, lines3d[:, ::-1], atol=1e-6)


def box_and_wall_depth(box_u_max: float) -> np.ndarray:
    """Far wall at z = 3 m with a near box face at z = 1.5 m over the pixels u <= box_u_max."""
    depth = np.full((H, W), 3.0)
    depth[:, : int(np.floor(box_u_max)) + 1] = 1.5
    return depth


def test_line_across_a_depth_discontinuity_is_fitted_to_the_larger_part():
    depth = box_and_wall_depth(box_u_max=169.0)
    line = np.array([[[40.0, 120.0], [230.0, 120.0]]])  # 130 px on the box, 60 px on the wall
    lines3d, valid, _ = lift_lines(line, depth, K, np.eye(4))
    assert valid[0]
    z = lines3d[0, :, 2]
    # Both endpoints on the box face, never a line averaged between box and wall.
    np.testing.assert_allclose(z, 1.5, atol=1e-6)
    expected_start = np.array([(40.5 - K[0, 2]) / F * 1.5, (120.5 - K[1, 2]) / F * 1.5, 1.5])
    np.testing.assert_allclose(lines3d[0, 0], expected_start, atol=1e-6)
    # The end is the last box sample, not beyond the discontinuity.
    assert (lines3d[0, 1, 0] / 1.5 * F + K[0, 2] - 0.5) <= 169.0 + 1e-6


def test_balanced_discontinuity_is_dropped_or_fitted_to_one_side():
    depth = box_and_wall_depth(box_u_max=134.0)
    line = np.array([[[40.0, 120.0], [230.0, 120.0]]])  # half on the box, half on the wall
    for seed in range(3):
        conf = {"seed": seed, "min_inlier_ratio": 0.45}
        lines3d, valid, _ = lift_lines(line, depth, K, np.eye(4), conf)
        if valid[0]:
            z = lines3d[0, :, 2]
            assert np.allclose(z, 1.5, atol=1e-6) or np.allclose(z, 3.0, atol=1e-6)
    lines3d, valid, stats = lift_lines(line, depth, K, np.eye(4), {"min_inlier_ratio": 0.8})
    assert not valid[0] and stats["dropped_low_inlier_ratio"] == 1


def test_holes_shorten_lines_and_lines_in_holes_are_dropped_with_stats():
    depth = np.full((H, W), 2.0)
    depth[:, 150:] = np.nan  # right part missing
    lines = np.array(
        [
            [[20.0, 50.0], [280.0, 50.0]],  # partly in the hole
            [[200.0, 100.0], [300.0, 200.0]],  # entirely in the hole
            [[100.0, 20.0], [100.0, 20.0]],  # zero length
            [[10.0, 200.0], [14.0, 200.0]],  # too short for > 6 samples
        ]
    )
    lines3d, valid, stats = lift_lines(lines, depth, K, np.eye(4))
    np.testing.assert_array_equal(valid, [True, False, False, False])
    assert stats == {
        "num_lines": 4,
        "num_lifted": 1,
        "dropped_degenerate_2d": 1,
        "dropped_few_valid_samples": 2,
        "dropped_low_inlier_ratio": 0,
        "dropped_degenerate_3d": 0,
    }
    # The lifted part ends at the last sample with four valid depth neighbours (u < 149).
    u_end = lines3d[0, 1, 0] / 2.0 * F + K[0, 2] - 0.5
    assert 147.0 <= u_end <= 149.0
    start = [(20.5 - K[0, 2]) / F * 2, (50.5 - K[1, 2]) / F * 2, 2.0]
    np.testing.assert_allclose(lines3d[0, 0], start)


def test_noisy_depth_with_outliers_is_robust_and_deterministic():
    n, d, depth = slanted_plane()
    rng = np.random.default_rng(3)
    noisy = depth * (1 + 0.002 * rng.standard_normal(depth.shape))
    outliers = rng.random(depth.shape) < 0.1
    noisy[outliers] *= rng.uniform(0.5, 1.5, outliers.sum())
    X = on_plane(n, d, np.array([[-0.5, -0.2], [0.5, 0.1]]))[None]
    lines2d = project(X)
    r1 = lift_lines(lines2d, noisy, K, WORLD_FROM_CAM, {"seed": 7})
    r2 = lift_lines(lines2d, noisy, K, WORLD_FROM_CAM, LineLiftConfig(seed=7))
    assert r1[1][0]
    np.testing.assert_array_equal(r1[0], r2[0])
    assert np.linalg.norm(r1[0] - to_world(X), axis=-1).max() < 0.05


def test_many_lines_are_lifted_in_one_batch():
    n, d, depth = slanted_plane()
    rng = np.random.default_rng(4)
    starts = rng.uniform([-0.55, -0.4], [0.55, 0.4], (300, 2))
    ends = rng.uniform([-0.55, -0.4], [0.55, 0.4], (300, 2))
    X = np.stack([on_plane(n, d, starts), on_plane(n, d, ends)], 1)
    lines3d, valid, _ = lift_lines(project(X), depth, K, np.eye(4))
    long_enough = np.linalg.norm(project(X)[:, 1] - project(X)[:, 0], axis=-1) > 8
    assert valid[long_enough].all()
    assert np.linalg.norm(lines3d[valid] - X[valid], axis=-1).max() < 0.01


def test_lift_lines_xyz_matches_depth_lifting():
    n, d, depth = slanted_plane()
    xyz = pixel_rays() * depth[..., None]
    xyz[:, 200:210] = np.nan
    T = pose(rot("x", 15), [5.0, 0.0, -1.0])
    dirs = np.array([[-0.5, -0.3], [0.4, 0.2], [0.1, 0.3], [0.6, 0.3]])
    X = on_plane(n, d, dirs).reshape(2, 2, 3)
    lines2d = project(X)
    ref, ref_valid, _ = lift_lines(lines2d, depth, K, T)
    auto, auto_valid, _ = lift_lines_xyz(lines2d, xyz, T)
    cam, cam_valid, _ = lift_lines_xyz(lines2d, xyz, T, camera_center=np.zeros(3), focal=F)
    assert ref_valid.all() and auto_valid.all() and cam_valid.all()
    expected = X @ T[:3, :3].T + T[:3, 3]
    for result in (ref, auto, cam):
        assert np.linalg.norm(result - expected, axis=-1).max() < 0.01


def test_a_keypoint_on_a_depth_edge_takes_the_foreground_depth():
    """A rendered depth map has no hole at an occlusion edge, and the bilinear mean there is a
    point on neither surface; the sample takes the nearer surface, whose boundary the edge is."""
    depth = np.full((H, W), 2.0)
    depth[:, W // 2:] = 3.0  # a step between columns W/2 - 1 and W/2
    on_edge = np.array([[W / 2 - 0.5, 100.0]])
    mean, _ = lift_points(on_edge, depth, K, WORLD_FROM_CAM)
    front, valid = lift_points(on_edge, depth, K, WORLD_FROM_CAM, depth_edge_step=0.05)
    assert valid.all()
    cam = lambda P: (P - WORLD_FROM_CAM[:3, 3]) @ WORLD_FROM_CAM[:3, :3]  # noqa: E731  world -> camera
    assert cam(mean)[0, 2] == pytest.approx(2.5) and cam(front)[0, 2] == pytest.approx(2.0)
    # a steep but continuous surface is not an edge: bilinear as before
    n = np.array([0.6, 0.0, 1.0]) / np.linalg.norm([0.6, 0.0, 1.0])
    kp = np.array([[200.3, 50.7], [20.6, 200.2]])
    np.testing.assert_array_equal(lift_points(kp, plane_depth(n, 2.5), K, WORLD_FROM_CAM, depth_edge_step=0.05)[0],
                                  lift_points(kp, plane_depth(n, 2.5), K, WORLD_FROM_CAM)[0])


def test_a_line_on_a_depth_edge_is_lifted_on_the_foreground_surface():
    depth = np.full((H, W), 2.0)
    depth[:, W // 2:] = 3.0
    line = np.array([[[W / 2 - 0.5, 20.0], [W / 2 - 0.5, 200.0]]])  # exactly on the step
    blind, _, _ = lift_lines(line, depth, K, WORLD_FROM_CAM, {"depth_edge_step": None})
    lines3d, valid, _ = lift_lines(line, depth, K, WORLD_FROM_CAM)  # default 0.05
    cam = (lines3d[0] - WORLD_FROM_CAM[:3, 3]) @ WORLD_FROM_CAM[:3, :3]
    blind_cam = (blind[0] - WORLD_FROM_CAM[:3, 3]) @ WORLD_FROM_CAM[:3, :3]
    assert valid.all() and np.allclose(cam[:, 2], 2.0) and np.allclose(blind_cam[:, 2], 2.5)


def test_lift_db_applies_the_edge_rule_to_rendered_depth_only():
    from gluestick_loc.stages.lift import LINE_KEY, lift_image

    depth = np.full((H, W), 2.0)
    depth[:, W // 2:] = 3.0
    feats = {"keypoints": np.array([[W / 2 - 0.5, 100.0]], np.float32), "image_size": np.array([W, H]),
             LINE_KEY: np.zeros((0, 2, 2), np.float32)}
    geometry = {"depth": depth, "K": K, "world_from_cam": WORLD_FROM_CAM}
    z = {}
    for rendered in (False, True):
        P = lift_image(feats, {**geometry, "rendered": rendered})["points3D"].astype(np.float64)
        z[rendered] = ((P - WORLD_FROM_CAM[:3, 3]) @ WORLD_FROM_CAM[:3, :3])[0, 2]
    assert z[False] == pytest.approx(2.5, abs=1e-5) and z[True] == pytest.approx(2.0, abs=1e-5)
