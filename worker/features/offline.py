"""The default extractor: needs no downloaded weights, only a vocabulary fitted on the gallery.

Dense multi-scale RootSIFT on the inscribed disk, each patch rotated to its dominant gradient
orientation (renders come at any yaw, tiles are north-up), PCA-reduced and VLAD-aggregated with
a k-means vocabulary learnt unsupervised from the gallery's own descriptors (as AnyLoc builds its
vocabulary), optionally pooled over concentric rings (rotation-invariant spatial layout) and
concatenated with rotation-invariant texture statistics. The default configuration was chosen by
``bench/descriptors.py`` among the alternatives this module implements (bench/README.md,
"Descriptors").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields

import faiss
import numpy as np

from worker.features.base import ExtractorError, FeatureExtractor, check_images, short_hash
from worker.features.dense import (
    Orientation,
    dense_rootsift,
    lbp_riu2_hist,
    polar_fourier,
    radial_gradient_rings,
    to_gray,
)

VERSION = 1  # bump when the computation changes: it is part of the id


@dataclass(frozen=True)
class OfflineConfig:
    size: int = 256  # working resolution (renders and tiles are resized to it)
    orientation: Orientation = "dominant"  # patch rotation: renders come at any yaw
    step: int = 8  # dense grid spacing, pixels
    patches: tuple[int, ...] = (24, 40, 64)  # descriptor supports, pixels
    words: int = 64  # k-means vocabulary size of the VLAD
    pca_dim: int = 64  # 0 keeps RootSIFT's 128 dimensions
    rings: int = 2  # equal-area concentric rings for VLAD pooling
    # Shares of the optional rotation-invariant texture blocks (0: left out of the descriptor).
    lbp_weight: float = 0.0  # LBP histograms
    radial_weight: float = 0.0  # radial gradient rings
    fourier_weight: float = 0.0  # polar Fourier magnitudes
    fit_max_images: int = 400  # gallery images sampled, evenly, to fit PCA and vocabulary
    fit_max_descriptors: int = 150_000  # local descriptors kept for the fit (random subset)
    seed: int = 0  # of that subset and of k-means

    def __post_init__(self) -> None:
        if self.orientation not in ("upright", "dominant", "radial"):
            raise ExtractorError(f"orientation must be upright/dominant/radial: {self.orientation}")
        if self.words < 2 or self.rings < 1 or self.size < 64 or not 0 <= self.pca_dim <= 128:
            raise ExtractorError(f"invalid offline extractor options: {self}")

    @property
    def local_dim(self) -> int:
        return self.pca_dim or 128


@dataclass
class _State:
    mean: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    proj: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    centroids: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))


class OfflineExtractor(FeatureExtractor):
    name = "offline"
    requires_fit = True

    def __init__(self, device: str = "cpu", **options: object) -> None:
        super().__init__(device)  # CPU code; "cuda" is accepted and ignored
        known = {f.name for f in fields(OfflineConfig)}
        unknown = set(options) - known
        if unknown:
            raise ExtractorError(f"unknown offline extractor options: {', '.join(sorted(unknown))}")
        if "patches" in options:
            options["patches"] = tuple(options["patches"])  # type: ignore[arg-type]
        self.config = OfflineConfig(**options)  # type: ignore[arg-type]
        self._state: _State | None = None

    # -- identity -----------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        c = self.config
        d = c.words * c.local_dim * c.rings
        if c.lbp_weight:
            d += 3 * 10
        if c.radial_weight:
            d += 4 * 12
        if c.fourier_weight:
            d += 16 * 15
        return d

    @property
    def is_fitted(self) -> bool:
        return self._state is not None

    @property
    def id(self) -> str:
        if self._state is None:
            raise ExtractorError(
                "the offline extractor has no id before fit(): it has no vocabulary"
            )
        s = self._state
        return f"offline:{short_hash(asdict(self.config), VERSION)}:" + short_hash(
            s.mean, s.proj, s.centroids
        )

    # -- fitting ------------------------------------------------------------------------------
    def _local(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        gray = to_gray(image, c.size)
        desc, pts = dense_rootsift(gray, c.step, c.patches, c.orientation)
        return gray, desc, pts

    def fit(self, images: Sequence[np.ndarray]) -> None:
        """Learn PCA and the VLAD vocabulary from (a deterministic subset of) gallery tiles."""
        images = list(images)
        check_images(images)
        c = self.config
        if not images:
            raise ExtractorError("fit() needs at least one gallery image")
        pick = np.linspace(0, len(images) - 1, min(len(images), c.fit_max_images)).round()
        descs = [self._local(images[int(i)])[1] for i in np.unique(pick)]
        x = np.concatenate(descs)
        rng = np.random.default_rng(c.seed)
        if len(x) > c.fit_max_descriptors:
            x = x[np.sort(rng.choice(len(x), c.fit_max_descriptors, replace=False))]
        if len(x) < 4 * c.words:
            raise ExtractorError(f"only {len(x)} local descriptors to fit {c.words} words")
        mean = x.mean(0).astype(np.float32)
        if c.pca_dim:
            cov = np.cov((x - mean).T.astype(np.float64))
            w, v = np.linalg.eigh(cov)
            proj = v[:, ::-1][:, : c.pca_dim].T.astype(np.float32)  # [pca_dim, 128]
            proj *= np.sign(proj[:, :1] + 1e-12)  # fix eigenvector signs: deterministic state
        else:
            proj = np.eye(128, dtype=np.float32)
        z = np.ascontiguousarray((x - mean) @ proj.T, dtype=np.float32)
        km = faiss.Kmeans(z.shape[1], c.words, niter=25, seed=c.seed + 1, verbose=False)
        km.train(z)
        self._state = _State(mean, proj, np.ascontiguousarray(km.centroids, dtype=np.float32))

    def state(self) -> dict[str, np.ndarray]:
        if self._state is None:
            return {}
        return {
            "mean": self._state.mean,
            "proj": self._state.proj,
            "centroids": self._state.centroids,
        }

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        try:
            s = _State(
                np.asarray(state["mean"], np.float32),
                np.asarray(state["proj"], np.float32),
                np.asarray(state["centroids"], np.float32),
            )
        except KeyError as exc:
            raise ExtractorError(f"offline extractor state lacks {exc}") from exc
        c = self.config
        if s.centroids.shape != (c.words, c.local_dim) or s.proj.shape != (c.local_dim, 128):
            raise ExtractorError("saved offline extractor state does not match its options")
        self._state = s

    # -- extraction ---------------------------------------------------------------------------
    def _vlad(self, desc: np.ndarray, pts: np.ndarray) -> np.ndarray:
        c, s = self.config, self._state
        assert s is not None
        k, d = s.centroids.shape
        out = np.zeros((c.rings, k, d), np.float32)
        if len(desc):
            z = (desc - s.mean) @ s.proj.T
            d2 = (z * z).sum(1, keepdims=True) - 2 * z @ s.centroids.T
            d2 += (s.centroids * s.centroids).sum(1)[None]
            a = d2.argmin(1)
            centre = (c.size - 1) / 2
            r2 = ((pts - centre) ** 2).sum(1) / (0.5 * c.size) ** 2
            ring = np.minimum((r2 * c.rings).astype(int), c.rings - 1)  # equal-area rings
            np.add.at(out, (ring, a), z - s.centroids[a])
        out = np.sign(out) * np.sqrt(np.abs(out))  # power norm: damp bursty repeated texture
        out /= np.maximum(np.linalg.norm(out, axis=2, keepdims=True), 1e-12)  # intra-norm
        out /= np.sqrt(c.rings * k)  # each (ring, word) block has norm <= 1/sqrt(rings*k)
        return out.ravel()

    def _extract(self, images: list[np.ndarray]) -> np.ndarray:
        c = self.config
        rows = []
        for im in images:
            gray, desc, pts = self._local(im)
            parts = [self._vlad(desc, pts)]
            for weight, fn in (
                (c.lbp_weight, lbp_riu2_hist),
                (c.radial_weight, radial_gradient_rings),
                (c.fourier_weight, polar_fourier),
            ):
                if weight:
                    f = fn(gray)
                    f = np.sqrt(np.maximum(f, 0))  # Hellinger for histograms / magnitudes
                    parts.append(weight * f / max(float(np.linalg.norm(f)), 1e-12))
            rows.append(np.concatenate(parts))
        return np.stack(rows).astype(np.float32)
