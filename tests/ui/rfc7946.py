"""The RFC 7946 rules the GeoJSON output relies on (imported by tests as ``rfc7946``)."""

from __future__ import annotations

import json
import math
from typing import Any

from worker.geojson import ring_area


def check_position(p: Any) -> None:
    assert isinstance(p, list) and len(p) in (2, 3), p
    assert all(isinstance(c, float | int) and math.isfinite(c) for c in p), p
    lon, lat = p[0], p[1]
    assert -180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0, p


def validate_rfc7946(doc: dict[str, Any]) -> None:
    """§3 objects and §3.1 geometries: positions lon/lat in range, closed rings of >= 4
    positions, exterior rings counter-clockwise and holes clockwise (§3.1.6), no crs (§4)."""
    json.dumps(doc, allow_nan=False)  # RFC 8259: no NaN or Infinity
    assert doc["type"] == "FeatureCollection"
    assert "crs" not in doc
    assert isinstance(doc["features"], list)
    for f in doc["features"]:
        assert f["type"] == "Feature"
        assert "properties" in f and (f["properties"] is None or isinstance(f["properties"], dict))
        assert isinstance(f.get("id", ""), str | int)
        g = f["geometry"]
        if g["type"] == "Point":
            check_position(g["coordinates"])
        elif g["type"] == "Polygon":
            rings = g["coordinates"]
            assert rings, "a polygon needs an exterior ring"
            for k, ring in enumerate(rings):
                assert len(ring) >= 4, "§3.1.6: a linear ring has four or more positions"
                for p in ring:
                    check_position(p)
                assert ring[0] == ring[-1], "§3.1.6: a linear ring is closed"
                area = ring_area(ring)
                assert (area > 0) if k == 0 else (area < 0), (k, area)
        else:
            raise AssertionError(f"unexpected geometry {g['type']}")
