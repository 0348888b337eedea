"""Real-image textures in the synthetic scenes: a 3-image texture folder on a tiny room."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.cli import BadInput
from gluestick_loc.datasets import render, synthetic
from gluestick_loc.datasets.difficulty import Difficulty
from gluestick_loc.datasets.textures import TextureSource

PRIMARIES = {"red.png": (0, 0, 255), "green.png": (0, 255, 0), "blue.jpg": (255, 0, 0)}  # BGR


@pytest.fixture
def texture_dir(tmp_path) -> Path:
    """Three images: a checkerboard of one pure primary colour and black (none occurs procedurally)."""
    folder = tmp_path / "textures"
    folder.mkdir()
    yy, xx = np.mgrid[:240, :320]
    board = ((yy // 20 + xx // 20) % 2).astype(bool)
    for name, bgr in PRIMARIES.items():
        img = np.zeros((240, 320, 3), np.uint8)
        img[board] = bgr
        cv2.imwrite(str(folder / name), img, [cv2.IMWRITE_JPEG_QUALITY, 100] if name.endswith(".jpg") else [])
    return folder


def primary_fractions(rgb: np.ndarray) -> dict[str, float]:
    """Fraction of pixels of (H, W, 3) float RGB that are one pure primary (the others near 0)."""
    rgb = np.asarray(rgb, np.float32)
    rgb = rgb / 255.0 if rgb.max() > 1.5 else rgb
    out = {}
    for name, c in zip(("red.png", "green.png", "blue.jpg"), range(3)):
        others = np.delete(rgb, c, axis=2)
        out[name] = float(np.mean((rgb[..., c] > 0.15) & (others.max(axis=2) < 0.06 * rgb[..., c] + 0.02)))
    return out


def test_textured_room_shows_the_texture_pixels_with_the_same_depth(texture_dir):
    plain = synthetic.build_scene("room", 3)
    textured = synthetic.build_scene("room", 3, textures=texture_dir)
    assert sorted(set(textured.textures["used"])) == sorted(PRIMARIES)
    np.testing.assert_array_equal(plain.scene.p0, textured.scene.p0)
    seen = dict.fromkeys(PRIMARIES, 0.0)
    for T in plain.paths("db", 0, 4):
        a = render.render_view(plain.scene, T, 160, 120, 131.25, 131.25, 80, 60)
        b = render.render_view(textured.scene, T, 160, 120, 131.25, 131.25, 80, 60)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert max(primary_fractions(a.rgb).values()) < 0.01  # the procedural room has no pure primaries
        for k, v in primary_fractions(b.rgb).items():
            seen[k] = max(seen[k], v)
    assert min(seen.values()) > 0.05, seen  # each of the three textures covers a good part of some view


def test_generator_cli_writes_textured_frames_and_records_them(texture_dir, tmp_path):
    common = ["--layout", "7scenes", "--scene", "room", "--seed", "3", "--num-db", "2", "--num-query", "1",
              "--scale", "0.25", "--no-hloc"]
    synthetic.main(common + ["--out", str(tmp_path / "plain")])
    synthetic.main(common + ["--out", str(tmp_path / "real"), "--textures", str(texture_dir)])
    meta = json.loads((tmp_path / "real/room/synthetic.json").read_text())
    assert meta["textures"]["folder"] == "textures" and meta["textures"]["images"] == 3
    assert "textures" not in json.loads((tmp_path / "plain/room/synthetic.json").read_text())
    frames = sorted((tmp_path / "plain/room").rglob("*.depth.png"))
    assert len(frames) == 3
    for f in frames:
        g = tmp_path / "real" / f.relative_to(tmp_path / "plain")
        assert f.read_bytes() == g.read_bytes()  # the same depth, noise included
        color = cv2.imread(str(g).replace(".depth.", ".color."))[..., ::-1]
        assert not np.array_equal(color, cv2.imread(str(f).replace(".depth.", ".color."))[..., ::-1])


def test_repeated_textures_stay_repeated_with_real_images(texture_dir):
    spec = synthetic.build_scene("room", 3, Difficulty(repeated_textures=True), textures=texture_dir)
    posters = spec.textures["used"][5:15]  # floor, brick, plaster x2, ceiling, then the ten posters
    assert len(set(posters)) == 1


def test_texture_folder_problems_are_one_line_naming_the_file(tmp_path, texture_dir):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BadInput, match="holds no JPEG/PNG image"):
        TextureSource(empty)
    (texture_dir / "broken.png").write_bytes(b"not a png")
    src = TextureSource(texture_dir)
    with pytest.raises(BadInput, match="broken.png is missing or cannot be decoded"):
        src.image("broken.png")


def test_a_corpus_manifest_lists_the_textures(texture_dir):
    (texture_dir / "manifest.json").write_text(json.dumps({"images": [{"file": "green.png"}]}))
    spec = synthetic.build_scene("room", 3, textures=texture_dir)
    assert set(spec.textures["used"]) == {"green.png"}


def test_the_textures_key_of_a_batch_entry_and_of_a_training_depth_pool(texture_dir, tmp_path):
    from gluestick_loc.training.data import prepare_depth_scenes

    gen = {"scene": "room", "seed": 3, "num_db": 2, "num_query": 1, "scale": 0.25, "textures": str(texture_dir)}
    root = synthetic.ensure_dataset(tmp_path / "batch", "sevenscenes", gen)
    assert synthetic.read_metadata(root / "room")["textures"]["folder"] == "textures"
    conf = {"data_dir": str(tmp_path / "train"), "scenes": [{"name": "room", "seed": 3}], "num_frames": 6,
            "scale": 0.25, "pairs_per_scene": 2, "textures": str(texture_dir)}
    pairs = prepare_depth_scenes(conf)
    assert pairs and pairs[0][0] == tmp_path / "train" / "room_seed3_tex-textures" / "room"
    assert synthetic.read_metadata(pairs[0][0])["textures"]["images"] == 3
