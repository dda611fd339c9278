"""The weight-free default extractor: fitted vocabulary, determinism, rotation invariance."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from worker.features import ExtractorError, get_extractor

FAST = dict(size=128, patches=(16, 32), step=8, words=8, pca_dim=32)


def _tile(seed: int, size: int = 128) -> np.ndarray:
    rng = np.random.default_rng(seed)
    im = rng.integers(40, 90, (size, size, 3), dtype=np.uint8)
    for _ in range(25):
        x, y = (int(v) for v in rng.integers(0, size - 12, 2))
        w, h = (int(v) for v in rng.integers(6, 26, 2))
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(im, (x, y), (x + w, y + h), color, -1)
    return im


@pytest.fixture(scope="module")
def tiles() -> list[np.ndarray]:
    return [_tile(i) for i in range(8)]


@pytest.mark.parametrize("orientation", ["radial", "dominant"])
def test_fit_extract_is_deterministic_and_normalised(
    tiles: list[np.ndarray], orientation: str
) -> None:
    a = get_extractor("offline", orientation=orientation, **FAST)
    with pytest.raises(ExtractorError, match="fit"):
        a.extract(tiles[:1])
    a.fit(tiles)
    b = get_extractor("offline", orientation=orientation, **FAST)
    b.fit(tiles)
    va, vb = a.extract(tiles), b.extract(tiles)
    assert va.shape == (8, a.dim) and va.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(va, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(va, vb)
    assert a.id == b.id and a.id.startswith("offline:")
    np.testing.assert_allclose(a.extract(tiles[3:5], batch_size=1), va[3:5], atol=1e-6)
    # The state round-trips: a fresh extractor with the saved state encodes identically.
    c = get_extractor("offline", orientation=orientation, **FAST)
    c.load_state(a.state())
    assert c.id == a.id
    np.testing.assert_allclose(c.extract(tiles[:2]), va[:2], atol=1e-6)
    # Another vocabulary (other gallery) is another id.
    d = get_extractor("offline", orientation=orientation, **FAST)
    d.fit([_tile(100 + i) for i in range(8)])
    assert d.id != a.id


@pytest.mark.parametrize("orientation", ["radial", "dominant"])
def test_rotated_view_retrieves_its_tile(tiles: list[np.ndarray], orientation: str) -> None:
    ext = get_extractor("offline", orientation=orientation, **FAST)
    ext.fit(tiles)
    g = ext.extract(tiles)
    # 90-degree rotations and a brightness/gamma change: the descriptor is built to ignore both.
    q_imgs = [
        np.clip(255 * (np.rot90(t, k=1 + i % 3) / 255.0) ** 1.3 * 0.9, 0, 255).astype(np.uint8)
        for i, t in enumerate(tiles)
    ]
    q = ext.extract(q_imgs)
    assert (np.argmax(q @ g.T, axis=1) == np.arange(len(tiles))).mean() >= 0.875


def test_upright_descriptor_is_not_rotation_invariant(tiles: list[np.ndarray]) -> None:
    """The control: without orientation normalisation rotated views match worse."""
    scores = {}
    for orientation in ("upright", "radial"):
        ext = get_extractor("offline", orientation=orientation, **FAST)
        ext.fit(tiles)
        g, q = ext.extract(tiles), ext.extract([np.rot90(t) for t in tiles])
        scores[orientation] = float(np.mean(np.sum(g * q, axis=1)))
    assert scores["radial"] > scores["upright"] + 0.1


def test_bad_options_and_state(tiles: list[np.ndarray]) -> None:
    with pytest.raises(ExtractorError, match="unknown offline extractor options: colour"):
        get_extractor("offline", colour=True)
    with pytest.raises(ExtractorError, match="orientation"):
        get_extractor("offline", orientation="north")
    with pytest.raises(ExtractorError, match="uses no weights"):
        get_extractor("offline", weights="x.pth")
    ext = get_extractor("offline", **FAST)
    with pytest.raises(ExtractorError, match="does not match"):
        ext.load_state({"mean": np.zeros(128), "proj": np.eye(128), "centroids": np.zeros((3, 3))})
    with pytest.raises(ExtractorError, match="no id before fit"):
        _ = ext.id
