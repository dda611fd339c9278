"""Matching verification (paper §III-B.1 a): local features between a render and a tile.

RootSIFT keypoints, Lowe's ratio test, then a RANSAC-fitted 2-D similarity (rotation, uniform scale,
translation). A similarity, not a homography, because both images are orthographic views of nearly
the same ground plane: the only freedoms are yaw, extent and offset, and 4 degrees of freedom make
RANSAC far harder to fool with the repetitive textures of aerial imagery. A candidate tile is kept
when at least N_m inliers support the fit.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import chain

import cv2
import numpy as np
from scipy.spatial import cKDTree

from worker.localize.nearest import Neighbours, kth_distance, nearest_neighbours
from worker.options import DEFAULTS


@dataclass(frozen=True)
class MatchingConfig:
    # Defaults: the job defaults of worker.options (one table); the paper's are its PAPER preset.
    min_inliers: int = DEFAULTS["min_inliers"]  # N_m
    max_features: int = 4000
    ratio: float = DEFAULTS["match_ratio"]  # Lowe's ratio test (1: none)
    ransac_px: float = 6.0  # reprojection threshold at the 384 px working size
    ransac_iters: int = 5000
    # Local contrast equalisation before SIFT (sun, season, soft renders); off in the paper.
    clahe: bool = DEFAULTS["match_clahe"]
    # Keep only mutual nearest neighbours: without it many render keypoints can match one tile
    # keypoint, and a similarity that shrinks the render onto it counts each as an inlier.
    mutual: bool = DEFAULTS["match_mutual"]
    # Gaussian blur (sigma in px at a 384 px tile) on the tile before SIFT: CPU splats render
    # soft, and a sharp tile's descriptors then differ from the render's at the same place
    # (bench/README.md, "Matching on real scenes"). 0: off, the paper.
    tile_blur: float = DEFAULTS["match_tile_blur"]
    # Fit one similarity from the scene's ground plane to the tile over the matches of every
    # view (splat renders and mosaics at every extent) instead of taking the best single view:
    # views of the right place agree on one alignment, random matches of a wrong tile do not.
    pool_views: bool = DEFAULTS["match_pool_views"]
    # Guided matching: after the first similarity, each render keypoint may also match a tile
    # keypoint that lands within ``ransac_px`` of where the similarity puts it, if that one is
    # among its ``guided_k`` nearest descriptors (soft renders fail the ratio test, not the
    # neighbourhood); the similarity is then refitted. 0: off.
    guided_k: int = DEFAULTS["match_guided_k"]
    # Keypoint frames must agree with the similarity: a true pair's SIFT orientations differ
    # by its rotation and its scales by its scale (both images are nadir views), a random pair
    # rarely does. Inliers off by more than FRAME_ANGLE_DEG or FRAME_SCALE x are not counted.
    frame_check: bool = DEFAULTS["match_frame_check"]


FRAME_ANGLE_DEG = 30.0
FRAME_SCALE = 2.0


@dataclass(frozen=True)
class LocalFeatures:
    keypoints: np.ndarray  # [N, 2] float32 pixel coordinates
    descriptors: np.ndarray  # [N, 128] float32 RootSIFT
    angles: np.ndarray  # [N] SIFT orientation, degrees (OpenCV's convention)
    sizes: np.ndarray  # [N] SIFT keypoint diameter, px


@dataclass(frozen=True)
class MatchResult:
    inliers: int
    matches: int
    similarity: np.ndarray | None  # [2, 3] maps render pixels to tile pixels
    rms_px: float  # residual of the inliers, in tile pixels
    # The inlier pairs themselves (single-view matching), so a match picture shows this very
    # match and not a re-run of it.
    pairs: InlierPairs | None = field(default=None, repr=False, compare=False)

    @property
    def scale(self) -> float:
        assert self.similarity is not None
        return float(np.hypot(self.similarity[0, 0], self.similarity[1, 0]))

    @property
    def rotation_rad(self) -> float:
        assert self.similarity is not None
        return float(np.arctan2(self.similarity[1, 0], self.similarity[0, 0]))

    def accepted(self, config: MatchingConfig) -> bool:
        return self.similarity is not None and self.inliers >= config.min_inliers


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    if image.dtype != np.uint8:
        image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


BLUR_REFERENCE_PX = 384  # the tile size at which ``tile_blur`` is given


@dataclass(frozen=True)
class SiftKeypoints:
    """SIFT as OpenCV gives it: the descriptors are integers 0..255 (stored as uint8 by the
    gallery's index-time features, bit-exact), RootSIFT is taken when matching needs it."""

    keypoints: np.ndarray  # [N, 2] float32
    raw: np.ndarray  # [N, 128] uint8
    angles: np.ndarray  # [N] float32
    sizes: np.ndarray  # [N] float32

    def features(self) -> LocalFeatures:
        desc = self.raw.astype(np.float32)
        desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-7)
        desc = np.sqrt(desc).astype(np.float32)  # RootSIFT: Hellinger kernel as L2
        return LocalFeatures(self.keypoints, desc, self.angles, self.sizes)


