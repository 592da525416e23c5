"""Change between two campaigns of the same line: track matching and per-station differences.

Everything is measured in the frame of the OLD campaign's centre line of a
track: a station every ``step_m`` of its chainage, and at each station the
signed lateral offset (positive to the left of increasing chainage) of every
line of both campaigns from that centre line.  A rail's lateral shift is the
new rail's offset minus the old rail's; the centre line's is the new centre
line's offset.  Rails are paired by the side they lie on in that frame, not
by their labels, so a second campaign driven the other way (its left is the
old right) still pairs them.  Heights and cross-level come from the
``geometry`` layer (rail-top heights per centre-line point); without one, only
the lateral shifts and the gauge change are computed.

Each per-station value is the median of the densified line's samples within
half a step of the station, so a station is NaN where a line has a gap
rather than bridged by interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.core.seams import DefectLine, Polyline
from railsight.errors import ParameterError

__all__ = [
    "CHANGE_FIELDS",
    "Campaign",
    "ChangeStretch",
    "CompareParams",
    "CompareResult",
    "DefectChange",
    "PointSamples",
    "StationTable",
    "TrackMatch",
    "compare_campaigns",
    "densify",
    "has_heights",
]

FloatArray = NDArray[np.float64]

#: The per-station differences (mm) that are searched for change stretches, in the order they are reported.
CHANGE_FIELDS: tuple[str, ...] = (
    "lateral_left_mm", "lateral_right_mm", "lateral_centre_mm",
    "vertical_left_mm", "vertical_right_mm", "vertical_centre_mm",
    "gauge_change_mm", "cant_change_mm",
)


@dataclass(frozen=True)
class CompareParams:
    """Parameters of the comparison.

    Attributes
    ----------
    step_m
        Station spacing along the old centre line (the "per metre" of the output).
    match_distance_m
        A new centre line is the same track as an old one where it runs within this lateral distance of it
        (well under the 4 m or more between neighbouring tracks).
    min_overlap_m
        Two tracks are matched only over at least this length.
    rail_window_m
        A rail sample is taken as a rail of the track when its offset from the centre line is within this of
        the nominal half gauge plus half head (0.754 m): other tracks' rails and stray lines are ignored.
    threshold_mm
        A stretch where a difference exceeds this (in absolute value) is listed as a change.
    grown_mm
        A defect present in both campaigns has grown (or reduced) when its largest deviation changed by at
        least this much.
    defect_match_m
        Two defects of one parameter are the same defect when their stretches, widened by this much, overlap.
    """

    step_m: float = 1.0
    match_distance_m: float = 1.0
    min_overlap_m: float = 5.0
    rail_window_m: float = 0.25
    threshold_mm: float = 10.0
    grown_mm: float = 2.0
    defect_match_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("step_m", "match_distance_m", "min_overlap_m", "rail_window_m", "threshold_mm", "grown_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"compare {name}={v}: must be a positive number")
        if not (np.isfinite(self.defect_match_m) and self.defect_match_m >= 0):
            raise ParameterError(f"compare defect_match_m={self.defect_match_m}: must be zero or positive")


@dataclass(frozen=True)
class PointSamples:
    """Points along the centre lines with values (the ``gauge`` or ``geometry`` layer).

    Attributes
    ----------
    xy
        ``(n, 2)`` positions.
    track_id
        Track of each point.
    values
        Column name -> ``(n,)`` floats (``gauge_mm``; ``z_left_m``, ``z_right_m``, ``cross_level_mm``).
    """

    xy: FloatArray
    track_id: NDArray[np.int64]
    values: dict[str, FloatArray] = field(default_factory=dict)

    @staticmethod
    def empty(*names: str) -> PointSamples:
        """No points (with these value columns)."""
        return PointSamples(np.zeros((0, 2)), np.zeros(0, np.int64), {k: np.zeros(0) for k in names})


@dataclass
class Campaign:
    """What one campaign's ``rails.gpkg`` holds, as plain records.

    Attributes
    ----------
    rails
        ``(track_id, side, coords)`` per rail piece (side ``left``/``right`` in the direction of increasing chainage).
    centerlines
        ``(track_id, coords)`` per centre-line piece.
    gauge
        The gauge points (value ``gauge_mm``; chainage as ``chainage_m``).
    defects
        The defect stretches.
    geometry
        The geometry points (``z_left_m``, ``z_right_m``, ``cross_level_mm``, ``chainage_m``); None when the file has no
        ``geometry`` layer.
    """

    rails: list[tuple[int, str, FloatArray]] = field(default_factory=list)
    centerlines: list[tuple[int, FloatArray]] = field(default_factory=list)
    gauge: PointSamples = field(default_factory=lambda: PointSamples.empty("gauge_mm", "chainage_m"))
    defects: list[DefectLine] = field(default_factory=list)
    geometry: PointSamples | None = None


@dataclass(frozen=True)
class TrackMatch:
    """An old track piece and the new track found on it."""

    old_track: int
    new_track: int
    piece: int
    from_m: float
    to_m: float
    overlap_m: float
    reversed: bool
    coords: FloatArray


@dataclass
class StationTable:
    """Per-station differences (NaN where a campaign has no data there).

    ``values`` holds the columns ``lateral_left_mm``, ``lateral_right_mm``, ``lateral_centre_mm``,
    ``vertical_*_mm``, ``gauge_old_mm``, ``gauge_new_mm``, ``gauge_change_mm``, ``cant_old_mm``,
    ``cant_new_mm``, ``cant_change_mm`` (new minus old; lateral positive to the left, vertical up).
    """

    xy: FloatArray
    track_id: NDArray[np.int64]
    new_track_id: NDArray[np.int64]
    chainage_m: FloatArray
    values: dict[str, FloatArray]

    def __len__(self) -> int:
        return len(self.chainage_m)


@dataclass(frozen=True)
class ChangeStretch:
    """Consecutive stations of one track where one difference exceeds the threshold."""

    track_id: int
    parameter: str
    from_m: float
    to_m: float
    peak_mm: float
    coords: FloatArray


@dataclass(frozen=True)
class DefectChange:
    """A defect and what became of it: ``new``, ``grown``, ``unchanged``, ``reduced``, ``gone`` or ``not_covered``."""

    track_id: int
    new_track_id: int
    parameter: str
    change: str
    from_m: float
    to_m: float
    old_max_mm: float
    new_max_mm: float
    coords: FloatArray


@dataclass
class CompareResult:
    """Everything :func:`compare_campaigns` found."""

    matches: list[TrackMatch]
    stations: StationTable
    stretches: list[ChangeStretch]
    defects: list[DefectChange]
    vertical: bool
    unmatched_old: list[int]
    unmatched_new: list[int]

    @property
    def overlap_m(self) -> float:
        """Total length of the matched stretches."""
        return float(sum(m.overlap_m for m in self.matches))


# --------------------------------------------------------------------------- helpers
def densify(xy: NDArray[Any], step_m: float = 0.25) -> FloatArray:
    """Points along a polyline at most ``step_m`` apart (its vertices kept), 2-D."""
    p = np.asarray(xy, float)[:, :2]
    if len(p) < 2:
        return p
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = np.where(seg > 0, np.ceil(seg / step_m), 0).astype(np.int64)  # points per segment, its start included
    first = np.repeat(np.arange(len(seg)), n)
    k = np.arange(len(first)) - np.repeat(np.cumsum(n) - n, n)
    q = np.concatenate([s[first] + seg[first] * k / np.maximum(n[first], 1), s[-1:]])
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=1)


def _project(poly: Polyline, xy: NDArray[Any]) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Along-line distance, signed offset (left positive) and inside flag of points on ``poly``."""
    q = np.asarray(xy, float).reshape(-1, 2)
    if len(q) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, bool)
    s, foot, u, inside = poly.locate(q)
    r = q - foot
    return s, u[:, 0] * r[:, 1] - u[:, 1] * r[:, 0], inside


