"""Per-frame quantities for ingest: visual speed, GNSS coverage, camera positions, CRS choice.

Pure functions on arrays (times in seconds on one clock, coordinates in metres
of a projected CRS); the ingest stage does the file work around them.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.trajectory import SmoothTrack, apply_lever_arm, group_clips, heading_deg

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
#: A gray image, or a zero-argument callable that makes it (deferred downscaling).
GrayLike = NDArray[np.uint8] | Callable[[], NDArray[np.uint8]]

__all__ = [
    "FramePositions", "GroundFlow", "MotionMeter", "chord_heading", "coverage_mask", "flow_scale", "frame_positions", "ground_mask",
    "lateral_flow", "track_grade", "utm_epsg", "visual_speed",
]


def utm_epsg(lon: FloatArray, lat: FloatArray) -> int:
    """EPSG code of the WGS 84 / UTM zone holding the median of the points.

    Norway's and Svalbard's zone exceptions are ignored: a railway survey
    only needs one consistent zone, and the standard 6° zones are what GIS
    users expect from "auto".
    """
    lo = float(np.median(np.asarray(lon, float)))
    la = float(np.median(np.asarray(lat, float)))
    zone = min(int((lo + 180.0) // 6.0) + 1, 60)
    return (32600 if la >= 0 else 32700) + zone


def ground_mask(
    height: int, width: int, ground_fraction: float, image: NDArray[np.uint8] | None = None
) -> NDArray[np.uint8]:
    """Mask (255 inside) of the lower ``ground_fraction`` of an image, where the track bed is.

    With ``image``, pixels that are black there (a lens's field stop, or the
    vignetted ring outside the calibrated field) are left out, with a margin:
    the edge of a static black ring makes strong corners that never move and
    would drag the median motion to zero.
    """
    mask = np.zeros((height, width), dtype=np.uint8)
    mask[int(round(height * (1.0 - ground_fraction))) :, :] = 255
    if image is not None:
        lit = (image > 12).astype(np.uint8)
        margin = max(3, width // 60)
        lit = np.asarray(cv2.erode(lit, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)), dtype=np.uint8)
        mask[lit == 0] = 0
    return mask


def _poly_basis(points: NDArray[np.float32], width: int, height: int) -> FloatArray:
    """Cubic polynomial basis ``(N, 10)`` in normalised image coordinates (a smooth flow model)."""
    x = (points[:, 0].astype(float) - 0.5 * width) / width
    y = (points[:, 1].astype(float) - 0.5 * height) / width
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, x**3, x * x * y, x * y * y, y**3], axis=1)


def _tukey_weights(residual: FloatArray, floor: float) -> FloatArray:
    scale = max(1.4826 * float(np.median(residual)), floor)
    return np.clip(1.0 - (residual / (4.685 * scale)) ** 2, 0.0, None) ** 2


def _weighted_lstsq(basis: FloatArray, target: FloatArray, w: FloatArray) -> FloatArray:
    """``argmin_c sum(w * |basis c - target|^2)``, by the normal equations where they are well conditioned.

    A 10-column basis of up to a few thousand rows: the normal equations
    cost a fraction of LAPACK's SVD-based ``lstsq`` (which took a quarter of
    the motion measurement's CPU) and agree with it to ~1e-12 relative at the
    cubic basis's condition; a (nearly) singular system falls back to ``lstsq``.
    """
    bw = basis * w[:, None]
    normal = bw.T @ basis
    if np.linalg.cond(normal) < 1e10:
        return np.asarray(np.linalg.solve(normal, bw.T @ target), dtype=np.float64)
    sw = np.sqrt(w)[:, None]
    return np.asarray(np.linalg.lstsq(basis * sw, target * sw, rcond=None)[0], dtype=np.float64)


class GroundFlow:
    """Image motion of the ground at fixed pixels, for pairs of consecutive frames.

    For a camera moving over the ground, the flow at a fixed pixel between two
    consecutive frames is ``speed × pattern(pixel)`` plus small terms of the
    camera's shake; the pattern is fixed by the lens, the mounting and the
    ground.  The pixels are chosen once (corners of the first frame inside the
    ground mask) and kept, so that the flows of all pairs can be compared point
    by point (:func:`flow_scale`).

    Periodic texture (sleepers every 0.6 m) makes the flow ambiguous once a
    frame step exceeds half the period.  So every pair starts from a
    prediction: the previous pair's scale times a smooth (cubic polynomial)
    model of the pattern, fitted robustly while the train moves; the search
    then only refines the prediction and lands on the right period.  Points
    whose forward and backward flows disagree are dropped.

    Parameters
    ----------
    first
        A gray frame (sets the size and the measured pixels).
    ground_fraction
        Lower fraction of the image measured.
    max_points
        Pixels tracked.
    fb_max_px
        Largest forward-backward disagreement kept, pixels.
    """

    #: Flow (median, pixels) above which a pair teaches the pattern model.
    MODEL_MIN_PX = 0.75

    def __init__(
        self, first: NDArray[np.uint8], ground_fraction: float = 0.45, max_points: int = 200, fb_max_px: float = 0.25
    ) -> None:
        h, w = first.shape[:2]
        self.shape = (h, w)
        mask = ground_mask(h, w, ground_fraction, first)
        spacing = max(3.0, w / 40.0)
        corners = cv2.goodFeaturesToTrack(first, maxCorners=max_points, qualityLevel=0.005, minDistance=spacing, mask=mask)
        self.points = (corners.reshape(-1, 2) if corners is not None else np.zeros((0, 2))).astype(np.float32)
        self._basis = _poly_basis(self.points, w, h)
        self._fb = float(fb_max_px)
        self._coef: FloatArray | None = None  # (10, 2) pattern model, unit scale
        self._scale = 0.0  # scale of the last pair, in model units
        self._learn: list[FloatArray] = []  # normalised flows teaching the model
        self._crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)

    def _predict(self) -> NDArray[np.float32] | None:
        if self._coef is None:
            return None
        return (self.points + self._scale * (self._basis @ self._coef)).astype(np.float32)

    def measure(self, a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Flow ``(N, 2)`` (pixels, NaN where lost) at :attr:`points` from frame ``a`` to the next frame ``b``."""
        p = self.points
        out = np.full(p.shape, np.nan, dtype=np.float32)
        if len(p) < 10:
            return out
        win = (11, 11)
        guess = self._predict()
        if guess is None:
            moved, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, winSize=win, maxLevel=3, criteria=self._crit)
        else:
            moved, st, _ = cv2.calcOpticalFlowPyrLK(
                a, b, p, guess, winSize=win, maxLevel=1, criteria=self._crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW
            )
        back, st2, _ = cv2.calcOpticalFlowPyrLK(
            b, a, moved, p.copy(), winSize=win, maxLevel=0, criteria=self._crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW
        )
        ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - p, axis=1) < self._fb)
        flow = moved - p
        out[ok] = flow[ok]
        self._update(flow.astype(float), ok)
        return out

    def _update(self, flow: FloatArray, ok: BoolArray) -> None:
        """Refresh the scale (and, while it is being learnt, the pattern model) from a pair's flow."""
        if ok.sum() < 10:
            return
        f = flow[ok]
        if self._coef is not None:
            pred = self._basis[ok] @ self._coef
            w = np.ones(len(f))
            s = self._scale
            for _ in range(3):
                s = float((w[:, None] * f * pred).sum() / max((w[:, None] * pred * pred).sum(), 1e-12))
                w = _tukey_weights(np.linalg.norm(f - s * pred, axis=1), 0.05)
            self._scale = s
            if len(self._learn) >= 8 or abs(s) * float(np.median(np.linalg.norm(pred, axis=1))) < self.MODEL_MIN_PX:
                return
            norm = np.full(flow.shape, np.nan)
            norm[ok] = f / s
        else:
            mag = float(np.median(np.linalg.norm(f, axis=1)))
            if mag < self.MODEL_MIN_PX:
                return
            norm = np.full(flow.shape, np.nan)
            norm[ok] = f / mag
        self._learn.append(norm)
        # Robust cubic fit of the pooled normalised flows (periodic texture and shake are outliers).
        stack = np.array(self._learn)
        good = np.isfinite(stack[..., 0])
        rows = np.nonzero(good)[1]
        basis = self._basis[rows]
        target = stack[good]
        w = np.ones(len(target))
        coef = np.zeros((basis.shape[1], 2))
        for _ in range(6):
            coef = _weighted_lstsq(basis, target, w)
            w = _tukey_weights(np.linalg.norm(target - basis @ coef, axis=1), 0.02)
        if self._coef is None:  # the first fit's unit is this pair's median flow
            self._scale = float(np.median(np.linalg.norm(f, axis=1)))
        self._coef = coef