def detect_sift(
    image: np.ndarray, mask: np.ndarray | None = None, config: MatchingConfig | None = None,
    *, tile: bool = False,
) -> SiftKeypoints:
    """SIFT on an RGB (uint8 or float 0..1) or gray image.

    ``mask`` excludes the empty (unrendered) areas of a render; ``tile``: the image is a
    satellite tile (``config.tile_blur`` applies).
    """
    config = config or MatchingConfig()
    sift = cv2.SIFT_create(nfeatures=config.max_features)
    m = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
    gray = _gray(image)
    if tile and config.tile_blur > 0:
        sigma = config.tile_blur * gray.shape[1] / BLUR_REFERENCE_PX
        gray = cv2.GaussianBlur(gray, (0, 0), sigma)
    if config.clahe:
        gray = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(gray)
    kps, desc = sift.detectAndCompute(gray, m)
    if desc is None or len(kps) == 0:
        return SiftKeypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8),
                             np.zeros(0, np.float32), np.zeros(0, np.float32))
    return SiftKeypoints(
        np.array([k.pt for k in kps], dtype=np.float32),
        np.clip(np.rint(desc), 0, 255).astype(np.uint8),  # already whole numbers
        np.array([k.angle for k in kps], np.float32),
        np.array([k.size for k in kps], np.float32),
    )


def extract_local_features(
    image: np.ndarray, mask: np.ndarray | None = None, config: MatchingConfig | None = None,
    *, tile: bool = False,
) -> LocalFeatures:
    """RootSIFT of :func:`detect_sift`."""
    return detect_sift(image, mask, config, tile=tile).features()


def tile_view(rgb: np.ndarray, size: int) -> np.ndarray:
    """A gallery tile as verification sees it (the index and the query share this step)."""
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def match_features(
    a: LocalFeatures, b: LocalFeatures, config: MatchingConfig | None = None
) -> MatchResult:
    """Fit the similarity mapping ``a``'s pixels onto ``b``'s and count its inliers."""
    pairs = fit_similarity(a, b, config)
    if pairs.similarity is None or pairs.inliers == 0:
        return MatchResult(0, pairs.matches, None, float("inf"), pairs)
    sim = pairs.similarity
    proj = pairs.render_pts @ sim[:, :2].T + sim[:, 2]
    rms = float(np.sqrt(np.mean(np.sum((proj - pairs.tile_pts) ** 2, axis=1))))
    return MatchResult(pairs.inliers, pairs.matches, sim, rms, pairs)


@dataclass(frozen=True)
class InlierPairs:
    render_pts: np.ndarray  # [n, 2] inlier keypoints in the render
    tile_pts: np.ndarray  # [n, 2] their matches in the tile
    matches: int  # matches that passed the ratio (and mutual) test
    similarity: np.ndarray | None

    @property
    def inliers(self) -> int:
        return len(self.render_pts)


def fit_similarity(
    a: LocalFeatures, b: LocalFeatures, config: MatchingConfig | None = None
) -> InlierPairs:
    """Ratio-test (and mutual) matches of ``a`` onto ``b`` and the inliers of their RANSAC
    similarity: the one matching step that verification and the match pictures share."""
    config = config or MatchingConfig()
    empty = np.zeros((0, 2), np.float32)
    if len(a.keypoints) < 3 or len(b.keypoints) < 3:
        return InlierPairs(empty, empty, 0, None)
    knn = nearest_neighbours(a.descriptors, b.descriptors, 2, keep_similarity=config.guided_k > 0)
    qi, ti = _good_matches(config, knn)
    matches = len(qi)  # the guided pass adds pairs, not ratio-test matches
    if matches < 3:
        return InlierPairs(empty, empty, matches, None)
    sim, keep = _ransac(a.keypoints[qi], b.keypoints[ti], config)
    if sim is None:
        return InlierPairs(empty, empty, matches, None)
    if config.frame_check:
        keep &= _frames_agree(a, b, qi, ti, sim)
    if config.guided_k and keep.sum() >= 3:
        gq, gt = _guided_pairs(a, b, sim, knn, config)
        if len(gq) > keep.sum():
            gsim, gkeep = _ransac(a.keypoints[gq], b.keypoints[gt], config)
            if gsim is not None and config.frame_check:
                gkeep &= _frames_agree(a, b, gq, gt, gsim)
            if gsim is not None and gkeep.sum() > keep.sum():
                qi, ti, sim, keep = gq, gt, gsim, gkeep
    return InlierPairs(a.keypoints[qi[keep]], b.keypoints[ti[keep]], matches, sim)


