"""Benchmark layouts as our users have them on disk: University-1652 and SUES-200.

University-1652 (drone → satellite):  <root>/test/query_drone/<id>/image-NN.jpeg (54 per scene),
<root>/test/gallery_satellite/<id>/<id>.jpg (701 true tiles + distractors); ``root`` may also
be the ``test`` folder itself. SUES-200: <root>/drone-view/<id>/<height>/<n>.jpg (50 per height,
heights 150/200/250/300 m), <root>/satellite-view/<id>/0.png. Our synthetic generator writes the
University-1652 layout, plus ``gallery_satellite.csv`` and ``ground_truth.json`` beside it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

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


def _not_standard(name: str) -> Any:
    raise ValueError(f"{name} is not standard JSON")


def _load_truth(folder: Path) -> dict[str, Any]:
    """Scene id -> record of ``ground_truth.json`` (``{"scenes": {...}}`` or the bare object).
    Standard JSON only: the records are stored in SQL, whose JSON has no NaN or Infinity."""
    gt = folder / "ground_truth.json"
    if not gt.is_file():
        return {}
    try:
        data = json.loads(gt.read_bytes(), parse_constant=_not_standard)
    except (ValueError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{gt.name} is not valid JSON: {exc}") from exc
    scenes = data.get("scenes", data) if isinstance(data, dict) else data
    if not isinstance(scenes, dict):
        raise DatasetError(f"{gt.name} must be an object of scene records (bare or under "
                           f"\"scenes\"), not {type(scenes).__name__}")
    return {str(k): v for k, v in scenes.items()}


def _in_range(value: Any, lo: float, hi: float) -> bool:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return lo <= float(value) <= hi  # NaN compares False; a 400-digit int overflows
    except OverflowError:
        return False


def _scene_truth(record: Any, scene_id: str) -> dict[str, Any]:
    """A scene's ground truth, checked where the evaluation reads it (its true tile, its
    coordinates), so that a bad record fails the plan with its reason, not a scene's scoring
    after its localization has run."""
    where = f"ground_truth.json, scene {scene_id!r}"
    if not isinstance(record, dict):
        raise DatasetError(f"{where}: a record must be an object, got {record!r:.80}")
    t = dict(record)
    if "target_latlon" in t:  # our synthetic ground truth
        latlon = t["target_latlon"]
        if not isinstance(latlon, list) or len(latlon) != 2:
            raise DatasetError(f"{where}: target_latlon must be [lat, lon], got {latlon!r:.80}")
        t["lat"], t["lon"] = latlon
    for key, lo, hi in (("lat", -90.0, 90.0), ("lon", -180.0, 180.0)):
        if key in t and not _in_range(t[key], lo, hi):
            raise DatasetError(f"{where}: {key} must be a number in {lo:g}..{hi:g}, got "
                               f"{t[key]!r:.80}")
    tile = t.get("tile_id", scene_id)
    if isinstance(tile, bool) or not isinstance(tile, str | int) or not str(tile):
        raise DatasetError(f"{where}: tile_id must be a non-empty name, got {tile!r:.80}")
    return t


def _scene_dirs(folder: Path) -> list[Path]:
    """The scene folders, by name; a name that is not UTF-8 (raw bytes on disk) is refused
    with its bytes: it cannot be stored as a scene id, nor shown."""
    dirs = sorted(p for p in folder.iterdir() if p.is_dir())
    for d in dirs:
        try:
            d.name.encode("utf-8")
        except UnicodeEncodeError:
            raise DatasetError(f"{folder}: scene folder {os.fsencode(d.name)!r} is not named "
                               "in UTF-8; rename it") from None
    return dirs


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
        for d in _scene_dirs(q):
            imgs = _images_in(d)
            if imgs:
                t = _scene_truth(truth.get(d.name, {}), d.name)
                scenes.append(Scene(d.name, imgs, str(t.get("tile_id", d.name)), t))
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
        for d in _scene_dirs(dv):
            h = d / str(height)
            if h.is_dir() and (imgs := _images_in(h)):
                scenes.append(Scene(d.name, imgs, d.name, {"height": height}))
        return Dataset(layout, root, sv, tuple(scenes))
    raise DatasetError(f"unknown layout {layout!r}; expected university1652 or sues200")