def flow_scale(flows: NDArray[np.floating], shake_components: int = 0, min_points: int = 10) -> FloatArray:
    """One scale factor per pair: the pairs' ground flows as multiples of one learnt pattern.

    The flow at each fixed pixel is ``scale_k × pattern(pixel)``; the pattern
    is the per-pixel median of the flows over the pairs (each divided by its
    pair's scale) and each scale the robust (Tukey) least-squares factor
    between a pair's flow and the pattern, iterated.  Points off the pattern
    (aliased periodic texture, moving objects, lost tracks) get no weight.

    Parameters
    ----------
    flows
        ``(pairs, points, 2)`` flows in pixels, NaN where a point was lost.
    shake_components
        Also fit this many shake patterns (camera vibration), learnt as the
        principal components of the flows' fast (sub-second) variations.
    min_points
        Fewest valid points for a pair to get a scale.

    Returns
    -------
    numpy.ndarray
        ``(pairs,)`` scale (unit: the pattern's; only ratios matter), NaN where unmeasurable.
    """
    F = np.asarray(flows, dtype=float)
    n = F.shape[0]
    out = np.full(n, np.nan)
    if n == 0 or F.shape[1] < min_points:
        return out
    valid = np.isfinite(F[..., 0]) & np.isfinite(F[..., 1])
    counts = valid.sum(axis=1)
    mag = np.where(valid, np.hypot(F[..., 0], F[..., 1]), np.nan)
    s = np.full(n, np.nan)
    enough = counts >= min_points
    if not enough.any():
        return out
    s[enough] = np.nanmedian(mag[enough], axis=1)
    for _ in range(3):
        moving = enough & (np.abs(s) > 1e-3 * max(float(np.nanmax(np.abs(s))), 1e-9))
        if moving.sum() < 2:
            break
        with warnings.catch_warnings():  # points lost in every pair: NaN pattern, left out below
            warnings.simplefilter("ignore", RuntimeWarning)
            pattern = np.nanmedian(F[moving] / s[moving, None, None], axis=0)  # (points, 2)
        pok = np.isfinite(pattern[:, 0])
        basis = [pattern]
        if shake_components > 0 and moving.sum() > 4 * shake_components:
            basis += _shake_patterns(F, s, pattern, moving, shake_components)
        if len(basis) == 1:
            # One pattern: the robust fit of every pair at once (a Python loop of
            # lstsq calls per pair cost more than the optical flow itself).
            s = _fit_scales(F, valid, pattern, pok, enough, min_points)
            continue
        for k in np.nonzero(enough)[0]:
            g = valid[k] & pok
            if g.sum() < min_points:
                s[k] = np.nan
                continue
            f = F[k, g].ravel()
            B = np.stack([b[g].ravel() for b in basis], axis=1)
            w = np.ones(f.size)
            coef = np.zeros(B.shape[1])
            for _ in range(4):
                sw = np.sqrt(w)
                coef = np.linalg.lstsq(B * sw[:, None], f * sw, rcond=None)[0]
                res = np.abs(f - B @ coef).reshape(-1, 2).sum(axis=1)
                w = np.repeat(_tukey_weights(res, 1e-3), 2)
            s[k] = coef[0]
    out[:] = s
    return out


