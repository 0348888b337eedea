"""The corpus command on a tiny real ``.deb`` built here with ``dpkg-deb --build`` (offline)."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.training import corpus
from gluestick_loc.training.corpus_reserved import write_reserved

REPO = Path(__file__).resolve().parent.parent
PKG = "corpus-test-images"

pytestmark = pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")


def smooth_image(seed: int, w: int = 400, h: int = 300) -> np.ndarray:
    """A textured (h, w, 3) uint8 image: smooth random colour fields plus a few edges."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.uniform(0, 255, (9, 12, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(6):
        x, y = rng.integers(0, w - 60), rng.integers(0, h - 60)
        cv2.rectangle(img, (int(x), int(y)), (int(x) + 50, int(y) + 40), rng.uniform(0, 255, 3).tolist(), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def jpg(img: np.ndarray, quality: int = 95) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


COPYRIGHT = """Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: corpus-test-images

Files: *
Copyright: 2026 nobody
License: CC0-1.0

Files: src/textures/*
Copyright: 2026 somebody
License: CC-BY-SA-3.0

Files: data/wallpaper/contents/images/1280x960.jpg
Copyright: 2026 someone else
License: Expat
"""


@pytest.fixture(scope="module")
def debs(tmp_path_factory) -> dict:
    """A cache folder holding the test package, the reserved list, and what each file is."""
    root = tmp_path_factory.mktemp("deb")
    tree = root / "tree"
    share = tree / "usr/share/corpus-test"
    (tree / "DEBIAN").mkdir(parents=True)
    (tree / "DEBIAN/control").write_text(f"Package: {PKG}\nVersion: 1.0-1\nArchitecture: all\n"
                                         "Maintainer: Nobody <nobody@example.org>\nDescription: test images\n")
    doc = tree / f"usr/share/doc/{PKG}"
    doc.mkdir(parents=True)
    (doc / "copyright").write_text(COPYRIGHT)
    files = {
        "a.jpg": jpg(smooth_image(1)),
        "b.png": cv2.imencode(".png", smooth_image(2))[1].tobytes(),
        "c.jpg": jpg(smooth_image(3)),
        "copy_of_a.jpg": jpg(smooth_image(1)),  # the same bytes as a.jpg
        "near_c.jpg": jpg(cv2.resize(smooth_image(3), (360, 270), interpolation=cv2.INTER_AREA), 70),
        "broken.jpg": jpg(smooth_image(4))[:3000],  # cut short
        "not_an_image.png": b"\x89PNG\r\n\x1a\n" + b"garbage" * 50 + b"IEND",
        "tiny.jpg": jpg(cv2.resize(smooth_image(5), (80, 60), interpolation=cv2.INTER_AREA)),
        "flat.png": cv2.imencode(".png", np.full((300, 300, 3), 128, np.uint8))[1].tobytes(),
        "held_out.jpg": jpg(smooth_image(6)),  # reserved by sha256
        "held_out_resized.jpg": jpg(cv2.resize(smooth_image(7, 480, 360), (400, 300), interpolation=cv2.INTER_AREA),
                                    80),  # a smaller, re-encoded copy of a reserved photo
        "wallpaper/contents/images/640x480.jpg": jpg(cv2.resize(smooth_image(8, 1280, 960), (640, 480))),
        "wallpaper/contents/images/1280x960.jpg": jpg(smooth_image(8, 1280, 960)),
        "png_named.jpg": cv2.imencode(".png", smooth_image(11))[1].tobytes(),  # read by its bytes, not its name
        "c_nm.png": cv2.imencode(".png", smooth_image(10))[1].tobytes(),  # a normal map, excluded by pattern
    }
    for name, data in files.items():
        (share / name).parent.mkdir(parents=True, exist_ok=True)
        (share / name).write_bytes(data)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("textures/wall.jpg", jpg(smooth_image(9)))
        zf.writestr("textures/readme.txt", "not an image")
    (share / "textures.pk3").write_bytes(buf.getvalue())
    cache = root / "cache"
    cache.mkdir()
    subprocess.run(["dpkg-deb", "--root-owner-group", "--build", str(tree), str(cache / f"{PKG}_1.0-1_all.deb")],
                   check=True, capture_output=True)
    held = root / "held_out_photos"
    held.mkdir()
    (held / "photo6.jpg").write_bytes(files["held_out.jpg"])
    (held / "photo7.jpg").write_bytes(jpg(smooth_image(7, 480, 360)))  # the package ships a smaller re-encoded copy
    reserved = root / "reserved.json"
    write_reserved(reserved, [held], [], [], cache)
    return {"cache": cache, "reserved": reserved}


def build(debs: dict, out: Path) -> dict:
    settings = corpus.CorpusSettings(max_side=320, exclude={PKG: ["*_nm.*"]})
    return corpus.build([PKG], out, debs["cache"], settings, debs["reserved"])


def test_manifest_lists_kept_images_with_hash_package_and_licence(debs, tmp_path):
    m = build(debs, tmp_path / "c")
    base = "usr/share/corpus-test/"
    kept = {e["path"] for e in m["images"]}
    assert kept == {base + p for p in ("a.jpg", "b.png", "c.jpg", "png_named.jpg",
                                                                   "wallpaper/contents/images/1280x960.jpg")} | {
        base + "textures.pk3!textures/wall.jpg"}
    for e in m["images"]:
        f = tmp_path / "c" / e["file"]
        assert hashlib.sha256(f.read_bytes()).hexdigest() == e["sha256"]
        assert e["package"] == PKG and e["version"] == "1.0-1"
        assert max(cv2.imread(str(f)).shape[:2]) <= 320 and max(e["width"], e["height"]) == 320
    lic = {e["path"].rsplit("/", 1)[-1]: e["licence"] for e in m["images"]}
    assert (lic["a.jpg"], lic["wall.jpg"], lic["1280x960.jpg"]) == ("CC0-1.0", "CC-BY-SA-3.0", "Expat")
    assert m["packages"][PKG]["licence"] == "CC0-1.0"
    assert (tmp_path / "c" / m["packages"][PKG]["copyright"]).read_text() == COPYRIGHT


def test_refusals_are_listed_with_their_reason(debs, tmp_path):
    m = build(debs, tmp_path / "c")
    why = {e["path"].rsplit("/", 1)[-1]: (e["status"], e["reason"]) for e in m["skipped"]}
    assert why["copy_of_a.jpg"][0] == "duplicate" and why["copy_of_a.jpg"][1].endswith("a.jpg")
    assert why["near_c.jpg"][0] == "near-duplicate" and why["near_c.jpg"][1].endswith("c.jpg")
    assert why["broken.jpg"] == ("corrupt", "truncated JPEG (no end-of-image marker)")
    assert why["not_an_image.png"] == ("corrupt", "not decodable by OpenCV")
    assert why["tiny.jpg"][0] == "small" and why["flat.png"][0] == "flat"
    assert why["held_out.jpg"][0] == "reserved" and "photo6.jpg" in why["held_out.jpg"][1]
    assert why["held_out_resized.jpg"][0] == "reserved" and "near copy" in why["held_out_resized.jpg"][1]
    assert "640x480.jpg" not in why  # the smaller size of a multi-resolution folder is not even read
    assert "c_nm.png" not in why and "c_nm.png" not in {e["path"].rsplit("/", 1)[-1] for e in m["images"]}
    c = m["counts"][PKG]
    assert (c["kept"], c["duplicate"], c["near-duplicate"], c["corrupt"], c["reserved"], c["small"], c["flat"]) == \
        (6, 1, 1, 2, 2, 1, 1)
    assert m["counts"]["total"]["images"] == 14


def test_rerun_is_idempotent_and_repairs_an_interrupted_build(debs, tmp_path):
    out = tmp_path / "c"
    build(debs, out)
    first = (out / "manifest.json").read_bytes()
    files = sorted((out / "images").rglob("*.jpg"))
    mtimes = [f.stat().st_mtime_ns for f in files]
    build(debs, out)
    assert (out / "manifest.json").read_bytes() == first
    assert [f.stat().st_mtime_ns for f in files] == mtimes  # the package's scan was reused
    # a run stopped half-way: no manifest, an image lost, a stray temporary file
    (out / "manifest.json").unlink()
    files[0].unlink()
    (out / "images" / PKG / "x.jpg.tmp").write_bytes(b"half")
    build(debs, out)
    assert (out / "manifest.json").read_bytes() == first
    assert corpus.verify(out) == []


def test_verify_names_a_changed_and_a_missing_file(debs, tmp_path, capsys):
    out = tmp_path / "c"
    m = build(debs, out)
    assert corpus.verify(out) == []
    changed, missing = out / m["images"][0]["file"], out / m["images"][1]["file"]
    changed.write_bytes(changed.read_bytes() + b"\0")
    missing.unlink()
    problems = corpus.verify(out)
    assert problems == [f"{changed}: sha256 does not match the manifest's", f"{missing}: missing (listed in "
                        f"{out / 'manifest.json'})"]
    with pytest.raises(SystemExit) as exc:
        corpus.main(["verify", str(out)])
    assert exc.value.code == 2 and capsys.readouterr().out.strip().splitlines() == problems


def test_a_package_that_cannot_be_had_stops_with_one_line(debs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        corpus.main(["build", "--packages", PKG, "gluestick-loc-no-such-package", "--out", str(tmp_path / "c"),
                     "--cache", str(debs["cache"]), "--reserved", str(debs["reserved"])])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "'gluestick-loc-no-such-package' cannot be had" in err[0]
    assert not (tmp_path / "c").exists()  # stopped before any work


def test_the_shipped_config_names_photo_and_texture_packages():
    packages, settings, cache = corpus.load_settings(corpus.DEFAULT_CONFIG)
    assert {"mate-backgrounds", "ufoai-textures", "stellarium-data"} <= set(packages)
    assert settings.include["mate-backgrounds"] == ["usr/share/backgrounds/mate/nature/*"]
    assert "*_nm.*" in settings.exclude["ufoai-textures"] and cache == "outputs/debcache"


def test_the_committed_reserved_list_holds_the_evaluation_images():
    data = json.loads(corpus.DEFAULT_RESERVED.read_text())
    shas = {e["sha256"] for e in data["images"]}
    photos = sorted((REPO / "tests/data").rglob("*.jpg")) + sorted((REPO / "gluestick_loc/assets").rglob("*.jpg"))
    assert len(photos) >= 19
    assert all(hashlib.sha256(p.read_bytes()).hexdigest() in shas for p in photos)
    sources = [e["source"].split()[0] for e in data["images"]]
    assert {s: sources.count(s) > 0 for s in ("opencv-doc", "scikit-image", "scikit-learn")} == \
        {"opencv-doc": True, "scikit-image": True, "scikit-learn": True}
    assert any(e["path"].startswith("usr/share/doc/opencv-doc/examples/data/") for e in data["images"])


def test_a_corrupt_deb_in_the_cache_is_named(debs, tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "broken-images_1.0_all.deb").write_bytes(b"!<arch>\nnot really")
    with pytest.raises(SystemExit) as exc:
        corpus.main(["build", "--packages", "broken-images", "--out", str(tmp_path / "c"), "--cache", str(cache),
                     "--reserved", str(debs["reserved"])])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "broken-images_1.0_all.deb is not a readable .deb" in err[0]
