"""Reading vector layers (GeoPackage, GeoJSON) into shapely geometries and attribute columns.

The writer is :func:`railsight.io.gpkg.write_gpkg`; this is its reading side,
for the stages that read another stage's layers (evaluate, report).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import shapely

from railsight.errors import FormatError, InputError
from railsight.io.gpkg import Layer

__all__ = ["read_layer", "layer_names"]


def layer_names(path: str | os.PathLike[str]) -> list[str]:
    """Names of the layers in a vector file (empty if it cannot be opened)."""
    import pyogrio

    try:
        return [str(row[0]) for row in pyogrio.list_layers(str(path))]
    except Exception:  # pyogrio's DataSourceError and friends: not a vector file
        return []


def read_layer(path: str | os.PathLike[str], layer: str, crs: str | None = None) -> Layer:
    """Read one layer: its geometries (shapely) and every attribute column.

    Parameters
    ----------
    path
        The GeoPackage (or any vector file OGR reads).
    layer
        The layer's name.
    crs
        When given, the layer's CRS must be this one (``EPSG:XXXX``).

    Raises
    ------
    InputError
        The file is missing or unreadable.
    FormatError
        The layer is absent, or its CRS differs from ``crs``.
    """
    import pyogrio
    import pyogrio.raw
    from pyproj import CRS

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    names = layer_names(p)
    if not names:
        raise InputError(f"{p}: not a readable vector file", hint="rerun the stage that wrote it")
    if layer not in names:
        raise FormatError(f"{p}: has no layer {layer!r} (layers: {', '.join(names)})", hint="rerun the stage that wrote it")
    meta, _fids, geoms, fields = pyogrio.raw.read(str(p), layer=layer)
    if crs is not None and meta.get("crs") and not CRS.from_user_input(meta["crs"]).equals(CRS.from_user_input(crs)):
        raise FormatError(f"{p}: layer {layer!r} is in {meta['crs']}, the project in {crs}", hint="rerun the stage that wrote it")
    geometries = list(shapely.from_wkb(geoms)) if geoms is not None else []
    attributes = {str(name): np.asarray(col) for name, col in zip(meta["fields"], fields, strict=True)}
    return Layer(layer, geometries, attributes)
