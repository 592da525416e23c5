"""The 2.5-D surface of the track corridor: a track axis, the ground, and the rail heads.

Everything lives in *track coordinates* of an axis fitted to the camera
centres (the camera rides above the track): chainage ``s`` along the axis and
lateral offset ``d`` (left positive), heights ``z`` in the model's (local)
frame.  Gridding the ground in ``(s, d)`` keeps the surface model's size
proportional to the corridor's length rather than to its bounding box.

The surface is ``ground(s, d)`` — the sparse points, robustly gridded
(points standing above the local ground removed, a median per cell, gaps
filled by normalised convolution) — raised to ``rail top`` inside each rail
head's lateral band.  The rail heads cannot come from the sparse points
alone: a forward-moving camera triangulates features on a line parallel to
its motion poorly, and SfM finds few features on a polished head.  So their
height is the sleeper-level surface plus the rail height (or the raised
sparse points where there are enough of them), and their lateral place is
measured in the images (:func:`locate_rail_edge`, in :mod:`railsight.core.true_ortho`'s
renderings at rail-top height, where the head shows at its true place
whatever the lateral offset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "GroundGrid",
    "RailBand",
    "TrackAxis",
    "TrackSurface",
    "grid_ground",
    "locate_rail_edge",
    "rail_top_heights",
    "savgol_interp",
    "theil_sen",
    "track_axis",
]


@dataclass(frozen=True)
class TrackAxis:
    """A smooth polyline with chainage, unit tangents and left normals at each vertex.

    Attributes
    ----------
    xy
        ``(N, 2)`` vertices, evenly spaced by ``step`` along the line.
    s
        ``(N,)`` chainage of each vertex (0 at the first).
    tangent, normal
        ``(N, 2)`` unit direction of travel and its left normal.
    step
        Vertex spacing (m).
    """

    xy: FloatArray
    s: FloatArray
    tangent: FloatArray
    normal: FloatArray
    step: float

    @property
    def length(self) -> float:
        """Length of the axis (m)."""
        return float(self.s[-1])

    def to_track(self, x: NDArray, y: NDArray) -> tuple[FloatArray, FloatArray]:
        """Chainage and lateral offset of points ``(x, y)`` (any shape); beyond the ends: extrapolated."""
        from scipy.spatial import cKDTree

        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        tree = getattr(self, "_tree", None)
        if tree is None:
            tree = cKDTree(self.xy)
            object.__setattr__(self, "_tree", tree)
        pts = np.stack([x.ravel(), y.ravel()], axis=1)
        _, k = tree.query(pts)
        rel = pts - self.xy[k]
        s = self.s[k] + np.sum(rel * self.tangent[k], axis=1)
        d = np.sum(rel * self.normal[k], axis=1)
        return s.reshape(x.shape), d.reshape(x.shape)

    def frame_at(self, s: NDArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Point ``(…, 2)``, tangent and normal of the axis at chainages ``s`` (linear between vertices)."""
        s = np.asarray(s, dtype=np.float64)
        xy = np.stack([np.interp(s, self.s, self.xy[:, i]) for i in (0, 1)], axis=-1)
        # Extrapolate linearly beyond the ends along the end tangents.
        lo, hi = s < self.s[0], s > self.s[-1]
        xy[lo] = self.xy[0] + (s[lo] - self.s[0])[:, None] * self.tangent[0]
        xy[hi] = self.xy[-1] + (s[hi] - self.s[-1])[:, None] * self.tangent[-1]
        t = np.stack([np.interp(s, self.s, self.tangent[:, i]) for i in (0, 1)], axis=-1)
        t /= np.linalg.norm(t, axis=-1, keepdims=True)
        n = np.stack([-t[..., 1], t[..., 0]], axis=-1)
        return xy, t, n

    def to_world(self, s: NDArray, d: NDArray) -> tuple[FloatArray, FloatArray]:
        """``(x, y)`` of track coordinates ``(s, d)``."""
        xy, _, n = self.frame_at(np.asarray(s, dtype=np.float64).ravel())
        p = xy + np.asarray(d, dtype=np.float64).ravel()[:, None] * n
        shape = np.shape(s)
        return p[:, 0].reshape(shape), p[:, 1].reshape(shape)


