"""Dense local descriptors and rotation-invariant texture statistics for the offline extractor.

Everything works on a grey (or colour) image resized to a fixed working size and keeps only the
inscribed disk: a render arrives at an arbitrary yaw while tiles are north-up, and the disk is
the part of a square that stays inside it under any rotation about the centre.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

Orientation = Literal["upright", "dominant", "radial"]


def to_gray(image: np.ndarray, size: int) -> np.ndarray:
    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if g.shape != (size, size):
        interp = cv2.INTER_AREA if g.shape[0] > size else cv2.INTER_LINEAR
        g = cv2.resize(g, (size, size), interpolation=interp)
    return g


def disk_mask(size: int, radius_frac: float = 0.5) -> np.ndarray:
    c = (size - 1) / 2
    yy, xx = np.mgrid[:size, :size]
    return (xx - c) ** 2 + (yy - c) ** 2 <= (radius_frac * size) ** 2


def dense_grid(size: int, step: int, patch: int, radius_frac: float) -> np.ndarray:
    """Keypoint centres [N, 2] (x, y) on a regular grid whose patch lies inside the disk."""
    c = (size - 1) / 2
    g = np.arange(step / 2, size, step)
    xx, yy = np.meshgrid(g, g)
    pts = np.stack([xx.ravel(), yy.ravel()], 1)
    r = np.hypot(pts[:, 0] - c, pts[:, 1] - c)
    return pts[r + patch / 2 <= radius_frac * size]


def orientation_maps(gray: np.ndarray) -> np.ndarray:
    """Magnitude-weighted gradient-orientation votes [H/2, W/2, 36] (10-degree bins, each vote
    split linearly between its two nearest bins), area-averaged to half resolution: the
    orientation windows are Gaussians of sigma >= 4 px, so blurring at half resolution gives the
    same histograms ~10x faster than 36 full-resolution blurs per scale."""
    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy).ravel()
    ang = ((np.degrees(np.arctan2(gy, gx)) % 360.0) / 10.0).ravel()
    b0 = np.floor(ang).astype(np.int64) % 36
    w1 = (ang - np.floor(ang)) * mag
    h, w = g.shape
    maps = np.zeros((h * w, 36), np.float32)
    rows = np.arange(h * w)
    maps[rows, b0] = mag - w1
    maps[rows, (b0 + 1) % 36] += w1
    return cv2.resize(maps.reshape(h, w, 36), (w // 2, h // 2), interpolation=cv2.INTER_AREA)


def dominant_orientations(maps: np.ndarray, pts: np.ndarray, sigma: float) -> np.ndarray:
    """SIFT-style dominant gradient orientation (degrees, atan2(dy, dx), y down) at each point:
    the peak of the 36-bin histogram in a Gaussian window of ``sigma`` (full-resolution pixels)
    over :func:`orientation_maps`, smoothed and refined by a parabola as SIFT does."""
    blurred = cv2.GaussianBlur(maps, (0, 0), sigma / 2)
    hh, ww = maps.shape[:2]
    xi = np.clip(np.round((pts[:, 0] - 0.5) / 2).astype(int), 0, ww - 1)
    yi = np.clip(np.round((pts[:, 1] - 0.5) / 2).astype(int), 0, hh - 1)
    hist = blurred[yi, xi]
    hist = (hist + np.roll(hist, 1, 1) + np.roll(hist, -1, 1)) / 3
    k = hist.argmax(1)
    idx = np.arange(len(k))
    lo, mid, hi = hist[idx, (k - 1) % 36], hist[idx, k], hist[idx, (k + 1) % 36]
    den = lo - 2 * mid + hi
    off = np.where(np.abs(den) > 1e-9, 0.5 * (lo - hi) / np.where(den == 0, 1, den), 0.0)
    return ((k + 0.5 + off) * 10.0) % 360.0


def dense_rootsift(
    gray: np.ndarray,
    step: int = 8,
    patches: tuple[int, ...] = (24, 40, 64),
    orientation: Orientation = "dominant",
    radius_frac: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """RootSIFT descriptors [N, 128] and their keypoint centres [N, 2] on a dense disk grid.

    ``patches`` are descriptor supports in pixels: OpenCV's SIFT spans 4 bins of
    3 * size / 2 pixels, so a keypoint of size ``p / 6`` describes a ``p`` x ``p`` patch.

    ``orientation``: ``upright`` (angle 0: not rotation invariant), ``dominant`` (each patch
    rotated to its dominant gradient, as SIFT does), ``radial`` (rotated to the direction from
    the image centre: exactly invariant to rotation about the centre).
    """
    sift = cv2.SIFT_create()
    size = gray.shape[0]
    c = (size - 1) / 2
    descs, centres = [], []
    maps = orientation_maps(gray) if orientation == "dominant" else None
    for p in patches:
        pts = dense_grid(size, step, p, radius_frac)
        if orientation == "upright":
            angles = np.zeros(len(pts))
        elif orientation == "radial":
            angles = np.degrees(np.arctan2(pts[:, 1] - c, pts[:, 0] - c)) % 360.0
        else:
            assert maps is not None
            angles = dominant_orientations(maps, pts, sigma=p / 6)
        # KeyPoint.angle is atan2(dy, dx) in image coordinates (y down), as computed here.
        kps = [
            cv2.KeyPoint(float(x), float(y), p / 6, float(a))
            for (x, y), a in zip(pts, angles, strict=True)
        ]
        kps, d = sift.compute(gray, kps)
        if d is None:
            continue
        d = d.astype(np.float32)
        d /= np.maximum(d.sum(1, keepdims=True), 1e-12)  # RootSIFT: L1 then sqrt (Hellinger)
        descs.append(np.sqrt(d))
        centres.append(np.array([k.pt for k in kps], np.float32))
    if not descs:
        return np.zeros((0, 128), np.float32), np.zeros((0, 2), np.float32)
    return np.concatenate(descs), np.concatenate(centres)


def lbp_riu2_hist(gray: np.ndarray, radii: tuple[int, ...] = (1, 2, 4), p: int = 8) -> np.ndarray:
    """Multi-radius rotation-invariant uniform LBP histograms (P+2 bins per radius) inside the
    disk (Ojala et al. 2002): invariant to rotation and to monotonic grey-level changes."""
    g = gray.astype(np.float32)
    size = g.shape[0]
    inside = disk_mask(size, 0.5)
    out = []
    for rad in radii:
        m = rad + 1
        codes = np.zeros((size - 2 * m, size - 2 * m, p), bool)
        centre = g[m:-m, m:-m]
        for i in range(p):
            a = 2 * np.pi * i / p
            dx, dy = rad * np.cos(a), -rad * np.sin(a)
            span = np.arange(m, size - m, dtype=np.float32)
            mapx = np.repeat((span + np.float32(dx))[None], size - 2 * m, 0)
            mapy = np.repeat((span + np.float32(dy))[:, None], size - 2 * m, 1)
            nb = cv2.remap(g, mapx, mapy, cv2.INTER_LINEAR)
            codes[..., i] = nb >= centre + 1.0  # +1 grey level: flat noise is not texture
        transitions = (codes != np.roll(codes, 1, axis=2)).sum(2)
        label = np.where(transitions <= 2, codes.sum(2), p + 1)
        lab = label[inside[m:-m, m:-m]]
        h = np.bincount(lab.ravel(), minlength=p + 2).astype(np.float32)
        out.append(h / max(h.sum(), 1.0))
    return np.concatenate(out)


def radial_gradient_rings(
    gray: np.ndarray, n_rings: int = 4, n_bins: int = 12, sigma: float = 1.0
) -> np.ndarray:
    """Histograms of gradient orientation measured relative to the radial direction, per
    concentric ring, magnitude-weighted (half-angle folded: edge polarity flips with shadows).
    Invariant to rotation about the centre."""
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    size = g.shape[0]
    c = (size - 1) / 2
    yy, xx = np.mgrid[:size, :size].astype(np.float32)
    r = np.hypot(xx - c, yy - c) / (0.5 * size)
    rel = (np.arctan2(gy, gx) - np.arctan2(yy - c, xx - c)) % np.pi  # polarity-free
    mag = np.sqrt(np.hypot(gx, gy))  # sqrt damps a few strong edges
    ring = np.floor(r * n_rings).astype(int)
    ok = ring < n_rings
    b = np.minimum((rel / np.pi * n_bins).astype(int), n_bins - 1)
    h = np.bincount(ring[ok] * n_bins + b[ok], weights=mag[ok], minlength=n_rings * n_bins)
    h = h.reshape(n_rings, n_bins)
    return (h / np.maximum(h.sum(1, keepdims=True), 1e-9)).ravel().astype(np.float32)


def polar_fourier(
    gray: np.ndarray, n_r: int = 16, n_theta: int = 64, n_freq: int = 16
) -> np.ndarray:
    """|FFT| along the angle of the polar-resampled gradient magnitude: a rotation about the
    centre is a circular shift in angle, which the magnitude spectrum ignores."""
    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(np.hypot(gx, gy))
    size = g.shape[0]
    c = (size - 1) / 2
    rr = (np.arange(n_r) + 0.5) / n_r * 0.5 * size
    tt = np.arange(n_theta) / n_theta * 2 * np.pi
    mapx = (c + rr[:, None] * np.cos(tt)[None]).astype(np.float32)
    mapy = (c + rr[:, None] * np.sin(tt)[None]).astype(np.float32)
    blurred = cv2.GaussianBlur(mag, (0, 0), 2.0)
    polar = cv2.remap(blurred, mapx, mapy, cv2.INTER_LINEAR)
    spec = np.abs(np.fft.rfft(polar, axis=1))[:, :n_freq]
    spec /= np.maximum(spec[:, :1], 1e-9)  # per-radius contrast normalisation (DC = 1)
    return spec[:, 1:].ravel().astype(np.float32)
