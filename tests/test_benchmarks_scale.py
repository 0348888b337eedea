"""The scale-out benchmark's synthetic InLoc database: generated once, regenerated when a stopped
run left it unfinished or its settings differ."""

import json

from gluestick_loc.benchmarks import scale as benchmark_scale
from gluestick_loc.datasets import synthetic


def test_the_database_is_kept_when_finished_and_generated_again_when_not(tmp_path):
    root = tmp_path / "inloc"
    assert benchmark_scale.dataset(root, 12, 1, 0.2) == root
    meta = json.loads((root / "synthetic.json").read_text())
    assert meta["bench_scale"] == 0.2 and meta["num_db"] == 12
    marker = root / "kept"
    marker.write_text("")
    benchmark_scale.dataset(root, 12, 1, 0.2)
    assert marker.exists()  # finished, same settings: kept as it is
    (root / synthetic.INCOMPLETE).write_text("generation started, not finished\n")
    (root / "synthetic.json").write_text('{"num_db": 12, "num_q')  # cut short by the stop
    benchmark_scale.dataset(root, 12, 1, 0.2)
    assert not (root / synthetic.INCOMPLETE).exists()
    assert json.loads((root / "synthetic.json").read_text())["bench_scale"] == 0.2
    (root / "synthetic.json").write_text('{"num_db": 12, "num_q')  # unreadable without the marker
    benchmark_scale.dataset(root, 12, 1, 0.2)
    assert json.loads((root / "synthetic.json").read_text())["num_query"] == 1
    marker.write_text("")
    benchmark_scale.dataset(root, 12, 1, 0.2, seed=1)  # another seed: another scene
    assert not marker.exists() and json.loads((root / "synthetic.json").read_text())["seed"] == 1
