"""Each query's two figures for the report, as small embedded JPEGs.

* Reprojection: the PNG the run drew (``{variant}/figures/``) when there is one, else the same
  figure (:func:`gluestick_loc.viz.reprojection.draw_reprojection`) drawn from what the run logged
  for the query in ``results.txt_logs.pkl`` (its inlier correspondences and pose).
* Matches: the point and line matches of the query with its best database image (the one with
  the most inliers, else the most usable correspondences), from ``matches.h5`` and ``features.h5``
  (:func:`gluestick_loc.viz.matches.draw_matches`).

The logs pickle is read with an unpickler that only builds numpy arrays, paths and pycolmap
poses, so a tampered file cannot run code. Figures stop at a byte budget (the report then says
how many were left out); their width shrinks with the number of queries.
"""

from __future__ import annotations

import base64
import functools
import logging
import pickle
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

logger = logging.getLogger(__name__)
MIN_WIDTH = 96  # px: narrower figures say nothing

_ALLOWED = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy._core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
            ("numpy.core.multiarray", "scalar"), ("pycolmap._core", "Rigid3d"), ("pycolmap._core", "Rotation3d"),
            ("pycolmap", "Rigid3d"), ("pycolmap", "Rotation3d"), ("pathlib", "PosixPath"), ("pathlib", "Path"),
            ("pathlib", "WindowsPath"), ("pathlib._local", "PosixPath"), ("pathlib._local", "WindowsPath"),
            ("builtins", "set"), ("builtins", "frozenset")}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a localization log")
        return super().find_class(module, name)


def read_loc_logs(path: str | Path) -> dict[str, dict]:
    """``loc`` of an hloc logs pickle (``{query name: entry}``), or {} when it is missing or
    cannot be read (logged)."""
    path = Path(path)
    if not path.is_file():
        return {}
    try:
        with open(path, "rb") as f:
            logs = _SafeUnpickler(f).load()
        return dict(logs.get("loc", {})) if isinstance(logs, dict) else {}
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError, ValueError, TypeError) as err:
        logger.warning("%s cannot be read (%s): no reprojection figures drawn from it", path, err)
        return {}


def flat_name(query: str) -> str:
    """The figure file name the localization stage gives a query (``seq-01/x.png`` -> ``seq-01_x.png``)."""
    return Path(query).with_suffix("").as_posix().replace("/", "_") + ".png"


