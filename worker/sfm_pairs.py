"""Which image pairs SfM matches in full: those a coarse match predicts to overlap.

COLMAP's exhaustive matching compares every pair's thousands of SIFT features (at 512 px and
24 views it was SfM's largest part, bench/README.md "SfM"), though in a drone flight most views
see little of most others. Here each image's few hundred largest-scale features are matched
against every other image's (mutual nearest neighbours passing Lowe's ratio test), and each
image keeps its ``neighbors`` best-matching partners, plus the pairs of a maximum spanning tree of
those counts so that the pair graph stays connected however the views are ordered — the same
idea as hloc's pairs from retrieval, with the SIFT features COLMAP already extracted instead of a
learnt global descriptor.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from worker.localize.nearest import nearest_neighbours

log = logging.getLogger(__name__)

RATIO = 0.8  # Lowe's ratio, as COLMAP's matcher uses


def coarse_descriptors(descriptors: np.ndarray, scales: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` largest-scale features' descriptors, L2-normalised float32 (large blobs
    repeat across the viewpoint and scale changes between drone views better than fine ones)."""
    if len(descriptors) != len(scales):
        raise ValueError(f"{len(descriptors)} descriptors but {len(scales)} scales")
    keep = np.argsort(-np.asarray(scales), kind="stable")[:count]
    d = np.asarray(descriptors, dtype=np.float32)[keep]
    norms = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(norms, 1e-12)


def coarse_match_counts(descriptors: Sequence[np.ndarray]) -> np.ndarray:
    """n × n symmetric counts of mutual, ratio-tested nearest-neighbour matches between the
    images' (normalised) coarse descriptors; the diagonal is 0. Each pair is one product and
    the verification's one-pass neighbour kernel (a mutual match is one either way)."""
    n = len(descriptors)
    counts = np.zeros((n, n), dtype=np.int64)
    for i in range(n):
        for j in range(i + 1, n):
            nb = nearest_neighbours(descriptors[i], descriptors[j], 2)
            if nb.index.shape[1] < 2:
                continue  # fewer than 3 features on a side: no matches
            first = nb.index[:, 0]
            good = (nb.back[first] == np.arange(len(first))) & (
                nb.distance[:, 0] < RATIO * nb.distance[:, 1])
            counts[i, j] = counts[j, i] = int(good.sum())
    return counts


def select_pairs(counts: np.ndarray, neighbors: int) -> list[tuple[int, int]]:
    """Pairs (i < j) to match in full: each image's ``neighbors`` partners with the most coarse
    matches (ties to the nearer index), and a maximum spanning tree of the counts so every image
    is linked to the rest even where its best partners all lie in one cluster."""
    n = len(counts)
    if counts.shape != (n, n):
        raise ValueError(f"counts must be square, got {counts.shape}")
    if neighbors < 1:
        raise ValueError(f"neighbors must be >= 1, got {neighbors}")
    chosen: set[tuple[int, int]] = set()
    for i in range(n):
        others = [j for j in range(n) if j != i]
        others.sort(key=lambda j: (-counts[i, j], abs(i - j), j))
        for j in others[:neighbors]:
            chosen.add((min(i, j), max(i, j)))
    chosen.update(_maximum_spanning_tree(counts))
    return sorted(chosen)


def _maximum_spanning_tree(counts: np.ndarray) -> list[tuple[int, int]]:
    """Prim's algorithm on the dense count matrix (n is at most a few hundred views)."""
    n = len(counts)
    if n < 2:
        return []
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = True
    best = counts[0].astype(np.float64)
    link = np.zeros(n, dtype=np.int64)
    edges = []
    for _ in range(n - 1):
        score = np.where(in_tree, -np.inf, best)
        j = int(score.argmax())
        i = int(link[j])
        edges.append((min(i, j), max(i, j)))
        in_tree[j] = True
        closer = ~in_tree & (counts[j] > best)
        best[closer] = counts[j][closer]
        link[closer] = j
    return edges


def keypoint_scales(kp: np.ndarray) -> np.ndarray:
    """Scale of each COLMAP keypoint row: affine frames (x, y, a11, a12, a21, a22) have
    scale² = |det A|, (x, y, scale, orientation) rows carry it (features written from OpenCV);
    bare (x, y) rows count alike."""
    if kp.ndim != 2 or kp.shape[1] < 2:
        raise ValueError(f"keypoints must be rows of 2, 4 or 6 numbers, got {kp.shape}")
    if kp.shape[1] >= 6:
        return np.sqrt(np.abs(kp[:, 2] * kp[:, 5] - kp[:, 3] * kp[:, 4]))
    if kp.shape[1] >= 3:
        return np.abs(kp[:, 2])
    return np.ones(len(kp))


def database_pairs(pycolmap: Any, db: Path, features: int, neighbors: int,
                   ) -> list[tuple[str, str]]:
    """Image-name pairs worth matching in full, from the SIFT features in COLMAP's database."""
    database = pycolmap.Database.open(str(db))
    try:
        images = sorted(database.read_all_images(), key=lambda im: im.image_id)
        coarse = []
        for im in images:
            kp = np.asarray(database.read_keypoints(im.image_id), dtype=np.float64)
            desc = np.asarray(database.read_descriptors(im.image_id).data)
            coarse.append(coarse_descriptors(desc, keypoint_scales(kp), features))
    finally:
        database.close()
    chosen = select_pairs(coarse_match_counts(coarse), neighbors)
    log.info("sfm: %d of %d pairs predicted to overlap", len(chosen),
             len(images) * (len(images) - 1) // 2)
    return [(images[a].name, images[b].name) for a, b in chosen]
