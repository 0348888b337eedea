"""Stage 3: pairs file + features.h5 -> matches.h5 (points and lines), hloc's layout.

    python -m gluestick_loc.stages.match --pairs pairs.txt --features features.h5 \
        --export matches.h5 [--config sift_gluestick] [key=value ...]
        [--executor dask --workers 4 | --scheduler ADDRESS] [--shard I/N]

One group per pair, named ``names_to_pair(query, db)``, with ``matches0`` (index into the
db image's keypoints or -1), ``matching_scores0``, ``line_matches0`` (index into the db
image's lines or -1) and ``line_matching_scores0``, and the same four with ``1`` for the other
direction. Pairs are deduplicated over order; pairs already in the file are skipped (unless a feature entry
they were matched from changed since: see :mod:`gluestick_loc.provenance`), except
those that hold point matches only (as hloc's ``match_features`` writes them): they are matched
again, with a warning. Writing is crash-safe. The units (pairs) run in this process, on Dask or
as one shard of a job array (``gluestick_loc.executors``).

In one process, ``pair_threads`` pairs are matched at once (:func:`match_concurrently`), each
with an equal share of torch's threads: the matcher's GEMMs and attention are small, so two
single-threaded pairs on two cores beat one pair on both. The matches are the same bits.

A pair matched with a rotated image (``rotations: 4``) stores its matches under
``rotated_matches0`` ... (indices into the ``keypoints1`` / ``lines1`` stored in the group, not
into features.h5), so that hloc's ``get_matches`` refuses the pair instead of pairing them with
the wrong keypoints; :func:`read_matches` reads both.
"""

from __future__ import annotations

import argparse
import logging
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, Mapping, Sequence

import numpy as np
import torch
from omegaconf import DictConfig

from .. import executors, provenance
from ..config import DEFAULT_CONFIG, ConfigError, Layers, load_config, merged, register_kind, schema, to_dict
from ..datasets.pairs import parse_pairs, unique_pairs
from ..features import FEATURE_KEYS, from_storage
from ..api import match_rotations
from ..matcher_use import USES, check_support, for_localization
from ..models import build_extractor, build_matcher, variant_schema
from ..utils.h5 import (H5Store, find_pair, list_entries, names_to_pair, names_to_pair_old, open_h5, read_digests,
                       read_group)
from ..utils.io import read_image
from ..cli import add_common_flags, cli_errors

logger = logging.getLogger(__name__)
# The code whose edits change this stage's outputs (provenance.code_digest).
CODE = ("models", "features", "stages.match", "match_pair", "weights", "verification")
MATCH_KEYS = ("matches0", "matching_scores0", "line_matches0", "line_matching_scores0")
# Both directions are stored, so a pair can be read in either order (hloc readers use *0 only).
STORED_KEYS = MATCH_KEYS + tuple(k.replace("0", "1") for k in MATCH_KEYS)


PAIR_THREADS = 2  # default of the pair_threads key: pairs matched at once in one process

ROTATED = "rotated_"  # prefix of the match datasets of a pair matched with a rotated image
LINE_KEYS = ("lines", "lines_junc_idx", "num_junctions")


class PointsOnlyMatchesError(ValueError):
    """A matches file holds point matches only where line matches were asked for."""


class ForeignFeaturesError(ValueError):
    """A features file was written by another extractor: no lines (e.g. hloc's SIFT)."""


def to_stored(pred: dict, rotation: int = 0, feats1: dict | None = None) -> dict[str, np.ndarray]:
    """A MatchDict cast to the stored keys and dtypes.

    With ``rotation`` k != 0 (image 1 extracted rotated by k quarter turns), the indices of the
    ``*0`` datasets refer to ``feats1``'s nodes, not to features.h5: they are stored under
    ``rotated_*`` names with ``rotation1``, ``keypoints1`` (N1, 2) and ``lines1`` (L1, 2, 2) in
    the coordinates of the unrotated image.
    """
    out = {k: np.asarray(pred[k], dtype=np.int64 if "matches" in k else np.float32) for k in STORED_KEYS}
    if not rotation:
        return out
    out = {ROTATED + k: v for k, v in out.items()}
    out.update(rotation1=np.int64(rotation), keypoints1=np.asarray(feats1["keypoints"], np.float32),
               lines1=np.asarray(feats1["lines"], np.float32))
    return out


