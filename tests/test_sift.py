"""The weight-free RootSIFT + wireframe front-end."""

import os
import select
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.models.sift import SIFTWireframe, root_sift
from gluestick_loc.utils.io import read_image, resize_max

DATA = Path(__file__).parent / "data"


def check_feature_dict(feats: dict, image_wh: tuple[int, int]) -> None:
    n = len(feats["keypoints"])
    nj = feats["num_junctions"]
    n_lines = len(feats["lines"])
    assert feats["keypoints"].shape == (n, 2) and feats["keypoints"].dtype == np.float32
    assert feats["scores"].shape == (n,) and feats["scores"].dtype == np.float32
    assert feats["descriptors"].shape == (128, n) and feats["descriptors"].dtype == np.float32
    assert isinstance(nj, int) and 0 <= nj <= min(n, 2 * n_lines)
    for key in ("lines", "orig_lines"):
        assert feats[key].shape == (n_lines, 2, 2) and feats[key].dtype == np.float32
    assert feats["line_scores"].shape == (n_lines,) and feats["line_scores"].dtype == np.float32
    assert feats["lines_junc_idx"].shape == (n_lines, 2) and feats["lines_junc_idx"].dtype == np.int64
    np.testing.assert_array_equal(feats["image_size"], image_wh)
    if n:
        np.testing.assert_allclose(np.linalg.norm(feats["descriptors"], axis=0), 1.0, atol=1e-5)
    if n_lines:
        assert feats["lines_junc_idx"].max() < nj
        # Junctions first: the snapped lines are made of the first num_junctions nodes.
        np.testing.assert_array_equal(feats["lines"], feats["keypoints"][:nj][feats["lines_junc_idx"]])
        assert feats["line_scores"].max() == pytest.approx(1.0, abs=1e-6)


@pytest.fixture(scope="module")
def photo():
    image = read_image(DATA / "gluestick_pair" / "img1.jpg")  # 1188 x 1600 (W x H)
    return cv2.resize(image, (297, 400), interpolation=cv2.INTER_AREA)


def test_photo_outputs(photo):
    extractor = SIFTWireframe({"max_num_keypoints": 500, "max_n_lines": 150})
    feats = extractor(photo)
    check_feature_dict(feats, (297, 400))
    nj = feats["num_junctions"]
    assert nj > 20 and len(feats["lines"]) > 20 and len(feats["keypoints"]) - nj > 100
    assert len(feats["keypoints"]) - nj <= 500
    # Plain keypoints: strongest SIFT responses first, none strictly within 4 px of an original endpoint.
    plain = feats["keypoints"][nj:]
    assert np.all(np.diff(feats["scores"][nj:]) <= 0)
    endpoints = feats["orig_lines"].reshape(-1, 2)
    assert np.linalg.norm(plain[:, None] - endpoints[None], axis=-1).min() >= 4.0
    # Deterministic.
    again = extractor(photo)
    for key, value in feats.items():
        np.testing.assert_array_equal(np.asarray(value), np.asarray(again[key]), err_msg=key)


def test_keypoints_in_hloc_convention():
    """Blobs drawn with pixel centres at integers are found at their centres (no +0.25 shift)."""
    h, w = 180, 240
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(0)
    centres = np.array([(40 + 50 * i + rng.uniform(-0.5, 0.5), 40 + 50 * j + rng.uniform(-0.5, 0.5))
                        for i in range(4) for j in range(3)])
    image = np.full((h, w), 40.0)
    for cx, cy in centres:
        image += 180 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 4.0 ** 2))
    image = np.clip(image, 0, 255).round().astype(np.uint8)
    kpts, _, _, _ = SIFTWireframe().detect(image)
    dist = np.linalg.norm(kpts[None] - centres[:, None], axis=-1)
    nearest = kpts[dist.argmin(1)]
    assert dist.min(1).max() < 1.0  # every blob found
    offset = (nearest - centres).mean(0)
    assert np.all(np.abs(offset) < 0.08), offset


def test_resize_max_maps_back(photo):
    conf = {"max_num_keypoints": 300, "max_n_lines": 80}
    feats = SIFTWireframe({**conf, "resize_max": 200})(photo)
    small, scale = resize_max(photo, 200)
    assert small.shape == (200, 148)
    direct = SIFTWireframe(conf)(small)
    check_feature_dict(feats, (297, 400))
    np.testing.assert_allclose(scale, [297 / 148, 400 / 200])
    for key in ("keypoints", "lines", "orig_lines"):
        np.testing.assert_allclose(feats[key], (direct[key] + 0.5) * scale - 0.5, atol=1e-4)


