"""DINOv2 global descriptor: ViT patch features of one layer/facet aggregated by GeM.

Following the paper (§III-A.4) and AnyLoc, a pretrained, task-agnostic foundation model encodes
renders, drone photos and satellite tiles alike; GeM pools the patch tokens into one vector.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from worker.features.base import ExtractorError, FeatureExtractor, short_hash
from worker.features.dinov2_weights import load_weights
from worker.features.vit import DinoVisionTransformer, Facet

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


class Dinov2Extractor(FeatureExtractor):
    """``dinov2_<arch>[_reg]``; ``arch=None`` ("dinov2") takes the architecture from the file.

    Options: ``layer`` (block index, negative from the end; default last), ``facet``
    (token/key/query/value), ``gem_p`` (GeM exponent), ``image_size`` (resized square side, a
    multiple of 14), ``num_heads`` (only for non-standard checkpoints without a config).
    ``weights=None`` finds a local checkpoint (``weights_dir``: ``geoloc weights fetch``'s
    folder, then the torch-hub and Hugging Face caches); the model runs on ``device``.
    """

    def __init__(
        self,
        arch: str | None,
        registers: bool,
        weights: Path | None,
        device: str = "cpu",
        layer: int = -1,
        facet: Facet = "token",
        gem_p: float = 3.0,
        image_size: int = 224,
        num_heads: int | None = None,
        weights_dir: Path | None = None,
    ) -> None:
        super().__init__(device)
        if facet not in ("token", "key", "query", "value"):
            raise ExtractorError(f"facet must be token/key/query/value, got {facet!r}")
        if device == "cuda" and not torch.cuda.is_available():
            raise ExtractorError("device 'cuda' requested but CUDA is not available")
        if gem_p <= 0:
            raise ExtractorError(f"gem_p must be positive, got {gem_p}")
        loaded = load_weights(weights, arch, registers, num_heads, weights_dir)
        cfg = loaded.config
        if image_size % cfg.patch_size:
            raise ExtractorError(f"image_size {image_size} is not a multiple of {cfg.patch_size}")
        if not -cfg.depth <= layer < cfg.depth:
            raise ExtractorError(f"layer {layer} out of range for a {cfg.depth}-block ViT")
        self.name = f"dinov2_{arch}{'_reg' if registers else ''}" if arch else "dinov2"
        self.model = DinoVisionTransformer(cfg)
        missing, unexpected = self.model.load_state_dict(loaded.state_dict, strict=False)
        missing = [k for k in missing if k != "mask_token"]  # HF checkpoints may omit it
        if missing or unexpected:
            raise ExtractorError(
                f"checkpoint {loaded.files[-1]} does not match the DINOv2 ViT: "
                f"missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        self.model.eval().to(device)
        self.layer, self.facet, self.gem_p, self.image_size = (
            layer % cfg.depth,
            facet,
            gem_p,
            image_size,
        )
        self.weights_sha256 = loaded.sha256
        self._id = f"{self.name}:{self.weights_sha256[:16]}:" + short_hash(
            dict(layer=self.layer, facet=facet, p=gem_p, size=image_size, v=1)
        )

    @property
    def dim(self) -> int:
        return self.model.cfg.embed_dim

    @property
    def id(self) -> str:
        return self._id

    def _preprocess(self, images: list[np.ndarray]) -> torch.Tensor:
        s = self.image_size
        batch = (
            np.stack(
                [
                    cv2.resize(
                        im,
                        (s, s),
                        interpolation=cv2.INTER_AREA if im.shape[0] > s else cv2.INTER_CUBIC,
                    )
                    for im in images
                ]
            ).astype(np.float32)
            / 255.0
        )
        batch = (batch - IMAGENET_MEAN) / IMAGENET_STD
        return torch.from_numpy(batch).permute(0, 3, 1, 2).contiguous().to(self.device)

    @torch.inference_mode()
    def _extract(self, images: list[np.ndarray]) -> np.ndarray:
        feats = self.model.forward_features(self._preprocess(images), self.layer, self.facet)
        # GeM over patch tokens (Radenović et al.), as AnyLoc aggregates DINOv2 features.
        pooled = feats.float().clamp(min=1e-6).pow(self.gem_p).mean(dim=1).pow(1.0 / self.gem_p)
        return pooled.cpu().numpy()
