"""A real-image training corpus built reproducibly from Debian package names.

::

    python -m gluestick_loc.training.corpus build --out outputs/corpus     # the packages of assets/corpus.yaml
    python -m gluestick_loc.training.corpus build --packages mate-backgrounds ufoai-textures --out DIR [--config YAML]
    python -m gluestick_loc.training.corpus verify DIR
    python -m gluestick_loc.training.corpus reserved --dirs tests/data gluestick_loc/assets --out FILE

The shipped config (``gluestick_loc/assets/corpus.yaml``: packages, include / exclude patterns,
sizes) and reserved list (``gluestick_loc/assets/corpus_reserved.json``) sit beside the shipped
model, outside ``configs/`` (whose files are the pipelines' and training's configs).

``build`` fetches each package (``apt-get download`` into ``--cache``, or a ``.deb`` already there),
reads its JPEG/PNG images (also inside zip / pk3 archives; one per multi-resolution wallpaper
folder), decodes each (corrupt ones are skipped and listed with the reason), drops small and flat
ones and **reserved** ones (evaluation images, by sha256 of the file or by perceptual hash of a
re-encoded copy), area-resizes to at most ``max_side`` pixels, removes near-duplicates (64-bit DCT
hash, Hamming distance <= ``hamming``, the first in package order kept) and writes
``DIR/images/<package>/<hash>.jpg`` and ``DIR/manifest.json``:

* ``images``: per image ``file`` (relative to DIR), ``sha256`` (of that file), ``source_sha256``,
  ``package``, ``version``, ``path`` inside the package, ``width``/``height`` (written),
  ``source_width``/``source_height``, ``licence``, ``phash``;
* ``skipped``: per image left out, its package, path and ``reason`` (corrupt: why; small, flat,
  reserved: which reserved image, duplicate / near-duplicate: of which file);
* ``packages``: version, ``.deb`` sha256, licence, the copyright file copied to
  ``DIR/licences/<package>.copyright``; ``counts`` per package and in total.

Every file is written atomically. Each package's scan is kept in ``DIR/.scan/`` (keyed by version and
settings), so a rerun reuses it and gives the same manifest byte for byte. A package that cannot be
had stops the build before any work with one line naming it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from ..cli import BadInput, cli_errors
from ..utils.fs import atomic_write, atomic_write_json, atomic_write_text, read_json
from . import corpus_images as ci
from . import corpus_sources as cs

logger = logging.getLogger(__name__)

FORMAT = 1
SCAN_VERSION = 5  # bumped when a package's scan would come out differently (its old scans are redone)
ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_CONFIG = ASSETS / "corpus.yaml"
DEFAULT_RESERVED = ASSETS / "corpus_reserved.json"
STATUS_KEPT = "kept"


@dataclass
class CorpusSettings:
    """What decides the corpus besides the packages (all recorded in the manifest).

    ``max_side``: longest side of a written image (pixels); ``min_side``: shorter side below which
    a source image is dropped as small; ``flat_std``: grey-level standard deviation below which an
    image is dropped as flat; ``hamming``: near-duplicate threshold (bits of 64);
    ``jpeg_quality``: of the written files; ``include``: per package, shell patterns on the paths
    inside it (a package not named: every image); ``exclude``: per package, patterns of paths
    left out (normal, specular and glow maps of game textures are not photographs)."""

    max_side: int = 1024
    min_side: int = 256
    flat_std: float = 4.0
    hamming: int = 6
    jpeg_quality: int = 95
    include: dict[str, list[str]] = field(default_factory=dict)
    exclude: dict[str, list[str]] = field(default_factory=dict)

    def key(self, package: str, reserved_digest: str) -> str:
        """A digest of what a package's scan depends on."""
        d = asdict(self)
        d["include"] = sorted(self.include.get(package, []))
        d["exclude"] = sorted(self.exclude.get(package, []))
        d.update(opencv=cv2.__version__, reserved=reserved_digest, format=FORMAT, scan=SCAN_VERSION)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- reserved images


