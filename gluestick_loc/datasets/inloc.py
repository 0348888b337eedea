"""InLoc dataset layout: database cutouts with scan points, alignments, iPhone 7 queries.

Layout (relative to the dataset root, the names the pairs files use)::

    database/cutouts/<floor>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg
    database/cutouts/<floor>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg.mat   XYZcut
    database/alignments/<floor>/transformations/<bldg>_trans_<scan>.txt          P_after_GICP
    query/iphone7/IMG_XXXX.JPG

Coordinate conventions:

* ``XYZcut`` (H, W, 3) holds, for every cutout pixel, the 3D point in the SCAN frame (NaN where the
  scanner had no return). ``P_after_GICP`` (4x4, lines 8-11 of the alignment file) maps scan to
  world: ``X_world = P[:3, :3] @ X_scan + P[:3, 3]``.
* Query camera: SIMPLE_PINHOLE with f = 4032 * 28 / 36 px at the full 4032 px width (scaled with
  the image), principal point at the image centre ``(W/2, H/2)`` (COLMAP convention, pixel centres
  at +0.5), as hloc uses it.
* Database cutout camera: the real cutouts are 1600x1200 perspective views rendered from the
  panoramic scans; we take a 60 degree horizontal field of view (as described for InLoc; the data
  files do not store it and it was not checked against them), i.e. f = 800 / tan(30 deg)
  ~ 1385.6 px, c = (800, 600). Localization does not need it (the 3D points come from
  ``XYZcut``); :func:`cutout_camera` gives it for any size at that field of view, which is exactly
  how the synthetic generator renders its cutouts.
* Pose files (ground truth and results): ``name qw qx qy qz tx ty tz`` per line, world-to-camera
  (``x_cam = R(q) @ X_world + t``), names are query basenames (``IMG_0801.JPG``), as in hloc.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io

from ..utils.geometry import qvec_to_rotmat, rotmat_to_qvec  # noqa: F401  (re-exported)

QUERY_DIR = "query/iphone7"
CUTOUT_DIR = "database/cutouts"
ALIGNMENT_DIR = "database/alignments"
QUERY_FULL_WIDTH = 4032
QUERY_FOCAL_FULL = 4032.0 * 28.0 / 36.0
CUTOUT_SIZE = (1600, 1200)
GT_POSES_FILE = "query_poses_gt.txt"  # written by the synthetic generator (the real GT is not public)
CUTOUT_HFOV_DEG = 60.0

_CUTOUT_RE = re.compile(r"^(?P<bldg>[A-Za-z]+)_cutout_(?P<scan>[^_]+)_(?P<yaw>-?\d+)_(?P<pitch>-?\d+)\.jpg$")


class InLocFormatError(ValueError):
    """An InLoc file that exists but does not hold what the layout promises."""


# ----------------------------------------------------------------------------- names


@dataclass(frozen=True)
class CutoutName:
    """The parts of ``database/cutouts/<floor>/<scan>/<bldg>_cutout_<scan>_<yaw>_<pitch>.jpg``."""

    floor: str
    scan: str
    building: str
    yaw: int
    pitch: int

    @property
    def name(self) -> str:
        return f"{CUTOUT_DIR}/{self.floor}/{self.scan}/{self.building}_cutout_{self.scan}_{self.yaw}_{self.pitch}.jpg"


def parse_cutout_name(name: str) -> CutoutName:
    """Split a cutout name (relative path ending ``<floor>/<scan>/<file>.jpg``) into its parts."""
    parts = Path(name).parts
    if len(parts) < 3:
        raise ValueError(f"Not an InLoc cutout name (need <floor>/<scan>/<file>.jpg): {name!r}")
    m = _CUTOUT_RE.match(parts[-1])
    if m is None:
        raise ValueError(f"Not an InLoc cutout file name <bldg>_cutout_<scan>_<yaw>_<pitch>.jpg: {name!r}")
    if m["scan"] != parts[-2]:
        raise ValueError(f"Cutout {name!r}: scan id {m['scan']!r} does not match its folder {parts[-2]!r}")
    return CutoutName(parts[-3], parts[-2], m["bldg"], int(m["yaw"]), int(m["pitch"]))


def is_query_name(name: str) -> bool:
    return name.startswith(QUERY_DIR + "/")


def list_cutouts(root: str | Path) -> list[str]:
    """Sorted cutout names ``database/cutouts/<floor>/<scan>/<file>.jpg`` below ``root``."""
    base = Path(root) / CUTOUT_DIR
    if not base.is_dir():
        raise FileNotFoundError(f"No InLoc cutouts folder: {base}")
    return sorted(p.relative_to(root).as_posix() for p in base.glob("*/*/*_cutout_*.jpg"))


def list_queries(root: str | Path) -> list[str]:
    """Sorted query names ``query/iphone7/IMG_XXXX.JPG`` below ``root``."""
    base = Path(root) / QUERY_DIR
    if not base.is_dir():
        raise FileNotFoundError(f"No InLoc query folder: {base}")
    return sorted(p.relative_to(root).as_posix() for p in base.iterdir()
                  if p.suffix.lower() == ".jpg" and p.is_file())


def xyz_path(root: str | Path, cutout: str) -> Path:
    """``<root>/<cutout>.mat`` (the real files are named ``<name>.jpg.mat``)."""
    return Path(root) / f"{cutout}.mat"


def alignment_path(root: str | Path, cutout: str) -> Path:
    """``<root>/database/alignments/<floor>/transformations/<bldg>_trans_<scan>.txt``."""
    c = parse_cutout_name(cutout)
    return Path(root) / ALIGNMENT_DIR / c.floor / "transformations" / f"{c.building}_trans_{c.scan}.txt"


# ----------------------------------------------------------------------------- files


def read_xyz(mat_path: str | Path) -> np.ndarray:
    """``XYZcut`` of a cutout: float64 (H, W, 3) scan-frame points, NaN where missing."""
    mat_path = Path(mat_path)
    if not mat_path.is_file():
        raise FileNotFoundError(f"Cutout point file not found: {mat_path}")
    try:
        data = scipy.io.loadmat(mat_path, variable_names=["XYZcut"])
    except Exception as err:  # scipy raises several types for corrupt files
        raise InLocFormatError(f"Cannot read MATLAB file {mat_path}: {err}") from err
    if "XYZcut" not in data:
        raise InLocFormatError(f"{mat_path} has no 'XYZcut' variable")
    xyz = np.asarray(data["XYZcut"], np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise InLocFormatError(f"{mat_path}: XYZcut has shape {xyz.shape}, expected (H, W, 3)")
    return xyz


def read_alignment(path: str | Path) -> np.ndarray:
    """``P_after_GICP`` (4x4 scan-to-world) from lines 8-11 of an InLoc transformation file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Alignment file not found: {path}")
    lines = path.read_text().splitlines()
    if len(lines) < 11:
        raise InLocFormatError(f"{path}: {len(lines)} lines, expected P_after_GICP on lines 8-11")
    try:
        P = np.array([[float(x) for x in lines[i].split()] for i in range(7, 11)])
    except ValueError as err:
        raise InLocFormatError(f"{path}: lines 8-11 are not numbers: {err}") from err
    if P.shape != (4, 4) or not np.all(np.isfinite(P)):
        raise InLocFormatError(f"{path}: lines 8-11 do not form a finite 4x4 matrix")
    if not np.allclose(P[3], [0, 0, 0, 1], atol=1e-6):
        raise InLocFormatError(f"{path}: last row of P_after_GICP is {P[3]}, expected [0 0 0 1]")
    return P


