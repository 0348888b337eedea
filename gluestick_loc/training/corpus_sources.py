"""Package side of the real-image corpus: fetching Debian packages and PyPI wheels, reading the
images they ship (also those inside zip / pk3 archives) and their licences.

A ``.deb`` is never installed: ``apt-get download`` fetches it into a cache folder (a ``.deb``
already there is used as it is) and ``dpkg-deb --fsys-tarfile`` streams its files. Paths inside a
package are written without the leading ``./`` (``usr/share/...``); an image inside an archive is
``<archive path>!<member path>``.
"""

from __future__ import annotations

import fnmatch
import hashlib
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from ..cli import BadInput
from ..utils.fs import replace_durably

ARCHIVE_EXTS = (".zip", ".pk3")
_NAME = re.compile(r"^[a-z0-9][a-z0-9+.\-]+$")
_RESOLUTION = re.compile(r"^(\d+)x(\d+)\.[A-Za-z]+$")  # a multi-resolution wallpaper's file name


class PackageUnavailable(BadInput):
    """A package that can be neither found in the cache nor downloaded."""


@dataclass
class Package:
    """A fetched package: ``name``, ``version`` and the ``.deb`` (or wheel) file."""

    name: str
    version: str
    file: Path


@dataclass
class Member:
    """One image file of a package: ``path`` inside it and its bytes; ``error`` names why it
    could not be read (its archive was corrupt), then ``data`` is empty."""

    path: str
    data: bytes
    error: str = ""


@dataclass
class Licence:
    """A package's licence from its Debian copyright file.

    ``default``: the licence of the ``Files: *`` stanza (or all licences named, joined with " / ");
    ``stanzas``: (file globs, licence) of the machine-readable format, in file order."""

    default: str
    stanzas: list[tuple[list[str], str]] = field(default_factory=list)
    text: str = ""

    def of(self, path: str) -> str:
        """The licence of the file ``path``: that of the last stanza with a matching glob.

        Globs name files of the source tree (``base/textures/x.png``) while ``path`` is where the
        file is installed (``usr/share/games/ufoai/base/0textures.pk3!textures/x.png``): a glob
        matches when a tail of ``path`` matches a tail of the glob holding a folder and a file name."""
        if not hasattr(self, "_exact"):
            self._exact: dict[str, list[tuple[int, str, str]]] = {}
            self._wild: list[tuple[int, str, str]] = []
            for k, (globs, lic) in enumerate(self.stanzas):
                for g in globs:
                    if g == "*":
                        continue
                    if any(c in g for c in "*?["):
                        self._wild.append((k, g, lic))
                    else:
                        self._exact.setdefault(g.rsplit("/", 1)[-1], []).append((k, g, lic))
        parts = path.replace("!", "/").split("/")
        tails = ["/".join(parts[i:]) for i in range(len(parts))]
        best, found = -1, self.default
        for k, g, lic in self._exact.get(parts[-1], []):
            gp = g.split("/")
            if k > best and any("/".join(gp[i:]) in tails for i in range(max(1, len(gp) - 1))):
                best, found = k, lic
        for k, g, lic in self._wild:
            gp = g.split("/")
            if k > best and any(fnmatch.fnmatch(t, "/".join(gp[i:])) for i in range(max(1, len(gp) - 1))
                                for t in tails):
                best, found = k, lic
        return found


def _one_line(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no message)"


def check_name(name: str) -> str:
    if not _NAME.match(name):
        raise BadInput(f"not a Debian package name: {name!r}")
    return name


def deb_fields(deb: Path) -> tuple[str, str]:
    """(Package, Version) of a ``.deb``; :class:`BadInput` naming the file when it is not one."""
    res = subprocess.run(["dpkg-deb", "-f", str(deb), "Package", "Version"], capture_output=True, text=True)
    if res.returncode != 0:
        raise BadInput(f"{deb} is not a readable .deb: {_one_line(res.stderr)}")
    fields = dict(line.split(": ", 1) for line in res.stdout.splitlines() if ": " in line)
    return fields.get("Package", ""), fields.get("Version", "")


