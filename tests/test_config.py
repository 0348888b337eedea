"""Configs refuse mistakes: unknown keys, wrong types, unknown variants, forbidden keys, by name."""

import pytest
from omegaconf import OmegaConf

from gluestick_loc.config import (CONFIG_DIR, ConfigError, find_config, kind_of, known_configs,
                                  load_config, to_dict)
from gluestick_loc.matcher_use import for_localization


def test_every_shipped_config_loads_and_is_struct():
    for name in known_configs():
        kind = kind_of(name)
        conf = load_config(name, kind=kind)
        assert kind is not None and OmegaConf.is_struct(conf), name


def test_every_shipped_config_has_a_schema_kind():
    kinds = {name: kind_of(name) for name in known_configs()}
    assert kinds["matching_eval"] == "matching_eval" and kinds["batch"] == "batch"
    assert kinds["train/sift_small"] == kind_of("configs/train/homography.yaml") == "train"
    assert kinds["localization/inloc"] == "localization" and kinds["sift_gluestick"] == "features"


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
    conf = load_config("localization/sevenscenes", ["localization_matcher.filter_threshold=0.3"], kind="localization")
    assert conf.matcher.name == "gluestick" and conf.matcher.filter_threshold == 0.3


def test_localization_matches_with_its_own_matcher_settings_and_never_verifies():
    two_view = load_config("sift_gluestick")
    loc = load_config("localization/sevenscenes", kind="localization")
    own = two_view.localization_matcher
    assert loc.matcher.verification.model is None and two_view.matcher.verification.model == "fundamental"
    assert loc.matcher.filter_threshold == own.filter_threshold
    assert {k: float(v) for k, v in loc.matcher.support.items()} == {**two_view.matcher.support, **own.support}
    assert loc.matcher.weights == two_view.matcher.weights  # the network is shared
    # the same matcher for a stage run outside the pipelines (gluestick_loc.stages.match --use localization)
    assert for_localization(load_config("sift_gluestick")).matcher == loc.matcher


def test_a_saved_localization_config_loads_again(tmp_path):
    for features in ("sift_gluestick", "weightfree"):
        conf = load_config("localization/sevenscenes", [f"features={features}", "localization.num_db=5"],
                           kind="localization")
        saved = tmp_path / f"{features}.yaml"
        saved.write_text(OmegaConf.to_yaml(conf))  # as run_scene writes config.yaml
        assert load_config(saved, kind="localization") == conf


@pytest.mark.parametrize("override, named", [
    ("matcher.verification.model=fundamental", "matcher.verification.model .*two-view setting"),
    ("matcher.line_filter_threshold=0.1", "localization_matcher.line_filter_threshold"),
    ("matcher.filter_threshold=0.2", "localization_matcher.filter_threshold"),
    ("matcher.support.min_support=3", "localization_matcher.support"),
    ("localization_matcher.verification.model=fundamental", "never verifies"),
    ("localization_matcher.no_such_key=1", "localization_matcher.no_such_key"),
    ("localization_matcher.support.min_support=-1", "localization_matcher.support.min_support must be >= 0"),
    ("localization_matcher.support.line_threshold=1.5", r"localization_matcher.support.line_threshold must be in \[0, 1\)"),
])
def test_localization_config_refuses_two_view_keys_naming_the_section(override, named):
    with pytest.raises(ConfigError, match=named):
        load_config("localization/sevenscenes", [override], kind="localization")


@pytest.mark.parametrize("override, named", [
    ("localization_matcher.filter_threshold=0.2", "localization_matcher .*is a localization setting"),
    ("matcher.support.min_support=-2", "matcher.support.min_support must be >= 0"),
    ("matcher.support.line_weight=-1", "matcher.support.line_weight must be >= 0"),
    ("matcher.support.line_threshold=1.0", r"matcher.support.line_threshold must be in \[0, 1\)"),
    ("matcher.min_point_matches=15", "replaced by matcher.support.min_support"),
])
def test_two_view_config_refuses_localization_keys_and_bad_support(override, named):
    with pytest.raises(ConfigError, match=named):
        load_config("sift_gluestick", [override])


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


