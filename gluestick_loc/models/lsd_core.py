"""pytlsd's line segment detector with its Gaussian sub-sampling done in numpy.

``pytlsd.lsd(image, scale=s)`` first sub-samples the image by ``s`` with LSD's Gaussian
sampler, whose C loops walk the image column by column: on a 640x480 photo that sampler
takes most of a call (about 60 of 70 ms at s = 0.3). :func:`lsd_segments` gives the same
float32 array, bit for bit, in a fraction of the time:

1. :func:`gaussian_sample` is that sampler in numpy, with the same kernels, boundary rule
   and order of summation, so every sample is the same double;
2. pytlsd's own ``LineSegmentDetection`` runs on the sub-sampled image at scale 1 (where it
   uses the image as given) and returns its doubles;
3. the endpoints are divided by ``s`` in double and rounded to float32, as pytlsd does.

Step 2 calls a function that pytlsd's module does not export: its address is the module's
load address plus the offset that the shared object's ELF symbol table gives for it. The
path is used only where that table names the function with the expected signature and a
self-check on a synthetic image equals ``pytlsd.lsd`` at every default scale; everywhere
else (a stripped build, another platform, another pytlsd) :func:`lsd_segments` is
``pytlsd.lsd`` itself. ``GLUESTICK_LOC_LSD_DIRECT=0`` forces that fallback.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
import os
import struct
from typing import Callable

import numpy as np
import pytlsd

logger = logging.getLogger(__name__)

# pytlsd's fixed parameters (its Python binding): gradient quantisation, angle tolerance in
# degrees, detection threshold log10(1/NFA), density threshold, number of pseudo-ordering bins.
_QUANT, _ANG_TH, _LOG_EPS, _DENSITY_TH, _N_BINS = 2.0, 22.5, 0.0, 0.0, 1024
SIGMA_SCALE = 0.6  # pytlsd's default: sigma = SIGMA_SCALE / scale below scale 1
# The reference front-end's multi-scale retry (:func:`gluestick_loc.models.lsd.run_lsd_multiscale`);
# the self-check covers each of them.
DEFAULT_SCALES: tuple[float, ...] = (0.3, 0.4, 0.5, 0.7, 0.8, 1.0)

# double *LineSegmentDetection(int *n_out, double *img, int X, int Y, double scale,
#     double sigma_scale, double quant, double ang_th, double log_eps, double density_th,
#     int n_bins, bool grad_nfa, double *modgrad, double *angles, int **reg_img, int *reg_x, int *reg_y)
_SYMBOL = "_Z20LineSegmentDetectionPiPdiiddddddibS0_S0_PS_S_S_"
_EXPORTED = "PyInit_pytlsd"  # an exported symbol of the same module: gives its load address
_P = ctypes.c_void_p
_PROTOTYPE = ctypes.CFUNCTYPE(_P, ctypes.POINTER(ctypes.c_int), _P, ctypes.c_int, ctypes.c_int,
                              *[ctypes.c_double] * 6, ctypes.c_int, ctypes.c_bool, _P, _P, _P, _P, _P)


def _kernels(n_out: int, size: int, scale: float, sigma_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """LSD's 1-D sampling kernels: weights (n_out, n) and source indices (n_out, n) int64.

    Output sample x lies at x / scale in the source (pixel centres at integers); the kernel is
    a Gaussian centred there, cut at 3 decimal orders of magnitude and normalised to sum 1.
    Sources outside [0, size) are mirrored (period 2 * size, the edge pixel repeated)."""
    sigma = sigma_scale / scale if scale < 1.0 else sigma_scale
    h = int(math.ceil(sigma * math.sqrt(2.0 * 3.0 * math.log(10.0))))
    n = 1 + 2 * h
    pos = np.arange(n_out, dtype=np.float64) / scale
    centre = np.floor(pos + 0.5)
    offset = (float(h) + pos) - centre  # where the kernel's centre lies among its n taps
    val = (np.arange(n, dtype=np.float64)[None, :] - offset[:, None]) / sigma
    arg = (-0.5 * val) * val
    # libm's exp, as the C code: numpy's vectorised exp may differ in the last bit
    weights = np.fromiter(map(math.exp, arg.ravel().tolist()), np.float64, arg.size).reshape(n_out, n)
    total = np.zeros(n_out)
    for i in range(n):  # summed tap by tap, as the C loop
        total = total + weights[:, i]
    weights = weights / total[:, None]
    idx = (centre.astype(np.int64)[:, None] - h + np.arange(n)[None, :]) % (2 * size)
    idx = np.where(idx >= size, 2 * size - 1 - idx, idx)
    return weights, idx


def gaussian_sample(image: np.ndarray, scale: float, sigma_scale: float = SIGMA_SCALE,
                    block: int = 64) -> np.ndarray:
    """LSD's Gaussian sub-sampling of an image (H, W) (uint8 or float, taken as float64) to a
    float64 (ceil(H * scale), ceil(W * scale)) image.

    Separable: first along x, then along y, each output sample the kernel-weighted sum of its
    taps in tap order, so that the result equals the C implementation's to the last bit. The x
    pass runs on ``block`` image rows at a time, which keeps its operands in cache.
    """
    image = np.asarray(image)
    if image.ndim != 2 or image.size == 0:
        raise ValueError(f"gaussian_sample expects a non-empty (H, W) image, got shape {image.shape}")
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    h, w = image.shape
    out_w, out_h = int(math.ceil(w * scale)), int(math.ceil(h * scale))
    kx, jx = _kernels(out_w, w, scale, sigma_scale)
    src = np.ascontiguousarray(image.T)  # (W, H), before the conversion: each tap gathers rows
    aux = np.zeros((out_w, h))
    for r0 in range(0, h, block):
        rows = src[:, r0:r0 + block].astype(np.float64)
        acc = aux[:, r0:r0 + block]
        tmp = np.empty_like(acc)
        for i in range(kx.shape[1]):
            np.multiply(rows[jx[:, i]], kx[:, i, None], out=tmp)
            acc += tmp
    src = np.ascontiguousarray(aux.T)  # (H, out_w)
    ky, jy = _kernels(out_h, h, scale, sigma_scale)
    out = np.zeros((out_h, out_w))
    tmp = np.empty_like(out)
    for i in range(ky.shape[1]):
        np.multiply(src[jy[:, i]], ky[:, i, None], out=tmp)
        out += tmp
    return out


def _symbol_offsets(path: str, names: list[str]) -> dict[str, int]:
    """Offsets from the load address (st_value) of ``names`` in a 64-bit little-endian ELF
    shared object's symbol tables (.symtab and .dynsym); names not found are left out."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        return {}
    if struct.unpack_from("<H", data, 0x10)[0] != 3:  # ET_DYN: st_value is relative to the load address
        return {}
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + k * shentsize) for k in range(shnum)]
    sym_dtype = np.dtype([("name", "<u4"), ("info", "u1"), ("other", "u1"), ("shndx", "<u2"),
                          ("value", "<u8"), ("size", "<u8")])
    found: dict[str, int] = {}
    for _, sh_type, _, _, offset, size, link, _, _, _ in sections:
        if sh_type not in (2, 11):  # SHT_SYMTAB, SHT_DYNSYM
            continue
        str_off, str_size = sections[link][4], sections[link][5]
        strtab = data[str_off:str_off + str_size]
        symbols = np.frombuffer(data, sym_dtype, size // sym_dtype.itemsize, offset)
        for name in names:
            at = strtab.find(b"\0" + name.encode() + b"\0")
            if name in found or at < 0:
                continue
            hit = symbols["value"][(symbols["name"] == at + 1) & (symbols["shndx"] != 0)]
            if len(hit):
                found[name] = int(hit[0])
    return found


def _direct_call() -> Callable[[np.ndarray], np.ndarray]:
    """pytlsd's LineSegmentDetection at scale 1 as a function of a float64 image (H, W):
    returns its (n, 7) doubles (x1, y1, x2, y2, width, p, log NFA). Raises RuntimeError
    when the function cannot be found."""
    path = pytlsd.__file__
    offsets = _symbol_offsets(path, [_SYMBOL, _EXPORTED])
    if set(offsets) != {_SYMBOL, _EXPORTED}:
        raise RuntimeError(f"{path} has no symbol table entry for LineSegmentDetection with the expected signature")
    module = ctypes.CDLL(path)  # the module Python already loaded: same handle, same code
    base = ctypes.cast(getattr(module, _EXPORTED), ctypes.c_void_p).value - offsets[_EXPORTED]
    detect = _PROTOTYPE(base + offsets[_SYMBOL])
    free = ctypes.CDLL(None).free
    free.argtypes, free.restype = [_P], None

    def run(image: np.ndarray) -> np.ndarray:
        image = np.ascontiguousarray(image, dtype=np.float64)
        count = ctypes.c_int(0)
        # At scale 1 the sampler's output is discarded (LSD reads the image as given), so the
        # smallest sigma keeps that wasted pass short; sigma_scale is used nowhere else.
        ptr = detect(ctypes.byref(count), image.ctypes.data, image.shape[1], image.shape[0], 1.0, 1e-3,
                     _QUANT, _ANG_TH, _LOG_EPS, _DENSITY_TH, _N_BINS, False, None, None, None, None, None)
        try:
            if count.value == 0:
                return np.zeros((0, 7))
            values = ctypes.cast(ptr, ctypes.POINTER(ctypes.c_double))
            return np.ctypeslib.as_array(values, shape=(count.value, 7)).copy()
        finally:
            free(ptr)

    return run


def _segments_from_raw(raw: np.ndarray, scale: float) -> np.ndarray:
    """(n, 7) doubles at the sub-sampled resolution -> pytlsd.lsd's (n, 5) float32 output:
    endpoints divided by the scale in double (LSD's own step), then angle precision p."""
    xy = raw[:, :4] / scale if scale != 1.0 else raw[:, :4]
    return np.concatenate([xy, raw[:, 5:6]], axis=1).astype(np.float32)


def _self_check_image() -> np.ndarray:
    """A small uint8 image with lines at several angles, edges at the border and noise."""
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:97, 0:131].astype(np.float64)
    image = 90 + 60 * (xx + 0.4 * yy > 70) + 50 * (np.abs(yy - 0.3 * xx - 30) < 4) + 40 * (yy > 80)
    image[10:40, 95:125] = 230
    return np.clip(image + rng.normal(0, 6, image.shape), 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=1)