def lateral_flow(flows: NDArray[np.floating], scale: FloatArray, min_points: int = 10) -> FloatArray:
    """The sideways image motion of each pair beyond its speed's pattern: the yaw seen in the video.

    Each pair's flow is ``scale × pattern`` (:func:`flow_scale`) plus, while
    the body turns, a sideways motion of the whole ground (the rotation, and
    the swing of a camera ahead of the pivots), both in proportion to the
    yaw rate.  This is the robust (median) horizontal residual of each pair
    after its speed's pattern.

    Parameters
    ----------
    flows
        ``(pairs, points, 2)`` flows in pixels, NaN where a point was lost.
    scale
        ``(pairs,)`` the pairs' scales from :func:`flow_scale`.
    min_points
        Fewest valid points for a pair to get a value.

    Returns
    -------
    numpy.ndarray
        ``(pairs,)`` horizontal residual flow, pixels (positive: the ground
        moves right in the image, i.e. the camera turns left); NaN where
        unmeasurable.
    """
    F = np.asarray(flows, dtype=float)
    s = np.asarray(scale, dtype=float)
    out = np.full(F.shape[0], np.nan)
    moving = np.isfinite(s) & (np.abs(s) > 1e-3 * max(float(np.nanmax(np.abs(s))) if np.isfinite(s).any() else 0.0, 1e-9))
    if moving.sum() < 2:
        return out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pattern = np.nanmedian(F[moving] / s[moving, None, None], axis=0)
        resid = F[..., 0] - np.where(np.isfinite(s), s, 0.0)[:, None] * pattern[None, :, 0]
        counts = np.isfinite(resid).sum(axis=1)
        med = np.nanmedian(resid, axis=1)
    return np.where(counts >= min_points, med, np.nan)


