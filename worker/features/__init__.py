"""Global feature extractors behind one interface (:class:`FeatureExtractor`).

``get_extractor(name, weights=None, device="cpu", **options)`` builds one by name. Importing this
package loads neither torch nor OpenCV; each extractor's module is imported on first use.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from worker.features.base import ExtractorError, FeatureExtractor, l2_normalise

_DINO = re.compile(r"^dinov2(?:_(vit[sblg]14)(_reg)?)?$")


def available_extractors() -> list[str]:
    archs = ("vits14", "vitb14", "vitl14", "vitg14")
    return ["offline", "dinov2"] + [f"dinov2_{a}{r}" for a in archs for r in ("", "_reg")]


def get_extractor(
    name: str,
    weights: Path | str | None = None,
    device: str = "cpu",
    weights_dir: Path | str | None = None,
    **options: Any,
) -> FeatureExtractor:
    """The extractor ``name`` (see :func:`available_extractors`) on ``device`` ("cpu"/"cuda"/
    "auto").

    ``weights`` is a local file or directory (DINOv2 only); when None, DINOv2 looks in
    ``weights_dir`` (where ``geoloc weights fetch`` stores checkpoints), then in the torch-hub and
    Hugging Face caches. Nothing is downloaded here.
    """
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "offline":
        from worker.features.offline import OfflineExtractor

        if weights is not None:
            raise ExtractorError("the offline extractor uses no weights; unset GEOLOC_WEIGHTS")
        return OfflineExtractor(device=device, **options)
    m = _DINO.match(name)
    if m:
        from worker.features.dinov2 import Dinov2Extractor

        return Dinov2Extractor(
            m.group(1),
            bool(m.group(2)),
            Path(weights) if weights is not None else None,
            device=device,
            weights_dir=Path(weights_dir) if weights_dir is not None else None,
            **options,
        )
    raise ExtractorError(
        f"unknown extractor {name!r}; available: {', '.join(available_extractors())}"
    )


__all__ = [
    "ExtractorError",
    "FeatureExtractor",
    "available_extractors",
    "get_extractor",
    "l2_normalise",
]
