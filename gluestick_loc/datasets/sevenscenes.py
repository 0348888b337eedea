"""Microsoft 7-Scenes layout: frames, splits, poses, depth.

Layout of one scene root (e.g. ``7scenes/stairs``)::

    seq-01/frame-000000.color.png   640x480 RGB
    seq-01/frame-000000.depth.png   uint16 millimetres, 0 and 65535 = invalid
    seq-01/frame-000000.pose.txt    4x4 world_from_cam (camera-to-world), metres
    TrainSplit.txt, TestSplit.txt   one ``sequenceN`` per line -> folder ``seq-0N``

Image names are relative to the scene root: ``seq-01/frame-000000.color.png`` (hloc's naming,
also used in its ``list_test.txt`` and results files).

hloc/LIMAP use depth rendered from the scene mesh instead of the raw (unregistered) Kinect depth:
``{depth_root}/train/depth/seq01_frame-000000.pose.depth.tiff`` (millimetres), see
:func:`rendered_depth_path`; and poses from an SfM model (``7scenes_sfm_triangulated/{scene}/
triangulated``), see :func:`read_colmap_poses`.

Camera: PINHOLE 640x480, f = 525, c = (320, 240) by default (COLMAP convention, pixel centres at
+0.5), overridable with a config dict of the same shape.

Pose conventions: :func:`read_pose` returns ``world_from_cam`` (as stored in pose.txt);
:func:`read_colmap_poses` returns ``cam_from_world`` (as COLMAP stores it). Use
:func:`invert_pose` to go between them.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import cv2
import numpy as np

from ..utils.geometry import invert_pose  # noqa: F401  (re-exported)

DEFAULT_CAMERA = {"model": "PINHOLE", "width": 640, "height": 480, "params": [525.0, 525.0, 320.0, 240.0]}
INVALID_DEPTH_VALUES = (0, 65535)

_SEQ_RE = re.compile(r"^sequence(\d+)$", re.IGNORECASE)
_NAME_RE = re.compile(r"^(seq-\d+)/(frame-\d+)\.color\.png$")


class SevenScenesFormatError(ValueError):
    """A 7-Scenes file that exists but does not hold what the layout promises."""


# ----------------------------------------------------------------------------- camera


def camera_from_config(conf: Mapping | None = None) -> dict:
    """The scene camera: :data:`DEFAULT_CAMERA` updated with the keys of ``conf``.

    ``conf`` may hold any of ``model``, ``width``, ``height``, ``params`` (e.g. an omegaconf node).
    """
    cam = {k: (list(v) if k == "params" else v) for k, v in DEFAULT_CAMERA.items()}
    if conf:
        for k in ("model", "width", "height", "params"):
            if k in conf and conf[k] is not None:
                cam[k] = [float(x) for x in conf[k]] if k == "params" else conf[k]
    cam["width"], cam["height"] = int(cam["width"]), int(cam["height"])
    return cam


# ----------------------------------------------------------------------------- frames and splits


def sequence_folder(entry: str) -> str:
    """``sequence2`` -> ``seq-02`` (7-Scenes split files); ``seq-02`` is returned as is."""
    entry = entry.strip()
    m = _SEQ_RE.match(entry)
    if m:
        return f"seq-{int(m.group(1)):02d}"
    if re.fullmatch(r"seq-\d+", entry):
        return entry
    raise ValueError(f"Not a 7-Scenes sequence entry: {entry!r}")


def read_split_file(path: str | Path) -> list[str]:
    """Sequence folders (``seq-0N``) listed in a ``TrainSplit.txt`` / ``TestSplit.txt``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Split file not found: {path}")
    seqs = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.strip().startswith("#"):
            continue
        try:
            seqs.append(sequence_folder(line))
        except ValueError as err:
            raise SevenScenesFormatError(f"{path}:{lineno}: {err}") from None
    return seqs


def read_split(scene_root: str | Path, split: str) -> list[str]:
    """Sequence folders of the ``"train"`` or ``"test"`` split of a scene."""
    files = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
    if split not in files:
        raise ValueError(f"Unknown split {split!r}; expected 'train' or 'test'")
    return read_split_file(Path(scene_root) / files[split])