# ---------------------------------------------------------------------------------- matching_eval


@pytest.mark.parametrize("override, named, valid", [
    ("depth.num_pair=3", "depth.num_pair", "num_pairs"),
    ("homography.treshold=2", "homography.treshold", "threshold"),
    ("rotations.num_pairs=2", "rotations", "rotation"),
    ("depth.seed=3", "depth.seed", "num_frames"),  # one global seed: a block's own would be dead
])
def test_matching_eval_refuses_unknown_keys(override, named, valid):
    with pytest.raises(ConfigError) as exc:
        load_config("matching_eval", [override], kind="matching_eval")
    msg = str(exc.value)
    assert f"'{named}'" in msg and override in msg and "valid keys" in msg and valid in msg


def test_matching_eval_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match="depth.num_pairs"):
        load_config("matching_eval", ["depth.num_pairs=many"], kind="matching_eval")
    with pytest.raises(ConfigError, match="homography.rotated"):
        load_config("matching_eval", ["homography.rotated=maybe"], kind="matching_eval")


def test_matching_eval_quick_block_is_checked_and_names_the_file(tmp_path):
    bad = tmp_path / "eval.yaml"
    bad.write_text("seed: 0\ndepth: {num_pairs: 4}\nquick:\n  depth: {num_pair: 2}\n")
    with pytest.raises(ConfigError, match=r"'quick.depth.num_pair' \(.*eval.yaml\).*num_pairs"):
        load_config(bad, kind="matching_eval")
    with pytest.raises(ConfigError, match="quick.rotation.width"):
        load_config("matching_eval", ["quick.rotation.width=wide"], kind="matching_eval")


# ---------------------------------------------------------------------------------- train


@pytest.mark.parametrize("override, named, valid", [
    ("train.step=3", "train.step", "steps"),
    ("data.homography.num_pair=3", "data.homography.num_pairs", "procedural_fraction"),
    ("val.pools.depth_val.pair_per_scene=3", "val.pools.depth_val.pair_per_scene", "pairs_per_scene"),
    ("data.depth.seed=2", "data.depth.seed", "scenes"),  # a depth pool's scenes carry the seeds
    ("val.pools.homography_val.weight=2", "val.pools.homography_val.weight", "score"),  # weights: training pools
    ("extractor.max_n_line=50", "extractor.max_n_line", "max_n_lines"),
    ("model.descriptor_dims=64", "model.descriptor_dims", "descriptor_dim"),
    ("model.weights=x.pt", "model.weights", "input_dim"),  # init_from loads weights
    ("max_node=100", "max_node", "max_nodes"),
])
def test_training_config_refuses_unknown_keys(override, named, valid):
    with pytest.raises(ConfigError) as exc:
        load_config("train/sift_small", [override], kind="train")
    msg = str(exc.value)
    assert named.rsplit(".", 1)[0] in msg and override in msg and "valid keys" in msg and valid in msg


def test_training_config_wrong_types_and_kinds_name_the_key():
    with pytest.raises(ConfigError, match="train.lr"):
        load_config("train/sift_small", ["train.lr=fast"], kind="train")
    with pytest.raises(ConfigError, match=r"data.homography.crop_size\[0\]"):
        load_config("train/sift_small", ["data.homography.crop_size=[wide,high]"], kind="train")
    with pytest.raises(ConfigError, match="data.homography.kind.*unknown pool kind 'homographies'.*negative"):
        load_config("train/sift_small", ["data.homography.kind=homographies"], kind="train")
    with pytest.raises(ConfigError, match="extractor.name.*sift_wireframe"):
        load_config("train/sift_small", ["extractor.name=superpoint_wireframe"], kind="train")


