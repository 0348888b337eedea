"""The hybrid RANSAC benchmark command (gluestick_loc.benchmarks.ransac)."""

import json

import pytest

from gluestick_loc.benchmarks import ransac as benchmark
from gluestick_loc.localization import compiled_loop


def test_low_inlier_case_writes_both_methods_and_the_loop_used(tmp_path, capsys):
    out = tmp_path / "ransac.json"
    benchmark.main(["--trials", "2", "--cases", "low_inlier", "--stopping", "joint", "--out", str(out)])
    result = json.loads(out.read_text())["low_inlier"]
    assert result["setup"]["stopping"] == "joint" and result["setup"]["num_points"] == 300 and result["setup"]["outlier_ratio"] == 0.85
    assert result["setup"]["backend"] == ("compiled" if compiled_loop.load() is not None else "python")
    for name in ("hybrid", "poselib"):
        r = result["results"][name]
        assert r["median_rot_deg"] < 0.5 and r["median_trans_m"] < 0.05
        assert r["median_ms"] > 0
    assert result["results"]["peak_mem_mb"] > 0
    assert "our loop: " in capsys.readouterr().out


def test_bad_arguments_are_refused_with_the_valid_values(capsys):
    with pytest.raises(SystemExit) as e:
        benchmark.main(["--backend", "fast"])
    assert e.value.code == 2 and "invalid choice: 'fast'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        benchmark.main(["--stopping", "never"])
    assert e.value.code == 2 and "invalid choice: 'never'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        benchmark.main(["--cases", "everything"])
    assert e.value.code == 2 and "unknown --cases" in "".join(capsys.readouterr())
    with pytest.raises(ValueError, match="unknown backend"):
        benchmark.resolve_backend("fast")
