"""Find satellite tiles and their geo-reference in the published dataset layouts.

* ``university1652``: ``<root>/gallery_satellite/<id>/<id>.jpg`` (root e.g. University-1652/test)
* ``sues200``:        ``<root>/satellite-view/<id>/0.png``
* ``folder``:         images directly in ``<root>``; the tile id is the file stem

Any layout may come with a CSV ``tile_id,lat,lon,extent_m[,rotation]``: given explicitly, or
found next to the tile folder (``<root>/gallery_satellite.csv``, ``<root>/satellite-view.csv``,
``<root>/tiles.csv``). Tiles without a CSV row are indexed without geo-reference (retrieval-only
benchmarks). Bad rows are reported by row number and skipped; only unusable input is fatal.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from worker.errors import InputError
from worker.images import IMAGE_SUFFIXES, TILE_SUFFIXES, is_image

Layout = Literal["university1652", "sues200", "folder"]
LAYOUTS: tuple[Layout, ...] = ("university1652", "sues200", "folder")
_TILE_DIR = {"university1652": "gallery_satellite", "sues200": "satellite-view"}
_DEFAULT_CSV = {
    "university1652": "gallery_satellite.csv",
    "sues200": "satellite-view.csv",
    "folder": "tiles.csv",
}
REQUIRED_COLUMNS = ("tile_id", "lat", "lon", "extent_m")


class GalleryInputError(InputError):
    """The input as a whole is unusable (missing folder, no tiles, CSV without the columns)."""


@dataclass(frozen=True)
class TileRecord:
    """One gallery tile as read from its folder and CSV; no geo-reference where the CSV has
    none (retrieval-only benchmarks)."""

    tile_id: str
    path: Path  # the tile image
    lat: float | None = None  # centre, WGS84 degrees
    lon: float | None = None
    extent_m: float | None = None  # side on the ground
    rotation: float | None = None  # degrees, see worker.geo.tile_pixel_to_latlon for the sign


@dataclass(frozen=True)
class Issue:
    where: str  # "row 7 of tiles.csv", "0042.jpg"
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass
class GalleryScan:
    root: Path
    layout: Layout
    csv_path: Path | None
    tiles: list[TileRecord] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)

    @property
    def without_geo(self) -> int:
        return sum(t.lat is None for t in self.tiles)


def detect_layout(root: Path) -> tuple[Layout, Path]:
    """The layout of ``root`` and the dataset root it means (``University-1652`` -> ``test``)."""
    root = Path(root)
    if not root.is_dir():
        raise GalleryInputError(f"{root} is not a directory")
    for layout, sub in _TILE_DIR.items():
        if (root / sub).is_dir():
            return layout, root  # type: ignore[return-value]
        if (root / "test" / sub).is_dir():  # the dataset's top folder was given
            return layout, root / "test"  # type: ignore[return-value]
    return "folder", root


def _layout_images(root: Path, layout: Layout) -> tuple[dict[str, Path], list[Issue]]:
    images: dict[str, Path] = {}
    issues: list[Issue] = []
    if layout == "folder":
        for p in sorted(root.iterdir()):
            if p.is_file() and is_image(p, TILE_SUFFIXES):
                if p.stem in images:
                    issues.append(Issue(p.name, f"duplicate tile id {p.stem!r}; skipped"))
                else:
                    images[p.stem] = p
        return images, issues
    base = root / _TILE_DIR[layout]
    if not base.is_dir():
        raise GalleryInputError(f"{root} has no {_TILE_DIR[layout]}/ folder ({layout} layout)")
    for d in sorted(p for p in base.iterdir() if p.is_dir()):
        preferred = (
            [d / f"{d.name}{s}" for s in IMAGE_SUFFIXES]
            if (layout == "university1652")
            else [d / "0.png", d / "0.jpg"]
        )
        found = next((p for p in preferred if p.is_file()), None)
        if found is None:
            others = sorted(p for p in d.iterdir() if is_image(p, TILE_SUFFIXES))
            found = others[0] if len(others) == 1 else None
        if found is None:
            issues.append(Issue(f"{d.name}/", "no tile image in this folder; skipped"))
        else:
            images[d.name] = found
    return images, issues


def _float(value: str, name: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
    value = value.strip()
    if not value:
        return None
    try:
        x = float(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not a number") from None
    if not math.isfinite(x) or not lo <= x <= hi:
        raise ValueError(f"{name}={value} outside [{lo}, {hi}]")
    return x


def read_tile_csv(path: Path) -> tuple[dict[str, dict[str, float | None]], list[Issue]]:
    """Geo-reference per tile id; rows that fail validation become issues (1-based row numbers,
    header = row 1, as a spreadsheet shows them)."""
    rows: dict[str, dict[str, float | None]] = {}
    issues: list[Issue] = []
    try:
        fh = open(path, newline="", encoding="utf-8-sig")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise GalleryInputError(f"cannot read CSV {path}: {exc}") from exc
    with fh:
        reader = csv.DictReader(fh)
        header = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise GalleryInputError(
                f"CSV {path} lacks column(s) {', '.join(missing)}; expected header "
                f"{','.join(REQUIRED_COLUMNS)}[,rotation]"
            )
        reader.fieldnames = header
        for n, row in enumerate(reader, start=2):
            where = f"row {n} of {path.name}"
            try:
                tile_id = (row.get("tile_id") or "").strip()
                if not tile_id:
                    raise ValueError("empty tile_id")
                if None in row:
                    raise ValueError("more fields than columns")
                lat = _float(row["lat"] or "", "lat", -90, 90)
                lon = _float(row["lon"] or "", "lon", -180, 180)
                if (lat is None) != (lon is None):
                    raise ValueError("lat and lon must both be given or both be empty")
                extent = _float(row["extent_m"] or "", "extent_m", 0, math.inf)
                if extent is not None and extent <= 0:
                    raise ValueError("extent_m must be positive")
                rotation = _float(row.get("rotation") or "", "rotation", -360, 360)
                if tile_id in rows:
                    raise ValueError(f"duplicate tile_id {tile_id!r}")
            except ValueError as exc:
                issues.append(Issue(where, f"{exc}; row skipped"))
                continue
            rows[tile_id] = {"lat": lat, "lon": lon, "extent_m": extent, "rotation": rotation}
    return rows, issues


def scan_gallery(
    root: Path | str, layout: Layout | None = None, csv_path: Path | str | None = None
) -> GalleryScan:
    """Tiles under ``root`` with their geo-reference, plus every problem found on the way."""
    root = Path(root)
    if layout is None:
        layout, root = detect_layout(root)
    elif layout not in LAYOUTS:
        raise GalleryInputError(f"unknown layout {layout!r}; one of {', '.join(LAYOUTS)}")
    elif not root.is_dir():
        raise GalleryInputError(f"{root} is not a directory")
    elif (
        layout != "folder"
        and not (root / _TILE_DIR[layout]).is_dir()
        and (root / "test" / _TILE_DIR[layout]).is_dir()
    ):
        root = root / "test"
    images, issues = _layout_images(root, layout)
    if csv_path is None and (root / _DEFAULT_CSV[layout]).is_file():
        csv_path = root / _DEFAULT_CSV[layout]
    csv_path = Path(csv_path) if csv_path is not None else None
    geo: dict[str, dict[str, float | None]] = {}
    if csv_path is not None:
        geo, csv_issues = read_tile_csv(csv_path)
        issues += csv_issues
        for tid in sorted(set(geo) - set(images)):
            issues.append(Issue(csv_path.name, f"tile {tid!r} listed but has no image"))
    if not images:
        raise GalleryInputError(f"no tile images found in {root} ({layout} layout)")
    tiles = [TileRecord(tid, path, **geo.get(tid, {})) for tid, path in images.items()]
    return GalleryScan(root, layout, csv_path, tiles, issues)