def savgol_interp(x: NDArray, window: int, order: int) -> FloatArray:
    """Savitzky-Golay smoothing along axis 0 with the ends fitted (SciPy's ``savgol_filter(..., mode="interp")``).

    Written here because importing ``scipy.signal`` costs more CPU than the ortho stage's
    whole surface fit (about 1.2 s).  Inside, each value is the local least-squares polynomial
    of degree ``order`` over ``window`` (odd) samples evaluated at its centre; the first and last
    ``window // 2`` values come from one such polynomial fitted to the first / last ``window``
    samples.

    Parameters
    ----------
    x
        ``(n, ...)`` samples, ``n >= window``.
    window, order
        Odd window length and polynomial degree (``order < window``).
    """
    from scipy.ndimage import convolve1d

    a = np.asarray(x, dtype=np.float64)
    half = window // 2
    pos = np.arange(-half, window - half, dtype=np.float64)
    coeffs = np.linalg.lstsq(pos[None, :] ** np.arange(order + 1, dtype=np.float64)[:, None],
                             np.eye(order + 1)[0], rcond=None)[0]
    out = convolve1d(a, coeffs[::-1], axis=0, mode="constant")
    flat = a.reshape(len(a), -1)
    t = np.arange(window, dtype=np.float64)
    for lo, hi in ((0, half), (len(a) - half, len(a))):
        start = 0 if lo == 0 else len(a) - window
        poly = np.polyfit(t, flat[start:start + window], order)
        vals = np.vander(t[lo - start:hi - start], order + 1) @ poly
        out[lo:hi] = vals.reshape((hi - lo, *a.shape[1:]))
    return out


def theil_sen(x: NDArray, y: NDArray) -> tuple[float, float]:
    """Theil-Sen line ``(slope, intercept)`` of ``y`` on ``x``: SciPy's ``theilslopes`` (``method="separate"``).

    The median of the pairwise slopes; the intercept ``median(y) - slope * median(x)``.  Written
    here to spare the ortho stage the import of ``scipy.stats`` (about 0.9 s of CPU).
    """
    xa = np.asarray(x, dtype=np.float64).ravel()
    ya = np.asarray(y, dtype=np.float64).ravel()
    dx = xa[:, None] - xa
    dy = ya[:, None] - ya
    pos = dx > 0
    slope = float(np.median(dy[pos] / dx[pos]))
    return slope, float(np.median(ya) - slope * np.median(xa))


def track_axis(centres: NDArray, smooth_m: float = 4.0, step: float = 0.05, behind_m: float = 2.0, ahead_m: float = 6.0) -> TrackAxis:
    """A smooth axis through camera centres given in the order of travel.

    Parameters
    ----------
    centres
        ``(M, 2|3)`` camera centres (only x, y are used), in travel order.
    smooth_m
        Half-width of the local quadratic (Savitzky-Golay) smoothing of the centres (vibration, noise).
    step
        Vertex spacing of the result.
    behind_m, ahead_m
        Straight extensions before the first and after the last centre.

    Raises
    ------
    ValueError
        Fewer than two distinct centres.
    """
    c = np.asarray(centres, dtype=np.float64)[:, :2]
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-3])
    c = c[keep]
    if len(c) < 2:
        raise ValueError("need two distinct camera centres for a track axis")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    coarse = 0.25
    sc = np.arange(0.0, arc[-1] + 1e-9, coarse)
    if sc[-1] < arc[-1]:
        sc = np.append(sc, arc[-1])
    xy = np.stack([np.interp(sc, arc, c[:, i]) for i in (0, 1)], axis=1)
    window = 2 * int(round(smooth_m / coarse)) + 1
    if smooth_m > 0 and len(sc) > 5:
        # A local quadratic fit: smooths vibration and noise without cutting the corners of a curve
        # (a Gaussian would pull the axis inward by sigma^2 / 2R), and fits the ends instead of padding them.
        window = min(window, len(sc) - (1 - len(sc) % 2))
        if window > 3:
            xy = savgol_interp(xy, window, 2)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    t0 = (xy[1] - xy[0]) / np.linalg.norm(xy[1] - xy[0])
    t1 = (xy[-1] - xy[-2]) / np.linalg.norm(xy[-1] - xy[-2])
    s_new = np.arange(-behind_m, arc[-1] + ahead_m + 1e-9, step)
    pts = np.stack([np.interp(s_new, arc, xy[:, i]) for i in (0, 1)], axis=1)
    lo, hi = s_new < 0, s_new > arc[-1]
    pts[lo] = xy[0] + s_new[lo, None] * t0
    pts[hi] = xy[-1] + (s_new[hi] - arc[-1])[:, None] * t1
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    nrm = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    return TrackAxis(pts, s_new - s_new[0], tan, nrm, step)


