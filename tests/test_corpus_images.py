"""Decoding checks and the perceptual hash used to drop near-duplicates from the corpus."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gluestick_loc.training import corpus_images as ci


def photo_like(seed: int) -> np.ndarray:
    """A (240, 320, 3) uint8 image with smooth colour fields and sharp rectangles."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.uniform(0, 255, (6, 8, 3)).astype(np.float32), (320, 240), interpolation=cv2.INTER_CUBIC)
    for _ in range(5):
        x, y = (int(v) for v in rng.integers(0, 250, 2))
        cv2.rectangle(img, (x, y % 190), (x + 60, y % 190 + 45), rng.uniform(0, 255, 3).tolist(), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_a_reencoded_resized_copy_is_near_and_another_image_is_far():
    a = photo_like(0)
    copy = cv2.imdecode(cv2.imencode(".jpg", cv2.resize(a, (200, 150), interpolation=cv2.INTER_AREA),
                                     [cv2.IMWRITE_JPEG_QUALITY, 60])[1], cv2.IMREAD_COLOR)
    h = ci.phash(a)
    d = ci.hamming(h, np.array([ci.phash(copy)] + [ci.phash(photo_like(s)) for s in range(1, 30)], np.uint64))
    assert d[0] <= 4
    assert d[1:].min() > 12  # 64 bits: unrelated images differ in about half of them
    assert ci.parse_hash(ci.hash_hex(h)) == h


def test_greedy_removal_keeps_the_first_of_each_group():
    rng = np.random.default_rng(0)
    hashes = rng.integers(0, 2**63, 200, dtype=np.uint64)
    hashes[50] = hashes[3] ^ np.uint64(0b101)  # 2 bits from image 3
    hashes[120] = hashes[50] ^ np.uint64(1 << 40)  # 1 bit from image 50, 3 from image 3
    owner = ci.first_of_near_duplicates(hashes, threshold=3)
    assert owner[50] == 3 and owner[120] == 3
    expected = []  # the same greedy rule, bit by bit in Python
    kept: list[int] = []
    for i, h in enumerate(hashes.tolist()):
        close = [k for k in kept if bin(h ^ int(hashes[k])).count("1") <= 3]
        expected.append(close[0] if close else -1)
        if not close:
            kept.append(i)
    assert owner.tolist() == expected


def test_corrupt_files_are_refused_with_the_reason():
    good = cv2.imencode(".jpg", photo_like(1))[1].tobytes()
    assert ci.decode(good).size == (320, 240)
    with pytest.raises(ci.UndecodableImage, match="truncated JPEG"):
        ci.decode(good[: len(good) // 2])
    png = cv2.imencode(".png", photo_like(1))[1].tobytes()
    with pytest.raises(ci.UndecodableImage, match="truncated PNG"):
        ci.decode(png[:-40])
    with pytest.raises(ci.UndecodableImage, match="empty file"):
        ci.decode(b"")


def test_resize_bounds_the_longest_side_and_never_upscales():
    img = photo_like(2)
    assert ci.resize_bounded(img, 160).shape == (120, 160, 3)
    assert ci.resize_bounded(img, 1000) is img


def test_the_transparent_sky_of_a_panorama_strip_is_cut_off():
    strip = np.dstack([photo_like(3), np.full((240, 320), 255, np.uint8)])
    strip[:100, :, 3] = 0  # sky
    strip[100:104, 40:44, 3] = 0  # a few see-through pixels below the skyline
    png = cv2.imencode(".png", strip)[1].tobytes()
    img = ci.decode(png).bgr
    assert img.shape == (140, 320, 3)
    np.testing.assert_array_equal(img, strip[100:, :, :3])
    grey16 = (photo_like(4)[..., 0].astype(np.uint16) * 257)
    assert ci.decode(cv2.imencode(".png", grey16)[1].tobytes()).bgr.dtype == np.uint8