def fetch_deb(name: str, cache: Path) -> Package:
    """The package ``name`` from ``cache`` (a ``NAME_*.deb`` there), else downloaded into it.

    The download goes to a private folder first and is moved in whole, so an interrupted one
    leaves nothing behind. Raises :class:`PackageUnavailable` with one line naming the package."""
    check_name(name)
    cache.mkdir(parents=True, exist_ok=True)
    found = sorted(cache.glob(f"{name}_*.deb"))
    if not found:
        with tempfile.TemporaryDirectory(dir=cache, prefix=f".download-{name}-") as tmp:
            try:
                res = subprocess.run(["apt-get", "download", "-q", name], cwd=tmp, capture_output=True, text=True)
            except FileNotFoundError:
                raise PackageUnavailable(f"package {name!r} cannot be had: no {name}_*.deb in {cache} "
                                         "and no apt-get on this machine") from None
            debs = sorted(Path(tmp).glob("*.deb"))
            if res.returncode != 0 or not debs:
                raise PackageUnavailable(f"package {name!r} cannot be had (apt-get download: "
                                         f"{_one_line(res.stderr or res.stdout)})")
            replace_durably(debs[0], cache / debs[0].name)
        found = sorted(cache.glob(f"{name}_*.deb"))
    deb = found[-1]
    pkg, version = deb_fields(deb)
    if pkg != name:
        raise BadInput(f"{deb} holds package {pkg!r}, not {name!r}")
    return Package(name, version, deb)


def fetch_wheel(name: str, cache: Path) -> Package:
    """The newest wheel of the PyPI project ``name`` for this Python, from ``cache`` or downloaded
    there with ``pip download --no-deps`` (never installed)."""
    stem = name.replace("-", "_").lower()
    cache.mkdir(parents=True, exist_ok=True)
    found = sorted(p for p in cache.glob("*.whl") if p.name.lower().startswith(stem + "-"))
    if not found:
        res = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                              "-q", "-d", str(cache), name], capture_output=True, text=True)
        found = sorted(p for p in cache.glob("*.whl") if p.name.lower().startswith(stem + "-"))
        if res.returncode != 0 or not found:
            raise PackageUnavailable(f"PyPI package {name!r} cannot be had (pip download: "
                                     f"{_one_line(res.stderr or res.stdout)})")
    wheel = found[-1]
    return Package(name, wheel.name.split("-")[1], wheel)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def parse_copyright(text: str) -> Licence:
    """A :class:`Licence` from a Debian copyright file (machine-readable or free text)."""
    stanzas: list[tuple[list[str], str]] = []
    default = ""
    names: list[str] = []
    for block in re.split(r"\n\s*\n", text):
        files = re.search(r"^Files:(.*(?:\n[ \t]+.*)*)", block, re.M)
        lic = re.search(r"^License:[ \t]*(.*)$", block, re.M)
        if lic and lic.group(1).strip():
            name = lic.group(1).strip()
            if name not in names:
                names.append(name)
            if files:
                globs = files.group(1).split()
                stanzas.append((globs, name))
                if "*" in globs:
                    default = name
    if not default:
        default = " / ".join(names) or "see the copyright file"
    return Licence(default, stanzas, text)


def _matches(path: str, include: Sequence[str], exclude: Sequence[str] = ()) -> bool:
    return ((not include or any(fnmatch.fnmatch(path, pat) for pat in include))
            and not any(fnmatch.fnmatch(path, pat) for pat in exclude))


def _archive_members(archive: str, fh, include: Sequence[str], exts: Sequence[str],
                     exclude: Sequence[str] = ()) -> Iterator[Member]:
    try:
        with zipfile.ZipFile(fh) as zf:
            for info in sorted(zf.infolist(), key=lambda i: i.filename):
                path = f"{archive}!{info.filename}"
                wanted = info.filename.lower().endswith(tuple(exts)) and _matches(path, include, exclude)
                if info.is_dir() or not wanted:
                    continue
                try:
                    yield Member(path, zf.read(info))
                except (zipfile.BadZipFile, OSError, EOFError) as err:
                    yield Member(path, b"", f"corrupt archive member ({err})")
    except zipfile.BadZipFile as err:
        yield Member(archive, b"", f"corrupt archive ({err})")