def read_image_list(path: str | Path) -> list[str]:
    """Image names from an hloc-style list file (``list_test.txt``): one name per line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Image list not found: {path}")
    names = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name = line.split()[0]
        if not _NAME_RE.match(name):
            raise SevenScenesFormatError(
                f"{path}:{lineno}: {name!r} is not a 7-Scenes name seq-XX/frame-XXXXXX.color.png")
        names.append(name)
    return names


def list_sequences(scene_root: str | Path) -> list[str]:
    """Sorted ``seq-XX`` folders of a scene."""
    root = Path(scene_root)
    if not root.is_dir():
        raise FileNotFoundError(f"7-Scenes scene folder not found: {root}")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and re.fullmatch(r"seq-\d+", p.name))


def list_frames(scene_root: str | Path, sequences: Iterable[str] | None = None) -> list[str]:
    """Sorted frame names ``seq-XX/frame-XXXXXX.color.png`` of the given (default: all) sequences."""
    root = Path(scene_root)
    seqs = list_sequences(root) if sequences is None else [sequence_folder(s) for s in sequences]
    names = []
    for seq in seqs:
        folder = root / seq
        if not folder.is_dir():
            raise FileNotFoundError(f"Sequence folder not found: {folder}")
        names += sorted(f"{seq}/{p.name}" for p in folder.glob("frame-*.color.png"))
    return names


def split_frames(scene_root: str | Path, split: str, list_file: str | Path | None = None) -> list[str]:
    """Frames of a split: from ``list_file`` (hloc ``list_test.txt``) if given, else from the
    sequences in ``TrainSplit.txt`` / ``TestSplit.txt``."""
    if list_file is not None:
        return read_image_list(list_file)
    return list_frames(scene_root, read_split(scene_root, split))


def frame_stem(name: str) -> str:
    """``seq-01/frame-000000.color.png`` -> ``seq-01/frame-000000``."""
    m = _NAME_RE.match(name)
    if m is None:
        raise ValueError(f"Not a 7-Scenes frame name seq-XX/frame-XXXXXX.color.png: {name!r}")
    return f"{m.group(1)}/{m.group(2)}"


def color_path(scene_root: str | Path, name: str) -> Path:
    return Path(scene_root) / name


def depth_path(scene_root: str | Path, name: str) -> Path:
    return Path(scene_root) / f"{frame_stem(name)}.depth.png"


def pose_path(scene_root: str | Path, name: str) -> Path:
    return Path(scene_root) / f"{frame_stem(name)}.pose.txt"


def rendered_depth_path(depth_root: str | Path, name: str, split: str = "train") -> Path:
    """hloc's rendered depth of a frame:
    ``{depth_root}/{split}/depth/seq01_frame-000000.pose.depth.tiff``."""
    seq, frame = frame_stem(name).split("/")
    return Path(depth_root) / split / "depth" / f"{seq.replace('-', '')}_{frame}.pose.depth.tiff"


# ----------------------------------------------------------------------------- poses


def validate_rigid(T: np.ndarray, source: str, tol: float = 1e-3) -> np.ndarray:
    """Check that ``T`` is a finite 4x4 rigid transform; errors name ``source``."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise SevenScenesFormatError(f"{source}: pose has shape {T.shape}, expected (4, 4)")
    if not np.all(np.isfinite(T)):
        raise SevenScenesFormatError(f"{source}: pose contains NaN or inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise SevenScenesFormatError(f"{source}: last pose row is {T[3]}, expected [0 0 0 1]")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise SevenScenesFormatError(
            f"{source}: pose rotation is not a rotation (|R^T R - I| = {err:.2e}, det = {np.linalg.det(R):.3f})")
    return T


def read_pose(path: str | Path) -> np.ndarray:
    """world_from_cam (4x4, metres) from a 7-Scenes ``.pose.txt`` (whitespace/tab separated).

    Raises FileNotFoundError or SevenScenesFormatError (wrong shape, NaN, non-rigid rotation)
    naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Pose file not found: {path}")
    try:
        rows = [[float(x) for x in line.split()] for line in path.read_text().splitlines() if line.strip()]
    except ValueError as err:
        raise SevenScenesFormatError(f"{path}: not a numeric 4x4 matrix: {err}") from None
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        raise SevenScenesFormatError(f"{path}: expected 4 rows of 4 numbers, got {[len(r) for r in rows]}")
    return validate_rigid(np.array(rows), str(path))


def read_poses(scene_root: str | Path, names: Iterable[str]) -> dict[str, np.ndarray]:
    """``{name: world_from_cam}`` from the frames' pose.txt files."""
    return {n: read_pose(pose_path(scene_root, n)) for n in names}


