"""InLoc loader: naming of the real pairs file, alignment and XYZcut files, cameras, pose files."""

import re
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from gluestick_loc.datasets import inloc, synthetic
from gluestick_loc.datasets.inloc import InLocFormatError
from gluestick_loc.datasets.pairs import pairs_by_query, parse_pairs

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("inloc_room")
    return synthetic.generate("inloc", "room", out, seed=2, num_db=3, num_query=1, scale=0.2)


def _random_rotation(rng):
    q = rng.normal(size=4)
    return inloc.qvec_to_rotmat(q)


def test_real_pairs_names_map_onto_the_layout():
    pairs = parse_pairs(DATA / "pairs-query-netvlad40.txt")
    queries = list(pairs_by_query(pairs))
    assert len(queries) == 356
    assert all(re.fullmatch(r"query/iphone7/IMG_\d{4}\.JPG", q) and inloc.is_query_name(q) for q in queries)
    dbs = sorted({r for _, r in pairs})
    parsed = [inloc.parse_cutout_name(r) for r in dbs]
    assert all(c.name == r for c, r in zip(parsed, dbs))  # the naming round-trips
    assert {c.floor for c in parsed} <= {"DUC1", "DUC2"}
    assert {c.building for c in parsed} == {"DUC"}
    assert {c.yaw for c in parsed} <= set(range(0, 360, 30))
    first = "database/cutouts/DUC1/024/DUC_cutout_024_0_0.jpg"
    c = inloc.parse_cutout_name(first)
    assert (c.floor, c.scan, c.yaw, c.pitch) == ("DUC1", "024", 0, 0)
    root = Path("inloc")
    assert inloc.alignment_path(root, first) == root / "database/alignments/DUC1/transformations/DUC_trans_024.txt"
    assert inloc.xyz_path(root, first) == root / "database/cutouts/DUC1/024/DUC_cutout_024_0_0.jpg.mat"


@pytest.mark.parametrize("name", [
    "DUC_cutout_024_0_0.jpg",  # no floor/scan folders
    "database/cutouts/DUC1/024/DUC_cutout_024_0.jpg",  # no pitch
    "database/cutouts/DUC1/022/DUC_cutout_024_0_0.jpg",  # scan id differs from its folder
])
def test_bad_cutout_names(name):
    with pytest.raises(ValueError, match="cutout"):
        inloc.parse_cutout_name(name)


def _alignment_text(P_before, P_after):
    rows = lambda P: "".join(" ".join(f"{x:.8f}" for x in r) + "\n" for r in P)  # noqa: E731
    return "header before\n" + rows(P_before) + "\nheader after\n" + rows(P_after)


def test_read_alignment_takes_lines_8_to_11(tmp_path):
    rng = np.random.default_rng(0)
    P_after = np.eye(4)
    P_after[:3, :3] = _random_rotation(rng)
    P_after[:3, 3] = [3.0, -2.0, 1.5]
    P_before = np.eye(4)
    path = tmp_path / "DUC_trans_024.txt"
    path.write_text(_alignment_text(P_before, P_after))
    np.testing.assert_allclose(inloc.read_alignment(path), P_after, atol=1e-8)
    # World points are P applied to scan points.
    xyz = np.array([[[1.0, 0.0, 0.0], [np.nan, np.nan, np.nan]]])
    world = inloc.transform_points(P_after, xyz)
    np.testing.assert_allclose(world[0, 0], P_after[:3, 0] + P_after[:3, 3])
    assert np.isnan(world[0, 1]).all()


def test_bad_alignment_names_file(tmp_path):
    short = tmp_path / "DUC_trans_001.txt"
    short.write_text("header\n1 0 0 0\n0 1 0 0\n")
    with pytest.raises(InLocFormatError, match="DUC_trans_001.txt.*lines 8-11"):
        inloc.read_alignment(short)
    text = tmp_path / "DUC_trans_002.txt"
    text.write_text(_alignment_text(np.eye(4), np.eye(4)).replace("0.00000000", "zero", 1 + 16))
    with pytest.raises(InLocFormatError, match="DUC_trans_002.txt"):
        inloc.read_alignment(text)
    with pytest.raises(FileNotFoundError, match="DUC_trans_003.txt"):
        inloc.read_alignment(tmp_path / "DUC_trans_003.txt")


def test_read_xyz_and_errors(tmp_path):
    good = tmp_path / "DUC_cutout_000_0_0.jpg.mat"
    xyz = np.random.default_rng(0).normal(size=(3, 4, 3)).astype(np.float32)
    xyz[0, 0] = np.nan
    scipy.io.savemat(good, {"XYZcut": xyz})
    out = inloc.read_xyz(good)
    assert out.shape == (3, 4, 3)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(xyz))

    no_var = tmp_path / "DUC_cutout_000_30_0.jpg.mat"
    scipy.io.savemat(no_var, {"RGBcut": xyz})
    with pytest.raises(InLocFormatError, match="DUC_cutout_000_30_0.jpg.mat has no 'XYZcut'"):
        inloc.read_xyz(no_var)
    flat = tmp_path / "DUC_cutout_000_60_0.jpg.mat"
    scipy.io.savemat(flat, {"XYZcut": np.zeros((3, 4))})
    with pytest.raises(InLocFormatError, match="DUC_cutout_000_60_0.jpg.mat.*expected \\(H, W, 3\\)"):
        inloc.read_xyz(flat)
    corrupt = tmp_path / "DUC_cutout_000_90_0.jpg.mat"
    corrupt.write_bytes(b"MATLAB garbage")
    with pytest.raises(InLocFormatError, match="DUC_cutout_000_90_0.jpg.mat"):
        inloc.read_xyz(corrupt)
    with pytest.raises(FileNotFoundError, match="missing.jpg.mat"):
        inloc.read_xyz(tmp_path / "missing.jpg.mat")