@dataclass(frozen=True)
class GroundGrid:
    """Ground heights on a regular ``(s, d)`` grid.

    Attributes
    ----------
    s0, ds, d0, dd
        Chainage and offset of the first node, and the node spacing.
    z
        ``(ns, nd)`` heights (float32).
    support
        ``(ns, nd)`` number of sparse points that fell in each cell.
    """

    s0: float
    ds: float
    d0: float
    dd: float
    z: NDArray[np.float32]
    support: NDArray[np.int32]

    def height(self, s: NDArray, d: NDArray) -> NDArray[np.float32]:
        """Bilinear ground height at ``(s, d)`` (clamped at the grid's edges)."""
        import cv2

        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        if s.size == 0:
            return np.zeros(s.shape, np.float32)
        fi = (s - self.s0) / self.ds
        fj = (d - self.d0) / self.dd
        # Only the rows the points need (cv2.remap wants a source below 32767 rows).
        i0 = int(np.clip(np.floor(np.nanmin(fi)) - 1, 0, self.z.shape[0] - 1))
        i1 = int(np.clip(np.ceil(np.nanmax(fi)) + 2, i0 + 1, self.z.shape[0]))
        src = np.ascontiguousarray(self.z[i0:i1])
        mx = fj.astype(np.float32).reshape(1, -1) if s.ndim != 2 else fj.astype(np.float32)
        my = (fi - i0).astype(np.float32).reshape(1, -1) if s.ndim != 2 else (fi - i0).astype(np.float32)
        out = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(s.shape).astype(np.float32)


def grid_ground(
    s: NDArray, d: NDArray, z: NDArray, s_range: tuple[float, float], half_width: float, cell: float, max_above: float
) -> GroundGrid:
    """Robust ground heights from scattered points in track coordinates.

    The local ground of a cell is the median, over its 5 x 5 neighbourhood, of
    the cells' 25th-percentile heights; points more than ``max_above`` above
    it (rails, masts, catenary) are dropped and the median of the rest is
    taken; empty cells are filled by normalised Gaussian convolution with
    growing widths (so a gap takes its neighbours' heights), and the result
    is smoothed by half a cell.

    Parameters
    ----------
    s, d, z
        Point coordinates (track frame) and heights.
    s_range
        Chainages to cover.
    half_width
        Offsets ``[-half_width, half_width]`` to cover.
    cell
        Grid spacing (m).
    max_above
        Points this far above their cell's low percentile are not ground.

    Raises
    ------
    ValueError
        If no point falls inside the grid.
    """
    from scipy.ndimage import gaussian_filter

    s0, s1 = s_range
    ns = max(2, int(math.ceil((s1 - s0) / cell)) + 1)
    nd = max(2, int(math.ceil(2 * half_width / cell)) + 1)
    d0 = -half_width
    i = np.rint((np.asarray(s) - s0) / cell).astype(np.int64)
    j = np.rint((np.asarray(d) - d0) / cell).astype(np.int64)
    zz = np.asarray(z, dtype=np.float64)
    ok = (i >= 0) & (i < ns) & (j >= 0) & (j < nd) & np.isfinite(zz)
    if not ok.any():
        raise ValueError("no sparse point lies inside the corridor")
    flat = i[ok] * nd + j[ok]
    zz = zz[ok]
    order = np.lexsort((zz, flat))
    flat, zz = flat[order], zz[order]
    starts = np.flatnonzero(np.concatenate([[True], flat[1:] != flat[:-1]]))
    ends = np.concatenate([starts[1:], [len(flat)]])
    # First pass: a low percentile per cell, then the local ground as the median of those over
    # 5 x 5 cells, so that a cell full of mast or rail points still gets the ground of its neighbours.
    low = np.full(ns * nd, np.nan)
    low[flat[starts]] = zz[starts + (0.25 * (ends - starts - 1)).astype(np.int64)]
    low2 = low.reshape(ns, nd)
    pad = np.pad(low2, 2, mode="constant", constant_values=np.nan)
    shifted = np.stack([pad[i : i + ns, j : j + nd] for i in range(5) for j in range(5)])
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            local = np.nanmedian(shifted, axis=0).ravel()
    value = np.full(ns * nd, np.nan)
    support = np.zeros(ns * nd, np.int32)
    # Each cell's heights are sorted, so the ground points (not above local + max_above) are a prefix
    # of its run, and their median is the middle of that prefix (all cells at once: one per loop
    # iteration cost more than the rest of the surface).
    kept = np.add.reduceat((zz <= local[flat] + max_above).astype(np.int64), starts)
    has = kept > 0
    lo = starts[has] + (kept[has] - 1) // 2
    hi = starts[has] + kept[has] // 2
    value[flat[starts[has]]] = (zz[lo] + zz[hi]) / 2.0
    support[flat[starts[has]]] = kept[has]
    value_grid = value.reshape(ns, nd)
    have = np.isfinite(value_grid)
    filled = np.where(have, value_grid, 0.0)
    weight = have.astype(np.float64)
    out = filled.copy()
    missing = ~have
    for sigma in (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0):
        if not missing.any():
            break
        num = gaussian_filter(filled, sigma, mode="nearest")
        den = gaussian_filter(weight, sigma, mode="nearest")
        fill = missing & (den > 1e-6)
        out[fill] = num[fill] / den[fill]
        missing &= ~fill
    if missing.any():
        out[missing] = float(np.median(value_grid[have]))
    out = gaussian_filter(out, 0.5, mode="nearest")
    return GroundGrid(float(s0), float(cell), float(d0), float(cell), out.astype(np.float32), support.reshape(ns, nd))


