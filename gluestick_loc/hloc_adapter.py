"""Use gluestick_loc's matchers from hloc, keeping the line matches.

Two ways, both writing hloc's matches layout plus the line datasets:

1. :func:`match_features`, with the signature of hloc's ``match_features.main``: it runs
   :mod:`gluestick_loc.stages.match` on the same files (features from ``gluestick_loc.stages.extract``)::

       from gluestick_loc import hloc_adapter
       conf = {"output": "matches-gluestick_loc", "model": {"name": "gluestick_loc", "config": "sift_gluestick"}}
       matches = hloc_adapter.match_features(conf, pairs, features="features", export_dir=outputs)

2. hloc's own ``match_features.main`` with the matcher registered as a plug-in. hloc finds a
   matcher by module name under ``hloc.matchers`` and takes the ``BaseModel`` subclass *defined
   in that module*; create ``hloc/matchers/gluestick_loc.py``:

   .. code-block:: python

       from ..utils.base_model import BaseModel
       from gluestick_loc.hloc_adapter import HlocMatcherMixin

       class GlueStickLoc(HlocMatcherMixin, BaseModel):
           pass

   hloc's writer keeps ``matches0`` and ``matching_scores0`` only, so the matcher installs a
   writer in ``hloc.match_features`` that also stores the line matches (and the reverse
   direction) of its own predictions; predictions of other matchers go to hloc's writer.

Features without lines (hloc's extractors, e.g. its SIFT: float16, points only) get one error
naming the file and what to do, from both ways. hloc starts its writer threads before the first
pair and never stops them when the matcher raises, which would leave the process hanging: the
plug-in stops them before it raises.

The plug-in's conf (:class:`HlocMatcherMixin`) also takes ``image_dir`` (needed for
``rotations=4``: hloc gives a matcher image names only) and ``pair_threads``. hloc skips pairs already
in the matches file, also points-only ones: the plug-in logs that ``overwrite=True`` matches them
again with lines. More in ``docs/hloc.md``.

Readers: :func:`get_line_matches` is hloc's ``get_matches`` for lines; hloc's ``get_matches``
and ``get_keypoints`` read the point matches as they are. Pairs matched with a rotated image
(``rotations: 4``) are stored so that hloc's ``get_matches`` refuses them (see
:mod:`gluestick_loc.stages.match`).
"""

from __future__ import annotations

import logging
import os
import sys
from functools import partial
from pathlib import Path

import h5py
import numpy as np
import torch

from .api import match_rotations
from .config import DEFAULT_CONFIG, load_config
from .features import FEATURE_KEYS, to_storage
from .stages.match import (PAIR_THREADS, STORED_KEYS, ForeignFeaturesError, foreign_features_message, match_concurrently,
                    read_matches, to_stored)
from .models import build_extractor, build_matcher
from .utils.h5 import names_to_pair, names_to_pair_old, open_h5
from .utils.io import read_image

logger = logging.getLogger(__name__)

POINT_INPUTS = ["keypoints0", "keypoints1", "descriptors0", "descriptors1"]
def find_pair_or_none(h5, a: str, b: str):
    """The key of pair (a, b) in an open matches file, in either order or hloc's old naming, or None."""
    for x, y in ((a, b), (b, a)):
        for key in (names_to_pair(x, y), names_to_pair_old(x, y)):
            if key in h5:
                return key
    return None


def _hloc_paths(conf: dict, pairs: Path, features, export_dir, matches, features_ref) -> tuple[Path, Path]:
    """hloc's rules: ``features`` is a file path, or a name under ``export_dir`` whose matches
    file is then named ``{features}_{output}_{pairs.stem}.h5``."""
    if isinstance(features, Path) or Path(features).exists():
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
        features_q = Path(features)
    else:
        if export_dir is None:
            raise ValueError(f"Provide an export_dir if features is not a file path: {features}.")
        features_q = Path(export_dir, features + ".h5")
        if matches is None:
            matches = Path(export_dir, f"{features}_{conf['output']}_{Path(pairs).stem}.h5")
    if features_ref is not None and Path(features_ref).resolve() != features_q.resolve():
        raise ValueError(f"features_ref {features_ref}: gluestick_loc matches pairs within one features file; "
                         f"extract the query and reference images into {features_q}.")
    return features_q, Path(matches)