def jpeg_data_uri(bgr: np.ndarray, width: int, quality: int = 70) -> str:
    """A BGR image scaled to ``width`` (never up) as a ``data:image/jpeg;base64`` URI."""
    h, w = bgr.shape[:2]
    if w > width:
        bgr = cv2.resize(bgr, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode()


@functools.lru_cache(maxsize=32)
def _read(path: Path) -> np.ndarray:
    """An image as RGB, read once for the figures of all variants (callers draw on copies)."""
    from ..utils.io import read_image

    return read_image(path, grayscale=False)


def best_db(entry: Mapping | None, row: Mapping) -> str | None:
    """The database image with the most inliers in a logs entry, else the most usable correspondences."""
    if entry and len(entry.get("db", [])):
        idx = np.asarray(entry.get("indices_db", []), np.int64)
        ip = np.asarray(entry["PnP_ret"].get("inlier_mask", []), bool)
        lidx = np.asarray(entry.get("line_indices_db", []), np.int64)
        il = np.asarray(entry["PnP_ret"].get("line_inlier_mask", []), bool)
        votes = np.zeros(len(entry["db"]))
        if ip.shape == idx.shape:
            np.add.at(votes, idx[ip], 1)
        if il.shape == lidx.shape:
            np.add.at(votes, lidx[il], 1)
        if votes.max() > 0:
            return str(entry["db"][int(votes.argmax())])
    db = [d for d in row.get("db") or [] if d[1] + d[2] > 0]
    return max(db, key=lambda d: d[1] + d[2])[0] if db else None


def reprojection(vdir: Path, row: Mapping, entry: Mapping | None, image_root: Path | None,
                 camera: Mapping | None) -> tuple[np.ndarray | None, str]:
    """(BGR figure or None, where it comes from / why there is none)."""
    from ..utils.geometry import Pose
    from ..viz.reprojection import draw_reprojection

    png = vdir / "figures" / flat_name(row["name"])
    if png.is_file():
        img = cv2.imread(str(png), cv2.IMREAD_COLOR)
        if img is not None:
            return img, f"figures/{png.name} (drawn by the run)"
    if "pose" not in row:  # the photo itself: what the query saw
        if image_root is not None and (image_root / row["name"]).is_file():
            try:
                return cv2.cvtColor(_read(image_root / row["name"]), cv2.COLOR_RGB2BGR), \
                    "no pose, nothing to reproject: the query image"
            except (OSError, ValueError):
                pass
        return None, "no pose: nothing to reproject"
    if not entry:
        return None, "no entry in results.txt_logs.pkl"
    if image_root is None or camera is None:
        return None, "the query image or camera is unknown (scene.json missing)"
    try:
        image = _read(image_root / row["name"])
    except (OSError, ValueError) as err:
        return None, f"query image not readable: {err}"
    ret = entry["PnP_ret"]
    ip = np.asarray(ret.get("inlier_mask", []), bool)
    il = np.asarray(ret.get("line_inlier_mask", []), bool)
    kq = np.asarray(entry["keypoints_query"], np.float64).reshape(-1, 2) - 0.5  # logs hold COLMAP pixels
    lq = np.asarray(entry.get("lines_query", np.zeros((0, 2, 2))), np.float64).reshape(-1, 2, 2) - 0.5
    X = np.asarray(entry["3d_points"], np.float64).reshape(-1, 3)
    L = np.asarray(entry.get("lines3D", np.zeros((0, 2, 3))), np.float64).reshape(-1, 2, 3)
    ip = ip if ip.shape == (len(kq),) else np.zeros(len(kq), bool)
    il = il if il.shape == (len(lq),) else np.zeros(len(lq), bool)
    pose = Pose.from_qt(row["pose"][:4], row["pose"][4:])
    title = f"{int(ip.sum())} point / {int(il.sum())} line inliers (green: detected, red: projected)"
    return draw_reprojection(image, pose, camera, kq[ip], X[ip], lq[il], L[il], title), "drawn from the run's logs"


def match_figure(scene_dir: Path, row: Mapping, db: str | None, image_root: Path | None, mh, fh
                 ) -> tuple[np.ndarray | None, str]:
    """(BGR figure of the query's matches with ``db``, or None; a caption)."""
    from ..stages.match import read_matches
    from ..viz.matches import draw_matches

    if db is None:
        return None, "no database image with matches"
    if image_root is None or mh is None or fh is None:
        return None, "matches.h5, features.h5 or the image folder is missing"
    q = row["name"]
    try:
        m = read_matches(mh, q, db)
        kq, kd = fh[q]["keypoints"][()], m.get("keypoints1", fh[db]["keypoints"][()])
        lq = fh[q]["orig_lines"][()] if "orig_lines" in fh[q] else fh[q]["lines"][()]
        ld = m.get("lines1", fh[db]["orig_lines"][()] if "orig_lines" in fh[db] else fh[db]["lines"][()])
        img_q, img_d = _read(image_root / q), _read(image_root / db)
    except (OSError, ValueError, KeyError) as err:
        return None, f"matches with {db} not readable: {err}"
    m0 = np.asarray(m["matches0"], np.int64)
    i = np.flatnonzero(m0 >= 0)
    lm0 = np.asarray(m.get("line_matches0", np.zeros(0)), np.int64)
    j = np.flatnonzero(lm0 >= 0)
    lq, ld = np.asarray(lq, np.float64).reshape(-1, 2, 2), np.asarray(ld, np.float64).reshape(-1, 2, 2)
    fig = draw_matches(img_q, img_d, np.asarray(kq)[i], np.asarray(kd)[m0[i]], lq[j], ld[lm0[j]],
                       title=f"{len(i)} point / {len(j)} line matches")
    return fig, f"with {db}"


def query_figures(scene_dir: Path, variants: Mapping[str, dict], image_root: Path | None,
                  cameras: list, budget: int) -> tuple[dict, list[str], str]:
    """``{variant: {query: {"reproj": i|None, "reproj_note", "match": i|None, "match_note"}}}``
    with ``i`` an index into the returned list of JPEG data URIs (a figure variants share is
    stored once), within ``budget`` bytes, and a note when some were left out."""
    from ..utils.h5 import open_h5

    n = sum(len(v["rows"]) for v in variants.values())
    per_fig = budget / max(1, 2 * n)
    # A 70 %-quality JPEG of these figures is ~0.1 byte per pixel: the width for about per_fig
    # bytes, narrowed further while the rows so far would overrun the budget.
    width = int(np.clip(np.sqrt(per_fig / 0.1 * 4 / 3), MIN_WIDTH, 640))
    used, left_out, done = 0, 0, 0
    out: dict[str, dict] = {v: {} for v in variants}
    images: list[str] = []
    kept: dict[tuple, tuple] = {}  # figures shared by variants: (image index, note)
    # Query by query, every variant's row in turn: a budget that runs out leaves out the last queries.
    order = [(v, var["rows"][i]) for i in range(max((len(x["rows"]) for x in variants.values()), default=0))
             for v, var in variants.items() if i < len(var["rows"])]
    mh = fh = None
    try:
        if (scene_dir / "matches.h5").is_file() and (scene_dir / "features.h5").is_file():
            mh, fh = open_h5(scene_dir / "matches.h5"), open_h5(scene_dir / "features.h5")
    except OSError as err:
        logger.warning("No match figures: %s", err)
        mh = fh = None
    try:
        locs = {v: read_loc_logs(scene_dir / v / "results.txt_logs.pkl") for v in variants}
        for v, row in order:
            if used >= budget:
                left_out += 1
                continue
            entry = locs[v].get(row["name"])
            cam_i = row.get("camera")
            cam = cameras[cam_i] if isinstance(cam_i, int) and cam_i < len(cameras) else None
            db = best_db(entry, row)
            rec: dict = {}
            # the photo of a query without a pose and its matches with a database image are the
            # same in every variant: drawn and stored once
            for key, shared, draw, w in (
                    ("reproj", None if "pose" in row else (row["name"], "photo"),
                     lambda: reprojection(scene_dir / v, row, entry, image_root, cam), width),
                    ("match", (row["name"], db), lambda: match_figure(scene_dir, row, db, image_root, mh, fh),
                     2 * width)):
                if shared is not None and shared in kept:
                    rec[key], rec[key + "_note"] = kept[shared]
                    continue
                img, note = draw()
                rec[key], rec[key + "_note"] = None, note
                if img is not None:
                    rec[key] = len(images)
                    images.append(jpeg_data_uri(img, w))
                    used += len(images[-1])
                if shared is not None:
                    kept[shared] = (rec[key], note)
            out[v][row["name"]] = rec
            done += 1
            if done >= 4 and used / done * len(order) > budget:
                width = max(MIN_WIDTH, int(0.85 * width))
    finally:
        for h in (mh, fh):
            if h is not None:
                h.close()
        _read.cache_clear()
    note = (f"figures of {left_out} of {n} query rows left out to stay within the report's size"
            if left_out else "")
    return out, images, note