def group_state(keys) -> str:
    """What a stored pair group holds, from its dataset names: ``"lines"`` (points and lines,
    readable as is), ``"points_only"`` (hloc's writer: no line matches) or ``"legacy_rotated"``
    (an older rotation-searched layout whose ``matches0`` hloc would misread)."""
    keys = set(keys)
    if ROTATED + "line_matches0" in keys:
        return "lines"
    if "line_matches0" not in keys:
        return "points_only"
    return "legacy_rotated" if "keypoints1" in keys else "lines"


def stored_pairs(pairs: list[tuple[str, str]], store: H5Store, export_path: Path
                 ) -> tuple[list[tuple[str, str]], set[tuple[str, str]]]:
    """``pairs`` in the order the matches file stores them, and those it holds with lines.

    A pair stored in either order (or under hloc's older ``_`` name) is done, unless its group
    holds point matches only or the old rotation layout: such a pair is to be matched again,
    in the order of the stored group so that it is written over it, and a warning says how many.
    """
    stored = store.names
    out, done, redo = [], set(), 0
    h5 = open_h5(export_path) if export_path.exists() else None
    try:
        for a, b in pairs:
            names = [(key, (x, y)) for x, y in ((a, b), (b, a)) for key in (names_to_pair(x, y), names_to_pair_old(x, y))]
            hit = next(((key, order) for key, order in names if key in stored or (h5 is not None and key in h5)), None)
            if hit is None:
                out.append((a, b))
                continue
            key, order = hit
            out.append(order)
            if h5 is None or key not in h5 or group_state(h5[key].keys()) == "lines":
                done.add(order)  # a part file holds only what this stage wrote
            else:
                redo += 1
    finally:
        if h5 is not None:
            h5.close()
    if redo:
        logger.warning("%d of the %d pairs in %s hold point matches only (as hloc's match_features writes "
                       "them) or an old rotation layout: matching them again with lines.", redo, len(pairs),
                       export_path)
    return out, done


def check_features(fh, names, path) -> None:
    """Raise ForeignFeaturesError when an image of ``names`` in the open features file has no lines."""
    for name in names:
        keys = set(fh[name].keys())
        missing = [k for k in FEATURE_KEYS if k not in keys]
        if missing:
            dtype = fh[name]["keypoints"].dtype if "keypoints" in keys else "?"
            raise ForeignFeaturesError(foreign_features_message(path, name, sorted(keys), missing, dtype))


def foreign_features_message(path, name: str, keys, missing, dtype) -> str:
    """The one-line explanation of a features group without gluestick_loc's line datasets."""
    what = "no lines" if any(k in missing for k in LINE_KEYS) else "not gluestick_loc's layout"
    return (f"Features file {path}: image '{name}' has {what} (missing {', '.join(missing)}; it holds "
            f"{', '.join(keys)} with {dtype} keypoints), so it was written by another extractor, e.g. hloc's "
            "extract_features (points only, float16). gluestick_loc matches points and lines: extract the "
            "images with `python -m gluestick_loc.stages.extract` and match that file.")


def pair_key(pair: tuple[str, str]) -> str:
    return names_to_pair(*pair)


