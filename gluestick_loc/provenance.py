"""Provenance: what made each output, so that a rerun redoes exactly what changed.

Every stage output ``X`` (``features.h5``, ``pairs.txt``, ``matches.h5``, ``lifted.h5``, a
localization's ``logs.jsonl``, the retrieval descriptor cache) has a record next to it,
``X.provenance.json``::

    {"stage": "match", "digest": "9f2c...", "complete": true,
     "settings": {...}, "inputs": {"features": "<digest of features.h5>"}, "versions": {...}}

``digest`` is the SHA-256 of the canonical JSON of stage, settings, inputs and versions. An
input made by a stage of this project contributes its own recorded digest, so a change
anywhere upstream changes every digest downstream: new extractor settings give new features,
hence new digests of the matches, the lifted database and every localization. An input from
elsewhere (a given pairs file, hloc's features) contributes the SHA-256 of its content.

Units (images, pairs, queries) are skipped by name inside an output, and each carries a digest
of its own inputs (:func:`unit_digest`: an HDF5 group's ``input_digest`` attribute, a log
entry's ``inputs``): the image file for a feature entry (:func:`file_stamp`: size and mtime by
default, its content with ``GLUESTICK_LOC_HASH_INPUTS=1`` or ``--hash-inputs``), the two feature
entries for a pair, the feature entry and the depth / XYZcut / pose files for a lifted image, the
query's entries for a localization. A rerun recomputes exactly the units whose digest changed
and names them (:func:`stale_units`); a shard refuses to join an output whose units disagree.

A complete record also holds the output's own fingerprint (size, mtime, SHA-256). An output
changed after it was written (emptied, edited, replaced) no longer matches it: ``prepare`` names
it and the stage redoes it, and :func:`input_digest` gives its content digest instead of the
record's, so nothing downstream vouches for it either. A copy (same content, new mtime) is
recognised by its content.

A stage follows three steps (``executors`` call the same functions)::

    prov = Provenance("lift", settings, {"features": input_digest(features_path)})
    keep = prepare(out, prov)   # False: the record is gone, recompute `out` from scratch
    ... remove `out` unless keep; begin(out, prov)   # the parts written next belong to prov
    ... compute the missing units, merge them into `out` atomically
    record(out, prov)           # complete: downstream stages may vouch for `out`

``prepare`` says (in the log) why an existing output is not trusted: no record (made by an
older version or by hand), a record it cannot parse (named), or a record of other settings,
inputs or versions (the keys that changed are named). The record of new settings is written
only once the old output is gone, and marked complete only once the new one is.
"""

from __future__ import annotations

import ast
import hashlib
import json
import logging
import os
import sys
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Mapping

from .utils.fs import CorruptFileError, atomic_write_json, read_json

logger = logging.getLogger(__name__)

SUFFIX = ".provenance.json"
# Distributions whose code decides numbers in some stage (alternative names in one tuple).
PACKAGES = {
    "numpy": ("numpy",), "scipy": ("scipy",), "torch": ("torch",),
    "opencv": ("opencv-python-headless", "opencv-python", "opencv-contrib-python-headless", "opencv-contrib-python"),
    "pytlsd": ("pytlsd",), "pycolmap": ("pycolmap",), "poselib": ("poselib",),
}


@lru_cache(maxsize=None)
def _version(key: str) -> str:
    for dist in PACKAGES.get(key, (key,)):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return "absent"


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return tree


@lru_cache(maxsize=None)
def code_digest(modules: tuple[str, ...], root: Path | None = None) -> str:
    """SHA-256 of the code of this package's ``modules`` (``"models"``: a subpackage, all of
    it; ``"utils.io"``: one module), as parsed syntax without comments and docstrings: editing
    what a stage computes invalidates its outputs, editing its documentation does not.
    ``root``: the package folder (default: this package's)."""
    root = Path(root) if root is not None else Path(__file__).resolve().parent
    files: list[Path] = []
    for name in modules:
        path = root.joinpath(*name.split("."))
        if path.is_dir():
            files += sorted(path.rglob("*.py"))
        elif path.with_suffix(".py").is_file():
            files.append(path.with_suffix(".py"))
        else:
            raise ValueError(f"No module gluestick_loc.{name} for the code digest")
    h = hashlib.sha256()
    for f in dict.fromkeys(files):
        tree = _strip_docstrings(ast.parse(f.read_text(encoding="utf-8"), str(f)))
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + ast.dump(tree).encode() + b"\0")
    return h.hexdigest()