def _fit_scales(
    F: FloatArray, valid: BoolArray, pattern: FloatArray, pok: BoolArray, enough: BoolArray, min_points: int
) -> FloatArray:
    """Robust (Tukey, 4 rounds) factor of each pair's flow on one pattern, all pairs at once.

    The same estimate as a weighted ``lstsq`` per pair with one basis column:
    ``scale = sum(w f.b) / sum(w b.b)`` over the pair's usable points, the
    weights from the L1 residual of each point scaled by the pair's median.
    """
    n = F.shape[0]
    g = valid & pok[None, :] & enough[:, None]  # (pairs, points)
    use = g.sum(axis=1) >= min_points
    b = np.where(pok[:, None], pattern, 0.0)[None]  # (1, points, 2)
    f = np.where(g[..., None], F, 0.0)
    fb = (f * b).sum(axis=2)  # (pairs, points)
    bb = np.broadcast_to((b * b).sum(axis=2), fb.shape)
    w = g.astype(float)
    coef = np.zeros(n)
    for _ in range(4):
        with np.errstate(invalid="ignore", divide="ignore"):
            coef = (w * fb).sum(axis=1) / (w * bb).sum(axis=1)
        res = np.abs(f - coef[:, None, None] * b).sum(axis=2)
        res = np.where(g, res, np.nan)
        with warnings.catch_warnings():  # pairs without points: NaN median, masked below
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(res, axis=1)
        scale = np.maximum(1.4826 * np.nan_to_num(med), 1e-3)
        w = np.where(g, np.clip(1.0 - (res / (4.685 * scale[:, None])) ** 2, 0.0, None) ** 2, 0.0)
    return np.where(use, coef, np.nan)


def _shake_patterns(F: FloatArray, s: FloatArray, pattern: FloatArray, moving: BoolArray, count: int) -> list[FloatArray]:
    """Principal flow patterns of the pairs' fast variations (camera shake)."""
    from scipy.ndimage import gaussian_filter1d

    pok = np.isfinite(pattern[:, 0])
    idx = np.nonzero(moving)[0]
    model = s[idx, None, None] * pattern[None]
    fill = np.where(np.isfinite(F[idx]), F[idx], model)[:, pok].reshape(len(idx), -1)
    fill = np.where(np.isfinite(fill), fill, 0.0)
    fast = fill - gaussian_filter1d(fill, 4.0, axis=0, mode="nearest")
    _u, _sv, vt = np.linalg.svd(fast, full_matrices=False)
    out = []
    for comp in vt[:count]:
        full = np.zeros(pattern.shape)
        full[pok] = comp.reshape(-1, 2)
        out.append(full)
    return out


def visual_speed(
    times_s: FloatArray,
    grays: Mapping[int, NDArray[np.uint8]],
    ground_fraction: float = 0.45,
) -> tuple[FloatArray, FloatArray]:
    """Image speed of the ground (pattern units per second) for each pair of consecutive frames given.

    Parameters
    ----------
    times_s
        Presentation time of every frame.
    grays
        ``{frame index: gray image}`` (same size); each frame ``k`` given with
        frame ``k + 1`` makes a pair.
    ground_fraction
        Lower fraction of the image measured.

    Returns
    -------
    t, speed
        Mid-times of the pairs and the ground flow's scale (:func:`flow_scale`)
        over their time difference; NaN where too few points were tracked.
    """
    meter = MotionMeter(ground_fraction, threaded=False)
    for i in sorted(grays):
        meter.add(i, float(times_s[i]), grays[i])
    return meter.result()


class _Once:
    """A deferred gray image made at most once (a frame ends one pair and starts the next)."""

    def __init__(self, make: Callable[[], NDArray[np.uint8]]) -> None:
        self._make: Callable[[], NDArray[np.uint8]] | None = make
        self._image: NDArray[np.uint8] | None = None

    def __call__(self) -> NDArray[np.uint8]:
        if self._image is None:
            assert self._make is not None
            self._image, self._make = self._make(), None  # let the decoded frame go
        return self._image


