"""``detect/rails.gpkg``: the four layers the detect stage writes (and its merge of chunks), read back, and its quick look.

Layers ``rails`` (``track_id``, ``side``, ``length_m``), ``centerlines``
(``track_id``, ``length_m``), ``gauge`` (points: ``track_id``, ``chainage_m``,
``gauge_mm``, ``deviation_mm``, ``status``) and ``defects`` (``track_id``,
``from_m``, ``to_m``, ``max_deviation_mm``, ``status``), from and to
:class:`railsight.core.seams.TrackVectors`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core import seams as sm
from railsight.errors import InputError, ProjectError
from railsight.io.geotiff import OrthoReader
from railsight.io.gpkg import Layer, line_layer, point_layer, write_gpkg

__all__ = ["line_length", "quicklook", "rails_layers", "read_track_vectors", "write_rails_gpkg"]


def line_length(xy: NDArray[np.float64]) -> float:
    """Length of a polyline in the plane (m, to the millimetre)."""
    return round(float(np.sum(np.hypot(*np.diff(np.asarray(xy, float)[:, :2], axis=0).T))), 3)


def rails_layers(vec: sm.TrackVectors) -> list[Layer]:
    """The four layers of ``rails.gpkg`` (typed, written even when empty)."""

    def lines(name: str, geoms: list[NDArray[np.float64]], attrs: dict[str, Any]) -> Layer:
        typed = {k: np.asarray(v, dtype=object if k in ("side", "status") else (np.int64 if k == "track_id" else np.float64)) for k, v in attrs.items()}
        layer = line_layer(name, geoms, typed)
        layer.geometry_type = "LineString"
        return layer

    g = vec.gauge
    gauge = point_layer(
        "gauge", np.asarray(g.xy[:, 0], float), np.asarray(g.xy[:, 1], float),
        attributes={
            "track_id": np.asarray(g.track_id, np.int64), "chainage_m": np.round(np.asarray(g.chainage_m, float), 3),
            "gauge_mm": np.round(np.asarray(g.gauge_mm, float), 2), "deviation_mm": np.round(np.asarray(g.deviation_mm, float), 2),
            "status": np.asarray(g.status, dtype=object),
        },
    )
    gauge.geometry_type = "Point"
    r, c, d = vec.rails, vec.centerlines, vec.defects
    return [
        lines("rails", [x.coords for x in r], {
            "track_id": [x.track_id for x in r], "side": [x.side for x in r], "length_m": [line_length(x.coords) for x in r],
        }),
        lines("centerlines", [x.coords for x in c], {"track_id": [x.track_id for x in c], "length_m": [line_length(x.coords) for x in c]}),
        gauge,
        lines("defects", [x.coords for x in d], {
            "track_id": [x.track_id for x in d], "from_m": [round(x.from_m, 3) for x in d], "to_m": [round(x.to_m, 3) for x in d],
            "max_deviation_mm": [round(x.max_deviation_mm, 2) for x in d], "status": [x.status for x in d],
        }),
    ]


def write_rails_gpkg(path: Path, vec: sm.TrackVectors, crs: str) -> Path:
    """Write ``vec`` as ``rails.gpkg`` at ``path`` in ``crs`` (atomically); returns the path."""
    return write_gpkg(path, rails_layers(vec), crs)


def quicklook(reader: OrthoReader, vec: sm.TrackVectors, max_side: int = 1600) -> bytes:
    """PNG bytes of the decimated ortho with rails (left red, right blue), centre lines and defects drawn."""
    rgb, valid, scale = reader.read_overview(max_side)
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    img[~valid] = (40, 40, 40)
    inv = ~reader.info.transform

    def px(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        xy = np.asarray(xy, float)
        cols = inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c
        rows = inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f
        # Overview pixel centres: full-resolution edges / scale, minus half a pixel; cv2's 4 fractional bits.
        return (np.stack([cols / scale - 0.5, rows / scale - 0.5], axis=1) * 16).round().astype(np.int32)

    thick = max(1, round(min(img.shape[:2]) / 400))
    for rail in vec.rails:
        colour = (40, 40, 235) if rail.side == "left" else (235, 90, 40)
        cv2.polylines(img, [px(rail.coords)], False, colour, thick, cv2.LINE_AA, shift=4)
    for cl in vec.centerlines:
        cv2.polylines(img, [px(cl.coords)], False, (40, 220, 240), max(1, thick // 2), cv2.LINE_AA, shift=4)
    for d in vec.defects:
        cv2.polylines(img, [px(d.coords)], False, (220, 40, 220), 3 * thick, cv2.LINE_AA, shift=4)
    ok, data = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV always encodes PNG
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def read_track_vectors(path: Path, crs: str) -> sm.TrackVectors:
    """One chunk's ``rails.gpkg`` as vector records (no ``rails`` layer: the chunk found nothing).

    Raises
    ------
    ProjectError
        No such file (the chunk's detect did not run).
    InputError, FormatError
        An unreadable file, another CRS, or a layer without its fields.
    """
    from railsight.io.layers import layer_names, read_layer

    if not path.is_file():
        raise ProjectError(f"{path}: no detection for this chunk", hint="run detect on every chunk before merging")
    names = layer_names(path)
    if not names:
        read_layer(path, "rails", crs)  # raises the reader's own message for an unreadable file
    if "rails" not in names:
        return sm.TrackVectors()

    def layer(name: str, fields: tuple[str, ...]) -> tuple[list[Any], dict[str, NDArray[Any]]]:
        if name not in names:
            return [], {}
        lay = read_layer(path, name, crs)
        missing = [f for f in fields if f not in lay.attributes]
        if missing:
            raise InputError(f"{path}: layer {name!r} lacks field(s) {', '.join(missing)}", hint="rerun detect on this chunk")
        return list(lay.geometries), {k: np.asarray(v) for k, v in lay.attributes.items()}

    def parts(geom: Any) -> list[NDArray[np.float64]]:
        import shapely

        return [shapely.get_coordinates(p) for p in shapely.get_parts(geom) if p is not None and not p.is_empty and len(p.coords) >= 2]

    out = sm.TrackVectors()
    geoms, at = layer("rails", ("track_id", "side"))
    for g, t, side in zip(geoms, at.get("track_id", []), at.get("side", []), strict=True):
        out.rails += [sm.RailLine(xy, int(t), str(side)) for xy in parts(g)]
    geoms, at = layer("centerlines", ("track_id",))
    for g, t in zip(geoms, at.get("track_id", []), strict=True):
        out.centerlines += [sm.CentreLine(xy, int(t)) for xy in parts(g)]
    geoms, at = layer("gauge", ("track_id", "chainage_m", "gauge_mm", "deviation_mm", "status"))
    if geoms:
        import shapely

        out.gauge = sm.GaugeTable(
            shapely.get_coordinates(np.asarray(geoms, dtype=object)).reshape(-1, 2), at["track_id"].astype(np.int64),
            at["chainage_m"].astype(float), at["gauge_mm"].astype(float), at["deviation_mm"].astype(float),
            at["status"].astype(object),
        )
    return out