def test_cameras():
    full = inloc.query_camera(4032, 3024)
    assert full["model"] == "SIMPLE_PINHOLE"
    np.testing.assert_allclose(full["params"], [4032 * 28 / 36, 2016, 1512])
    small = inloc.query_camera(1008, 756)
    np.testing.assert_allclose(small["params"], [4032 * 28 / 36 / 4, 504, 378])
    portrait = inloc.query_camera(756, 1008)
    np.testing.assert_allclose(portrait["params"], [4032 * 28 / 36 / 4, 378, 504])
    cut = inloc.cutout_camera()
    assert (cut["width"], cut["height"]) == (1600, 1200)
    np.testing.assert_allclose(cut["params"], [800 / np.tan(np.pi / 6)] * 2 + [800, 600])


def test_query_camera_follows_exif_orientation(tmp_path):
    """A phone photo stored landscape with EXIF orientation 6 is portrait to the features, so its
    camera must be portrait too (a landscape camera put the error of such a query at 23 cm)."""
    import struct

    import cv2

    from gluestick_loc.utils.io import read_image

    ok, buf = cv2.imencode(".jpg", np.zeros((756, 1008), np.uint8))  # stored 1008 x 756
    tiff = b"II*\x00" + struct.pack("<IH", 8, 1) + struct.pack("<HHIHH", 0x0112, 3, 1, 6, 0) + b"\x00" * 4
    app1 = b"Exif\x00\x00" + tiff
    data = buf.tobytes()
    (tmp_path / "query.jpg").write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:])
    h, w = read_image(tmp_path / "query.jpg").shape
    cam = inloc.query_camera_from_image(tmp_path / "query.jpg")
    assert (w, h) == (756, 1008) and (cam["width"], cam["height"]) == (w, h)
    np.testing.assert_allclose(cam["params"], inloc.query_camera(756, 1008)["params"])


def test_quaternion_conventions():
    # 90 degrees about z: x -> y.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(inloc.qvec_to_rotmat(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(inloc.rotmat_to_qvec(inloc.qvec_to_rotmat(q)), q, atol=1e-12)
    rng = np.random.default_rng(1)
    rotations = [_random_rotation(rng) for _ in range(50)]
    rotations.append(np.diag([1.0, -1.0, -1.0]))  # 180 degrees about x
    for R in rotations:
        q = inloc.rotmat_to_qvec(R)
        assert q[0] >= 0
        np.testing.assert_allclose(inloc.qvec_to_rotmat(q), R, atol=1e-9)


def test_pose_file_roundtrip_and_errors(tmp_path):
    rng = np.random.default_rng(2)
    poses = {}
    for name in ["IMG_0801.JPG", "IMG_0733.JPG"]:
        T = np.eye(4)
        T[:3, :3] = _random_rotation(rng)
        T[:3, 3] = rng.normal(size=3)
        poses[name] = T
    path = inloc.write_poses(tmp_path / "poses.txt", poses)
    fields = path.read_text().splitlines()[0].split()
    assert fields[0] == "IMG_0801.JPG" and len(fields) == 8
    back = inloc.read_poses(path)
    assert list(back) == list(poses)
    for name in poses:
        np.testing.assert_allclose(back[name], poses[name], atol=1e-8)
    bad = tmp_path / "bad_poses.txt"
    bad.write_text("# comment\nIMG_0801.JPG 1 0 0 0 1 2 3\nIMG_0802.JPG 1 0 0 1 2 3\n")
    with pytest.raises(ValueError, match=r"bad_poses\.txt:3"):
        inloc.read_poses(bad)
    bad.write_text("IMG_0802.JPG 1 0 0 0 nan 2 3\n")
    with pytest.raises(ValueError, match=r"bad_poses\.txt:1"):
        inloc.read_poses(bad)


def test_listing_and_world_points_on_synthetic(room):
    cutouts = inloc.list_cutouts(room)
    assert cutouts == [f"database/cutouts/DUC1/000/DUC_cutout_000_{y}_0.jpg" for y in (0, 30, 60)]
    assert inloc.list_queries(room) == ["query/iphone7/IMG_0801.JPG"]
    P = inloc.read_alignment(inloc.alignment_path(room, cutouts[1]))
    xyz = inloc.read_xyz(inloc.xyz_path(room, cutouts[1]))
    world = inloc.cutout_world_points(room, cutouts[1])
    ok = np.isfinite(xyz).all(-1)
    np.testing.assert_allclose(world[ok], xyz[ok] @ P[:3, :3].T + P[:3, 3])
    # All room points lie inside the 6 x 5 x 2.8 m room in the world frame, not in the scan frame.
    assert (world[ok].min(0) > -0.01).all() and (world[ok].max(0) < [6.01, 5.01, 2.81]).all()
    assert np.abs(xyz[ok]).max() < 7
    with pytest.raises(FileNotFoundError, match="cutouts"):
        inloc.list_cutouts(room / "nowhere")
