"""Retrieval metrics as University-1652's evaluation code computes them.

With exactly one true tile per query, Recall@K is whether it ranks within the first K. AP follows
that code's trapezoid rule, ap += (old_precision + precision) / 2 per positive: for a single
positive at 1-based rank r, precision = 1/r and old_precision = 1 if r == 1 else 0, so AP is 1
at rank 1 and otherwise half the precision at its rank.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def rank_of(true_tile: str, ranking: Sequence[str]) -> int | None:
    """1-based rank of the true tile, None if it was not retrieved."""
    try:
        return list(ranking).index(true_tile) + 1
    except ValueError:
        return None


def average_precision(rank: int | None) -> float:
    if rank is None:
        return 0.0
    if rank == 1:
        return 1.0
    return 0.5 * (1.0 / rank)


def summarize(ranks: Sequence[int | None], ks: Sequence[int] = (1, 5, 10)) -> dict[str, float]:
    """R@K in percent and mAP in percent over queries, as the paper's tables report them."""
    n = len(ranks)
    if n == 0:
        return {**{f"R@{k}": 0.0 for k in ks}, "AP": 0.0, "queries": 0}
    out: dict[str, float] = {}
    for k in ks:
        out[f"R@{k}"] = 100.0 * sum(1 for r in ranks if r is not None and r <= k) / n
    out["AP"] = 100.0 * float(np.mean([average_precision(r) for r in ranks]))
    out["queries"] = n
    return out
