"""Synthetic scenes: the ray-caster, the written layouts and the consistency of their ground truth."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.datasets import inloc, render, sevenscenes, synthetic

SCALE = 0.25  # 160x120 frames keep the miniature datasets to about a second each


@pytest.fixture(scope="module")
def room7(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen7")
    return synthetic.generate("7scenes", "room", out, seed=3, num_db=20, num_query=4, scale=SCALE)


@pytest.fixture(scope="module")
def stairs_inloc(tmp_path_factory):
    out = tmp_path_factory.mktemp("geninloc")
    return synthetic.generate("inloc", "stairs", out, seed=5, num_db=14, num_query=2, scale=SCALE)


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float64)


def _project(X: np.ndarray, cam_from_world: np.ndarray, f: float, cx: float, cy: float):
    """(N, 3) world points -> (N, 2) COLMAP pixel coordinates and (N,) camera z."""
    Xc = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    return f * Xc[:, :2] / Xc[:, 2:] + np.array([cx, cy]), Xc[:, 2]


# ----------------------------------------------------------------------------- ray-caster


def test_raycast_single_quad_analytic():
    scene = render.Scene()
    m = scene.add_material(render.Material.from_image(np.full((8, 8, 3), 0.5), tile=True))
    # A 2 x 1 m quad in the plane z = 3, from x = -1..1, y = 0..1.
    scene.add_quad((-1, 0, 3), (2, 0, 0), (0, 1, 0), m)
    dirs = np.array([[0.0, 0.5 / 3, 1.0], [0.5 / 3, 0.25 / 3, 1.0], [0.0, -0.1, 1.0], [0.0, 0.5, -1.0]])
    t, q, u, v = render.raycast(scene, np.zeros(3), dirs)
    np.testing.assert_allclose(t[:2], 3.0)
    np.testing.assert_allclose(u[:2], [0.5, 0.75])
    np.testing.assert_allclose(v[:2], [0.5, 0.25])
    assert list(q) == [0, 0, -1, -1]  # below the quad, and pointing away from it
    assert np.isinf(t[2:]).all()


def test_tiled_culling_matches_brute_force():
    spec = synthetic.build_scene("stairs", 0)
    T = spec.paths("db", 0, 5)[2]
    w, h, f = 96, 72, 78.75
    t_tiled, q_tiled, _, _ = render.raycast_view(spec.scene, T, w, h, f, f, w / 2, h / 2, tile=16)
    dirs = render.pixel_rays(w, h, f, f, w / 2, h / 2) @ T[:3, :3].T
    t_brute, q_brute, _, _ = render.raycast(spec.scene, T[:3, 3], dirs)
    np.testing.assert_array_equal(q_tiled.ravel(), q_brute)
    np.testing.assert_allclose(t_tiled.ravel(), t_brute)


def test_look_at_convention():
    T = render.look_at((1, 2, 3), (1, 5, 3))  # looking along +y, z up
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # optical axis
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)  # image right
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])


def test_stairs_is_less_textured_than_room():
    """The stairs scene must be hard for points: far less image gradient energy than the room."""
    def mean_grad(name):
        spec = synthetic.build_scene(name, 0)
        vals = []
        for T in spec.paths("db", 0, 4):
            img = render.render_view(spec.scene, T, 160, 120, 131.25, 131.25, 80, 60).rgb.mean(-1)
            gy, gx = np.gradient(img)
            vals.append(np.median(np.hypot(gx, gy)))
        return np.mean(vals)
    assert mean_grad("stairs") < 0.5 * mean_grad("room")


# ----------------------------------------------------------------------------- 7-Scenes layout


def test_7scenes_layout_files(room7):
    assert room7.name == "room"
    assert sevenscenes.read_split(room7, "train") == ["seq-01", "seq-02"]
    assert sevenscenes.read_split(room7, "test") == ["seq-03", "seq-04"]
    assert (room7 / "TrainSplit.txt").read_text() == "sequence1\nsequence2\n"
    train = sevenscenes.split_frames(room7, "train")
    test = sevenscenes.split_frames(room7, "test")
    assert len(train) == 20 and len(test) == 4
    assert train[0] == "seq-01/frame-000000.color.png"
    meta = json.loads((room7 / "synthetic.json").read_text())
    cam = sevenscenes.camera_from_config(meta["camera"])
    assert cam["params"] == [525 * SCALE, 525 * SCALE, 80.0, 60.0]
    for name in train + test:
        rgb = cv2.imread(str(room7 / name), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
        raw = cv2.imread(str(sevenscenes.depth_path(room7, name)), cv2.IMREAD_UNCHANGED)
        assert raw.shape == (120, 160) and raw.dtype == np.uint16
        assert (raw == 0).any()  # holes and depth edges
        assert (raw != 0).mean() > 0.5
        T = sevenscenes.read_pose(sevenscenes.pose_path(room7, name))
        assert 2.0 <= T[0, 3] <= 4.0 and 1.8 <= T[1, 3] <= 3.2 and 1.1 <= T[2, 3] <= 1.8
    # Tab-separated like the released pose files.
    first = sevenscenes.pose_path(room7, train[0]).read_text().splitlines()[0]
    assert first.count("\t") >= 3


def test_7scenes_writes_what_hlocs_pipeline_reads(room7):
    """hloc's 7-Scenes pipeline reads the model at 7scenes_sfm_triangulated/{scene}/triangulated
    (images by name with cam_from_world poses, cameras), its list_test.txt, and the rendered depth
    of the training frames as depth/7scenes_{scene}/train/depth/seq01_frame-000000.pose.depth.tiff."""
    import pycolmap

    out = room7.parent
    model = out / "7scenes_sfm_triangulated" / "room" / "triangulated"
    rec = pycolmap.Reconstruction(str(model))
    train, test = sevenscenes.split_frames(room7, "train"), sevenscenes.split_frames(room7, "test")
    assert sorted(img.name for img in rec.images.values()) == sorted(train + test)
    assert rec.num_points3D() > 0 and len(rec.cameras) == 1  # points: tests/test_colmap_points.py
    cam = rec.cameras[1]
    assert cam.model == pycolmap.CameraModelId.PINHOLE and (cam.width, cam.height) == (160, 120)
    np.testing.assert_allclose(cam.params, [525 * SCALE, 525 * SCALE, 80.0, 60.0])
    for img in rec.images.values():
        T = np.eye(4)
        T[:3] = img.cam_from_world().matrix()
        world_from_cam = sevenscenes.read_pose(sevenscenes.pose_path(room7, img.name))
        np.testing.assert_allclose(T @ world_from_cam, np.eye(4), atol=1e-6)
    assert (model / "list_test.txt").read_text().split("\n") == test + [""]
    depth_dir = out / "depth" / "7scenes_room" / "train" / "depth"
    assert sorted(p.name for p in depth_dir.iterdir()) == sorted(
        n.replace("seq-", "seq").replace("/", "_").replace(".color.png", ".pose.depth.tiff") for n in train)
    assert (depth_dir / "seq01_frame-000000.pose.depth.tiff").is_file()
    rendered = sevenscenes.read_depth(train[0], depth_root=out / "depth" / "7scenes_room")
    kinect = sevenscenes.read_depth(train[0], scene_root=room7)
    assert np.isfinite(rendered).mean() > np.isfinite(kinect).mean()  # dense: no holes
    both = np.isfinite(rendered) & np.isfinite(kinect)
    assert np.abs(rendered[both] - kinect[both]).max() <= 1e-3  # the same millimetres


def test_7scenes_depth_matches_direct_raycast(room7):
    """Depth back-projected with the pose lies on the scene surface seen through that pixel."""
    spec = synthetic.build_scene("room", 3)
    cam = synthetic.read_metadata(room7)["camera"]
    name = "seq-01/frame-000002.color.png"
    depth = sevenscenes.read_depth(name, scene_root=room7)
    T = sevenscenes.read_pose(sevenscenes.pose_path(room7, name))
    valid = np.isfinite(depth)
    X = sevenscenes.backproject(depth, cam, T)[valid]
    t, q, _, _ = render.raycast(spec.scene, T[:3, 3], X - T[:3, 3])
    # The hit of the ray towards X is X itself (t = 1) up to the millimetre quantisation.
    dist = np.linalg.norm(X - T[:3, 3], axis=1)
    np.testing.assert_array_less(np.abs(t - 1) * dist, 1.5e-3)
    assert (q >= 0).all()


def test_7scenes_depth_and_pose_consistent_across_frames(room7):
    """Re-project frame A's depth into frame B: the direct ray-cast from B agrees (where not
    occluded), B's depth agrees, and the colours agree (an image-based check)."""
    spec = synthetic.build_scene("room", 3)
    cam = json.loads((room7 / "synthetic.json").read_text())["camera"]
    f, _, cx, cy = cam["params"]
    # A query frame and the database frame looking most nearly the same way.
    a = sevenscenes.split_frames(room7, "test")[0]
    Ta = sevenscenes.read_pose(sevenscenes.pose_path(room7, a))
    db_poses = sevenscenes.read_poses(room7, sevenscenes.split_frames(room7, "train"))
    b = max(db_poses, key=lambda n: db_poses[n][:3, 2] @ Ta[:3, 2])
    Tb = db_poses[b]
    da = sevenscenes.read_depth(a, scene_root=room7)
    db = sevenscenes.read_depth(b, scene_root=room7)
    valid = np.isfinite(da)
    X = sevenscenes.backproject(da, cam, Ta)[valid]
    cols_a = _read_rgb(room7 / a)[valid]
    xy, z = _project(X, sevenscenes.invert_pose(Tb), f, cx, cy)
    inside = (z > 0) & (xy[:, 0] > 1) & (xy[:, 0] < 159) & (xy[:, 1] > 1) & (xy[:, 1] < 119)
    assert inside.mean() > 0.3  # the frames overlap
    X, xy, z, cols_a = X[inside], xy[inside], z[inside], cols_a[inside]

    t, _, _, _ = render.raycast(spec.scene, Tb[:3, 3], X - Tb[:3, 3])
    visible = np.abs(t - 1) < 0.01
    assert visible.mean() > 0.7

    col, row = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    d_b = db[row, col]
    ok = visible & np.isfinite(d_b)
    assert np.median(np.abs(d_b[ok] - z[ok])) < 0.02

    cols_b = cv2.remap(_read_rgb(room7 / b).astype(np.float32), (xy[:, 0] - 0.5).astype(np.float32)[None],
                       (xy[:, 1] - 0.5).astype(np.float32)[None], cv2.INTER_LINEAR)[0]
    ga, gb = cols_a[visible].mean(1), cols_b[visible].mean(1)
    assert np.corrcoef(ga, gb)[0, 1] > 0.8
    # A wrong pose convention (using world_from_cam as cam_from_world) would not correlate.
    xy_wrong, z_wrong = _project(X, Tb, f, cx, cy)
    assert not ((z_wrong > 0) & (np.abs(xy_wrong - xy).max(1) < 2)).mean() > 0.5


