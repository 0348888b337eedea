"""7-Scenes loader on a generated miniature scene and on hand-made bad files."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.datasets import inloc, sevenscenes, synthetic
from gluestick_loc.datasets.sevenscenes import SevenScenesFormatError


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("seven")
    return synthetic.generate("7scenes", "stairs", out, seed=0, num_db=4, num_query=2, scale=0.25)


def _write_pose(path: Path, T: np.ndarray) -> Path:
    path.write_text("".join("\t".join(f"{x:.7e}" for x in row) + "\t\n" for row in T))
    return path


def test_sequence_names():
    assert sevenscenes.sequence_folder("sequence2") == "seq-02"
    assert sevenscenes.sequence_folder("Sequence12\n") == "seq-12"
    assert sevenscenes.sequence_folder("seq-03") == "seq-03"
    with pytest.raises(ValueError):
        sevenscenes.sequence_folder("sequence")


def test_splits_and_frames(scene):
    assert sevenscenes.list_sequences(scene) == ["seq-01", "seq-02", "seq-03", "seq-04"]
    assert sevenscenes.read_split(scene, "train") == ["seq-01", "seq-02"]
    train = sevenscenes.split_frames(scene, "train")
    assert train == ["seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png",
                     "seq-02/frame-000000.color.png", "seq-02/frame-000001.color.png"]
    assert sevenscenes.split_frames(scene, "test") == ["seq-03/frame-000000.color.png",
                                                       "seq-04/frame-000000.color.png"]
    assert len(sevenscenes.list_frames(scene)) == 6
    with pytest.raises(ValueError, match="split"):
        sevenscenes.read_split(scene, "val")


def test_hloc_list_file(tmp_path):
    path = tmp_path / "list_test.txt"
    path.write_text("seq-03/frame-000000.color.png\nseq-03/frame-000010.color.png\n\n")
    assert sevenscenes.split_frames("unused", "test", list_file=path) == [
        "seq-03/frame-000000.color.png", "seq-03/frame-000010.color.png"]
    path.write_text("seq-03/frame-000000.color.png\nframe-000010.png\n")
    with pytest.raises(SevenScenesFormatError, match=r"list_test\.txt:2"):
        sevenscenes.read_image_list(path)


def test_bad_split_line_names_file(tmp_path):
    (tmp_path / "TrainSplit.txt").write_text("sequence1\nsequenceX\n")
    with pytest.raises(SevenScenesFormatError, match=r"TrainSplit\.txt:2"):
        sevenscenes.read_split(tmp_path, "train")


def test_camera_from_config():
    assert sevenscenes.camera_from_config() == {
        "model": "PINHOLE", "width": 640, "height": 480, "params": [525.0, 525.0, 320.0, 240.0]}
    cam = sevenscenes.camera_from_config({"params": [585, 585, 320, 240]})
    assert cam["params"] == [585.0, 585.0, 320.0, 240.0] and cam["width"] == 640
    assert sevenscenes.DEFAULT_CAMERA["params"][0] == 525.0  # the default is not mutated


def test_read_pose_is_world_from_cam(scene):
    name = "seq-01/frame-000001.color.png"
    T = sevenscenes.read_pose(sevenscenes.pose_path(scene, name))
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6)
    # Camera centres are inside the stairwell's camera region (camera-to-world translation).
    assert 0.4 <= T[0, 3] <= 2.2 and 0.5 <= T[1, 3] <= 6.0 and 1.2 <= T[2, 3] <= 1.9
    inv = sevenscenes.invert_pose(T)
    np.testing.assert_allclose(inv @ T, np.eye(4), atol=1e-6)  # 8 significant digits on disk


@pytest.mark.parametrize("kind, match", [
    ("nan", "NaN"), ("scaled", "not a rotation"), ("reflection", "not a rotation"),
    ("shape", "4 rows of 4"), ("text", "numeric"), ("last_row", "last pose row"),
])
def test_bad_pose_names_file(tmp_path, kind, match):
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    path = tmp_path / f"frame-{kind}.pose.txt"
    if kind == "nan":
        T[0, 1] = np.nan
    elif kind == "scaled":
        T[:3, :3] *= 1.5
    elif kind == "reflection":
        T[0, 0] = -1
    elif kind == "last_row":
        T[3, 0] = 0.5
    _write_pose(path, T)
    if kind == "shape":
        path.write_text("1 0 0\n0 1 0\n0 0 1\n")
    elif kind == "text":
        path.write_text("1 0 0 0\n0 1 0 0\n0 0 one 0\n0 0 0 1\n")
    with pytest.raises(SevenScenesFormatError, match=match) as err:
        sevenscenes.read_pose(path)
    assert path.name in str(err.value)


def test_missing_pose_names_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="frame-000009.pose.txt"):
        sevenscenes.read_pose(tmp_path / "frame-000009.pose.txt")


def test_read_depth_from_frame(scene):
    name = "seq-02/frame-000000.color.png"
    raw = cv2.imread(str(sevenscenes.depth_path(scene, name)), cv2.IMREAD_UNCHANGED)
    depth = sevenscenes.read_depth(name, scene_root=scene, expected_size=(160, 120))
    assert depth.dtype == np.float32 and depth.shape == (120, 160)
    invalid = (raw == 0) | (raw == 65535)
    assert invalid.any()
    np.testing.assert_array_equal(np.isnan(depth), invalid)
    np.testing.assert_allclose(depth[~invalid], raw[~invalid] / 1000.0, rtol=1e-6)
    # The same file by path.
    np.testing.assert_array_equal(
        sevenscenes.read_depth(sevenscenes.depth_path(scene, name)), depth)


def test_read_rendered_depth_hloc_naming(tmp_path):
    name = "seq-01/frame-000042.color.png"
    path = sevenscenes.rendered_depth_path(tmp_path, name)
    assert path == tmp_path / "train" / "depth" / "seq01_frame-000042.pose.depth.tiff"
    path.parent.mkdir(parents=True)
    mm = np.full((6, 8), 1500, np.uint16)
    mm[0, 0] = 0
    assert cv2.imwrite(str(path), mm)
    depth = sevenscenes.read_depth(name, depth_root=tmp_path)
    assert np.isnan(depth[0, 0])
    np.testing.assert_allclose(depth[1:], 1.5)


def test_bad_depth_names_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="seq01_frame-000000.pose.depth.tiff"):
        sevenscenes.read_depth("seq-01/frame-000000.color.png", depth_root=tmp_path)
    with pytest.raises(FileNotFoundError, match="frame-000000.depth.png"):
        sevenscenes.read_depth("seq-01/frame-000000.color.png", scene_root=tmp_path)
    bad = tmp_path / "empty.depth.png"
    cv2.imwrite(str(bad), np.zeros((4, 4), np.uint16))
    with pytest.raises(SevenScenesFormatError, match="empty.depth.png.*no valid pixel"):
        sevenscenes.read_depth(bad)
    cv2.imwrite(str(bad), np.full((4, 4), 65535, np.uint16))
    with pytest.raises(SevenScenesFormatError, match="no valid pixel"):
        sevenscenes.read_depth(bad)
    small = tmp_path / "small.depth.png"
    cv2.imwrite(str(small), np.full((4, 6), 1000, np.uint16))
    with pytest.raises(SevenScenesFormatError, match="small.depth.png.*6x4, expected 640x480"):
        sevenscenes.read_depth(small, expected_size=(640, 480))
    garbage = tmp_path / "garbage.depth.png"
    garbage.write_bytes(b"not a png")
    with pytest.raises(SevenScenesFormatError, match="garbage.depth.png"):
        sevenscenes.read_depth(garbage)


def test_backproject_pixel_centres():
    cam = {"model": "PINHOLE", "width": 4, "height": 2, "params": [2.0, 2.0, 2.0, 1.0]}
    depth = np.full((2, 4), 2.0, np.float32)
    pts = sevenscenes.backproject(depth, cam)
    # Pixel (col 1, row 0) has its centre at (1.5, 0.5): x = (1.5 - 2) / 2 * 2, y = (0.5 - 1) / 2 * 2.
    np.testing.assert_allclose(pts[0, 1], [-0.5, -0.5, 2.0])
    T = np.eye(4)
    T[:3, 3] = [10, 0, 0]
    np.testing.assert_allclose(sevenscenes.backproject(depth, cam, T)[0, 1], [9.5, -0.5, 2.0])


def test_colmap_model_poses_match_pose_files(scene, tmp_path):
    """Write the frames' poses as a COLMAP text model; pycolmap reads back cam_from_world."""
    names = sevenscenes.list_frames(scene)
    poses = sevenscenes.read_poses(scene, names)
    cam = json.loads((scene / "synthetic.json").read_text())["camera"]
    model = tmp_path / "sfm"
    model.mkdir()
    (model / "cameras.txt").write_text(
        f"1 PINHOLE {cam['width']} {cam['height']} " + " ".join(map(str, cam["params"])) + "\n")
    lines = []
    for i, name in enumerate(names, start=1):
        cfw = sevenscenes.invert_pose(poses[name])
        q = inloc.rotmat_to_qvec(cfw[:3, :3])
        lines.append(f"{i} " + " ".join(f"{x:.12f}" for x in (*q, *cfw[:3, 3])) + f" 1 {name}\n\n")
    (model / "images.txt").write_text("".join(lines))
    (model / "points3D.txt").write_text("")
    colmap = sevenscenes.read_colmap_poses(model)
    assert sorted(colmap) == sorted(names)
    for name in names:
        np.testing.assert_allclose(colmap[name], sevenscenes.invert_pose(poses[name]), atol=1e-6)


def test_colmap_model_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_model"):
        sevenscenes.read_colmap_poses(tmp_path / "no_model")