def _frames_agree(a: LocalFeatures, b: LocalFeatures, qi: np.ndarray, ti: np.ndarray,
                  sim: np.ndarray) -> np.ndarray:
    """Whether each pair's keypoint orientation and scale follow the similarity's."""
    rot = np.degrees(np.arctan2(sim[1, 0], sim[0, 0]))
    scale = float(np.hypot(sim[0, 0], sim[1, 0]))
    turn = (b.angles[ti] - a.angles[qi] - rot + 180.0) % 360.0 - 180.0
    ratio = b.sizes[ti] / np.maximum(a.sizes[qi] * scale, 1e-6)
    return (np.abs(turn) <= FRAME_ANGLE_DEG) & (ratio <= FRAME_SCALE) & (ratio >= 1 / FRAME_SCALE)


def _ransac(src: np.ndarray, dst: np.ndarray,
            config: MatchingConfig) -> tuple[np.ndarray | None, np.ndarray]:
    sim, inl = cv2.estimateAffinePartial2D(
        src, dst, method=cv2.RANSAC, ransacReprojThreshold=config.ransac_px,
        maxIters=config.ransac_iters, confidence=0.999, refineIters=10,
    )
    if sim is None or inl is None:
        return None, np.zeros(len(src), bool)
    return sim.astype(np.float64), inl.reshape(-1).astype(bool)