def test_synthetic_polygons():
    image = np.full((160, 200), 50, np.uint8)
    cv2.rectangle(image, (30, 30), (120, 110), 200, -1)
    cv2.fillPoly(image, [np.array([[130, 20], [190, 60], [150, 140]])], 120)
    image = cv2.GaussianBlur(image, (3, 3), 0)
    feats = SIFTWireframe()(image)
    check_feature_dict(feats, (200, 160))
    assert len(feats["lines"]) >= 6 and feats["num_junctions"] >= 4
    # The rectangle's four LSD edges are merged at its corners: some junctions join two lines.
    assert np.bincount(feats["lines_junc_idx"].reshape(-1)).max() >= 2


def test_no_line_image():
    rng = np.random.default_rng(0)
    blobs = cv2.GaussianBlur(rng.uniform(0, 255, (96, 128)).astype(np.float32), (0, 0), 2.5)
    image = np.clip((blobs - blobs.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    feats = SIFTWireframe({"min_length": 200})(image)  # no segment can be that long
    check_feature_dict(feats, (128, 96))
    assert feats["num_junctions"] == 0 and len(feats["lines"]) == 0 and len(feats["keypoints"]) > 0


def test_flat_image_has_no_keypoints():
    feats = SIFTWireframe()(np.full((64, 80), 100, np.uint8))
    check_feature_dict(feats, (80, 64))
    assert len(feats["keypoints"]) == 0 and len(feats["lines"]) == 0


def test_only_lines_no_keypoints():
    """Lines but no SIFT keypoints: nodes are the junctions only."""
    image = np.full((120, 160), 60, np.uint8)
    image[:, 80:] = 190  # one straight step edge; too clean for DoG extrema away from the border
    extractor = SIFTWireframe({"contrast_threshold": 10.0})  # suppress every SIFT keypoint
    feats = extractor(image)
    check_feature_dict(feats, (160, 120))
    assert len(feats["lines"]) >= 1 and len(feats["keypoints"]) == feats["num_junctions"]


def test_root_sift():
    desc = np.abs(np.random.default_rng(0).normal(size=(5, 128))).astype(np.float32)
    desc[2] = 0
    root = root_sift(desc)
    assert root.shape == (128, 5)
    np.testing.assert_allclose(np.linalg.norm(root, axis=0), 1.0, atol=1e-6)
    np.testing.assert_allclose(root[:, 0] ** 2, desc[0] / desc[0].sum(), rtol=1e-5)


def test_bad_input():
    extractor = SIFTWireframe()
    with pytest.raises(ValueError, match="uint8"):
        extractor(np.zeros((40, 40), np.float64))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        extractor(np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="empty"):
        extractor(np.zeros((40, 0), np.uint8))
    with pytest.raises(ValueError, match="Unknown key"):
        SIFTWireframe({"max_keypoints": 3})


def test_junction_size_only_changes_junction_descriptors(photo):
    a = SIFTWireframe({"max_num_keypoints": 200, "max_n_lines": 50})(photo)
    b = SIFTWireframe({"max_num_keypoints": 200, "max_n_lines": 50, "junction_size": 12.0})(photo)
    nj = a["num_junctions"]
    np.testing.assert_array_equal(a["keypoints"], b["keypoints"])
    np.testing.assert_array_equal(a["descriptors"][:, nj:], b["descriptors"][:, nj:])
    assert np.abs(a["descriptors"][:, :nj] - b["descriptors"][:, :nj]).max() > 0.1


@pytest.mark.parametrize("size", [(640, 480), (1600, 1200)])
def test_one_scale_space_gives_the_descriptors_of_two_passes(size):
    """detect() describes keypoints on the scale space it detected them on; the two-pass way
    (detect, keep the strongest, compute on a fresh scale space) is its oracle."""
    image = cv2.resize(read_image(DATA / "gluestick_pair" / "img1.jpg"), size, interpolation=cv2.INTER_AREA)
    ext = SIFTWireframe({"max_num_keypoints": 1000})
    kpts, scores, desc, _ = ext.detect(image)
    sift = cv2.SIFT_create(0, 3, 0.04, 10.0, 1.6, cv2.CV_32F, True)
    kps = sift.detect(image, None)
    a = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps], np.float32)
    order = np.lexsort((a[:, 3], a[:, 2], a[:, 1], a[:, 0], -a[:, 4]))[:1000]  # strongest first, ties fixed
    np.testing.assert_array_equal(kpts, a[order, :2])
    _, two_pass = sift.compute(image, [kps[i] for i in order])
    np.testing.assert_array_equal(desc, root_sift(two_pass))


