"""7-Scenes localization with points and lines (the paper's Sec. 4.4, LIMAP-style on hloc).

    python -m pipelines.sevenscenes --dataset DIR --outputs DIR [--scenes chess stairs ...]
        [--pairs FILE] [--config FILE] [--variants points_lines ...] [key=value ...]

``--dataset`` holds one folder per scene (``{scene}/seq-XX/frame-XXXXXX.color.png`` ...,
``TrainSplit.txt`` / ``TestSplit.txt``); by default every folder with a ``TrainSplit.txt`` is
a scene. ``--pairs`` is an hloc pairs file (``{scene}`` in the path is replaced by the scene
name, e.g. ``pairs/7scenes_{scene}/pairs-query-densevlad10.txt``); without it, pairs come from
the weight-free retrieval. For each scene, ``{outputs}/{scene}/`` gets features.h5, pairs.txt,
matches.h5, lifted.h5 and one folder per method variant with results.txt (names
``seq-XX/frame-XXXXXX.color.png``, world-to-camera), logs.jsonl, metrics.json and figures/.
A summary table over scenes and variants is printed and written to ``{outputs}/summary.md``
and ``summary.json``.

Real 7-Scenes options (``configs/localization/sevenscenes.yaml``, ``dataset.*``, ``{scene}`` is
replaced by the scene name): ``depth_dir`` hloc's rendered depth
(``.../depth/7scenes_{scene}``, holding ``train/depth/seq01_frame-000000.pose.depth.tiff``),
``sfm_model`` the COLMAP pseudo ground truth (``.../7scenes_sfm_triangulated/{scene}/triangulated``,
database poses and evaluation ground truth) and ``test_list`` (hloc's ``list_test.txt``).
The camera is ``dataset.camera`` or, when null, the ``camera`` of a ``synthetic.json`` written
by the generator into the scene folder, else PINHOLE 640x480 f = 525, c = (320, 240).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from gluestick_loc.datasets import sevenscenes as ss
from gluestick_loc.evaluation.localization import SEVENSCENES_THRESHOLDS
from gluestick_loc.utils.geometry import Pose

from . import common

logger = logging.getLogger("pipelines.sevenscenes")
DEFAULT_CONFIG = "localization/sevenscenes"


def _fill(template, scene: str) -> Path | None:
    return None if not template else Path(str(template).format(scene=scene))


def scene_camera(root: Path, conf) -> dict:
    cam_conf = conf.dataset.get("camera")
    if cam_conf:
        return ss.camera_from_config(cam_conf)
    meta = root / "synthetic.json"
    if meta.is_file():
        cam = json.loads(meta.read_text()).get("camera")
        if cam:
            logger.info("Camera of %s from %s: %s", root.name, meta, cam)
            return ss.camera_from_config(cam)
    return ss.camera_from_config(None)


def camera_K(cam: dict) -> np.ndarray:
    p = cam["params"]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam["model"] == "SIMPLE_PINHOLE" else p[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def build_task(dataset: Path, scene: str, conf) -> common.Task:
    """A :class:`common.Task` for one 7-Scenes scene folder."""
    root = Path(dataset) / scene
    if not root.is_dir():
        raise FileNotFoundError(f"7-Scenes scene folder not found: {root}")
    dconf = conf.dataset
    cam = scene_camera(root, conf)
    K = camera_K(cam)
    size = (int(cam["width"]), int(cam["height"]))
    depth_dir = _fill(dconf.get("depth_dir"), scene)
    sfm = _fill(dconf.get("sfm_model"), scene)
    test_list = _fill(dconf.get("test_list"), scene)

    db_names = ss.split_frames(root, "train")
    queries = ss.split_frames(root, "test", test_list)
    sfm_poses = ss.read_colmap_poses(sfm) if sfm else None  # cam_from_world

    def world_from_cam(name: str) -> np.ndarray:
        if sfm_poses is not None:
            if name not in sfm_poses:
                raise KeyError(f"{name} is not registered in the COLMAP model {sfm}")
            return ss.invert_pose(sfm_poses[name])
        return ss.read_pose(ss.pose_path(root, name))

    def db_geometry(name: str) -> dict:
        src = ss.rendered_depth_path(depth_dir, name) if depth_dir else ss.depth_path(root, name)
        depth = ss.read_depth(src, expected_size=size)
        return {"depth": depth, "K": K, "world_from_cam": world_from_cam(name), "source": str(src)}

    gt, gt_errors = {}, []
    for q in queries:
        try:
            gt[q] = Pose.from_world_from_cam(world_from_cam(q))
        except (OSError, ValueError, KeyError) as err:
            gt_errors.append(str(err))
            logger.warning("Query %s has no usable ground truth and is left out of the evaluation: %s", q, err)
    return common.Task(
        name=f"7scenes/{scene}", image_root=root, db_names=db_names, query_names=queries,
        query_camera=lambda _n: dict(cam), db_pose=lambda n: Pose.from_world_from_cam(world_from_cam(n)),
        db_geometry=db_geometry, gt=gt, thresholds=[tuple(t) for t in conf.evaluation.thresholds]
        or SEVENSCENES_THRESHOLDS, gt_errors=gt_errors,
        geometry_id={**{k: v for k, v in common.to_dict(dconf).items() if k != "scenes"}, "scene": scene, "camera": cam})


def list_scenes(dataset: Path) -> list[str]:
    if not Path(dataset).is_dir():
        raise FileNotFoundError(f"Dataset folder not found: {dataset}")
    scenes = sorted(p.name for p in Path(dataset).iterdir() if (p / "TrainSplit.txt").is_file())
    if not scenes:
        raise FileNotFoundError(f"No 7-Scenes scene (a folder with TrainSplit.txt) in {dataset}")
    return scenes


def run(dataset: Path, outputs: Path, scenes: Sequence[str] | None = None, pairs: str | None = None,
        config: str | Path = DEFAULT_CONFIG, overrides: Sequence[str] = (), variants: Sequence[str] | None = None,
        summary: bool = True, conf=None) -> dict[str, dict]:
    """Run the pipeline on the scenes; returns ``{task name: {variant: metrics}}``.

    ``conf``: an already loaded pipeline config (``config`` and ``overrides`` are then unused)."""
    conf = conf if conf is not None else common.load_pipeline_config(config, overrides)
    scenes = list(scenes or conf.dataset.get("scenes") or list_scenes(dataset))
    results = {}
    for scene in scenes:
        task = build_task(dataset, scene, conf)
        logger.info("%s: %d database images, %d queries.", task.name, len(task.db_names), len(task.query_names))
        results[task.name] = common.run_task(task, conf, Path(outputs) / scene, _fill(pairs, scene), variants)
    if summary:
        common.write_summary(Path(outputs), results, common.to_dict(conf.variants))
    return results


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="folder of 7-Scenes scene folders")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument("--scenes", nargs="+", help="scene folder names (default: all)")
    p.add_argument("--pairs", help="hloc pairs file; '{scene}' is replaced by the scene name")
    p.add_argument("--config", default=DEFAULT_CONFIG, help="localization config name or YAML path")
    p.add_argument("--variants", nargs="+", help="method variants of the config to run (default: all)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    return common.split_overrides(p.parse_args(argv))


@common.cli_errors
def main(argv=None) -> None:
    common.setup_logging()
    a = parse_args(argv)
    run(a.dataset, a.outputs, a.scenes, a.pairs, a.config, a.overrides, a.variants)


if __name__ == "__main__":
    main()