def _station_median(s_st: FloatArray, s: FloatArray, v: FloatArray, half: float) -> FloatArray:
    """Median of the samples ``v`` at ``s`` within ``half`` of their nearest station (NaN where none); stations ascending."""
    out = np.full(len(s_st), np.nan)
    ok = np.isfinite(v) & np.isfinite(s)
    s, v = s[ok], v[ok]
    if len(s) == 0 or len(s_st) == 0:
        return out
    # Nearest station of each sample (the windows do not overlap when the stations are a step apart).
    j = np.clip(np.searchsorted(s_st, s), 1, max(1, len(s_st) - 1)) if len(s_st) > 1 else np.zeros(len(s), np.int64)
    if len(s_st) > 1:
        j = np.where(np.abs(s - s_st[j - 1]) <= np.abs(s - s_st[j]), j - 1, j)
    near = np.abs(s - s_st[j]) <= half + 1e-9
    j, v = j[near], v[near]
    if len(j) == 0:
        return out
    order = np.lexsort((v, j))
    j, v = j[order], v[order]
    stations, start, count = np.unique(j, return_index=True, return_counts=True)
    lo = start + (count - 1) // 2
    hi = start + count // 2
    out[stations] = 0.5 * (v[lo] + v[hi])
    return out


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``(first, last)`` indices of the runs of True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist(), strict=True))


