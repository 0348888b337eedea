"""Where model weights live and how they are found.

The authors' weights cannot ship with the project. A configuration that needs one
looks for it in this order and takes the first hit:

1. an explicit path in the configuration (``weights: /path/to/file``);
2. the directory named by the environment variable ``GLUESTICK_LOC_WEIGHTS``;
3. the user cache directory: ``$XDG_CACHE_HOME/gluestick_loc`` (default ``~/.cache/gluestick_loc``).

``python -m gluestick_loc.weights download`` fetches the files into the cache directory.
Without them, the default configuration (``configs/sift_gluestick.yaml``: SIFT + LSD and the
GlueStick trained by this project, shipped in ``gluestick_loc/assets/``) and the network-free
``configs/weightfree.yaml`` run end to end.

Command line::

    python -m gluestick_loc.weights download [KEY ...] [--dir DIR] [--url URL] [--force] [--sha256 HEX]
    python -m gluestick_loc.weights where

``download`` streams to ``<file>.part`` and resumes it with an HTTP Range request when run
again after an interruption; the final name only ever holds a complete, checked file.

Checks: ``superpoint_v1.pth`` is verified by its git blob id (the SHA-1 of ``b"blob <size>\\0"`` +
content, as ``git hash-object`` computes it), the id of the file in the authors' repository; both
``download`` and ``where`` check it. For ``checkpoint_GlueStick_MD.tar`` no hash or size is known:
``download`` prints its sha256 and size, to be pinned here once reported.
"""

from __future__ import annotations

import argparse
import hashlib
import http.client
import os
import re
import sys
import urllib.error
import urllib.request
from dataclasses import dataclass
from typing import Any, Mapping
from pathlib import Path

from .utils.fs import replace_durably
from .cli import cli_errors

ENV_VAR = "GLUESTICK_LOC_WEIGHTS"
PROJECT_ROOT = Path(__file__).resolve().parent.parent
CHUNK_SIZE = 1 << 20  # 1 MiB per read while streaming


@dataclass(frozen=True)
class WeightFile:
    key: str
    filename: str
    url: str
    description: str
    sha256: str | None = None  # checked after download when known
    size: int | None = None  # bytes, checked after download when known
    git_blob: str | None = None  # git blob id (SHA-1 of b"blob <size>\0" + content), checked when known


# superpoint_v1.pth: the git blob id of resources/weights/superpoint_v1.pth in the authors' repository.
# checkpoint_GlueStick_MD.tar (a release asset, not in git): no hash or size is known; `download`
# prints the sha256 it computed so that a user can pin it (expected_sha256 / --sha256).
KNOWN_WEIGHTS: dict[str, WeightFile] = {
    "gluestick_md": WeightFile(
        key="gluestick_md",
        filename="checkpoint_GlueStick_MD.tar",
        url="https://github.com/cvg/GlueStick/releases/download/v0.1_arxiv/checkpoint_GlueStick_MD.tar",
        description="GlueStick matcher trained on MegaDepth (authors' release v0.1_arxiv)",
    ),
    "superpoint_v1": WeightFile(
        key="superpoint_v1",
        filename="superpoint_v1.pth",
        url="https://github.com/cvg/GlueStick/raw/main/resources/weights/superpoint_v1.pth",
        description="SuperPoint detector/descriptor (Magic Leap superpoint_v1.pth)",
        git_blob="107a444ca318d487390137d619d49f2f0a3b1ad8",
    ),
}


class MissingWeightsError(FileNotFoundError):
    """A configuration needs a weight file that is not on this machine."""


class WeightsDownloadError(RuntimeError):
    """A weight file could not be downloaded or failed its size / sha256 check."""


class WeightsMismatchError(ValueError):
    """A weight file on disk is not the known file (its git blob id differs)."""


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "gluestick_loc"


def search_dirs() -> list[Path]:
    """Directories searched for weight files, in order (after an explicit path)."""
    dirs = []
    if os.environ.get(ENV_VAR):
        dirs.append(Path(os.environ[ENV_VAR]).expanduser())
    dirs.append(cache_dir())
    return dirs


def _info(key: str) -> WeightFile:
    if key not in KNOWN_WEIGHTS:
        raise KeyError(f"Unknown weights '{key}'; known: {sorted(KNOWN_WEIGHTS)}")
    return KNOWN_WEIGHTS[key]


