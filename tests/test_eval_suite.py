"""The matching-evaluation suite: its config, the per-configuration overrides, and checks that
come before any data is generated or any model built (the end-to-end run is in test_eval_matching.py)."""

from __future__ import annotations

import pytest

from gluestick_loc.config import ConfigError
from gluestick_loc.evaluation import suite
from gluestick_loc.pipelines import matching_eval


def test_quick_block_then_the_overrides():
    full = suite.load_eval_config()
    assert full.depth.num_pairs == 24 and full.homography.skip_images == 5
    quick = suite.load_eval_config(quick=True)
    assert quick.depth.num_pairs == 3 and quick.rotation.width == 320 and quick.homography.skip_images == 5
    # the overrides come last: they win over the quick block
    both = suite.load_eval_config(quick=True, sets=["depth.num_pairs=6", "seed=2"])
    assert both.depth.num_pairs == 6 and both.depth.num_frames == 9 and both.seed == 2


def test_overrides_go_to_their_configuration():
    per = suite.per_config_overrides(["a", "b"], ["a:matcher.filter_threshold=0.3", "all:rotations=4"])
    assert per == {"a": ["matcher.filter_threshold=0.3", "rotations=4"], "b": ["rotations=4"]}
    with pytest.raises(ConfigError, match="CONFIG:KEY=VALUE"):
        suite.per_config_overrides(["a"], ["matcher.filter_threshold=0.3"])
    with pytest.raises(ConfigError, match="'c', not in --configs"):
        suite.per_config_overrides(["a"], ["c:rotations=4"])


@pytest.mark.parametrize("configs, overrides, named", [
    (["weightfree"], ["weightfree:matcher.line_treshold=0.1"], "matcher.line_treshold"),
    (["sift_gluestick", "weightfree"], ["all:extractor.max_num_keypoints=many"], "extractor.max_num_keypoints"),
    (["opencv_sift"], ["opencv_sift:rotations=4"], "opencv_sift takes no overrides"),
    (["sift_gluestik"], [], "Config 'sift_gluestik' not found"),
])
def test_a_bad_configuration_stops_the_run_before_any_work(tmp_path, configs, overrides, named):
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=named):
        suite.main(suite.load_eval_config(quick=True), configs, ["depth"], out, overrides)
    assert not out.exists()  # no data generated, no model built


def test_unknown_evaluation_is_named():
    with pytest.raises(ConfigError, match="'depths'.*homography"):
        suite.main(suite.load_eval_config(), ["weightfree"], ["depths"], "unused")


def test_command_line_ends_a_typo_with_one_line_and_status_2(tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        matching_eval.main(["--quick", "--set", "depth.num_pair=3", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "depth.num_pair" in err[0] and "num_pairs" in err[0] and "Traceback" not in err[0]
    with pytest.raises(SystemExit) as exc:
        matching_eval.main(["--quick", "--configs", "weightfree", "--override",
                            "weightfree:matcher.line_treshold=0.1", "--out", str(out)])
    assert exc.value.code == 2 and "matcher.line_treshold" in capsys.readouterr().err
    assert not out.exists()


def test_held_out_photos_skip_and_count():
    conf = suite.load_eval_config(sets=["homography.skip_images=5", "homography.num_images=2"]).homography
    photos = suite.held_out_photos(conf)
    assert len(photos) == 2 and photos == sorted(photos)
    every = suite.held_out_photos(suite.load_eval_config(sets=["homography.skip_images=0"]).homography)
    assert photos == every[5:7]
    with pytest.raises(FileNotFoundError, match="skip_images=99 leaves no photo"):
        suite.held_out_photos(suite.load_eval_config(sets=["homography.skip_images=99"]).homography)