#: A station's rail top this far from the line's robust grade is an outlier (m).
OUTLIER_TOP_M = 0.05


def rail_top_heights(
    s: NDArray, d: NDArray, z: NDArray, stations: NDArray, ground: GroundGrid, inner: float, head: float,
    rail_height: float, window: float, min_points: int = 8, level_percentile: float = 85.0, smooth_m: float = 0.0,
) -> FloatArray:
    """Rail-top height at each station: the raised sparse points over the heads, else sleeper level + ``rail_height``.

    Sleeper level is the ``level_percentile`` of the points between the
    rails no higher than half a rail height above the ground grid (sleeper
    tops stand a few centimetres above the ballast); raised
    points are those within the head bands ``inner .. inner + head``
    standing between half and one and a half rail heights above it.
    Stations without enough of either are interpolated from the others.
    With ``smooth_m`` the heights are then smoothed along the line (a running
    median, then a local straight-line fit, over ``smooth_m``): the grade
    changes over hundreds of metres, while one station's estimate rests on a
    few dozen noisy points, and a rail-top error moves both rails' images
    sideways (about 1 mm of gauge per mm of height from a 2.5 m camera).
    Before smoothing, stations more than :data:`OUTLIER_TOP_M` (or three
    robust sigmas) off a robust straight-line fit are replaced from their
    neighbours.
    """
    s = np.asarray(s)
    d = np.asarray(d)
    z = np.asarray(z)
    out = np.full(len(stations), np.nan)
    for k, sk in enumerate(stations):
        near = np.abs(s - sk) <= window / 2
        floor = float(ground.height(np.array([sk]), np.array([0.0]))[0])
        # Only points near the ground count for the sleepers: mis-triangulated points 1-2 m up between
        # the rails (a quarter of a station's points under the first cameras of a start from standstill,
        # matrix seed 14) would otherwise pull the percentile up with them (rail tops 1.5 m high).
        mid = near & (np.abs(d) < inner - 0.05) & (z <= floor + 0.5 * rail_height)
        if mid.sum() >= min_points:
            sleeper = float(np.percentile(z[mid], level_percentile))
        else:
            sleeper = floor
        # Raised points over the head bands, but not what stands far above a rail (a mast, a sign,
        # the catenary, or points under the first camera that the images barely see).
        on_head = (
            near & (np.abs(d) >= inner - 0.01) & (np.abs(d) <= inner + head + 0.01)
            & (z > sleeper + 0.5 * rail_height) & (z < sleeper + 1.5 * rail_height)
        )
        if on_head.sum() >= min_points:
            out[k] = float(np.median(z[on_head]))
        else:
            out[k] = sleeper + rail_height
    bad = ~np.isfinite(out)
    if bad.all():
        out[:] = 0.0
    elif bad.any():
        out[bad] = np.interp(np.asarray(stations)[bad], np.asarray(stations)[~bad], out[~bad])
    if smooth_m > 0 and len(out) >= 3:
        from scipy.ndimage import median_filter

        st = np.asarray(stations, dtype=np.float64)
        # Stations far off the line's robust grade (points under the first camera that the images
        # barely see, a cluster on a mast) are dropped before smoothing, so they do not spread.
        slope, icpt = theil_sen(st, out)
        off = np.abs(out - (icpt + slope * st))
        keep = off <= max(OUTLIER_TOP_M, 3.0 * 1.4826 * float(np.median(off)))
        if keep.sum() >= 2 and not keep.all():
            out = np.interp(st, st[keep], out[keep])
        step = float(np.median(np.diff(np.asarray(stations, dtype=np.float64))))
        k = max(3, int(round(smooth_m / max(step, 1e-6))) | 1)
        k = min(k, len(out) if len(out) % 2 else len(out) - 1)
        if k >= 3:
            out = savgol_interp(median_filter(out, size=k, mode="nearest"), k, 1)
    return out


