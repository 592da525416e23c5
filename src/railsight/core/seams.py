"""Merging the rails detected chunk by chunk into one set, joined across the chunk seams.

A corridor-scale run cuts the campaign into overlapping chunks; each is
detected on its own (own track ids, own chainage, own direction, its own
independent georeferencing, so the same rail differs by a few centimetres
between two chunks).  Every chunk owns a *core* polygon: neighbouring cores
share one straight cut line across the track, in the middle of the overlap.
:func:`merge_detections` turns the chunks' vectors into one set:

* every line is oriented in the direction of travel (its ends projected on
  the camera path; a reversed line is flipped and its ``side`` swapped, since
  side is left/right in the direction of increasing chainage);
* the chunks' tracks are matched across each seam (their centre lines cross
  the cut within ``tolerance_m`` of each other and run the same way) and
  given global ids, numbered in order of first appearance along the path;
* everything is clipped to the chunk's core (no duplicates in the overlaps),
  and the pieces of each rail and centre line are joined end to end at the
  cuts (the few-centimetre step is tapered out over ``taper_m``) — a gap of
  more than ``link_gap_m`` stays a gap;
* gauge points keep their values (each chunk's own, in its core; at a seam
  the later chunk's series continues one step after the earlier's last
  point); their chainage is measured along the merged
  centre line, and the defect stretches are recomputed from the merged series
  with the detect stage's own rule (:func:`railsight.core.track.defect_stretches_along`).

Before clipping, the two chunks' rails are compared in the overlap: the
lateral offset between them (per seam, track and side) tells how well the
independently georeferenced chunks agree.

The records here (:class:`TrackVectors` and its parts) are also what the
detect stage writes into ``rails.gpkg``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from railsight.core import track as tc
from railsight.errors import ParameterError

FloatArray = NDArray[np.float64]

__all__ = [
    "CentreLine", "DefectLine", "GaugeTable", "MergeResult", "PathChainage", "Polyline", "RailLine", "SeamStats",
    "SeamTrack", "SideOffset", "TrackVectors", "merge_detections",
]

_SWAP = {"left": "right", "right": "left"}


# --------------------------------------------------------------------------- records
@dataclass
class RailLine:
    """One rail line: ``(N, 2)`` coordinates, its track and side (left/right in the direction of increasing chainage)."""

    coords: FloatArray
    track_id: int
    side: str


@dataclass
class CentreLine:
    """One track centre line: ``(N, 2)`` coordinates and its track."""

    coords: FloatArray
    track_id: int


@dataclass
class GaugeTable:
    """Gauge points: positions ``xy`` ``(K, 2)`` and one value per point in each column."""

    xy: FloatArray
    track_id: NDArray[np.int64]
    chainage_m: FloatArray
    gauge_mm: FloatArray
    deviation_mm: FloatArray
    status: NDArray[Any]

    @classmethod
    def empty(cls) -> GaugeTable:
        """A table with no points."""
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), np.zeros(0, np.int64), z, z.copy(), z.copy(), np.zeros(0, dtype=object))

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def take(self, index: NDArray[Any]) -> GaugeTable:
        """The points selected by a boolean mask or an index array."""
        return GaugeTable(
            self.xy[index], self.track_id[index], self.chainage_m[index], self.gauge_mm[index],
            self.deviation_mm[index], self.status[index],
        )


@dataclass
class DefectLine:
    """A stretch out of tolerance along a track's centre line (``parameter``: what is out; detect writes gauge ones)."""

    coords: FloatArray
    track_id: int
    from_m: float
    to_m: float
    max_deviation_mm: float
    status: str
    parameter: str = "gauge"


@dataclass
class TrackVectors:
    """What detection found, as ``rails.gpkg`` holds it (four layers)."""

    rails: list[RailLine] = field(default_factory=list)
    centerlines: list[CentreLine] = field(default_factory=list)
    gauge: GaugeTable = field(default_factory=GaugeTable.empty)
    defects: list[DefectLine] = field(default_factory=list)