@dataclass
class Reserved:
    """The reserved images: sha256 -> description, and (N,) uint64 perceptual hashes with theirs."""

    by_sha: dict[str, str]
    hashes: np.ndarray
    names: list[str]
    digest: str

    @staticmethod
    def load(path: Path) -> "Reserved":
        """Read a reserved list written by the ``reserved`` subcommand; one line naming a bad file."""
        if not Path(path).is_file():
            raise BadInput(f"reserved image list {path} not found")
        data = read_json(path, "reserved image list")
        try:
            entries = data["images"]
            by_sha = {e["sha256"]: f"{e['source']}:{e['path']}" for e in entries}
            with_hash = [e for e in entries if e.get("phash")]
            hashes = np.array([ci.parse_hash(e["phash"]) for e in with_hash], np.uint64)
        except (KeyError, TypeError, ValueError) as err:
            raise BadInput(f"reserved image list {path}: malformed entry ({err!r})") from None
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
        return Reserved(by_sha, hashes, [f"{e['source']}:{e['path']}" for e in with_hash], digest)

    def match(self, sha: str, h: np.uint64 | None, threshold: int) -> str | None:
        """The reserved image this one is (same bytes, or perceptual hash within ``threshold``)."""
        if sha in self.by_sha:
            return self.by_sha[sha]
        if h is not None and len(self.hashes):
            d = ci.hamming(h, self.hashes)
            i = int(np.argmin(d))
            if d[i] <= threshold:
                return f"{self.names[i]} (near copy, {int(d[i])} bits)"
        return None


# ----------------------------------------------------------------------------- scanning one package


def _encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def scan_package(pkg: cs.Package, out: Path, settings: CorpusSettings, reserved: Reserved,
                 spool: Path | None = None) -> dict[str, Any]:
    """Read, check and write one package's images; return its scan (written to ``out/.scan``).

    The scan lists every image of the package with a ``status``: ``candidate`` (written to
    ``out/images/<package>/``, subject to near-duplicate removal), or ``corrupt`` / ``small`` /
    ``flat`` / ``reserved`` with a ``reason``."""
    members, licence = cs.read_images(pkg, settings.include.get(pkg.name, []), spool=spool,
                                      exclude=settings.exclude.get(pkg.name, []))
    entries: list[dict[str, Any]] = []
    for m in members:
        e: dict[str, Any] = {"path": m.path}
        entries.append(e)
        if m.error:
            e.update(status="corrupt", reason=m.error)
            logger.warning("%s: %s: skipped, %s", pkg.name, m.path, m.error)
            continue
        e["source_sha256"] = sha = hashlib.sha256(m.data).hexdigest()
        hit = reserved.match(sha, None, settings.hamming)
        if hit:
            e.update(status="reserved", reason=f"reserved image {hit}")
            continue
        try:
            img = ci.decode(m.data).bgr
        except ci.UndecodableImage as err:
            e.update(status="corrupt", reason=str(err))
            logger.warning("%s: %s: skipped, %s", pkg.name, m.path, err)
            continue
        e["source_width"], e["source_height"] = int(img.shape[1]), int(img.shape[0])
        if min(img.shape[:2]) < settings.min_side:
            e.update(status="small", reason=f"{img.shape[1]}x{img.shape[0]} px < {settings.min_side}")
            continue
        small = ci.resize_bounded(img, settings.max_side)
        std = ci.grey_std(small)
        if std < settings.flat_std:
            e.update(status="flat", reason=f"grey std {std:.1f} < {settings.flat_std}")
            continue
        h = ci.phash(small)
        e["phash"] = ci.hash_hex(h)
        hit = reserved.match("", h, settings.hamming)
        if hit:
            e.update(status="reserved", reason=f"reserved image {hit}")
            continue
        data = _encode_jpeg(small, settings.jpeg_quality)
        rel = f"images/{pkg.name}/{sha[:20]}.jpg"
        atomic_write(out / rel, lambda fh, d=data: fh.write(d))
        e.update(status="candidate", file=rel, sha256=hashlib.sha256(data).hexdigest(),
                 width=int(small.shape[1]), height=int(small.shape[0]), licence=licence.of(m.path))
    if licence.text:
        atomic_write_text(out / "licences" / f"{pkg.name}.copyright", licence.text)
    return {"package": pkg.name, "version": pkg.version, "deb": pkg.file.name,
            "deb_sha256": cs.sha256_file(pkg.file), "licence": licence.default,
            "copyright": f"licences/{pkg.name}.copyright" if licence.text else None, "images": entries}


def _scan_path(out: Path, pkg: cs.Package, key: str) -> Path:
    return out / ".scan" / f"{pkg.name}_{pkg.version.replace(':', '%3a')}_{key}.json"