# --------------------------------------------------------------------------- matching
def _orient(coords: FloatArray, track: int, old: Campaign) -> tuple[Polyline, float]:
    """The old centre-line piece as a Polyline running in the direction of increasing chainage, and its chainage offset.

    The direction and the offset (chainage = offset + distance along the piece) come from the track's gauge points
    (their ``chainage_m``); without any, from the left rail's side, and the chainage starts at 0.
    """
    poly = Polyline(coords)
    g = old.gauge
    sel = g.track_id == track
    if np.count_nonzero(sel) >= 2 and "chainage_m" in g.values:
        s, d, inside = _project(poly, g.xy[sel])
        ch = g.values["chainage_m"][sel]
        near = np.abs(d) < 0.5
        if np.count_nonzero(near) >= 2 and np.ptp(s[near]) > 0:
            if np.polyfit(s[near], ch[near], 1)[0] < 0:
                poly = Polyline(np.asarray(coords, float)[::-1])
                s, d, inside = _project(poly, g.xy[sel])
            return poly, float(np.median(ch[near] - s[near]))
    left = [densify(c) for t, side, c in old.rails if t == track and side == "left"]
    if left:
        _, d, _ = _project(poly, np.vstack(left))
        if np.median(d) < 0:
            poly = Polyline(np.asarray(coords, float)[::-1])
    return poly, 0.0


def _match_new_track(poly: Polyline, new: Campaign, p: CompareParams) -> tuple[int, FloatArray] | None:
    """The new track whose centre line runs longest along ``poly`` within ``match_distance_m``, and where (its along-line distances)."""
    best: tuple[int, FloatArray] | None = None
    for t in sorted({t for t, _ in new.centerlines}):
        pts = [densify(c, 0.5) for tt, c in new.centerlines if tt == t]
        s, d, inside = _project(poly, np.vstack(pts))
        s = s[inside & (np.abs(d) <= p.match_distance_m)]
        if len(s) < 2:
            continue
        if best is None or len(s) > len(best[1]):
            best = (t, np.sort(s))
    return best


def _is_reversed(poly: Polyline, new: Campaign, track: int) -> bool:
    """Whether the new track's left rail lies on the right of the old centre line (a campaign driven the other way)."""
    votes = 0.0
    for t, side, c in new.rails:
        if t != track:
            continue
        _, d, inside = _project(poly, densify(c, 0.5))
        d = d[inside]
        if len(d):
            votes += len(d) * float(np.sign(np.median(d))) * (1.0 if side == "left" else -1.0)
    return votes < 0


