"""Stage 2: pairs file + features.h5 -> matches.h5 (points and lines), hloc's layout.

    python -m gluestick_loc.match --pairs pairs.txt --features features.h5 \
        --export matches.h5 [--config sift_gluestick] [key=value ...]

One group per pair, named ``names_to_pair(query, db)``, with ``matches0`` (index into the
db image's keypoints or -1), ``matching_scores0``, ``line_matches0`` (index into the db
image's lines or -1) and ``line_matching_scores0``. Pairs are deduplicated over order;
pairs already in the file are skipped; writing is crash-safe.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .config import DEFAULT_CONFIG, load_config
from .datasets.pairs import parse_pairs, unique_pairs
from .features import from_storage
from .api import match_rotations
from .models import build_extractor, build_matcher
from .utils.h5 import H5Store, find_pair, list_entries, names_to_pair, open_h5, read_group
from .utils.io import read_image
from .cli import cli_errors

logger = logging.getLogger(__name__)
MATCH_KEYS = ("matches0", "matching_scores0", "line_matches0", "line_matching_scores0")
# Both directions are stored, so a pair can be read in either order (hloc readers use *0 only).
STORED_KEYS = MATCH_KEYS + tuple(k.replace("0", "1") for k in MATCH_KEYS)


def to_stored(pred: dict) -> dict[str, np.ndarray]:
    """A MatchDict cast to the stored keys and dtypes."""
    return {k: np.asarray(pred[k], dtype=np.int64 if "matches" in k else np.float32) for k in STORED_KEYS}


def main(conf, pairs_path: str | Path, features_path: str | Path, export_path: str | Path,
         overwrite: bool = False, matcher=None, image_dir: str | Path | None = None) -> Path:
    """Match every pair of ``pairs_path`` with the features of ``features_path``.

    With ``conf.rotations: 4`` (rotation-robust matching; needs ``image_dir``), the second
    image of each pair is also extracted rotated by 90/180/270 degrees and the rotation with
    the most matches is kept. For such a pair the group also stores ``rotation1`` (quarter
    turns) and the node set the indices refer to: ``keypoints1`` and ``lines1`` in the
    coordinates of the unrotated image (``read_matches`` returns them).
    """
    conf = load_config(conf)
    rotations = int(conf.get("rotations", 1))
    if rotations not in (1, 4):
        raise ValueError(f"rotations must be 1 or 4, got {rotations}")
    if rotations > 1 and image_dir is None:
        raise ValueError("Rotation-robust matching (rotations=4) re-extracts rotated images: pass image_dir")
    pairs = unique_pairs(parse_pairs(pairs_path))
    export_path = Path(export_path)
    with open_h5(features_path) as fh:
        available = set(list_entries(fh))
        unknown = sorted({n for p in pairs for n in p} - available)
        if unknown:
            raise KeyError(f"{len(unknown)} images of pairs file {pairs_path} are not in features file "
                           f"{features_path}, e.g. {unknown[:3]}. Run gluestick_loc.extract on them first.")
        with H5Store(export_path, overwrite=overwrite) as store:
            todo = [(a, b) for a, b in pairs
                    if names_to_pair(a, b) not in store and names_to_pair(b, a) not in store]
            if not todo:
                logger.info("All %d pairs already in %s.", len(pairs), export_path)
                return export_path
            matcher = matcher or build_matcher(conf.matcher)
            extractor = build_extractor(conf.extractor) if rotations > 1 else None
            cache: dict[str, dict] = {}
            for a, b in tqdm(todo, desc="match", unit="pair"):
                # Queries come in runs (hloc pairs files are sorted by query): keep the last few.
                for name in (a, b):
                    if name not in cache:
                        if len(cache) > 64:
                            cache.pop(next(iter(cache)))
                        cache[name] = from_storage(read_group(fh, name, features_path), f"{features_path}:{name}")
                if rotations == 1:
                    store.write(names_to_pair(a, b), to_stored(matcher(cache[a], cache[b])))
                    continue
                gray1 = read_image(Path(image_dir) / b)
                k, feats1, pred = match_rotations(extractor, matcher, cache[a], gray1, rotations,
                                                  upright1=cache[b])
                entry = to_stored(pred)
                if k:
                    entry.update(rotation1=np.int64(k), keypoints1=feats1["keypoints"], lines1=feats1["lines"])
                store.write(names_to_pair(a, b), entry)
    logger.info("Wrote matches of %d pairs to %s.", len(todo), export_path)
    return export_path


def read_matches(matches_h5, name0: str, name1: str) -> dict[str, np.ndarray]:
    """Matches of (name0, name1) from an open matches file, whichever order they were stored in.

    Returns ``matches0``/``matching_scores0`` indexed by name0's nodes and
    ``line_matches0``/``line_matching_scores0`` by name0's lines. For a pair matched with a
    rotated image, the node set of that image is returned too (``keypoints0``/``lines0`` or
    ``keypoints1``/``lines1``): its indices refer to it, not to the features file.
    """
    key, reverse = find_pair(matches_h5, name0, name1)
    grp = read_group(matches_h5, key)
    extra = {k: grp[k] for k in ("keypoints1", "lines1") if k in grp}
    if not reverse:
        return {**{k: grp[k] for k in MATCH_KEYS}, **extra}
    if "matches1" not in grp:
        raise KeyError(f"Pair {key} of {matches_h5.filename} is stored as ({name1}, {name0}) without the "
                       "reverse direction (matches1); ask for it in the stored order.")
    out = {k: grp[k.replace("0", "1")] for k in MATCH_KEYS}
    out.update({k.replace("1", "0"): v for k, v in extra.items()})
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", required=True, type=Path)
    p.add_argument("--features", required=True, type=Path)
    p.add_argument("--export", required=True, type=Path)
    p.add_argument("--config", default=DEFAULT_CONFIG)
    p.add_argument("--images", type=Path, help="image root, needed with rotations=4")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("overrides", nargs="*")
    return p.parse_intermixed_args(argv)


@cli_errors
def cli(argv=None) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    args = parse_args(argv)
    main(load_config(args.config, args.overrides), args.pairs, args.features, args.export, args.overwrite,
         image_dir=args.images)


if __name__ == "__main__":
    cli()
