"""Real-image textures for the synthetic scenes.

A :class:`TextureSource` reads a folder of images (a corpus folder built by
:mod:`gluestick_loc.training.corpus`, whose ``manifest.json`` lists them, or any folder of JPEG /
PNG files) and re-textures a built :class:`~gluestick_loc.datasets.render.Scene`: every material's
procedural image is replaced by a random crop of a corpus image with the same aspect ratio, so each
texture keeps its physical size on the walls, floors and objects (tiling materials still repeat,
posters are still stretched once) and the geometry, hence depth, is unchanged. Materials that
shared one procedural image (the ``repeated_textures`` difficulty) share one corpus image.

The choice of images and crops is drawn from its own generator seeded by the scene's seed, so
the procedural draws (and the default scenes) stay as they were.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..cli import BadInput
from .render import Material, Scene

IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class TextureSource:
    """The images of ``folder`` used as textures.

    Args:
        folder: a corpus folder (its ``manifest.json`` lists the images) or a folder of JPEG/PNG
            files (read recursively, in sorted order).
        max_side: longest side of a texture in texels (larger images are area-downscaled).
    """

    def __init__(self, folder: str | Path, max_side: int = 512):
        self.folder = Path(folder)
        self.max_side = int(max_side)
        if not self.folder.is_dir():
            raise BadInput(f"texture folder {self.folder} not found")
        manifest = self.folder / "manifest.json"
        if manifest.is_file():
            try:
                self.files = [str(e["file"]) for e in json.loads(manifest.read_text())["images"]]
            except (ValueError, KeyError, TypeError) as err:
                raise BadInput(f"{manifest}: not a corpus manifest ({err!r})") from None
        else:
            self.files = sorted(p.relative_to(self.folder).as_posix() for p in self.folder.rglob("*")
                                if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
        if not self.files:
            raise BadInput(f"texture folder {self.folder} holds no JPEG/PNG image")
        self._cache: dict[str, np.ndarray] = {}

    def image(self, name: str) -> np.ndarray:
        """The texture ``name`` (a path relative to the folder) as float32 (H, W, 3) RGB in [0, 1]."""
        if name not in self._cache:
            path = self.folder / name
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
            if bgr is None:
                raise BadInput(f"texture {path} is missing or cannot be decoded")
            h, w = bgr.shape[:2]
            s = self.max_side / max(h, w)
            if s < 1:
                bgr = cv2.resize(bgr, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
            self._cache[name] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        return self._cache[name]

    def crop_like(self, name: str, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        """A random crop of texture ``name`` with the aspect ratio of ``shape`` = (h, w), resized to
        the largest size of that aspect ratio the crop allows (at most ``max_side``)."""
        img = self.image(name)
        H, W = img.shape[:2]
        h, w = shape
        aspect = w / h
        cw, ch = (W, W / aspect) if W / H < aspect else (H * aspect, H)
        cw, ch = max(1, int(cw)), max(1, int(ch))
        x = int(rng.integers(0, W - cw + 1))
        y = int(rng.integers(0, H - ch + 1))
        crop = img[y:y + ch, x:x + cw]
        s = min(1.0, self.max_side / max(cw, ch))
        out_w, out_h = max(4, round(cw * s)), max(4, round(ch * s))
        return np.ascontiguousarray(cv2.resize(crop, (out_w, out_h), interpolation=cv2.INTER_AREA))

    def retexture(self, scene: Scene, seed: int | list[int]) -> list[str]:
        """Replace every material of ``scene`` in place; return the texture used for each (in
        material order). ``seed``: of the choice (images drawn without replacement while they last)."""
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(self.files))
        chosen: dict[bytes, tuple[str, np.ndarray]] = {}
        used: list[str] = []
        for i, mat in enumerate(scene.materials):
            key = hashlib.sha1(mat.pyramid[0].tobytes()).digest() + str(mat.pyramid[0].shape).encode()
            if key not in chosen:
                name = self.files[int(order[len(chosen) % len(order)])]
                chosen[key] = (name, self.crop_like(name, mat.pyramid[0].shape[:2], rng))
            name, img = chosen[key]
            scene.materials[i] = Material.from_image(img, mat.tile)
            used.append(name)
        return used

    def record(self, used: list[str]) -> dict[str, Any]:
        """What the dataset metadata records: the folder's name, its image count, the textures used
        and a digest of them (a changed texture folder reads as other settings)."""
        digest = hashlib.sha256()
        for name in sorted(set(used)):
            digest.update(name.encode() + b"\0" + (self.folder / name).read_bytes())
        return {"folder": self.folder.name, "images": len(self.files), "used": used,
                "digest": digest.hexdigest()[:16], "max_side": self.max_side}
