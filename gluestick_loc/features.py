"""The on-disk and in-memory layout of per-image features (hloc's, plus lines).

A FeatureDict holds, for one image (coordinates in pixels of the ORIGINAL image, pixel
centres at integer coordinates as in hloc; add 0.5 for COLMAP/pycolmap):

=================  ==============  ===================================================
keypoints          float32 (N, 2)  (x, y) of all nodes: junctions first, then points
scores             float32 (N,)    detection score per node
descriptors        float32 (D, N)  one column per node (hloc's D x N layout)
image_size         int64 (2,)      (W, H) of the original image
lines              float32 (L,2,2) segments snapped to their junctions ((x1,y1),(x2,y2))
orig_lines         float32 (L,2,2) the detector's sub-pixel segments
line_scores        float32 (L,)    normalised line scores
lines_junc_idx     int64 (L, 2)    node index of each endpoint (< num_junctions)
num_junctions      int             number of junction nodes
=================  ==============  ===================================================

Everything is stored as float32 (hloc's default float16 would move line endpoints by up to
2 px on large images).
"""

from __future__ import annotations

import numpy as np

FLOAT_KEYS = ("keypoints", "scores", "descriptors", "lines", "orig_lines", "line_scores")
INT_KEYS = ("image_size", "lines_junc_idx")
FEATURE_KEYS = FLOAT_KEYS + INT_KEYS + ("num_junctions",)


def to_storage(feats: dict) -> dict[str, np.ndarray]:
    """Cast a FeatureDict to the stored dtypes (and check its shapes)."""
    out = {k: np.asarray(feats[k], dtype=np.float32) for k in FLOAT_KEYS}
    out["image_size"] = np.asarray(feats["image_size"], dtype=np.int64).reshape(2)
    out["lines_junc_idx"] = np.asarray(feats["lines_junc_idx"], dtype=np.int64).reshape(-1, 2)
    out["num_junctions"] = np.asarray(int(feats["num_junctions"]), dtype=np.int64)
    validate(out)
    return out


def validate(feats: dict, name: str = "features") -> None:
    n = len(feats["keypoints"])
    L = len(feats["lines"])
    checks = [
        (feats["keypoints"].shape == (n, 2), "keypoints must be (N, 2)"),
        (feats["scores"].shape == (n,), "scores must be (N,)"),
        (feats["descriptors"].ndim == 2 and feats["descriptors"].shape[1] == n, "descriptors must be (D, N)"),
        (feats["lines"].shape == (L, 2, 2), "lines must be (L, 2, 2)"),
        (feats["orig_lines"].shape == (L, 2, 2), "orig_lines must be (L, 2, 2)"),
        (feats["line_scores"].shape == (L,), "line_scores must be (L,)"),
        (feats["lines_junc_idx"].shape == (L, 2), "lines_junc_idx must be (L, 2)"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"Invalid {name}: {msg}")
    for key in ("keypoints", "scores", "lines", "orig_lines", "line_scores", "descriptors"):
        value = np.asarray(feats[key])
        if value.dtype.kind == "f" and value.size:
            finite = np.isfinite(value)
            if not finite.all():
                first = np.unravel_index(int(np.flatnonzero(~finite.ravel())[0]), value.shape)
                raise ValueError(f"Invalid {name}: {key} holds {int((~finite).sum())} NaN or infinite values "
                                 f"(first at index {tuple(int(i) for i in first)})")
    if L and (feats["lines_junc_idx"].max() >= int(feats["num_junctions"]) or feats["lines_junc_idx"].min() < 0):
        raise ValueError(f"Invalid {name}: lines_junc_idx must index the junction nodes")


def from_storage(group: dict[str, np.ndarray], name: str = "features") -> dict:
    feats = {k: np.asarray(group[k]) for k in FEATURE_KEYS if k in group}
    missing = [k for k in FEATURE_KEYS if k not in feats]
    if missing:
        raise KeyError(f"{name} lacks {missing}: was it written by gluestick_loc.stages.extract?")
    feats["num_junctions"] = int(feats["num_junctions"])
    validate(feats, name)
    return feats