def test_generation_is_deterministic(tmp_path):
    def digest(root: Path) -> dict:
        return {p.relative_to(root).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}
    a = synthetic.generate("7scenes", "stairs", tmp_path / "a", seed=1, num_db=2, num_query=1, scale=0.15)
    b = synthetic.generate("7scenes", "stairs", tmp_path / "b", seed=1, num_db=2, num_query=1, scale=0.15)
    c = synthetic.generate("7scenes", "stairs", tmp_path / "c", seed=2, num_db=2, num_query=1, scale=0.15)
    da, db, dc = digest(a), digest(b), digest(c)
    assert len(da) == 3 * 3 + 3  # 3 frames x (color, depth, pose) + 2 splits + synthetic.json
    assert da == db
    differing = [k for k in da if da[k] != dc[k]]
    assert any(k.endswith(".color.png") for k in differing)


def test_inloc_generation_is_deterministic(tmp_path):
    def digest(root: Path) -> dict:
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    a = synthetic.generate("inloc", "room", tmp_path / "a", seed=1, num_db=2, num_query=1, scale=0.15)
    b = synthetic.generate("inloc", "room", tmp_path / "b", seed=1, num_db=2, num_query=1, scale=0.15)
    da = digest(a)
    assert len(da) == 2 * 2 + 1 + 1 + 1 + 1  # cutouts + mats, alignment, query, GT poses, metadata
    assert da == digest(b)
    # No creation time in the .mat header (it would differ between runs).
    mat = a / "database/cutouts/DUC1/000/DUC_cutout_000_0_0.jpg.mat"
    assert b"Created on" not in mat.read_bytes()[:116]


