"""Stage 1: images -> features.h5 (points, lines and their wireframe), hloc's layout.

    python -m gluestick_loc.stages.extract --images DIR --export features.h5 \
        [--config sift_gluestick] [--list names.txt | --glob '**/*.jpg'] [key=value ...]
        [--executor dask --workers 4 | --scheduler ADDRESS] [--shard I/N]

One group per image, named by its path relative to the image root; see
``gluestick_loc.features`` for the datasets. Resumable (images already in the file are
skipped) and crash-safe (see ``gluestick_loc.utils.h5``). Each entry records its image's size and
mtime (``--hash-inputs``: its content); an image changed since is extracted again, and the log
names it (:mod:`gluestick_loc.provenance`). Names given in a list stay below the image root:
absolute names and ``..`` are refused. The units (images) run in this
process, on Dask or as one shard of a job array (``gluestick_loc.executors``).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Sequence

from .. import executors, provenance
from ..config import DEFAULT_CONFIG, load_config, to_dict
from ..features import to_storage
from ..models import build_extractor
from ..utils.fs import check_contained
from ..utils.h5 import H5Store
from ..utils.io import read_image
from ..cli import add_common_flags, add_hash_flag, cli_errors

logger = logging.getLogger(__name__)
# The code whose edits change this stage's outputs (provenance.code_digest).
CODE = ("models", "features", "stages.extract", "utils.io", "weights")
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff", ".webp")


def list_images(root: Path, names: Sequence[str] | None = None, glob: str | None = None,
                source: str = "image list") -> list[str]:
    """Image names relative to ``root``: the given list (each kept below the root, see
    :func:`check_contained`; ``source`` names where it came from), a glob, or every image below
    root. Files a glob matches that are not images (by extension) are skipped with a warning."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"Image directory not found: {root}")
    if names is not None:
        for n in names:
            check_contained(n, root, source)
        missing = [n for n in names if not (root / n).is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} listed images are not in {root}, e.g. {missing[:3]}")
        if not names:
            raise ValueError(f"{source} names no image: nothing to extract")
        return list(dict.fromkeys(names))
    paths = [p for p in (root.glob(glob) if glob else root.rglob("*")) if p.is_file()]
    found = sorted(p.relative_to(root).as_posix() for p in paths if p.suffix.lower() in IMAGE_EXTENSIONS)
    others = sorted(p.relative_to(root).as_posix() for p in paths if p.suffix.lower() not in IMAGE_EXTENSIONS)
    if others and glob:  # a whole-tree listing skips the dataset's other files (depth, poses) quietly
        logger.warning("%d files matching '%s' in %s are skipped: not an image extension (%s), e.g. %s",
                       len(others), glob, root, " ".join(IMAGE_EXTENSIONS), others[:3])
    if not found:
        raise FileNotFoundError(f"No images found in {root}" + (f" matching '{glob}'" if glob else ""))
    return found


def image_digests(root: str | Path, names: Sequence[str]) -> dict[str, str]:
    """``{name: file_stamp}`` of the images: what each feature entry records of its image."""
    return {n: provenance.file_stamp(Path(root) / n) for n in names}


@dataclass
class ExtractWork:
    """Features of images below ``image_dir``, by name (what a worker gets: settings and paths)."""

    extractor_conf: dict
    image_dir: str
    extractor: Any = None  # a ready extractor, local executor only

    def __call__(self, names: Sequence[str]):
        extractor = self.extractor or executors.cached("extractor", self.extractor_conf, build_extractor)
        for name in names:
            yield name, to_storage(extractor(read_image(Path(self.image_dir) / name)))


def read_list(path: Path) -> list[str]:
    """Image names of a text file, one a line (UTF-8)."""
    try:
        return [ln.strip() for ln in Path(path).read_text(encoding="utf-8").splitlines() if ln.strip()]
    except UnicodeDecodeError as err:
        raise ValueError(f"Image list {path} is not UTF-8 text (byte {err.start}: {err.reason})") from None


def main(conf, image_dir: str | Path, export_path: str | Path, image_list: Sequence[str] | None = None,
         glob: str | None = None, overwrite: bool = False, extractor=None,
         executor: executors.ExecutorConfig | dict | None = None) -> Path:
    """Extract features of the images below ``image_dir`` into ``export_path``.

    ``conf`` is the full configuration (its ``extractor`` section is used; its ``executor``
    section, or ``executor``, says where the images are processed). Returns the path.
    An existing file made with other extractor settings (see :mod:`gluestick_loc.provenance`)
    is recomputed.
    """
    conf = load_config(conf, sections=("extractor",))
    ex = executors.from_conf(conf, executor)
    if extractor is not None and ex.kind != "local":
        raise ValueError("A ready extractor object runs only with the local executor; pass settings instead")
    names = list_images(Path(image_dir), image_list, glob)
    export_path = Path(export_path)
    executors.connect(ex)
    prov = provenance_of(conf)
    overwrite = provenance.overwrite_flag(export_path, prov, overwrite, ex.shard)
    digests = image_digests(image_dir, names)
    with H5Store(export_path, overwrite=overwrite, shard=ex.shard) as store:
        todo = executors.plan(names, store, ex, digests=digests, what="images")
        if todo:
            provenance.begin(export_path, prov)
            work = ExtractWork(to_dict(conf.extractor), str(image_dir), extractor)
            executors.run(work, todo, store, ex, desc="extract", unit="img", digests=digests)
    if ex.shard is None:  # a shard leaves its parts to the merging run
        provenance.record(export_path, prov, units=digests)
    if todo:
        logger.info("Wrote features of %d images to %s.", len(todo), export_path)
    else:
        logger.info("All %d images%s already in %s.", len(names), " of this shard" if ex.shard else "", export_path)
    return export_path


def provenance_of(conf) -> provenance.Provenance:
    """What makes a features file: the extractor settings (images are units, by name)."""
    return provenance.Provenance("extract", {"extractor": to_dict(load_config(conf, sections=("extractor",)).extractor)},
                                 versions=provenance.code_versions(("numpy", "torch", "opencv", "pytlsd"), CODE))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", required=True, type=Path, help="image root")
    p.add_argument("--export", required=True, type=Path, help="output features.h5")
    p.add_argument("--config", default=DEFAULT_CONFIG, help="config name in configs/ or a YAML path")
    p.add_argument("--list", type=Path, help="text file of image names relative to the root")
    p.add_argument("--glob", help="glob below the root, e.g. '**/*.jpg'")
    p.add_argument("--overwrite", action="store_true")
    add_hash_flag(p)
    add_common_flags(p)
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    executors.add_cli_options(p)
    return p.parse_intermixed_args(argv)


@cli_errors
def cli(argv=None) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    args = parse_args(argv)
    provenance.hash_inputs(args.hash_inputs or None)
    conf = load_config(args.config, args.overrides, sections=("extractor",))  # checked before any work
    names = read_list(args.list) if args.list else None
    if names is not None:
        names = list_images(args.images, names, source=f"image list {args.list}")
    main(conf, args.images, args.export, names, args.glob, args.overwrite,
         executor=executors.from_conf(conf, None, **executors.cli_overrides(args)))


if __name__ == "__main__":
    cli()
