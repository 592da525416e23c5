"""Accuracy measures of a mapped track: check points, rails, gauge, completeness.

Pure functions on arrays and shapely geometries (no files).  Distances are
horizontal (planimetric) unless said otherwise: the rails come from an
orthophoto, so their position in plan is what is measured.

Conventions
-----------
* Residuals are *measured minus reference* (model minus survey, detected
  minus truth).
* The signed lateral offset of a point from a rail is positive towards the
  inside of the track (towards the rail's partner), so a running-edge point
  lies at about ``+head_width / 2`` from a rail-head centre line.
* Completeness and correctness follow Heipke et al. (1997): the share of the
  reference length within a buffer of the detection, and the share of the
  detected length within a buffer of the reference.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray
from shapely.geometry import LineString, MultiLineString
from shapely.geometry.base import BaseGeometry

from railsight.errors import ParameterError

__all__ = [
    "GaugePair",
    "PointStats",
    "RailMatch",
    "as_line",
    "clip_lines",
    "corridor",
    "coverage",
    "gauge_from_rail_points",
    "match_points_to_rails",
    "nearest_values",
    "order_by_id",
    "point_stats",
    "rms",
    "rms_3d",
    "sample_polyline",
    "truth_gauge_at",
]


def rms(values: ArrayLike) -> float | None:
    """Root mean square of the finite values, None if there are none."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if v.size else None


@dataclass(frozen=True)
class PointStats:
    """RMSE of 3-D residuals per axis, in plan and in space (metres).

    ``rmse_3d_m`` is the RMSE of the residual vectors' lengths, the figure
    the reconstruct stage reports as ``checkpoint_rmse_m``.
    """

    n: int
    rmse_e_m: float
    rmse_n_m: float
    rmse_h_m: float
    rmse_planimetric_m: float
    rmse_3d_m: float
    mean_e_m: float
    mean_n_m: float
    mean_h_m: float
    max_3d_m: float

    def as_dict(self) -> dict[str, Any]:
        """The figures as a JSON-ready mapping."""
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def point_stats(residuals: ArrayLike) -> PointStats | None:
    """Statistics of ``(N, 3)`` residuals ``dE, dN, dh``; None when there are none.

    Parameters
    ----------
    residuals
        Rows of ``dE, dN, dh`` (metres); rows with a non-finite value are dropped.
    """
    d = np.asarray(residuals, dtype=np.float64).reshape(-1, 3)
    d = d[np.all(np.isfinite(d), axis=1)]
    if not len(d):
        return None
    sq = d * d
    return PointStats(
        n=len(d),
        rmse_e_m=float(np.sqrt(sq[:, 0].mean())),
        rmse_n_m=float(np.sqrt(sq[:, 1].mean())),
        rmse_h_m=float(np.sqrt(sq[:, 2].mean())),
        rmse_planimetric_m=float(np.sqrt((sq[:, 0] + sq[:, 1]).mean())),
        rmse_3d_m=float(np.sqrt(sq.sum(axis=1).mean())),
        mean_e_m=float(d[:, 0].mean()),
        mean_n_m=float(d[:, 1].mean()),
        mean_h_m=float(d[:, 2].mean()),
        max_3d_m=float(np.sqrt(sq.sum(axis=1)).max()),
    )


# --------------------------------------------------------------------------- rails


@dataclass(frozen=True)
class RailMatch:
    """How surveyed (or truth) rail points lie relative to detected rails.

    Attributes
    ----------
    rail
        Index of the nearest detected rail per point (-1: none within reach).
    distance_m
        Horizontal distance to that rail (NaN where unmatched).
    offset_m
        Signed lateral offset, positive towards the inside of the track
        (NaN where unmatched or the rail has no partner to tell the inside).
    error_m
        The error that enters the RMSE: ``offset - expected_offset`` where the
        sign is known, else ``distance - |expected_offset|`` (NaN where unmatched).
    matched
        True where the point projects inside a rail (not beyond its ends) within ``max_distance_m``.
    """

    rail: NDArray[np.int64]
    distance_m: NDArray[np.float64]
    offset_m: NDArray[np.float64]
    error_m: NDArray[np.float64]
    matched: NDArray[np.bool_]


def _xy(points: ArrayLike) -> NDArray[np.float64]:
    """``(N, 2)`` e, n of ``(N, 2|3)`` points (an empty input gives ``(0, 2)``)."""
    a = np.asarray(points, dtype=np.float64)
    return a.reshape(0, 2) if a.size == 0 else a.reshape(-1, a.shape[-1])[:, :2]


