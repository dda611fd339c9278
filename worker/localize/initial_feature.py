"""Initial global representation of the scene (paper Eq. 8).

e0 = <f0, fr> fr + (1 - <f0, fr>) f0: the render's feature is trusted in proportion to how much it
agrees with a real drone image, so a badly distorted render cannot take over the query.
"""

from __future__ import annotations

import numpy as np


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float32).reshape(-1)
    n = float(np.linalg.norm(v))
    if n == 0.0 or not np.isfinite(n):
        raise ValueError("feature vector has zero or non-finite norm")
    return v / n


def initial_scene_feature(f0: np.ndarray, fr: np.ndarray) -> np.ndarray:
    """Eq. 8, L2-normalised so that cosine retrieval stays an inner product.

    Args:
        f0: [D] feature of one drone image.
        fr: [D] feature of the T=0 orthographic render.
    Returns:
        [D] float32 unit vector e0.
    """
    f0, fr = _unit(f0), _unit(fr)
    if f0.shape != fr.shape:
        raise ValueError(f"feature sizes differ: {f0.shape} vs {fr.shape}")
    w = float(np.dot(f0, fr))  # cosine similarity of unit vectors
    return _unit(w * fr + (1.0 - w) * f0)