def match_features(conf: dict, pairs: Path, features: Path | str, export_dir: Path | None = None,
                   matches: Path | None = None, features_ref: Path | None = None, overwrite: bool = False,
                   image_dir: Path | None = None) -> Path:
    """hloc's ``match_features.main``, run by :mod:`gluestick_loc.stages.match`: points *and* lines.

    ``conf["model"]`` names the gluestick_loc config (``config``, default the shipped one) and
    ``overrides`` (``key=value`` strings); ``image_dir`` is needed for ``rotations=4``. Returns
    the matches path. Pairs already matched with lines are skipped; pairs that hold points only
    (written by hloc) are matched again.
    """
    from .stages import match as match_stage

    model = dict(conf.get("model", {}))
    features_q, matches = _hloc_paths(conf, pairs, features, export_dir, matches, features_ref)
    if not features_q.exists():
        raise FileNotFoundError(f"Query feature file {features_q}.")
    full = load_config(model.get("config", DEFAULT_CONFIG), list(model.get("overrides", [])))
    return match_stage.main(full, pairs, features_q, matches, overwrite=overwrite, image_dir=image_dir)


def get_line_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Line matches of a pair as hloc's ``get_matches`` gives point matches: (K, 2) int indices
    (name0's line, name1's line) into the ``lines`` of the features file, and (K,) scores.

    Raises :class:`gluestick_loc.stages.match.PointsOnlyMatchesError` for a pair written by hloc's own
    writer (points only) and KeyError for a pair that is not in the file.
    """
    with open_h5(path) as h5:
        m = read_matches(h5, name0, name1)
    if "keypoints0" in m or "keypoints1" in m:
        raise ValueError(f"Matches file {path}: pair ({name0}, {name1}) was matched with a rotated image; its "
                         "indices refer to the nodes stored with the pair: use gluestick_loc.stages.match.read_matches.")
    idx = np.flatnonzero(m["line_matches0"] >= 0)
    return np.stack([idx, m["line_matches0"][idx]], -1), m["line_matching_scores0"][idx]


# ------------------------------------------------------------------------------------ hloc plug-in


def _hloc_frame():
    """The frame of hloc's ``match_from_paths`` that is calling the matcher, or None."""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == "match_from_paths" and frame.f_globals.get("__name__") == "hloc.match_features":
            return frame
        frame = frame.f_back
    return None


def _stop_hloc_writers() -> dict:
    """Let hloc's writer threads finish and exit (hloc stops them only after the last pair).
    Returns the local variables of hloc's ``match_from_paths`` (file paths for messages)."""
    frame = _hloc_frame()
    if frame is None:
        return {}
    local = frame.f_locals
    queue = local.get("writer_queue")
    if queue is not None and hasattr(queue, "join"):
        queue.join()  # one stop signal per thread, then wait for the pending writes
    return local


def hloc_writer(inp, match_path, hloc_writer_fn=None) -> None:
    """Write one prediction of hloc's loop. Ours (with ``line_matches0``): every stored key, as
    :mod:`gluestick_loc.stages.match` writes them; any other matcher's: hloc's own writer."""
    pair, pred = inp
    if "line_matches0" not in pred:
        return hloc_writer_fn(inp, match_path)
    rotation = int(pred["rotation1"][0]) if "rotation1" in pred else 0
    feats1 = {k: pred[f"rotated_{k}1"][0].cpu().numpy() for k in ("keypoints", "lines")} if rotation else None
    data = to_stored({k: pred[k][0].cpu().numpy() for k in STORED_KEYS}, rotation, feats1)
    with h5py.File(str(match_path), "a", libver="latest") as fd:
        if pair in fd:
            del fd[pair]
        grp = fd.create_group(pair)
        for k, v in data.items():
            grp.create_dataset(k, data=v)


def install_hloc_writer() -> bool:
    """Make hloc's ``match_features`` (when imported) store our line matches too. Idempotent."""
    module = sys.modules.get("hloc.match_features")
    if module is None or not hasattr(module, "writer_fn"):
        return False
    current = module.writer_fn
    if getattr(current, "func", None) is hloc_writer:
        return True
    module.writer_fn = partial(hloc_writer, hloc_writer_fn=current)
    return True