@dataclass
class SideOffset:
    """How one rail of two chunks agrees at a seam (millimetres; positive: the later chunk's rail lies left of the earlier's).

    Attributes
    ----------
    side
        ``left`` / ``right`` (direction of travel).
    at_cut_mm
        Lateral offset where the rails cross the cut line (None: one does not reach it).
    overlap_median_mm, overlap_rms_mm
        Median and RMS of the lateral offset over the overlap where both chunks
        measured the rail (None: no overlap).
    overlap_m
        Length of that overlap along the path.
    """

    side: str
    at_cut_mm: float | None
    overlap_median_mm: float | None
    overlap_rms_mm: float | None
    overlap_m: float


@dataclass
class SeamTrack:
    """A track continued across a seam: its global id, the chunks' own ids and the rails' agreement."""

    track_id: int
    tracks: tuple[int, int]
    centre_at_cut_mm: float | None
    sides: list[SideOffset]


@dataclass
class SeamStats:
    """One seam, between chunks ``chunks[0]`` and ``chunks[1]`` at ``chainage_m`` along the path."""

    index: int
    chunks: tuple[int, int]
    chainage_m: float
    matched: list[SeamTrack]
    ended: list[int]
    started: list[int]

    @property
    def offsets_mm(self) -> FloatArray:
        """The overlap median offsets of every matched rail at this seam."""
        vals = [s.overlap_median_mm for t in self.matched for s in t.sides if s.overlap_median_mm is not None]
        return np.asarray(vals, float)


@dataclass
class MergeResult:
    """The merged vectors, per-seam statistics, warnings, and which chunk tracks make each global track."""

    vectors: TrackVectors
    seams: list[SeamStats]
    warnings: list[str]
    members: dict[int, list[tuple[int, int]]]