def read_colmap_poses(model_path: str | Path) -> dict[str, np.ndarray]:
    """``{image name: cam_from_world 4x4}`` of the registered images of a COLMAP model
    (text or binary), e.g. hloc's ``7scenes_sfm_triangulated/{scene}/triangulated``."""
    import pycolmap

    model_path = Path(model_path)
    if not model_path.is_dir():
        raise FileNotFoundError(f"COLMAP model folder not found: {model_path}")
    try:
        rec = pycolmap.Reconstruction(str(model_path))
    except Exception as err:  # pycolmap raises a generic error for missing/corrupt files
        raise SevenScenesFormatError(f"Cannot read COLMAP model {model_path}: {err}") from err
    poses = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        T = np.eye(4)
        T[:3, :] = image.cam_from_world().matrix()
        poses[image.name] = validate_rigid(T, f"{model_path} image {image.name}")
    return poses


# ----------------------------------------------------------------------------- depth


def read_depth(path_or_name: str | Path, scene_root: str | Path | None = None,
               depth_root: str | Path | None = None, split: str = "train",
               expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Depth in metres, float32 (H, W), NaN where invalid.

    ``path_or_name`` is a depth file (``.depth.png`` or a rendered ``.tiff``, both millimetres)
    or a frame name ``seq-XX/frame-XXXXXX.color.png``, resolved to the rendered depth
    (:func:`rendered_depth_path`) when ``depth_root`` is given, else to the frame's own
    ``.depth.png`` below ``scene_root``. Values 0, 65535 and non-finite values are invalid.
    ``expected_size`` is (W, H).

    Raises FileNotFoundError (missing file), SevenScenesFormatError (unreadable, wrong size or
    no valid pixel), each naming the file.
    """
    p = Path(path_or_name)
    if _NAME_RE.match(str(path_or_name)) and not p.is_file():
        if depth_root is not None:
            p = rendered_depth_path(depth_root, str(path_or_name), split)
        elif scene_root is not None:
            p = depth_path(scene_root, str(path_or_name))
        else:
            raise ValueError(f"Frame name {path_or_name!r} needs scene_root or depth_root to find its depth")
    if not p.is_file():
        raise FileNotFoundError(f"Depth file not found: {p}")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise SevenScenesFormatError(f"Cannot decode depth image {p}")
    if raw.ndim != 2:
        raise SevenScenesFormatError(f"{p}: depth has shape {raw.shape}, expected a single channel")
    if expected_size is not None and (raw.shape[1], raw.shape[0]) != tuple(expected_size):
        raise SevenScenesFormatError(
            f"{p}: depth is {raw.shape[1]}x{raw.shape[0]}, expected {expected_size[0]}x{expected_size[1]}")
    depth = raw.astype(np.float32)
    invalid = ~np.isfinite(depth) | (depth <= 0)
    if np.issubdtype(raw.dtype, np.integer):
        invalid |= np.isin(raw, INVALID_DEPTH_VALUES)
    depth = depth / 1000.0
    depth[invalid] = np.nan
    if invalid.all():
        raise SevenScenesFormatError(f"{p}: depth has no valid pixel")
    return depth


def backproject(depth: np.ndarray, camera: Mapping, world_from_cam: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) points of every pixel centre with its depth; camera frame, or world frame when
    ``world_from_cam`` is given. Pixel (col i, row j) has its centre at (i + 0.5, j + 0.5) in
    COLMAP coordinates. Invalid (NaN) depth gives NaN points."""
    fx, fy, cx, cy = _pinhole_params(camera)
    h, w = depth.shape
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pts = np.stack([(i - cx) / fx * depth, (j - cy) / fy * depth, depth], -1).astype(np.float64)
    if world_from_cam is not None:
        T = np.asarray(world_from_cam)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    return pts


def _pinhole_params(camera: Mapping) -> tuple[float, float, float, float]:
    model, p = camera["model"], list(camera["params"])
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2]
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3]
    raise ValueError(f"Expected a PINHOLE or SIMPLE_PINHOLE camera, got {model!r}")
