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

__all__ = ["Layer", "line_layer", "point_layer", "read_layer_names", "write_gpkg"]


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
    """

    name: str
    geometries: Sequence[Any]
    attributes: Mapping[str, ArrayLike] = field(default_factory=dict)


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
        The layers; an empty layer (no geometries) is skipped.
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
