"""GeoJSON writing for truth and quick-look layers in a projected CRS.

RFC 7946 assumes WGS 84; QGIS and GDAL still honour the legacy ``crs`` member,
which is what a projected truth file needs to open in place.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from railsight.io.atomic import write_text_atomic


def _crs_member(crs: str) -> dict[str, Any]:
    code = crs.split(":")[-1]
    return {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{code}"}}


def write_lines_geojson(
    path: str | os.PathLike[str],
    lines: Sequence[np.ndarray],
    properties: Sequence[Mapping[str, Any]],
    crs: str,
    decimals: int = 4,
) -> Path:
    """Write LineStrings (``(N, 2|3)`` arrays) with their properties as a FeatureCollection."""
    features = []
    for coords, props in zip(lines, properties, strict=True):
        features.append(
            {
                "type": "Feature",
                "properties": dict(props),
                "geometry": {"type": "LineString", "coordinates": np.round(np.asarray(coords), decimals).tolist()},
            }
        )
    doc = {"type": "FeatureCollection", "crs": _crs_member(crs), "features": features}
    return write_text_atomic(path, json.dumps(doc) + "\n")


def read_lines_geojson(path: str | os.PathLike[str]) -> list[tuple[np.ndarray, dict[str, Any]]]:
    """Read the LineStrings of a FeatureCollection as arrays with their properties."""
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    out = []
    for feature in doc.get("features", []):
        geom = feature.get("geometry") or {}
        if geom.get("type") == "LineString":
            out.append((np.asarray(geom["coordinates"], dtype=float), dict(feature.get("properties") or {})))
    return out