def test_bad_arguments():
    with pytest.raises(ValueError, match="scene"):
        synthetic.build_scene("kitchen", 0)
    with pytest.raises(ValueError, match="layout"):
        synthetic.generate("cambridge", "room", "unused")


# ----------------------------------------------------------------------------- InLoc layout


def test_inloc_layout_files(stairs_inloc):
    cutouts = inloc.list_cutouts(stairs_inloc)
    queries = inloc.list_queries(stairs_inloc)
    assert len(cutouts) == 14 and len(queries) == 2
    assert "database/cutouts/DUC2/000/DUC_cutout_000_0_0.jpg" in cutouts
    assert "database/cutouts/DUC2/001/DUC_cutout_001_30_0.jpg" in cutouts
    assert queries == ["query/iphone7/IMG_0801.JPG", "query/iphone7/IMG_0802.JPG"]
    lines = inloc.alignment_path(stairs_inloc, cutouts[0]).read_text().splitlines()
    assert lines[6].strip() == "P_after_GICP" and len(lines) == 11
    meta = json.loads((stairs_inloc / "synthetic.json").read_text())
    for name in cutouts:
        img = cv2.imread(str(stairs_inloc / name))
        xyz = inloc.read_xyz(inloc.xyz_path(stairs_inloc, name))
        assert xyz.shape == img.shape
        assert (img.shape[1], img.shape[0]) == (meta["cutout_camera"]["width"], meta["cutout_camera"]["height"])
        assert np.isnan(xyz).any() and np.isfinite(xyz).mean() > 0.5
    gt = inloc.read_poses(stairs_inloc / "query_poses_gt.txt")
    assert sorted(gt) == ["IMG_0801.JPG", "IMG_0802.JPG"]
    qimg = cv2.imread(str(stairs_inloc / queries[0]))
    cam = inloc.query_camera_from_image(stairs_inloc / queries[0])
    assert cam == meta["query_camera"]
    assert qimg.shape[:2] == (189, 252)


