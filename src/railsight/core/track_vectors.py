"""Detected tracks as the plain vector records ``rails.gpkg`` holds (:class:`railsight.core.seams.TrackVectors`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from railsight.core import seams as sm
from railsight.core.track import Defect, Track


def track_vectors(
    tracks: list[Track], deviation_mm: list[NDArray[np.float64]], status: list[NDArray[np.str_]], defects: list[list[Defect]],
) -> sm.TrackVectors:
    """The tracks' rails, centre lines, gauge points and defects as vector records, track ids 0.. in list order.

    Parameters
    ----------
    tracks
        The tracks (world coordinates).
    deviation_mm, status, defects
        Per track: gauge minus nominal at each gauge point, its tolerance class, the stretches out of tolerance.
    """
    out = sm.TrackVectors()
    tabs = []
    for k, trk in enumerate(tracks):
        out.rails += [sm.RailLine(trk.left.centre, k, "left"), sm.RailLine(trk.right.centre, k, "right")]
        out.centerlines.append(sm.CentreLine(trk.centerline, k))
        n = len(trk.chainage_m)
        tabs.append(sm.GaugeTable(
            np.asarray(trk.points, float).reshape(-1, 2), np.full(n, k, np.int64), np.asarray(trk.chainage_m, float),
            np.asarray(trk.gauge_mm, float), np.asarray(deviation_mm[k], float), np.asarray(status[k]).astype(object),
        ))
        out.defects += [sm.DefectLine(d.line, k, d.from_m, d.to_m, d.max_deviation_mm, d.status) for d in defects[k]]
    if tabs:
        out.gauge = sm.GaugeTable(
            *(np.concatenate([getattr(t, f) for t in tabs]) for f in ("xy", "track_id", "chainage_m", "gauge_mm", "deviation_mm", "status"))
        )
    return out
