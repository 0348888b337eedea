"""Hard synthetic scenes: the difficulty options, the presets and their checks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from gluestick_loc.datasets import difficulty, synthetic
from gluestick_loc.datasets.difficulty import Difficulty


def _frames(root, seq):
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            for p in sorted((root / f"seq-{seq:02d}").glob("*.color.png"))]


def _sharpness(img):
    """Edge energy at half resolution (where the sensor noise has averaged out) over the image's
    contrast, so that the per-frame gain does not count."""
    small = cv2.pyrDown(img)
    return float(cv2.Laplacian(small, cv2.CV_32F).var() / small.var())


def test_default_difficulty_is_neutral_and_recorded(tmp_path):
    a = synthetic.generate("7scenes", "stairs", tmp_path / "a", seed=1, num_db=2, num_query=2, scale=0.2)
    b = synthetic.generate("7scenes", "stairs", tmp_path / "b", seed=1, num_db=2, num_query=2, scale=0.2,
                           preset="default", difficulty={"query_offset": 0.0})
    for x, y in zip(sorted(a.rglob("*.png")), sorted(b.rglob("*.png"))):
        assert x.read_bytes() == y.read_bytes()
    assert json.loads((a / "synthetic.json").read_text())["difficulty"] == Difficulty().to_dict()


def test_hard_preset_blurs_the_database_darkens_the_queries_and_moves_them(tmp_path):
    kw = dict(seed=2, num_db=4, num_query=4, scale=0.5)
    easy = synthetic.generate("7scenes", "stairs", tmp_path / "easy", **kw)
    hard = synthetic.generate("7scenes", "stairs", tmp_path / "hard", preset="hard", **kw)
    meta = json.loads((hard / "synthetic.json").read_text())
    assert meta["difficulty"] == difficulty.PRESETS["hard"][0].to_dict()
    # seq-01/02 are the database, seq-03/04 the queries
    blurred = synthetic.generate("7scenes", "stairs", tmp_path / "blur", difficulty={"db_motion_blur": 7.0}, **kw)
    assert np.mean([_sharpness(f) for f in _frames(blurred, 1)]) < 0.8 * np.mean([_sharpness(f) for f in _frames(easy, 1)])
    assert [f.tobytes() for f in _frames(blurred, 3)] == [f.tobytes() for f in _frames(easy, 3)]
    assert np.mean([f.mean() for f in _frames(hard, 3)]) < 0.7 * np.mean([f.mean() for f in _frames(easy, 3)])
    # the queries walk beside the database trajectory: same orientation, moved centres
    for i in range(2):
        T_easy = np.loadtxt(easy / "seq-03" / f"frame-{i:06d}.pose.txt")
        T_hard = np.loadtxt(hard / "seq-03" / f"frame-{i:06d}.pose.txt")
        np.testing.assert_allclose(T_hard[:3, :3], T_easy[:3, :3], atol=1e-6)
        right, up = T_easy[:3, 0], np.array([0.0, 0.0, 1.0])  # camera x axis, world z
        np.testing.assert_allclose(T_hard[:3, 3] - T_easy[:3, 3], 0.2 * right + 0.1 * up, atol=1e-6)
    # database poses are untouched
    np.testing.assert_array_equal(np.loadtxt(hard / "seq-01" / "frame-000000.pose.txt"),
                                  np.loadtxt(easy / "seq-01" / "frame-000000.pose.txt"))


def test_hard_preset_has_fewer_database_frames_unless_given(tmp_path):
    root = synthetic.generate("inloc", "stairs", tmp_path / "i", seed=0, num_query=1, scale=0.15, preset="hard")
    assert json.loads((root / "synthetic.json").read_text())["num_db"] == difficulty.PRESETS["hard"][1]["inloc"] == 36
    assert len(list((root / "database" / "cutouts").rglob("*.jpg"))) == 36
    small = synthetic.generate("7scenes", "room", tmp_path / "s", seed=0, num_query=1, scale=0.15, preset="hard")
    assert json.loads((small / "synthetic.json").read_text())["num_db"] == difficulty.PRESETS["hard"][1]["7scenes"] == 24


def test_lower_texture_contrast_and_repeated_textures():
    easy = synthetic.build_scene("room", 0)
    hard = synthetic.build_scene("room", 0, Difficulty(texture_contrast=0.5, repeated_textures=True))
    assert len(easy.scene.materials) == len(hard.scene.materials)
    std = [np.std(m.pyramid[0]) for m in easy.scene.materials]
    std_hard = [np.std(m.pyramid[0]) for m in hard.scene.materials]
    assert np.median(np.array(std_hard) / np.maximum(std, 1e-9)) < 0.6
    posters_easy = {m.pyramid[0].tobytes() for m in easy.scene.materials if not m.tile}
    posters_hard = {m.pyramid[0].tobytes() for m in hard.scene.materials if not m.tile}
    assert len(posters_hard) < len(posters_easy)


def test_motion_blur_keeps_brightness_and_draws_nothing_when_off():
    rng = np.random.default_rng(0)
    img = np.zeros((41, 41, 3), np.float32)
    img[20, 20] = 1.0
    out = difficulty.motion_blur(img, 9.0, rng)
    assert out.sum() == pytest.approx(img.sum(), rel=1e-4) and (out[..., 0] > 0).sum() >= 7
    state = np.random.default_rng(1)
    before = state.bit_generator.state
    assert difficulty.motion_blur(img, 0.0, state) is img and state.bit_generator.state == before


@pytest.mark.parametrize("kw, named", [
    ({"query_exposure": 0.0}, "query_exposure"),
    ({"db_noise": -1.0}, "db_noise"),
    ({"texture_contrast": 1.5}, "texture_contrast"),
    ({"db_motion_blur": float("nan")}, "db_motion_blur"),
])
def test_bad_difficulty_values_name_the_key(kw, named):
    with pytest.raises(ValueError, match=named):
        Difficulty(**kw)


def test_unknown_preset_or_key_is_refused_with_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="hard"):
        synthetic.generate("7scenes", "room", tmp_path, preset="nightmare")
    with pytest.raises(ValueError, match="query_exposure"):
        difficulty.resolve("hard", {"query_exposur": 0.3})
    with pytest.raises(ValueError, match="not KEY=VALUE"):
        difficulty.parse_overrides(["query_exposure"])
    assert difficulty.parse_overrides(["repeated_textures=true", "query_offset=-0.3"]) == {
        "repeated_textures": True, "query_offset": -0.3}


def test_cli_generates_a_hard_scene(tmp_path, capsys):
    synthetic.main(["--layout", "7scenes", "--scene", "room", "--out", str(tmp_path), "--preset", "hard",
                    "--num-db", "2", "--num-query", "1", "--scale", "0.15", "--difficulty", "query_exposure=0.3"])
    meta = json.loads((tmp_path / "room" / "synthetic.json").read_text())
    assert meta["difficulty"]["query_exposure"] == 0.3 and meta["difficulty"]["repeated_textures"] is True