def code_versions(packages: Iterable[str] = tuple(PACKAGES), code: Iterable[str] = ()) -> dict[str, str]:
    """Versions of this project, Python and the given packages (keys of ``PACKAGES``), and the
    :func:`code_digest` of the modules ``code`` that compute the stage's numbers."""
    from . import __version__

    out = {"gluestick_loc": __version__, "python": "%d.%d" % sys.version_info[:2]}
    out.update({k: _version(k) for k in packages})
    if code:
        out["gluestick_loc_code"] = code_digest(tuple(code))
    return out


def canonical(obj: Any) -> Any:
    """``obj`` as plain JSON types (paths and other objects as strings, tuples as lists)."""
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


@dataclass(frozen=True)
class Provenance:
    """What makes one output: its stage, its settings, the digests of its inputs
    (:func:`input_digest`) and the versions of the code that computes it."""

    stage: str
    settings: Mapping[str, Any]
    inputs: Mapping[str, str] = field(default_factory=dict)
    versions: Mapping[str, str] = field(default_factory=code_versions)

    def body(self) -> dict:
        return canonical({"stage": self.stage, "settings": self.settings, "inputs": self.inputs,
                          "versions": self.versions})

    @property
    def digest(self) -> str:
        text = json.dumps(self.body(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def record_path(output: str | os.PathLike) -> Path:
    output = Path(output)
    return output.with_name(output.name + SUFFIX)


def read_record(output: str | os.PathLike) -> dict | None:
    """The record of ``output``; None when there is none; CorruptFileError naming the record
    file when it cannot be parsed."""
    path = record_path(output)
    if not path.exists():
        return None
    rec = read_json(path, "provenance record")
    if not isinstance(rec, dict) or not isinstance(rec.get("digest"), str):
        raise CorruptFileError(f"Provenance record {path} has no digest")
    return rec


def file_digest(path: str | os.PathLike) -> str:
    """``sha256:<hex>`` of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


HASH_ENV = "GLUESTICK_LOC_HASH_INPUTS"  # 1: input files (images, depth) are digested by content
_hash_inputs: bool | None = None
_content_cache: dict[tuple, str] = {}


def hash_inputs(enabled: bool | None = None) -> bool:
    """Whether :func:`file_stamp` reads whole files (the ``--hash-inputs`` flag sets it for the
    process; default: the ``GLUESTICK_LOC_HASH_INPUTS`` environment variable, else off)."""
    global _hash_inputs
    if enabled is not None:
        _hash_inputs = bool(enabled)
    if _hash_inputs is not None:
        return _hash_inputs
    return os.environ.get(HASH_ENV, "") not in ("", "0")


def file_stamp(path: str | os.PathLike, content: bool | None = None) -> str:
    """What a unit records of an input file (an image, a depth map, a pose file).

    By default its size and modification time (``size:<bytes>:mtime:<ns>``, one ``stat``: cheap for
    any number of images, but a copy without preserved times reads as changed); with ``content``
    (default :func:`hash_inputs`) the SHA-256 of its bytes, read once per process and file version
    (inode, size, mtime and ctime: a write that restores the mtime still changes the ctime).
    A missing file is ``absent``."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "absent"
    if not (hash_inputs() if content is None else content):
        return f"size:{st.st_size}:mtime:{st.st_mtime_ns}"
    key = (os.fspath(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)  # ctime: any write
    if key not in _content_cache:
        _content_cache[key] = file_digest(path)
    return _content_cache[key]


def files_stamp(paths: Iterable[str | os.PathLike]) -> str:
    """:func:`file_stamp` of several files (a folder: each file in it), as one string."""
    stamps = []
    for p in paths:
        p = Path(p)
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        stamps += [f"{f.name}={file_stamp(f)}" for f in files]
    return ";".join(stamps)


def unit_digest(*parts: str) -> str:
    """The digest of one unit's inputs (strings: stamps, other units' digests, names)."""
    return hashlib.sha256("\0".join(map(str, parts)).encode()).hexdigest()[:32]


def stale_units(current: Mapping[str, str], stored: Mapping[str, str | None], output: str | os.PathLike,
                what: str = "entries") -> list[str]:
    """Names of ``current`` (name -> unit digest) stored with another digest (or none) in
    ``output``; logged with the first names, as the units a rerun recomputes."""
    stale = [n for n, d in current.items() if n in stored and stored[n] != d]
    if stale:
        logger.warning("%d %s of %s were made from inputs that changed since (or carry no input digest), "
                       "recomputing them: %s%s", len(stale), what, output, ", ".join(stale[:10]),
                       " ..." if len(stale) > 10 else "")
    return stale


def units_summary(digests: Mapping[str, str]) -> str:
    """One digest of ``{unit: input digest}`` (order-free): what a complete record keeps, so that
    a rerun whose units all have their recorded digests skips reading them one by one."""
    h = hashlib.sha256()
    for name in sorted(digests):
        h.update(f"{name}\0{digests[name]}\n".encode())
    return h.hexdigest()


def units_recorded(output: str | os.PathLike, digests: Mapping[str, str]) -> bool:
    """True when ``output``'s complete record says its entries ``digests`` (all of them) were made
    from exactly these inputs (see :func:`record`)."""
    try:
        rec = read_record(output)
    except CorruptFileError:
        return False
    return bool(rec and rec.get("complete") and rec.get("units") == units_summary(digests)
                and changed_after_record(output, rec) is None)


def output_stamp(path: str | os.PathLike, known: Mapping | None = None) -> dict | None:
    """The fingerprint of an output file: size, mtime and SHA-256 (the hash of ``known`` is reused
    when size and mtime are those of ``known``). None for a missing file or a folder."""
    path = Path(path)
    if not path.is_file():
        return None
    st = path.stat()
    if known and known.get("size") == st.st_size and known.get("mtime_ns") == st.st_mtime_ns:
        return dict(known)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": file_digest(path)}


def changed_after_record(output: str | os.PathLike, rec: Mapping | None) -> str | None:
    """Why ``output`` is not the file its complete record ``rec`` describes (None: it is)."""
    known = (rec or {}).get("output")
    if not rec or not rec.get("complete") or not known or not Path(output).is_file():
        return None
    st = Path(output).stat()
    if st.st_size != known.get("size"):
        return f"its size is {st.st_size} bytes, {known.get('size')} when it was written"
    if st.st_mtime_ns == known.get("mtime_ns"):
        return None
    if file_digest(output) != known.get("sha256"):
        return "its content changed since it was written"
    return None


def input_digest(path: str | os.PathLike, content: bool = False) -> str:
    """What a stage records of one of its input files: the digest of the file's provenance
    record when it has a readable one that still describes the file (and not ``content``),
    else the SHA-256 of its content."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Input file not found: {path}")
    if not content:
        try:
            rec = read_record(path)
        except CorruptFileError as err:
            logger.warning("%s; using the content of %s instead.", err, path)
            rec = None
        why = changed_after_record(path, rec)
        if why:
            logger.warning("%s was changed after it was written (%s): its record %s does not vouch for it.",
                           path, why, record_path(path).name)
        elif rec is not None:
            return rec["digest"]
    return file_digest(path)


def _changes(old: Mapping, new: Mapping, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<unset>"), new.get(k, "<unset>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            keys += _changes(a, b, f"{prefix}{k}.")
        elif a != b:
            keys.append(f"{prefix}{k}")
    return keys


def discard(output: str | os.PathLike) -> None:
    """Remove the record of ``output`` (the output can then no longer be vouched for)."""
    record_path(output).unlink(missing_ok=True)


def prepare(output: str | os.PathLike, prov: Provenance) -> bool:
    """May the existing content of ``output`` (and the parts an interrupted run left) be kept?

    True when its record holds ``prov``'s digest (complete or not: a resumed run continues).
    Otherwise the reason is logged, the record is removed, and False says the stage must
    recompute ``output`` from scratch (an absent output also gives False: nothing to keep).
    """
    output = Path(output)
    try:
        rec = read_record(output)
    except CorruptFileError as err:
        logger.warning("%s. Redoing the %s step: %s", err, prov.stage, output)
        discard(output)
        return False
    if rec is None:
        if output.exists():
            logger.warning("%s has no provenance record (%s): it cannot be vouched for and is recomputed.",
                           output, record_path(output).name)
        return False
    if rec["digest"] == prov.digest:
        why = changed_after_record(output, rec)
        if why is None:
            return True
        logger.warning("%s was changed after it was written (%s); it is not used: redoing the %s step.",
                       output, why, prov.stage)
        discard(output)
        return False
    body = prov.body()
    changed = _changes({k: rec.get(k, {}) for k in ("settings", "inputs", "versions")},
                       {k: body[k] for k in ("settings", "inputs", "versions")})
    if rec.get("stage") != prov.stage:
        changed.insert(0, "stage")
    logger.info("%s was made with other %s; recomputing it.", output,
                ", ".join(changed[:8]) + (" ..." if len(changed) > 8 else "") if changed else "settings")
    discard(output)
    return False


def overwrite_flag(output: str | os.PathLike, prov: Provenance, overwrite: bool = False,
                   shard: tuple[int, int] | None = None) -> bool:
    """:func:`prepare` for an HDF5 store: the ``overwrite`` to open it with. A shard of a job
    array cannot remove the output of other settings (the other shards' parts are in it): it
    stops with a message instead."""
    keep = prepare(output, prov)
    if keep or shard is None:
        return overwrite or not keep
    from .utils.h5 import list_parts, parts_dir_of

    parts = parts_dir_of(output)
    if Path(output).exists() or list_parts(parts):
        raise ValueError(f"{output} (or its parts in {parts}) was made with other settings or inputs and a shard "
                         f"cannot remove it: delete {output} and {parts}, or run once without --shard.")
    return False


def begin(output: str | os.PathLike, prov: Provenance) -> None:
    """Record, before any new part is written, that the content of ``output`` is made by
    ``prov`` (call once the content of other settings is gone)."""
    _write(output, prov, complete=False)


def record(output: str | os.PathLike, prov: Provenance, units: Mapping[str, str] | None = None) -> None:
    """Record that ``output`` is complete and made by ``prov`` (call after the final merge);
    ``units``: ``{entry: input digest}`` of the entries it now holds from exactly these inputs
    (kept as one :func:`units_summary`)."""
    _write(output, prov, complete=True, units=units)


def _write(output: str | os.PathLike, prov: Provenance, complete: bool, units: Mapping[str, str] | None = None) -> None:
    rec = {"digest": prov.digest, "complete": bool(complete), **prov.body()}
    if units is not None:
        rec["units"] = units_summary(units)
    try:
        old = read_record(output)
    except CorruptFileError:
        old = None
    if complete:  # the fingerprint a later run checks the output against
        stamp = output_stamp(output, (old or {}).get("output"))
        if stamp is not None:
            rec["output"] = stamp
    if old == rec:
        return  # already recorded: a rerun that had nothing to do writes nothing
    atomic_write_json(record_path(output), rec)


def is_complete(output: str | os.PathLike, prov: Provenance) -> bool:
    """True when ``output`` exists with a complete record of ``prov``."""
    try:
        rec = read_record(output)
    except CorruptFileError:
        return False
    return (Path(output).exists() and rec is not None and rec["digest"] == prov.digest and bool(rec.get("complete"))
            and changed_after_record(output, rec) is None)