def _guided_pairs(a: LocalFeatures, b: LocalFeatures, sim: np.ndarray,
                  knn: Neighbours,
                  config: MatchingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (render kp, tile kp) where the tile kp lies within ``ransac_px`` of the render
    kp's image under ``sim`` and is no farther in descriptor space than the render kp's
    ``guided_k``-th nearest tile descriptor; per render kp the nearest such descriptor, and each
    tile keypoint used once."""
    empty = np.zeros(0, np.int64)
    proj = a.keypoints.astype(np.float64) @ sim[:, :2].T + sim[:, 2]
    near = cKDTree(b.keypoints).query_ball_point(proj, config.ransac_px)
    counts = np.fromiter(map(len, near), np.int64, len(near))
    q = np.repeat(np.arange(len(near)), counts)
    if not len(q):
        return empty, empty
    t = np.fromiter(chain.from_iterable(near), np.int64, len(q))  # one array, not one per kp
    d = np.linalg.norm(a.descriptors[q] - b.descriptors[t], axis=1)
    ok = d <= _kth_nearest(knn, q, d, min(config.guided_k, len(b.keypoints))) + 1e-6
    q, t, d = q[ok], t[ok], d[ok]
    # nearest descriptor first, then one pair per render kp and per tile kp
    order = np.argsort(d, kind="stable")
    q, t = q[order], t[order]
    _, first_q = np.unique(q, return_index=True)
    q, t = q[np.sort(first_q)], t[np.sort(first_q)]
    _, first_t = np.unique(t, return_index=True)
    keep = np.sort(first_t)
    return q[keep], t[keep]


def _kth_nearest(knn: Neighbours, q: np.ndarray, d: np.ndarray, k: int) -> np.ndarray:
    """Per pair, its render keypoint's k-th nearest tile descriptor distance where that can
    decide ``d <= kth + 1e-6``, else a bound that decides it the same way: the k-th among the
    first columns is no nearer than among all, so a pair farther than that fails either way,
    and only the rows of the pairs left (the few true ones) need the full row."""
    assert knn.similarity is not None
    rows, inverse = np.unique(q, return_inverse=True)
    kth = kth_distance(knn.similarity, rows, k, columns=max(4 * k, 256))[inverse]
    maybe = np.flatnonzero(d <= kth + 1e-6)
    if len(maybe):
        rows, inverse = np.unique(q[maybe], return_inverse=True)
        kth[maybe] = kth_distance(knn.similarity, rows, k)[inverse]
    return kth


class TileFeatureCache:
    """Tiles are matched again at every iteration and by every scene: describe each once."""

    def __init__(self, capacity: int = 512) -> None:
        self.capacity = capacity
        self._items: OrderedDict[str, LocalFeatures] = OrderedDict()

    def get(self, key: str, make: Callable[[], LocalFeatures]) -> LocalFeatures:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        feats = make()
        self._items[key] = feats
        if len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return feats


def _good_matches(config: MatchingConfig, knn: Neighbours) -> tuple[np.ndarray, np.ndarray]:
    """(render kp, tile kp) index pairs that pass Lowe's ratio test (and are mutual)."""
    if knn.index.shape[1] < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ok = knn.distance[:, 0] < config.ratio * knn.distance[:, 1]
    qi = np.flatnonzero(ok)
    ti = knn.index[qi, 0]
    if config.mutual:
        mutual = knn.back[ti] == qi
        qi, ti = qi[mutual], ti[mutual]
    return qi, ti


@dataclass(frozen=True)
class PooledMatch:
    """One plane -> tile alignment verified over several views."""

    result: MatchResult  # inliers: distinct tile keypoints; similarity: render px of ``view``
    view: int  # index of the view with the most inliers
    per_view: tuple[int, ...]  # inliers each view contributed


def match_views_pooled(
    views: list[tuple[LocalFeatures, np.ndarray]], tile: LocalFeatures,
    config: MatchingConfig | None = None,
) -> PooledMatch:
    """Match every view against ``tile`` and fit one similarity over all their matches, each
    view's keypoints carried onto the ground plane and into the first view's pixel frame.
    ``views``: (features, [2, 3] render px -> plane affine) each. A tile keypoint counts once
    however many views match it."""
    config = config or MatchingConfig()
    if not views:
        return PooledMatch(MatchResult(0, 0, None, float("inf")), 0, ())
    # Pool in the first view's pixel frame, not the plane's: pixel -> plane flips the y axis,
    # which a similarity (no reflection) cannot fit.
    ref_inv = np.linalg.inv(np.vstack([views[0][1], [0.0, 0.0, 1.0]]))
    to_ref = [(ref_inv @ np.vstack([a, [0.0, 0.0, 1.0]]))[:2] for _, a in views]
    src, dst, tile_idx, view_idx = [], [], [], []
    for k, (feats, _) in enumerate(views):
        qi, ti = _good_matches(config, nearest_neighbours(feats.descriptors, tile.descriptors, 2))
        if not len(qi):
            continue
        px = feats.keypoints[qi].astype(np.float64)
        src.append(px @ to_ref[k][:, :2].T + to_ref[k][:, 2])
        dst.append(tile.keypoints[ti])
        tile_idx += ti.tolist()
        view_idx += [k] * len(qi)
    none = PooledMatch(MatchResult(0, len(tile_idx), None, float("inf")), 0, (0,) * len(views))
    if len(tile_idx) < 3:
        return none
    ref_pts = np.concatenate(src).astype(np.float32)
    tile_pts = np.concatenate(dst).astype(np.float32)
    sim, inl = cv2.estimateAffinePartial2D(
        ref_pts, tile_pts, method=cv2.RANSAC, ransacReprojThreshold=config.ransac_px,
        maxIters=config.ransac_iters, confidence=0.999, refineIters=10,
    )
    if sim is None or inl is None or not inl.any():
        return none
    keep = inl.reshape(-1).astype(bool)
    tiles_kept = np.asarray(tile_idx)[keep]
    _, first = np.unique(tiles_kept, return_index=True)
    views_kept = np.asarray(view_idx)[keep][first]
    per_view = tuple(int((views_kept == k).sum()) for k in range(len(views)))
    best = int(np.argmax(per_view))
    # render px of the best view -> tile px: the pooled similarity after that view's map
    a = to_ref[best]
    render_sim = np.c_[sim[:, :2] @ a[:, :2], sim[:, :2] @ a[:, 2] + sim[:, 2]]
    proj = ref_pts[keep] @ sim[:, :2].T + sim[:, 2]
    rms = float(np.sqrt(np.mean(np.sum((proj - tile_pts[keep]) ** 2, axis=1))))
    n = len(first)
    return PooledMatch(MatchResult(n, len(tile_idx), render_sim.astype(np.float64), rms), best,
                       per_view)