def test_training_config_names_missing_required_keys(tmp_path):
    conf = {"output_dir": str(tmp_path / "run"), "cache_dir": str(tmp_path / "cache"),
            "data": {"hom": {"kind": "homography", "procedural_fraction": 1.0}}}
    with pytest.raises(ConfigError, match="'data.hom.num_pairs' is required"):
        load_config(conf, kind="train")
    with pytest.raises(ConfigError, match="'output_dir' is required"):
        load_config({k: v for k, v in conf.items() if k != "output_dir"}, kind="train")
    with pytest.raises(ConfigError, match="no training pool"):
        load_config({**conf, "data": {}}, kind="train")
    with pytest.raises(ConfigError, match=r"val.pools.d.scenes\[0\].seed' is required"):
        load_config({**conf, "data": {"hom": {**conf["data"]["hom"], "num_pairs": 4}},
                     "val": {"pools": {"d": {"kind": "depth", "data_dir": "x", "scenes": [{"name": "room"}]}}}},
                    kind="train")


def test_training_config_keeps_only_the_pool_and_extractor_keys_it_sets():
    # those sections identify feature caches and checkpoints: no defaults are added to them
    conf = load_config("train/sift_small", ["train.steps=10"], kind="train")
    assert dict(conf.extractor) == {"max_num_keypoints": 512, "max_n_lines": 128}
    assert "occlusion" not in conf.data.homography and conf.data.homography.num_pairs == 500
    assert conf.train.steps == 10 and conf.train.lr_schedule == "cosine" and conf.max_nodes == 512
    assert conf.init_from_prefix is False  # a top-level default


def test_allow_pickle_is_refused_in_a_training_config():
    with pytest.raises(ConfigError, match="model.allow_pickle.*--allow-pickle"):
        load_config("train/sift_small", ["model.allow_pickle=true"], kind="train")


def test_values_of_a_few_choices_are_checked_with_the_schema():
    with pytest.raises(ConfigError, match=r"depth.scene \(override 'depth.scene=kitchen'\) must be 'room' or 'stairs'"):
        load_config("matching_eval", ["depth.scene=kitchen"], kind="matching_eval")
    with pytest.raises(ConfigError, match="quick.rotation.scene.*'room' or 'stairs'"):
        load_config("matching_eval", ["quick.rotation.scene=hall"], kind="matching_eval")
    with pytest.raises(ConfigError, match=r"mixed_precision \(override 'mixed_precision=bfloat16'\) must be None or 'bf16' or 'auto'"):
        load_config("train/sift_small", ["mixed_precision=bfloat16"], kind="train")
    with pytest.raises(ConfigError, match="train.lr_schedule.*'constant' or 'cosine', got 'step'"):
        load_config("train/sift_small", ["train.lr_schedule=step"], kind="train")


def test_batch_generate_section_is_checked(tmp_path):
    bad = tmp_path / "batch.yaml"
    bad.write_text("datasets:\n  - {path: x, generate: {seeds: 3}}\n")
    with pytest.raises(ConfigError, match=r"'datasets\[0\].generate.seeds' \(.*batch.yaml\).*'seed'"):
        load_config(bad, kind="batch")
    bad.write_text("datasets:\n  - {path: x, generate: {layout: 7scene}}\n")
    with pytest.raises(ConfigError, match=r"datasets\[0\].generate.layout .*'7scenes' or 'inloc'"):
        load_config(bad, kind="batch")
    bad.write_text("datasets:\n  - {path: x, generate: {scenes: [room, kitchen]}}\n")
    with pytest.raises(ConfigError, match="kitchen"):
        load_config(bad, kind="batch")
    bad.write_text("datasets:\n  - {type: inloc}\n")
    with pytest.raises(ConfigError, match=r"'datasets\[0\].path' is required"):
        load_config(bad, kind="batch")