@contextmanager
def split_torch_threads(k: int) -> Iterator[int]:
    """Share this process's torch threads among ``k`` concurrent callers for the block.

    Yields the number of callers that get at least one thread, ``min(k, torch threads)``; torch
    runs ``threads // that`` threads per op meanwhile (the setting is process-wide) and gets its
    previous count back on exit.
    """
    if int(k) < 1:
        raise ValueError(f"pair_threads must be >= 1, got {k}")
    before = torch.get_num_threads()
    callers = min(int(k), before)
    if callers > 1:
        torch.set_num_threads(before // callers)
        if torch.get_num_threads() != before // callers:  # a build whose thread pool is fixed once used
            torch.set_num_threads(before)
            callers = 1
    try:
        yield callers
    finally:
        if callers > 1:
            torch.set_num_threads(before)


def match_concurrently(matcher: Callable[[Mapping, Mapping], dict], items: Iterable[tuple[Mapping, Mapping]],
                       pair_threads: int = 1) -> Iterator[dict]:
    """``matcher(feats0, feats1)`` of every item, in the order of ``items``.

    ``pair_threads`` pairs run at once in threads of this process (torch releases the GIL), with
    the torch threads split among them (:func:`split_torch_threads`); 1: one after the other.
    ``items`` is consumed in the calling thread, at most two pairs per thread ahead of the
    results, so a lazy reader of features (HDF5) stays in one thread. Until the iterator ends
    (or is closed), torch runs the reduced thread count in the whole process.
    """
    with split_torch_threads(pair_threads) as k:
        if k == 1:
            yield from (matcher(f0, f1) for f0, f1 in items)
            return
        pending: deque = deque()
        with ThreadPoolExecutor(k, thread_name_prefix="match") as pool:
            try:
                for f0, f1 in items:
                    pending.append(pool.submit(matcher, f0, f1))
                    if len(pending) >= 2 * k:
                        yield pending.popleft().result()
                while pending:
                    yield pending.popleft().result()
            finally:  # an error or an abandoned generator: drop what has not started
                for fut in pending:
                    fut.cancel()


@dataclass
class MatchWork:
    """Matches of pairs of images, read from ``features_path`` (what a worker gets: settings and paths).

    ``conf`` holds ``matcher``, ``extractor`` and ``rotations``; ``image_dir`` is needed with
    ``rotations: 4``.
    """

    conf: dict
    features_path: str
    image_dir: str | None = None
    matcher: Any = None  # a ready matcher, local executor only

    def __call__(self, pairs: Sequence[tuple[str, str]]):
        rotations = int(self.conf.get("rotations", 1) or 1)
        matcher = self.matcher or executors.cached("matcher", self.conf["matcher"], build_checked_matcher)
        extractor = executors.cached("extractor", self.conf["extractor"], build_extractor) if rotations > 1 else None
        cache: dict[str, dict] = {}
        with open_h5(self.features_path) as fh:
            def feats(name: str) -> dict:
                # Queries come in runs (hloc pairs files are sorted by query): keep the last few.
                if name not in cache:
                    if len(cache) > 64:
                        cache.pop(next(iter(cache)))
                    cache[name] = from_storage(read_group(fh, name, self.features_path),
                                               f"{self.features_path}:{name}")
                return cache[name]

            if rotations == 1:
                preds = match_concurrently(matcher, ((feats(a), feats(b)) for a, b in pairs),
                                           int(self.conf.get("pair_threads", PAIR_THREADS)))
                for pred, (a, b) in zip(preds, pairs):  # preds first: run to its end, threads restored
                    yield names_to_pair(a, b), to_stored(pred)
                return
            # The extractor (OpenCV, the LSD helper) serves one caller at a time: one pair after another.
            for a, b in pairs:
                f0, f1 = feats(a), feats(b)
                k, feats1, pred = match_rotations(extractor, matcher, f0, read_image(Path(self.image_dir) / b),
                                                  rotations, upright1=f1)
                yield names_to_pair(a, b), to_stored(pred, k, feats1)


def main(conf, pairs_path: str | Path, features_path: str | Path, export_path: str | Path,
         overwrite: bool = False, matcher=None, image_dir: str | Path | None = None,
         executor: executors.ExecutorConfig | dict | None = None) -> Path:
    """Match every pair of ``pairs_path`` with the features of ``features_path``.

    With ``conf.rotations: 4`` (rotation-robust matching; needs ``image_dir``), the second
    image of each pair is also extracted rotated by 90/180/270 degrees and the rotation with
    the most matches is kept. For such a pair the group stores the matches under ``rotated_*``
    names, with ``rotation1`` (quarter turns) and the node set the indices refer to:
    ``keypoints1`` and ``lines1`` in the coordinates of the unrotated image
    (:func:`read_matches` returns them; hloc's ``get_matches`` refuses the pair). ``conf.executor``
    or ``executor`` says where the pairs are matched (``gluestick_loc.executors``).

    Matches index the features they were computed from: an existing matches file made from
    another features file (another ``features_path``, or the same path re-extracted with other
    settings) or with other matcher settings is recomputed (:mod:`gluestick_loc.provenance`).
    Features without lines (another extractor's) raise ForeignFeaturesError before any work.
    """
    conf = load_config(conf)
    ex = executors.from_conf(conf, executor)
    if matcher is not None and ex.kind != "local":
        raise ValueError("A ready matcher object runs only with the local executor; pass settings instead")
    rotations, pair_threads = int(conf.rotations), int(conf.pair_threads)  # checked by load_config
    if rotations > 1 and image_dir is None:
        raise ValueError("Rotation-robust matching (rotations=4) re-extracts rotated images: pass image_dir")
    pairs = unique_pairs(parse_pairs(pairs_path))
    if not pairs:
        raise ValueError(f"Pairs file {pairs_path} holds no pair: nothing to match")
    export_path = Path(export_path)
    with open_h5(features_path) as fh:
        available = set(list_entries(fh))
        needed = {n for p in pairs for n in p}
        unknown = sorted(needed - available)
        if unknown:
            raise KeyError(f"{len(unknown)} images of pairs file {pairs_path} are not in features file "
                           f"{features_path}, e.g. {unknown[:3]}. Run gluestick_loc.stages.extract on them first.")
        check_features(fh, sorted(needed), features_path)
        feature_digests = read_digests(fh, sorted(needed))
    executors.connect(ex)
    prov = provenance_of(conf, features_path)
    overwrite = provenance.overwrite_flag(export_path, prov, overwrite, ex.shard)
    with H5Store(export_path, overwrite=overwrite, shard=ex.shard) as store:
        pairs, done = stored_pairs(pairs, store, export_path)
        digests = {pair_key(p): pair_digest(feature_digests, *p) for p in pairs}
        todo = executors.plan(pairs, store, ex, key=pair_key, done=lambda p: p in done, digests=digests, what="pairs")
        if todo:
            provenance.begin(export_path, prov)
            work = MatchWork({"matcher": to_dict(conf.matcher), "extractor": to_dict(conf.extractor),
                              "rotations": rotations, "pair_threads": pair_threads},
                             str(features_path),
                             None if image_dir is None else str(image_dir), matcher)
            executors.run(work, todo, store, ex, desc="match", unit="pair", digests=digests, key=pair_key)
    if ex.shard is None:  # a shard leaves its parts to the merging run
        provenance.record(export_path, prov, units=digests)
    if todo:
        logger.info("Wrote matches of %d pairs to %s.", len(todo), export_path)
    else:
        logger.info("All %d pairs%s already in %s.", len(pairs), " of this shard" if ex.shard else "", export_path)
    return export_path


def pair_digest(feature_digests: Mapping[str, str | None], a: str, b: str) -> str:
    """A pair's input digest: those of its two feature entries, in the stored order."""
    return provenance.unit_digest("pair", str(feature_digests.get(a)), str(feature_digests.get(b)))


def build_checked_matcher(conf: Mapping):
    """``build_matcher(conf)``, refusing weights with a NaN or infinite value (the first such
    tensor and the weights file are named: :func:`gluestick_loc.weights.check_model_finite`)."""
    from ..weights import check_model_finite

    return check_model_finite(build_matcher(conf), conf)


def provenance_of(conf, features_path: str | Path) -> provenance.Provenance:
    """What makes a matches file: the matcher settings and the features it indexes (pairs are
    units, by name). With ``rotations`` > 1 the extractor re-extracts rotated images: it counts."""
    conf = load_config(conf)
    rotations = int(conf.get("rotations", 1))
    settings = {"matcher": to_dict(conf.matcher), "rotations": rotations,
                "extractor": to_dict(conf.extractor) if rotations > 1 else None}
    packages = ("numpy", "torch") + (("opencv", "pytlsd") if rotations > 1 else ())
    return provenance.Provenance("match", settings, {"features": provenance.input_digest(features_path)},
                                 provenance.code_versions(packages, CODE))


def read_matches(matches_h5, name0: str, name1: str, lines: bool = True) -> dict[str, np.ndarray]:
    """Matches of (name0, name1) from an open matches file, whichever order they were stored in.

    Returns ``matches0`` (int64) / ``matching_scores0`` (float32) indexed by name0's nodes and
    ``line_matches0`` / ``line_matching_scores0`` by name0's lines. For a pair matched with a
    rotated image, the node set of that image is returned too (``keypoints0``/``lines0`` or
    ``keypoints1``/``lines1``): its indices refer to it, not to the features file.

    A pair written by hloc's ``match_features`` holds points only: it raises
    PointsOnlyMatchesError, unless ``lines=False`` (then only the point keys are returned).
    A missing pair raises KeyError.
    """
    key, reverse = find_pair(matches_h5, name0, name1)
    grp = matches_h5[key]
    state = group_state(grp.keys())
    prefix = ROTATED if ROTATED + "matches0" in grp else ""
    if state == "points_only" and lines:
        raise PointsOnlyMatchesError(
            f"Matches file {matches_h5.filename}: pair {key} holds point matches only (matches0, no "
            "line_matches0), as hloc's match_features writes them. Match the pairs again with lines: "
            "gluestick_loc.stages.match or gluestick_loc.hloc_adapter.match_features (both redo such pairs), or hloc's "
            "match_features.main(..., overwrite=True) with the gluestick_loc plug-in (without overwrite=True hloc "
            "skips every pair already in the file); or read points only (lines=False).")
    keys = MATCH_KEYS if lines else MATCH_KEYS[:2]
    if reverse:
        if prefix + "matches1" not in grp:
            raise KeyError(f"Pair {key} of {matches_h5.filename} is stored as ({name1}, {name0}) without the "
                           "reverse direction (matches1); ask for it in the stored order.")
        out = {k: grp[prefix + k.replace("0", "1")][()] for k in keys}
        out.update({k.replace("1", "0"): grp[k][()] for k in ("keypoints1", "lines1") if k in grp})
    else:
        out = {k: grp[prefix + k][()] for k in keys}
        out.update({k: grp[k][()] for k in ("keypoints1", "lines1") if k in grp})
    for k in keys:  # hloc's writer stores int16 indices and float16 scores
        out[k] = out[k].astype(np.int64 if "matches" in k else np.float32, copy=False)
    return out


# ---------------------------------------------------------------------------------- config (kind "features")


def variant_names(layers: Layers, kind: str) -> dict[str, str]:
    """``extractor.name`` and ``matcher.name`` as the layers set them; a missing one is a ConfigError."""
    conf, names = merged(layers), {}
    for part in ("extractor", "matcher"):
        section = conf.get(part)
        names[part] = section.get("name") if isinstance(section, DictConfig) else None
        if names[part] is None:
            given = ", ".join(src for src, _ in layers) or "no config"
            raise ConfigError(f"{part}.name is missing: {given} names no {part} (a {kind} config needs "
                              f"`{part}: {{name: ...}}`{'; extract reads only the extractor section' if part == 'matcher' else ''})")
    return names


def features_fields(layers: Layers, kind: str = "features") -> list:
    """FeaturesConf: what the extract and match stages read (``extractor`` / ``matcher``: the
    schemas of the variants the layers name)."""
    names = variant_names(layers, kind)
    extractor, matcher = variant_schema("extractor", names["extractor"]), variant_schema("matcher", names["matcher"])
    executor = schema("ExecutorConf", executors.ExecutorConfig())
    return [
        ("extractor", extractor, field(default_factory=extractor)),
        ("matcher", matcher, field(default_factory=matcher)),
        # the matcher keys localization sets over ``matcher`` (matcher_use.PER_USE); checked against its schema
        ("localization_matcher", Dict[str, Any], field(default_factory=dict)),
        ("rotations", int, field(default=1)),  # 1, or 4: also match image 1 turned by 90/180/270 degrees
        ("pair_threads", int, field(default=PAIR_THREADS)),  # pairs matched at once in one process
        ("executor", executor, field(default_factory=executor)),  # gluestick_loc.executors.ExecutorConfig
    ]


def check_features_conf(conf: DictConfig, layers: Layers) -> None:
    """What the features schema's types cannot say: the matcher's support ranges, ``rotations`` and
    ``pair_threads``."""
    check_support(conf.matcher, "matcher", layers)
    if conf.rotations not in (1, 4):
        raise ConfigError(f"rotations must be 1 or 4, got {conf.rotations}")
    if conf.pair_threads < 1:
        raise ConfigError(f"pair_threads must be >= 1, got {conf.pair_threads}")


register_kind("features", lambda layers: make_dataclass("FeaturesConf", features_fields(layers)), check_features_conf)



def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", required=True, type=Path)
    p.add_argument("--features", required=True, type=Path)
    p.add_argument("--export", required=True, type=Path)
    p.add_argument("--config", default=DEFAULT_CONFIG)
    p.add_argument("--images", type=Path, help="image root, needed with rotations=4")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--use", choices=USES, default="two_view",
                   help="matcher settings: two_view (the config's matcher, verified) or localization (its "
                        "localization_matcher, unverified: for hloc's localize_sfm and other 2D-3D RANSAC)")
    add_common_flags(p)
    p.add_argument("overrides", nargs="*")
    executors.add_cli_options(p)
    return p.parse_intermixed_args(argv)


@cli_errors
def cli(argv=None) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    args = parse_args(argv)
    conf = load_config(args.config, args.overrides)
    if args.use == "localization":
        conf = for_localization(conf)
    main(conf, args.pairs, args.features, args.export, args.overwrite, image_dir=args.images,
         executor=executors.from_conf(conf, None, **executors.cli_overrides(args)))


if __name__ == "__main__":
    cli()