def as_line(line: ArrayLike | LineString) -> LineString:
    """A 2-D line in plan of a polyline or line (heights dropped: distances here are planimetric).

    Parameters
    ----------
    line
        ``(N, 2|3)`` vertices, or a shapely ``LineString``.

    Returns
    -------
    LineString
        The line through the vertices' ``e, n``.
    """
    if isinstance(line, LineString):
        return LineString(np.asarray(line.coords)[:, :2])
    return LineString(np.asarray(line, dtype=np.float64)[:, :2])


def match_points_to_rails(
    points: ArrayLike,
    rails: Sequence[ArrayLike | LineString],
    partners: Sequence[int | None] | None = None,
    max_distance_m: float = 0.3,
    expected_offset_m: float = 0.0,
) -> RailMatch:
    """Match points to their nearest rail and measure their lateral error.

    Parameters
    ----------
    points
        ``(N, 2|3)`` points (only ``e, n`` are used).
    rails
        Detected rails as ``(k, 2|3)`` arrays or LineStrings.
    partners
        Per rail, the index of the other rail of its track (None: unknown);
        it tells which side is the inside of the track.
    max_distance_m
        Points farther than this from every rail are unmatched.
    expected_offset_m
        Where the points should lie, as a signed lateral offset (e.g.
        ``+0.036`` for running-edge points against rail-head centre lines).

    Returns
    -------
    RailMatch
    """
    pts = _xy(points)
    n = len(pts)
    lines = [as_line(r) for r in rails]
    partners = list(partners) if partners is not None else [None] * len(lines)
    out_rail = np.full(n, -1, dtype=np.int64)
    dist = np.full(n, np.nan)
    offset = np.full(n, np.nan)
    error = np.full(n, np.nan)
    if not n or not lines:
        return RailMatch(out_rail, dist, offset, error, np.zeros(n, bool))
    geoms = shapely.points(pts)
    all_d = np.stack([shapely.distance(line, geoms) for line in lines], axis=1)
    best = np.argmin(all_d, axis=1)
    for j, line in enumerate(lines):
        sel = np.flatnonzero((best == j) & (all_d[:, j] <= max_distance_m))
        if not len(sel):
            continue
        s = shapely.line_locate_point(line, geoms[sel])
        inside = (s > 1e-6) & (s < line.length - 1e-6)
        sel, s = sel[inside], s[inside]
        if not len(sel):
            continue
        foot = shapely.get_coordinates(shapely.line_interpolate_point(line, s))
        ahead = shapely.get_coordinates(shapely.line_interpolate_point(line, np.minimum(s + 0.05, line.length)))
        behind = shapely.get_coordinates(shapely.line_interpolate_point(line, np.maximum(s - 0.05, 0.0)))
        tangent = ahead - behind
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])  # left of the line's direction
        lateral = np.einsum("ij,ij->i", pts[sel] - foot, normal)
        out_rail[sel] = j
        dist[sel] = all_d[sel, j]
        k = partners[j]
        if k is not None and 0 <= k < len(lines):
            # Inside = the side of the normal where the partner rail lies.
            partner_feet = shapely.get_coordinates(
                shapely.line_interpolate_point(lines[k], shapely.line_locate_point(lines[k], shapely.points(foot)))
            )
            side = np.sign(np.einsum("ij,ij->i", partner_feet - foot, normal))
            side[side == 0] = 1.0
            offset[sel] = lateral * side
            error[sel] = offset[sel] - expected_offset_m
        else:
            error[sel] = dist[sel] - abs(expected_offset_m)
    return RailMatch(out_rail, dist, offset, error, out_rail >= 0)


def corridor(path: ArrayLike, half_width_m: float) -> BaseGeometry:
    """The stretch a train drove: its path buffered with flat ends.

    Parameters
    ----------
    path
        ``(N, 2|3)`` positions in driving order (at least 2 distinct).
    half_width_m
        Half width of the corridor (wide enough for every track mapped).
    """
    p = np.asarray(path, dtype=np.float64)[:, :2]
    p = p[np.all(np.isfinite(p), axis=1)]
    keep = np.concatenate([[True], np.any(np.diff(p, axis=0) != 0, axis=1)]) if len(p) else np.zeros(0, bool)
    p = p[keep]
    if len(p) < 2:
        raise ValueError("a corridor needs at least two distinct positions")
    return LineString(p).buffer(half_width_m, cap_style="flat")


