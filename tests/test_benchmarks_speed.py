"""Benchmark command lines: bad options and a missing database are one clear line, exit status 2."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

from gluestick_loc.benchmarks import speed as benchmark
from gluestick_loc.benchmarks.speed import time_frontend, time_matcher
from gluestick_loc.datasets.synthetic_inputs import synthetic_image


@pytest.mark.parametrize("argv,message", [
    (["--threads", "0"], "--threads must be >= 1, got 0"),
    (["--repeats", "0"], "--repeats must be >= 1, got 0"),
    (["--localization", "--pair-threads", "0"], "--pair-threads must be >= 1, got 0"),
])
def test_bad_options_exit_2_with_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_localization_without_a_built_database_says_what_to_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--localization", "--outputs", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "build the demo database first" in err and "pipelines.demo" in err


def test_frontend_variants_give_the_same_features(capsys):
    """benchmark --frontend: the shipped front-ends, LSD run first and pytlsd's own sub-sampling
    all give the same features bit for bit (the table says so per row)."""
    result = benchmark.main(["--frontend", "--repeats", "1"])
    rows = result["frontend"]
    assert [(r["extractor"], r["size"]) for r in rows] == [
        ("SIFTWireframe", [640, 480]), ("SIFTWireframe", [1600, 1200]), ("SuperPointWireframe", [640, 480])]
    for r in rows:
        assert r["same_features"], r
        assert set(r["median_ms"]) == set(benchmark.FRONTEND_VARIANTS) and all(v > 0 for v in r["median_ms"].values())
    out = capsys.readouterr().out
    assert out.count("| yes |") == 3


def test_time_matcher_smoke():
    r = time_matcher(64, 16, repeats=2)
    assert r["median_ms"] > 0 and len(r["times_ms"]) == 2
    assert r["peak_mem_mb"] is None or r["peak_mem_mb"] > 0


def test_time_frontend_reports_time_and_memory():
    image = synthetic_image(160, 120)
    assert image.shape == (120, 160) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, synthetic_image(160, 120))  # deterministic
    result = time_frontend(repeats=2, image=image, num_threads=None, warmup=0)
    assert result["median_ms"] > 0 and result["min_ms"] <= result["median_ms"]
    assert result["peak_mem_mb"] > 50 and result["num_nodes"] > 0


@pytest.mark.parametrize("old,new", [("gluestick_loc.benchmark", "gluestick_loc.benchmarks.speed"),
                                     ("gluestick_loc.benchmark_scale", "gluestick_loc.benchmarks.scale"),
                                     ("gluestick_loc.localization.benchmark", "gluestick_loc.benchmarks.ransac")])
def test_the_old_module_paths_forward_to_the_benchmarks_package(old, new):
    import importlib

    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(old)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught)
    assert module.main is importlib.import_module(new).main


def test_the_old_command_still_runs_the_benchmark():
    """``python -m gluestick_loc.localization.benchmark`` (the old entry point) is the new command."""
    run = subprocess.run([sys.executable, "-m", "gluestick_loc.localization.benchmark", "--cases", "everything"],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "everything" in run.stderr
    assert "moved to gluestick_loc.benchmarks.ransac" in run.stderr
