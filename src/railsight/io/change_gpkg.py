"""``compare``'s files: a campaign's ``rails.gpkg`` read for comparing, and ``change.gpkg`` written.

``change.gpkg`` (CRS of the campaigns) has the layers

* ``stations``: a Point every ``step_m`` on the old centre line: ``track_id`` (old), ``new_track_id``,
  ``chainage_m`` (old), and in mm, new minus old: ``lateral_left_mm``, ``lateral_right_mm``,
  ``lateral_centre_mm`` (+ to the left of increasing chainage), ``vertical_left_mm``, ``vertical_right_mm``,
  ``vertical_centre_mm`` (+ up; NaN without a ``geometry`` layer in both), ``gauge_old_mm``, ``gauge_new_mm``,
  ``gauge_change_mm``, ``cant_old_mm``, ``cant_new_mm``, ``cant_change_mm``;
* ``tracks``: LineString per matched stretch: ``track_id``, ``new_track_id``, ``from_m``, ``to_m``,
  ``overlap_m``, ``reversed`` (the new campaign runs the other way);
* ``changes``: LineString per stretch over the threshold: ``track_id``, ``parameter`` (a station field),
  ``from_m``, ``to_m``, ``peak_mm``;
* ``defects``: LineString per defect: ``track_id``, ``new_track_id``, ``parameter``, ``change`` (``new``,
  ``grown``, ``unchanged``, ``reduced``, ``gone``, ``not_covered``), ``from_m``, ``to_m``, ``old_max_mm``,
  ``new_max_mm``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.core import compare as cc
from railsight.core.seams import DefectLine
from railsight.errors import InputError
from railsight.io.gpkg import Layer, line_layer, point_layer, write_gpkg

__all__ = ["STATION_FIELDS", "change_layers", "file_crs", "read_campaign", "write_change_gpkg"]

#: The ``stations`` layer's value fields, in their order.
STATION_FIELDS: tuple[str, ...] = (
    "lateral_left_mm", "lateral_right_mm", "lateral_centre_mm",
    "vertical_left_mm", "vertical_right_mm", "vertical_centre_mm",
    "gauge_old_mm", "gauge_new_mm", "gauge_change_mm",
    "cant_old_mm", "cant_new_mm", "cant_change_mm",
)


def file_crs(path: str | os.PathLike[str]) -> str | None:
    """The CRS of a GeoPackage's ``centerlines`` layer (as ``EPSG:XXXX`` where it has a code), or None."""
    import pyogrio
    from pyproj import CRS

    info = pyogrio.read_info(str(path), layer="centerlines")
    if not info.get("crs"):
        return None
    crs = CRS.from_user_input(info["crs"])
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else crs.to_string()


def _parts(geom: Any) -> list[NDArray[np.float64]]:
    import shapely

    if geom is None:
        return []
    return [shapely.get_coordinates(p) for p in shapely.get_parts(geom) if not p.is_empty and len(p.coords) >= 2]


