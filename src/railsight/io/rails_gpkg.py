"""``rails.gpkg``: the rails, centre lines, gauge points and defects of a detection, as four typed layers.

Written by the ``detect`` stage and by the merge of a chunked run alike, so
both files have the same layers, fields and types (see the stage's module
docstring for their contents).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.core.seams import TrackVectors
from railsight.io.gpkg import Layer, line_layer, point_layer, write_gpkg

__all__ = ["line_length", "rails_layers", "write_rails_gpkg"]


def line_length(xy: NDArray[np.float64]) -> float:
    """Length of a polyline (its first two columns), rounded to the millimetre."""
    return round(float(np.sum(np.hypot(*np.diff(np.asarray(xy, float)[:, :2], axis=0).T))), 3)


def rails_layers(vec: TrackVectors) -> list[Layer]:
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


def write_rails_gpkg(path: Path, vec: TrackVectors, crs: str) -> Path:
    """Write ``vec`` as ``rails.gpkg`` at ``path`` in ``crs`` (atomically); returns the path."""
    return write_gpkg(path, rails_layers(vec), crs)