def test_a_variant_can_set_its_own_ransac_options_and_their_values_are_checked():
    conf = load_config("localization/sevenscenes", ["variants.points_lines.ransac.stopping=joint",
                                                    "variants.points_lines.ransac.point_threshold=3.0"],
                       kind="localization")
    assert dict(conf.variants.points_lines.ransac) == {"stopping": "joint", "point_threshold": 3.0}
    with pytest.raises(ConfigError, match="variants.points_lines.ransac.point_treshold.*valid keys.*point_threshold"):
        load_config("localization/sevenscenes", ["variants.points_lines.ransac.point_treshold=3"], kind="localization")
    # values estimate_pose would refuse at the first query are refused with the config
    with pytest.raises(ConfigError, match="localization.ransac: unknown stopping rule 'jiont'"):
        load_config("localization/sevenscenes", ["localization.ransac.stopping=jiont"], kind="localization")
    with pytest.raises(ConfigError, match="localization.ransac: unknown solvers \\['p4p'\\]"):
        load_config("localization/inloc", ["localization.ransac.solvers=[p3p,p4p]"], kind="localization")
    with pytest.raises(ConfigError, match="variants.points_lines.ransac: success_prob must be in"):
        load_config("localization/sevenscenes", ["variants.points_lines.ransac.success_prob=1.5"], kind="localization")


def test_inloc_config_follows_hloc_on_real_query_sizes_and_keeps_the_synthetic_ones():
    """Real InLoc: 4032 px iPhone queries are detected at 1600 px (hloc) and judged with 48 px
    thresholds; the synthetic layout's 1008 px queries keep their size and get 12 px."""
    import numpy as np

    from gluestick_loc.localization.localize import LocalizeConfig
    from gluestick_loc.utils.io import resize_max

    conf = load_config("localization/inloc", kind="localization")
    real, scale = resize_max(np.zeros((3024, 4032), np.uint8), conf.extractor.resize_max)
    assert real.shape == (1200, 1600) and scale.tolist() == [2.52, 2.52]
    synthetic, scale = resize_max(np.zeros((756, 1008), np.uint8), conf.extractor.resize_max)
    assert synthetic.shape == (756, 1008) and scale.tolist() == [1.0, 1.0]
    lconf = LocalizeConfig.make(to_dict(conf.localization))
    assert lconf.ransac_conf({"width": 4032})["point_threshold"] == 48.0
    synthetic_px = lconf.ransac_conf({"width": 1008})
    assert synthetic_px["point_threshold"] == synthetic_px["line_threshold"] == 12.0


def test_mixed_precision_has_one_name_and_the_old_training_key_names_it():
    assert load_config("train/sift_small", ["mixed_precision=auto"], kind="train").mixed_precision == "auto"
    assert load_config("sift_gluestick", ["matcher.mixed_precision=auto"]).matcher.mixed_precision == "auto"
    with pytest.raises(ConfigError, match=r"'autocast' \(override 'autocast=bfloat16'\) was replaced by mixed_precision"):
        load_config("train/sift_small", ["autocast=bfloat16"], kind="train")


def test_merge_options_is_the_one_merger_of_module_defaults_and_option_dataclasses():
    import numpy as np

    from gluestick_loc.config import merge_options
    from gluestick_loc.lifting import LineLiftConfig

    defaults = {"threshold": 0.5, "steps": 3, "inner": {"size": 2, "names": ["a"]}}
    merged = merge_options(defaults, {"threshold": np.float32(0.25), "inner": {"size": 4}}, "toy options")
    assert merged == {"threshold": 0.25, "steps": 3, "inner": {"size": 4, "names": ["a"]}}
    assert defaults["inner"]["size"] == 2  # the defaults are not touched
    with pytest.raises(ConfigError, match=r"Unknown toy options \['stpes', 'x'\]; valid: \['inner', 'steps', 'threshold'\]"):
        merge_options(defaults, {"stpes": 4, "x": 1}, "toy options")
    with pytest.raises(ConfigError, match=r"Unknown toy options \['inner.colour'\]; valid keys of inner: \['names', 'size'\]"):
        merge_options(defaults, {"inner": {"colour": 1}}, "toy options")
    with pytest.raises(ConfigError, match="toy options 'steps'.*'many'"):
        merge_options(defaults, {"steps": "many"}, "toy options")
    lift = merge_options(LineLiftConfig, OmegaConf.create({"depth_edge_step": None}), "line lifting options")
    assert isinstance(lift, LineLiftConfig) and lift.depth_edge_step is None
    assert merge_options(LineLiftConfig, lift, "line lifting options") is lift