def test_one_per_location_keeps_one_orientation_of_each_sift_point(photo):
    """SIFT gives a location with several orientation peaks one keypoint per peak (a fifth of
    them on photos); ``one_per_location`` keeps the first of each, descriptor unchanged."""
    every = SIFTWireframe({"max_num_keypoints": 0})
    one = SIFTWireframe({"max_num_keypoints": 0, "one_per_location": True})
    kp_all, _, desc_all, size_all = every.detect(photo)
    kp_one, _, desc_one, size_one = one.detect(photo)
    key_all = np.c_[kp_all, size_all]
    assert len(np.unique(key_all, axis=0)) < len(kp_all)  # the photo has such twins
    key_one = np.c_[kp_one, size_one]
    assert len(np.unique(key_one, axis=0)) == len(kp_one) == len(np.unique(key_all, axis=0))
    # each kept keypoint is the first (strongest, then by angle) of its location, same descriptor
    first = {}
    for i, k in enumerate(map(tuple, key_all)):
        first.setdefault(k, i)
    idx = np.array([first[tuple(k)] for k in key_one])
    np.testing.assert_array_equal(np.sort(idx), idx)  # order kept
    np.testing.assert_array_equal(desc_one, desc_all[:, idx])
    check_feature_dict(one(photo), (photo.shape[1], photo.shape[0]))


def _uncapped(conf: dict) -> SIFTWireframe:
    ext = SIFTWireframe(conf)
    ext.cap, ext.sift_capped = 0, ext.sift  # describe every detected keypoint, then cut
    return ext


@pytest.mark.parametrize("conf", [{"max_num_keypoints": 300}, {"max_num_keypoints": 300, "one_per_location": True},
                                  {"max_num_keypoints": 2048, "one_per_location": True}])
def test_describing_only_the_keypoints_that_can_be_kept_changes_nothing(conf):
    """OpenCV's nfeatures cap keeps every keypoint as strong as the cap-th, so the strongest
    max_num_keypoints (and, with one_per_location, their locations) are all among them."""
    image = cv2.resize(read_image(DATA / "sacre_coeur" / "03903474_1471484089.jpg"), (800, 515),
                       interpolation=cv2.INTER_AREA)
    capped = SIFTWireframe(conf)
    assert capped.cap >= conf["max_num_keypoints"]
    want = _uncapped(conf).detect(image)
    for got, ref in zip(capped.detect(image), want):
        np.testing.assert_array_equal(got, ref)
    # a cap so small that twins leave too few locations: all keypoints are described again
    capped.cap, capped.sift_capped = 10, capped._sift(10)
    for got, ref in zip(capped.detect(image), want):
        np.testing.assert_array_equal(got, ref)


def test_junctions_described_in_a_second_thread_give_the_sequential_features(photo, monkeypatch):
    from gluestick_loc.models import sift

    monkeypatch.setattr(sift, "overlap_enabled", lambda: True)  # as where torch may use 2 threads
    ext = SIFTWireframe({"max_num_keypoints": 500, "max_n_lines": 150})
    threaded = ext(photo)
    assert ext._thread is not None  # the second thread ran
    monkeypatch.setattr(sift, "overlap_enabled", lambda: False)  # one thread: lines first, then SIFT
    sequential = SIFTWireframe({"max_num_keypoints": 500, "max_n_lines": 150})(photo)
    assert threaded["num_junctions"] > 20
    for key, value in sequential.items():
        np.testing.assert_array_equal(np.asarray(threaded[key]), np.asarray(value), err_msg=key)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_an_extractor_used_after_a_fork_starts_its_own_junction_thread(photo, monkeypatch):
    from gluestick_loc.models import sift

    monkeypatch.setattr(sift, "overlap_enabled", lambda: True)
    ext = SIFTWireframe({"max_num_keypoints": 200, "max_n_lines": 50})
    want = ext(photo)  # the parent's thread exists now
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: the copied executor has no thread of its own
        try:
            ok = np.array_equal(ext(photo)["descriptors"], want["descriptors"])
            os.write(write, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(write)
    answered, _, _ = select.select([read], [], [], 60)
    if not answered:  # the work waited for a thread that only the parent has
        os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    assert answered and os.read(read, 1) == b"1"


def test_a_failed_detection_leaves_the_lsd_reply_to_its_thread(photo, monkeypatch):
    from gluestick_loc.models import sift

    monkeypatch.setattr(sift, "overlap_enabled", lambda: True)
    ext = SIFTWireframe({"max_num_keypoints": 200, "max_n_lines": 50})
    want = ext(photo)
    real = ext.detect

    def fails(image):
        raise RuntimeError("detector failed")

    ext.detect = fails
    with pytest.raises(RuntimeError, match="detector failed"):
        ext(photo[::-1].copy())  # another image's lines are being read when the detector fails
    ext.detect = real
    got = ext(photo)  # its own lines, not the failed call's
    for key, value in want.items():
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(value), err_msg=key)
