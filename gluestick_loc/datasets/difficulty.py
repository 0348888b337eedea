"""How hard a synthetic scene is: sensor and scene effects per sequence, and named presets.

The default :class:`Difficulty` reproduces the generator's ordinary scenes bit for bit (every
option is neutral). The ``hard`` preset makes the frames that real 7-Scenes *Stairs* or a dim
InLoc corridor give: motion-blurred database frames, a darker, lower-contrast and noisier query
sequence, weak and repeated textures, and queries that walk beside the database trajectory
rather than on it. Those are the frames where keypoints are few and lines still plentiful.

Effects are applied in this order to a linear render (float (H, W, 3) in [0, 1]):
motion blur (a line kernel of ``*_motion_blur`` px at a random angle) -> the generator's optics
blur, gain, white balance and gamma (:func:`gluestick_loc.datasets.synthetic.photometric`), with
the gain scaled by ``*_exposure`` and the gamma by ``*_gamma`` -> Gaussian noise of ``*_noise``
8-bit levels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping

import cv2
import numpy as np


@dataclass(frozen=True)
class Difficulty:
    """Per-sequence sensor effects and scene changes; every default is neutral.

    ``db_*`` apply to the database frames (7-Scenes training sequences, InLoc cutouts),
    ``query_*`` to the queries. ``texture_contrast`` scales every texture's deviation from its
    mean colour (1: unchanged, 0.5: half the contrast). ``repeated_textures``: one texture for
    the posters of the room and one for all walls of the stairwell, so that appearance repeats
    across places. ``query_offset``: metres the query cameras are moved along their right axis
    (and half of it upwards), away from the database trajectory.
    """

    db_motion_blur: float = 0.0  # px, length of the motion-blur line kernel (0: none)
    query_motion_blur: float = 0.0
    db_exposure: float = 1.0  # factor on the gain
    query_exposure: float = 1.0
    db_gamma: float = 1.0  # factor on the gamma (> 1: darker mid-tones)
    query_gamma: float = 1.0
    db_noise: float = 1.5  # std of the sensor noise, 8-bit levels
    query_noise: float = 1.5
    texture_contrast: float = 1.0
    repeated_textures: bool = False
    query_offset: float = 0.0  # metres

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "repeated_textures":
                if not isinstance(v, bool):
                    raise ValueError(f"difficulty.repeated_textures must be true or false, got {v!r}")
                continue
            if not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"difficulty.{f.name} must be a finite number, got {v!r}")
            if f.name != "query_offset" and v < 0:
                raise ValueError(f"difficulty.{f.name} must be >= 0, got {v}")
            if f.name.endswith(("exposure", "gamma")) and not v > 0:
                raise ValueError(f"difficulty.{f.name} must be > 0, got {v}")
        if not 0 < self.texture_contrast <= 1:
            raise ValueError(f"difficulty.texture_contrast must be in (0, 1], got {self.texture_contrast}")

    def sequence(self, kind: str) -> dict[str, float]:
        """The sensor effects of ``kind`` "db" or "query": motion_blur, exposure, gamma, noise."""
        if kind not in ("db", "query"):
            raise ValueError(f"kind must be 'db' or 'query', got {kind!r}")
        return {k: getattr(self, f"{kind}_{k}") for k in ("motion_blur", "exposure", "gamma", "noise")}

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# Named presets: the difficulty and the number of database frames per layout of the generator's
# CLI and of a batch entry that names the preset (an explicit num_db wins). The InLoc layout
# keeps its 36 cutouts (three scans): fewer scans leave parts of the scene with no database view.
PRESETS: dict[str, tuple[Difficulty, dict[str, int]]] = {
    "default": (Difficulty(), {"7scenes": 40, "inloc": 40}),
    "hard": (Difficulty(db_motion_blur=7.0, db_noise=2.5, query_exposure=0.5, query_gamma=1.25,
                        query_noise=5.0, texture_contrast=0.5, repeated_textures=True, query_offset=0.2),
             {"7scenes": 24, "inloc": 36}),
}


def resolve(preset: str | None = None, overrides: Mapping[str, Any] | None = None) -> Difficulty:
    """The named preset (None: ``default``) with ``overrides`` (a mapping of Difficulty keys).

    An unknown preset or key raises ValueError naming it and the valid ones; values out of range
    raise ValueError naming the key."""
    name = preset or "default"
    if name not in PRESETS:
        raise ValueError(f"Unknown difficulty preset {name!r}; choose from {sorted(PRESETS)}")
    base = PRESETS[name][0]
    overrides = dict(overrides or {})
    valid = [f.name for f in fields(Difficulty)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"Unknown difficulty key(s) {unknown}; valid keys: {valid}")
    return replace(base, **overrides)


def motion_blur(img: np.ndarray, length: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W, C) float image blurred along a line of ``length`` px at a random angle (the camera's
    motion during exposure). ``length`` <= 1 returns ``img`` and draws nothing from ``rng``."""
    if length <= 1.0:
        return img
    angle = rng.uniform(0.0, np.pi)
    size = int(np.ceil(length)) | 1  # odd kernel, centred
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    dx, dy = 0.5 * (length - 1) * np.cos(angle), 0.5 * (length - 1) * np.sin(angle)
    cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1,
             lineType=cv2.LINE_AA)
    kernel /= kernel.sum()
    return cv2.filter2D(img.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)


def reduce_contrast(image: np.ndarray, factor: float) -> np.ndarray:
    """(H, W, 3) float texture in [0, 1] with its deviation from the mean colour scaled by ``factor``."""
    if factor == 1.0:
        return image
    img = np.asarray(image, np.float32)
    mean = img.reshape(-1, img.shape[-1]).mean(0)
    return np.clip(mean + factor * (img - mean), 0.0, 1.0)


def offset_poses(world_from_cam: np.ndarray, offset: float) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses moved ``offset`` metres along each camera's right axis
    (OpenCV x) and ``offset / 2`` upwards (world z), orientation kept."""
    if offset == 0.0:
        return world_from_cam
    out = np.array(world_from_cam, np.float64, copy=True)
    out[:, :3, 3] += offset * out[:, :3, 0] + 0.5 * offset * np.array([0.0, 0.0, 1.0])
    return out


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["query_exposure=0.4", "repeated_textures=true"]`` -> a mapping for :func:`resolve`
    (numbers as float, true/false as bool); a malformed item raises ValueError naming it."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"difficulty override {item!r} is not KEY=VALUE")
        low = value.strip().lower()
        if low in ("true", "false"):
            out[key] = low == "true"
            continue
        try:
            out[key] = float(value)
        except ValueError:
            raise ValueError(f"difficulty.{key}: {value!r} is not a number or true/false") from None
    return out