def load() -> Callable[[np.ndarray], np.ndarray] | None:
    """The direct detector, or None (with one logged reason) where only pytlsd.lsd is used."""
    if os.environ.get("GLUESTICK_LOC_LSD_DIRECT", "1") == "0":
        return None
    try:
        run = _direct_call()
        image = _self_check_image()
        for scale in DEFAULT_SCALES:  # 6 to 14 segments at each
            sampled = image.astype(np.float64) if scale == 1.0 else gaussian_sample(image, scale)
            got = _segments_from_raw(run(sampled), scale)
            want = np.asarray(pytlsd.lsd(image, scale=scale), np.float32).reshape(-1, 5)
            if got.shape != want.shape or not np.array_equal(got, want):
                raise RuntimeError(f"self-check differs from pytlsd.lsd at scale {scale}")
        return run
    except (OSError, RuntimeError, AttributeError, ValueError, struct.error) as err:
        logger.warning("LSD runs through pytlsd.lsd, with its slower sub-sampling: %s", err)
        return None


def unavailable_reason() -> str | None:
    """Why :func:`lsd_segments` falls back to pytlsd.lsd, or None where it does not."""
    if os.environ.get("GLUESTICK_LOC_LSD_DIRECT", "1") == "0":
        return "GLUESTICK_LOC_LSD_DIRECT=0"
    return None if load() is not None else "the direct call failed its checks (see the log)"


def lsd_segments(image_u8: np.ndarray, scale: float) -> np.ndarray:
    """``pytlsd.lsd(image_u8, scale=scale)``, bit for bit: (n, 5) float32 rows (x1, y1, x2, y2,
    angle precision p) in full-resolution pixels (pixel centres at integers)."""
    run = load()
    if run is None:
        return np.asarray(pytlsd.lsd(image_u8, scale=float(scale)), np.float32).reshape(-1, 5)
    scale = float(scale)
    sampled = np.asarray(image_u8, np.float64) if scale == 1.0 else gaussian_sample(image_u8, scale)
    return _segments_from_raw(run(sampled), scale)
