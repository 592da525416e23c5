"""GNSS track → smoothed trajectory → per-frame camera positions, clips and stops.

All functions are pure: arrays in projected coordinates (metres) and times in
seconds on one clock.
"""

from __future__ import annotations

import heapq
import logging
import math
from concurrent.futures import Executor, Future
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import make_smoothing_spline

from railsight.errors import InputError, ProcessingError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class TrackFixes:
    """GNSS fixes in a projected CRS.

    Attributes
    ----------
    t
        Fix times, seconds (GNSS clock, e.g. POSIX UTC).
    e, n, h
        Antenna positions, metres.
    """

    t: FloatArray
    e: FloatArray
    n: FloatArray
    h: FloatArray

    def __len__(self) -> int:
        return int(self.t.size)

    def subset(self, keep: BoolArray) -> TrackFixes:
        """The fixes where ``keep`` is true."""
        return TrackFixes(self.t[keep], self.e[keep], self.n[keep], self.h[keep])


@dataclass(frozen=True)
class SmoothTrack:
    """A smoothed antenna trajectory that can be sampled at any time in its span."""

    t0: float
    t1: float
    _splines: tuple[object, object, object]
    _means: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def position(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Antenna ``e, n, h`` at times ``t``."""
        se, sn, sh = self._splines
        me, mn, mh = self._means
        return se(t) + me, sn(t) + mn, sh(t) + mh  # type: ignore[operator]

    def velocity(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Antenna velocity ``de/dt, dn/dt, dh/dt`` at times ``t``."""
        se, sn, sh = self._splines
        return se.derivative()(t), sn.derivative()(t), sh.derivative()(t)  # type: ignore[attr-defined]


def sort_and_dedupe(fixes: TrackFixes) -> TrackFixes:
    """Sort fixes by time and drop repeated timestamps (keep the first)."""
    order = np.argsort(fixes.t, kind="stable")
    t = fixes.t[order]
    keep = np.ones(t.size, dtype=bool)
    keep[1:] = np.diff(t) > 0
    idx = order[keep]
    return TrackFixes(fixes.t[idx], fixes.e[idx], fixes.n[idx], fixes.h[idx])


def reject_outliers(
    fixes: TrackFixes,
    max_speed_mps: float = 70.0,
    max_accel_mps2: float = 1.5,
    noise_m: float = 0.05,
    window: int = 7,
) -> BoolArray:
    """Flag fixes inconsistent with train dynamics.

    A fix is kept when it lies close to a local quadratic through its
    neighbours (leave-one-out, ``window`` fixes either side): a train cannot
    leave such a curve by more than what ``max_accel_mps2`` allows within the
    window, plus the receiver noise. Implied speeds above ``max_speed_mps`` are
    rejected too.

    Returns
    -------
    numpy.ndarray
        Boolean mask, True for fixes to keep.
    """
    n = len(fixes)
    keep = np.ones(n, dtype=bool)
    if n < 5:
        return keep
    xyz = np.column_stack([fixes.e, fixes.n, fixes.h])
    t = fixes.t
    # Repeat until stable: a run of neighbouring outliers hides itself in the
    # first pass, and is exposed once its members stop serving as neighbours.
    for _ in range(5):
        previous = keep.copy()
        for i in range(n):
            lo, hi = max(0, i - window), min(n, i + window + 1)
            idx = np.r_[lo:i, i + 1 : hi]
            idx = idx[previous[idx]]
            if idx.size < 4:
                continue
            dt = t[idx] - t[i]
            span = float(np.max(np.abs(dt)))
            design = np.column_stack([np.ones_like(dt), dt, dt * dt])
            coef, *_ = np.linalg.lstsq(design, xyz[idx], rcond=None)
            resid = design @ coef - xyz[idx]
            spread = float(np.median(np.linalg.norm(resid, axis=1)))
            # A quadratic absorbs constant acceleration; what is left is noise plus
            # the effect of changing acceleration, bounded by max_accel over the window.
            allowed = 6.0 * max(noise_m, 1.5 * spread) + max_accel_mps2 * span * span / 8.0
            keep[i] = np.linalg.norm(coef[0] - xyz[i]) <= allowed
        if np.array_equal(keep, previous):
            break
    # Implied speeds between kept neighbours.
    kept = np.flatnonzero(keep)
    if kept.size >= 2:
        d = np.linalg.norm(np.diff(xyz[kept, :2], axis=0), axis=1)
        v = d / np.maximum(np.diff(t[kept]), 1e-6)
        bad = np.flatnonzero(v > max_speed_mps)
        keep[kept[bad + 1]] = False
    return keep


def smooth_track(fixes: TrackFixes, noise_m: float | None = None, bandwidth_s: float | None = None) -> SmoothTrack:
    """Fit smoothing splines ``e(t), n(t), h(t)``.

    Parameters
    ----------
    fixes
        At least 5 fixes, increasing times.
    noise_m
        Unused (kept for compatibility).
    bandwidth_s
        None: the penalty is chosen by generalised cross-validation (scipy's
        GCV costs a Python loop per point and evaluation: seconds for a few
        hundred fixes, minutes for an hour of 10 Hz).  A number: the penalty
        that gives the spline's equivalent kernel this bandwidth,
        ``lam = rate * bandwidth**4`` (Silverman 1984); the kernel is of
        fourth order, so constant acceleration passes unbiased.

    Raises
    ------
    ProcessingError
        With fewer than 5 fixes.
    """
    if len(fixes) < 5:
        raise ProcessingError(f"only {len(fixes)} usable GNSS fixes; at least 5 are needed")
    lam = None
    if bandwidth_s is not None:
        rate = (len(fixes) - 1) / max(float(fixes.t[-1] - fixes.t[0]), 1e-9)
        lam = rate * float(bandwidth_s) ** 4
    # Fit about the mean: UTM northings (10^6 m) under a strong penalty made
    # scipy's solve lose decimetres on a straight constant-speed run.
    means = tuple(float(np.mean(v)) for v in (fixes.e, fixes.n, fixes.h))
    splines = tuple(
        make_smoothing_spline(fixes.t, values - m, lam=lam) for values, m in zip((fixes.e, fixes.n, fixes.h), means, strict=True)
    )
    return SmoothTrack(float(fixes.t[0]), float(fixes.t[-1]), splines, means)  # type: ignore[arg-type]


def fast_gcv_bandwidth(fixes: TrackFixes, candidates: FloatArray | None = None) -> float:
    """Smoothing bandwidth (s) for :func:`smooth_track` by an approximate GCV on the horizontal track.

    scipy's exact GCV loops in Python over the points for every trial; here
    each trial is one fast banded fit, and the hat matrix's trace is taken
    from the spline's equivalent filter ``1 / (1 + (h w)^4)`` on the ``n``
    cosine frequencies of the span (exact for evenly spaced fixes, close
    for GNSS logs).  GCV(h) = RSS/n / (1 - tr/n)^2, summed over e and n.

    Parameters
    ----------
    fixes
        At least 5 fixes.
    candidates
        Bandwidths to try, seconds (default 0.05 s to 20 s, log-spaced).

    Returns
    -------
    float
        The bandwidth with the smallest GCV score.
    """
    t = fixes.t
    n = t.size
    span = max(float(t[-1] - t[0]), 1e-9)
    rate = (n - 1) / span
    omega = np.pi * np.arange(n) / span
    centred = [fixes.e - fixes.e.mean(), fixes.n - fixes.n.mean()]

    def gcv(h: float) -> float:
        edf = float(np.sum(1.0 / (1.0 + (h * omega) ** 4)))
        if edf >= n - 1:
            return np.inf
        lam = rate * h**4
        rss = sum(float(np.sum((make_smoothing_spline(t, v, lam=lam)(t) - v) ** 2)) for v in centred)
        return rss / n / (1.0 - edf / n) ** 2

    # Each trial is an O(n) fit: a coarse log grid, then a golden-section refinement.
    hs = np.geomspace(0.05, 20.0, 9) if candidates is None else np.asarray(candidates, float)
    scores = np.array([gcv(float(h)) for h in hs])
    k = int(np.argmin(scores))
    if candidates is not None:
        return float(hs[k])
    a, b = np.log(hs[max(k - 1, 0)]), np.log(hs[min(k + 1, hs.size - 1)])
    phi = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = b - phi * (b - a), a + phi * (b - a)
    fc, fd = gcv(float(np.exp(c))), gcv(float(np.exp(d)))
    for _ in range(5):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - phi * (b - a)
            fc = gcv(float(np.exp(c)))
        else:
            a, c, fc = c, d, fd
            d = a + phi * (b - a)
            fd = gcv(float(np.exp(d)))
    return float(np.exp(c if fc < fd else d))


def heading_deg(ve: FloatArray, vn: FloatArray, min_speed_mps: float = 0.3) -> FloatArray:
    """Grid heading (degrees clockwise from grid north) from velocity.

    Below ``min_speed_mps`` the heading is undefined; it is carried over from
    the nearest moving sample.
    """
    hd = np.degrees(np.arctan2(ve, vn)) % 360.0
    moving = np.hypot(ve, vn) >= min_speed_mps
    if not moving.any():
        return np.full_like(hd, np.nan)
    idx = np.arange(hd.size)
    moving_idx = idx[moving]
    pos = np.searchsorted(moving_idx, idx)
    left = moving_idx[np.clip(pos - 1, 0, moving_idx.size - 1)]
    right = moving_idx[np.clip(pos, 0, moving_idx.size - 1)]
    nearest = np.where(np.abs(idx - left) <= np.abs(right - idx), left, right)
    return hd[nearest]


def apply_lever_arm(
    e: FloatArray,
    n: FloatArray,
    h: FloatArray,
    heading: FloatArray,
    forward: float,
    right: float,
    up: float,
    grade: FloatArray | float = 0.0,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Camera positions from antenna positions and the body heading and pitch.

    The lever arm is given in the body frame (forward, right, up).  The body
    is pitched by the track's ``grade`` (rise over run) and not rolled: a
    2 per mille grade lifts the camera 1.6 cm over an 8 m forward arm, which
    a level body would miss; cant is left out (the body's roll about its
    forward axis moves a camera on that axis hardly at all).
    """
    hd = np.radians(heading)
    s, c = np.sin(hd), np.cos(hd)
    p = np.arctan(np.asarray(grade, dtype=float))
    cp, sp = np.cos(p), np.sin(p)
    # Body axes in (e, n, h): forward (s cp, c cp, sp), right (c, -s, 0), up (-s sp, -c sp, cp).
    de = forward * s * cp + right * c - up * s * sp
    dn = forward * c * cp - right * s - up * c * sp
    dh = forward * sp + up * cp
    return e + de, n + dn, h + dh


class _RunningMedian:
    """Median of a growing set of numbers (``np.median`` semantics: mean of the middle two)."""

    def __init__(self) -> None:
        self._low: list[float] = []  # max-heap (negated) of the lower half
        self._high: list[float] = []  # min-heap of the upper half

    def add(self, x: float) -> None:
        if self._low and x > -self._low[0]:
            heapq.heappush(self._high, x)
        else:
            heapq.heappush(self._low, -x)
        if len(self._low) > len(self._high) + 1:
            heapq.heappush(self._high, -heapq.heappop(self._low))
        elif len(self._high) > len(self._low):
            heapq.heappush(self._low, -heapq.heappop(self._high))

    def value(self) -> float:
        if len(self._low) > len(self._high):
            return -self._low[0]
        return 0.5 * (-self._low[0] + self._high[0])


def group_clips(
    speed: FloatArray,
    stop_speed_mps: float = 0.5,
    tolerance: float = 0.15,
    min_frames: int = 15,
) -> tuple[NDArray[np.int64], BoolArray]:
    """Group frames into clips of near-constant speed; mark the stopped ones.

    A new clip starts when the speed leaves ``±tolerance`` (relative) of the
    running clip's median, or crosses the stop threshold. Clips shorter than
    ``min_frames`` are merged into their predecessor.

    Returns
    -------
    clip
        Clip number per frame (0, 1, ...).
    stopped
        True for frames whose speed is below ``stop_speed_mps``.
    """
    stopped = speed < stop_speed_mps
    clip = np.zeros(speed.size, dtype=np.int64)
    current = 0
    start = 0
    # The running clip's median is kept in two heaps (O(log n) per frame): a
    # fresh np.median per frame made hour-long videos quadratic.
    median = _RunningMedian()
    if speed.size:
        median.add(float(speed[0]))
    for i in range(1, speed.size):
        ref = median.value()
        changed_state = stopped[i] != stopped[i - 1]
        drift = not stopped[i] and abs(speed[i] - ref) > tolerance * max(ref, stop_speed_mps)
        if changed_state or drift:
            if i - start >= min_frames:
                current += 1
                start = i
                median = _RunningMedian()
        median.add(float(speed[i]))
        clip[i] = current
    # Renumber so clips are 0..k-1 with no gaps.
    _, clip = np.unique(clip, return_inverse=True)
    return clip.astype(np.int64), stopped


# --------------------------------------------------------------------------- cleaned track


@dataclass(frozen=True)
class TrackCleaning:
    """How GNSS fixes are cleaned and smoothed into a :class:`Track`.

    Attributes
    ----------
    max_speed_mps, max_accel_mps2, gnss_noise_m
        The outlier test (:func:`reject_outliers`).
    smoothing_s
        Smoothing bandwidth in seconds; None: chosen by cross-validation
        (:func:`fast_gcv_bandwidth`).
    """

    max_speed_mps: float
    max_accel_mps2: float
    gnss_noise_m: float
    smoothing_s: float | None = None


@dataclass(frozen=True)
class Track:
    """The cleaned, smoothed antenna track on a relative clock ``t = utc - t_ref``."""

    t_ref: float
    fixes: TrackFixes  # all fixes after sorting/deduplication (relative times)
    kept: NDArray[np.bool_]
    smooth: SmoothTrack

    @property
    def kept_t(self) -> FloatArray:
        """Times of the kept fixes."""
        return self.fixes.t[self.kept]


def build_track(
    utc: FloatArray, e: FloatArray, n: FloatArray, h: FloatArray, params: TrackCleaning, names: str = ""
) -> Track:
    """Reject outliers and smooth the merged fixes.

    Parameters
    ----------
    utc, e, n, h
        The fixes: POSIX seconds (increasing), projected metres, height (NaN where unknown).
    params
        Outlier test and smoothing.
    names
        The GNSS files, for the messages.

    Raises
    ------
    InputError
        Fewer than 5 usable fixes.
    """
    return clean_fixes(utc, e, n, h, params, names).result()


class PendingTrack:
    """The cleaned fixes and, possibly still being computed, the smoothed track."""

    def __init__(self, t_ref: float, fixes: TrackFixes, kept: NDArray[np.bool_], smooth: Future[SmoothTrack] | SmoothTrack) -> None:
        self._t_ref, self._fixes, self._kept, self._smooth = t_ref, fixes, kept, smooth

    def result(self) -> Track:
        """The :class:`Track` (waits for the smoothing)."""
        smooth = self._smooth.result() if isinstance(self._smooth, Future) else self._smooth
        return Track(self._t_ref, self._fixes, self._kept, smooth)


def _smooth(used: TrackFixes, params: TrackCleaning, follow: bool = False) -> SmoothTrack:
    if params.smoothing_s is not None:
        bandwidth = params.smoothing_s
    elif follow:
        # A camera's own GPS stream is already its receiver's filtered solution,
        # resampled: follow it (a third of a sample interval), do not smooth it again.
        bandwidth = float(np.median(np.diff(used.t))) / 3.0
    else:
        bandwidth = fast_gcv_bandwidth(used)
    log.info("track smoothing bandwidth %.3f s", bandwidth)
    return smooth_track(used, bandwidth_s=bandwidth)


def clean_fixes(
    utc: FloatArray,
    e: FloatArray,
    n: FloatArray,
    h: FloatArray,
    params: TrackCleaning,
    names: str = "",
    pool: Executor | None = None,
    follow: bool = False,
) -> PendingTrack:
    """Check and clean the fixes now (errors come before any decoding); smooth them in ``pool`` if given.

    The smoothing (bandwidth by cross-validation) is the costly part and is
    not needed before the clock is known, so the stage runs it beside the
    video decoding, on a core the decoder leaves idle.

    Parameters
    ----------
    utc, e, n, h
        The fixes (see :func:`build_track`).
    params
        Outlier test and smoothing.
    names
        The GNSS files, for the messages.
    pool
        Runs the smoothing; None: smooth now.
    follow
        The fixes are a camera's own filtered GPS stream: follow it, do not smooth it again.

    Raises
    ------
    InputError
        Fewer than 5 usable fixes.
    """
    t_ref = math.floor(float(utc[0])) if utc.size else 0.0
    h = h.copy()
    if np.isfinite(h).any():
        good = np.isfinite(h)
        h[~good] = np.interp(utc[~good], utc[good], h[good])
    else:
        h[:] = 0.0  # a 2-D log: heights unknown, positions stay usable
    fixes = sort_and_dedupe(TrackFixes(utc - t_ref, e, n, h))
    if len(fixes) < 5:
        raise InputError(f"{names}: only {len(fixes)} usable GNSS fixes; at least 5 are needed", hint="check the log has a fix")
    kept = reject_outliers(fixes, params.max_speed_mps, params.max_accel_mps2, params.gnss_noise_m)
    if kept.sum() < 5:
        raise InputError(f"{names}: only {int(kept.sum())} GNSS fixes survive the outlier test", hint="raise ingest.max_accel_mps2 or check the log")
    used = fixes.subset(kept)
    smooth: Future[SmoothTrack] | SmoothTrack = (
        pool.submit(_smooth, used, params, follow) if pool is not None else _smooth(used, params, follow)
    )
    return PendingTrack(t_ref, fixes, kept, smooth)
