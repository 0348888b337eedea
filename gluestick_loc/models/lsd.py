"""LSD line segments as the GlueStick reference front-end detects them.

pytlsd (Grompone von Gioi's LSD) runs on the uint8 image at increasing scales until one
scale yields enough raw segments (through :mod:`.lsd_core`, which gives pytlsd's output bit for
bit with a faster sub-sampling); short segments are dropped and the longest kept.
Coordinates are full-resolution pixels with pixel centres at integers (pytlsd divides
by the scale and adds no offset), endpoints ordered as LSD returns them.
"""

from __future__ import annotations

import atexit
import os
import struct
import subprocess
import sys
import weakref
from typing import Sequence

import numpy as np

from . import lsd_core

DEFAULT_SCALES = lsd_core.DEFAULT_SCALES

# pytlsd 0.0.2, the build on PyPI, leaks the gradient buffers of every call (about 50 MB per
# 640x480 image through all six scales; a known bug fixed upstream after that release). So LSD
# runs in a helper process (`python -m gluestick_loc.models.lsd`, a fresh interpreter: a forked
# one would inherit open files and their HDF5 locks) that is replaced every 16 images, which
# hands the memory back. GLUESTICK_LOC_LSD_IN_PROCESS=1 runs it in this process instead.
TASKS_PER_WORKER = 16
# start_lsd_lines returns before the helper has answered, so the caller's detector runs meanwhile,
# where this process may use more than one core (see overlap_enabled). False: it waits for the lines
# first (the sequential order; `benchmark --frontend` times both).
OVERLAP = True


def overlap_enabled() -> bool:
    """Overlap LSD with the caller's detector only where this process may use more than one core.
    torch's intra-op thread count is that budget (the executors give each Dask worker its
    ``threads_per_worker``): a one-thread worker runs the two one after the other, so N workers
    keep to N cores instead of 2N busy processes."""
    if not OVERLAP:
        return False
    import torch

    return torch.get_num_threads() > 1
_REQUEST = struct.Struct("<iiii")  # height, width, min_count, number of scales
_REPLY = struct.Struct("<id")  # number of segments, scale used


