"""Benchmark layouts as our users have them on disk: University-1652 and SUES-200.

University-1652 (drone → satellite):  <root>/test/query_drone/<id>/image-NN.jpeg (54 per scene),
<root>/test/gallery_satellite/<id>/<id>.jpg (701 true tiles + distractors); ``root`` may also
be the ``test`` folder itself. SUES-200: <root>/drone-view/<id>/<height>/<n>.jpg (50 per height,
heights 150/200/250/300 m), <root>/satellite-view/<id>/0.png. Our synthetic generator writes the
University-1652 layout, plus ``gallery_satellite.csv`` and ``ground_truth.json`` beside it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from worker.errors import InputError
from worker.images import image_files
from worker.ingest import natural_key

Layout = Literal["university1652", "sues200"]
SUES_HEIGHTS = (150, 200, 250, 300)


class DatasetError(InputError):
    """The folder is not in the layout asked for; the message says what was expected."""


@dataclass(frozen=True)
class Scene:
    scene_id: str
    images: tuple[Path, ...]
    true_tile: str
    truth: dict = field(default_factory=dict, compare=False)  # e.g. lat/lon when known


@dataclass(frozen=True)
class Dataset:
    layout: Layout
    root: Path
    gallery_dir: Path  # folder of tile folders, for `geoloc index-gallery`
    scenes: tuple[Scene, ...]


def _images_in(folder: Path) -> tuple[Path, ...]:
    return tuple(sorted(image_files(folder), key=lambda p: natural_key(p.name)))


def _load_truth(folder: Path) -> dict[str, dict]:
    gt = folder / "ground_truth.json"
    if not gt.is_file():
        return {}
    try:
        data = json.loads(gt.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{gt.name} is not valid JSON: {exc}") from exc
    scenes = data.get("scenes", data) if isinstance(data, dict) else {}
    return {str(k): v for k, v in scenes.items()} if isinstance(scenes, dict) else {}


def open_dataset(root: Path | str, layout: Layout, height: int | None = None) -> Dataset:
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a directory")
    if layout == "university1652":
        base = root / "test" if (root / "test" / "query_drone").is_dir() else root
        q, g = base / "query_drone", base / "gallery_satellite"
        if not q.is_dir() or not g.is_dir():
            raise DatasetError(
                f"{root}: expected University-1652 folders test/query_drone/ and "
                "test/gallery_satellite/ (or query_drone/ and gallery_satellite/ directly)"
            )
        truth = _load_truth(base)
        scenes = []
        for d in sorted(p for p in q.iterdir() if p.is_dir()):
            imgs = _images_in(d)
            if imgs:
                t = dict(truth.get(d.name, {}))
                if "target_latlon" in t:  # our synthetic ground truth
                    t["lat"], t["lon"] = t["target_latlon"]
                true_tile = str(t.get("tile_id", d.name))
                scenes.append(Scene(d.name, imgs, true_tile, t))
        return Dataset(layout, base, g, tuple(scenes))
    if layout == "sues200":
        if height is None:
            height = 300
        if height not in SUES_HEIGHTS:
            raise DatasetError(f"SUES-200 heights are {SUES_HEIGHTS}, got {height}")
        dv, sv = root / "drone-view", root / "satellite-view"
        if not dv.is_dir() or not sv.is_dir():
            raise DatasetError(f"{root}: expected SUES-200 folders drone-view/ and satellite-view/")
        scenes = []
        for d in sorted(p for p in dv.iterdir() if p.is_dir()):
            h = d / str(height)
            if h.is_dir() and (imgs := _images_in(h)):
                scenes.append(Scene(d.name, imgs, d.name, {"height": height}))
        return Dataset(layout, root, sv, tuple(scenes))
    raise DatasetError(f"unknown layout {layout!r}; expected university1652 or sues200")
