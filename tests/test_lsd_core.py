"""lsd_core: pytlsd's output, bit for bit, with the Gaussian sub-sampling done in numpy."""

import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import pytlsd

from gluestick_loc.models import lsd_core
from gluestick_loc.models.lsd import DEFAULT_SCALES
from gluestick_loc.utils.io import read_image

DATA = Path(__file__).parent / "data"
PHOTOS = [DATA / "gluestick_pair" / "img1.jpg", DATA / "sacre_coeur" / "03903474_1471484089.jpg"]


def test_the_direct_path_is_used_with_the_pinned_pytlsd():
    # The pinned wheel has a symbol table; without it every call would silently take the slow path.
    assert lsd_core.load() is not None, "lsd_core fell back to pytlsd.lsd (see the logged warning)"
    assert lsd_core.unavailable_reason() is None


@pytest.mark.parametrize("path", PHOTOS, ids=lambda p: p.name)
@pytest.mark.parametrize("width", [320, 640])
def test_segments_equal_pytlsd_at_every_default_scale(path, width):
    photo = read_image(path)
    image = cv2.resize(photo, (width, round(photo.shape[0] * width / photo.shape[1])), interpolation=cv2.INTER_AREA)
    for scale in DEFAULT_SCALES:
        want = pytlsd.lsd(image, scale=scale)
        got = lsd_core.lsd_segments(image, scale)
        assert got.dtype == np.float32 and got.shape == want.shape, scale
        np.testing.assert_array_equal(got, want, err_msg=f"scale {scale}")


def test_odd_sizes_and_an_upsampling_scale_equal_pytlsd():
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur((rng.random((61, 47)) > 0.5).astype(np.uint8) * 200, (5, 5), 1.5)
    for scale in (0.33, 0.9, 1.0, 1.5):
        np.testing.assert_array_equal(lsd_core.lsd_segments(image, scale), pytlsd.lsd(image, scale=scale))
    empty = np.full((40, 30), 128, np.uint8)  # no gradient: no segments, shape (0, 5)
    assert lsd_core.lsd_segments(empty, 0.5).shape == pytlsd.lsd(empty, scale=0.5).shape == (0, 5)


def test_gaussian_sample_shape_and_normalised_kernels():
    image = np.full((50, 70), 7.25)
    for scale in (0.3, 0.8, 1.0):
        out = lsd_core.gaussian_sample(image, scale)
        assert out.shape == (math.ceil(50 * scale), math.ceil(70 * scale))
        np.testing.assert_allclose(out, 7.25, rtol=1e-12)  # weights sum to one, edges mirrored
    ramp = np.tile(np.arange(70, dtype=np.float64), (50, 1))
    # a sample lies at x / scale in the source (pixel centres at integers), away from the mirrored edges
    np.testing.assert_allclose(lsd_core.gaussian_sample(ramp, 0.5)[12, 5:30], np.arange(5, 30) / 0.5, atol=1e-6)


def test_gaussian_sample_refuses_bad_input():
    with pytest.raises(ValueError, match="non-empty"):
        lsd_core.gaussian_sample(np.zeros((0, 5)), 0.5)
    with pytest.raises(ValueError, match="positive"):
        lsd_core.gaussian_sample(np.zeros((5, 5)), 0.0)


def test_symbol_lookup():
    offsets = lsd_core._symbol_offsets(pytlsd.__file__, [lsd_core._EXPORTED, "no_such_symbol"])
    assert set(offsets) == {lsd_core._EXPORTED}
    assert lsd_core._symbol_offsets(__file__, [lsd_core._EXPORTED]) == {}  # not an ELF file


def test_a_failed_self_check_falls_back_to_pytlsd(monkeypatch, caplog):
    lsd_core.load.cache_clear()
    try:
        monkeypatch.setattr(lsd_core, "gaussian_sample", lambda image, scale: np.zeros((3, 3)))
        assert lsd_core.load() is None
        assert "self-check differs" in caplog.text
        image = read_image(PHOTOS[1])[:200, :200]
        np.testing.assert_array_equal(lsd_core.lsd_segments(image, 0.5), pytlsd.lsd(image, scale=0.5))
    finally:
        lsd_core.load.cache_clear()


def test_environment_switch_forces_pytlsd():
    code = ("from gluestick_loc.models import lsd_core; "
            "print(lsd_core.load() is None, lsd_core.unavailable_reason())")
    env = {**os.environ, "GLUESTICK_LOC_LSD_DIRECT": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "GLUESTICK_LOC_LSD_DIRECT=0"]
