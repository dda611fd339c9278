"""Descriptor matching of verification: one BLAS product for both directions against OpenCV's
two brute-force passes (the baseline, in the same run), on real SIFT features of a synthetic
render and tile pair at the 384 px working size. Prints ms per matching and the ratios: the
product's neighbours by numpy's passes (argmax over axis 0: the release before last; column
maxima: the fallback without the C++ extension) and by the one-pass kernel (``_nearest.cpp``).

    python bench/matching_speed.py [--reps 20] [--k 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]


def main() -> None:
    import cv2
    import numpy as np

    from worker.localize.matching_verification import (
        MatchingConfig,
        _good_matches,
        extract_local_features,
    )
    from worker.synth import DRONE_LIGHTING, SATELLITE_LIGHTING, make_town, render_topdown

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--k", type=int, default=10, help="neighbours per render keypoint")
    args = ap.parse_args()
    town = make_town(301)
    cfg = MatchingConfig()
    render = extract_local_features(cv2.GaussianBlur(
        render_topdown(town, (10.0, -5.0), 240.0, 384, 25.0, DRONE_LIGHTING), (0, 0), 1.5), None,
        cfg)  # fmt: skip
    tile = extract_local_features(render_topdown(town, (0.0, 0.0), 240.0, 384, 0.0,
                                                 SATELLITE_LIGHTING), None, cfg, tile=True)
    bf = cv2.BFMatcher(cv2.NORM_L2)

    def baseline() -> int:
        knn = bf.knnMatch(render.descriptors, tile.descriptors, k=args.k)
        good = [m[0] for m in knn if m[0].distance < cfg.ratio * m[1].distance]
        back = {m.queryIdx: m.trainIdx for m in bf.match(tile.descriptors, render.descriptors)}
        return sum(back.get(m.trainIdx) == m.queryIdx for m in good)

    import worker.localize.nearest as nn

    compiled = nn._nearest
    if compiled is None:
        raise SystemExit("worker.localize._nearest is not built (pip install -e . compiles it)")

    def ours() -> int:
        knn = nn.nearest_neighbours(render.descriptors, tile.descriptors, args.k)
        return len(_good_matches(cfg, knn)[0])

    def numpy_passes() -> int:  # without the extension: k argmax passes, column maxima
        nn._nearest = None
        try:
            return ours()
        finally:
            nn._nearest = compiled

    def previous() -> int:  # the release before last: numpy's strided argmax over axis 0
        fast = nn.column_argmax
        nn.column_argmax = lambda sim: sim.argmax(axis=0)
        try:
            return numpy_passes()
        finally:
            nn.column_argmax = fast

    assert abs(baseline() - ours()) <= 2, (baseline(), ours())
    assert previous() == numpy_passes() == ours()
    times: dict[str, list[float]] = {"opencv brute force, both ways": [],
                                     "one product, argmax over axis 0 (release before last)": [],
                                     "one product, numpy passes (no extension)": [],
                                     "one product, one-pass kernel": []}
    for _ in range(args.reps):  # interleaved, so machine load hits all alike
        for name, fn in zip(times, (baseline, previous, numpy_passes, ours), strict=True):
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    print(f"{len(render.keypoints)} render x {len(tile.keypoints)} tile keypoints, k={args.k}, "
          f"{ours()} mutual ratio-test matches")
    med = {n: float(np.median(v)) * 1000 for n, v in times.items()}
    for n, v in med.items():
        print(f"| {n} | {v:.1f} ms |")
    base, prev, passes, new = med.values()
    print(f"| ratio (opencv / one pass) | {base / new:.2f}x |")
    print(f"| ratio (release before last / one pass) | {prev / new:.2f}x |")
    print(f"| ratio (numpy passes / one pass) | {passes / new:.2f}x |")


if __name__ == "__main__":
    main()