def locate_rail_edge(
    profile: NDArray, step: float, offsets0: float, head: float, outward: int, bright_head: bool = True
) -> tuple[float, float]:
    """Running-edge offset of a rail head in a cross-track intensity profile.

    The head is a band ``head`` wide that differs in brightness from both of
    its sides (brighter, as a polished head is, unless ``bright_head`` is
    False); the score of a candidate running edge ``e`` is the weaker of the
    rise at ``e`` and the fall at ``e + head`` (outward), 0 where either is
    missing, which peaks when both edges of the band sit on the candidate's.  Sub-sample
    position by a parabola through the peak.

    Parameters
    ----------
    profile
        Intensities at offsets ``offsets0 + step * k`` (k = 0 …).
    step
        Sample spacing (m).
    offsets0
        Offset of the first sample.
    head
        Width of the head (m).
    outward
        +1 when offsets grow outward from the track centre (left rail), -1 when they shrink (right rail).
    bright_head
        The head is brighter than its surroundings (polished); False for a dark (rusty) head.

    Returns
    -------
    tuple
        (running-edge offset, score); NaN offset where the profile is too short or flat.
    """
    p = np.asarray(profile, dtype=np.float64)
    n = len(p)
    w = int(round(head / step))
    if n < w + 5 or not np.all(np.isfinite(p)):
        return math.nan, 0.0
    g = np.gradient(p)
    # In the outward direction: the inner edge of a bright head rises, its outer edge falls.
    if outward < 0:
        g = -g[::-1]
    # A polished head is brighter than both its sides: its inner edge rises and its outer edge falls, and
    # the weaker of the two steps scores.  A plain |g(e) - g(e + head)| also scores a staircase: seen from
    # a low camera, the head's dark inner face lies as a band ~5-7 cm wide inward of the running edge at
    # rail-top height, and its inner (falling) edge paired with the head's own rise one head width
    # farther outscored the head itself (the band then sat 6-7 cm inside the rail).
    a, b = g[: n - w], g[w:]
    if not bright_head:
        a, b = -a, -b
    score = np.maximum(np.minimum(a, -b), 0.0)
    k = int(np.argmax(score[1:-1])) + 1
    a, b, c = score[k - 1], score[k], score[k + 1]
    den = a - 2 * b + c
    frac = 0.5 * (a - c) / den if den < 0 else 0.0
    pos = k + float(np.clip(frac, -0.5, 0.5))
    if outward < 0:
        pos = (n - 1) - pos
    return offsets0 + step * pos, float(b)


@dataclass(frozen=True)
class RailBand:
    """One rail head: running-edge and outer-edge offsets and top height along the axis.

    Attributes
    ----------
    s
        Stations (chainage).
    inner, outer
        Lateral offsets of the running edge and the outer head edge at the stations.
    top
        Height of the head's top at the stations.
    """

    s: FloatArray
    inner: FloatArray
    outer: FloatArray
    top: FloatArray

    def at(self, s: NDArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(low offset, high offset, top height) of the band at chainages ``s``."""
        a = np.interp(s, self.s, np.minimum(self.inner, self.outer))
        b = np.interp(s, self.s, np.maximum(self.inner, self.outer))
        return a, b, np.interp(s, self.s, self.top)


@dataclass(frozen=True)
class TrackSurface:
    """The corridor's surface model: axis, ground grid and rail heads."""

    axis: TrackAxis
    ground: GroundGrid
    rails: tuple[RailBand, ...]

    def heights(self, s: NDArray, d: NDArray) -> NDArray[np.float32]:
        """Surface height at track coordinates: the ground, or a rail top inside a head's band."""
        z = self.ground.height(s, d)
        for rail in self.rails:
            a, b, top = rail.at(s)
            inside = (d >= a) & (d <= b)
            z = np.where(inside, top.astype(np.float32), z)
        return z