def locate(key: str, path: str | os.PathLike | None = None) -> tuple[Path | None, list[Path]]:
    """(the file found or None, every candidate path in search order) for weights ``key``."""
    info = _info(key)
    if path is not None:
        candidates = [Path(path).expanduser()]
        if not candidates[0].is_absolute():  # e.g. the project's own gluestick_loc/assets/...
            candidates.append(PROJECT_ROOT / candidates[0])
    else:
        candidates = [d / info.filename for d in search_dirs()]
    for p in candidates:
        if p.is_file():
            return p, candidates[: candidates.index(p) + 1]
        if path is not None and p.exists():
            kind = "a folder" if p.is_dir() else "not a regular file (a device, a pipe or a socket)"
            raise ValueError(f"Weights {info.filename}: the configured path {p} is {kind}; give the path of the "
                             "checkpoint file")
    return None, candidates


def check_finite(state: Mapping[str, Any], source: str | os.PathLike) -> None:
    """Refuse a state dict with a NaN or infinite value: ValueError naming ``source`` (the weights
    file), the first such tensor's key and how many of its values are not finite."""
    import torch

    for key, value in state.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and value.numel():
            finite = torch.isfinite(value)
            if not bool(finite.all()):
                bad = int((~finite).sum())
                raise ValueError(f"Weights {source}: tensor '{key}' holds {bad} NaN or infinite values of "
                                 f"{value.numel()}; the file is corrupt or was saved from a diverged training. "
                                 "Use other weights (or the shipped ones: leave matcher.weights unset).")


def torch_modules(obj: Any, depth: int = 3) -> list:
    """The torch modules ``obj`` is or holds (in its attributes, ``depth`` levels down): what
    decides its numbers, e.g. a wrapper's model and its verification network."""
    import torch

    if isinstance(obj, torch.nn.Module):
        return [obj]
    if depth == 0 or not hasattr(obj, "__dict__"):
        return []
    return [m for value in vars(obj).values() if not isinstance(value, (str, bytes, int, float, dict, list, tuple))
            for m in torch_modules(value, depth - 1)]


def check_model_finite(model: Any, conf: Mapping | None = None) -> Any:
    """``model`` (a matcher or extractor built from ``conf``), after :func:`check_finite` of every
    torch module it holds; the message names ``conf['weights']`` when set."""
    conf = dict(conf or {})
    source = conf.get("weights") or f"of the {conf.get('name', 'model')}"
    for module in torch_modules(model):
        check_finite(module.state_dict(), source)
    return model


def resolve_weights(key: str, path: str | os.PathLike | None = None) -> Path:
    """Return the path of weight file ``key`` ("gluestick_md", "superpoint_v1").

    ``path`` is the explicit path from a configuration; when given it must exist.
    Raises MissingWeightsError naming the file, every place looked at, the download
    command and the weight-free alternative.
    """
    info = _info(key)
    found, looked = locate(key, path)
    if found is not None:
        return found
    where = "\n".join(f"  - {p}" for p in looked)
    raise MissingWeightsError(
        f"Missing weights: {info.filename} ({info.description}).\nLooked at:\n{where}\n"
        f"Get it with:  python -m gluestick_loc.weights download {key}\n"
        f"  (or download {info.url} yourself and put it in ${ENV_VAR} or {cache_dir()}).\n"
        "Without them, use the default configuration (--config sift_gluestick, shipped weights) or the "
        "network-free --config weightfree"
    )


# ----------------------------------------------------------------------------------------------
# download
# ----------------------------------------------------------------------------------------------


def sha256_of(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK_SIZE), b""):
            digest.update(block)
    return digest.hexdigest()


def git_blob_id(path: str | os.PathLike) -> str:
    """git's object id of a file: SHA-1 of ``b"blob <size>\\0"`` + content (``git hash-object``)."""
    path = Path(path)
    digest = hashlib.sha1(b"blob %d\0" % path.stat().st_size)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK_SIZE), b""):
            digest.update(block)
    return digest.hexdigest()


def verify(key: str, path: str | os.PathLike) -> str | None:
    """Check ``path`` against the known git blob id of weights ``key``.

    Returns the id checked, or None when none is known for ``key``; raises WeightsMismatchError
    naming the file, both ids and what to do.
    """
    info = _info(key)
    if info.git_blob is None:
        return None
    got = git_blob_id(path)
    if got != info.git_blob:
        raise WeightsMismatchError(
            f"{path} is not {info.filename} of {info.url}: its git blob id is {got}, expected {info.git_blob}. "
            f"Delete it and run: python -m gluestick_loc.weights download {key}")
    return got