def test_inloc_xyzcut_consistent_with_alignment_and_cutout_camera(stairs_inloc):
    """World points of XYZcut lie on the scene, seen from the scan centre through their own pixel."""
    spec = synthetic.build_scene("stairs", 5)
    name = "database/cutouts/DUC2/000/DUC_cutout_000_90_0.jpg"
    P = inloc.read_alignment(inloc.alignment_path(stairs_inloc, name))
    Xw = inloc.cutout_world_points(stairs_inloc, name)
    ok = np.isfinite(Xw).all(-1)
    t, _, _, _ = render.raycast(spec.scene, P[:3, 3], Xw[ok] - P[:3, 3])
    np.testing.assert_allclose(t, 1.0, atol=1e-4)
    # Pixel (i, j) of a cutout sees its XYZcut point: yaw 90 looks along scan +y.
    cam = inloc.cutout_camera(*Xw.shape[1::-1])
    f, _, cx, cy = cam["params"]
    xyz = inloc.read_xyz(inloc.xyz_path(stairs_inloc, name))
    scan_from_cam = render.look_at(np.zeros(3), (0.0, 1.0, 0.0))
    xy, z = _project(xyz[ok], np.linalg.inv(scan_from_cam), f, cx, cy)
    jj, ii = np.meshgrid(np.arange(xyz.shape[1]) + 0.5, np.arange(xyz.shape[0]) + 0.5)
    np.testing.assert_allclose(xy, np.stack([jj[ok], ii[ok]], -1), atol=1e-3)