class MotionMeter:
    """Ground motion between consecutive frames, measured as the frames arrive.

    Give it frames in order (``add``); every frame that directly follows the
    previous one given (``index`` one more) closes a pair, whose flow is
    measured by :class:`GroundFlow`.  Frames pairs ``(k, k + 1)`` for every
    n-th ``k`` (``scan_video(..., gray_pairs_every=n)``) thus cost one flow per n
    frames and are never further apart than one frame period: no aliasing on
    periodic sleepers at the speeds of a survey.  With ``threaded`` the
    measurement runs in one worker thread (OpenCV releases the GIL),
    overlapping the decoder.

    Parameters
    ----------
    ground_fraction
        Lower fraction of the image measured.
    max_points
        Pixels tracked per pair.
    threaded
        Measure in a worker thread.
    pairs_every
        Only frames ``k`` with ``k % pairs_every == 0`` open a pair (with
        ``scan_video(..., gray_pairs_every=n)``, give the same ``n``: for
        ``n = 2`` every frame is handed over, but only every second pair is wanted).

    A frame may be given as a zero-argument callable that returns its gray
    image (``scan_video(..., gray_lazy=True)``): the downscaling then runs in
    the worker too, off the decoding thread.  At most a few such frames wait
    at a time, so that undecoded-size frames do not pile up in memory.
    """

    #: Most measurements queued before ``add`` waits for the worker.
    MAX_QUEUED = 8

    def __init__(
        self, ground_fraction: float = 0.45, max_points: int = 200, threaded: bool = True, pairs_every: int = 1
    ) -> None:
        self._every = max(1, int(pairs_every))
        self._fraction = ground_fraction
        self._points = max_points
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="motion") if threaded else None
        self._prev: tuple[int, float, GrayLike] | None = None
        self._flow: GroundFlow | None = None
        self._pairs: list[tuple[float, float, Future[NDArray[np.float32]] | NDArray[np.float32]]] = []

    def _measure(self, a: GrayLike, b: GrayLike) -> NDArray[np.float32]:
        a, b = (g() if callable(g) else g for g in (a, b))
        if self._flow is None:
            self._flow = GroundFlow(a, self._fraction, self._points)
        return self._flow.measure(a, b)

    def add(self, index: int, time_s: float, gray: GrayLike) -> None:
        """Take the next frame given (the signature fits ``scan_video``'s ``on_gray``)."""
        if callable(gray) and not isinstance(gray, _Once):
            gray = _Once(gray)
        if self._prev is not None and index == self._prev[0] + 1 and self._prev[0] % self._every == 0:
            _, t0, g0 = self._prev
            if self._pool is not None:
                job: Future[NDArray[np.float32]] | NDArray[np.float32] = self._pool.submit(self._measure, g0, gray)
                queued = [p[2] for p in self._pairs[-self.MAX_QUEUED - 1 :] if isinstance(p[2], Future) and not p[2].done()]
                if len(queued) > self.MAX_QUEUED:
                    queued[0].result()
            else:
                job = self._measure(g0, gray)
            self._pairs.append((0.5 * (t0 + time_s), time_s - t0, job))
        self._prev = (index, time_s, gray) if index % self._every == 0 else None

    def result(self) -> tuple[FloatArray, FloatArray]:
        """Mid-times of the pairs and image speed (pattern units per second; NaN where unmeasurable)."""
        t, speed, _yaw = self.result_with_yaw()
        return t, speed

    def result_with_yaw(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Mid-times of the pairs, image speed, and the yaw rate seen (px/s, positive turning right)."""
        t = np.array([p[0] for p in self._pairs], dtype=float)
        dt = np.array([p[1] for p in self._pairs], dtype=float)
        flows = [job.result() if isinstance(job, Future) else job for _, _, job in self._pairs]
        if self._pool is not None:
            self._pool.shutdown()
        if not flows:
            return t, np.zeros(0), np.zeros(0)
        stack = np.stack(flows)
        scale = flow_scale(stack)
        # Turning right moves the scene left in the image: negate for clockwise-positive.
        side = -lateral_flow(stack, scale)
        with np.errstate(invalid="ignore", divide="ignore"):
            return t, np.where(dt > 0, scale / dt, np.nan), np.where(dt > 0, side / dt, np.nan)


def coverage_mask(t: FloatArray, fix_t: FloatArray, max_gap_s: float) -> tuple[BoolArray, BoolArray]:
    """Which times lie inside the GNSS track, and which of those are near a fix.

    Parameters
    ----------
    t
        Query times (GNSS clock).
    fix_t
        Times of the kept fixes, increasing.
    max_gap_s
        A time in a gap between fixes longer than this is not covered.

    Returns
    -------
    inside
        ``fix_t[0] <= t <= fix_t[-1]`` (positions can be interpolated).
    covered
        Inside, and the gap between the fixes around ``t`` is at most ``max_gap_s``.
    """
    t = np.asarray(t, float)
    if fix_t.size == 0:
        z = np.zeros(t.shape, dtype=bool)
        return z, z.copy()
    inside = (t >= fix_t[0]) & (t <= fix_t[-1])
    pos = np.clip(np.searchsorted(fix_t, t), 1, max(fix_t.size - 1, 1))
    gap = fix_t[pos] - fix_t[pos - 1] if fix_t.size > 1 else np.zeros(t.shape)
    return inside, inside & (gap <= max_gap_s)


def _arc_length(track: SmoothTrack, step_s: float) -> tuple[FloatArray, FloatArray]:
    """A time grid over the track and the (strictly increasing) arc length at each."""
    grid = np.arange(track.t0, track.t1 + step_s, step_s)
    grid[-1] = min(grid[-1], track.t1)
    ve, vn, _ = track.velocity(grid)
    sp = np.hypot(ve, vn)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(grid))])
    s += 1e-9 * np.arange(s.size)  # strictly increasing for the inverse interpolation
    return grid, s


def track_grade(track: SmoothTrack, t: FloatArray, chord_m: float = 36.0, step_s: float = 0.02) -> FloatArray:
    """Vertical grade (rise over run) of the antenna track at times ``t``, over a chord of ``chord_m``.

    A long chord, because GNSS heights are the noisiest coordinate and a
    railway's grade changes over hundreds of metres.  0 where the track is
    shorter than a quarter of the chord (a train that hardly moved).
    """
    t = np.asarray(t, float)
    grid, s = _arc_length(track, step_s)
    st = np.interp(t, grid, s)
    ta = np.interp(st - 0.5 * chord_m, s, grid)
    tb = np.interp(st + 0.5 * chord_m, s, grid)
    ea, na, ha = track.position(ta)
    eb, nb, hb = track.position(tb)
    run = np.hypot(eb - ea, nb - na)
    with np.errstate(invalid="ignore", divide="ignore"):
        grade = (hb - ha) / run
    return np.where(run >= 0.25 * chord_m, grade, 0.0)


def chord_heading(
    track: SmoothTrack, t: FloatArray, chord_m: float = 12.0, step_s: float = 0.02, centre_ahead_m: float = 0.0
) -> FloatArray:
    """Body heading at times ``t``: direction of the track chord of ``chord_m`` centred on the body's centre.

    ``centre_ahead_m`` is how far the body's centre (midway between the
    bogie pivots) lies ahead of the antenna along the track.  On a curve the
    body points along the tangent at its centre; the tangent at the antenna
    differs by ``distance × curvature`` (0.67° for an antenna 3.5 m from the
    centre on a 300 m curve: 14 cm at the end of a 12 m lever arm).

    A locomotive body points along the chord between its bogie pivots, not
    along the instantaneous velocity; and the direction of a 12 m chord of
    an RTK track is known to a tenth of a degree, where the derivative of
    the smoothed track jitters by half a degree (5 cm at the end of an 8 m
    lever arm).  The chord's ends are found by arc length, so the heading
    holds while the train stands.  Where the track is too short for a
    chord (its ends, a train that never moved) the velocity heading is used.

    Parameters
    ----------
    track
        Smoothed antenna track.
    t
        Times inside the track's span.
    chord_m
        Chord length (about the bogie spacing), metres.
    step_s
        Time step of the arc-length integration.
    centre_ahead_m
        The body's centre ahead of the antenna (negative: behind), metres.

    Returns
    -------
    numpy.ndarray
        Degrees clockwise from grid north, in ``[0, 360)``.
    """
    t = np.asarray(t, float)
    grid, s = _arc_length(track, step_s)
    st = np.interp(t, grid, s) + centre_ahead_m
    ta = np.interp(st - 0.5 * chord_m, s, grid)
    tb = np.interp(st + 0.5 * chord_m, s, grid)
    ea, na, _ = track.position(ta)
    eb, nb, _ = track.position(tb)
    de, dn = eb - ea, nb - na
    hd = np.degrees(np.arctan2(de, dn)) % 360.0
    vte, vtn, _ = track.velocity(t)
    fallback = heading_deg(vte, vtn)
    short = np.hypot(de, dn) < 0.25 * chord_m
    return np.where(short & np.isfinite(fallback), fallback, hd)


@dataclass(frozen=True)
class FramePositions:
    """Camera positions and motion per frame (NaN where the frame lies outside the GNSS track).

    Attributes
    ----------
    e, n, h
        Camera centre, metres.
    heading_deg
        Grid heading of the body, degrees clockwise from grid north.
    speed_mps
        Horizontal speed, m/s.
    gnss_ok
        True where the frame lies inside the track and not in a long gap.
    clip
        Clip number (near-constant speed); -1 where the frame has no position.
    stopped
        True where the train stands still.
    """

    e: FloatArray
    n: FloatArray
    h: FloatArray
    heading_deg: FloatArray
    speed_mps: FloatArray
    gnss_ok: BoolArray
    clip: NDArray[np.int64]
    stopped: BoolArray


def frame_positions(
    track: SmoothTrack,
    t: FloatArray,
    fix_t: FloatArray,
    lever_arm: tuple[float, float, float],
    max_gap_s: float = 2.0,
    stop_speed_mps: float = 0.5,
    clip_tolerance: float = 0.15,
    min_clip_frames: int = 15,
    first_clip: int = 0,
    heading_chord_m: float = 12.0,
    body_centre_ahead_m: float = 0.0,
) -> FramePositions:
    """Interpolate camera positions at frame times on a smoothed antenna track.

    Parameters
    ----------
    track
        Smoothed antenna trajectory.
    t
        Frame times on the track's clock (video time + clock offset).
    fix_t
        Times of the fixes the track was fitted to (for gaps).
    lever_arm
        Camera relative to the antenna: (forward, right, up), metres, body axes.
    max_gap_s, stop_speed_mps, clip_tolerance, min_clip_frames
        See :func:`coverage_mask` and :func:`~railsight.core.trajectory.group_clips`.
    first_clip
        Number of the first clip (clips continue across videos).
    heading_chord_m
        Chord length for the body heading (:func:`chord_heading`); 0: velocity heading.
    body_centre_ahead_m
        The body's centre (midway between the bogie pivots) ahead of the
        antenna along the track, metres (negative: behind): the body heading
        is the track's there.  The lever arm is applied in the body frame,
        pitched by the track's grade (:func:`track_grade`).

    Returns
    -------
    FramePositions
    """
    t = np.asarray(t, float)
    inside, covered = coverage_mask(t, fix_t, max_gap_s)
    nan = np.full(t.shape, np.nan)
    e, n, h, hd, sp = nan.copy(), nan.copy(), nan.copy(), nan.copy(), nan.copy()
    clip = np.full(t.shape, -1, dtype=np.int64)
    stopped = np.zeros(t.shape, dtype=bool)
    if inside.any():
        ti = t[inside]
        ae, an, ah = track.position(ti)
        ve, vn, _vh = track.velocity(ti)
        if heading_chord_m > 0:
            heading = chord_heading(track, ti, heading_chord_m, centre_ahead_m=body_centre_ahead_m)
        else:
            heading = heading_deg(ve, vn, min_speed_mps=max(0.3, 0.5 * stop_speed_mps))
        if np.isnan(heading).all():
            heading = np.zeros_like(heading)  # never moved: the lever arm's direction is unknown
        grade = track_grade(track, ti, 3.0 * max(heading_chord_m, 12.0)) if any(lever_arm) else np.zeros_like(ti)
        ce, cn, ch = apply_lever_arm(ae, an, ah, heading, *lever_arm, grade=grade)
        speed = np.hypot(ve, vn)
        e[inside], n[inside], h[inside], hd[inside], sp[inside] = ce, cn, ch, heading, speed
        c, s = group_clips(speed, stop_speed_mps, clip_tolerance, min_clip_frames)
        clip[inside] = c + first_clip
        stopped[inside] = s
    return FramePositions(e, n, h, hd, sp, covered, clip, stopped)