def read_campaign(path: str | os.PathLike[str]) -> tuple[cc.Campaign, str | None]:
    """A campaign's ``rails.gpkg`` as :class:`railsight.core.compare.Campaign`, and its CRS.

    The ``geometry`` layer is optional (``Campaign.geometry`` None without it); so is the ``defects`` layer's
    ``parameter`` field (every defect is then a ``gauge`` defect).

    Raises
    ------
    InputError
        The file is missing, unreadable, has no ``centerlines`` layer, or a layer lacks its fields.
    """
    import shapely

    from railsight.io.layers import layer_names, read_layer

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file", hint="run 'railsight detect' on that campaign first")
    names = layer_names(p)
    if "centerlines" not in names:
        raise InputError(f"{p}: no 'centerlines' layer (not a railsight rails.gpkg)", hint="run 'railsight detect' on that campaign")

    def layer(name: str, fields: tuple[str, ...]) -> tuple[list[Any], dict[str, NDArray[Any]]] | None:
        if name not in names:
            return None
        lay = read_layer(p, name)
        missing = [f for f in fields if f not in lay.attributes]
        if missing:
            raise InputError(f"{p}: layer {name!r} lacks field(s) {', '.join(missing)}", hint="rerun 'railsight detect' on that campaign")
        return list(lay.geometries), {k: np.asarray(v) for k, v in lay.attributes.items()}

    camp = cc.Campaign()
    got = layer("centerlines", ("track_id",))
    assert got is not None
    for g, t in zip(got[0], got[1]["track_id"], strict=True):
        camp.centerlines += [(int(t), xy) for xy in _parts(g)]
    got = layer("rails", ("track_id", "side"))
    if got is not None:
        for g, t, side in zip(got[0], got[1]["track_id"], got[1]["side"], strict=True):
            camp.rails += [(int(t), str(side), xy) for xy in _parts(g)]

    def points(geoms: list[Any], a: dict[str, NDArray[Any]], cols: tuple[str, ...]) -> cc.PointSamples:
        xy = shapely.get_coordinates(np.asarray(geoms, dtype=object))[:, :2] if geoms else np.zeros((0, 2))
        return cc.PointSamples(xy.reshape(-1, 2), a["track_id"].astype(np.int64), {k: a[k].astype(float) for k in cols})

    got = layer("gauge", ("track_id", "chainage_m", "gauge_mm"))
    if got is not None:
        camp.gauge = points(*got, ("chainage_m", "gauge_mm"))
    got = layer("geometry", ("track_id", "chainage_m", "z_left_m", "z_right_m", "cross_level_mm"))
    if got is not None:
        camp.geometry = points(*got, ("chainage_m", "z_left_m", "z_right_m", "cross_level_mm"))
    got = layer("defects", ("track_id", "from_m", "to_m", "max_deviation_mm", "status"))
    if got is not None:
        geoms, a = got
        par = a.get("parameter", np.full(len(geoms), "gauge", dtype=object))
        for i, g in enumerate(geoms):
            parts = _parts(g)
            coords = np.vstack(parts) if parts else np.zeros((0, 2))
            camp.defects.append(DefectLine(coords, int(a["track_id"][i]), float(a["from_m"][i]), float(a["to_m"][i]),
                                            float(a["max_deviation_mm"][i]), str(a["status"][i]), str(par[i] or "gauge")))
    return camp, file_crs(p)


def _r(v: Any, nd: int = 2) -> NDArray[np.float64]:
    return np.round(np.asarray(v, float), nd)


def change_layers(res: cc.CompareResult) -> list[Layer]:
    """The four layers of ``change.gpkg`` (typed, written even when empty)."""
    st = res.stations
    stations = point_layer("stations", st.xy[:, 0], st.xy[:, 1], attributes={
        "track_id": st.track_id.astype(np.int64), "new_track_id": st.new_track_id.astype(np.int64),
        "chainage_m": _r(st.chainage_m, 3), **{k: _r(st.values[k]) for k in STATION_FIELDS},
    })
    stations.geometry_type = "Point"

    def lines(name: str, geoms: list[NDArray[np.float64]], attrs: dict[str, list[Any]], text: tuple[str, ...]) -> Layer:
        typed = {k: np.asarray(v, dtype=object if k in text else (np.int64 if k.endswith("track_id") or k == "reversed" else np.float64))
                 for k, v in attrs.items()}
        lay = line_layer(name, [g if len(g) >= 2 else np.vstack([g, g]) for g in geoms], typed)
        lay.geometry_type = "LineString"
        return lay

    m, c, d = res.matches, res.stretches, res.defects
    return [
        stations,
        lines("tracks", [x.coords for x in m], {
            "track_id": [x.old_track for x in m], "new_track_id": [x.new_track for x in m], "from_m": [round(x.from_m, 3) for x in m],
            "to_m": [round(x.to_m, 3) for x in m], "overlap_m": [round(x.overlap_m, 3) for x in m], "reversed": [int(x.reversed) for x in m],
        }, ()),
        lines("changes", [x.coords for x in c], {
            "track_id": [x.track_id for x in c], "parameter": [x.parameter for x in c], "from_m": [round(x.from_m, 3) for x in c],
            "to_m": [round(x.to_m, 3) for x in c], "peak_mm": [round(x.peak_mm, 2) for x in c],
        }, ("parameter",)),
        lines("defects", [x.coords[:, :2] for x in d], {
            "track_id": [x.track_id for x in d], "new_track_id": [x.new_track_id for x in d], "parameter": [x.parameter for x in d],
            "change": [x.change for x in d], "from_m": [round(x.from_m, 3) for x in d], "to_m": [round(x.to_m, 3) for x in d],
            "old_max_mm": [round(x.old_max_mm, 2) for x in d], "new_max_mm": [round(x.new_max_mm, 2) for x in d],
        }, ("parameter", "change")),
    ]


def write_change_gpkg(path: str | os.PathLike[str], res: cc.CompareResult, crs: str) -> Path:
    """Write ``change.gpkg`` at ``path`` in ``crs`` (atomically); returns the path."""
    return write_gpkg(path, change_layers(res), crs)
