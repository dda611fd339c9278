"""The one interface every global feature extractor implements.

Renders, drone photos and satellite tiles all go through the same ``extract``, so their vectors
live in one embedding space and can be compared by inner product (cosine; vectors are unit norm).
"""

from __future__ import annotations

import hashlib
import json
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np

from worker.errors import StageError


class ExtractorError(StageError):
    """A configuration problem the operator must fix (missing weights, bad options)."""


def check_images(images: Sequence[np.ndarray]) -> None:
    for i, im in enumerate(images):
        if not isinstance(im, np.ndarray) or im.ndim != 3 or im.shape[2] != 3:
            shape = getattr(im, "shape", type(im).__name__)
            raise ValueError(f"image {i}: expected an HxWx3 RGB array, got {shape}")
        if im.dtype != np.uint8:
            raise ValueError(f"image {i}: expected dtype uint8, got {im.dtype}")


def l2_normalise(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), eps)


def short_hash(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(
            p.tobytes() if isinstance(p, np.ndarray) else json.dumps(p, sort_keys=True).encode()
        )
    return h.hexdigest()[:16]


class FeatureExtractor(ABC):
    """``extract(images) -> float32 [B, D]``, L2-normalised, deterministic for fixed state.

    Extractors that learn an unsupervised vocabulary from the gallery (``requires_fit``) are
    fitted once on gallery tiles; their ``state()`` is saved next to the index and restored with
    ``load_state`` so queries are encoded with the same vocabulary. ``id`` changes whenever
    weights, options or fitted state change: a gallery refuses vectors with another id.
    """

    name: str
    requires_fit: bool = False

    def __init__(self, device: str = "cpu") -> None:
        if device not in ("cpu", "cuda"):
            raise ExtractorError(f"device must be 'cpu' or 'cuda', got {device!r}")
        self.device = device

    @property
    @abstractmethod
    def dim(self) -> int: ...

    @property
    @abstractmethod
    def id(self) -> str: ...

    @property
    def is_fitted(self) -> bool:
        return True

    def fit(self, images: Sequence[np.ndarray]) -> None:  # noqa: B027 - optional hook
        """Learn unsupervised state from gallery images (no-op for pretrained networks)."""

    def state(self) -> dict[str, np.ndarray]:
        return {}

    def load_state(self, state: dict[str, np.ndarray]) -> None:  # noqa: B027 - optional hook
        pass

    def extract(self, images: Sequence[np.ndarray], batch_size: int = 16) -> np.ndarray:
        images = list(images)
        check_images(images)
        if not self.is_fitted:
            raise ExtractorError(f"extractor {self.name!r} must be fit() on gallery images first")
        if not images:
            return np.zeros((0, self.dim), np.float32)
        out = [self._extract(images[i : i + batch_size]) for i in range(0, len(images), batch_size)]
        return l2_normalise(np.concatenate(out, axis=0))

    @abstractmethod
    def _extract(self, images: list[np.ndarray]) -> np.ndarray:
        """Unnormalised descriptors ``[len(images), dim]`` for one batch."""