def coverage(reference: Sequence[ArrayLike | LineString], other: Sequence[ArrayLike | LineString], buffer_m: float) -> tuple[float, float]:
    """Length of ``reference`` within ``buffer_m`` of ``other``, and its total length.

    Completeness is ``coverage(truth, detected)``; correctness is
    ``coverage(detected, truth)``; the false detections are the rest of the
    detected length.
    """
    ref = [as_line(r) for r in reference]
    total = float(sum(r.length for r in ref))
    lines = [as_line(o) for o in other]
    if not ref or not lines or total == 0:
        return 0.0, total
    zone = shapely.union_all([ln.buffer(buffer_m) for ln in lines])
    covered = float(sum(r.intersection(zone).length for r in ref))
    return covered, total


def clip_lines(lines: Sequence[ArrayLike | LineString], area: BaseGeometry) -> list[LineString]:
    """The parts of ``lines`` inside ``area`` (each part a LineString)."""
    out: list[LineString] = []
    for ln in lines:
        part = as_line(ln).intersection(area)
        if isinstance(part, LineString) and not part.is_empty:
            out.append(part)
        elif isinstance(part, MultiLineString):
            out.extend(g for g in part.geoms if not g.is_empty)
        elif hasattr(part, "geoms"):
            out.extend(g for g in part.geoms if isinstance(g, LineString) and not g.is_empty)
    return out


# --------------------------------------------------------------------------- gauge


_TRAILING_NUMBER = re.compile(r"^(.*?)(\d+)$")


def order_by_id(ids: Sequence[str]) -> list[list[int]]:
    """Group point ids into runs along a rail and order each run.

    Ids ending in a number (``T0-RL0001``, ``RL12``) group by the text before
    the number and sort by the number; other ids form one group in the
    given order.  Returns lists of indices into ``ids``.
    """
    groups: dict[str, list[tuple[int, int]]] = {}
    for i, pid in enumerate(ids):
        m = _TRAILING_NUMBER.match(str(pid))
        key, num = (m.group(1), int(m.group(2))) if m else ("", i)
        groups.setdefault(key, []).append((num, i))
    return [[i for _, i in sorted(v)] for _, v in sorted(groups.items())]


@dataclass(frozen=True)
class GaugePair:
    """A gauge measured from surveyed points on both rails.

    Attributes
    ----------
    left_index
        Index of the left-rail point the gauge is measured at.
    e, n
        Midpoint between the left point and the right rail (on the centre line).
    gauge_m
        Perpendicular distance from the left point to the right rail's curve.
    """

    left_index: int
    e: float
    n: float
    gauge_m: float


def _tangent(run_xy: NDArray[np.float64], k: int) -> NDArray[np.float64] | None:
    lo, hi = max(k - 1, 0), min(k + 1, len(run_xy) - 1)
    if hi == lo:
        return None
    t = run_xy[hi] - run_xy[lo]
    norm = float(np.hypot(*t))
    return t / norm if norm > 0 else None


def gauge_from_rail_points(
    left: ArrayLike,
    left_ids: Sequence[str],
    right: ArrayLike,
    nominal_m: float = 1.435,
    window_m: float = 0.1,
    reach_m: float = 12.0,
) -> list[GaugePair]:
    """Gauge at each left-rail survey point from the right-rail points around it.

    The left rail's direction comes from the point's neighbours in id order
    (:func:`order_by_id`).  The right-rail points within ``reach_m`` along
    the line are expressed as (along, across) in that frame and a parabola
    ``across = c0 + c1 * along + c2 * along²`` is fitted (at least three
    points, on both sides of the left one: none at the ends of the survey);
    the gauge is the distance from the point to that curve,
    ``|c0| / sqrt(1 + c1²)``.  The parabola absorbs the curvature, so the left
    and right points need not be surveyed opposite each other.

    Parameters
    ----------
    left, right
        ``(N, 2|3)`` surveyed running-edge points of the left and right rail.
    left_ids
        Ids of the left points (for their order along the rail).
    nominal_m
        Nominal gauge; right points across farther than ``nominal_m + 0.5``
        belong to another track and are ignored.
    window_m
        A gauge farther than this from nominal is a mismatch (another track's rail) and is dropped.
    reach_m
        Right points up to this far along the line enter the fit.

    Returns
    -------
    list of GaugePair
    """
    lp, rp = _xy(left), _xy(right)
    pairs: list[GaugePair] = []
    if len(lp) == 0 or len(rp) < 2:
        return pairs
    for run in order_by_id(list(left_ids)):
        run_xy = lp[run]
        for k, idx in enumerate(run):
            t = _tangent(run_xy, k)
            if t is None:
                continue
            nrm = np.array([-t[1], t[0]])
            rel = rp - lp[idx]
            along = rel @ t
            across = rel @ nrm
            near = (np.abs(along) <= reach_m) & (np.abs(across) <= nominal_m + 0.5) & (np.abs(across) >= nominal_m * 0.5)
            if near.sum() < 2:
                continue
            # One side only: the nearest point's.
            nearest = np.flatnonzero(near)[np.argmin(np.hypot(along[near], across[near]))]
            near &= np.sign(across) == np.sign(across[nearest])
            a, b = along[near], across[near]
            # Three points bracketing the left one: a parabola there is exact to
            # well under 0.1 mm; extrapolating, or a chord, is not on a curve.
            if near.sum() < 3 or a.min() > 0 or a.max() < 0:
                continue
            coef = np.polyfit(a, b, 2)
            c0, c1 = coef[-1], coef[-2]
            gauge = abs(c0) / math.sqrt(1.0 + c1 * c1)
            if abs(gauge - nominal_m) > window_m:
                continue
            mid = lp[idx] + nrm * c0 / 2.0
            pairs.append(GaugePair(int(idx), float(mid[0]), float(mid[1]), float(gauge)))
    return pairs


