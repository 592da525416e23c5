"""Cutting a campaign into overlapping chunks along the line, and who owns what.

A long campaign is mapped in chunks (issue 9): each chunk is a run of
consecutive frames covering ``length_m`` of track or less, overlapping its
neighbours by ``overlap_m``, mapped on its own (key frames, SfM, ortho,
rails) and merged afterwards.  The merge needs a partition of the corridor:
chunk *i* owns its *core*, the corridor between two cut lines across the
track, each in the middle of an overlap, so that every point of the corridor
belongs to exactly one chunk and the overlaps are used only to join the
seams.

Distances are measured along the camera path (the chainage of a frame is the
horizontal distance travelled since the first frame with a position).  Frames
without a GNSS position (before the first fix, in an outage) cannot be
georeferenced; runs of them become chunks of kind ``no_gnss``, reported and
not mapped.  A chunk never spans two videos.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import shapely
from numpy.typing import NDArray

__all__ = ["CampaignPath", "ChunkPlan", "ChunkSpan", "campaign_path", "core_polygon", "core_polygons", "plan_chunks", "plan_corridor"]

FloatArray = NDArray[np.float64]

ChunkKind = Literal["track", "no_gnss"]


@dataclass(frozen=True)
class ChunkSpan:
    """One chunk of a campaign.

    Attributes
    ----------
    index
        Position of the chunk in travel order (0, 1, ...).
    kind
        ``track``: frames with positions, to be mapped; ``no_gnss``: frames
        without a GNSS position, reported and not mapped.
    first_frame, last_frame
        Global frame numbers (inclusive) of ingest's frames.csv.
    video
        Index of the video (``inputs.video``) the frames are in.
    start_m, end_m
        Chainage of the first and last frame along the camera path (m).
    cut_before_m, cut_after_m
        Chainage of the cut lines that bound the chunk's core (m); None at
        the ends of the campaign (the core then runs on beyond the path).
    """

    index: int
    kind: ChunkKind
    first_frame: int
    last_frame: int
    video: int
    start_m: float
    end_m: float
    cut_before_m: float | None
    cut_after_m: float | None

    @property
    def frames(self) -> int:
        """Number of frames in the chunk."""
        return self.last_frame - self.first_frame + 1

    @property
    def name(self) -> str:
        """Folder name of the chunk (``c0000``, ``c0001`` ...)."""
        return f"c{self.index:04d}"


@dataclass(frozen=True)
class CampaignPath:
    """The camera path with its chainage: where the frames were, in travel order.

    Attributes
    ----------
    xy
        (n, 2) easting, northing of the positioned frames.
    chainage
        (n,) distance travelled (m), non-decreasing.
    """

    xy: FloatArray
    chainage: FloatArray

    @property
    def length_m(self) -> float:
        """Chainage of the last position."""
        return float(self.chainage[-1]) if len(self.chainage) else 0.0

    def point_at(self, s: float | FloatArray) -> FloatArray:
        """Position(s) at chainage ``s``, extrapolated along the end directions beyond the path."""
        s_arr = np.atleast_1d(np.asarray(s, dtype=np.float64))
        x = np.interp(s_arr, self.chainage, self.xy[:, 0])
        y = np.interp(s_arr, self.chainage, self.xy[:, 1])
        out = np.stack([x, y], axis=1)
        before, after = s_arr < self.chainage[0], s_arr > self.chainage[-1]
        if before.any():
            out[before] = self.xy[0] + np.outer(s_arr[before] - self.chainage[0], self.direction_at(float(self.chainage[0])))
        if after.any():
            out[after] = self.xy[-1] + np.outer(s_arr[after] - self.chainage[-1], self.direction_at(float(self.chainage[-1])))
        return out if np.ndim(s) else out[0]

    def direction_at(self, s: float, chord_m: float = 2.0) -> FloatArray:
        """Unit direction of travel at chainage ``s`` (over a chord of ``chord_m``, so GNSS noise does not tilt it)."""
        lo = max(float(self.chainage[0]), min(s - chord_m / 2, float(self.chainage[-1]) - chord_m))
        hi = min(float(self.chainage[-1]), lo + chord_m)
        a = np.array([np.interp(lo, self.chainage, self.xy[:, 0]), np.interp(lo, self.chainage, self.xy[:, 1])])
        b = np.array([np.interp(hi, self.chainage, self.xy[:, 0]), np.interp(hi, self.chainage, self.xy[:, 1])])
        d = b - a
        norm = float(np.hypot(*d))
        if norm < 1e-9:
            return np.array([1.0, 0.0])
        return d / norm

    def decimated(self, step_m: float) -> CampaignPath:
        """The path resampled every ``step_m`` of chainage (plus its last point)."""
        if len(self.chainage) < 2 or self.length_m <= 0:
            return self
        s = np.append(np.arange(self.chainage[0], self.chainage[-1], step_m), self.chainage[-1])
        return CampaignPath(self.point_at(s), s)


def campaign_path(e: FloatArray, n: FloatArray) -> tuple[CampaignPath, FloatArray]:
    """The camera path of the positioned frames and the chainage of every frame.

    Parameters
    ----------
    e, n
        Per frame (in frame order) the camera position; NaN where unknown.

    Returns
    -------
    path
        The positioned frames' path (an outage is bridged by a straight line).
    chainage
        Per frame the distance travelled (m); NaN where the position is unknown.

    Raises
    ------
    ValueError
        If fewer than two frames have a position.
    """
    e = np.asarray(e, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    known = np.isfinite(e) & np.isfinite(n)
    if known.sum() < 2:
        raise ValueError("fewer than two frames have a position")
    xy = np.stack([e[known], n[known]], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    chainage = np.full(len(e), np.nan)
    chainage[known] = s
    return CampaignPath(xy, s), chainage


def _runs(keys: NDArray[np.int64]) -> list[tuple[int, int]]:
    """(first, last) row of each run of equal consecutive keys."""
    if len(keys) == 0:
        return []
    breaks = np.flatnonzero(np.diff(keys) != 0)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(keys) - 1]])
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def plan_chunks(
    frame: NDArray[np.int64],
    video: NDArray[np.int64],
    chainage: FloatArray,
    positioned: NDArray[np.bool_],
    length_m: float,
    overlap_m: float,
) -> list[ChunkSpan]:
    """Cut the frames into chunks of at most ``length_m`` overlapping by ``overlap_m``.

    Each run of consecutive positioned frames of one video (a *segment*) is
    cut into the fewest equal chunks of at most ``length_m``, each
    overlapping the next by ``overlap_m``; each run of frames without a
    position becomes one ``no_gnss`` chunk.  Cut lines lie in the middle of
    each overlap, and between two segments in the middle of what separates
    them, so the cores partition the corridor.

    Parameters
    ----------
    frame
        Global frame numbers, increasing.
    video
        Video index per frame.
    chainage
        Per frame the distance travelled (m), NaN without a position (see
        :func:`campaign_path`).
    positioned
        Per frame whether it has a usable GNSS position (ingest's ``gnss_ok``
        and a finite chainage).
    length_m, overlap_m
        Longest chunk and the overlap of neighbours (m); ``0 <= overlap_m < length_m``.

    Returns
    -------
    list of ChunkSpan
        In frame order, indexed 0, 1, ...

    Raises
    ------
    ValueError
        On inconsistent array lengths or bad lengths.
    """
    frame = np.asarray(frame, dtype=np.int64)
    video = np.asarray(video, dtype=np.int64)
    chainage = np.asarray(chainage, dtype=np.float64)
    ok = np.asarray(positioned, dtype=bool) & np.isfinite(chainage)
    if not (len(frame) == len(video) == len(chainage) == len(ok)):
        raise ValueError("frame, video, chainage and positioned must have the same length")
    if not (length_m > 0 and 0 <= overlap_m < length_m):
        raise ValueError(f"need 0 <= overlap_m ({overlap_m}) < length_m ({length_m})")
    # A segment key changes at every video change and every change of positioned-ness.
    key = np.concatenate([[0], np.cumsum((np.diff(video) != 0) | (np.diff(ok.astype(np.int64)) != 0) | (np.diff(frame) != 1))])
    pieces: list[tuple[ChunkKind, int, int, float, float]] = []  # kind, first row, last row, start_m, end_m
    for r0, r1 in _runs(key):
        if not ok[r0]:
            pieces.append(("no_gnss", r0, r1, math.nan, math.nan))
            continue
        s0, s1 = float(chainage[r0]), float(chainage[r1])
        span = s1 - s0
        count = max(1, math.ceil((span - overlap_m) / (length_m - overlap_m) - 1e-9))
        step = (span - overlap_m) / count if count > 1 else span
        s = chainage[r0 : r1 + 1]
        for k in range(count):
            a = s0 + k * step
            b = s1 if k == count - 1 else a + step + overlap_m
            rows = np.flatnonzero((s >= a - 1e-9) & (s <= b + 1e-9)) + r0
            pieces.append(("track", int(rows[0]), int(rows[-1]), float(chainage[rows[0]]), float(chainage[rows[-1]])))
    # Cuts: in the middle of an overlap (within a segment), else midway between neighbours.
    cuts: list[float] = []
    track_idx = [i for i, p in enumerate(pieces) if p[0] == "track"]
    for a, b in zip(track_idx, track_idx[1:], strict=False):
        end_a, start_b = pieces[a][4], pieces[b][3]
        cuts.append(0.5 * (end_a + start_b))
    chunks: list[ChunkSpan] = []
    t = 0  # index into track pieces
    for i, (kind, r0, r1, sa, sb) in enumerate(pieces):
        if kind == "track":
            before = cuts[t - 1] if t > 0 else None
            after = cuts[t] if t < len(cuts) else None
            t += 1
        else:
            before = after = None
        chunks.append(ChunkSpan(i, kind, int(frame[r0]), int(frame[r1]), int(video[r0]), sa, sb, before, after))
    return chunks


def core_polygon(
    path_xy: NDArray[np.float64] | CampaignPath,
    from_m: float,
    to_m: float,
    half_width_m: float,
    extend_m: float = 50.0,
    step_m: float = 1.0,
) -> shapely.Polygon:
    """The corridor between two cut lines across the path: a chunk's core.

    Each cut is perpendicular to the path at its chainage (the direction of
    travel over a 2 m chord, so GNSS noise does not tilt it), and the sides
    are the path offset by ``half_width_m``; two cores sharing a cut
    chainage share that edge exactly.  A cut at or before the path's start
    (at or after its end) moves ``extend_m`` beyond it, straight on.

    Parameters
    ----------
    path_xy
        The path, ``(n, 2)`` (e, n) in travel order, or a :class:`CampaignPath`.
    from_m, to_m
        Chainages of the two cuts (m), ``from_m < to_m``.
    half_width_m
        Half width of the corridor (m); keep it below the smallest curve radius.
    extend_m
        How far the end cores run on beyond the path (m).
    step_m
        Vertex spacing of the sides (m).

    Raises
    ------
    ValueError
        An empty core (``to_m <= from_m``).
    """
    path = path_xy if isinstance(path_xy, CampaignPath) else campaign_path(path_xy[:, 0], path_xy[:, 1])[0]
    first, last = float(path.chainage[0]), float(path.chainage[-1])
    a = from_m if from_m > first else first - extend_m
    b = to_m if to_m < last else last + extend_m
    if not b > a:
        raise ValueError(f"core from {from_m} m to {to_m} m is empty")
    inner = np.arange(math.floor(a / step_m) * step_m + step_m, b, step_m)
    s = np.concatenate([[a], inner[inner < b - 1e-6], [b]])
    p = path.point_at(s).reshape(-1, 2)
    d = np.array([path.direction_at(float(v)) for v in s])
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)  # left of travel
    ring = np.concatenate([p + half_width_m * normal, (p - half_width_m * normal)[::-1]])
    poly = shapely.Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
        if not isinstance(poly, shapely.Polygon):
            poly = max(shapely.get_parts(poly), key=lambda g: g.area)
    return poly


def core_polygons(
    path: CampaignPath,
    chunks: list[ChunkSpan],
    half_width_m: float,
    extend_m: float,
    step_m: float = 1.0,
) -> list[shapely.Polygon | None]:
    """The core of each ``track`` chunk (:func:`core_polygon` between its cuts); None for ``no_gnss`` chunks.

    Neighbouring cores share their cut line, so the cores tile the corridor
    without gaps or overlaps; the first and the last run on ``extend_m``
    beyond the path's ends.
    """
    out: list[shapely.Polygon | None] = []
    for ch in chunks:
        if ch.kind != "track":
            out.append(None)
            continue
        a = ch.cut_before_m if ch.cut_before_m is not None else -math.inf
        b = ch.cut_after_m if ch.cut_after_m is not None else math.inf
        out.append(core_polygon(path, a, b, half_width_m, extend_m, step_m))
    return out


@dataclass(frozen=True)
class ChunkPlan:
    """The chunks of a project and the path their chainage runs along."""

    chunks: list[ChunkSpan]
    path: CampaignPath
    rows: list[tuple[int, int]]  # per chunk, its first and last row in frames.csv
    video_time_s: list[tuple[float, float]]

    @property
    def mapped(self) -> list[ChunkSpan]:
        """The chunks that have positions (to be mapped)."""
        return [c for c in self.chunks if c.kind == "track"]


def plan_corridor(
    frame: NDArray[np.int64],
    video: NDArray[np.int64],
    e: FloatArray,
    n: FloatArray,
    gnss_ok: NDArray[np.bool_],
    video_time_s: FloatArray,
    length_m: float,
    overlap_m: float,
) -> ChunkPlan | None:
    """The chunks of a campaign, or None when it is mapped whole.

    A campaign is chunked when its camera path needs more than one chunk
    with positions of ``length_m`` (overlapping by ``overlap_m``).

    Parameters
    ----------
    frame, video, e, n, gnss_ok, video_time_s
        The columns of ``ingest/frames.csv``, one entry per row: global
        frame number, video index, position (NaN without one), whether the
        GNSS fix is usable, time in its video (s).
    length_m, overlap_m
        ``chunks.length_m`` and ``chunks.overlap_m``.

    Returns
    -------
    ChunkPlan or None
        None when fewer than two positions make a path, or one chunk holds
        every positioned frame.
    """
    try:
        cpath, chainage = campaign_path(e, n)
    except ValueError:
        return None
    spans = plan_chunks(frame, video, chainage, gnss_ok, length_m, overlap_m)
    if sum(c.kind == "track" for c in spans) <= 1:
        return None
    row_of = {int(f): i for i, f in enumerate(frame)}
    rows = [(row_of[c.first_frame], row_of[c.last_frame]) for c in spans]
    times = [(float(video_time_s[a]), float(video_time_s[b])) for a, b in rows]
    return ChunkPlan(spans, cpath, rows, times)
