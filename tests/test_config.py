"""Configs refuse mistakes: unknown keys, wrong types, unknown variants, forbidden keys, by name."""

import pytest
from omegaconf import OmegaConf

from gluestick_loc.config import CONFIG_DIR, ConfigError, find_config, kind_of, known_configs, load_config


def test_every_shipped_config_loads_and_is_struct():
    for name in known_configs():
        kind = kind_of(name)
        conf = load_config(name, kind=kind)
        assert bool(OmegaConf.is_struct(conf)) == (kind is not None), name


def test_configs_prefix_and_yaml_suffix_find_the_shipped_file():
    assert find_config("configs/batch.yaml") == find_config("batch") == CONFIG_DIR / "batch.yaml"


@pytest.mark.parametrize("override, named", [
    ("matcher.filter_treshold=0.1", "matcher.filter_treshold"),      # a typo
    ("extractor.max_num_keypoint=100", "extractor.max_num_keypoint"),
    ("rotatons=4", "rotatons"),
])
def test_unknown_key_names_the_key_and_the_valid_ones(override, named):
    with pytest.raises(ConfigError) as exc:
        load_config("sift_gluestick", [override])
    msg = str(exc.value)
    assert named in msg and override in msg and "valid keys" in msg


def test_typo_lists_the_valid_keys_of_its_section():
    with pytest.raises(ConfigError, match="filter_threshold") as exc:
        load_config("sift_gluestick", ["matcher.filter_treshold=0.1"])
    assert "line_filter_threshold" in str(exc.value)


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match="extractor.max_num_keypoints"):
        load_config("sift_gluestick", ["extractor.max_num_keypoints=many"])
    with pytest.raises(ConfigError, match="localization.num_db"):
        load_config("localization/sevenscenes", ["localization.num_db=ten"], kind="localization")


def test_unknown_variant_is_named_with_the_choices():
    with pytest.raises(ConfigError, match="unknown matcher 'superglue'.*gluestick"):
        load_config("sift_gluestick", ["matcher.name=superglue"])


def test_key_of_another_variant_is_refused():
    # weightfree's matcher is nn_endpoints, which has no GNN layers
    with pytest.raises(ConfigError, match="matcher.GNN_layers"):
        load_config("weightfree", ["matcher.GNN_layers=[self,cross]"])


def test_pipeline_config_is_checked_whole_before_any_work():
    with pytest.raises(ConfigError, match="localization.ransac.point_treshold"):
        load_config("localization/sevenscenes", ["localization.ransac.point_treshold=3"], kind="localization")
    with pytest.raises(ConfigError, match="variants.points_lines.use_line"):
        load_config("localization/sevenscenes", ["variants.points_lines.use_line=false"], kind="localization")
    with pytest.raises(ConfigError, match="method"):
        load_config("localization/sevenscenes", ["variants.points_lines.method=colmap"], kind="localization")
    with pytest.raises(ConfigError, match="dedup"):
        load_config("localization/sevenscenes", ["localization.dedup=all"], kind="localization")


def test_pipeline_config_takes_extractor_and_matcher_from_its_features_config():
    conf = load_config("localization/sevenscenes", ["features=weightfree"], kind="localization")
    assert conf.matcher.name == "nn_endpoints" and conf.retrieval.num_pairs == 10
    conf = load_config("localization/sevenscenes", ["matcher.filter_threshold=0.3"], kind="localization")
    assert conf.matcher.name == "gluestick" and conf.matcher.filter_threshold == 0.3


def test_mistake_in_a_yaml_file_names_the_file(tmp_path):
    bad = tmp_path / "mine.yaml"
    bad.write_text("extractor: {name: sift_wireframe, max_n_line: 10}\nmatcher: {name: nn_endpoints}\n")
    with pytest.raises(ConfigError, match=r"extractor.max_n_line.*mine.yaml"):
        load_config(bad)


def test_allow_pickle_is_refused_in_a_config(tmp_path):
    bad = tmp_path / "pickle.yaml"
    bad.write_text("extractor: {name: sift_wireframe}\nmatcher: {name: gluestick, allow_pickle: true}\n")
    with pytest.raises(ConfigError, match="allow_pickle.*--allow-pickle"):
        load_config(bad)
    with pytest.raises(ConfigError, match="allow_pickle"):
        load_config("sift_gluestick", ["matcher.allow_pickle=true"])


def test_values_and_defaults_survive():
    conf = load_config("sift_gluestick", ["matcher.filter_threshold=1"])
    assert conf.matcher.filter_threshold == 1.0 and isinstance(conf.matcher.filter_threshold, float)
    assert conf.extractor.max_n_lines == 300 and conf.rotations == 1
