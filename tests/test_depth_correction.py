"""The depth correction of the hloc comparison's dense rows (gluestick_loc.evaluation.depth_correction),
with the pinned pycolmap, on the synthetic stairs model."""

import numpy as np
import pytest

from gluestick_loc.datasets import sevenscenes, synthetic
from gluestick_loc.evaluation.depth_correction import correct_with_depth, sample_depth


def test_sample_depth_is_bilinear_between_pixel_centres_and_nearest_next_to_holes():
    depth = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, np.nan]])
    got = sample_depth(depth, np.array([[0.5, 0.5], [1.0, 0.5], [1.0, 1.0], [2.5, 1.5], [2.4, 0.6], [3.1, 0.5]]))
    np.testing.assert_allclose(got[:3], [1.0, 1.5, 3.0])
    assert np.isnan(got[3])  # the hole itself
    assert got[4] == 3.0  # a bilinear neighbour is a hole: the nearest pixel
    assert np.isnan(got[5])  # outside the image


@pytest.fixture(scope="module")
def stairs7(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen7dense")
    return synthetic.generate("7scenes", "stairs", out, seed=2, num_db=6, num_query=2, scale=0.25)


def test_points_moved_off_the_surface_come_back_onto_the_rendered_depth(stairs7, tmp_path):
    import pycolmap

    out = stairs7.parent
    model = synthetic.hloc_model_dir(out, "stairs")
    exact = pycolmap.Reconstruction(str(model))
    noisy = pycolmap.Reconstruction(str(model))
    rng = np.random.default_rng(0)
    for pid in noisy.points3D:
        noisy.points3D[pid].xyz = noisy.points3D[pid].xyz + rng.normal(0, 0.05, 3)
    (tmp_path / "noisy").mkdir()
    noisy.write(str(tmp_path / "noisy"))
    depth_root = synthetic.hloc_depth_dir(out, "stairs")
    stats = correct_with_depth(tmp_path / "noisy", lambda n: sevenscenes.read_depth(n, depth_root=depth_root),
                               tmp_path / "dense")
    dense = pycolmap.Reconstruction(str(tmp_path / "dense"))
    assert stats["points_before"] == exact.num_points3D() and stats["points_after"] == dense.num_points3D()
    assert dense.num_points3D() > 0.8 * exact.num_points3D()
    def depth_residuals(rec):
        """|z - depth at the projection| of every observation (metres)."""
        res = []
        for image in rec.images.values():
            if image.num_points3D == 0:
                continue
            depth = sevenscenes.read_depth(image.name, depth_root=depth_root)
            cam = rec.cameras[image.camera_id]
            pc = np.stack([image.cam_from_world() * rec.points3D[p.point3D_id].xyz
                           for p in image.points2D if p.has_point3D()])
            res.append(np.abs(sample_depth(depth, cam.img_from_cam(pc)) - pc[:, 2]))
        return np.concatenate(res)

    before, after = depth_residuals(noisy), depth_residuals(dense)
    assert np.nanmedian(before) > 0.02
    assert np.nanmedian(after) < 0.1 * np.nanmedian(before), (np.nanmedian(before), np.nanmedian(after))
    assert np.isfinite(after).mean() > 0.95  # observations without depth were removed (a moved point may
    # still fall off a depth edge in another of its images)
    assert all(point.track.length() >= 2 for point in dense.points3D.values())
    assert sorted(i.name for i in dense.images.values()) == sorted(i.name for i in exact.images.values())
