"""gluestick_loc.pipelines.common: a pipeline's --config takes a localization config or a features config."""

import subprocess
import sys
from pathlib import Path

import pytest

from gluestick_loc.config import ConfigError, load_config, to_dict
from gluestick_loc.pipelines import common

ROOT = Path(__file__).resolve().parents[1]


def test_a_features_config_runs_the_pipelines_default_with_it(caplog):
    with caplog.at_level("INFO", logger="pipelines"):
        got = common.load_pipeline_config("weightfree", ["retrieval.num_pairs=4"], "localization/sevenscenes")
    want = load_config("localization/sevenscenes", ["features=weightfree", "retrieval.num_pairs=4"],
                       kind="localization")
    assert to_dict(got) == to_dict(want) and got.features == "weightfree"
    assert "--config weightfree is a features config: running localization/sevenscenes with features=weightfree" \
        in caplog.text
    # a localization config is taken as it is
    assert to_dict(common.load_pipeline_config("localization/inloc", [], "localization/sevenscenes")) == \
        to_dict(load_config("localization/inloc", kind="localization"))


def test_a_features_yaml_is_recognised_and_a_localization_yaml_is_not(tmp_path):
    feats = tmp_path / "mine.yaml"
    feats.write_text((ROOT / "gluestick_loc" / "configs" / "weightfree.yaml").read_text())
    loc = tmp_path / "loc.yaml"
    loc.write_text("features: weightfree\n")
    assert common.is_features_config(feats) and common.is_features_config("sift_gluestick")
    assert not common.is_features_config(loc) and not common.is_features_config("localization/sevenscenes")
    assert common.load_pipeline_config(feats, [], "localization/inloc").features == str(feats)


def test_inlocs_early_abstention_is_for_gluestick_and_another_matcher_runs_without_it():
    conf = common.load_pipeline_config("localization/inloc", [], "localization/inloc")
    assert conf.matcher.adaptive.enabled and conf.matcher.adaptive.abstain_below == 20
    assert conf.matcher.adaptive.prune_threshold is None and conf.matcher.adaptive.exit_confidence is None
    other = common.load_pipeline_config("weightfree", [], "localization/inloc")
    assert other.matcher.name == "nn_endpoints" and "adaptive" not in other.matcher
    with pytest.raises(ConfigError, match="localization_matcher.adaptive' \\(override"):
        common.load_pipeline_config("weightfree", ["localization_matcher.adaptive.enabled=true"], "localization/inloc")


def test_without_a_default_a_features_config_is_still_refused():
    with pytest.raises(ConfigError):
        common.load_pipeline_config("weightfree")


@pytest.mark.parametrize("name", ["sevenscenes", "inloc"])
def test_help_says_how_to_pick_the_matcher(name):
    out = subprocess.run([sys.executable, "-m", f"gluestick_loc.pipelines.{name}", "--help"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    assert "--config weightfree" in " ".join(out.split()) and "features=weightfree" in " ".join(out.split())
