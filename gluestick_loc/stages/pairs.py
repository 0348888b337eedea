"""Stage 2: the pairs to match, hloc's pairs-file layout (``query db`` lines, best first).

A scene's pairs (:func:`scene_pairs`) are a given retrieval file (DenseVLAD / NetVLAD), checked
against the scene's images (:func:`check_pairs`), or the weight-free retrieval below (:func:`main`).

Weight-free image retrieval: a global descriptor and hloc pairs files from it.

Used when no retrieval pairs file (DenseVLAD / NetVLAD) is given. The descriptor of an image
looks only at its pixels (never at any pose, so query ground truth cannot leak in):

1. the grayscale image is resized to ``size`` (W, H) with area averaging;
2. *tiny image*: a further 4x downsampled copy, blurred, zero mean and unit norm (global gain
   and offset changes between frames cancel);
3. *gradient histogram*: Sobel gradients binned into ``orientation_bins`` unsigned orientations,
   magnitude weighted, over a ``grid`` of cells; each cell L1-normalised then square-rooted
   (the Hellinger kernel, as in RootSIFT), so a few strong edges do not dominate;
4. both parts are L2-normalised, weighted by ``tiny_weight`` / ``1 - tiny_weight`` and the
   result L2-normalised again. Similarity is the dot product.

Pairs are written best first (``query db`` lines), the order localization relies on. The
pairs file and the descriptor cache are recomputed when the settings or the image lists they
were made with change (:mod:`gluestick_loc.provenance`); the pairs file is written atomically.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from .. import provenance
from ..config import merge_options
from ..datasets.pairs import parse_pairs, write_pairs
from ..datasets.scene import Scene
from ..utils.fs import atomic_write_text, check_contained
from ..utils.h5 import H5Store, list_parts, open_h5
from ..utils.io import read_image
from ..cli import cli_errors

logger = logging.getLogger(__name__)
# The code whose edits change this stage's outputs (provenance.code_digest).
CODE = ("stages.pairs", "utils.io")


@dataclass(frozen=True)
class RetrievalConfig:
    size: tuple[int, int] = (64, 48)  # (W, H) the image is reduced to
    grid: tuple[int, int] = (4, 4)  # (cols, rows) of gradient-histogram cells
    orientation_bins: int = 8
    tiny_weight: float = 0.5  # share of the tiny image in the descriptor

    @classmethod
    def make(cls, conf=None) -> "RetrievalConfig":
        if conf is None:
            return cls()
        if isinstance(conf, cls):
            return conf
        merged = merge_options(asdict(cls()), conf, "retrieval options")
        # sequences become tuples again, so the config stays hashable
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in merged.items()})


def _l2(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def global_descriptor(image: np.ndarray, conf: RetrievalConfig | None = None) -> np.ndarray:
    """Descriptor (D,) float32, unit norm, of a uint8 grayscale (H, W) image."""
    conf = RetrievalConfig.make(conf)
    W, H = conf.size
    img = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0

    tiny = cv2.resize(cv2.GaussianBlur(img, (0, 0), 1.0), (W // 4, H // 4), interpolation=cv2.INTER_AREA)
    tiny = _l2((tiny - tiny.mean()).ravel())

    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    ori = np.mod(np.arctan2(gy, gx), np.pi)  # unsigned: contrast polarity flips with lighting
    nb = conf.orientation_bins
    b = np.minimum((ori / np.pi * nb).astype(np.int64), nb - 1)
    cols, rows = conf.grid
    cx = np.minimum(np.arange(W) * cols // W, cols - 1)
    cy = np.minimum(np.arange(H) * rows // H, rows - 1)
    cell = cy[:, None] * cols + cx[None, :]
    hist = np.bincount((cell * nb + b).ravel(), weights=mag.ravel(), minlength=rows * cols * nb)
    hist = hist.reshape(rows * cols, nb)
    hist = np.sqrt(hist / np.maximum(hist.sum(axis=1, keepdims=True), 1e-12))
    grad = _l2(hist.ravel())

    w = float(conf.tiny_weight)
    return _l2(np.concatenate([w * tiny, (1.0 - w) * grad])).astype(np.float32)


def compute_descriptors(image_dir: str | Path, names: Sequence[str], conf=None,
                        cache_path: str | Path | None = None) -> np.ndarray:
    """(N, D) descriptors of the images ``names`` below ``image_dir``.

    With ``cache_path`` the descriptors are kept in an HDF5 file (one group per image, dataset
    ``global_descriptor``, with the image's :func:`~gluestick_loc.provenance.file_stamp`) and
    reused on reruns, except those of images changed since.
    """
    conf = RetrievalConfig.make(conf)
    image_dir = Path(image_dir)
    prov = provenance.Provenance("retrieval-descriptors", {"retrieval": asdict(conf)},
                                 versions=provenance.code_versions(("numpy", "opencv"), CODE))
    if cache_path is not None:
        keep = provenance.prepare(cache_path, prov)
        stamps = {n: provenance.file_stamp(image_dir / n) for n in names}
        with H5Store(cache_path, overwrite=not keep) as store:
            recorded = provenance.units_recorded(cache_path, stamps) and not list_parts(store.parts_dir)
            stale = set() if recorded else set(provenance.stale_units(stamps, store.stored_digests(), cache_path,
                                                                      "images"))
            todo = [n for n in names if n not in store or n in stale]
            if todo:
                provenance.begin(cache_path, prov)
            for n in tqdm(todo, desc="retrieval", unit="img"):
                store.write(n, {"global_descriptor": global_descriptor(read_image(image_dir / n), conf)}, stamps[n])
        provenance.record(cache_path, prov, units=stamps)
    if cache_path is None:
        return np.stack([global_descriptor(read_image(image_dir / n), conf)
                         for n in tqdm(names, desc="retrieval", unit="img")]) if names else np.zeros((0, 0), np.float32)
    with open_h5(cache_path) as h5:
        return np.stack([h5[n]["global_descriptor"][()] for n in names]) if names else np.zeros((0, 0), np.float32)


def top_k(query_desc: np.ndarray, db_desc: np.ndarray, k: int) -> np.ndarray:
    """(Q, min(k, N)) indices of the most similar database descriptors, best first."""
    sim = query_desc @ db_desc.T
    k = min(int(k), db_desc.shape[0])
    idx = np.argpartition(-sim, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(sim, idx, axis=1), axis=1, kind="stable")
    return np.take_along_axis(idx, order, axis=1)


def main(image_dir: str | Path, query_names: Sequence[str], db_names: Sequence[str], export_path: str | Path,
         k: int = 10, conf=None, cache_path: str | Path | None = None, overwrite: bool = False) -> Path:
    """Write the pairs file ``export_path``: each query with its top-``k`` database images.

    Skipped when the file exists with a provenance record of the same settings and image lists
    (unless ``overwrite``); written atomically, recorded after."""
    export_path = Path(export_path)
    if int(k) < 1:
        raise ValueError(f"Retrieval of {export_path}: k (retrieval.num_pairs) must be at least 1, got {k}")
    if not db_names:
        raise ValueError(f"Retrieval of {export_path} needs at least one database image, got none")
    if not query_names:
        raise ValueError(f"Retrieval of {export_path} needs at least one query image, got none")
    prov = provenance_of(query_names, db_names, k, conf, image_dir)
    if provenance.prepare(export_path, prov) and export_path.exists() and not overwrite:
        provenance.record(export_path, prov)
        logger.info("Retrieval pairs %s exist; skipping.", export_path)
        return export_path
    names = list(dict.fromkeys([*query_names, *db_names]))  # one pass: the cache records them all
    index = {n: i for i, n in enumerate(names)}
    desc = compute_descriptors(image_dir, names, conf, cache_path)
    q, d = desc[[index[n] for n in query_names]], desc[[index[n] for n in db_names]]
    idx = top_k(q, d, k)
    pairs = [(qn, db_names[j]) for qn, row in zip(query_names, idx) for j in row]
    write_pairs(export_path, pairs)
    provenance.record(export_path, prov)
    logger.info("Wrote %d retrieval pairs (top %d) to %s.", len(pairs), idx.shape[1], export_path)
    return export_path


def check_pairs(pairs: list[tuple[str, str]], scene: Scene, source: str) -> list[tuple[str, str]]:
    """Drop pairs whose query is not a scene query or whose image file does not exist, saying so.
    An image name leading outside the scene's image root (absolute, ``..``) is refused
    (ValueError naming it and ``source``). No pair left is an error."""
    queries = set(scene.query_names)
    exists: dict[str, bool] = {}

    def ok(n: str) -> bool:
        if n not in exists:
            check_contained(n, scene.image_root, f"Pairs file {source}")
            exists[n] = (scene.image_root / n).is_file()
        return exists[n]

    kept, bad = [], {}
    for q, r in pairs:
        ok(q), ok(r)  # both names are checked to stay below the root first
        if q not in queries:
            bad.setdefault(q, "not a query of this dataset" if ok(q) else "image file does not exist")
        elif not ok(r):
            bad.setdefault(r, "image file does not exist")
        else:
            kept.append((q, r))
    for n, why in list(bad.items())[:20]:
        logger.warning("Pairs file %s: image %s is skipped: %s (%s)", source, n, why, scene.image_root / n)
    if bad:
        logger.warning("Pairs file %s: %d images skipped, %d of %d pairs kept.", source, len(bad), len(kept), len(pairs))
    if not kept:
        raise ValueError(f"Pairs file {source} holds no usable pair ({len(pairs)} lines read, none of a query of "
                         f"{scene.name} with an existing database image): nothing to match")
    return kept


def scene_pairs(scene: Scene, export_path: str | Path, given: str | Path | None = None, num_pairs: int = 10,
                retrieval_conf: Mapping | None = None, cache_path: str | Path | None = None) -> Path:
    """The pairs file of a scene: the checked ``given`` pairs, or weight-free retrieval pairs
    (``num_pairs`` per query). Written atomically; retrieval pairs with their provenance, checked
    given pairs rewritten only when their content changes (downstream stages digest the pairs
    by content)."""
    export_path = Path(export_path)
    if int(num_pairs) < 1 and given is None:
        raise ValueError(f"retrieval.num_pairs must be at least 1 (got {num_pairs}): no pair, nothing to match")
    if given is None:
        return main(scene.image_root, scene.query_names, scene.db_names, export_path, k=num_pairs,
                              conf=retrieval_conf, cache_path=cache_path)
    text = "".join(f"{q} {r}\n" for q, r in check_pairs(parse_pairs(given), scene, str(given)))
    provenance.discard(export_path)  # a given file: its content is its provenance
    if not export_path.is_file() or export_path.read_bytes() != text.encode():
        atomic_write_text(export_path, text)
    return export_path


def names_digest(names: Sequence[str]) -> str:
    """SHA-256 of a list of image names (order counts)."""
    return hashlib.sha256("\n".join(names).encode()).hexdigest()


def provenance_of(query_names: Sequence[str], db_names: Sequence[str], k: int, conf=None,
                  image_dir: str | Path | None = None) -> provenance.Provenance:
    """What makes a retrieval pairs file: the settings, ``k``, both image lists and (with
    ``image_dir``) the images' stamps (:func:`~gluestick_loc.provenance.file_stamp`): a changed
    image changes every image's ranking, so the pairs are retrieved again."""
    settings = {"retrieval": asdict(RetrievalConfig.make(conf)), "k": int(k),
                "queries": names_digest(list(query_names)), "db": names_digest(list(db_names))}
    inputs = {}
    if image_dir is not None:
        names = list(dict.fromkeys([*query_names, *db_names]))
        inputs["images"] = names_digest([f"{n}={provenance.file_stamp(Path(image_dir) / n)}" for n in names])
    return provenance.Provenance("retrieval", settings, inputs, versions=provenance.code_versions(("numpy", "opencv"), CODE))


@cli_errors
def cli(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--images", type=Path, required=True)
    p.add_argument("--queries", type=Path, required=True, help="text file of query names")
    p.add_argument("--db", type=Path, required=True, help="text file of database names")
    p.add_argument("--export", type=Path, required=True)
    p.add_argument("--k", type=int, default=10)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")

    def read(f: Path) -> list[str]:
        names = [s.strip() for s in f.read_text(encoding="utf-8").splitlines() if s.strip()]
        return [check_contained(n, args.images, f"image list {f}") for n in names]

    main(args.images, read(args.queries), read(args.db), args.export, args.k)


if __name__ == "__main__":
    cli()