def test_inloc_query_gt_consistent_with_cutouts(stairs_inloc):
    """Cutout points projected into a query with its ground-truth pose land on the same colours."""
    spec = synthetic.build_scene("stairs", 5)
    gt = inloc.read_poses(stairs_inloc / "query_poses_gt.txt")
    qname = "query/iphone7/IMG_0801.JPG"
    cam_from_world = gt["IMG_0801.JPG"]
    f, cx, cy = inloc.query_camera_from_image(stairs_inloc / qname)["params"]
    qimg = _read_rgb(stairs_inloc / qname).astype(np.float32)
    h, w = qimg.shape[:2]
    centre = sevenscenes.invert_pose(cam_from_world)[:3, 3]
    best = 0
    for name in inloc.list_cutouts(stairs_inloc):
        Xw = inloc.cutout_world_points(stairs_inloc, name)
        cols = _read_rgb(stairs_inloc / name)
        ok = np.isfinite(Xw).all(-1)
        X, c = Xw[ok], cols[ok]
        xy, z = _project(X, cam_from_world, f, cx, cy)
        inside = (z > 0.1) & (xy[:, 0] > 1) & (xy[:, 0] < w - 1) & (xy[:, 1] > 1) & (xy[:, 1] < h - 1)
        if inside.sum() < 200:
            continue
        t, _, _, _ = render.raycast(spec.scene, centre, X[inside] - centre)
        vis = np.abs(t - 1) < 0.01
        if vis.sum() < 200:
            continue
        xy = xy[inside][vis].astype(np.float32)
        cq = cv2.remap(qimg, xy[:, 0][None] - 0.5, xy[:, 1][None] - 0.5, cv2.INTER_LINEAR)[0]
        best = max(best, np.corrcoef(c[inside][vis].mean(1), cq.mean(1))[0, 1])
    assert best > 0.8


def test_ensure_dataset_generates_what_is_absent_and_keeps_what_is_there(tmp_path):
    gen = {"scenes": ["stairs"], "seed": 1, "num_db": 2, "num_query": 1, "scale": 0.15}
    root = synthetic.ensure_dataset(tmp_path / "d", "sevenscenes", gen, name="mini")
    assert root == tmp_path / "d" and (root / "stairs" / "synthetic.json").is_file()
    stamp = (root / "stairs" / "synthetic.json").stat().st_mtime_ns
    assert synthetic.ensure_dataset(tmp_path / "d", "sevenscenes", gen) == root
    assert (root / "stairs" / "synthetic.json").stat().st_mtime_ns == stamp  # not generated again
    with pytest.raises(FileNotFoundError, match="Dataset mini not found: .*absent"):
        synthetic.ensure_dataset(tmp_path / "absent", "sevenscenes", None, name="mini")


def test_a_generation_stopped_half_way_is_redone_not_trusted(tmp_path, monkeypatch):
    gen = {"scenes": ["stairs"], "seed": 1, "num_db": 2, "num_query": 1, "scale": 0.15}
    real = synthetic.render.render_view
    calls = {"n": 0}

    def dies_on_the_second_frame(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # the run is stopped while writing frames
        return real(*args, **kwargs)

    monkeypatch.setattr(synthetic.render, "render_view", dies_on_the_second_frame)
    with pytest.raises(KeyboardInterrupt):
        synthetic.ensure_dataset(tmp_path / "d", "sevenscenes", gen)
    scene = tmp_path / "d" / "stairs"
    assert (scene / synthetic.INCOMPLETE).exists() and not (scene / "TestSplit.txt").exists()
    monkeypatch.setattr(synthetic.render, "render_view", real)
    synthetic.ensure_dataset(tmp_path / "d", "sevenscenes", gen)  # the rerun
    assert not (scene / synthetic.INCOMPLETE).exists()
    assert (scene / "TestSplit.txt").is_file() and (scene / "synthetic.json").is_file()
    assert len(list(scene.glob("seq-*/frame-*.color.png"))) == 3


def test_generating_again_replaces_an_earlier_generation_and_refuses_other_folders(tmp_path):
    first = synthetic.generate("7scenes", "stairs", tmp_path, seed=1, num_db=4, num_query=2, scale=0.15)
    again = synthetic.generate("7scenes", "stairs", tmp_path, seed=1, num_db=2, num_query=1, scale=0.15)
    assert again == first and len(sevenscenes.list_frames(again)) == 3  # none of the 6 earlier frames stays
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("not a dataset")
    with pytest.raises(FileExistsError, match="holds no generated dataset"):
        synthetic.generate("inloc", "room", mine, seed=1, num_db=2, num_query=1, scale=0.15)
    assert (mine / "notes.txt").read_text() == "not a dataset"
