"""GeoPackage vector layers (points, lines) with attributes, written atomically.

All layers of one file are written to a temporary GeoPackage beside the target,
which is then renamed into place, so a reader (QGIS, a later stage) never sees
a half-written file.  Geometries are shapely objects; attributes are columns of
equal length (numpy arrays or lists: numbers, bools, strings).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from railsight.errors import ParameterError
from railsight.io.atomic import atomic_path

__all__ = ["Layer", "line_layer", "point_layer", "read_layer_names", "read_polygons", "write_gpkg"]


@dataclass
class Layer:
    """One vector layer.

    Attributes
    ----------
    name
        Layer name in the GeoPackage.
    geometries
        Shapely geometries, all of one type (Point, LineString ...), 2-D or 3-D.
    attributes
        Column name -> values (one per geometry).
    geometry_type
        OGR geometry type (``"LineString"``, ``"Point"`` ...) of a layer that
        may be empty: an empty layer with a type is written (with its fields),
        one without is skipped.
    """

    name: str
    geometries: Sequence[Any]
    attributes: Mapping[str, ArrayLike] = field(default_factory=dict)
    geometry_type: str | None = None


def point_layer(name: str, e: ArrayLike, n: ArrayLike, h: ArrayLike | None = None,
                attributes: Mapping[str, ArrayLike] | None = None) -> Layer:
    """A layer of points at ``e, n`` (and height ``h``: 3-D points)."""
    e, n = np.asarray(e, float), np.asarray(n, float)
    geoms = shapely.points(e, n) if h is None else shapely.points(e, n, np.asarray(h, float))
    return Layer(name, list(geoms), dict(attributes or {}))


def line_layer(name: str, lines: Sequence[NDArray[np.float64]],
               attributes: Mapping[str, ArrayLike] | None = None) -> Layer:
    """A layer of line strings, each given as an ``(k, 2)`` or ``(k, 3)`` coordinate array (k >= 2)."""
    return Layer(name, [shapely.linestrings(np.asarray(c, float)) for c in lines], dict(attributes or {}))


def _column(name: str, values: ArrayLike, count: int, layer: str) -> NDArray[Any]:
    arr = np.asarray(values)
    if arr.shape != (count,):
        raise ParameterError(f"layer {layer!r}: attribute {name!r} has shape {arr.shape}, expected ({count},)")
    if arr.dtype.kind in "US":
        return arr.astype(object)
    if arr.dtype.kind == "b":
        return arr.astype(np.int8)  # OGR's GeoPackage driver stores booleans as integers anyway
    return arr


def write_gpkg(path: str | os.PathLike[str], layers: Sequence[Layer], crs: str) -> Path:
    """Write layers into one GeoPackage, atomically (an existing file is replaced whole).

    Parameters
    ----------
    path
        Target ``.gpkg``.
    layers
        The layers; an empty layer (no geometries) is written empty when it
        names its ``geometry_type``, else skipped.
    crs
        CRS of all coordinates, e.g. ``EPSG:32636``.

    Returns
    -------
    Path
        The written file.
    """
    import pyogrio
    import pyogrio.raw

    target = Path(path)
    with atomic_path(target) as tmp:
        for layer in layers:
            count = len(layer.geometries)
            if count == 0:
                if layer.geometry_type is None:
                    continue
                names = list(layer.attributes)
                data = [np.asarray(layer.attributes[k]) for k in names]
                data = [a.astype(object) if a.dtype.kind in "US" else a for a in data]
                pyogrio.raw.write(
                    str(tmp), np.array([], dtype=object), data, names, layer=layer.name, driver="GPKG",
                    geometry_type=layer.geometry_type, crs=crs, append=tmp.exists(),
                )
                continue
            types = {g.geom_type for g in layer.geometries}
            if len(types) != 1:
                raise ParameterError(f"layer {layer.name!r} mixes geometry types {sorted(types)}")
            has_z = bool(np.any(shapely.has_z(np.asarray(layer.geometries, dtype=object))))
            wkb = shapely.to_wkb(np.asarray(layer.geometries, dtype=object), output_dimension=3 if has_z else 2)
            names = list(layer.attributes)
            data = [_column(k, layer.attributes[k], count, layer.name) for k in names]
            geom_type = types.pop() + (" Z" if has_z else "")
            pyogrio.raw.write(
                str(tmp), wkb, data, names, layer=layer.name, driver="GPKG",
                geometry_type=geom_type, crs=crs, append=tmp.exists(),
            )
        if not tmp.exists():
            raise ParameterError(f"{target}: nothing to write (all layers empty)")
    return target


def read_layer_names(path: str | os.PathLike[str]) -> list[str]:
    """Names of a GeoPackage's layers (for tests and checks)."""
    import pyogrio
    import pyogrio.raw

    return [str(row[0]) for row in pyogrio.list_layers(str(path))]


def read_polygons(
    path: str | os.PathLike[str], field_name: str = "class"
) -> tuple[list[Any], list[Any], str | None]:
    """Polygons and one attribute of a vector file (GeoPackage, GeoJSON, shapefile ...), e.g. training areas.

    Returns
    -------
    geometries
        Shapely (multi)polygons.
    values
        The ``field_name`` value of each.
    crs
        The file's CRS (``EPSG:XXXX`` or WKT), None when it has none.

    Raises
    ------
    InputError
        Missing or unreadable file.
    FormatError
        No ``field_name`` field, or geometries that are not polygons.
    """
    import pyogrio
    import pyogrio.raw

    from railsight.errors import FormatError, InputError

    target = Path(path)
    if not target.is_file():
        raise InputError(f"{target}: no such file", hint="give a GeoPackage or GeoJSON of training polygons")
    try:
        meta, _, wkb, values = pyogrio.raw.read(str(target))
    except Exception:  # pyogrio raises several kinds for an unreadable file
        raise InputError(f"{target}: not a vector file OGR can read", hint="give a GeoPackage or GeoJSON") from None
    fields = [str(f) for f in meta["fields"]]
    if field_name not in fields:
        raise FormatError(
            f"{target}: no '{field_name}' field (fields: {', '.join(fields) or 'none'})",
            hint="digitise polygons with a 'class' field: track / non-track",
        )
    geoms = list(shapely.from_wkb(wkb)) if wkb is not None else []
    bad = sorted({g.geom_type for g in geoms if g is None or g.geom_type not in ("Polygon", "MultiPolygon")})
    if bad:
        raise FormatError(f"{target}: training areas must be polygons, found {', '.join(bad)}")
    crs = meta.get("crs")
    return geoms, list(values[fields.index(field_name)]), (str(crs) if crs else None)
