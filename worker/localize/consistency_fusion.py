"""View-consistency-guided feature fusion (paper Eq. 10–11).

Self-view consistency α_k = e_{t,k}·e_{t-1} keeps the query describing the same scene across
iterations; cross-view consistency β_k = e_{t,k}·r_k rewards a render that looks like the tile whose
pose produced it. e_t = λ_s e_{t-1} + (1-λ_s) Σ_k softmax_k(α_k β_k) e_{t,k}; the candidate with
the largest α·β seeds the next iteration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

FusionMode = Literal["none", "self", "cross", "both"]


@dataclass(frozen=True)
class FusionOutcome:
    feature: np.ndarray  # [D] fused e_t, unit norm
    weights: np.ndarray  # [K] softmax weights of the candidates
    alpha: np.ndarray  # [K] self-view consistency
    beta: np.ndarray  # [K] cross-view consistency
    best: int  # index of the candidate that seeds the next iteration


def _softmax(x: np.ndarray) -> np.ndarray:
    z = np.exp(x - x.max())
    return z / z.sum()


def consistency_scores(
    candidates: np.ndarray, previous: np.ndarray, references: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """α and β of Eq. 10 for K candidates.

    Args:
        candidates: [K, D] features e_{t,k} of the renders at the candidate poses.
        previous: [D] e_{t-1}.
        references: [K, D] gallery features r_k of the tiles that produced the poses.
    """
    candidates = np.asarray(candidates, dtype=np.float32)
    references = np.asarray(references, dtype=np.float32)
    if candidates.ndim != 2 or candidates.shape != references.shape:
        raise ValueError(
            f"candidates {candidates.shape} and references {references.shape} must both be [K, D]"
        )
    alpha = candidates @ np.asarray(previous, dtype=np.float32)
    beta = np.einsum("kd,kd->k", candidates, references)
    return alpha, beta


def fuse(
    candidates: np.ndarray,
    previous: np.ndarray,
    references: np.ndarray,
    lambda_s: float = 0.5,
    mode: FusionMode = "both",
) -> FusionOutcome:
    """Eq. 11. ``mode`` selects the consistency terms for the ablation of Table III:
    ``both`` uses α·β, ``self`` α alone, ``cross`` β alone, ``none`` a plain mean."""
    if not 0.0 <= lambda_s <= 1.0:
        raise ValueError(f"lambda_s must be in [0, 1], got {lambda_s}")
    candidates = np.asarray(candidates, dtype=np.float32)
    if candidates.shape[0] == 0:
        raise ValueError("fusion needs at least one candidate")
    alpha, beta = consistency_scores(candidates, previous, references)
    score = {
        "both": alpha * beta,
        "self": alpha,
        "cross": beta,
        "none": np.zeros_like(alpha),
    }[mode]
    weights = _softmax(score.astype(np.float64)).astype(np.float32)
    fused = lambda_s * np.asarray(previous, dtype=np.float32) + (1.0 - lambda_s) * (
        weights @ candidates
    )
    n = float(np.linalg.norm(fused))
    if n == 0.0:
        raise ValueError("fused feature vanished: candidates cancel the previous feature")
    # Ties (mode "none") fall to the strongest α·β so the next pose is still the most consistent.
    best = int(np.argmax(alpha * beta if mode == "none" else score))
    return FusionOutcome(fused / n, weights, alpha, beta, best)
