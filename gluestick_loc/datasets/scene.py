"""One localization scene: its images, cameras, poses and database geometry.

:func:`sevenscenes_scene` and :func:`inloc_scene` turn a dataset's files (read by the layouts
beside this module) into a :class:`Scene`; the stages then run on it from files
(:mod:`gluestick_loc.stages`: extract -> pairs -> match -> lift -> localize).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..utils.fs import check_contained, read_json
from .pairs import parse_pairs
from ..utils.geometry import Pose

logger = logging.getLogger(__name__)


@dataclass
class Scene:
    """One localization problem.

    name: label, e.g. ``7scenes/room``. image_root: folder the image names are relative to.
    query_camera(name) -> COLMAP camera dict. db_pose(name) -> world-to-camera pose of a
    database image (fallback for failed queries; may raise). db_geometry(name) -> lifting
    geometry (see :mod:`gluestick_loc.stages.lift`). gt: ``{result name: pose}`` or None.
    result_name(name) -> the name written to results.txt. thresholds: recall thresholds
    ((metres, degrees), ...). gt_errors: messages about queries left out of the evaluation.
    geometry_id: what db_geometry and query_camera read (dataset settings), recorded in the
    provenance of the lifted database and the localization. db_center(name) -> (3,) world
    camera centre of a database image, for display only (the report's 3D view), where a pose
    would be costly; None: the report draws the poses of db_pose. geometry_files(name) -> the
    files db_geometry(name) reads (depth, pose, XYZcut): their stamps go into each lifted entry's
    input digest, so a changed depth map or pose is lifted again.
    """

    name: str
    image_root: Path
    db_names: list[str]
    query_names: list[str]
    query_camera: Callable[[str], dict]
    db_pose: Callable[[str], Any]
    db_geometry: Callable[[str], Mapping]
    gt: dict[str, Pose] | None
    thresholds: Sequence[Sequence[float]]
    result_name: Callable[[str], str] = lambda n: n
    gt_errors: list[str] = field(default_factory=list)
    geometry_id: Mapping | None = None
    db_center: Callable[[str], np.ndarray] | None = None
    geometry_files: Callable[[str], Sequence[Path]] | None = None

    def __post_init__(self) -> None:
        if not self.db_names:
            raise ValueError(f"Scene {self.name} ({self.image_root}) has no database image: nothing to localize against")
        if not self.query_names:
            raise ValueError(f"Scene {self.name} ({self.image_root}) has no query: nothing to localize")


# ------------------------------------------------------------------------------- 7-Scenes


def _fill(template, scene: str) -> Path | None:
    return None if not template else Path(str(template).format(scene=scene))


def sevenscenes_camera(root: Path, camera: Mapping | None = None) -> dict:
    """The camera of a 7-Scenes scene: ``camera`` when given, else the ``camera`` of a
    ``synthetic.json`` in the scene folder (the generator writes it), else the 7-Scenes default."""
    from . import sevenscenes as ss

    if camera:
        return ss.camera_from_config(camera)
    meta = Path(root) / "synthetic.json"
    if meta.is_file():
        cam = read_json(meta, "scene description").get("camera")
        if cam:
            logger.info("Camera of %s from %s: %s", Path(root).name, meta, cam)
            return ss.camera_from_config(cam)
    return ss.camera_from_config(None)


def camera_K(cam: Mapping) -> np.ndarray:
    """(3, 3) K of a PINHOLE / SIMPLE_PINHOLE camera dict (COLMAP convention)."""
    p = cam["params"]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam["model"] == "SIMPLE_PINHOLE" else p[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def sevenscenes_scene(dataset: str | Path, scene: str, dataset_conf: Mapping | None = None,
                      thresholds: Sequence[Sequence[float]] | None = None) -> Scene:
    """The :class:`Scene` of one 7-Scenes scene folder ``dataset/scene``.

    ``dataset_conf`` (``configs/localization/sevenscenes.yaml``, ``dataset``): ``camera``,
    ``depth_dir`` (hloc's rendered depth), ``sfm_model`` (COLMAP pseudo ground truth: database
    poses and evaluation ground truth), ``test_list`` (hloc's ``list_test.txt``); ``{scene}`` in
    a path is replaced by the scene name."""
    from . import sevenscenes as ss
    from ..evaluation.localization import SEVENSCENES_THRESHOLDS

    root = Path(dataset) / scene
    if not root.is_dir():
        raise FileNotFoundError(f"7-Scenes scene folder not found: {root}")
    dconf = dict(dataset_conf or {})
    cam = sevenscenes_camera(root, dconf.get("camera"))
    K, size = camera_K(cam), (int(cam["width"]), int(cam["height"]))
    depth_dir, sfm = _fill(dconf.get("depth_dir"), scene), _fill(dconf.get("sfm_model"), scene)
    queries = ss.split_frames(root, "test", _fill(dconf.get("test_list"), scene))
    sfm_poses = ss.read_colmap_poses(sfm) if sfm else None  # cam_from_world

    def world_from_cam(name: str) -> np.ndarray:
        if sfm_poses is not None:
            if name not in sfm_poses:
                raise KeyError(f"{name} is not registered in the COLMAP model {sfm}")
            return ss.invert_pose(sfm_poses[name])
        return ss.read_pose(ss.pose_path(root, name))

    def geometry_files(name: str) -> list[Path]:
        depth = ss.rendered_depth_path(depth_dir, name) if depth_dir else ss.depth_path(root, name)
        return [depth, sfm if sfm else ss.pose_path(root, name)]

    def db_geometry(name: str) -> dict:
        src = ss.rendered_depth_path(depth_dir, name) if depth_dir else ss.depth_path(root, name)
        return {"depth": ss.read_depth(src, expected_size=size), "K": K, "world_from_cam": world_from_cam(name),
                "source": str(src), "rendered": bool(depth_dir)}  # hloc's rendered depth has no holes

    gt, gt_errors = {}, []
    for q in queries:
        try:
            gt[q] = Pose.from_world_from_cam(world_from_cam(q))
        except (OSError, ValueError, KeyError) as err:
            gt_errors.append(str(err))
            logger.warning("Query %s has no usable ground truth and is left out of the evaluation: %s", q, err)
    return Scene(
        name=f"7scenes/{scene}", image_root=root, db_names=ss.split_frames(root, "train"), query_names=queries,
        query_camera=lambda _n: dict(cam), db_pose=lambda n: Pose.from_world_from_cam(world_from_cam(n)),
        db_geometry=db_geometry, gt=gt, thresholds=[tuple(t) for t in thresholds or SEVENSCENES_THRESHOLDS],
        gt_errors=gt_errors, geometry_files=geometry_files,
        geometry_id={**{k: v for k, v in dconf.items() if k != "scenes"}, "scene": scene, "camera": cam})


def list_sevenscenes(dataset: str | Path) -> list[str]:
    """Scene folders of a 7-Scenes dataset: every folder with a ``TrainSplit.txt``."""
    if not Path(dataset).is_dir():
        raise FileNotFoundError(f"Dataset folder not found: {dataset}")
    scenes = sorted(p.name for p in Path(dataset).iterdir() if (p / "TrainSplit.txt").is_file())
    if not scenes:
        raise FileNotFoundError(f"No 7-Scenes scene (a folder with TrainSplit.txt) in {dataset}")
    return scenes


# ------------------------------------------------------------------------------- InLoc


def cutout_pose(root: str | Path, name: str, grid: int = 24) -> Pose:
    """World-to-camera pose of an InLoc cutout from its own XYZcut: PnP of a pixel grid with the
    cutout camera (:func:`gluestick_loc.datasets.inloc.cutout_camera`, 60 degree field of view)."""
    from . import inloc
    from ..localization.baseline import estimate_points_only

    xyz = inloc.cutout_world_points(root, name)
    H, W = xyz.shape[:2]
    v, u = np.meshgrid(np.linspace(0, H - 1, grid).round().astype(int), np.linspace(0, W - 1, grid).round().astype(int),
                       indexing="ij")
    X = xyz[v.ravel(), u.ravel()]
    ok = np.isfinite(X).all(axis=1)
    x = np.stack([u.ravel(), v.ravel()], axis=1)[ok] + 0.5
    pose, info = estimate_points_only(x, X[ok], inloc.cutout_camera(W, H), max_error=4.0)
    if pose is None:
        raise ValueError(f"Cannot recover the pose of cutout {name} from its XYZcut: {info['reason']}")
    return pose


def inloc_scene(dataset: str | Path, pairs: str | Path | None = None, gt_path: str | Path | None = None,
                thresholds: Sequence[Sequence[float]] | None = None) -> Scene:
    """The :class:`Scene` of an InLoc root. With ``pairs`` (e.g. ``pairs-query-netvlad40.txt``)
    its queries and the database cutouts it names are used, else all queries and cutouts.
    ``gt_path``: query poses ``name qw qx qy qz tx ty tz`` (basenames; default
    ``query_poses_gt.txt`` of the root when present). Results name queries by basename, as hloc.
    A failed query falls back to the pose of its top-1 cutout (:func:`cutout_pose`)."""
    from . import inloc
    from ..evaluation.localization import INLOC_THRESHOLDS
    from ..localization.results import read_results

    root = Path(dataset)
    if not root.is_dir():
        raise FileNotFoundError(f"InLoc dataset folder not found: {root}")
    if pairs is not None:
        given = parse_pairs(pairs)
        for q, r in given:
            check_contained(q, root, f"Pairs file {pairs}"), check_contained(r, root, f"Pairs file {pairs}")
        queries = list(dict.fromkeys(q for q, _ in given))
        db_names = sorted({r for _, r in given if (root / r).is_file()})
        if not db_names:
            raise FileNotFoundError(f"None of the database images of {pairs} exists below {root}")
    else:
        queries, db_names = inloc.list_queries(root), inloc.list_cutouts(root)
    queries = [q for q in queries if (root / q).is_file()] or queries
    if gt_path is None and (root / inloc.GT_POSES_FILE).is_file():
        gt_path = root / inloc.GT_POSES_FILE
    gt = None
    if gt_path is not None:
        basenames = {Path(q).name for q in queries}
        gt = {n: p for n, p in read_results(gt_path).items() if n in basenames}
        missing = basenames - set(gt)
        if missing:
            logger.warning("%d queries have no ground truth in %s and are not evaluated, e.g. %s",
                           len(missing), gt_path, sorted(missing)[:3])
    cameras: dict[str, dict] = {}

    def query_camera(name: str) -> dict:
        if name not in cameras:
            cameras[name] = inloc.query_camera_from_image(root / name)
        return cameras[name]

    def db_geometry(name: str) -> dict:
        mat = inloc.xyz_path(root, name)
        return {"xyz": inloc.read_xyz(mat), "T": inloc.read_alignment(inloc.alignment_path(root, name)),
                "source": str(mat)}

    def db_center(name: str) -> np.ndarray:
        # A cutout is rendered from its scan's position: the scan frame's origin in the world.
        return inloc.read_alignment(inloc.alignment_path(root, name))[:3, 3]

    def geometry_files(name: str) -> list[Path]:
        try:
            return [inloc.xyz_path(root, name), inloc.alignment_path(root, name)]
        except ValueError:  # not a cutout name with a scan: db_geometry reports it
            return [inloc.xyz_path(root, name)]

    return Scene(name="inloc", image_root=root, db_names=db_names, query_names=queries, query_camera=query_camera,
                 db_pose=lambda n: cutout_pose(root, n), db_geometry=db_geometry, gt=gt, db_center=db_center,
                 geometry_files=geometry_files,
                 thresholds=[tuple(t) for t in thresholds or INLOC_THRESHOLDS], result_name=lambda n: Path(n).name,
                 geometry_id={"dataset": "inloc"})
