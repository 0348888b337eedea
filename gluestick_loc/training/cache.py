"""Feature cache of a training pool: the SIFT + wireframe features and GT labels of every pair.

Feature extraction dominates training time on a CPU, so each pool (the homography pairs, the
RGB-D pairs, their validation pairs) is extracted once and stored in one HDF5 file

    <cache_dir>/<pool name>-<fingerprint>.h5     entry "<index:06d>" per pair

written through :class:`gluestick_loc.utils.h5.H5Store` (atomic part files, resumable after a
kill). The fingerprint hashes everything the features depend on (extractor conf, data conf,
seed, pool size), so a changed configuration never reads stale features.

Entry datasets: ``{i}_keypoints`` (N_i, 2) float32, ``{i}_scores`` (N_i,), ``{i}_descriptors``
(D, N_i) float16 (RootSIFT values lie in [0, 1]; half precision halves the cache), ``{i}_lines``
(L_i, 2, 2), ``{i}_line_scores`` (L_i,), ``{i}_lines_junc_idx`` (L_i, 2) int64, ``{i}_image_size``
(2,) = (W, H), for i in {0, 1}; ``gt_matches0/1``, ``gt_line_matches0/1`` int64 labels;
``difficulty`` (homography pairs, in [0, 1]).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from ..utils.h5 import CorruptH5Error, H5Store, open_h5, parts_dir_of

FEATURE_KEYS = ("keypoints", "scores", "descriptors", "lines", "line_scores", "lines_junc_idx", "image_size")
LABEL_KEYS = ("gt_matches0", "gt_matches1", "gt_line_matches0", "gt_line_matches1")


class CorruptCacheError(RuntimeError):
    """A feature cache file cannot be read or lacks expected data."""


def fingerprint(settings: Mapping[str, Any]) -> str:
    """12 hex digits of the SHA-256 of the JSON of ``settings`` (sorted keys)."""
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def pack_pair(f0: Mapping, f1: Mapping, labels: Mapping, extra: Mapping | None = None) -> dict[str, np.ndarray]:
    """Flatten two FeatureDicts and their labels into one cache entry (module docstring)."""
    out: dict[str, np.ndarray] = {}
    for i, f in enumerate((f0, f1)):
        for k in FEATURE_KEYS:
            v = np.asarray(f[k])
            if k == "descriptors":
                v = v.astype(np.float16)
            elif k == "lines_junc_idx":
                v = v.astype(np.int64).reshape(-1, 2)
            elif k == "lines":
                v = v.astype(np.float32).reshape(-1, 2, 2)
            else:
                v = v.astype(np.float32)
            out[f"{i}_{k}"] = v
    for k in LABEL_KEYS:
        out[k] = np.asarray(labels[k], np.int64)
    for k, v in (extra or {}).items():
        out[k] = np.asarray(v)
    return out


def unpack_pair(entry: Mapping[str, np.ndarray]) -> tuple[dict, dict, dict]:
    """Inverse of :func:`pack_pair`: (features0, features1, labels) with float32 descriptors."""
    feats = []
    for i in (0, 1):
        f = {k: entry[f"{i}_{k}"] for k in FEATURE_KEYS}
        f["descriptors"] = f["descriptors"].astype(np.float32)
        feats.append(f)
    return feats[0], feats[1], {k: entry[k] for k in LABEL_KEYS}


def _check_entry(path: Path, name: str, entry: Mapping[str, np.ndarray]) -> None:
    missing = [k for k in (*[f"{i}_{k}" for i in (0, 1) for k in FEATURE_KEYS], *LABEL_KEYS) if k not in entry]
    if missing:
        raise CorruptCacheError(f"Feature cache {path}: entry {name!r} lacks {missing}. Delete the file "
                                f"(and its .parts folder) to re-extract the features.")
    for i in (0, 1):
        n = entry[f"{i}_keypoints"].shape[0]
        if entry[f"{i}_descriptors"].shape[1:] != (n,) or entry[f"gt_matches{i}"].shape != (n,):
            raise CorruptCacheError(f"Feature cache {path}: entry {name!r} has inconsistent shapes. Delete "
                                    f"the file to re-extract the features.")


def read_cache(path: str | Path, names: Sequence[str]) -> list[dict[str, np.ndarray]]:
    """All entries ``names`` of a finished cache file, in that order (clear errors if corrupt)."""
    path = Path(path)
    try:
        h5 = open_h5(path)
    except CorruptH5Error as err:
        raise CorruptCacheError(f"Feature cache {path} is corrupt ({err}). Delete it to re-extract the "
                                f"features.") from err
    out = []
    with h5:
        for name in names:
            if name not in h5:
                raise CorruptCacheError(f"Feature cache {path} lacks entry {name!r}. Delete it to re-extract "
                                        f"the features.")
            try:
                entry = {k: v[()] for k, v in h5[name].items()}
            except (OSError, KeyError) as err:
                raise CorruptCacheError(f"Feature cache {path}: entry {name!r} cannot be read ({err}). "
                                        f"Delete the file to re-extract the features.") from err
            _check_entry(path, name, entry)
            out.append(entry)
    return out


# Worker state of the extraction pool (one extractor per process).
_WORKER: dict[str, Any] = {}


def _init_worker(make_fn: Callable[[], Callable[[int], dict]]) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER["fn"] = make_fn()


def _run_worker(index: int) -> tuple[int, dict]:
    return index, _WORKER["fn"](index)


def build_cache(path: str | Path, num: int, make_fn: Callable[[], Callable[[int], dict]], workers: int = 1,
                desc: str = "features") -> list[dict[str, np.ndarray]]:
    """Extract the entries ``0 .. num-1`` that the cache lacks, then read the whole pool.

    ``make_fn()`` returns ``fn(index) -> entry`` (built once per worker process: it holds the
    extractor). A killed build keeps its finished part files and resumes where it stopped.
    """
    path = Path(path)
    names = [f"{i:06d}" for i in range(num)]
    if path.is_file() and not parts_dir_of(path).is_dir():
        # a finished cache is only read (no writer's lock), so several runs can share it
        try:
            with open_h5(path) as h5:
                complete = all(n in h5 for n in names)
        except CorruptH5Error:
            complete = False
        if complete:
            return read_cache(path, names)
    store = H5Store(path, flush_every=16)  # a file it cannot read is removed and rebuilt (with a warning)
    todo = [i for i, n in enumerate(names) if n not in store]
    if todo:
        with store:
            bar = tqdm(total=len(todo), desc=f"extract {desc}", unit="pair", dynamic_ncols=True)
            if workers > 1:
                # spawn, not fork: a forked child can inherit locks held by threads of the parent
                # (BLAS, OpenMP, HDF5) and hang on its first call
                ctx = mp.get_context("spawn")
                with ctx.Pool(workers, initializer=_init_worker, initargs=(make_fn,)) as pool:
                    # chunks of consecutive entries: a worker can reuse what neighbours share
                    # (the frames of one RGB-D scene)
                    chunk = max(1, min(8, len(todo) // (4 * workers)))
                    for i, entry in pool.imap_unordered(_run_worker, todo, chunksize=chunk):
                        store.write(names[i], entry)
                        bar.update()
            else:
                fn = make_fn()
                for i in todo:
                    store.write(names[i], fn(i))
                    bar.update()
            bar.close()
    elif store.parts_dir.is_dir():
        store.close()  # merge the parts a killed run left behind
    return read_cache(path, names)
