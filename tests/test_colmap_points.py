"""3D points with tracks from depth (gluestick_loc.datasets.colmap_points), on a plane seen by
posed cameras and on the synthetic 7-Scenes layout's model, read by pycolmap and, where hloc is
installed, by hloc's covisibility pairs."""

import importlib
import importlib.util

import numpy as np
import pytest

from gluestick_loc.datasets import colmap_points, sevenscenes, synthetic

CAMERA = (64, 48, 50.0, 50.0, 32.0, 24.0)


def _pose(cx: float) -> np.ndarray:
    """world_from_cam of a camera at (cx, 0, 0) looking along +z."""
    T = np.eye(4)
    T[0, 3] = cx
    return T


def _plane_depth(cam_x: float, z_plane: float = 2.0, occluder: bool = False) -> np.ndarray:
    w, h = CAMERA[:2]
    depth = np.full((h, w), z_plane)
    if occluder:  # a box in front of the left half of the image
        depth[:, : w // 2] = 1.0
    return depth


def test_points_project_onto_their_observations_and_occluded_views_are_left_out():
    poses = [_pose(0.0), _pose(0.2), _pose(0.4)]
    depths = [_plane_depth(0.0), _plane_depth(0.2), _plane_depth(0.4, occluder=True)]
    pts = colmap_points.depth_points(CAMERA, poses, lambda i: depths[i], stride=8)
    assert len(pts.xyz) > 0
    np.testing.assert_allclose(pts.xyz[:, 2], 2.0)  # on the plane
    counts = np.bincount(pts.track_point)
    assert counts.min() >= 2 and counts.max() <= 3
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    for p, j, xy in zip(pts.track_point, pts.track_image, pts.track_xy):
        pc = pts.xyz[p] - poses[j][:3, 3]
        uv = (K @ pc)[:2] / pc[2]
        np.testing.assert_allclose(xy, uv, atol=1e-9)
        if j == 2:  # frame 2 only sees the plane through the right half of its image
            assert xy[0] >= 32
    seen_by_2 = set(pts.track_point[pts.track_image == 2])
    assert 0 < len(seen_by_2) < len(pts.xyz)


def test_points_seen_by_one_frame_only_are_dropped():
    poses = [_pose(0.0), _pose(50.0)]  # no overlap
    pts = colmap_points.depth_points(CAMERA, poses, lambda i: _plane_depth(0.0), stride=8)
    assert len(pts.xyz) == 0 and len(pts.track_point) == 0


@pytest.fixture(scope="module")
def stairs7(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen7points")
    return synthetic.generate("7scenes", "stairs", out, seed=1, num_db=8, num_query=3, scale=0.25)


def test_the_synthetic_model_has_points_with_tracks_over_the_database_frames(stairs7):
    import pycolmap

    out = stairs7.parent
    rec = pycolmap.Reconstruction(str(synthetic.hloc_model_dir(out, "stairs")))
    train, test = sevenscenes.split_frames(stairs7, "train"), sevenscenes.split_frames(stairs7, "test")
    assert rec.num_points3D() > 100
    by_id = {im.image_id: im for im in rec.images.values()}
    observed = set()
    cam = rec.cameras[1]
    for point_id, point in rec.points3D.items():
        ids = [el.image_id for el in point.track.elements]
        assert len(ids) >= 2
        for el in point.track.elements:
            im = by_id[el.image_id]
            observed.add(im.name)
            xy = im.points2D[el.point2D_idx].xy
            assert im.points2D[el.point2D_idx].point3D_id == point_id
            pc = im.cam_from_world() * point.xyz
            np.testing.assert_allclose(cam.img_from_cam(pc), xy, atol=1e-6)
    assert observed == set(train)  # every database frame, no query
    assert not set(test) & observed
    # the point lies where the frame's rendered depth says (millimetre quantisation)
    name = train[0]
    depth = sevenscenes.read_depth(name, depth_root=synthetic.hloc_depth_dir(out, "stairs"))
    im = next(i for i in rec.images.values() if i.name == name)
    for p2 in list(im.points2D)[:50]:
        z = (im.cam_from_world() * rec.points3D[p2.point3D_id].xyz)[2]
        col, row = np.floor(p2.xy).astype(int)
        assert abs(depth[row, col] - z) <= 0.01 * z + 0.01


@pytest.mark.skipif(importlib.util.find_spec("hloc") is None, reason="hloc is not installed (not on PyPI)")
def test_hlocs_covisibility_pairs_run_on_the_synthetic_model(stairs7, tmp_path):
    from hloc import pairs_from_covisibility
    from hloc.utils.parsers import parse_retrieval

    sfm_utils = importlib.import_module("hloc.pipelines.7Scenes.utils")
    model = synthetic.hloc_model_dir(stairs7.parent, "stairs")
    sfm_utils.create_reference_sfm(model, tmp_path / "ref", model / "list_test.txt")
    pairs_from_covisibility.main(tmp_path / "ref", tmp_path / "pairs.txt", num_matched=3)
    pairs = parse_retrieval(tmp_path / "pairs.txt")
    train = sevenscenes.split_frames(stairs7, "train")
    assert sorted(pairs) == sorted(train)  # every database frame has covisible frames
    assert all(len(v) == 3 and set(v) <= set(train) for v in pairs.values())
