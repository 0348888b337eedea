"""Finding weight files, and downloading them from a local HTTP server (never the internet)."""

from __future__ import annotations

import hashlib
import re
import socket
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from gluestick_loc import weights
from gluestick_loc.weights import (
    ENV_VAR,
    KNOWN_WEIGHTS,
    MissingWeightsError,
    WeightsDownloadError,
    download,
    resolve_weights,
)

KEY = "gluestick_md"  # no hash is known for it: downloads of a test payload are checked by sha256 only
FILENAME = KNOWN_WEIGHTS[KEY].filename
SUPERPOINT = KNOWN_WEIGHTS["superpoint_v1"]
PAYLOAD = np.random.default_rng(0).integers(0, 256, 2 * weights.CHUNK_SIZE + 12345, np.uint8).tobytes()
PAYLOAD_SHA = hashlib.sha256(PAYLOAD).hexdigest()


@pytest.fixture(autouse=True)
def isolated_env(tmp_path, monkeypatch):
    """Weights dirs under tmp_path; no proxy between the client and 127.0.0.1."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv(ENV_VAR, raising=False)
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")


# ---------------------------------------------------------------------------------------------
# resolving
# ---------------------------------------------------------------------------------------------


def test_resolve_order_explicit_then_env_then_cache(tmp_path, monkeypatch):
    cache = tmp_path / "xdg" / "gluestick_loc"
    env_dir = tmp_path / "env"
    explicit = tmp_path / "somewhere" / "my_superpoint.pth"
    for p in (cache / FILENAME, env_dir / FILENAME, explicit):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")

    assert resolve_weights(KEY) == cache / FILENAME
    monkeypatch.setenv(ENV_VAR, str(env_dir))
    assert resolve_weights(KEY) == env_dir / FILENAME
    assert resolve_weights(KEY, explicit) == explicit
    (env_dir / FILENAME).unlink()
    assert resolve_weights(KEY) == cache / FILENAME  # env dir set but empty: falls through
    with pytest.raises(MissingWeightsError):  # an explicit path must exist, no fallback
        resolve_weights(KEY, tmp_path / "nope.pth")
    with pytest.raises(KeyError, match="known"):
        resolve_weights("not_a_model")


def test_missing_weights_message_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "env"))
    with pytest.raises(MissingWeightsError) as err:
        resolve_weights("gluestick_md")
    msg = str(err.value)
    assert "checkpoint_GlueStick_MD.tar" in msg
    assert str(tmp_path / "env" / "checkpoint_GlueStick_MD.tar") in msg
    assert str(tmp_path / "xdg" / "gluestick_loc" / "checkpoint_GlueStick_MD.tar") in msg
    assert "python -m gluestick_loc.weights download gluestick_md" in msg
    assert "--config sift_gluestick" in msg and "--config weightfree" in msg  # the download-free ones
    assert isinstance(err.value, FileNotFoundError)


# ---------------------------------------------------------------------------------------------
# a local file server
# ---------------------------------------------------------------------------------------------


class _Handler(BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server naming)
        srv = self.server
        srv.ranges.append(self.headers.get("Range"))
        if self.path != "/file.bin":
            self.send_error(404, "Not Found")
            return
        data = srv.payload
        start = 0
        rng = self.headers.get("Range")
        if rng and srv.support_range:
            start = int(re.fullmatch(r"bytes=(\d+)-", rng).group(1))
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(data) - start))
        self.end_headers()
        body = data[start:]
        if srv.cut_after is not None:  # drop the connection part-way
            body = body[: srv.cut_after]
            self.close_connection = True
        self.wfile.write(body)
        srv.bytes_sent += len(body)

    def log_message(self, *args):
        pass


class _Server(ThreadingHTTPServer):
    def handle_error(self, request, client_address):
        """The interrupted-download tests drop connections on purpose; anything else is shown."""
        if not isinstance(sys.exc_info()[1], (ConnectionError, TimeoutError)):
            super().handle_error(request, client_address)


@pytest.fixture
def server():
    srv = _Server(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.payload, srv.support_range, srv.cut_after = PAYLOAD, True, None
    srv.ranges, srv.bytes_sent = [], 0
    srv.url = f"http://127.0.0.1:{srv.server_address[1]}/file.bin"
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield srv
    srv.shutdown()
    srv.server_close()
    thread.join(5)


def _get(dest, srv, **kw):
    return download(KEY, dest, url=srv.url, progress=False, **kw)


# ---------------------------------------------------------------------------------------------
# downloading
# ---------------------------------------------------------------------------------------------


def test_full_download_checks_hash_and_leaves_no_part(tmp_path, server):
    path = _get(tmp_path, server, expected_sha256=PAYLOAD_SHA, expected_size=len(PAYLOAD))
    assert path == tmp_path / FILENAME
    assert path.read_bytes() == PAYLOAD
    assert not (tmp_path / (FILENAME + ".part")).exists()
    assert server.ranges == [None]


def test_default_destination_is_cache_and_unknown_hash_is_printed(tmp_path, server, capsys):
    path = download(KEY, url=server.url, progress=False)
    assert path == tmp_path / "xdg" / "gluestick_loc" / FILENAME
    assert resolve_weights(KEY) == path
    assert PAYLOAD_SHA in capsys.readouterr().err


def test_resume_from_partial_file(tmp_path, server):
    done = weights.CHUNK_SIZE + 777
    (tmp_path / (FILENAME + ".part")).write_bytes(PAYLOAD[:done])
    path = _get(tmp_path, server, expected_sha256=PAYLOAD_SHA)
    assert path.read_bytes() == PAYLOAD
    assert server.ranges == [f"bytes={done}-"]
    assert server.bytes_sent == len(PAYLOAD) - done  # only the missing tail travelled


def test_server_without_range_support_restarts(tmp_path, server):
    server.support_range = False
    (tmp_path / (FILENAME + ".part")).write_bytes(b"\0" * 5000)  # wrong bytes: must be discarded
    path = _get(tmp_path, server, expected_sha256=PAYLOAD_SHA)
    assert path.read_bytes() == PAYLOAD
    assert server.ranges == ["bytes=5000-"] and server.bytes_sent == len(PAYLOAD)


def test_interrupted_download_leaves_no_final_file_and_resumes(tmp_path, server):
    server.cut_after = weights.CHUNK_SIZE + 100
    with pytest.raises(WeightsDownloadError, match="resume"):
        _get(tmp_path, server, expected_sha256=PAYLOAD_SHA)
    assert not (tmp_path / FILENAME).exists()
    part = tmp_path / (FILENAME + ".part")
    assert part.stat().st_size == weights.CHUNK_SIZE + 100

    server.cut_after = None
    path = _get(tmp_path, server, expected_sha256=PAYLOAD_SHA)
    assert path.read_bytes() == PAYLOAD and not part.exists()
    assert server.ranges[-1] == f"bytes={weights.CHUNK_SIZE + 100}-"


def test_complete_part_is_finished_after_416(tmp_path, server):
    (tmp_path / (FILENAME + ".part")).write_bytes(PAYLOAD)
    path = _get(tmp_path, server, expected_sha256=PAYLOAD_SHA)
    assert path.read_bytes() == PAYLOAD
    assert server.bytes_sent == 0


def test_sha256_mismatch_leaves_nothing(tmp_path, server):
    with pytest.raises(WeightsDownloadError, match="sha256 mismatch") as err:
        _get(tmp_path, server, expected_sha256="0" * 64)
    assert PAYLOAD_SHA in str(err.value) and server.url in str(err.value)
    assert not (tmp_path / FILENAME).exists()
    assert not (tmp_path / (FILENAME + ".part")).exists()


def test_size_mismatch_is_refused_before_saving(tmp_path, server):
    with pytest.raises(WeightsDownloadError, match="Size mismatch"):
        _get(tmp_path, server, expected_size=len(PAYLOAD) - 1)
    assert not (tmp_path / FILENAME).exists()


def test_404_gives_clear_error(tmp_path, server):
    url = server.url.replace("file.bin", "missing.bin")
    with pytest.raises(WeightsDownloadError) as err:
        download(KEY, tmp_path, url=url, progress=False)
    msg = str(err.value)
    assert "HTTP 404" in msg and url in msg and "--url" in msg
    assert not (tmp_path / FILENAME).exists()


def test_unreachable_host_gives_clear_error(tmp_path):
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/file.bin"
    with pytest.raises(WeightsDownloadError, match="cannot reach") as err:
        download(KEY, tmp_path, url=url, progress=False, timeout=5)
    assert url in str(err.value)


def test_existing_file_is_kept_unless_forced(tmp_path, server):
    final = tmp_path / FILENAME
    final.write_bytes(b"old")
    assert _get(tmp_path, server) == final and final.read_bytes() == b"old"
    assert server.ranges == []
    with pytest.raises(WeightsDownloadError, match="--force"):  # known hash, wrong content
        _get(tmp_path, server, expected_sha256=PAYLOAD_SHA)
    _get(tmp_path, server, force=True, expected_sha256=PAYLOAD_SHA)
    assert final.read_bytes() == PAYLOAD


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def test_cli_download_and_where(tmp_path, server, capsys):
    dest = tmp_path / "w"
    rc = weights.main(["download", KEY, "--dir", str(dest), "--url", server.url, "--sha256", PAYLOAD_SHA])
    assert rc == 0 and (dest / FILENAME).read_bytes() == PAYLOAD
    assert str(dest / FILENAME) in capsys.readouterr().out

    bad = server.url.replace("file.bin", "gone.bin")
    assert weights.main(["download", KEY, "--dir", str(dest), "--url", bad, "--force"]) == 1
    assert "HTTP 404" in capsys.readouterr().err
    assert (dest / FILENAME).read_bytes() == PAYLOAD  # a failed forced download keeps the old file

    with pytest.raises(SystemExit):
        weights.main(["download", "--url", server.url])  # --url needs exactly one key


def test_where_lists_found_and_missing(tmp_path, monkeypatch):
    env_dir = tmp_path / "env"
    env_dir.mkdir()
    (env_dir / FILENAME).write_bytes(b"x")
    monkeypatch.setenv(ENV_VAR, str(env_dir))
    out = subprocess.run([sys.executable, "-m", "gluestick_loc.weights", "where"],
                         capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout
    assert f"found: {env_dir / FILENAME}" in out
    assert "not verified: no hash is known" in out  # the GlueStick checkpoint
    assert str(tmp_path / "xdg" / "gluestick_loc" / SUPERPOINT.filename) in out
    assert "download superpoint_v1" in out


# ---------------------------------------------------------------------------------------------
# git blob ids
# ---------------------------------------------------------------------------------------------


def test_git_blob_id_is_what_git_hash_object_gives(tmp_path):
    empty, hello = tmp_path / "empty", tmp_path / "hello"
    empty.write_bytes(b"")
    hello.write_bytes(b"hello\n")
    assert weights.git_blob_id(empty) == "e69de29bb2d1d6434b8b29ae775ad8c2e48c5391"
    assert weights.git_blob_id(hello) == "ce013625030ba8dba906f756967f9e9ca394464a"
    big = tmp_path / "big"
    big.write_bytes(PAYLOAD)  # several read chunks
    assert weights.git_blob_id(big) == hashlib.sha1(b"blob %d\0" % len(PAYLOAD) + PAYLOAD).hexdigest()


def test_superpoint_is_pinned_by_its_blob_id_and_where_flags_another_file(tmp_path, monkeypatch):
    assert SUPERPOINT.git_blob == "107a444ca318d487390137d619d49f2f0a3b1ad8"
    env_dir = tmp_path / "env"
    env_dir.mkdir()
    (env_dir / SUPERPOINT.filename).write_bytes(b"not the SuperPoint weights")
    monkeypatch.setenv(ENV_VAR, str(env_dir))
    with pytest.raises(weights.WeightsMismatchError, match="107a444c"):
        weights.verify("superpoint_v1", env_dir / SUPERPOINT.filename)
    proc = subprocess.run([sys.executable, "-m", "gluestick_loc.weights", "where"], capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 2 and "MISMATCH" in proc.stdout and str(env_dir / SUPERPOINT.filename) in proc.stdout


def test_download_refuses_a_superpoint_file_with_another_blob_id(tmp_path, server):
    with pytest.raises(WeightsDownloadError, match="git blob id mismatch"):
        download("superpoint_v1", tmp_path / "w", url=server.url, progress=False)
    assert not (tmp_path / "w" / SUPERPOINT.filename).exists()
    assert not list((tmp_path / "w").glob("*.part"))
    (tmp_path / "w" / SUPERPOINT.filename).write_bytes(PAYLOAD)  # an existing wrong file is not kept quietly
    with pytest.raises(WeightsDownloadError, match="git blob id"):
        download("superpoint_v1", tmp_path / "w", url=server.url, progress=False)


def test_local_mirror_file_url(tmp_path):
    mirror = tmp_path / "mirror" / "sp.pth"
    mirror.parent.mkdir()
    mirror.write_bytes(PAYLOAD)
    path = download(KEY, tmp_path / "w", url=mirror.as_uri(), expected_sha256=PAYLOAD_SHA, progress=False)
    assert path.read_bytes() == PAYLOAD


def test_relative_explicit_path_also_found_from_the_project_root(tmp_path, monkeypatch):
    from gluestick_loc.weights import PROJECT_ROOT

    monkeypatch.chdir(tmp_path)  # not the repository: the path is not valid from here
    found = resolve_weights("gluestick_md", "tests/data/gluestick_small.pt")
    assert found == PROJECT_ROOT / "tests/data/gluestick_small.pt"
    with pytest.raises(MissingWeightsError, match="nope.pt"):
        resolve_weights("gluestick_md", "nope.pt")


def test_weights_with_a_nan_or_inf_are_refused_naming_the_first_bad_tensor():
    import torch

    state = {"a.weight": torch.ones(3), "b.weight": torch.tensor([1.0, float("inf")]),
             "c.bias": torch.tensor([float("nan")]), "steps": torch.tensor([3])}
    with pytest.raises(ValueError, match=r"model\.pt: tensor 'b\.weight' holds 1 NaN or infinite values of 2"):
        weights.check_finite(state, "model.pt")
    weights.check_finite({"a.weight": torch.ones(3), "steps": torch.tensor([3])}, "model.pt")


def test_a_configured_weights_path_that_is_not_a_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="/dev/zero is not a regular file"):
        weights.resolve_weights("gluestick_md", "/dev/zero")
    with pytest.raises(ValueError, match="is a folder"):
        weights.resolve_weights("gluestick_md", tmp_path)