# --------------------------------------------------------------------------- per station
def _rail_offsets(poly: Polyline, rails: list[FloatArray], s_st: FloatArray, half: float,
                  nominal: float, window: float) -> dict[str, FloatArray]:
    """Per-station offset of the left and right rail (sides by the sign of the offset) from the centre line ``poly``."""
    if not rails:
        return {"left": np.full(len(s_st), np.nan), "right": np.full(len(s_st), np.nan)}
    s, d, inside = _project(poly, np.vstack([densify(c) for c in rails]))
    out = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        m = inside & (np.abs(sign * d - nominal) <= window)
        out[side] = _station_median(s_st, s[m], d[m], half)
    return out


def _points_at(poly: Polyline, pts: PointSamples, track: int, s_st: FloatArray, half: float,
               names: tuple[str, ...], max_d: float) -> dict[str, FloatArray]:
    """Per-station medians of the named values of one track's points lying within ``max_d`` of ``poly``."""
    sel = pts.track_id == track
    s, d, inside = _project(poly, pts.xy[sel])
    m = inside & (np.abs(d) <= max_d)
    return {k: _station_median(s_st, s[m], np.asarray(pts.values[k], float)[sel][m], half) if k in pts.values
            else np.full(len(s_st), np.nan) for k in names}


def _compare_piece(poly: Polyline, offset: float, old_track: int, new_track: int, rev: bool, s_new: FloatArray,
                   old: Campaign, new: Campaign, p: CompareParams, vertical: bool) -> tuple[FloatArray, FloatArray, dict[str, FloatArray]]:
    """Stations of one matched piece: their along-line distances, chainages and difference columns."""
    ch0 = np.ceil((offset + s_new[0]) / p.step_m - 1e-9) * p.step_m
    ch1 = np.floor((offset + s_new[-1]) / p.step_m + 1e-9) * p.step_m
    ch = np.arange(ch0, ch1 + 0.5 * p.step_m, p.step_m) if ch1 >= ch0 else np.zeros(0)
    s_st = ch - offset
    half = 0.5 * p.step_m
    # Stations the new centre line passes (gaps in it leave NaN rather than a bridged value).
    covered = _station_median(s_st, s_new, np.zeros(len(s_new)), half)
    keep = np.isfinite(covered)
    ch, s_st = ch[keep], s_st[keep]
    nominal = 0.754  # half gauge (1.435 m) plus half a 60E1 head: only picks which lines are rails
    rails_old = _rail_offsets(poly, [c for t, _, c in old.rails if t == old_track], s_st, half, nominal, p.rail_window_m)
    rails_new = _rail_offsets(poly, [c for t, _, c in new.rails if t == new_track], s_st, half, nominal, p.rail_window_m)
    cl_new = [densify(c) for t, c in new.centerlines if t == new_track]
    sc, dc, ic = _project(poly, np.vstack(cl_new))
    mc = ic & (np.abs(dc) <= p.match_distance_m)
    v: dict[str, FloatArray] = {
        "lateral_left_mm": 1000.0 * (rails_new["left"] - rails_old["left"]),
        "lateral_right_mm": 1000.0 * (rails_new["right"] - rails_old["right"]),
        "lateral_centre_mm": 1000.0 * _station_median(s_st, sc[mc], dc[mc], half),
    }
    go = _points_at(poly, old.gauge, old_track, s_st, half, ("gauge_mm",), p.match_distance_m)["gauge_mm"]
    gn = _points_at(poly, new.gauge, new_track, s_st, half, ("gauge_mm",), p.match_distance_m)["gauge_mm"]
    v |= {"gauge_old_mm": go, "gauge_new_mm": gn, "gauge_change_mm": gn - go}
    nan = np.full(len(s_st), np.nan)
    if vertical and old.geometry is not None and new.geometry is not None:  # (the first implies the others; mypy needs them)
        names = ("z_left_m", "z_right_m", "cross_level_mm")
        zo = _points_at(poly, old.geometry, old_track, s_st, half, names, p.match_distance_m)
        zn = _points_at(poly, new.geometry, new_track, s_st, half, names, p.match_distance_m)
        if rev:  # the new campaign's left is the old right: its cross-level changes sign
            zn = {"z_left_m": zn["z_right_m"], "z_right_m": zn["z_left_m"], "cross_level_mm": -zn["cross_level_mm"]}
        v["vertical_left_mm"] = 1000.0 * (zn["z_left_m"] - zo["z_left_m"])
        v["vertical_right_mm"] = 1000.0 * (zn["z_right_m"] - zo["z_right_m"])
        v["vertical_centre_mm"] = 0.5 * (v["vertical_left_mm"] + v["vertical_right_mm"])
        v |= {"cant_old_mm": zo["cross_level_mm"], "cant_new_mm": zn["cross_level_mm"],
              "cant_change_mm": zn["cross_level_mm"] - zo["cross_level_mm"]}
    else:
        for k in ("vertical_left_mm", "vertical_right_mm", "vertical_centre_mm", "cant_old_mm", "cant_new_mm", "cant_change_mm"):
            v[k] = nan.copy()
    return s_st, ch, v


