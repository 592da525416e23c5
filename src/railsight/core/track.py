"""Beyond the paper: rails as chained sub-pixel polylines, paired into tracks, gauge and its tolerance class.

* :func:`chain_segments` joins the straight window segments of
  :mod:`railsight.core.rails` that continue one another into ordered
  polylines (curves are chains of short chords);
* :func:`refine_rail` measures each rail on cross profiles every
  ``station_step_m`` at full resolution: the two edges of the head at the
  50 % level between head and background (sub-pixel), the head centre, and
  follows the rail beyond its last window while the head is still found;
* :func:`link_pieces` chains pieces across processing blocks;
* :func:`pair_rails` pairs rails into tracks by gauge;
* :func:`track_geometry` gives the centre line and the gauge (running-edge
  distance, the standard definition) every ``gauge_step_m``;
* :func:`gauge_status` and :func:`defect_stretches` class each gauge value
  against the tolerance table for the line speed;
* :func:`assemble_tracks` runs the steps from linking to the defects in one go.

Pixel arrays use ``(x, y)`` = (column, row); world arrays ``(e, n)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.rails import Segment
from railsight.core.track_params import (
    ChainParams,
    GaugeParams,
    PairParams,
    ProfileParams,
    TrackParams,
)

FloatArray = NDArray[np.float64]

STATUS_ORDER = ("ok", "alert", "intervention")


@dataclass
class RailPiece:
    """A measured rail (world or pixel coordinates, ordered along the rail).

    Attributes
    ----------
    centre
        ``(N, 2)`` head centre line.
    left, right
        ``(N, 2)`` head edges on the left / right of the direction of the piece.
    """

    centre: FloatArray
    left: FloatArray
    right: FloatArray

    def __len__(self) -> int:
        return int(self.centre.shape[0])

    def reversed(self) -> RailPiece:
        """The same rail, the other way round (left and right swap)."""
        return RailPiece(self.centre[::-1].copy(), self.right[::-1].copy(), self.left[::-1].copy())

    @property
    def length(self) -> float:
        """Length along the centre line."""
        return float(np.sum(np.hypot(*np.diff(self.centre, axis=0).T))) if len(self) > 1 else 0.0


@dataclass
class Track:
    """One track: its rails, centre line and gauge every ``gauge_step_m``.

    Attributes
    ----------
    left, right
        The rails (left / right in the direction of increasing chainage).
    centerline
        ``(N, 2)`` centre line between the running edges.
    chainage_m, gauge_mm, points
        Gauge points: chainage along the centre line, running-edge distance,
        and ``(K, 2)`` positions on the centre line.
    """

    left: RailPiece
    right: RailPiece
    centerline: FloatArray
    chainage_m: FloatArray
    gauge_mm: FloatArray
    points: FloatArray
    extras: dict[str, FloatArray] = field(default_factory=dict)


# --------------------------------------------------------------------------- chaining in a block
def chain_segments(segments: list[Segment], gsd_m: float, settings: ChainParams) -> list[FloatArray]:
    """Join segments that continue one another into ordered polylines (pixel coordinates).

    Two segments belong to one rail when their directions agree within twice
    the slope tolerance, an end of one lies within a few centimetres of the
    other's line, and the gap between them along it is at most ``link_gap_m``.
    Each group becomes the median line of its segments' points, station by
    station along its principal axis.
    """
    if not segments:
        return []
    p0 = np.array([s.p0 for s in segments])
    p1 = np.array([s.p1 for s in segments])
    d = p1 - p0
    length = np.hypot(d[:, 0], d[:, 1]) + 1e-9
    u = d / length[:, None]
    lat_tol = max(2.0, 0.05 / gsd_m)
    gap = settings.link_gap_m / gsd_m
    cos_tol = math.cos(math.radians(2 * settings.slope_tolerance_deg))
    import shapely

    lines = shapely.linestrings(np.stack([p0, p1], axis=1))
    pairs = []
    n = len(segments)
    for i in range(n):
        cosang = np.abs(u @ u[i])
        cand = np.flatnonzero(cosang >= cos_tol)
        cand = cand[cand > i]
        if cand.size == 0:
            continue
        # Overlapping or touching pieces of one rail: their closest approach is (nearly) zero.
        close = shapely.distance(lines[i], lines[cand]) <= lat_tol
        for j, near in zip(cand, close, strict=True):
            ok = bool(near)
            for a, b in ((i, j), (j, i)):  # or one continues the other across a gap
                if ok:
                    break
                for q in (p0[b], p1[b]):
                    r = q - p0[a]
                    along = float(r @ u[a])
                    lat = abs(float(r[0] * u[a, 1] - r[1] * u[a, 0]))
                    if -gap <= along <= length[a] + gap and lat <= lat_tol + 0.02 * abs(along - np.clip(along, 0, length[a])):
                        ok = True
                        break
            if ok:
                pairs.append((i, int(j)))
    step = settings.station_step_m / gsd_m
    from scipy.cluster.hierarchy import DisjointSet

    rails = DisjointSet(range(n))
    for one, other in pairs:
        rails.merge(one, other)
    out = []
    # Groups in the order of their lowest segment, each in segment order: the stations' sums stay the same.
    for group in (sorted(g) for g in rails.subsets()):
        pts = []
        for i in group:
            k = max(2, int(length[i] / step) + 1)
            pts.append(p0[i] + np.linspace(0.0, 1.0, k)[:, None] * d[i])
        allp = np.concatenate(pts)
        mean = allp.mean(axis=0)
        _, _, vt = np.linalg.svd(allp - mean, full_matrices=False)
        axis = vt[0]
        normal = np.array([-axis[1], axis[0]])
        along = (allp - mean) @ axis
        lat = (allp - mean) @ normal
        lo, hi = float(along.min()), float(along.max())
        if hi - lo < settings.min_segment_m / gsd_m:
            continue
        bins = np.floor((along - lo) / step).astype(int)
        nb = int(bins.max()) + 1
        order = np.argsort(bins, kind="stable")
        counts = np.bincount(bins, minlength=nb)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        stations = []
        for b in np.flatnonzero(counts):
            sel = order[starts[b] : starts[b] + counts[b]]
            stations.append((lo + (b + 0.5) * step, float(np.median(lat[sel]))))
        st = np.array(stations)
        out.append(mean + st[:, :1] * axis + st[:, 1:2] * normal)
    return out


# --------------------------------------------------------------------------- sub-pixel profiles
def resample_polyline(points: FloatArray, step: float) -> FloatArray:
    """Points every ``step`` along a polyline (its ends included)."""
    if len(points) < 2:
        return points.copy()
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    if total <= 0:
        return points[:1].copy()
    k = max(2, int(round(total / step)) + 1)
    t = np.linspace(0.0, total, k)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


def _tangents(points: FloatArray, half: int = 3) -> FloatArray:
    n = len(points)
    if n < 2:
        return np.tile([1.0, 0.0], (n, 1))
    i = np.arange(n)
    a = points[np.clip(i + half, 0, n - 1)] - points[np.clip(i - half, 0, n - 1)]
    return a / (np.hypot(a[:, 0], a[:, 1])[:, None] + 1e-12)


@dataclass
class _Profiles:
    centre: FloatArray
    left: FloatArray
    right: FloatArray
    ok: NDArray[np.bool_]


def _measure(
    grey: NDArray[np.float32], valid: NDArray[np.uint8], stations: FloatArray, tangents: FloatArray,
    t_px: float, search_px: float, min_contrast: float, along_px: float = 1.0, fit: bool = True, polarity: int = 1,
) -> _Profiles:
    """Head edges on cross profiles through ``stations`` (normal to ``tangents``).

    ``polarity`` -1 measures a head darker than its surroundings: its
    profiles are negated, so one edge model (a band above its background)
    serves both.
    """
    du = 0.25
    reach = 0.5 * t_px + search_px + 3.5
    u = np.arange(-reach, reach + 1e-9, du)
    nrm = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    # Each profile is the mean of parallel profiles spread along the rail over
    # ``along_px`` (one station step): texture and noise average out, the
    # straight edge does not.
    nv = max(1, int(round(along_px / 2.0)))  # every 2 px: ballast texture is correlated over about that
    v = 2.0 * (np.arange(nv) - 0.5 * (nv - 1)).astype(np.float64)
    n, m = len(stations), len(u)
    bx = stations[:, 0:1] + u[None, :] * nrm[:, 0:1]
    by = stations[:, 1:2] + u[None, :] * nrm[:, 1:2]
    mx = (bx[:, None, :] + v[None, :, None] * tangents[:, None, 0:1]).reshape(n * nv, m).astype(np.float32)
    my = (by[:, None, :] + v[None, :, None] * tangents[:, None, 1:2]).reshape(n * nv, m).astype(np.float32)
    prof = cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # A bilinear sample has data only where all its neighbours have (``valid`` is 0/255):
    # one next to no-data, or to the block's border, blends in the fill value.
    inside = cv2.remap(valid, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0) == 255
    inside = inside.reshape(n, nv, m).astype(np.float32)
    cnt = inside.sum(axis=1)
    # Average only the samples with data, so stations up to the edge of the ortho still measure.
    prof = (prof.reshape(n, nv, m) * inside).sum(axis=1) / np.maximum(cnt, 1.0)
    if polarity < 0:
        prof = 255.0 - prof
    ok = (cnt >= max(1.0, nv / 3.0)).all(axis=1)
    dp = np.gradient(prof, du, axis=1)
    half = 0.5 * t_px
    win_l = np.abs(u + half) <= search_px
    win_r = np.abs(u - half) <= search_px
    kl = np.argmax(np.where(win_l[None, :], dp, -np.inf), axis=1)
    kr = np.argmin(np.where(win_r[None, :], dp, np.inf), axis=1)
    ul, ur = u[kl], u[kr]
    rows = np.arange(len(stations))

    def band_mean(lo: FloatArray, hi: FloatArray) -> FloatArray:
        m = (u[None, :] >= lo[:, None]) & (u[None, :] <= hi[:, None])
        cnt = m.sum(axis=1)
        return np.where(cnt > 0, (prof * m).sum(axis=1) / np.maximum(cnt, 1), np.nan)

    plateau = band_mean(ul + 1.0, ur - 1.0)
    plateau = np.where(np.isnan(plateau), prof[rows, (kl + kr) // 2], plateau)
    bg_l = band_mean(ul - 3.0, ul - 1.5)
    bg_r = band_mean(ur + 1.5, ur + 3.0)

    def crossing(k0: NDArray[np.intp], level: FloatArray, rising: bool) -> FloatArray:
        f = prof - level[:, None]
        a, b = f[:, :-1], f[:, 1:]
        cond = (a < 0) & (b >= 0) if rising else (a >= 0) & (b < 0)
        idx = np.arange(a.shape[1])
        near = np.abs(idx[None, :] - k0[:, None]) * du <= 1.5
        score = np.where(cond & near, np.abs(idx[None, :] - k0[:, None]), 10**9)
        k = np.argmin(score, axis=1)
        found = score[rows, k] < 10**9
        fa, fb = a[rows, k], b[rows, k]
        frac = np.where(np.abs(fb - fa) > 1e-6, -fa / np.where(np.abs(fb - fa) > 1e-6, fb - fa, 1.0), 0.5)
        return np.where(found, u[k] + du * frac, np.nan)

    el = crossing(kl, 0.5 * (plateau + bg_l), True)
    er = crossing(kr, 0.5 * (plateau + bg_r), False)
    good = np.isfinite(el) & np.isfinite(er)
    sigma = np.full(len(stations), np.nan)
    cl, cr = el.copy(), er.copy()  # the 50 % crossings: a narrow band's own edges (the box's lines pull them inwards)
    if fit and good.any():
        # A narrow, blurred head never reaches its plateau, and a dark web or
        # shadow right beside an edge pulls a 50 % level inwards: fit a blurred
        # box with a line along each outer edge instead.
        th = _fit_box_lines(u, prof[good], el[good], er[good], bg_l[good], bg_r[good], plateau[good])
        settled = np.isfinite(th[:, 0])
        sigma[good] = th[:, 5]
        el[good] = np.where(settled, th[:, 3], el[good])
        er[good] = np.where(settled, th[:, 4], er[good])
    width = er - el
    contrast = plateau - np.maximum(bg_l, bg_r)
    tol = max(1.0, 0.15 * t_px)
    full = np.abs(width - t_px) <= tol
    # A polished running band narrower than the head (its shoulders as dark as the
    # foot beside them) still gives the head's centre; its edges are then the
    # centre ± t/2 (the head's nominal width, detect.rail_head_width_m).  Worn
    # bands run 20-50 mm on a 65-75 mm head, so down to 0.3 of it (0.55 lost
    # matrix scenes 3, 21 and a track of 22, with no false rail gained).
    band = (width >= 0.3 * t_px) & (width < t_px - tol)
    ok &= np.isfinite(el) & np.isfinite(er) & (full | band)
    ok &= contrast >= min_contrast
    el = np.where(ok, el, 0.0)
    er = np.where(ok, er, 0.0)
    mid = 0.5 * (el + er)
    narrow = ok & band
    sl, sr = mid - 0.5 * t_px, mid + 0.5 * t_px
    if fit and narrow.any():
        # The band may be off the head's centre: the head's own edges (its shoulders) are steps
        # beyond the band; measured where they show, else the band's centre ± t/2 as before.
        sh = _fit_shoulders(u, prof[narrow], cl[narrow], cr[narrow], sigma[narrow], t_px, max(2.0, min_contrast))
        sl[narrow], sr[narrow] = sh[:, 0], sh[:, 1]
    el = np.where(narrow, sl, el)
    er = np.where(narrow, sr, er)
    mid = 0.5 * (el + er)
    return _Profiles(
        stations + mid[:, None] * nrm, stations + el[:, None] * nrm, stations + er[:, None] * nrm, ok
    )


def _fit_box_lines(
    u: FloatArray, prof: FloatArray, e1: FloatArray, e2: FloatArray, bl: FloatArray, br: FloatArray, a: FloatArray,
    iterations: int = 8, reach_px: float = 4.0,
) -> FloatArray:
    """A blurred head box with a narrow line along each outer edge, fitted to each profile (batched Gauss-Newton).

    ``p(u) = bl + (a - bl) Φ1 + (br - a) Φ2 + dl (Φ3 - Φ1) + dr (Φ2 - Φ4)``
    with ``Φk = Φ((u - ck)/σ)`` at ``c1 = e1``, ``c2 = e2``, ``c3 = e1 - δ``,
    ``c4 = e2 + δ``: the head (level ``a``) between ``e1 < e2``, the ground
    beyond (``bl``, ``br``) and, right beside each edge, a line ``δ`` wide
    whose level differs by ``dl`` / ``dr`` (the dark web or shadow under a
    head's edge; 0 where there is none); fitted over the head and 4 px either
    side, from the 50 % crossings.  On scenes 1, 4, 9, 16, 20 and 23 of the
    24-scene matrix the line terms took the gauge RMSE from 4.7-26.9 mm (one
    box) to 1.4-22.4 mm.  A line narrower than the blur is nearly the same profile as
    an edge moved inwards, and is not resolved: on a clean synthetic head
    with a 1 px web the width still comes out 0.4 px short
    (tests/unit/test_track_edges.py).

    Returns
    -------
    ndarray
        ``(n, 9)`` parameters ``bl, br, a, e1, e2, σ, dl, dr, δ``; NaN rows where the fit did not settle.
    """
    from scipy.special import ndtr

    n = prof.shape[0]
    theta = np.stack([bl, br, a, e1, e2, np.full(n, 0.8), np.zeros(n), np.zeros(n), np.full(n, 1.0)], axis=1)
    theta[:, 0] = np.where(np.isfinite(bl), bl, a)
    theta[:, 1] = np.where(np.isfinite(br), br, a)
    w = ((u[None, :] >= (e1 - reach_px)[:, None]) & (u[None, :] <= (e2 + reach_px)[:, None])).astype(np.float64)
    uu = u[None, :]
    start = theta.copy()
    rt = 1.0 / math.sqrt(2 * math.pi)
    ridge = np.diag([1e-6] * 6 + [1e-3, 1e-3, 1e-2])[None] * np.maximum(w.sum(axis=1), 1.0)[:, None, None]
    for _ in range(iterations):
        b_l, b_r, hd, c1, c2, sg, dl, dr, dw = (theta[:, k : k + 1] for k in range(9))
        sg = np.clip(sg, 0.2, 4.0)
        zs = [(uu - c1) / sg, (uu - c2) / sg, (uu - c1 + dw) / sg, (uu - c2 - dw) / sg]
        s1, s2, s3, s4 = (ndtr(z) for z in zs)
        f1, f2, f3, f4 = (np.exp(-0.5 * z * z) * rt for z in zs)
        z1, z2, z3, z4 = zs
        model = b_l + (hd - b_l) * s1 + (b_r - hd) * s2 + dl * (s3 - s1) + dr * (s2 - s4)
        r = (prof - model) * w
        jac = np.stack(
            [
                1.0 - s1, s2, s1 - s2,
                (-(hd - b_l) * f1 + dl * (f1 - f3)) / sg,
                (-(b_r - hd) * f2 + dr * (f4 - f2)) / sg,
                (-(hd - b_l) * f1 * z1 - (b_r - hd) * f2 * z2 + dl * (f1 * z1 - f3 * z3) + dr * (f4 * z4 - f2 * z2)) / sg,
                s3 - s1, s2 - s4,
                (dl * f3 + dr * f4) / sg,
            ],
            axis=2,
        ) * w[:, :, None]
        jt = np.ascontiguousarray(jac.transpose(0, 2, 1))
        jtj = jt @ jac + ridge
        jtr = (jt @ r[:, :, None])[:, :, 0]
        try:
            delta = np.linalg.solve(jtj, jtr[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        delta[:, 3:5] = np.clip(delta[:, 3:5], -1.0, 1.0)
        delta[:, 5] = np.clip(delta[:, 5], -0.3, 0.3)
        delta[:, 8] = np.clip(delta[:, 8], -0.5, 0.5)
        theta = theta + delta
        theta[:, 8] = np.clip(theta[:, 8], 0.25, 3.0)
    settled = (
        np.all(np.isfinite(theta), axis=1)
        & (np.abs(theta[:, 3] - start[:, 3]) <= 1.5) & (np.abs(theta[:, 4] - start[:, 4]) <= 1.5)
        & (theta[:, 2] > np.maximum(theta[:, 0], theta[:, 1])) & (theta[:, 5] > 0.15) & (theta[:, 5] < 4.0)
        & (theta[:, 2] > np.maximum(theta[:, 0] + theta[:, 6], theta[:, 1] + theta[:, 7]))
    )
    return np.where(settled[:, None], theta, np.nan)


LINES = (0.0, 0.75)  # widths of the line along a shoulder searched (px); 0 (none) first
LINE_GAIN = 0.8
SHOULDER_SAMPLES = 8  # most stations per call on which the whole head geometry is searched (2 for a walk's batch)


def _fit_shoulders(
    u: FloatArray, prof: FloatArray, b1: FloatArray, b2: FloatArray, sigma: FloatArray, t_px: float, min_step: float,
) -> FloatArray:
    """The shoulders of heads whose polished band ``b1..b2`` is narrower than the head.

    Each profile is fitted with one head: its top (level ``body``) between
    ``c ± W/2``, the ground beyond each shoulder (``gl``, ``gr``), a line ``δ``
    wide along both shoulders at one level, darker than the top and the
    ground (the web or its shadow; δ = 0: none), and the band ``h`` brighter
    than the top, every step blurred by ``sigma`` times a searched factor.
    The levels are linear given the geometry, which is searched on a coarse
    grid and then walked on a fine one: the centre ``c``, the width ``W``
    (0.86-1.06 of ``t_px``), the blur, and the band's edges (its 50 %
    crossings read the head's top as ground and lie inside).  One head for
    both sides, because a shoulder strip of a pixel or two fitted on its own
    trades its width against its level; a line is kept only where it cuts the
    residual by a fifth (``LINE_GAIN``), as a narrower head with a line mimics
    a wider one.  A head whose top differs from the ground by less than
    ``min_step`` on both sides (and has no line) shows no shoulder: the
    band's centre ± t/2.  Measured on the 24-scene matrix: scenes 3, 4, 20, 23
    gauge RMSE 21.4, 8.0, 22.4, 10.6 mm with the band's centre ± t/2, 4.8,
    1.0, 5.9, 9.0 mm with this.  The whole geometry is searched on a few
    stations per call (``SHOULDER_SAMPLES``) and only the centre and width at
    the others: a head keeps its width, line and blur along the rail.

    Returns
    -------
    ndarray
        ``(n, 2)`` shoulder positions (left, right) along ``u``.
    """
    n = prof.shape[0]
    mid = 0.5 * (b1 + b2)
    out = np.stack([mid - 0.5 * t_px, mid + 0.5 * t_px], axis=1)
    if n == 0:
        return out
    lim = 0.25 * t_px
    sg0 = np.clip(np.where(np.isfinite(sigma), sigma, 0.8), 0.3, 2.5)
    us, ps = u[::2], prof[:, ::2]  # every half pixel: the profile is blurred over more
    half_window = lim + 0.52 * 1.04 * t_px + 3.0
    # The whole geometry on a few stations spread along the rail (coarse, then fine around the best): centre,
    # width, line, band's edges moved out, blur factor.  Then, as a rail's head keeps its width, line and blur,
    # only the centre (and the width by a step) at every station.
    pick = np.unique(np.linspace(0, n - 1, min(n, max(2, min(SHOULDER_SAMPLES, n // 12)))).astype(int))
    rows = np.arange(pick.size)
    mid_p, b1_p, b2_p, sg_p, ps_p = mid[pick], b1[pick], b2[pick], sg0[pick], ps[pick]
    steps = [np.arange(-0.2, 0.21, 0.05), np.arange(-2, 3) * 0.02 * t_px, np.zeros(1), np.arange(-2, 3) * 0.075, np.array([0.9, 1.0, 1.1])]
    fine: list[FloatArray] = [np.ravel(g)[None, :].astype(np.float64) for g in np.meshgrid(*steps, indexing="ij")]
    state, best_res = np.zeros((pick.size, 5)), np.full(pick.size, np.inf)
    # A head with a dark line along its shoulders and a wider one without are nearly the same profile: each
    # line width is searched on its own, coarse then fine around the best, and the better fit is kept.
    for line in LINES:
        coarse: list[FloatArray] = [np.ravel(g)[None, :] for g in np.meshgrid(
            np.arange(-lim, lim + 1e-9, 0.25), np.linspace(0.88, 1.04, 5) * t_px, [line], [-0.2, 0.0, 0.2, 0.45], [0.8, 1.0, 1.25],
            indexing="ij")]
        cand = [np.broadcast_to(v, (pick.size, v.shape[1])) for v in coarse]
        res, _ = _head_band_fit(us, ps_p, mid_p, b1_p, b2_p, sg_p, cand, half_window)
        k = np.argmin(res, axis=1)
        best = np.stack([v[rows, k] for v in cand], axis=1)
        for _ in range(3):  # the width, the blur and the band's edges trade off: walk the fine grid to its best
            cand = [best[:, 0:1] + fine[0], np.clip(best[:, 1:2] + fine[1], 0.86 * t_px, 1.06 * t_px),
                    np.broadcast_to(best[:, 2:3], (pick.size, fine[0].shape[1])), best[:, 3:4] + fine[3],
                    np.clip(best[:, 4:5] * fine[4], 0.6, 1.8)]
            res, _ = _head_band_fit(us, ps_p, mid_p, b1_p, b2_p, sg_p, cand, half_window)
            k = np.argmin(res, axis=1)
            best = np.stack([v[rows, k] for v in cand], axis=1)
        # A line must earn its two extra parameters: a fifth less residual than the head without one.
        better = res[rows, k] < (best_res if line == 0 else LINE_GAIN * best_res)
        state[better], best_res[better] = best[better], res[rows, k][better]
    width, line_px, grow, blur = (float(np.median(state[:, j])) for j in (1, 2, 3, 4))
    line_px = LINES[int(np.argmin([abs(line_px - v) for v in LINES]))]
    allr = np.arange(n)
    cs = np.arange(-lim, lim + 1e-9, 0.05)
    grid = [np.ravel(g)[None, :] for g in np.meshgrid(cs, width + np.arange(-1, 2) * 0.02 * t_px, indexing="ij")]
    full = [np.broadcast_to(grid[0], (n, grid[0].shape[1])), np.broadcast_to(grid[1], (n, grid[0].shape[1]))]
    full += [np.full(full[0].shape, v) for v in (line_px, grow, blur)]
    res, lv = _head_band_fit(us, ps, mid, b1, b2, sg0, full, half_window)
    k = np.argmin(res, axis=1)
    state = np.stack([v[allr, k] for v in full], axis=1)
    best_lev = lv[allr, k]
    best_pos = np.stack([mid + state[:, 0] - 0.5 * state[:, 1], mid + state[:, 0] + 0.5 * state[:, 1]], axis=1)
    gl, gr, body, dline, _ = best_lev.T
    lined = state[:, 2] > 0
    shows = (np.abs(body - gl) >= min_step) | (np.abs(body - gr) >= min_step) | (lined & (body - dline >= min_step))
    out[shows] = best_pos[shows]
    return out


def _head_band_fit(
    u: FloatArray, prof: FloatArray, mid: FloatArray, b1: FloatArray, b2: FloatArray, sg0: FloatArray,
    geometry: list[FloatArray], half_window: float,
) -> tuple[FloatArray, FloatArray]:
    """Residuals ``(n, k)`` and levels ``(n, k, 5)`` of :func:`_fit_shoulders`'s model for ``k`` geometries per profile.

    Levels ``gl, gr, body, line, h``; geometries whose line is not darker
    than the top and the ground beside it get an infinite residual.
    """
    from scipy.special import ndtr

    c, wd, dl, gg, sf = geometry  # each (n, k): centre, width, line, band's edges moved out, blur factor
    n, k = c.shape
    res = np.empty((n, k))
    lev = np.empty((n, k, 5))
    chunk = max(1, 20000 // max(1, k))
    for i0 in range(0, n, chunk):
        sl = slice(i0, min(n, i0 + chunk))
        uu = u[None, None, :]
        m0 = mid[sl, None, None]
        sg = (sg0[sl, None] * sf[sl])[..., None]
        e1 = m0 + (c[sl] - 0.5 * wd[sl])[..., None]
        e2 = m0 + (c[sl] + 0.5 * wd[sl])[..., None]
        d = dl[sl][..., None]
        q1 = b1[sl, None, None] - gg[sl][..., None]
        q2 = b2[sl, None, None] + gg[sl][..., None]
        win = ((u[None, :] >= mid[sl, None] - half_window) & (u[None, :] <= mid[sl, None] + half_window)).astype(np.float64)
        f = [ndtr((uu - z) / sg) for z in (e1, e2, e1 - d, e2 + d, q1, q2)]
        # One level for the lines on both sides (the web under both edges): two free lines mimic a wider head.
        basis = np.stack(np.broadcast_arrays(1.0 - f[0], f[1], f[0] - f[1], f[2] - f[0] + f[1] - f[3], f[4] - f[5]), axis=-1)
        basis = basis * win[:, None, :, None]
        y = prof[sl] * win
        ata = np.einsum("ngmi,ngmj->ngij", basis, basis) + 1e-6 * np.eye(5)
        aty = np.einsum("ngmi,nm->ngi", basis, y)
        lv = np.linalg.solve(ata, aty[..., None])[..., 0]
        # The residual itself: y'y - β'A'y cancels to well below the differences between geometries.
        r = np.einsum("ngm,ngm->ng", *(2 * [y[:, None, :] - np.einsum("ngmi,ngi->ngm", basis, lv)]))
        # A line along a shoulder is the web or its shadow: darker than the top and the ground beside it.
        dark = lv[..., 3] <= np.minimum(np.minimum(lv[..., 0], lv[..., 1]), lv[..., 2])
        res[sl] = np.where((dl[sl] == 0) | dark, r, np.inf)
        lev[sl] = lv
    return res, lev


def _fill(points: FloatArray, ok: NDArray[np.bool_]) -> FloatArray:
    """Replace the points where ``ok`` is False by interpolation along the index."""
    if ok.all() or not ok.any():
        return points
    i = np.arange(len(points))
    return np.stack([np.interp(i, i[ok], points[ok, 0]), np.interp(i, i[ok], points[ok, 1])], axis=1)


def _running_mean(a: FloatArray, k: int) -> FloatArray:
    if k <= 1 or len(a) < 3:
        return a
    k = min(k, len(a) if len(a) % 2 else len(a) - 1)
    pad = k // 2
    b = np.pad(a, ((pad, pad), (0, 0)), mode="reflect", reflect_type="odd")
    c = np.cumsum(np.vstack([np.zeros((1, a.shape[1])), b]), axis=0)
    return (c[k:] - c[:-k]) / k


def _local_residuals(points: FloatArray, ok: NDArray[np.bool_], half: int) -> FloatArray:
    """Lateral distance of each ok point from a local quadratic (Savitzky-Golay, ±``half`` stations) through the ok points.

    Stations are evenly spaced along the rail; the ones that did not measure
    are first filled by interpolation so the filter sees a regular series.
    """
    from scipy.signal import savgol_filter

    res = np.zeros(len(points))
    if ok.sum() < 5:
        return res
    filled = _fill(points, ok)
    win = min(2 * half + 1, len(filled) if len(filled) % 2 else len(filled) - 1)
    if win < 5:
        return res
    smooth = savgol_filter(filled, win, 2, axis=0, mode="nearest")
    tan = _tangents(smooth)
    diff = points - smooth
    res = diff[:, 1] * tan[:, 0] - diff[:, 0] * tan[:, 1]
    return np.where(ok, res, 0.0)


def refine_rail(
    grey: NDArray[np.float32],
    valid: NDArray[np.bool_],
    polyline: FloatArray,
    gsd_m: float,
    settings: ProfileParams,
    polarity: int = 0,
) -> RailPiece | None:
    """Measure a rail along a predicted centre polyline (pixel coordinates of ``grey``).

    Cross profiles every ``station_step_m``, normal to the rail: first a
    search of the head edges within a few centimetres of the prediction,
    then, re-centred, the sub-pixel edges at the 50 % level between head and
    background on each side.  Stations without a head of the right width and
    contrast are dropped, and so are those off the running median by more
    than a pixel.  The rail is then followed beyond both ends for up to
    ``extend_m`` while the head is found.

    The head may be brighter (``polarity`` +1) or darker (-1) than the
    ground beside it; 0 tries both (as ``settings.head_polarity`` allows) on
    the first profiles and keeps the one that measures more stations.

    Returns
    -------
    RailPiece or None
        The measured rail (None when fewer than two stations measure).
    """
    t_px = settings.rail_head_width_m / gsd_m
    step = settings.station_step_m / gsd_m
    vmask = valid.astype(np.uint8) * np.uint8(255)
    st = resample_polyline(polyline, step)
    if len(st) < 2:
        return None
    search = max(3.0, 0.03 / gsd_m)
    pols = {"auto": (1, -1), "bright": (1,), "dark": (-1,)}[settings.head_polarity] if polarity == 0 else (polarity,)
    for it in range(2):
        tan = _tangents(st)
        if it == 0:
            # The head's polarity on the grey ortho: the one that measures at more stations.
            trials = [(_measure(grey, vmask, st, tan, t_px, search, settings.min_contrast, step, fit=False, polarity=p), p) for p in pols]
            pr, polarity = max(trials, key=lambda tp: int(tp[0].ok.sum()))
        else:
            pr = _measure(grey, vmask, st, tan, t_px, search, settings.min_contrast, step, fit=False, polarity=polarity)
        if pr.ok.sum() < 2:
            return None
        st = _fill(pr.centre, pr.ok)
        search = 1.5
    tan = _tangents(st)
    pr = _measure(grey, vmask, st, tan, t_px, search, settings.min_contrast, step, polarity=polarity)
    keep = pr.ok.copy()
    if keep.sum() < 2:
        return None
    # Outliers: off a local quadratic through their neighbours (±2 m) by more than a pixel.
    for _ in range(2):
        res = _local_residuals(pr.centre, keep, int(round(2.0 / settings.station_step_m)))
        keep &= np.abs(res) <= max(1.0, 0.004 / gsd_m)
        if keep.sum() < 2:
            return None
    piece = RailPiece(pr.centre[keep], pr.left[keep], pr.right[keep])
    if settings.extend_m > 0:
        piece = _extend(grey, vmask, piece, gsd_m, settings, t_px, step, polarity)
    if len(piece) < 2:
        return None
    k = int(round(settings.smooth_m / settings.station_step_m))
    if k > 1:
        k = k + 1 if k % 2 == 0 else k
        piece = RailPiece(_running_mean(piece.centre, k), _running_mean(piece.left, k), _running_mean(piece.right, k))
    return piece


def _extend(
    grey: NDArray[np.float32], vmask: NDArray[np.uint8], piece: RailPiece, gsd_m: float,
    settings: ProfileParams, t_px: float, step: float, polarity: int = 1,
) -> RailPiece:
    """Follow the rail beyond both ends, a few stations at a time, while the head is found.

    Stations where the head does not measure (a sleeper as bright as the
    rail, a shadow) are skipped; the walk stops after ``max_gap_m`` of them in
    a row, at the edge of the data, or after ``extend_m``.
    """
    batch = 8
    max_steps = int(settings.extend_m / settings.station_step_m)
    max_fail = max(1, int(settings.max_gap_m / settings.station_step_m))
    for end in (1, 0):
        if end == 0:
            piece = piece.reversed()
        walked = 0
        fails = 0
        cursor = piece.centre[-1]
        while walked < max_steps and fails <= max_fail and len(piece) >= 2:
            tail = piece.centre[-min(len(piece), 12):]
            d = tail[-1] - tail[0]
            norm = math.hypot(*d)
            if norm < 1e-6:
                break
            u = d / norm
            st = cursor + step * np.arange(1, batch + 1)[:, None] * u
            pr = _measure(grey, vmask, st, np.tile(u, (batch, 1)), t_px, 1.5, settings.min_contrast, step, polarity=polarity)
            add = []
            for k in range(batch):
                walked += 1
                if pr.ok[k]:
                    add.append(k)
                    fails = 0
                    cursor = pr.centre[k]
                else:
                    fails += 1
                    cursor = st[k]
                    if fails > max_fail:
                        break
            if add:
                piece = RailPiece(
                    np.vstack([piece.centre, pr.centre[add]]), np.vstack([piece.left, pr.left[add]]),
                    np.vstack([piece.right, pr.right[add]]),
                )
        if end == 0:
            piece = piece.reversed()
    return piece


def straight_piece(segment: Segment, gsd_m: float, settings: ProfileParams) -> RailPiece:
    """A window segment as a rail piece (the plain chain): head edges at ±t/2 of the Hough line."""
    step = settings.station_step_m / gsd_m
    c = resample_polyline(np.array([segment.p0, segment.p1]), step)
    u = _tangents(c)
    nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)
    half = 0.5 * settings.rail_head_width_m / gsd_m
    return RailPiece(c, c - half * nrm, c + half * nrm)


# --------------------------------------------------------------------------- world-level vectors
def orient_edges(piece: RailPiece) -> RailPiece:
    """Make ``left``/``right`` really lie left/right of the piece's direction (world axes: x east, y north)."""
    if len(piece) < 2:
        return piece
    i = len(piece) // 2
    u = _tangents(piece.centre)[i]
    v = piece.left[i] - piece.centre[i]
    if u[0] * v[1] - u[1] * v[0] < 0:
        return RailPiece(piece.centre, piece.right, piece.left)
    return piece


def nearest_on_polyline(line: FloatArray, pts: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """For each point, the nearest point on an ordered polyline, the distance, and whether it falls inside (not at an end).

    A KD-tree finds the nearest vertex; the feet on its two segments decide
    (O(N log N); the polyline's vertices are dense, a station every few decimetres).
    """
    from scipy.spatial import cKDTree

    n = len(line)
    _, j = cKDTree(line).query(pts)
    best_q = line[j].copy()
    best_d = np.hypot(*(pts - best_q).T)
    best_t = np.where(j == 0, 0.0, np.where(j == n - 1, 1.0, 0.5))  # position class: 0 start, 1 end, else inside
    for k0 in (j - 1, j):
        k0 = np.clip(k0, 0, n - 2)
        a, b = line[k0], line[k0 + 1]
        ab = b - a
        den = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
        t = np.sum((pts - a) * ab, axis=1) / den
        tc = np.clip(t, 0.0, 1.0)
        q = a + tc[:, None] * ab
        d = np.hypot(*(pts - q).T)
        better = d < best_d - 1e-12
        best_q[better] = q[better]
        best_d[better] = d[better]
        at_start = (k0 == 0) & (t <= 0.0)
        at_end = (k0 == n - 2) & (t >= 1.0)
        best_t[better] = np.where(at_start[better], 0.0, np.where(at_end[better], 1.0, 0.5))
    return best_q, best_d, best_t == 0.5


def _try_merge(a: RailPiece, b: RailPiece, settings: ChainParams) -> RailPiece | None:
    """``a`` and ``b`` joined into one rail when they are the same rail (overlapping or continuing), else None.

    Only the ends matter: ``b``'s stations before ``a``'s start or beyond its end
    (along ``a``'s end tangents) are added; where they overlap, ``b`` must run on
    ``a`` within 2 cm.
    """
    if float((b.centre[-1] - b.centre[0]) @ (a.centre[-1] - a.centre[0])) < 0:
        b = b.reversed()
    ta, tb = _tangents(a.centre), _tangents(b.centre)
    before = (b.centre - a.centre[0]) @ ta[0] < 0
    after = (b.centre - a.centre[-1]) @ ta[-1] > 0
    inside = ~before & ~after
    if inside.any():
        idx = np.flatnonzero(inside)
        idx = idx[:: max(1, idx.size // 40)]
        _, dist, _ = nearest_on_polyline(a.centre, b.centre[idx])
        if float(np.median(dist)) > 0.02 or float(ta[len(a) // 2] @ tb[idx[len(idx) // 2]]) < math.cos(math.radians(5)):
            return None
    else:
        if after.all():
            gapv, ua, ub = b.centre[0] - a.centre[-1], ta[-1], tb[0]
        elif before.all():
            gapv, ua, ub = a.centre[0] - b.centre[-1], tb[-1], ta[0]
        else:
            return None
        along = float(gapv @ ua)
        lat = abs(float(gapv[0] * ua[1] - gapv[1] * ua[0]))
        if not (0.0 <= along <= settings.link_gap_m and lat <= 0.03 + 0.01 * along and float(ua @ ub) >= math.cos(math.radians(5))):
            return None
    if before.sum() + after.sum() == 0:
        return a
    return RailPiece(
        np.vstack([b.centre[before], a.centre, b.centre[after]]),
        np.vstack([b.left[before], a.left, b.left[after]]),
        np.vstack([b.right[before], a.right, b.right[after]]),
    )


def link_pieces(pieces: list[RailPiece], settings: ChainParams) -> list[RailPiece]:
    """Chain the pieces of each rail: overlapping ones (the same rail seen twice) and ones whose ends meet.

    Ends meet when the gap is at most ``link_gap_m``, the directions agree
    within 5° and the lateral offset is below 3 cm (plus 1 cm per metre of gap).
    """
    import shapely

    alive = [p for p in pieces if len(p) >= 2]
    changed = True
    while changed:
        changed = False
        lines = [shapely.linestrings(p.centre) for p in alive]
        tree = shapely.STRtree(lines)
        dead: set[int] = set()
        out: list[RailPiece] = []
        for i in range(len(alive)):
            if i in dead:
                continue
            cur = alive[i]
            for j in tree.query(lines[i], predicate="dwithin", distance=settings.link_gap_m):
                j = int(j)
                if j <= i or j in dead:
                    continue
                big, small = (cur, alive[j]) if cur.length >= alive[j].length else (alive[j], cur)
                merged = _try_merge(big, small, settings)
                if merged is not None:
                    cur = merged
                    dead.add(j)
                    changed = True
            out.append(cur)
        alive = out
    return alive


def _separation(a: RailPiece, b: RailPiece) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Distance from each centre point of ``a`` to ``b``'s centre line, and where it falls inside ``b``."""
    _, dist, inside = nearest_on_polyline(b.centre, a.centre)
    return dist, inside


def pair_rails(pieces: list[RailPiece], settings: PairParams) -> list[tuple[int, int]]:
    """Pair rails into tracks: parallel, head centres one gauge plus one head width apart (± ``pair_tolerance_mm``).

    Greedy by overlap length; each rail belongs to one track.
    """
    want = settings.gauge_mm / 1000.0 + settings.rail_head_width_m
    tol = settings.pair_tolerance_mm / 1000.0
    import shapely

    cands: list[tuple[float, int, int]] = []
    if len(pieces) < 2:
        return []
    tree_lines = [shapely.linestrings(p.centre[:: max(1, len(p) // 200)] if len(p) > 400 else p.centre) for p in pieces]
    tree = shapely.STRtree(tree_lines)
    near = {(int(i), int(j)) for i, j in zip(*tree.query(tree_lines, predicate="dwithin", distance=want + tol + 0.1), strict=True) if i < j}
    for i, j in sorted(near):
        a, b = pieces[i], pieces[j]
        if a.length < b.length:
            a, b = b, a
        dist, inside = _separation(b, a)
        good = inside & (np.abs(dist - want) <= tol)
        overlap = float(good.sum()) * settings.station_step_m
        if overlap >= settings.min_track_m and good.sum() >= 0.5 * inside.sum():
            cands.append((overlap, i, j))
    used: set[int] = set()
    out = []
    for _, i, j in sorted(cands, reverse=True):
        if i in used or j in used:
            continue
        used.update((i, j))
        out.append((i, j))
    return out


def _canonical(a: RailPiece, b: RailPiece) -> tuple[RailPiece, RailPiece]:
    """Orient a pair the same way and return ``(left, right)``.

    Chainage increases towards a bearing in [315°, 135°) (north-west through
    north to south-east), so parallel tracks run the same way and a track
    along an image axis is not turned by a rounding error.
    """
    d = a.centre[-1] - a.centre[0]
    bearing = math.degrees(math.atan2(d[0], d[1])) % 360.0
    if 135.0 <= bearing < 315.0:
        a = a.reversed()
    if float((b.centre[-1] - b.centre[0]) @ (a.centre[-1] - a.centre[0])) < 0:
        b = b.reversed()
    i = len(a) // 2
    u = _tangents(a.centre)[i]
    j = int(np.argmin(np.hypot(*(b.centre - a.centre[i]).T)))
    v = b.centre[j] - a.centre[i]
    return (b, a) if u[0] * v[1] - u[1] * v[0] > 0 else (a, b)


def track_geometry(a: RailPiece, b: RailPiece, settings: GaugeParams) -> Track | None:
    """Centre line and gauge of the track formed by two rails.

    The gauge at each station of the left rail's running edge (its right
    head edge) is the distance to the nearest point of the right rail's
    running edge (its left head edge) — perpendicular to the track; the
    centre line runs through their midpoints.  The right rail's stations
    are measured the same way to the left rail's running edge, so a stretch
    where one rail's stations dropped out still has the other's.  Every
    ``gauge_step_m`` along the centre line the gauge is the mean of the
    stations of both rails within half a step, where one rail has most of
    its stations there.
    """
    import shapely

    left, right = _canonical(a, b)
    inner_l = left.right
    q_all, _, inside = nearest_on_polyline(right.left, inner_l)
    if inside.sum() < 2:
        return None
    q = q_all[inside]
    p = inner_l[inside]
    g = np.hypot(*(p - q).T)
    centre = 0.5 * (p + q)
    ch = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(centre, axis=0).T))])
    # The right rail's stations, placed on the centre line by their midpoints (those off its ends dropped).
    q2_all, _, inside2 = nearest_on_polyline(inner_l, right.left)
    p2 = right.left[inside2]
    g2 = np.hypot(*(p2 - q2_all[inside2]).T)
    ch2 = np.zeros(0)
    if len(p2):
        foot, _, on = nearest_on_polyline(centre, 0.5 * (p2 + q2_all[inside2]))
        ch2, g2 = shapely.line_locate_point(shapely.linestrings(centre), shapely.points(foot))[on], g2[on]
    step = settings.gauge_step_m
    marks = np.arange(0.0, ch[-1] + 1e-9, step)
    gauge, where, keep = [], [], []
    need = max(2, int(0.75 * step / settings.station_step_m))  # a point at a track end needs most of its stations
    for m in marks:
        sel = np.abs(ch - m) <= 0.5 * step
        sel2 = np.abs(ch2 - m) <= 0.5 * step
        if sel.sum() < need and sel2.sum() < need:
            continue
        gauge.append(1000.0 * float(np.mean(np.concatenate([g[sel], g2[sel2]]))))
        where.append((np.interp(m, ch, centre[:, 0]), np.interp(m, ch, centre[:, 1])))
        keep.append(m)
    if not keep:
        return None
    return Track(left, right, centre, np.array(keep), np.array(gauge), np.array(where).reshape(-1, 2))


def tolerance_row(table: list[list[float]], speed_kph: float) -> list[float]:
    """The tolerance row for a line speed: the first whose ``max_speed_kph`` is not below it (else the last)."""
    for row in sorted(table, key=lambda r: r[0]):
        if speed_kph <= row[0]:
            return list(row)
    return list(sorted(table, key=lambda r: r[0])[-1])


def gauge_status(deviation_mm: FloatArray, row: list[float]) -> NDArray[np.str_]:
    """``ok`` / ``alert`` / ``intervention`` per deviation from nominal gauge, for a tolerance row."""
    dev = np.asarray(deviation_mm, float)
    _, a_lo, a_hi, i_lo, i_hi = row
    out = np.full(dev.shape, "ok", dtype="<U12")
    out[(dev < a_lo) | (dev > a_hi)] = "alert"
    out[(dev < i_lo) | (dev > i_hi)] = "intervention"
    return out


@dataclass
class Defect:
    """A stretch of gauge out of tolerance."""

    from_m: float
    to_m: float
    max_deviation_mm: float
    status: str
    line: FloatArray


def defect_stretches(track: Track, deviation_mm: FloatArray, status: NDArray[np.str_], step_m: float) -> list[Defect]:
    """Consecutive gauge points not ``ok``, as stretches of the centre line (half a step beyond each end)."""
    return defect_stretches_along(track.centerline, track.chainage_m, deviation_mm, status, step_m)


def defect_stretches_along(
    centerline: FloatArray, chainage_m: FloatArray, deviation_mm: FloatArray, status: NDArray[np.str_], step_m: float
) -> list[Defect]:
    """Consecutive gauge points not ``ok``, as stretches of a centre line (half a step beyond each end).

    Parameters
    ----------
    centerline
        ``(N, 2)`` centre line; ``chainage_m`` is measured along it from its first vertex.
    chainage_m, deviation_mm, status
        The gauge points in chainage order.
    step_m
        The gauge step (a stretch reaches half a step beyond its first and last point).

    Returns
    -------
    list of Defect
        One per run of consecutive points out of tolerance, with its worst status.
    """
    import shapely
    from shapely.ops import substring

    bad = np.asarray(status) != "ok"
    out: list[Defect] = []
    if not bad.any():
        return out
    line = shapely.linestrings(np.asarray(centerline, float))
    idx = np.flatnonzero(bad)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    for run in runs:
        if run.size == 0:
            continue
        c0 = float(chainage_m[run[0]])
        c1 = float(chainage_m[run[-1]])
        dev = deviation_mm[run]
        worst = max(status[run], key=STATUS_ORDER.index)
        geom = substring(line, max(0.0, c0 - 0.5 * step_m), min(line.length, c1 + 0.5 * step_m))
        coords = np.asarray(geom.coords) if geom.geom_type == "LineString" else np.array([[*geom.coords[0]]] * 2)
        if len(coords) < 2:
            coords = np.vstack([coords, coords])
        out.append(Defect(c0, c1, float(dev[np.argmax(np.abs(dev))]), str(worst), coords[:, :2]))
    return out


# --------------------------------------------------------------------------- the whole track step
@dataclass
class TrackSet:
    """The tracks made of one ortho's rail pieces (see :func:`assemble_tracks`).

    Attributes
    ----------
    pieces
        The rail pieces after linking.
    pairs
        Number of rail pairs at gauge distance (before the tracks too short were dropped).
    tracks
        The tracks, in pairing order.
    unpaired
        The pieces in no track.
    deviation_mm, status, defects
        Per track: gauge minus nominal at each gauge point, its tolerance class, and the stretches out of tolerance.
    """

    pieces: list[RailPiece]
    pairs: int
    tracks: list[Track]
    unpaired: list[RailPiece]
    deviation_mm: list[FloatArray]
    status: list[NDArray[np.str_]]
    defects: list[list[Defect]]


def assemble_tracks(pieces: list[RailPiece], params: TrackParams, row: list[float], link: bool = True) -> TrackSet:
    """Rail pieces to tracks, gauge and defects: link (optional), pair by gauge, measure, class.

    Parameters
    ----------
    pieces
        The rail pieces of every block (world coordinates).
    params
        The chain's parameters (linking, pairing, gauge step and nominal gauge).
    row
        The tolerance row for the line speed (:func:`tolerance_row`).
    link
        Chain pieces across blocks first (:func:`link_pieces`); the paper's plain chain does not.

    Returns
    -------
    TrackSet
        Tracks at least ``min_track_m`` long (less one gauge step), with their gauge classed.
    """
    if link:
        pieces = link_pieces(pieces, params.chain)
    pairs = pair_rails(pieces, params.pair)
    tracks: list[Track] = []
    used: set[int] = set()
    for i, j in pairs:
        trk = track_geometry(pieces[i], pieces[j], params.gauge)
        if trk is not None and trk.chainage_m[-1] - trk.chainage_m[0] >= params.pair.min_track_m - params.gauge.gauge_step_m:
            tracks.append(trk)
            used.update((i, j))
    unpaired = [p for k, p in enumerate(pieces) if k not in used]
    devs, stats, defects = [], [], []
    for trk in tracks:
        dev = trk.gauge_mm - params.pair.gauge_mm
        status = gauge_status(dev, row)
        devs.append(dev)
        stats.append(status)
        defects.append(defect_stretches(trk, dev, status, params.gauge.gauge_step_m))
    return TrackSet(pieces, len(pairs), tracks, unpaired, devs, stats, defects)