def _keep_largest_resolution(members: list[Member]) -> list[Member]:
    """One image per folder of resolution-named files (``1920x1080.jpg``, ...): the largest."""
    best: dict[str, Member] = {}
    out: list[Member] = []
    for m in members:
        folder, _, base = m.path.rpartition("/")
        res = _RESOLUTION.match(base)
        if not res:
            out.append(m)
            continue
        old = best.get(folder)
        pixels = int(res[1]) * int(res[2])
        if old is None or pixels > _pixels(old):
            best[folder] = m
    return sorted(out + list(best.values()), key=lambda m: m.path)


def _pixels(m: Member) -> int:
    res = _RESOLUTION.match(m.path.rpartition("/")[2])
    return int(res[1]) * int(res[2])


def _tar_stream(pkg: Package):
    """(tarfile opened on the package's files as a stream, process or None)."""
    if pkg.file.suffix == ".whl":
        return None, None
    proc = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(pkg.file)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    return tarfile.open(fileobj=proc.stdout, mode="r|*"), proc


def read_images(pkg: Package, include: Sequence[str] = (), exts: Sequence[str] = (".jpg", ".jpeg", ".png"),
                spool: Path | None = None, exclude: Sequence[str] = ()) -> tuple[list[Member], Licence]:
    """The image files of a package (sorted by path, one per multi-resolution folder) and its
    licence.

    Args:
        pkg: a fetched ``.deb`` or wheel.
        include: shell patterns on the path inside the package (empty: every image).
        exclude: shell patterns of paths left out (e.g. normal maps, ``*_nm.*``).
        exts: file name endings that count as images (lower case).
        spool: folder for a temporary copy of an archive member (a ``.pk3`` of a few hundred MB).
    """
    members: list[Member] = []
    docs: dict[str, str] = {}
    links: dict[str, str] = {}
    exts = tuple(exts)
    if pkg.file.suffix == ".whl":
        with zipfile.ZipFile(pkg.file) as zf:
            for info in sorted(zf.infolist(), key=lambda i: i.filename):
                if info.filename.lower().endswith(exts) and _matches(info.filename, include):
                    members.append(Member(info.filename, zf.read(info)))
        return _keep_largest_resolution(members), Licence(f"see the {pkg.name} wheel's metadata")
    tar, proc = _tar_stream(pkg)
    try:
        for ti in tar:
            path = ti.name[2:] if ti.name.startswith("./") else ti.name
            if ti.issym() and path.startswith("usr/share/doc/"):
                links[path] = str((Path(path).parent / ti.linkname))
            if not ti.isfile():
                continue
            low = path.lower()
            if re.fullmatch(r"usr/share/doc/[^/]+/copyright", path):
                docs[path] = tar.extractfile(ti).read().decode("utf-8", "replace")
            elif low.endswith(exts) and _matches(path, include, exclude):
                members.append(Member(path, tar.extractfile(ti).read()))
            elif low.endswith(ARCHIVE_EXTS):
                with tempfile.TemporaryFile(dir=spool) as fh:
                    shutil.copyfileobj(tar.extractfile(ti), fh, 1 << 20)
                    fh.seek(0)
                    members.extend(_archive_members(path, fh, include, exts, exclude))
    except tarfile.TarError as err:
        raise BadInput(f"{pkg.file}: cannot read the package's files ({err})") from None
    finally:
        tar.close()
        proc.stdout.close()
        proc.wait()
    if proc.returncode != 0:
        raise BadInput(f"{pkg.file}: dpkg-deb could not unpack it ({_one_line(proc.stderr.read().decode())})")
    own = f"usr/share/doc/{pkg.name}/copyright"
    target = links.get(own, links.get(f"usr/share/doc/{pkg.name}", own))
    if target != own and not target.endswith("/copyright"):
        target = str(Path(target) / "copyright")
    text = docs.get(own) or docs.get(str(Path(target)))
    licence = parse_copyright(text) if text else Licence(f"unknown (no {own} in the package)")
    return _keep_largest_resolution(members), licence