def download(
    key: str,
    dest_dir: str | os.PathLike | None = None,
    url: str | None = None,
    force: bool = False,
    expected_sha256: str | None = None,
    expected_size: int | None = None,
    *,
    progress: bool = True,
    timeout: float = 60.0,
) -> Path:
    """Download weight file ``key`` into ``dest_dir`` (default: ``cache_dir()``) and return its path.

    ``url`` replaces the known URL (a mirror); ``expected_sha256`` / ``expected_size`` replace the
    values recorded in KNOWN_WEIGHTS (when either is known, the file is checked against it).
    An existing final file is kept unless ``force`` (it is re-checked against a known sha256).
    The data is streamed to ``<name>.part``; a later call resumes it with an HTTP Range request
    (a server that ignores Range sends the whole file and the download restarts from zero).
    The complete file is size- and hash-checked, fsynced and atomically renamed, so the final
    name never holds a partial or mismatching file. Without a known sha256 the computed one is
    printed so that it can be pinned. Raises WeightsDownloadError with the URL, the HTTP status
    and what to do.
    """
    info = _info(key)
    url = url or info.url
    sha = (expected_sha256 or info.sha256 or "").lower() or None
    size = expected_size if expected_size is not None else info.size
    dest = Path(dest_dir).expanduser() if dest_dir is not None else cache_dir()
    dest.mkdir(parents=True, exist_ok=True)
    final = dest / info.filename
    part = dest / (info.filename + ".part")

    if final.is_file() and not force:
        if sha is not None and sha256_of(final) != sha:
            raise WeightsDownloadError(
                f"{final} exists but its sha256 is not {sha}; rerun with --force to download it again."
            )
        try:
            verify(key, final)
        except WeightsMismatchError as err:
            raise WeightsDownloadError(f"{err} (or rerun with --force)") from None
        print(f"{info.filename}: already present at {final}", file=sys.stderr)
        return final
    if force and part.exists():
        part.unlink()

    total = _fetch_to_part(url, part, size, progress, timeout)
    got = part.stat().st_size
    if total is not None and got != total:
        # short: the connection ended early, keep the .part to resume; long: corrupt, drop it
        if got > total:
            part.unlink()
        raise WeightsDownloadError(
            f"Incomplete download of {url}: got {got} of {total} bytes. "
            + ("Run the same command again to resume." if got < total else "Run the same command again.")
        )
    if size is not None and got != size:
        part.unlink()
        raise WeightsDownloadError(
            f"Size mismatch for {url}: got {got} bytes, expected {size}. The download was deleted; "
            "check the URL (or the expected size) and try again."
        )
    digest = sha256_of(part)
    if sha is not None and digest != sha:
        part.unlink()
        raise WeightsDownloadError(
            f"sha256 mismatch for {url}: got {digest}, expected {sha}. The download was deleted; "
            "check the URL (or the expected hash) and try again."
        )
    if info.git_blob is not None:  # a mirror (--url) must serve the same file
        blob = git_blob_id(part)
        if blob != info.git_blob:
            part.unlink()
            raise WeightsDownloadError(
                f"git blob id mismatch for {url}: got {blob}, expected {info.git_blob}. The download was "
                "deleted; check the URL and try again.")
    if sha is None:
        print(f"{info.filename}: sha256 {digest} ({got} bytes); pin it with --sha256 {digest}", file=sys.stderr)
    replace_durably(part, final)
    print(f"{info.filename}: saved to {final}", file=sys.stderr)
    return final