def load_or_scan(pkg: cs.Package, out: Path, settings: CorpusSettings, reserved: Reserved,
                 spool: Path | None, rescan: bool = False) -> dict[str, Any]:
    """The package's scan from ``out/.scan`` when one of the same version and settings is there."""
    path = _scan_path(out, pkg, settings.key(pkg.name, reserved.digest))
    if path.is_file() and not rescan:
        return read_json(path, "corpus scan")
    logger.info("scanning %s %s", pkg.name, pkg.version)
    scan = scan_package(pkg, out, settings, reserved, spool)
    atomic_write_json(path, scan)
    return scan


# ----------------------------------------------------------------------------- the corpus


def select(scans: Sequence[dict[str, Any]], threshold: int) -> tuple[list[dict], list[dict], dict]:
    """Near-duplicate removal over all candidates, in package order then path order.

    Returns (images kept, images skipped, counts per package and ``total``)."""
    cands = [(s, e) for s in scans for e in s["images"] if e["status"] == "candidate"]
    owner = ci.first_of_near_duplicates(np.array([ci.parse_hash(e["phash"]) for _, e in cands], np.uint64),
                                        threshold)
    kept, skipped = [], []
    counts: dict[str, dict[str, int]] = {}
    zero = {k: 0 for k in ("images", "kept", "duplicate", "near-duplicate", "reserved", "corrupt", "small", "flat")}
    for s in scans:
        c = counts.setdefault(s["package"], dict(zero))
        for e in s["images"]:
            c["images"] += 1
            if e["status"] != "candidate":
                c[e["status"]] += 1
                skipped.append({"package": s["package"], **{k: e[k] for k in ("path", "status", "reason")}})
    for (s, e), o in zip(cands, owner):
        c = counts[s["package"]]
        if o < 0:
            c["kept"] += 1
            kept.append({"package": s["package"], "version": s["version"], **{
                k: e[k] for k in ("file", "sha256", "source_sha256", "path", "width", "height",
                                  "source_width", "source_height", "licence", "phash")}})
            continue
        first = cands[o][1]
        status = "duplicate" if first["source_sha256"] == e["source_sha256"] else "near-duplicate"
        c[status] += 1
        skipped.append({"package": s["package"], "path": e["path"], "status": status,
                        "reason": f"{status} of {cands[o][0]['package']}:{first['path']}"})
    counts["total"] = {k: sum(c[k] for c in counts.values()) for k in zero}
    return kept, skipped, counts


def build(packages: Sequence[str], out: Path, cache: Path, settings: CorpusSettings,
          reserved_path: Path = DEFAULT_RESERVED) -> dict[str, Any]:
    """Build (or bring up to date) the corpus in ``out``; return the manifest written there."""
    if not packages:
        raise BadInput("no packages named (--packages or the config's packages)")
    if len(set(packages)) != len(packages):
        raise BadInput(f"a package is named twice: {list(packages)}")
    reserved = Reserved.load(reserved_path)
    missing, pkgs = [], []
    for name in packages:
        try:
            pkgs.append(cs.fetch_deb(name, cache))
        except cs.PackageUnavailable as err:
            missing.append(str(err))
    if missing:
        raise cs.PackageUnavailable("; ".join(missing))
    out.mkdir(parents=True, exist_ok=True)
    spool = cache
    scans = [load_or_scan(p, out, settings, reserved, spool) for p in pkgs]
    kept, skipped, counts = select(scans, settings.hamming)
    gone = {k["package"] for k in kept if not (out / k["file"]).is_file()}
    if gone:  # a file of an earlier run was removed (other settings dropped it): scan those again
        scans = [load_or_scan(p, out, settings, reserved, spool, rescan=p.name in gone) for p in pkgs]
        kept, skipped, counts = select(scans, settings.hamming)
    manifest = {
        "format": FORMAT,
        "settings": {**asdict(settings), "reserved_list": reserved_path.name, "reserved_digest": reserved.digest},
        "packages": {s["package"]: {k: s[k] for k in ("version", "deb", "deb_sha256", "licence", "copyright")}
                     for s in scans},
        "counts": counts,
        "images": kept,
        "skipped": skipped,
    }
    keep = {k["file"] for k in kept}
    for f in sorted((out / "images").rglob("*")):
        if f.is_file() and f.relative_to(out).as_posix() not in keep:
            f.unlink()
    atomic_write_json(out / "manifest.json", manifest)
    used = {_scan_path(out, p, settings.key(p.name, reserved.digest)) for p in pkgs}
    for f in (out / ".scan").glob("*.json"):  # scans of other settings or versions
        if f not in used:
            f.unlink()
    return manifest


