"""SfM time and registration rate against N_v on a synthetic orbit (paper §III-A.2).

    python bench/reconstruct.py                       # N_v 10 20 30 54 at 256 and 512 px
    python bench/reconstruct.py --views 20 54 --sizes 256 --matchers exhaustive sequential

For each (size, N_v, matcher) it ingests N_v evenly spaced views of one 54-view orbit, runs
SfM, fits the ground plane and the Eq. 7 virtual camera, and prints SfM wall time, registered
/ total, points, reprojection error, the plane-normal error against ground truth (camera
centres aligned by Umeyama) and the blank fraction of the chosen footprint.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from worker.ground_plane import fit_ground_plane
from worker.ingest import IngestConfig, ingest_images
from worker.sfm import SfMConfig, SfMFailure, run_sfm
from worker.sfm_model import align_similarity
from worker.synth import SynthConfig, make_dataset
from worker.virtual_camera import fit_virtual_camera


def _plane_error_deg(res, plane, scene: dict, names: list[str]) -> float:
    views = {f"{k:04d}_{Path(n).stem}.png": n for k, n in enumerate(names)}
    gt = {v["image"]: np.array(v["viewmat"]) for v in scene["views"]}
    c_sfm, c_gt = [], []
    for v in res.views():
        T = gt[Path(views[v.name]).name]
        c_gt.append(-T[:3, :3].T @ T[:3, 3])
        c_sfm.append(v.center)
    _, R, _ = align_similarity(np.array(c_gt), np.array(c_sfm))
    up = R @ np.array(scene["up"])
    return float(np.degrees(np.arccos(np.clip(plane.normal @ up, -1, 1))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[10, 20, 30, 54])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--matchers", nargs="+", default=["auto"],
                    choices=["auto", "exhaustive", "sequential", "overlap"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=None, help="keep artefacts here")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_reconstruct_"))
    n_total = max(args.views)
    header = (f"{'size':>5} {'N_v':>4} {'matcher':>10} {'sfm_s':>7} {'reg':>7} {'points':>7} "
              f"{'reproj':>7} {'plane_deg':>9} {'empty':>6}")
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        out = work / f"synth_{size}"
        make_dataset(out, SynthConfig(seed=args.seed, views=n_total, size=size, distractors=0))
        gt = json.loads((out / "test/ground_truth.json").read_text())
        sid, scene = next(iter(gt["scenes"].items()))
        for n_v in args.views:
            for matcher in args.matchers:
                job = work / f"job_{size}_{n_v}_{matcher}"
                ing = ingest_images(out / "test/query_drone" / sid, job, IngestConfig(n_views=n_v))
                t0 = time.perf_counter()
                try:
                    res = run_sfm(ing.image_dir, job / "sfm", SfMConfig(matcher=matcher),
                                  [p.name for p in ing.images])
                except SfMFailure as exc:
                    print(f"{size:>5} {n_v:>4} {matcher:>10} {time.perf_counter() - t0:>7.1f} "
                          f"FAILED: {exc}")
                    continue
                dt = time.perf_counter() - t0
                xyz, _ = res.points()
                vs = res.views()
                plane = fit_ground_plane(xyz, np.array([v.center for v in vs]),
                                         up_hint=-np.mean([v.viewmat[1, :3] for v in vs], 0))
                fit = fit_virtual_camera(xyz, plane.frame())
                err = _plane_error_deg(res, plane, scene, ing.source_names)
                print(f"{size:>5} {n_v:>4} {res.matcher:>10} {dt:>7.1f} "
                      f"{res.registered:>3}/{res.total:<3} {res.num_points:>7} "
                      f"{res.mean_reproj_error:>7.3f} {err:>9.3f} {fit.empty_fraction:>6.3f}",
                      flush=True)
    print(f"# artefacts in {work}")


if __name__ == "__main__":
    main()
