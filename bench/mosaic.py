"""The ground mosaic's render with its numba kernels against the numpy formulation they
replaced (``worker.ground_mosaic.render_reference``), same scene, same run.

    python bench/mosaic.py /tmp/prof/work/base-301-512px-24v/recon

``scene``: a reconstruction folder holding a scene record (``recon/`` of a job's work folder,
e.g. what ``bench/profile_query.py`` leaves). Renders the T=0 virtual camera at each of the
default extent factors, ``--reps`` times each way, alternating, and prints the median ms per
render, the ratio and whether the two mosaics are the same to the bit.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="a recon folder with a scene record")
    ap.add_argument("--size", type=int, default=384, help="mosaic side, px (render_size)")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()

    import numpy as np

    from worker.ground_mosaic import render_reference
    from worker.localize.steps import ground_mosaic
    from worker.options import DEFAULTS
    from worker.scene import SceneRecord

    try:
        record = SceneRecord.load(args.scene)
    except (OSError, ValueError) as exc:
        sys.exit(f"error: {exc}")
    mosaic = ground_mosaic(record, args.size)
    cams = [replace(record.camera, extent_w=record.camera.extent_w * f,
                    extent_h=record.camera.extent_h * f)
            for f in DEFAULTS["extent_factors"]]
    mosaic.render(cams[0])  # compiles the kernels (cached on disk after)
    times: dict[str, list[float]] = {"kernels": [], "numpy": []}
    same = True
    for _ in range(args.reps):
        for cam in cams:
            t0 = time.perf_counter()
            got = mosaic.render(cam)
            t1 = time.perf_counter()
            want = render_reference(mosaic, cam)
            t2 = time.perf_counter()
            times["kernels"].append(t1 - t0)
            times["numpy"].append(t2 - t1)
            same &= bool(np.array_equal(got.image, want.image)
                         and np.array_equal(got.mask, want.mask))
    k, n = (statistics.median(times[x]) * 1000 for x in ("kernels", "numpy"))
    print(f"{len(record.views)} views, {args.size} px, {len(cams)} extents x {args.reps}")
    print("| mosaic render | ms (median) |\n| --- | ---: |")
    print(f"| numpy (reference) | {n:.1f} |\n| kernels | {k:.1f} |")
    print(f"ratio {n / k:.2f}x; the same mosaic to the bit: {same}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