def verify(folder: Path) -> list[str]:
    """Problems of a corpus folder against its manifest, one line each (empty: it matches)."""
    path = folder / "manifest.json"
    if not path.is_file():
        return [f"{path}: no manifest"]
    manifest = read_json(path, "corpus manifest")
    problems = []
    try:
        images = manifest["images"]
        for e in images:
            f = folder / e["file"]
            if not f.is_file():
                problems.append(f"{f}: missing (listed in {path})")
            elif cs.sha256_file(f) != e["sha256"]:
                problems.append(f"{f}: sha256 does not match the manifest's")
        listed = {e["file"] for e in images}
    except (KeyError, TypeError) as err:
        return [f"{path}: malformed manifest ({err!r})"]
    for f in sorted((folder / "images").rglob("*")) if (folder / "images").is_dir() else []:
        if f.is_file() and f.relative_to(folder).as_posix() not in listed:
            problems.append(f"{f}: not in the manifest")
    return problems


# ----------------------------------------------------------------------------- command line


def load_settings(config: Path | None) -> tuple[list[str], CorpusSettings, str | None]:
    """(packages, settings, cache folder or None) of a corpus YAML config (None: defaults)."""
    if config is None:
        return [], CorpusSettings(), None
    import yaml

    if not config.is_file():
        raise BadInput(f"corpus config {config} not found")
    data = yaml.safe_load(config.read_text()) or {}
    if not isinstance(data, dict):
        raise BadInput(f"corpus config {config}: not a mapping")
    known = set(CorpusSettings.__dataclass_fields__) | {"packages", "cache"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise BadInput(f"corpus config {config}: unknown keys {unknown}")
    packages = list(data.pop("packages", None) or [])
    cache = data.pop("cache", None)
    return packages, CorpusSettings(**data), cache


def _print_counts(manifest: dict[str, Any]) -> None:
    cols = ("images", "kept", "duplicate", "near-duplicate", "reserved", "corrupt", "small", "flat")
    print(f"{'package':32s} " + " ".join(f"{c:>14s}" for c in cols))
    for name, c in manifest["counts"].items():
        print(f"{name:32s} " + " ".join(f"{c[k]:14d}" for k in cols))


@cli_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m gluestick_loc.training.corpus",
                                     description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build or update a corpus folder")
    b.add_argument("--packages", nargs="+", default=None, help="Debian package names (default: the config's)")
    b.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                   help="corpus YAML: packages and settings (default: the shipped assets/corpus.yaml)")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--cache", type=Path, default=None,
                   help="folder of .deb files (default: the config's cache, else <out>/../debcache)")
    b.add_argument("--reserved", type=Path, default=DEFAULT_RESERVED, help="reserved image list (JSON)")
    v = sub.add_parser("verify", help="check a corpus folder against its manifest")
    v.add_argument("folder", type=Path)
    r = sub.add_parser("reserved", help="write the list of reserved (evaluation) images")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--dirs", type=Path, nargs="*", default=[], help="folders of the project's own photos")
    r.add_argument("--debs", nargs="*", default=[], help="Debian packages (default none; e.g. opencv-doc)")
    r.add_argument("--wheels", nargs="*", default=[], help="PyPI projects (e.g. scikit-image scikit-learn)")
    r.add_argument("--cache", type=Path, default=Path("outputs/debcache"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    if args.cmd == "build":
        packages, settings, cache = load_settings(args.config)
        packages = args.packages or packages
        cache_dir = args.cache or (Path(cache) if cache else args.out.parent / "debcache")
        manifest = build(packages, args.out, cache_dir, settings, args.reserved)
        _print_counts(manifest)
        print(f"Wrote {len(manifest['images'])} images and {args.out / 'manifest.json'}")
    elif args.cmd == "verify":
        problems = verify(args.folder)
        for line in problems:
            print(line)
        if problems:
            raise SystemExit(2)
        print(f"{args.folder}: every image matches its manifest")
    else:
        from .corpus_reserved import write_reserved

        n = write_reserved(args.out, args.dirs, args.debs, args.wheels, args.cache)
        print(f"Wrote {n} reserved images to {args.out}")


if __name__ == "__main__":
    main()