def _read_exactly(stream, n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise EOFError
    return data


def _close_pipe(pipe) -> None:
    if pipe is not None and not pipe.closed:
        try:
            pipe.close()
        except BrokenPipeError:  # buffered request bytes of a helper that is gone (closed anyway)
            pass


class _LsdWorker:
    """One helper process answering run_lsd_multiscale requests over its stdin / stdout.

    It belongs to the process that made it: a forked child lets go of its pipes at the fork
    (:func:`_release_inherited`) and starts a helper of its own when it needs one.
    """

    def __init__(self, env: dict[str, str] | None = None) -> None:
        self.env = dict(env or {})  # set in the helper's environment on top of this process's
        self.proc: subprocess.Popen | None = None
        self.pid = os.getpid()
        self.calls = 0
        self.pending = False  # a request was sent and its reply not read yet
        _WORKERS.add(self)

    def _start(self) -> subprocess.Popen:
        lsd_core.load()  # here too, so that a fallback's one warning reaches this process's log
        # the package's own root first, so the helper imports this very code
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = {**os.environ, **self.env, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
        return subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)

    def close(self) -> None:
        if self.proc is not None and self.pid == os.getpid():
            if self.pending:  # nobody wants that reply; a large one would block the helper on a full pipe
                self.proc.kill()
            _close_pipe(self.proc.stdin)  # the helper's loop ends at end of input
            self.proc.wait()
            self._close_pipes()
        self.proc, self.pending = None, False

    def _close_pipes(self) -> None:
        for pipe in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            _close_pipe(pipe)

    def submit(self, image_u8: np.ndarray, min_count: int, scales: Sequence[float]) -> None:
        """Send one request; the helper works on it while this process goes on (:meth:`receive`)."""
        if self.pid != os.getpid():  # inherited through a fork: that helper is the parent's
            self.proc, self.pid, self.calls, self.pending = None, os.getpid(), 0, False
        if self.pending:  # a request whose reply nobody took (its caller failed): drop the reply
            try:
                self.receive()
            except RuntimeError:
                pass
        if self.proc is None or self.calls >= TASKS_PER_WORKER:
            self.close()
            self.proc, self.calls = self._start(), 0
        h, w = image_u8.shape
        try:
            self.proc.stdin.write(_REQUEST.pack(h, w, min_count, len(scales))
                                  + np.asarray(scales, "<f8").tobytes() + image_u8.tobytes())
            self.proc.stdin.flush()
        except BrokenPipeError as err:
            self._failed(err)
        self.pending = True

    def receive(self) -> tuple[np.ndarray, float]:
        """The reply to the request :meth:`submit` sent: raw segments (n, 5) and the scale used."""
        self.pending = False
        try:
            n, scale = _REPLY.unpack(_read_exactly(self.proc.stdout, _REPLY.size))
            segs = np.frombuffer(_read_exactly(self.proc.stdout, n * 20), "<f4").reshape(n, 5)
        except EOFError as err:
            self._failed(err)
        self.calls += 1
        return segs.copy(), scale

    def _failed(self, err: BaseException):
        stderr = self.proc.stderr.read().decode(errors="replace")[-2000:]
        self.proc.kill()  # it closed its end of a pipe: dead or about to be; reap it
        self.proc.wait()
        self._close_pipes()
        self.proc = None
        raise RuntimeError(f"The LSD helper process failed:\n{stderr}") from err

    def __call__(self, image_u8: np.ndarray, min_count: int, scales: Sequence[float]):
        self.submit(image_u8, min_count, scales)
        return self.receive()


def _serve(stdin, stdout) -> None:
    """The helper's loop: one request, one reply, until stdin closes."""
    while True:
        try:
            h, w, min_count, n_scales = _REQUEST.unpack(_read_exactly(stdin, _REQUEST.size))
        except EOFError:
            return
        scales = np.frombuffer(_read_exactly(stdin, 8 * n_scales), "<f8")
        image = np.frombuffer(_read_exactly(stdin, h * w), np.uint8).reshape(h, w)
        segs, scale = run_lsd_multiscale(image, min_count, tuple(scales))
        stdout.write(_REPLY.pack(len(segs), scale) + np.ascontiguousarray(segs, "<f4").tobytes())
        stdout.flush()


_WORKERS: "weakref.WeakSet[_LsdWorker]" = weakref.WeakSet()


def _release_inherited() -> None:
    """In a forked child: drop the copies of the parent's helper pipes.

    A child holding the write end of a helper's stdin would keep that helper from seeing the end
    of its input, so the parent, closing it (every TASKS_PER_WORKER images, at exit), would wait
    for as long as the child lives. The descriptors are pointed at /dev/null rather than closed:
    the inherited file objects (whose locks another thread may have held at the fork) are not
    touched, and closing them later closes /dev/null.
    """
    inherited = [w.proc for w in list(_WORKERS) if w.proc is not None and w.pid != os.getpid()]
    if not inherited:
        return
    null = os.open(os.devnull, os.O_RDWR)
    try:
        for proc in inherited:
            for pipe in (proc.stdin, proc.stdout, proc.stderr):
                if pipe is not None and not pipe.closed:
                    os.dup2(null, pipe.fileno())
    finally:
        os.close(null)


os.register_at_fork(after_in_child=_release_inherited)
_worker: _LsdWorker | None = None


def _get_worker() -> _LsdWorker | None:
    global _worker
    if os.environ.get("GLUESTICK_LOC_LSD_IN_PROCESS") == "1":
        return None
    if _worker is None:  # one inherited through a fork starts its own helper (_LsdWorker.submit)
        _worker = _LsdWorker()
        atexit.register(_worker.close)
    return _worker


def run_lsd_multiscale(image_u8: np.ndarray, min_count: int,
                       scales: Sequence[float] = DEFAULT_SCALES) -> tuple[np.ndarray, float]:
    """Run pytlsd at each scale in order and stop at the first with >= min_count segments.

    Returns the raw pytlsd output [n, 5] float32 (x1, y1, x2, y2, angle precision) of that
    scale, or of the last scale when none reaches min_count, and the scale used.
    """
    if len(scales) == 0:
        raise ValueError("scales must not be empty")
    segs = np.zeros((0, 5), np.float32)
    scale = float(scales[-1])
    for scale in scales:
        segs = lsd_core.lsd_segments(image_u8, float(scale))
        if len(segs) >= min_count:
            break
    return np.asarray(segs, dtype=np.float32).reshape(-1, 5), float(scale)


class PendingLines:
    """LSD lines being detected (in the helper process) while the caller does other work, such
    as its keypoint detector: ``start_lsd_lines(...)``, then ``.result()``."""

    def __init__(self, image_u8: np.ndarray, max_n_lines: int, min_length: float, scales: Sequence[float]):
        image_u8 = np.asarray(image_u8)
        if image_u8.ndim != 2 or image_u8.dtype != np.uint8:
            raise ValueError(f"detect_lsd_lines expects a (H, W) uint8 image, got {image_u8.shape} {image_u8.dtype}")
        if image_u8.size == 0:
            raise ValueError(f"detect_lsd_lines got an empty image of shape {image_u8.shape}")
        self.max_n_lines, self.min_length = int(max_n_lines), float(min_length)
        self._segs: np.ndarray | None = np.zeros((0, 5), np.float32) if max_n_lines <= 0 else None
        self._worker = None
        if self._segs is None:
            image_u8 = np.ascontiguousarray(image_u8)
            self._worker = _get_worker()
            if self._worker is None:  # in this process: computed now
                self._segs, _ = run_lsd_multiscale(image_u8, self.max_n_lines, tuple(scales))
            else:
                self._worker.submit(image_u8, self.max_n_lines, tuple(scales))
                if not overlap_enabled():
                    self._segs, _ = self._worker.receive()

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Lines (L, 2, 2) float32 and raw scores (L,) float32, as :func:`detect_lsd_lines`."""
        if self._segs is None:
            self._segs, _ = self._worker.receive()
        segs = self._segs
        lines = segs[:, :4].reshape(-1, 2, 2)
        lengths = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1)  # float32, as the reference
        keep = lengths >= self.min_length
        lines, lengths = lines[keep], lengths[keep]
        scores = segs[keep, 4] * np.sqrt(lengths)
        order = np.argsort(-scores)[:max(self.max_n_lines, 0)]
        return (np.ascontiguousarray(lines[order], dtype=np.float32),
                np.ascontiguousarray(scores[order], dtype=np.float32))


def start_lsd_lines(image_u8: np.ndarray, max_n_lines: int = 250, min_length: float = 15,
                    scales: Sequence[float] = DEFAULT_SCALES) -> PendingLines:
    """Start :func:`detect_lsd_lines` in the LSD helper process and return at once; the
    extractors run their keypoint detector meanwhile (LSD is about half of a front-end's time)."""
    return PendingLines(image_u8, max_n_lines, min_length, scales)


def detect_lsd_lines(image_u8: np.ndarray, max_n_lines: int = 250, min_length: float = 15,
                     scales: Sequence[float] = DEFAULT_SCALES) -> tuple[np.ndarray, np.ndarray]:
    """Detect at most ``max_n_lines`` LSD segments on a grayscale uint8 image (H, W).

    Returns lines (L, 2, 2) float32 ((x1, y1), (x2, y2)) and raw scores (L,) float32 =
    angle precision * sqrt(length), sorted by descending score (numpy's default argsort
    of -score, as the reference). Segments shorter than ``min_length`` px are dropped. An
    image without segments gives arrays of shape (0, 2, 2) and (0,).
    """
    return start_lsd_lines(image_u8, max_n_lines, min_length, scales).result()


if __name__ == "__main__":
    _serve(sys.stdin.buffer, sys.stdout.buffer)
