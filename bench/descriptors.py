"""Which weight-free global descriptor retrieves the true satellite tile for a top-down render?

Synthetic benchmark on worker/synth towns: per town a gallery of north-up satellite tiles
(satellite lighting), queried with ideal orthographic renders of the same places under the drone
lighting (other sun azimuth/elevation, gamma, no blur), random yaw, +-15 m offset and +-10 %
extent — the render the pipeline makes at T=0 in the best case. Prints R@1/R@5 per candidate.

    python bench/descriptors.py                 # all candidates, 2 towns x 36 tiles x 2 queries
    python bench/descriptors.py --only dominant-k32-pca64
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from worker.features.offline import OfflineExtractor
from worker.synth.render import DRONE_LIGHTING, SATELLITE_LIGHTING, render_topdown
from worker.synth.town import make_town

CANDIDATES: dict[str, dict[str, object]] = {
    "upright-k32": dict(orientation="upright", pca_dim=0),
    "dominant-k32": dict(orientation="dominant", pca_dim=0),
    "radial-k32": dict(orientation="radial", pca_dim=0),
    "dominant-k32-pca64": dict(orientation="dominant", pca_dim=64),
    "dominant-k64-pca64": dict(orientation="dominant", pca_dim=64, words=64),
    "dominant-k32-pca64-rings2": dict(orientation="dominant", pca_dim=64, rings=2),
    "dominant-k32-pca64-rings3": dict(orientation="dominant", pca_dim=64, rings=3),
    "dominant-k64-pca64-rings2": dict(orientation="dominant", pca_dim=64, words=64, rings=2),
    "radial-k32-pca64-rings2": dict(orientation="radial", pca_dim=64, rings=2),
    "lbp-riu2-only": dict(lbp_weight=1.0, vlad_off=True),
    "radial-gradient-rings-only": dict(radial_weight=1.0, vlad_off=True),
    "polar-fourier-only": dict(fourier_weight=1.0, vlad_off=True),
    "dominant-k32-pca64+lbp+radial": dict(
        orientation="dominant", pca_dim=64, lbp_weight=0.5, radial_weight=0.5
    ),
    "dominant-k64-pca64-rings2+lbp+radial": dict(
        orientation="dominant", pca_dim=64, words=64, rings=2, lbp_weight=0.5, radial_weight=0.5
    ),
}


@dataclass
class Town:
    gallery: list[np.ndarray]
    queries: list[np.ndarray]
    truth: list[int]


def make_bench(
    seed: int,
    n_tiles: int,
    per_tile: int,
    extent: float,
    size: int,
    offset_m: float = 15.0,
    min_sep: float = 0.4,
    blur: float = 0.0,
    noise: float = 0.0,
) -> Town:
    town = make_town(seed)
    # Splat renders are softer and noisier than an ideal render: optional blur and noise.
    light = replace(DRONE_LIGHTING, blur_sigma=blur, noise_std=noise)
    rng = np.random.default_rng([seed, 7])
    lim = town.config.urban_half_m
    centres: list[np.ndarray] = []
    while len(centres) < n_tiles:  # tiles may overlap by up to ~60 %, as real galleries do
        c = rng.uniform(-lim, lim, 2)
        if all(np.linalg.norm(c - o) >= min_sep * extent for o in centres):
            centres.append(c)
    gallery = [
        render_topdown(town, (c[0], c[1]), extent, size, 0.0, SATELLITE_LIGHTING, i)
        for i, c in enumerate(centres)
    ]
    queries, truth = [], []
    for i, c in enumerate(centres):
        for _ in range(per_tile):
            qc = c + rng.uniform(-offset_m, offset_m, 2)
            ext = extent * (1 + rng.uniform(-0.1, 0.1))
            yaw = rng.uniform(0, 360)
            queries.append(render_topdown(town, (qc[0], qc[1]), ext, size, yaw, light, 999 + i))
            truth.append(i)
    return Town(gallery, queries, truth)


def hsv_hist(images: list[np.ndarray]) -> np.ndarray:
    out = []
    for im in images:
        hsv = cv2.cvtColor(im, cv2.COLOR_RGB2HSV)
        h = cv2.calcHist([hsv], [0, 1, 2], None, [8, 4, 4], [0, 180, 0, 256, 0, 256]).ravel()
        h = np.sqrt(h / h.sum())
        out.append(h / np.linalg.norm(h))
    return np.array(out, np.float32)


def recall(g: np.ndarray, q: np.ndarray, truth: list[int]) -> tuple[float, float]:
    rank = np.argsort(-(q @ g.T), axis=1)
    t = np.array(truth)[:, None]
    return float((rank[:, :1] == t).any(1).mean()), float((rank[:, :5] == t).any(1).mean())


def run(name: str, towns: list[Town]) -> tuple[float, float, float]:
    r1s, r5s, t_img = [], [], []
    for town in towns:
        if name == "hsv-hist":
            g, q = hsv_hist(town.gallery), hsv_hist(town.queries)
            t_img.append(0.0)
        else:
            opts = dict(CANDIDATES[name])
            vlad_off = bool(opts.pop("vlad_off", False))
            ext = OfflineExtractor(**opts)  # type: ignore[arg-type]
            ext.fit(town.gallery)
            t0 = time.perf_counter()
            g, q = ext.extract(town.gallery), ext.extract(town.queries)
            t_img.append((time.perf_counter() - t0) / (len(g) + len(q)))
            if vlad_off:  # texture statistics alone: drop the VLAD block
                n = ext.config.words * ext.config.local_dim * ext.config.rings
                g, q = g[:, n:], q[:, n:]
                g /= np.linalg.norm(g, axis=1, keepdims=True)
                q /= np.linalg.norm(q, axis=1, keepdims=True)
        r1, r5 = recall(g, q, town.truth)
        r1s.append(r1)
        r5s.append(r5)
    return float(np.mean(r1s)), float(np.mean(r5s)), float(np.mean(t_img))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--towns", type=int, default=2)
    ap.add_argument("--tiles", type=int, default=36)
    ap.add_argument("--per-tile", type=int, default=2)
    ap.add_argument("--extent", type=float, default=240.0)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--offset", type=float, default=15.0, help="query centre offset, +- metres")
    ap.add_argument("--min-sep", type=float, default=0.4, help="tile spacing, fraction of extent")
    ap.add_argument("--blur", type=float, default=0.0, help="query blur sigma, pixels")
    ap.add_argument("--noise", type=float, default=0.0, help="query noise std, 0..1")
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    t0 = time.perf_counter()
    towns = [
        make_bench(
            s,
            args.tiles,
            args.per_tile,
            args.extent,
            args.size,
            args.offset,
            args.min_sep,
            args.blur,
            args.noise,
        )
        for s in range(args.towns)
    ]
    nq = sum(len(t.queries) for t in towns)
    print(
        f"{args.towns} towns x {args.tiles} tiles, {nq} queries (offset +-{args.offset} m, "
        f"spacing >= {args.min_sep} extent, blur {args.blur}, noise {args.noise}); built in "
        f"{time.perf_counter() - t0:.0f} s"
    )
    print(f"{'candidate':34s} {'R@1':>6s} {'R@5':>6s} {'ms/img':>7s}")
    for name in args.only or ["hsv-hist", *CANDIDATES]:
        r1, r5, t = run(name, towns)
        print(f"{name:34s} {100 * r1:5.1f}% {100 * r5:5.1f}% {1000 * t:7.1f}", flush=True)


if __name__ == "__main__":
    main()
