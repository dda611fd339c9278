from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def textured_tile(seed: int, size: int = 96) -> np.ndarray:
    """A random 'aerial' tile: background noise plus coloured rectangles and lines."""
    rng = np.random.default_rng(seed)
    im = rng.integers(40, 90, (size, size, 3), dtype=np.uint8)
    for _ in range(14):
        x, y = rng.integers(0, size - 10, 2)
        w, h = rng.integers(6, 30, 2)
        cv2.rectangle(
            im,
            (int(x), int(y)),
            (int(x + w), int(y + h)),
            tuple(int(c) for c in rng.integers(0, 256, 3)),
            -1,
        )
    for _ in range(4):
        p, q = rng.integers(0, size, 2), rng.integers(0, size, 2)
        cv2.line(im, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), (200, 200, 190), 2)
    return im


def write_rgb(path: Path, im: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), im[..., ::-1])


def make_university(root: Path, n: int, csv_rows: list[str] | None = None) -> Path:
    """<root>/test/gallery_satellite/<id>/<id>.jpg (+ gallery_satellite.csv if rows given)."""
    test = root / "test"
    for i in range(n):
        tid = f"{i + 1:04d}"
        write_rgb(test / "gallery_satellite" / tid / f"{tid}.jpg", textured_tile(i))
    if csv_rows is not None:
        (test / "gallery_satellite.csv").write_text("\n".join(csv_rows) + "\n")
    return test