def _fetch_to_part(url: str, part: Path, size: int | None, progress: bool, timeout: float) -> int | None:
    """Stream ``url`` into ``part``, resuming from its current size. Returns the total size or None."""
    from tqdm import tqdm

    offset = part.stat().st_size if part.exists() else 0
    if size is not None and offset > size:  # longer than the whole file: stale or corrupt
        part.unlink()
        offset = 0
    if size is not None and offset == size and offset > 0:
        return size  # already complete; only the checks remain
    for _attempt in range(2):  # a second try only after dropping an unusable .part
        headers = {"User-Agent": "gluestick_loc-weights"}
        if offset > 0:
            headers["Range"] = f"bytes={offset}-"
        try:
            response = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout)
        except urllib.error.HTTPError as e:
            if e.code == 416 and offset > 0:
                # the .part is at least as long as the file: complete, or junk from another file
                complete = _content_range_total(e.headers.get("Content-Range"))
                e.close()
                if complete == offset:
                    return offset
                part.unlink()
                offset = 0
                continue
            e.close()
            raise WeightsDownloadError(
                f"Download failed: HTTP {e.code} {e.reason} for {url}. " + _advice(e.code)
            ) from None
        except (urllib.error.URLError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise WeightsDownloadError(
                f"Download failed: cannot reach {url} ({reason}). Check the network connection "
                "(or use --url with a mirror) and run the command again"
                + (f"; it resumes from {part}." if offset else ".")
            ) from None
        with response:
            status = response.status
            if status == 206:
                start = _content_range_start(response.headers.get("Content-Range"))
                if start != offset:  # a range we did not ask for: start over
                    response.close()
                    part.unlink()
                    offset = 0
                    continue
                total = _content_range_total(response.headers.get("Content-Range"))
                length = response.headers.get("Content-Length")
                if total is None and length is not None:
                    total = offset + int(length)
                mode = "ab"
            else:  # 200: the server ignored Range (or none was sent): the body is the whole file
                offset = 0
                length = response.headers.get("Content-Length")
                total = int(length) if length is not None else None
                mode = "wb"
            if size is not None and total is not None and total != size:
                raise WeightsDownloadError(
                    f"Size mismatch for {url}: the server announces {total} bytes, expected {size}. "
                    "Nothing was saved; check the URL (or the expected size)."
                )
            bar = tqdm(total=total, initial=offset, unit="B", unit_scale=True, unit_divisor=1024,
                       desc=part.name[: -len(".part")], disable=not progress, file=sys.stderr)
            try:
                with open(part, mode) as f:
                    try:
                        while True:
                            block = response.read(CHUNK_SIZE)
                            if not block:
                                break
                            f.write(block)
                            bar.update(len(block))
                    except (OSError, http.client.HTTPException, ValueError) as e:
                        raise WeightsDownloadError(
                            f"Download of {url} was interrupted after {f.tell()} bytes "
                            f"({type(e).__name__}: {e}). Run the same command again to resume from {part}."
                        ) from None
                    finally:
                        f.flush()
                        os.fsync(f.fileno())
            finally:
                bar.close()
            return total
    raise WeightsDownloadError(f"Download of {url} kept failing to resume; delete {part} and try again.")


def _advice(code: int) -> str:
    if code == 404:
        return "The file is not at this address (moved or wrong URL); pass a working one with --url."
    if code in (401, 403):
        return "Access was refused; the host may rate-limit downloads. Try again later or use --url."
    if code >= 500:
        return "The server had an error; try again later."
    return "Check the URL (or pass another one with --url)."


_RANGE = re.compile(r"bytes\s+(\d+|\*)(?:-(\d+))?/(\d+|\*)")


def _content_range_start(value: str | None) -> int | None:
    m = _RANGE.match(value or "")
    return int(m.group(1)) if m and m.group(1) != "*" else None


def _content_range_total(value: str | None) -> int | None:
    m = _RANGE.match(value or "")
    return int(m.group(3)) if m and m.group(3) != "*" else None


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------


def _where(bad: list[str] | None = None) -> str:
    """Where each known file is, verified when its hash is known; keys of mismatching files go to ``bad``."""
    bad = [] if bad is None else bad
    lines = []
    for key, info in KNOWN_WEIGHTS.items():
        found, looked = locate(key)
        lines.append(f"{key}: {info.filename} ({info.description})")
        if found is not None:
            lines.append(f"  found: {found}")
            try:
                blob = verify(key, found)
            except WeightsMismatchError as err:
                lines.append(f"  MISMATCH: {err}")
                bad.append(key)
            else:
                lines.append(f"  verified: git blob {blob}" if blob else
                             f"  not verified: no hash is known for this file (sha256 {sha256_of(found)}, "
                             f"{found.stat().st_size} bytes)")
        else:
            lines.append("  missing; looked at:")
            lines.extend(f"    - {p}" for p in looked)
            lines.append(f"  get it with: python -m gluestick_loc.weights download {key}")
    return "\n".join(lines)


@cli_errors
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gluestick_loc.weights", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    dl = sub.add_parser("download", help="download weight files (default: all known)")
    dl.add_argument("keys", nargs="*", metavar="KEY", help=f"one of {sorted(KNOWN_WEIGHTS)}")
    dl.add_argument("--dir", default=None, help=f"destination directory (default: {cache_dir()})")
    dl.add_argument("--url", default=None, help="download from this URL instead (one KEY only)")
    dl.add_argument("--force", action="store_true", help="download again even if the file exists")
    dl.add_argument("--sha256", default=None, help="expected sha256 of the file (one KEY only)")
    sub.add_parser("where", help="show where each known file was found or looked for")
    args = parser.parse_args(argv)

    if args.command == "where":
        bad: list[str] = []
        print(_where(bad))
        return 2 if bad else 0
    keys = args.keys or list(KNOWN_WEIGHTS)
    unknown = [k for k in keys if k not in KNOWN_WEIGHTS]
    if unknown:
        parser.error(f"unknown weights {unknown}; known: {sorted(KNOWN_WEIGHTS)}")
    if (args.url or args.sha256) and len(keys) != 1:
        parser.error("--url and --sha256 need exactly one KEY")
    status = 0
    for key in keys:
        try:
            path = download(key, args.dir, url=args.url, force=args.force, expected_sha256=args.sha256)
        except WeightsDownloadError as e:
            print(f"error: {key}: {e}", file=sys.stderr)
            status = 1
        else:
            print(path)
    return status


if __name__ == "__main__":
    sys.exit(main())