def _warn_points_only(match_path, pairs_path, overwrite: bool = False) -> int:
    """Log how to get lines for the pairs of ``pairs_path`` that ``match_path`` already holds
    points only for (hloc skips every stored pair unless ``overwrite=True``). Returns their number."""
    if overwrite or match_path is None or pairs_path is None or not Path(str(match_path)).is_file():
        return 0
    from .datasets.pairs import parse_pairs
    from .stages.match import group_state

    with open_h5(match_path) as h5:
        keys = [find_pair_or_none(h5, a, b) for a, b in parse_pairs(pairs_path)]
        count = len({key for key in keys if key is not None and group_state(h5[key].keys()) == "points_only"})
    if count:
        logger.warning("%s: %d pairs already hold point matches only (written by another matcher); hloc's "
                       "match_features skips stored pairs, so they get no lines: pass overwrite=True to "
                       "match_features.main to match them again with lines.", match_path, count)
    return count


class HlocMatcherMixin:
    """The ``_init`` / ``_forward`` of an hloc ``BaseModel`` running a gluestick_loc matcher.

    Conf: ``config`` (a features config name or path), ``overrides`` (``key=value``) and, for
    ``rotations=4``, ``image_dir``: the image root given to hloc's ``extract_features`` (hloc
    gives a matcher the pair's image names, not the images; the second image is read from there
    and extracted turned by 90/180/270 degrees).

    hloc calls the matcher one pair at a time. As our match stage does, the plug-in matches
    ``pair_threads`` pairs at once (default: the config's, 2) with torch's threads split among
    them (:func:`gluestick_loc.stages.match.match_concurrently`): when hloc asks for pair i, it matches
    i and the next pairs of hloc's list (their features read from hloc's features files) and
    answers the next calls from those results. Rotation search runs one pair at a time.
    """

    default_conf = {"config": DEFAULT_CONFIG, "overrides": [], "image_dir": None, "pair_threads": None}
    # Lines are checked by _forward, which can say what is wrong and stop hloc's writer threads.
    required_inputs = POINT_INPUTS

    def _init(self, conf):
        full = load_config(conf["config"], list(conf.get("overrides", [])))
        self.rotations = int(full.get("rotations", 1) or 1)
        self.image_dir = conf.get("image_dir")
        if self.rotations > 1 and not self.image_dir:
            raise ValueError(
                f"gluestick_loc plug-in: rotations={self.rotations} re-extracts the second image of each pair, "
                "and hloc gives a matcher image names only: add \"image_dir\": <the images folder given to "
                "extract_features> to the model conf")
        if self.image_dir and not Path(self.image_dir).is_dir():
            raise FileNotFoundError(f"gluestick_loc plug-in: image_dir {self.image_dir} is not a folder")
        self.net = build_matcher(full.matcher)
        self.extractor = build_extractor(full.extractor) if self.rotations > 1 else None
        self.pair_threads = int(conf.get("pair_threads") or full.get("pair_threads", PAIR_THREADS))
        self._ahead: dict[tuple[int, tuple[str, str]], dict] = {}  # (idx, names) -> prediction
        install_hloc_writer()
        local = _hloc_frame()
        if local is not None:
            local = local.f_locals
            _warn_points_only(local.get("match_path"), local.get("pairs_path"), bool(local.get("overwrite")))

    @staticmethod
    def _features(data: dict, i: int) -> dict:
        group = {}
        for key in FEATURE_KEYS:
            value = data.get(f"{key}{i}")
            if value is None and key == "image_size" and f"image{i}" in data:
                h, w = data[f"image{i}"].shape[-2:]  # hloc's dummy image tensor
                value = torch.tensor([[w, h]])
            value = value.detach().cpu().numpy() if torch.is_tensor(value) else np.asarray(value)
            group[key] = value[0]  # hloc's DataLoader adds a batch dimension (and casts to float)
        return to_storage(group)

    def _features_from_file(self, fh, name: str, i: int) -> dict:
        """What :meth:`_features` makes of hloc's loader output for image ``name`` of an open
        features file (hloc's dataset: every dataset cast to float, a batch dimension)."""
        data = {f"{k}{i}": torch.from_numpy(np.asarray(v[()])).float()[None] for k, v in fh[name].items()}
        missing = [k for k in FEATURE_KEYS if f"{k}{i}" not in data and k != "image_size"]
        if missing:
            raise KeyError(f"{name}: no {missing}")
        return self._features(data, i)

    def _check(self, data: dict) -> None:
        """Raise ForeignFeaturesError (after stopping hloc's writers) for features without lines."""
        for i in (0, 1):
            missing = [k for k in FEATURE_KEYS if f"{k}{i}" not in data and k != "image_size"]
            if not missing:
                continue
            local = _stop_hloc_writers()
            path = local.get("feature_path_q" if i == 0 else "feature_path_ref", "(features file)")
            pairs, idx = local.get("pairs"), local.get("idx")
            name = pairs[idx][i] if pairs is not None and idx is not None else f"image{i}"
            keys = sorted(k[:-1] for k in data if k.endswith(str(i)) and not k.startswith("image"))
            dtype = "float32 (as hloc's loader casts them)"
            if Path(str(path)).is_file():
                with open_h5(path) as fh:
                    if name in fh and "keypoints" in fh[name]:
                        keys, dtype = sorted(fh[name].keys()), fh[name]["keypoints"].dtype
            raise ForeignFeaturesError(foreign_features_message(path, name, keys, missing, dtype))

    def _pair_names(self) -> tuple[str, str]:
        frame = _hloc_frame()
        local = frame.f_locals if frame is not None else {}
        pairs, idx = local.get("pairs"), local.get("idx")
        if pairs is None or idx is None:
            raise RuntimeError("gluestick_loc plug-in: rotations=4 runs inside hloc's match_features only "
                               "(it reads the pair's image names there)")
        return pairs[idx]

    def _hloc_loop(self):
        """(pairs, idx, features paths) of hloc's matching loop that is calling, or None."""
        frame = _hloc_frame()
        local = frame.f_locals if frame is not None else {}
        if local.get("pairs") is None or local.get("idx") is None:
            return None
        return local["pairs"], int(local["idx"]), local.get("feature_path_q"), local.get("feature_path_ref")

    def _match_ahead(self, f0: dict, f1: dict) -> dict:
        """The prediction of hloc's current pair; with ``pair_threads`` > 1, the next pairs of hloc's
        list are matched at the same time and kept for the calls that ask for them."""
        loop = self._hloc_loop() if self.pair_threads > 1 else None
        if loop is None:
            return self.net(f0, f1)
        pairs, idx, path_q, path_r = loop
        hit = self._ahead.pop((idx, tuple(pairs[idx])), None)
        if hit is not None:
            return hit
        self._ahead.clear()
        nxt = list(range(idx + 1, min(idx + self.pair_threads, len(pairs))))
        items = [(f0, f1)]
        try:
            with open_h5(path_q) as fq, open_h5(path_r) as fr:
                items += [(self._features_from_file(fq, pairs[j][0], 0), self._features_from_file(fr, pairs[j][1], 1))
                          for j in nxt]
        except Exception:  # a pair hloc's loader will give, then checked like any other
            items, nxt = items[:1], []
        preds = list(match_concurrently(self.net, items, self.pair_threads))
        self._ahead = {(j, tuple(pairs[j])): pred for j, pred in zip(nxt, preds[1:])}
        return preds[0]

    def _forward(self, data: dict) -> dict:
        self._check(data)
        f0, f1 = self._features(data, 0), self._features(data, 1)
        if self.rotations > 1:
            name1 = self._pair_names()[1]
            k, feats1, pred = match_rotations(self.extractor, self.net, f0, read_image(Path(self.image_dir) / name1),
                                              self.rotations, upright1=f1)
        else:
            k, feats1, pred = 0, None, self._match_ahead(f0, f1)
        out = {}
        for key in ("matches0", "matches1", "line_matches0", "line_matches1"):
            out[key] = torch.from_numpy(np.asarray(pred[key], dtype=np.int64))[None]
        for key in ("matching_scores0", "matching_scores1", "line_matching_scores0", "line_matching_scores1"):
            out[key] = torch.from_numpy(np.asarray(pred[key], dtype=np.float32))[None]
        if k:  # indices into the rotated image's nodes: stored with them (see gluestick_loc.stages.match)
            out["rotation1"] = torch.tensor([k])
            out["rotated_keypoints1"] = torch.from_numpy(np.asarray(feats1["keypoints"], np.float32))[None]
            out["rotated_lines1"] = torch.from_numpy(np.asarray(feats1["lines"], np.float32))[None]
        return out