def transform_points(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply the 4x4 rigid ``P`` to points (..., 3); NaN points stay NaN."""
    return xyz @ P[:3, :3].T + P[:3, 3]


def cutout_world_points(root: str | Path, cutout: str) -> np.ndarray:
    """(H, W, 3) world coordinates of the cutout's scan points (``P_after_GICP`` applied), NaN holes."""
    return transform_points(read_alignment(alignment_path(root, cutout)), read_xyz(xyz_path(root, cutout)))


# ----------------------------------------------------------------------------- cameras


def query_camera(width: int, height: int) -> dict:
    """SIMPLE_PINHOLE camera of an iPhone 7 query of this size: f scaled from 4032 px width."""
    f = QUERY_FOCAL_FULL * max(width, height) / QUERY_FULL_WIDTH
    return {"model": "SIMPLE_PINHOLE", "width": int(width), "height": int(height),
            "params": [f, width / 2.0, height / 2.0]}


def query_camera_from_image(path: str | Path) -> dict:
    """:func:`query_camera` for the image at ``path`` as the features see it: the size after its EXIF
    orientation (a portrait photo stored landscape with an orientation tag is portrait here too)."""
    from ..utils.io import image_size

    return query_camera(*image_size(path))


def cutout_camera(width: int = CUTOUT_SIZE[0], height: int = CUTOUT_SIZE[1],
                  hfov_deg: float = CUTOUT_HFOV_DEG) -> dict:
    """PINHOLE camera of a database cutout: square pixels, ``hfov_deg`` across the width,
    principal point at the centre (COLMAP convention). Default: the real 1600x1200 cutouts."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2)
    return {"model": "PINHOLE", "width": int(width), "height": int(height),
            "params": [float(f), float(f), width / 2.0, height / 2.0]}


# ----------------------------------------------------------------------------- poses


def read_poses(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``name qw qx qy qz tx ty tz`` file into ``{name: cam_from_world 4x4}``.

    ``#`` comments and blank lines are skipped; a malformed line raises a ValueError naming the
    file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Pose file not found: {path}")
    poses: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        try:
            if len(fields) != 8:
                raise ValueError(f"expected 8 fields, got {len(fields)}")
            q = np.array(fields[1:5], np.float64)
            t = np.array(fields[5:8], np.float64)
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or np.linalg.norm(q) < 1e-9:
                raise ValueError("non-finite values or zero quaternion")
        except ValueError as err:
            raise ValueError(f"{path}:{lineno}: bad pose line {line!r}: {err}") from None
        T = np.eye(4)
        T[:3, :3] = qvec_to_rotmat(q)
        T[:3, 3] = t
        poses[fields[0]] = T
    return poses


def write_poses(path: str | Path, poses: dict[str, np.ndarray]) -> Path:
    """Write ``{name: cam_from_world 4x4}`` as ``name qw qx qy qz tx ty tz`` lines, in dict order."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for name, T in poses.items():
        q = rotmat_to_qvec(np.asarray(T)[:3, :3])
        t = np.asarray(T)[:3, 3]
        lines.append(f"{name} " + " ".join(f"{x:.10g}" for x in (*q, *t)) + "\n")
    path.write_text("".join(lines))
    return path
