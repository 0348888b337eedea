"""Weight-free retrieval: the global descriptor and the pairs file it writes."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.stages import pairs as retrieval
from gluestick_loc.datasets.pairs import parse_pairs
from gluestick_loc.utils.io import read_image

PHOTOS = sorted((Path(__file__).parent / "data" / "sacre_coeur").glob("*.jpg"))


def test_descriptor_is_unit_norm_and_ignores_gain_and_offset():
    img = read_image(PHOTOS[0])
    d = retrieval.global_descriptor(img)
    assert d.dtype == np.float32 and d.ndim == 1
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-5)
    brighter = np.clip(img.astype(np.float32) * 0.8 + 30, 0, 255).astype(np.uint8)
    other = retrieval.global_descriptor(read_image(PHOTOS[1]))
    assert float(d @ retrieval.global_descriptor(brighter)) > 0.97
    assert float(d @ other) < float(d @ retrieval.global_descriptor(brighter))


def test_perturbed_views_retrieve_their_originals(tmp_path):
    """Queries: the photos slightly shifted, rescaled and noised; each finds its own photo first."""
    rng = np.random.default_rng(0)
    db, queries = [], []
    for i, p in enumerate(PHOTOS[:6]):
        img = read_image(p)
        h, w = img.shape
        cv2.imwrite(str(tmp_path / f"db{i}.png"), img)
        M = np.float32([[1.03, 0, -0.02 * w], [0, 1.03, 0.01 * h]])
        q = cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REFLECT)
        q = np.clip(q * 1.1 + rng.normal(0, 4, q.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / f"q{i}.png"), cv2.resize(q, (w // 2, h // 2)))
        db.append(f"db{i}.png")
        queries.append(f"q{i}.png")
    out = retrieval.main(tmp_path, queries, db, tmp_path / "pairs.txt", k=3,
                         cache_path=tmp_path / "global.h5")
    pairs = parse_pairs(out)
    assert len(pairs) == 6 * 3
    top1 = {q: r for q, r in pairs[::3]}
    assert top1 == {f"q{i}.png": f"db{i}.png" for i in range(6)}
    assert all(len({r for q2, r in pairs if q2 == q}) == 3 for q in queries)
    # Reruns keep the file (resumable) and the cached descriptors equal fresh ones.
    stamp = out.stat().st_mtime_ns
    retrieval.main(tmp_path, queries, db, tmp_path / "pairs.txt", k=3)
    assert out.stat().st_mtime_ns == stamp
    cached = retrieval.compute_descriptors(tmp_path, db, cache_path=tmp_path / "global.h5")
    np.testing.assert_allclose(cached, retrieval.compute_descriptors(tmp_path, db), atol=1e-6)


def test_top_k_orders_by_similarity_and_caps_k():
    q = np.eye(3, dtype=np.float32)[:2]
    d = np.array([[0.1, 0.9, 0], [1, 0, 0], [0.7, 0.7, 0]], np.float32)
    np.testing.assert_array_equal(retrieval.top_k(q, d, 2), [[1, 2], [0, 2]])
    assert retrieval.top_k(q, d, 10).shape == (2, 3)


def test_bad_input_is_reported(tmp_path):
    with pytest.raises(ValueError, match="Unknown retrieval options"):
        retrieval.RetrievalConfig.make({"bins": 3})
    with pytest.raises(FileNotFoundError, match="missing.png"):
        retrieval.compute_descriptors(tmp_path, ["missing.png"])
    with pytest.raises(ValueError, match="at least one database image"):
        retrieval.main(tmp_path, ["q.png"], [], tmp_path / "p.txt")


def test_a_changed_image_is_described_again_and_the_pairs_retrieved_again(tmp_path, caplog):
    """Issue 28 item 1: the pairs and cached descriptors of replaced images were kept."""
    import logging
    import os

    for i, p in enumerate(PHOTOS[:4]):
        cv2.imwrite(str(tmp_path / f"db{i}.png"), read_image(p))
    cv2.imwrite(str(tmp_path / "q.png"), read_image(PHOTOS[0]))
    db = [f"db{i}.png" for i in range(4)]
    out, cache = tmp_path / "pairs.txt", tmp_path / "global.h5"
    retrieval.main(tmp_path, ["q.png"], db, out, k=1, cache_path=cache)
    assert parse_pairs(out) == [("q.png", "db0.png")]
    cv2.imwrite(str(tmp_path / "q.png"), read_image(PHOTOS[2]))  # the query is now another photo
    st = os.stat(tmp_path / "q.png")
    os.utime(tmp_path / "q.png", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with caplog.at_level(logging.INFO):
        retrieval.main(tmp_path, ["q.png"], db, out, k=1, cache_path=cache)
    assert "1 images of" in caplog.text and "q.png" in caplog.text and "skipping" not in caplog.text
    assert parse_pairs(out) == [("q.png", "db2.png")]
    cached = retrieval.compute_descriptors(tmp_path, ["q.png"], cache_path=cache)
    np.testing.assert_allclose(cached, retrieval.compute_descriptors(tmp_path, ["q.png"]), atol=1e-6)