# --------------------------------------------------------------------------- stretches and defects
def _stretches(st: StationTable, p: CompareParams) -> list[ChangeStretch]:
    """Runs of consecutive stations (one track, no gap over 1.5 steps) where a difference exceeds the threshold."""
    out: list[ChangeStretch] = []
    for t in np.unique(st.track_id):
        idx = np.flatnonzero(st.track_id == t)
        ch = st.chainage_m[idx]
        for name in CHANGE_FIELDS:
            v = st.values[name][idx]
            over = np.abs(np.nan_to_num(v, nan=0.0)) > p.threshold_mm
            # A gap in the stations (another piece, a hole) ends a run.
            breaks = np.concatenate([[False], np.diff(ch) > 1.5 * p.step_m])
            for a, b in _runs(over):
                cuts = [a] + [i for i in range(a + 1, b + 1) if breaks[i]] + [b + 1]
                for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
                    seg = v[lo:hi]
                    k = int(np.nanargmax(np.abs(seg)))
                    out.append(ChangeStretch(int(t), name, float(ch[lo]), float(ch[hi - 1]), float(seg[k]),
                                             st.xy[idx[lo:hi]]))
    return out


def _defect_changes(old: Campaign, new: Campaign, matches: list[TrackMatch], pieces: dict[int, tuple[Polyline, float]],
                    p: CompareParams) -> list[DefectChange]:
    """Old and new defects of each matched track, paired by parameter and place (in the old chainage)."""
    out: list[DefectChange] = []
    for m in matches:
        poly, offset = pieces[m.piece]
        olds = [d for d in old.defects if d.track_id == m.old_track and d.to_m >= m.from_m - p.defect_match_m
                and d.from_m <= m.to_m + p.defect_match_m]
        news = []
        for d in new.defects:
            if d.track_id != m.new_track or len(d.coords) == 0:
                continue
            s, dd, inside = _project(poly, densify(d.coords))
            near = np.abs(dd) <= p.match_distance_m + 1.0
            if not np.any(near & inside):
                continue
            ch = offset + s[near]
            news.append((d, float(ch.min()), float(ch.max())))
        used: set[int] = set()
        for d in olds:
            hit = [j for j, (n, a, b) in enumerate(news) if n.parameter == d.parameter
                   and a <= d.to_m + p.defect_match_m and b >= d.from_m - p.defect_match_m]
            if not hit:
                covered = m.from_m <= d.from_m and d.to_m <= m.to_m
                out.append(DefectChange(m.old_track, m.new_track, d.parameter, "gone" if covered else "not_covered",
                                        d.from_m, d.to_m, d.max_deviation_mm, float("nan"), d.coords))
                continue
            j = max(hit, key=lambda j: abs(news[j][0].max_deviation_mm))
            used.update(hit)
            n, a, b = news[j]
            grow = abs(n.max_deviation_mm) - abs(d.max_deviation_mm)
            change = "grown" if grow >= p.grown_mm else ("reduced" if grow <= -p.grown_mm else "unchanged")
            out.append(DefectChange(m.old_track, m.new_track, d.parameter, change, min(d.from_m, a), max(d.to_m, b),
                                    d.max_deviation_mm, n.max_deviation_mm, n.coords))
        for j, (n, a, b) in enumerate(news):
            if j not in used:
                out.append(DefectChange(m.old_track, m.new_track, n.parameter, "new", a, b, float("nan"),
                                        n.max_deviation_mm, n.coords))
    return out