# --------------------------------------------------------------------------- the path
class Polyline:
    """An ordered polyline with fast projection of many points on it (a KD-tree over its vertices).

    GEOS projects one point at a time over every segment; a merged rail or a
    corridor's path has tens of thousands of vertices and as many points to
    project, so the nearest vertices (``k`` of them) are found first and
    only their segments are tested.  The vertices must be dense compared to
    the bends (a camera path, a rail: a vertex every metre or closer).
    """

    def __init__(self, xy: NDArray[Any], k: int = 4) -> None:
        from scipy.spatial import cKDTree

        p = np.asarray(xy, float)[:, :2]
        keep = np.concatenate([[True], np.hypot(*np.diff(p, axis=0).T) > 1e-12])
        self.xy = p[keep]
        if len(self.xy) < 2:
            raise ParameterError("a line needs two distinct points")
        seg = np.diff(self.xy, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.unit = seg / self.seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.s[-1])
        self.k = min(k, len(self.xy))
        self.tree = cKDTree(self.xy)

    def locate(self, pts: NDArray[Any]) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """For each point: distance along the line of its foot, the foot, the unit direction there, and whether the foot is inside (not at an end)."""
        q = np.asarray(pts, float).reshape(-1, 2)
        n_seg = len(self.seg_len)
        _, idx = self.tree.query(q, k=self.k)
        idx = idx.reshape(len(q), -1)
        best = np.full(len(q), np.inf)
        s_best = np.zeros(len(q))
        seg_best = np.zeros(len(q), np.int64)
        for j in np.concatenate([idx - 1, idx], axis=1).T:
            j = np.clip(j, 0, n_seg - 1)
            t = np.clip(np.sum((q - self.xy[j]) * self.unit[j], axis=1), 0.0, self.seg_len[j])
            foot = self.xy[j] + t[:, None] * self.unit[j]
            d = np.hypot(*(q - foot).T)
            better = d < best
            best[better] = d[better]
            s_best[better] = self.s[j[better]] + t[better]
            seg_best[better] = j[better]
        foot = self.at(s_best)
        inside = (s_best > 1e-9) & (s_best < self.length - 1e-9)
        return s_best, foot, self.unit[seg_best], inside

    def at(self, s: NDArray[Any]) -> FloatArray:
        """Points at these distances along the line (clamped to its ends)."""
        s = np.asarray(s, float)
        return np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=-1)

    def signed_offset(self, pts: NDArray[Any]) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Signed distance of the points from the line (positive: left of its direction) and whether their foot is inside it."""
        q = np.asarray(pts, float).reshape(-1, 2)
        _, foot, u, inside = self.locate(q)
        r = q - foot
        return u[:, 0] * r[:, 1] - u[:, 1] * r[:, 0], inside


class PathChainage:
    """Chainage and signed lateral offset along the camera path (extended straight beyond both ends).

    Parameters
    ----------
    path_xy
        ``(n, 2)`` camera positions ``(e, n)`` in travel order.
    extend_m
        The path is prolonged this far beyond each end along its end
        directions (in 1 m steps), so lines reaching past the path's ends still project.

    Raises
    ------
    ParameterError
        Fewer than two distinct points, or non-finite values.
    """

    def __init__(self, path_xy: NDArray[Any], extend_m: float = 200.0) -> None:
        xy = np.asarray(path_xy, float)
        if xy.ndim != 2 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
            raise ParameterError(f"path_xy: expected an (n, 2) array of finite (e, n), got shape {xy.shape}")
        keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-9])
        xy = xy[keep]
        if len(xy) < 2:
            raise ParameterError("path_xy: needs at least two distinct positions", hint="the camera path comes from ingest/frames.csv")
        u0 = (xy[1] - xy[0]) / np.hypot(*(xy[1] - xy[0]))
        u1 = (xy[-1] - xy[-2]) / np.hypot(*(xy[-1] - xy[-2]))
        # Dense prolongations keep the vertex search local (see Polyline).
        ext = np.arange(1.0, extend_m + 1e-9, 1.0)[:, None]
        self.extend_m = float(ext[-1, 0]) if len(ext) else 0.0
        self.poly = Polyline(np.vstack([xy[0] - ext[::-1] * u0, xy, xy[-1] + ext * u1]))
        self.length_m = self.poly.length - 2.0 * self.extend_m

    def chainage(self, xy: NDArray[Any]) -> FloatArray:
        """Chainage (m from the path's first point) of the points' feet on the path."""
        return self.poly.locate(xy)[0] - self.extend_m

    def lateral(self, xy: NDArray[Any]) -> FloatArray:
        """Signed distance from the path (positive to the left of the direction of travel)."""
        return self.poly.signed_offset(xy)[0]


# --------------------------------------------------------------------------- geometry helpers
def _lines_of(geom: Any) -> list[FloatArray]:
    """The LineString parts (coordinates) of a clipping result, empty and degenerate parts dropped."""
    out = []
    for part in shapely.get_parts(geom):
        if part.geom_type == "LineString" and part.length > 1e-6:
            out.append(shapely.get_coordinates(part))
        elif part.geom_type in ("MultiLineString", "GeometryCollection"):
            out += _lines_of(part)
    return out


def _dedupe(xy: FloatArray, eps: float = 0.01) -> FloatArray:
    """Drop vertices within ``eps`` of the one kept before them (a cut through or next to a vertex leaves near-duplicates)."""
    if len(xy) < 2:
        return xy
    keep = [0]
    for i in range(1, len(xy)):
        if math.hypot(*(xy[i] - xy[keep[-1]])) > eps:
            keep.append(i)
    if keep[-1] != len(xy) - 1 and len(keep) > 1:
        keep[-1] = len(xy) - 1  # keep the true end (on the cut)
    return xy[keep]


def _length(xy: FloatArray) -> float:
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(xy) > 1 else 0.0


def _cut_line(a: Any, b: Any, index: int) -> Any:
    """The edge two neighbouring cores share (their cut line)."""
    shared = shapely.line_merge(shapely.union_all(_lines_as_geoms(a.boundary.intersection(b.boundary))))
    if shared.is_empty or shared.length < 1e-3:
        # Cores built separately may meet only within rounding: take the part of b's outline along a.
        shared = shapely.union_all(_lines_as_geoms(b.boundary.intersection(a.buffer(1e-3))))
    if shared.is_empty or shared.length < 1e-3:
        raise ParameterError(
            f"cores {index} and {index + 1} share no edge", hint="neighbouring chunk cores must meet at one cut line across the track"
        )
    return shared


def _lines_as_geoms(geom: Any) -> list[Any]:
    return [shapely.LineString(c) for c in _lines_of(geom)] or [shapely.LineString()]


def _crossing(line: FloatArray, cut: Any) -> tuple[FloatArray, FloatArray] | None:
    """Where a line crosses the cut, and its unit direction there (None: it does not)."""
    ls = shapely.LineString(line)
    hit = ls.intersection(cut)
    if hit.is_empty:
        return None
    pts = shapely.get_coordinates(hit)
    p = pts[0]
    s = ls.project(shapely.Point(p))
    a = np.asarray(ls.interpolate(max(0.0, s - 0.5)).coords[0])
    b = np.asarray(ls.interpolate(min(ls.length, s + 0.5)).coords[0])
    d = b - a
    n = math.hypot(*d)
    return (p, d / n) if n > 0 else None


def _splice(a: FloatArray, b: FloatArray, taper_m: float) -> FloatArray:
    """``a`` then ``b``, whose ends meet within centimetres: the step is shared out over ``taper_m`` on each side.

    The two chunks were georeferenced independently, so their copies of one
    rail differ by a small, smooth offset; moving each end half of it, fading
    to nothing ``taper_m`` away, joins them without a jog, a gap or an overlap.
    """
    step = b[0] - a[-1]
    a = a.copy()
    b = b.copy()
    if taper_m > 0:
        da = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(a[::-1], axis=0).T))])[::-1]  # distance to a's end
        db = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(b, axis=0).T))])  # distance from b's start
        a += np.clip(1.0 - da / taper_m, 0.0, 1.0)[:, None] * (0.5 * step)
        b -= np.clip(1.0 - db / taper_m, 0.0, 1.0)[:, None] * (0.5 * step)
        return np.vstack([a, b[1:]])
    return np.vstack([a, b])


@dataclass
class _Piece:
    chunk: int
    xy: FloatArray
    s0: float
    s1: float


def _join(pieces: list[_Piece], path: PathChainage, tolerance_m: float, link_gap_m: float, taper_m: float) -> list[FloatArray]:
    """Join the oriented pieces of one rail (or centre line) from consecutive chunks end to end.

    A piece continues the one before it when it comes from another chunk,
    starts at most ``link_gap_m`` after it ends (and not more than the
    tolerance before), and lies at the same lateral offset from the path
    within ``tolerance_m``.  Ends that meet within the tolerance are spliced;
    a short gap is bridged straight, as the detect stage links pieces.
    """
    out: list[FloatArray] = []
    cur: FloatArray | None = None
    cur_chunk = -1
    cur_s1 = 0.0
    for p in sorted(pieces, key=lambda q: (q.s0, q.chunk)):
        if cur is None:
            cur, cur_chunk, cur_s1 = p.xy, p.chunk, p.s1
            continue
        gap = p.s0 - cur_s1
        lat = path.lateral(np.vstack([cur[-1], p.xy[0]]))
        if p.chunk != cur_chunk and -tolerance_m <= gap <= link_gap_m and abs(lat[1] - lat[0]) <= tolerance_m:
            close = float(np.hypot(*(p.xy[0] - cur[-1]))) <= tolerance_m
            cur = _splice(cur, p.xy, taper_m) if close else np.vstack([cur, p.xy])
        else:
            out.append(cur)
            cur = p.xy
        cur_chunk, cur_s1 = p.chunk, p.s1
    if cur is not None:
        out.append(cur)
    return out


# --------------------------------------------------------------------------- per chunk
@dataclass
class _Chunk:
    """One chunk's lines, oriented along travel: full (for matching, statistics) and clipped to its core."""

    rails: dict[tuple[int, str], list[FloatArray]]
    centres: dict[int, list[FloatArray]]
    rails_core: dict[tuple[int, str], list[FloatArray]]
    centres_core: dict[int, list[FloatArray]]
    gauge: GaugeTable
    lead: NDArray[np.bool_]  # gauge points just before the core (in the overlap with the previous chunk)


def _orient(xy: FloatArray, path: PathChainage) -> tuple[FloatArray, bool]:
    s = path.chainage(np.vstack([xy[0], xy[-1]]))
    return (xy[::-1].copy(), True) if s[1] < s[0] else (np.asarray(xy, float), False)


def _prepare(vec: TrackVectors, core: Any, prev: Any | None, path: PathChainage, lead_m: float) -> _Chunk:
    """Orient a chunk's lines along travel, clip them to its core; its gauge points in the core (``prev``: the previous core)."""
    rails: dict[tuple[int, str], list[FloatArray]] = {}
    centres: dict[int, list[FloatArray]] = {}
    for r in vec.rails:
        if len(r.coords) < 2:
            continue
        xy, flipped = _orient(np.asarray(r.coords, float)[:, :2], path)
        side = _SWAP.get(r.side, r.side) if flipped else r.side
        rails.setdefault((int(r.track_id), side), []).append(xy)
    for c in vec.centerlines:
        if len(c.coords) < 2:
            continue
        xy, _ = _orient(np.asarray(c.coords, float)[:, :2], path)
        centres.setdefault(int(c.track_id), []).append(xy)

    def clip(lines: list[FloatArray]) -> list[FloatArray]:
        out = []
        for xy in lines:
            for part in _lines_of(shapely.intersection(shapely.LineString(xy), core)):
                part = _dedupe(part)
                if len(part) >= 2:
                    out.append(_orient(part, path)[0])
        return out

    rails_core = {k: v for k, v in ((k, clip(v)) for k, v in rails.items()) if v}
    centres_core = {k: v for k, v in ((k, clip(v)) for k, v in centres.items()) if v}
    g = vec.gauge
    lead = np.zeros(len(g), bool)
    if len(g):
        pts = shapely.points(np.asarray(g.xy, float)[:, :2])
        # A point on a cut belongs to the earlier chunk only.
        own = shapely.covers(core, pts)
        in_prev = shapely.covers(prev, pts) if prev is not None else np.zeros(len(g), bool)
        own &= ~in_prev
        # The points within a step before the cut may continue the earlier chunk's series evenly.
        lead = ~own & in_prev & (shapely.distance(core, pts) <= lead_m)
        g = g.take(own | lead)
        lead = lead[own | lead]
    return _Chunk(rails, centres, rails_core, centres_core, g, lead)


def _node_start(ch: _Chunk, track: int, path: PathChainage) -> tuple[float, float] | None:
    """Chainage and distance from the path where a chunk's track begins (in its core)."""
    lines = list(ch.centres_core.get(track, [])) + [x for (t, _), v in ch.rails_core.items() if t == track for x in v]
    if not lines:
        return None
    firsts = np.array([x[0] for x in lines])
    s = path.chainage(firsts)
    i = int(np.argmin(s))
    return float(s[i]), float(abs(path.lateral(firsts[i : i + 1])[0]))


def _ends(ch: _Chunk, track: int, path: PathChainage) -> tuple[FloatArray, float, FloatArray, float] | None:
    """First and last point of a track's clipped centre line (and their chainages)."""
    lines = ch.centres_core.get(track, [])
    if not lines:
        return None
    firsts = [x[0] for x in lines]
    lasts = [x[-1] for x in lines]
    s0 = path.chainage(np.array(firsts))
    s1 = path.chainage(np.array(lasts))
    i, j = int(np.argmin(s0)), int(np.argmax(s1))
    return firsts[i], float(s0[i]), lasts[j], float(s1[j])


def _side_offset(a_lines: list[FloatArray], b_lines: list[FloatArray], cut: Any, side: str, path: PathChainage) -> SideOffset:
    at_cut: float | None = None
    ca = next((c for c in (_crossing(x, cut) for x in a_lines) if c is not None), None)
    cb = next((c for c in (_crossing(x, cut) for x in b_lines) if c is not None), None)
    if ca is not None and cb is not None:
        (pa, ta), (pb, _) = ca, cb
        r = pb - pa
        at_cut = 1000.0 * float(ta[0] * r[1] - ta[1] * r[0])
    vals, where = [], []
    for a in a_lines:
        for b in b_lines:
            off, inside = Polyline(a).signed_offset(b)
            vals.append(off[inside])
            where.append(b[inside])
    v = np.concatenate(vals) if vals else np.zeros(0)
    if v.size < 2:
        return SideOffset(side, at_cut, None, None, 0.0)
    s = path.chainage(np.vstack(where))
    return SideOffset(
        side, at_cut, 1000.0 * float(np.median(v)), 1000.0 * float(np.sqrt(np.mean(v * v))), float(s.max() - s.min())
    )


# --------------------------------------------------------------------------- the merge
def merge_detections(
    chunks: Sequence[TrackVectors],
    cores: Sequence[Any],
    path_xy: NDArray[Any],
    *,
    gauge_step_m: float,
    tolerance_m: float = 0.3,
    link_gap_m: float = 2.0,
    taper_m: float = 2.0,
    max_turn_deg: float = 10.0,
) -> MergeResult:
    """Merge the detections of consecutive chunks into one set joined across the seams.

    Parameters
    ----------
    chunks
        Each chunk's vectors (its own track ids and chainage), in travel order.
    cores
        Each chunk's core polygon (project CRS); neighbours share their cut line.
    path_xy
        ``(n, 2)`` camera path in travel order (increasing chainage).
    gauge_step_m
        The detect stage's gauge step: at a seam the later chunk's series
        continues from its point nearest one step after the earlier chunk's
        last point (it may lie up to a step before the cut), so steps stay
        within half a step of it; defect stretches reach half a step beyond
        their ends.
    tolerance_m
        Two chunks' centre lines meeting at the cut this close continue one
        track; rail ends this close are spliced.
    link_gap_m
        Pieces whose ends are at most this far apart along the path (and
        laterally within ``tolerance_m``) are joined; a longer gap stays one.
    taper_m
        Length over which the few-centimetre step between two chunks' copies
        of a rail is shared out at a splice.
    max_turn_deg
        Largest angle between two chunks' centre lines at the cut for them to
        be one track.

    Returns
    -------
    MergeResult
        The merged vectors (global track ids 0.. in order of first appearance
        along the path), per-seam statistics and warnings.

    Raises
    ------
    ParameterError
        Chunks and cores differ in number, neighbouring cores share no edge,
        or the path is degenerate.
    """
    if len(chunks) != len(cores):
        raise ParameterError(f"{len(chunks)} chunk detections but {len(cores)} core polygons", hint="give one core per chunk, in travel order")
    path = PathChainage(path_xy)
    prepared = [_prepare(vec, core, cores[i - 1] if i else None, path, gauge_step_m) for i, (vec, core) in enumerate(zip(chunks, cores, strict=True))]
    warnings: list[str] = []
    from scipy.cluster.hierarchy import DisjointSet

    uf: DisjointSet = DisjointSet()  # over (chunk, the chunk's track id)
    for i, ch in enumerate(prepared):
        for t in set(ch.centres_core) | {t for t, _ in ch.rails_core}:
            uf.add((i, t))
    cos_turn = math.cos(math.radians(max_turn_deg))
    seams: list[SeamStats] = []
    matched_pairs: list[tuple[int, int, int, float | None]] = []  # (seam, track of i, track of i + 1, centre offset)
    for i in range(len(prepared) - 1):
        a, b = prepared[i], prepared[i + 1]
        cut = _cut_line(cores[i], cores[i + 1], i)
        s_cut = float(path.chainage(np.asarray(cut.centroid.coords))[0])
        cross_a = {t: c for t, v in a.centres.items() if (c := next((x for x in map(lambda centre_line: _crossing(centre_line, cut), v) if x), None))}
        cross_b = {t: c for t, v in b.centres.items() if (c := next((x for x in map(lambda centre_line: _crossing(centre_line, cut), v) if x), None))}
        cands = []
        for ta_, (pa, ua) in cross_a.items():
            for tb_, (pb, ub) in cross_b.items():
                d = float(np.hypot(*(pb - pa)))
                if d <= tolerance_m and float(ua @ ub) >= cos_turn:
                    cands.append((d, ta_, tb_, 1000.0 * float(ua[0] * (pb - pa)[1] - ua[1] * (pb - pa)[0])))
        used_a: set[int] = set()
        used_b: set[int] = set()
        pairs: list[tuple[int, int, float | None]] = []
        for _, ta_, tb_, centre_off in sorted(cands):
            if ta_ in used_a or tb_ in used_b:
                continue
            used_a.add(ta_)
            used_b.add(tb_)
            pairs.append((ta_, tb_, centre_off))
        # A track with no detection at the cut itself: its clipped ends, a short gap apart, at one offset from the path.
        ends_a = {t: e for t in a.centres_core if t not in used_a and (e := _ends(a, t, path)) is not None}
        ends_b = {t: e for t in b.centres_core if t not in used_b and (e := _ends(b, t, path)) is not None}
        late = []
        for ta_, ea in ends_a.items():
            for tb_, eb in ends_b.items():
                gap = eb[1] - ea[3]
                lat = path.lateral(np.vstack([ea[2], eb[0]]))
                if -tolerance_m <= gap <= link_gap_m and abs(lat[1] - lat[0]) <= tolerance_m and abs(ea[3] - s_cut) <= link_gap_m + tolerance_m:
                    late.append((abs(lat[1] - lat[0]), ta_, tb_))
        for _, ta_, tb_ in sorted(late):
            if ta_ in used_a or tb_ in used_b:
                continue
            used_a.add(ta_)
            used_b.add(tb_)
            pairs.append((ta_, tb_, None))
        for ta_, tb_, off in pairs:
            uf.add((i, ta_))
            uf.add((i + 1, tb_))
            uf.merge((i, ta_), (i + 1, tb_))
            matched_pairs.append((i, ta_, tb_, off))
        ended = sorted(t for t in cross_a if t not in used_a and (i, t) in uf)
        started = sorted(t for t in cross_b if t not in used_b and (i + 1, t) in uf)
        for t in ended:
            warnings.append(f"seam {i} (chunks {i}/{i + 1}): track {t} of chunk {i} reaches the cut with no continuation in chunk {i + 1}")
        for t in started:
            warnings.append(f"seam {i} (chunks {i}/{i + 1}): track {t} of chunk {i + 1} starts at the cut with no track of chunk {i} to join")
        seams.append(SeamStats(i, (i, i + 1), s_cut, [], ended, started))

    # Global ids in order of first appearance along the path.
    groups = {uf[next(iter(sub))]: sorted(sub) for sub in uf.subsets()}
    pending = []
    for root, nodes in groups.items():
        s = [x for x in (_node_start(prepared[c], t, path) for c, t in nodes) if x is not None]
        if s:
            pending.append((*min(s), root))
    pending.sort()
    order = []
    while pending:
        # Tracks that begin within a link gap of each other begin together: the one nearest the path first.
        near = [p for p in pending if p[0] <= pending[0][0] + link_gap_m]
        pick = min(near, key=lambda p: (p[1], p[0]))
        order.append(pick[2])
        pending.remove(pick)
    gid_of_root = {root: k for k, root in enumerate(order)}
    gid = {node: gid_of_root[uf[node]] for node in uf if uf[node] in gid_of_root}
    members = {g: sorted(n for n, h in gid.items() if h == g) for g in range(len(gid_of_root))}

    for seam_i, ta_, tb_, off in matched_pairs:
        a, b = prepared[seam_i], prepared[seam_i + 1]
        cut = _cut_line(cores[seam_i], cores[seam_i + 1], seam_i)
        sides = [
            _side_offset(a.rails.get((ta_, side), []), b.rails.get((tb_, side), []), cut, side, path)
            for side in ("left", "right")
            if (ta_, side) in a.rails and (tb_, side) in b.rails
        ]
        seams[seam_i].matched.append(SeamTrack(gid[(seam_i, ta_)], (ta_, tb_), off, sides))
    for seam in seams:
        seam.matched.sort(key=lambda t: t.track_id)

    out = TrackVectors()
    for g in range(len(gid_of_root)):
        nodes = members[g]
        for side in ("left", "right"):
            pieces = [
                _Piece(c, xy, *path.chainage(xy[[0, -1]]))
                for c, t in nodes for xy in prepared[c].rails_core.get((t, side), [])
            ]
            for xy in _join(pieces, path, tolerance_m, link_gap_m, taper_m):
                out.rails.append(RailLine(xy, g, side))
        pieces = [_Piece(c, xy, *path.chainage(xy[[0, -1]])) for c, t in nodes for xy in prepared[c].centres_core.get(t, [])]
        centre = _join(pieces, path, tolerance_m, link_gap_m, taper_m)
        out.centerlines += [CentreLine(xy, g) for xy in centre]
        if not centre:
            continue
        # Chainage runs along the merged centre line, across any gap in it (bridged straight).
        chain = np.vstack(centre)
        if len(chain) < 2 or _length(chain) <= 0:
            continue
        line = Polyline(chain)
        # Chunk by chunk in travel order: each chunk's own points (its core), the next chunk's
        # series starting at its point nearest one step after the last one kept, so the
        # steps stay near the gauge step across a seam and no stretch is measured twice.
        parts: list[GaugeTable] = []
        chs: list[FloatArray] = []
        last = -math.inf
        for c, t in nodes:
            gt, lead = prepared[c].gauge, prepared[c].lead
            if not len(gt):
                continue
            sel = np.flatnonzero(np.asarray(gt.track_id) == t)
            if not sel.size:
                continue
            ch_c = line.locate(gt.xy[sel, :2])[0]
            along = np.argsort(ch_c, kind="stable")
            take = []
            for k in along:
                if ch_c[k] < last + 0.5 * gauge_step_m - 1e-6 or (lead[sel[k]] and last == -math.inf):
                    continue
                take.append(int(k))
                last = float(ch_c[k])
            parts.append(gt.take(sel[take]))
            chs.append(ch_c[take])
        if not parts:
            continue
        gtab = GaugeTable(*(np.concatenate([getattr(x, f) for x in parts]) for f in ("xy", "track_id", "chainage_m", "gauge_mm", "deviation_mm", "status")))
        gauge_ch = np.concatenate(chs)
        idx = np.argsort(gauge_ch, kind="stable")
        gtab = gtab.take(idx)
        gch = gauge_ch[idx]
        gtab.xy = line.at(gch)
        gtab.chainage_m = gch
        gtab.track_id = np.full(len(idx), g, np.int64)
        status = np.asarray(gtab.status).astype(str)
        gtab.status = status.astype(object)
        out.gauge = _concat_gauge(out.gauge, gtab)
        for defect in tc.defect_stretches_along(line.xy, gch, np.asarray(gtab.deviation_mm, float), status, gauge_step_m):
            out.defects.append(DefectLine(defect.line, g, defect.from_m, defect.to_m, defect.max_deviation_mm, defect.status))
    return MergeResult(out, seams, warnings, members)


def _concat_gauge(a: GaugeTable, b: GaugeTable) -> GaugeTable:
    if not len(a):
        return b
    return GaugeTable(
        np.vstack([a.xy, b.xy]), np.concatenate([a.track_id, b.track_id]), np.concatenate([a.chainage_m, b.chainage_m]),
        np.concatenate([a.gauge_mm, b.gauge_mm]), np.concatenate([a.deviation_mm, b.deviation_mm]),
        np.concatenate([a.status, b.status]),
    )


def seam_offsets_abs_mm(seams: Sequence[SeamStats]) -> FloatArray:
    """The absolute overlap median offsets (mm) of every matched rail at every seam, in seam order."""
    return np.abs(np.concatenate([s.offsets_mm for s in seams])) if seams else np.zeros(0)
