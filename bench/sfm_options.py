"""Registered views per scene under COLMAP's defaults and the project's SfM options.

    python bench/sfm_options.py /tmp/suite/dev/merged/test/query_drone/sparse-small.201_0002 ...

The scene folders are any drone-image folders, e.g. the benchmark suite's (``python
bench/modes.py --suite --seed-set dev`` builds them under ``OUT/dev/merged/test/query_drone``).
Prints registered / total, 3-D points, reprojection error and seconds for each option set.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from worker.sfm import SfMConfig, SfMFailure, run_sfm

# COLMAP's own values for the options SfMConfig sets (pycolmap 4.2.1).
COLMAP = SfMConfig(
    sift_peak_threshold=0.02 / 3,
    guided_matching="never",
    init_min_num_inliers=100,
    init_min_tri_angle_deg=16.0,
    abs_pose_min_num_inliers=30,
    min_num_matches=15,
)
VARIANTS = {
    "colmap": COLMAP,
    "mapper": replace(COLMAP, init_min_num_inliers=50, init_min_tri_angle_deg=8.0,
                      abs_pose_min_num_inliers=15, min_num_matches=10),  # fmt: skip
    "default": SfMConfig(),
    # Feature budget and guided matching at larger images (issue: a full query in 30 s): the
    # exhaustive CPU matcher's cost grows with the square of the features per image.
    "f8192-noguided": SfMConfig(max_num_features=8192, guided_matching="never"),
    "always-guided": SfMConfig(guided_matching="always"),
    "f4096": SfMConfig(max_num_features=4096, guided_matching="always"),
    "f4096-noguided": SfMConfig(max_num_features=4096, guided_matching="never"),
    "f2048": SfMConfig(max_num_features=2048, guided_matching="always"),
    "f2048-noguided": SfMConfig(max_num_features=2048, guided_matching="never"),
    "f1024": SfMConfig(max_num_features=1024, guided_matching="always"),
    # SIFT on the images upsampled 2x (COLMAP's first octave -1) or at their own size (0).
    "upsampled": SfMConfig(sift="colmap"),
    "native": SfMConfig(sift="colmap-native"),
    "upsampled-f4096": SfMConfig(sift="colmap", max_num_features=4096),
    "upsampled-f2048": SfMConfig(sift="colmap", max_num_features=2048),
    "native-peak0015": SfMConfig(sift="colmap-native", sift_peak_threshold=0.0015),
    "opencv": SfMConfig(sift="opencv"),
    "orient1": SfMConfig(sift_max_orientations=1),
    # the defaults before stop 39: two orientations per keypoint, COLMAP's global BA ratio
    "orient2-ba1.1": SfMConfig(sift_max_orientations=2, ba_global_ratio=1.1),
    # Which pairs are matched: all, the sequence's neighbours, or those a coarse match of each
    # image's largest features predicts to overlap (worker/sfm_pairs.py), with k partners each.
    "exhaustive": SfMConfig(matcher="exhaustive"),
    "sequential": SfMConfig(matcher="sequential"),
    "overlap": SfMConfig(matcher="overlap"),
    "overlap-k6": SfMConfig(matcher="overlap", overlap_neighbors=6),
    "overlap-k10": SfMConfig(matcher="overlap", overlap_neighbors=10),
    "overlap-k14": SfMConfig(matcher="overlap", overlap_neighbors=14),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", type=Path, nargs="+")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args()
    print("| scene | " + " | ".join(args.variants) + " |")
    print("| --- |" + " --- |" * len(args.variants))
    for scene in args.scenes:
        cells = []
        for name in args.variants:
            work = Path(tempfile.mkdtemp(prefix="sfm-bench-"))
            t = time.perf_counter()
            try:
                r = run_sfm(scene, work, VARIANTS[name])
                cell = (f"{r.registered}/{r.total}, {r.num_points} pts, "
                        f"{r.mean_reproj_error:.2f} px, {r.matcher}")
            except SfMFailure as exc:
                cell = f"failed: {exc}"
            finally:
                shutil.rmtree(work, ignore_errors=True)
            cells.append(f"{cell} ({time.perf_counter() - t:.0f} s)")
        print(f"| {scene.name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