# --------------------------------------------------------------------------- the comparison
def has_heights(c: Campaign) -> bool:
    """Whether a campaign's geometry layer has rail-top heights (a detect without a surface model writes NaN)."""
    g = c.geometry
    return g is not None and all(k in g.values and bool(np.any(np.isfinite(g.values[k]))) for k in ("z_left_m", "z_right_m"))


def compare_campaigns(old: Campaign, new: Campaign, params: CompareParams | None = None) -> CompareResult:
    """Match the tracks of two campaigns and difference them station by station.

    Parameters
    ----------
    old, new
        The two campaigns (the same CRS).  Stations and chainages are the old campaign's.
    params
        The comparison's parameters.

    Returns
    -------
    CompareResult
        Matched pieces (none when the campaigns do not overlap), the station table, the stretches over the
        threshold, the defects' changes, whether vertical shifts and cant were computed (both campaigns have a
        ``geometry`` layer), and the tracks of either side left unmatched.
    """
    p = params or CompareParams()
    vertical = has_heights(old) and has_heights(new)
    matches: list[TrackMatch] = []
    pieces: dict[int, tuple[Polyline, float]] = {}
    cols: list[dict[str, FloatArray]] = []
    xys, tids, ntids, chs = [], [], [], []
    for k, (t, coords) in enumerate(old.centerlines):
        if len(coords) < 2:
            continue
        poly, offset = _orient(np.asarray(coords, float), t, old)
        hit = _match_new_track(poly, new, p)
        if hit is None:
            continue
        nt, s_new = hit
        overlap = float(np.clip(s_new[-1], 0, poly.length) - np.clip(s_new[0], 0, poly.length))
        if overlap < p.min_overlap_m:
            continue
        rev = _is_reversed(poly, new, nt)
        s_st, ch, v = _compare_piece(poly, offset, t, nt, rev, s_new, old, new, p, vertical)
        pieces[k] = (poly, offset)
        matches.append(TrackMatch(t, nt, k, float(offset + s_new[0]), float(offset + s_new[-1]), overlap, rev,
                                  poly.at(np.linspace(s_new[0], s_new[-1], max(2, int(overlap / p.step_m) + 1)))))
        cols.append(v)
        xys.append(poly.at(s_st).reshape(-1, 2))
        tids.append(np.full(len(ch), t, np.int64))
        ntids.append(np.full(len(ch), nt, np.int64))
        chs.append(ch)
    names = list(cols[0]) if cols else list(CHANGE_FIELDS) + ["gauge_old_mm", "gauge_new_mm", "cant_old_mm", "cant_new_mm"]
    stations = StationTable(
        np.vstack(xys) if xys else np.zeros((0, 2)),
        np.concatenate(tids) if tids else np.zeros(0, np.int64),
        np.concatenate(ntids) if ntids else np.zeros(0, np.int64),
        np.concatenate(chs) if chs else np.zeros(0),
        {k: np.concatenate([c[k] for c in cols]) if cols else np.zeros(0) for k in names},
    )
    matched_old = {m.old_track for m in matches}
    matched_new = {m.new_track for m in matches}
    return CompareResult(
        matches, stations, _stretches(stations, p), _defect_changes(old, new, matches, pieces, p), vertical,
        sorted({t for t, _ in old.centerlines} - matched_old), sorted({t for t, _ in new.centerlines} - matched_new),
    )
