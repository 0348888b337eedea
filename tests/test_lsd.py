"""LSD line detection against the reference detect_lsd_lines (demo pair and synthetic image)."""

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import pytlsd
import torch

from gluestick_loc.models.lsd import DEFAULT_SCALES, detect_lsd_lines, run_lsd_multiscale
from gluestick_loc.utils.io import read_image

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def demo_golden():
    return torch.load(DATA / "lsd_demo_pair_golden.pt", weights_only=True)


@pytest.fixture(scope="module")
def wireframe_golden():
    return torch.load(DATA / "wireframe_golden_io.pt", weights_only=True)


@pytest.mark.parametrize("name", ["img1.jpg", "img2.jpg"])
def test_demo_pair_matches_reference(demo_golden, name):
    entry = demo_golden["images"][name]
    image = read_image(DATA / "gluestick_pair" / name)
    # The decoder must be the one the golden data was made with, or the comparison is meaningless.
    assert hashlib.sha256(image.tobytes()).hexdigest() == entry["gray_sha256"]
    assert list(image.shape) == entry["shape"].tolist()
    for run_name, run in entry["runs"].items():
        max_n_lines = int(run_name.rsplit("_", 1)[1])
        segs, scale = run_lsd_multiscale(image, max_n_lines)
        assert [scale] == pytest.approx(run["lsd_scales_called"].tolist())
        assert len(segs) == int(run["lsd_counts"][0])
        lines, scores = detect_lsd_lines(image, max_n_lines)
        assert lines.shape == (max_n_lines, 2, 2) and lines.dtype == np.float32
        np.testing.assert_allclose(lines, run["lines"][0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(scores, run["raw_line_scores"][0].numpy(), atol=1e-6, rtol=0)


def test_raw_calls_and_multiscale_retry_on_synthetic_image(wireframe_golden):
    image = wireframe_golden["image_uint8"].numpy()
    for name, case in wireframe_golden["cases"].items():
        calls = case["lsd_calls"]
        for call in calls:  # the raw pytlsd output, scale by scale
            np.testing.assert_array_equal(pytlsd.lsd(image, scale=call["scale"]), call["segments"].numpy())
        max_n_lines = case["conf"]["max_n_lines"]
        segs, scale = run_lsd_multiscale(image, max_n_lines)
        # The retry stops at the last scale called by the reference.
        assert scale == pytest.approx(calls[-1]["scale"]), name
        np.testing.assert_array_equal(segs, calls[-1]["segments"].numpy())
        lines, scores = detect_lsd_lines(image, max_n_lines, case["conf"]["min_length"])
        np.testing.assert_allclose(lines, case["outputs"]["orig_lines"][0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(scores / (scores.max() + 1e-8), case["outputs"]["line_scores"][0].numpy(),
                                   atol=1e-6, rtol=0)
    assert [c["scale"] for c in wireframe_golden["cases"]["runpy"]["lsd_calls"]] == list(DEFAULT_SCALES)


def test_length_filter_score_and_order():
    image = np.full((200, 300), 30, np.uint8)
    cv2.rectangle(image, (40, 50), (250, 150), 220, -1)  # long edges
    cv2.rectangle(image, (10, 10), (20, 30), 220, -1)  # short edges (10-20 px)
    one_scale = (1.0,)  # a smaller budget would otherwise stop the retry at another scale
    lines, scores = detect_lsd_lines(image, max_n_lines=250, min_length=15, scales=one_scale)
    lengths = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1)
    assert len(lines) > 0 and lengths.min() >= 15
    np.testing.assert_allclose(scores, 0.125 * np.sqrt(lengths), rtol=1e-6)
    assert np.all(np.diff(scores) <= 0)
    top2, _ = detect_lsd_lines(image, max_n_lines=2, min_length=15, scales=one_scale)
    np.testing.assert_array_equal(top2, lines[:2])
    longer, _ = detect_lsd_lines(image, max_n_lines=250, min_length=25, scales=one_scale)
    assert 0 < len(longer) < len(lines)


def test_retry_stops_at_first_scale_with_enough_segments():
    image = np.full((200, 300), 30, np.uint8)
    for i in range(12):
        cv2.line(image, (10 + 24 * i, 20), (30 + 20 * i, 180), 230, 3)
    counts = [len(pytlsd.lsd(image, scale=s)) for s in DEFAULT_SCALES]
    target = counts[0] + 1  # more than the first scale finds
    _, scale = run_lsd_multiscale(image, target)
    first_ok = next((s for s, c in zip(DEFAULT_SCALES, counts) if c >= target), DEFAULT_SCALES[-1])
    assert scale == first_ok
    assert scale != DEFAULT_SCALES[-1]
    segs, scale = run_lsd_multiscale(image, max(counts) + 1)  # never reached: the LAST scale, not the best
    assert scale == DEFAULT_SCALES[-1] and len(segs) == counts[-1]


def test_no_lines_gives_empty_arrays(wireframe_golden):
    for image in (np.full((64, 80), 128, np.uint8), wireframe_golden["no_lines"]["image_uint8"].numpy()):
        lines, scores = detect_lsd_lines(image)
        assert lines.shape == (0, 2, 2) and lines.dtype == np.float32
        assert scores.shape == (0,) and scores.dtype == np.float32


def test_bad_input():
    with pytest.raises(ValueError, match="uint8"):
        detect_lsd_lines(np.zeros((32, 32), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        detect_lsd_lines(np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="empty"):
        detect_lsd_lines(np.zeros((0, 32), np.uint8))


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return int(f.read().split("VmRSS:")[1].split()[0]) / 1024


def test_lsd_runs_without_growing_memory(monkeypatch):
    """pytlsd 0.0.2 leaks ~50 MB per image; the helper process keeps this process flat."""
    rng = np.random.default_rng(0)
    image = (rng.random((480, 640)) * 40 + 100).astype(np.uint8)  # few lines: all six scales run
    image[100:380, 200:205] = 250
    first = detect_lsd_lines(image, 300)
    before = _rss_mb()
    for _ in range(12):
        lines, scores = detect_lsd_lines(image, 300)
    assert _rss_mb() - before < 60
    np.testing.assert_array_equal(lines, first[0])
    monkeypatch.setenv("GLUESTICK_LOC_LSD_IN_PROCESS", "1")
    in_process = detect_lsd_lines(image, 300)
    np.testing.assert_array_equal(in_process[0], first[0])
    np.testing.assert_array_equal(in_process[1], first[1])


def test_lines_started_early_equal_lines_detected_at_once():
    """Extractors start LSD in its helper process, run their detector, then take the lines."""
    from gluestick_loc.models.lsd import start_lsd_lines

    a = read_image(DATA / "gluestick_pair" / "img1.jpg")
    b = read_image(DATA / "gluestick_pair" / "img2.jpg")
    want_a, want_b = detect_lsd_lines(a, 250), detect_lsd_lines(b, 250)
    pending = start_lsd_lines(a, 250)
    got = pending.result()
    np.testing.assert_array_equal(got[0], want_a[0])
    np.testing.assert_array_equal(got[1], want_a[1])
    start_lsd_lines(a, 250)  # a caller that failed before taking its lines
    again = start_lsd_lines(b, 250).result()  # gets b's lines, not a's stale reply
    np.testing.assert_array_equal(again[0], want_b[0])


def test_a_dead_helper_is_reported_reaped_and_replaced():
    """A helper that dies mid-request gives one clear error; its pipes are closed, the process
    reaped, and the next request starts a new helper with the same lines."""
    import signal

    from gluestick_loc.models.lsd import _LsdWorker

    image = read_image(DATA / "gluestick_pair" / "img1.jpg")
    worker = _LsdWorker()
    try:
        want = worker(image, 250, DEFAULT_SCALES)
        dead = worker.proc
        dead.kill()  # not waited for here: the worker must reap it
        with pytest.raises(RuntimeError, match="The LSD helper process failed"):
            worker(image, 250, DEFAULT_SCALES)
        assert worker.proc is None and dead.returncode == -signal.SIGKILL
        assert dead.stdin.closed and dead.stdout.closed and dead.stderr.closed
        again = worker(image, 250, DEFAULT_SCALES)
        assert worker.proc is not dead
        np.testing.assert_array_equal(again[0], want[0])
    finally:
        helper = worker.proc
        worker.close()
    assert helper.returncode == 0 and helper.stdout.closed and helper.stderr.closed


def test_closing_with_an_unread_reply_does_not_wait_for_the_helper():
    """At exit a request may be pending (its caller failed): the helper is killed, not waited
    for, since a reply larger than the pipe's buffer would keep it blocked on writing."""
    import signal

    from gluestick_loc.models.lsd import _LsdWorker

    worker = _LsdWorker()
    worker.submit(read_image(DATA / "gluestick_pair" / "img1.jpg"), 250, DEFAULT_SCALES)
    helper = worker.proc
    worker.close()
    assert helper.returncode == -signal.SIGKILL and not worker.pending
    assert helper.stdin.closed and helper.stdout.closed and helper.stderr.closed


def test_a_forked_child_leaves_the_helper_to_its_parent():
    """A child forked while a helper runs (a DataLoader worker, a fork pool) gets a helper of its
    own, and holds no copy of the parent's pipes: the parent's helper still answers the parent,
    and closing it does not wait for the child to exit."""
    import os
    import time

    from gluestick_loc.models.lsd import _LsdWorker

    image = read_image(DATA / "gluestick_pair" / "img1.jpg")
    worker = _LsdWorker()
    want = worker(image, 250, DEFAULT_SCALES)
    parents_helper = worker.proc
    report_r, report_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: the same lines from a helper of its own, then it stays alive a while
        try:
            segs, _ = worker(image, 250, DEFAULT_SCALES)
            own = worker.proc is not parents_helper and worker.proc.pid != parents_helper.pid
            worker.close()
            os.write(report_w, b"ok" if own and np.array_equal(segs, want[0]) else b"no")
            time.sleep(10)
        finally:
            os._exit(0)
    os.close(report_w)
    try:
        assert os.read(report_r, 2) == b"ok"  # the child's own checks
        np.testing.assert_array_equal(worker(image, 250, DEFAULT_SCALES)[0], want[0])
        t0 = time.perf_counter()
        worker.close()
        assert time.perf_counter() - t0 < 5  # not until the child's 10 s are over
        assert parents_helper.returncode == 0
    finally:
        os.close(report_r)
        os.kill(pid, 9)
        os.waitpid(pid, 0)