def nearest_values(
    query: ArrayLike, points: ArrayLike, values: ArrayLike, max_distance_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The value of the nearest of ``points`` to each query point (NaN beyond ``max_distance_m``).

    Returns the values and the distances.
    """
    q, p = _xy(query), _xy(points)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if not len(p) or not len(q):
        return np.full(len(q), np.nan), np.full(len(q), np.inf)
    qg = shapely.points(q)
    # shapely's tree (already loaded) rather than scipy's: importing scipy.spatial costs seconds.
    (iq, ip), dist = shapely.STRtree(shapely.points(p)).query_nearest(qg, return_distance=True, all_matches=False)
    out = np.full(len(q), np.nan)
    d = np.full(len(q), np.inf)
    out[iq] = v[ip]
    d[iq] = dist
    out[d > max_distance_m] = np.nan
    return out, d


def truth_gauge_at(points: ArrayLike, left_edge: ArrayLike | LineString, right_edge: ArrayLike | LineString) -> NDArray[np.float64]:
    """Exact gauge at points on (or near) a track's centre line, from its running edges.

    For a point between two parallel edges, the sum of its distances to
    them is the gauge wherever across the track it lies; on curves and
    defect ramps the error is far below a tenth of a millimetre.
    """
    p = shapely.points(_xy(points))
    return np.asarray(shapely.distance(as_line(left_edge), p) + shapely.distance(as_line(right_edge), p), dtype=np.float64)


def sample_polyline(points: ArrayLike, step_m: float, offset_m: float = 0.0) -> NDArray[np.float64]:
    """Points every ``step_m`` of horizontal length along a 3-D polyline.

    Parameters
    ----------
    points
        ``(N, 3)`` vertices ``e, n, h``.
    step_m
        Spacing along the horizontal (chainage) length.
    offset_m
        Chainage of the first sample.

    Returns
    -------
    ndarray
        ``(M, 3)`` samples with ``h`` interpolated linearly.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ParameterError("a rail polyline must be an (N, 3) array with N >= 2")
    if not step_m > 0:
        raise ParameterError(f"survey step {step_m} m must be positive")
    seg = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    # Drop repeated vertices so the chainage is strictly increasing for interpolation.
    keep = np.concatenate([[True], seg > 0])
    s, pts = s[keep], pts[keep]
    if s[-1] <= 0:
        raise ParameterError("a rail polyline has zero length")
    q = np.arange(offset_m, s[-1] + 1e-9, step_m)
    return np.column_stack([np.interp(q, s, pts[:, k]) for k in range(3)])


def rms_3d(residuals: ArrayLike) -> float:
    """Root mean square length of 3-D residual vectors (``(n, 3)``), NaN when there are none."""
    v = np.asarray(residuals, dtype=np.float64).reshape(-1, 3)
    return float(np.sqrt(np.mean(np.sum(v * v, axis=1)))) if len(v) else math.nan


def pooled_rms(rms_values: Sequence[float], counts: Sequence[int]) -> float:
    """The RMS over the points of several groups, from each group's RMS and count (NaN when no points).

    Parameters
    ----------
    rms_values
        Each group's RMS.
    counts
        Each group's number of points, same order.
    """
    # Each group's sum of squares is its RMS squared times its count.
    num = sum(r**2 * n for r, n in zip(rms_values, counts, strict=True))
    den = sum(counts)
    return math.sqrt(num / den) if den else math.nan
