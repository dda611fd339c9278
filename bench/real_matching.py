"""Why a render that looks like its tile verifies few inliers: matching variants on real scenes.

Works on the output folder of ``bench/real_scenes.py`` (its gallery and the reconstructions and
splats it trained): for each scene, the T=0 views (splat renders and ground mosaics at several
extent factors) are matched against the true tile and the drone images' top-N retrieved tiles
with each variant of the matcher, and the true tile's inliers are printed beside the best wrong
tile's. Nothing is retrained; one variant of 100 tiles takes tens of seconds.

    python bench/real_matching.py --out /tmp/u1652/run [--scenes 1516] \\
        [--variant NAME='{"size": 512, "factors": [0.5, 1], "matching": {"ratio": 0.9}}']

A variant's keys: ``size`` (render and tile side, px), ``factors`` (extent factors of T_0),
``views`` (``splat``, ``mosaic`` on the plane, ``ortho`` on the splats' surface), ``matching``
(MatchingConfig fields). ``--pictures`` saves the best true-tile match of each variant as a
PNG under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

BASE = {"size": 384, "factors": [1.0, 1.5, 2.0, 3.0, 4.0], "views": ["splat", "mosaic"],
        "matching": {}}
VARIANTS: dict[str, dict[str, Any]] = {"defaults": {}}


def _views(record: Any, model: Any, variant: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    from worker.localize.adapters import SplatRenderer
    from worker.localize.steps import ground_mosaic

    size = variant["size"]
    out = []
    renderers = {"splat": SplatRenderer(model, size)}
    if "mosaic" in variant["views"]:
        renderers["mosaic"] = ground_mosaic(record, size)
    if "ortho" in variant["views"]:
        from worker.surface import SplatSurface

        renderers["ortho"] = ground_mosaic(record, size, SplatSurface(model, record.camera.frame))
    cam0 = record.camera
    for kind in variant["views"]:
        for f in variant["factors"]:
            cam = replace(cam0, extent_w=cam0.extent_w * f, extent_h=cam0.extent_h * f)
            out.append((f"{kind}x{f:g}", cam, renderers[kind].render(cam)))
    return out


def evaluate_variant(record: Any, model: Any, tiles: Any, candidates: list[str],
                     true_tile: str, variant: dict[str, Any]) -> dict[str, Any]:
    from worker.localize.matching_verification import (
        extract_local_features,
        match_features,
        match_views_pooled,
    )
    from worker.pipeline import PipelineConfig

    mcfg = replace(PipelineConfig.from_options({}).refinement().matching, **variant["matching"])
    t0 = time.perf_counter()
    views = [(name, cam, r, extract_local_features(r.image, r.mask, mcfg))
             for name, cam, r in _views(record, model, variant)]
    t_views = time.perf_counter() - t0
    best: dict[str, tuple[int, str, Any]] = {}
    size = variant["size"]
    for tid in candidates:
        tf = extract_local_features(tiles.tile_image(tid, size), None, mcfg, tile=True)
        if mcfg.pool_views:  # one ground alignment over every view, as verification does
            p = match_views_pooled([(vf, cam.pixel_to_plane_affine(size, size))
                                    for _, cam, _, vf in views], tf, mcfg)
            best[tid] = (p.result.inliers, views[p.view][0], (views[p.view][2], p.result))
            continue
        for name, _cam, r, vf in views:
            m = match_features(vf, tf, mcfg)
            if tid not in best or m.inliers > best[tid][0]:
                best[tid] = (m.inliers, name, (r, m))
    wrong = sorted(((n, t, v) for t, (n, v, _) in best.items() if t != true_tile), reverse=True)
    true_n, true_view, true_match = best.get(true_tile, (0, "-", None))
    return {
        "true": true_n, "true_view": true_view,
        "wrong": wrong[0][0] if wrong else 0,
        "wrong_tile": wrong[0][1] if wrong else None, "wrong_view": wrong[0][2] if wrong else "-",
        "second_wrong": wrong[1][0] if len(wrong) > 1 else 0,
        "render_s": round(t_views, 1), "seconds": round(time.perf_counter() - t0, 1),
        "_true_match": true_match, "_config": mcfg,
    }


def _candidates(record: Any, gallery: Any, extractor: Any, n: int, true_tile: str) -> list[str]:
    from worker.localize.run import read_rgb
    from worker.localize.steps import unit

    feats = extractor.extract([read_rgb(v.path) for v in record.views])
    hits = gallery.search(unit(feats.mean(axis=0))[None], n)[0]
    ids = [h.tile_id for h in hits]
    return ids if true_tile in ids else [true_tile, *ids[: n - 1]]


def _save_picture(path: Path, tiles: Any, true_tile: str, size: int, match: Any,
                  config: Any) -> None:
    import cv2

    from worker.localize.match_picture import match_picture

    if match is None:
        return
    render, _m = match
    picture, _pairs = match_picture(render.image, tiles.tile_image(true_tile, size), render.mask,
                                    config, true_tile)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), picture[..., ::-1])


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="a bench/real_scenes.py --out")
    ap.add_argument("--scenes", nargs="*")
    ap.add_argument("--views", type=int, default=50, help="the work folder v<views>")
    ap.add_argument("--candidates", type=int, default=100)
    ap.add_argument("--variant", action="append", default=[], help="NAME={json}")
    ap.add_argument("--only", nargs="*", help="variants to run (default: all)")
    ap.add_argument("--pictures", action="store_true")
    return ap


def main() -> None:
    args = _parser().parse_args()
    from service.config import Settings
    from service.jobs.gallery import open_gallery
    from worker.pipeline import GalleryTiles
    from worker.scene import SPLATS_RELPATH, SceneRecord
    from worker.splat.model import GaussianModel

    gallery = open_gallery(Settings(data_dir=args.out / "data"))
    extractor = gallery.load_extractor()
    tiles = GalleryTiles(gallery)
    variants = dict(VARIANTS)
    for spec in args.variant:
        name, _, js = spec.partition("=")
        variants[name] = json.loads(js)
    if args.only:
        variants = {k: v for k, v in variants.items() if k in args.only}
    work = args.out / "work"
    scenes = args.scenes or sorted(p.name for p in work.iterdir())
    print("| scene | variant | true (view) | best wrong (tile, view) | 2nd wrong | ratio | s |")
    print("| --- | --- | --- | --- | --- | --- | --- |", flush=True)
    for sid in scenes:
        recon = work / sid / f"v{args.views}" / "recon"
        record = SceneRecord.load(recon)
        model = GaussianModel.load_ply(recon / SPLATS_RELPATH)
        cands = _candidates(record, gallery, extractor, args.candidates, sid)
        for name, v in variants.items():
            variant = {**BASE, **v, "matching": {**BASE["matching"], **v.get("matching", {})}}
            r = evaluate_variant(record, model, tiles, cands, sid, variant)
            ratio = r["true"] / max(r["wrong"], 1)
            print(f"| {sid} | {name} | {r['true']} ({r['true_view']}) | {r['wrong']} "
                  f"({r['wrong_tile']}, {r['wrong_view']}) | {r['second_wrong']} | {ratio:.1f} "
                  f"| {r['seconds']} |", flush=True)
            if args.pictures:
                _save_picture(args.out / "pictures" / f"{sid}_{name}.png", tiles, sid,
                              variant["size"], r["_true_match"], r["_config"])


if __name__ == "__main__":
    main()
