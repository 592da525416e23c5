"""Synchronising the video clock with GNSS time.

The offset is ``gnss_time = video_time + offset``.  It can come from several
sources, each an estimate with its own 1-sigma (:class:`ClockOffset`):

* the GoPro's own GPS time (GPSU) in the file: :func:`offset_from_gpsu`;
* a prior: the MP4 ``creation_time`` or a hand-set value (their sigma is a setting);
* the speed seen in the video (the image motion of the ground, proportional
  to speed with an unknown scale) against the GNSS speed:
  :func:`offset_from_speed_correlation` (needs the speed to vary);
* the yaw rate seen in the video against the GNSS heading rate, in curves
  (their entries and exits): :func:`offset_from_heading_rate`;
* stops and starts (standstill is scale-free in both): :func:`offset_from_stops`.

:func:`choose_offset` takes the best and checks them against each other.  A
correlation checks its own peak against the runner-up: a flat or ambiguous
score (constant speed, say) is *weak*, and gets a sigma as wide as the
ambiguity instead of the formal one of its peak.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.trajectory import Track
from railsight.errors import ProcessingError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ClockOffset:
    """The video-to-GNSS clock offset and how well it is known.

    Attributes
    ----------
    offset_s
        GNSS time of video time 0 (``gnss_time = video_time + offset_s``).
    sigma_s
        Its standard uncertainty, seconds.
    method
        ``gpsu`` (camera's own GPS time), ``speed-correlation``,
        ``heading-rate-correlation``, ``stops``, ``creation-time`` or ``manual``.
    correlation
        Peak correlation of the profiles (1 = identical shape); for ``gpsu``
        the fraction of packets kept; NaN if not used.
    weak
        The estimate is not sharp (low or ambiguous peak, a prior only): its
        ``sigma_s`` is already widened, and the stage warns.
    note
        What was found, in words (runner-up peak, events matched, ...).
    """

    offset_s: float
    sigma_s: float
    method: str
    correlation: float = float("nan")
    weak: bool = False
    note: str = ""

    @property
    def source(self) -> str:
        """The short name of the source (``ingest.json``'s ``clock_source``)."""
        return METHOD_SOURCE.get(self.method, self.method)


#: ``ClockOffset.method`` -> the source's short name.
METHOD_SOURCE = {
    "manual": "manual",
    "creation-time": "creation_time",
    "gpsu": "gpsu",
    "speed-correlation": "speed",
    "heading-rate-correlation": "heading_rate",
    "stops": "stops",
    "none-gcp-pending": "none-gcp-pending",
}

#: The method of :func:`provisional_offset`: no source, the GCPs are to fix the clock.
GCP_PENDING = "none-gcp-pending"


def ground_motion_px(
    prev_gray: NDArray[np.uint8],
    gray: NDArray[np.uint8],
    mask: NDArray[np.uint8] | None = None,
    max_corners: int = 300,
) -> float:
    """Median image motion (pixels) of tracked features between two frames.

    For a camera moving forward over the ground, the motion of ground features
    in a fixed part of the frame is proportional to the speed; the scale is
    unknown but constant, which is all the correlation needs.

    Returns NaN when fewer than 10 features could be tracked.  ``max_corners``
    bounds the cost (ingest uses about 100 on small frames).
    """
    corners = cv2.goodFeaturesToTrack(prev_gray, maxCorners=max_corners, qualityLevel=0.01, minDistance=6, mask=mask)
    if corners is None or len(corners) < 10:
        return float("nan")
    moved, status, _err = cv2.calcOpticalFlowPyrLK(prev_gray, gray, corners, None, winSize=(15, 15), maxLevel=3)
    ok = status.ravel() == 1
    if ok.sum() < 10:
        return float("nan")
    flow = (moved - corners).reshape(-1, 2)[ok]
    return float(np.median(np.linalg.norm(flow, axis=1)))


def _pearson(a: FloatArray, b: FloatArray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    denom = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / denom) if denom > 0 else float("nan")


def _hampel(v: FloatArray, half: int = 5, k: float = 4.0) -> FloatArray:
    """``v`` with gross outliers (over ``k`` robust sigmas, at least ``k`` × 5 %, from the running median) set to NaN."""
    n = v.size
    if n < 2 * half + 1:
        return v
    pad = np.pad(v, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
    med = np.median(windows, axis=1)
    dev = np.abs(v - med)
    # Floor: quantised or nearly constant profiles have a zero MAD; only gross outliers go.
    scale = max(1.4826 * float(np.median(dev)), 0.05 * float(np.median(np.abs(v))))
    out = v.copy()
    if scale > 0:
        out[dev > k * scale] = np.nan
    return out


def _gauss_smooth(t: FloatArray, v: FloatArray, sigma_s: float) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Gaussian-weighted mean of irregular samples at their own times, and which lie ``2 sigma`` inside the ends."""
    out = np.empty_like(v)
    reach = 3.0 * sigma_s
    lo = np.searchsorted(t, t - reach)
    hi = np.searchsorted(t, t + reach, side="right")
    for i in range(t.size):
        d = (t[lo[i] : hi[i]] - t[i]) / sigma_s
        w = np.exp(-0.5 * d * d)
        out[i] = float((w * v[lo[i] : hi[i]]).sum() / w.sum())
    inner = (t - t[0] >= 2.0 * sigma_s) & (t[-1] - t >= 2.0 * sigma_s)
    return out, inner


def _gauss_grid(t: FloatArray, v: FloatArray, sigma_s: float) -> FloatArray:
    """The same Gaussian low-pass on a regularly sampled profile (edges: nearest value)."""
    from scipy.ndimage import gaussian_filter1d

    step = float(np.median(np.diff(t)))
    return np.asarray(gaussian_filter1d(v, sigma_s / step, mode="nearest"), dtype=float) if step > 0 else v


def _peak_check(lags: FloatArray, scores: FloatArray, best: int) -> tuple[float, float, float]:
    """The runner-up of a correlation peak: its lag, its score, and the spread of the near-best peaks.

    The main peak extends from ``best`` down to halfway between its score and
    the median score; the runner-up is the highest local maximum outside it.
    The spread is the standard deviation of the lags of all local maxima
    scoring within half the peak's prominence of the best (0 when the best
    is alone): the ambiguity of a flat score.
    """
    finite = np.isfinite(scores)
    sc = np.where(finite, scores, -np.inf)
    floor = float(np.median(scores[finite]))
    half = 0.5 * (sc[best] + floor)
    lo = best
    while lo > 0 and sc[lo - 1] > half:
        lo -= 1
    hi = best
    while hi < sc.size - 1 and sc[hi + 1] > half:
        hi += 1
    inner = np.zeros(sc.size, dtype=bool)
    inner[1:-1] = (sc[1:-1] >= sc[:-2]) & (sc[1:-1] >= sc[2:])
    inner[0] = sc.size > 1 and sc[0] > sc[1]
    inner[-1] = sc.size > 1 and sc[-1] > sc[-2]
    outside = inner.copy()
    outside[lo : hi + 1] = False
    if not outside.any():
        return float("nan"), float("-inf"), 0.0
    k = int(np.argmax(np.where(outside, sc, -np.inf)))
    close = inner & (sc >= sc[best] - 0.5 * (sc[best] - floor))
    close[lo : hi + 1] = False
    spread_lags = np.r_[lags[best], lags[close]]
    spread = float(np.sqrt(np.mean((spread_lags - lags[best]) ** 2))) if spread_lags.size > 1 else 0.0
    return float(lags[k]), float(sc[k]), spread


def correlate_profiles(
    video_t: FloatArray,
    visual: FloatArray,
    gnss_t: FloatArray,
    gnss: FloatArray,
    method: str,
    search: tuple[float, float] | None = None,
    step_s: float | None = None,
    min_overlap: float = 0.8,
    smooth_s: float = 0.2,
    min_correlation: float = 0.6,
    prior: tuple[float, float] | None = None,
) -> ClockOffset:
    """The lag that best aligns a video-side profile with its GNSS-side counterpart.

    Both profiles measure one quantity up to a positive scale and an offset
    (image speed and GNSS speed; image yaw rate and GNSS heading rate).  The
    score of a lag is the Pearson correlation of the two over the overlap.

    Parameters
    ----------
    video_t, visual
        Video times and the video-side profile (any unit); NaNs ignored.
    gnss_t, gnss
        GNSS times (increasing) and the GNSS-side profile.
    method
        ``ClockOffset.method`` of the result.
    search
        Range of offsets to try; default: every offset that keeps at least
        ``min_overlap`` of the video inside the GNSS span.
    step_s
        Coarse search step; default: the median video sample interval.
    min_overlap
        Fewest of the video's samples that must fall inside the GNSS span.
    smooth_s
        Standard deviation (s) of the Gaussian low-pass applied to both
        profiles alike before they are compared (0: none).  Image motion
        carries the camera's shake (several hertz) on top of the signal,
        while a train's speed and heading change over seconds; the same
        zero-phase filter on both sides removes the shake without shifting
        the peak.  Visual samples nearer than ``2 × smooth_s`` to the ends of
        the video are left out, and gross outliers (Hampel test) are dropped
        first.
    min_correlation
        A peak below this is *weak*.
    prior
        ``(offset, sigma)`` known beforehand (a creation time): of the
        correlation's peaks the one most likely with the prior is taken, and
        a runner-up the prior makes unlikely is no ambiguity.

    Returns
    -------
    ClockOffset
        ``sigma_s`` is the time-delay uncertainty of the peak (residual noise
        over the profile's slope, per independent residual); a *weak* result
        (peak below ``min_correlation``, or a runner-up peak elsewhere within
        half the prominence) has it widened to the ambiguity: the distance to
        the runner-up, and the spread of the near-best peaks.

    Raises
    ------
    ProcessingError
        Too few samples, or no lag keeps the video inside the GNSS span.
    """
    good = np.isfinite(visual)
    vt = np.asarray(video_t, dtype=float)[good]
    vs = np.asarray(visual, dtype=float)[good]
    if vt.size < 20:
        raise ProcessingError("too few frames with measurable image motion")
    gt = np.asarray(gnss_t, dtype=float)
    gs = np.asarray(gnss, dtype=float)
    if smooth_s > 0:
        vs = _hampel(vs)
        keep = np.isfinite(vs)
        vt, vs = vt[keep], vs[keep]
        vs, inner = _gauss_smooth(vt, vs, smooth_s)
        if inner.sum() >= 20:
            vt, vs = vt[inner], vs[inner]
        if gt.size > 1:
            gs = _gauss_grid(gt, gs, smooth_s)
    step = float(step_s) if step_s else float(np.median(np.diff(vt)))
    duration = vt[-1] - vt[0]
    if search is None:
        slack = (1.0 - min_overlap) * duration
        search = (gt[0] - vt[0] - slack, gt[-1] - vt[-1] + slack)
    lo, hi = search
    if hi < lo:
        raise ProcessingError("the GNSS log is shorter than the video")
    lags = np.arange(lo, hi + step / 2, step)

    def score(lag: float) -> float:
        tt = vt + lag
        inside = (tt >= gt[0]) & (tt <= gt[-1])
        if inside.mean() < min_overlap:
            return -np.inf
        return _pearson(vs[inside], np.interp(tt[inside], gt, gs))

    scores = np.array([score(lag) for lag in lags])
    if not np.isfinite(scores).any():
        raise ProcessingError("no clock offset keeps the video inside the GNSS log")
    def refine(k: int) -> tuple[float, float, float, float]:
        """Offset, peak, formal sigma and independent samples of the peak at coarse lag ``k``."""
        # Golden-section on the continuous score around the coarse peak.
        a, b = lags[max(k - 1, 0)], lags[min(k + 1, lags.size - 1)]
        phi = (np.sqrt(5) - 1) / 2
        c, d = b - phi * (b - a), a + phi * (b - a)
        for _ in range(40):
            if score(c) > score(d):
                b = d
            else:
                a = c
            c, d = b - phi * (b - a), a + phi * (b - a)
        off = 0.5 * (a + b)
        # Uncertainty of a time-delay estimate: residual noise over the profile's slope,
        # with the sample count reduced to the number of independent residuals.
        tt = vt + off
        inside = (tt >= gt[0]) & (tt <= gt[-1])
        g = np.interp(tt[inside], gt, gs)
        slope, intercept = np.polyfit(g, vs[inside], 1)
        resid = vs[inside] - (slope * g + intercept)
        dg = np.gradient(g, tt[inside])
        r = resid - resid.mean()
        ac = np.correlate(r, r, "full")[r.size - 1 :] / max((r * r).sum(), 1e-12)
        below = np.flatnonzero(ac < np.exp(-1))
        corr_len = max(1, int(below[0]) if below.size else r.size)
        info = (slope * slope) * float((dg * dg).sum()) / corr_len
        formal = float(np.sqrt(resid.var() / info)) if info > 0 else float("inf")
        return float(off), score(off), formal, max(int(inside.sum()) / corr_len, 4.0)

    finite = np.isfinite(scores)
    best = int(np.nanargmax(np.where(finite, scores, -np.inf)))
    offset, peak, sigma, n_eff = refine(best)
    # Each lag's misfit against the best, in chi-square units, plus the prior's term where
    # there is one (a creation time, a hand-set value).  Between distinct peaks: Fisher's z
    # of the correlations over the independent samples (a difference of two z has variance
    # 2 / (n - 3)), which stays cautious where the best of many noise peaks is picked.
    # Around the peak, for its width: the likelihood ratio of the affine fit (its residual
    # variance is 1 - r^2 of the profile's).
    r_all = np.clip(np.where(finite, scores, 0.0), 0.0, 0.999999)
    z_all = np.arctanh(r_all)

    def misfit(n: float, local: bool = False) -> FloatArray:
        if local:
            chi2 = n * np.log((1.0 - r_all**2) / (1.0 - float(r_all.max()) ** 2))
        else:
            chi2 = (float(z_all.max()) - z_all) ** 2 * (n - 3.0) / 2.0
        if prior is not None:
            chi2 = chi2 + ((lags - prior[0]) / prior[1]) ** 2
        return np.where(finite, chi2, np.inf)

    sc = np.where(finite, scores, -np.inf)
    peaks = np.zeros(sc.size, dtype=bool)
    if sc.size > 2:
        peaks[1:-1] = (sc[1:-1] >= sc[:-2]) & (sc[1:-1] >= sc[2:])
    peaks[best] = True
    chi2 = misfit(n_eff)
    if prior is not None:
        k = int(np.argmin(np.where(peaks, chi2, np.inf)))
        if k != best:  # the prior picks another of the correlation's peaks
            best = k
            offset, peak, sigma, n_eff = refine(best)
            chi2 = misfit(n_eff)
    chi2 = chi2 - chi2[best]
    # The peak's own extent (down to halfway to the median score), and the runner-up outside it.
    runner_lag, runner, spread = _peak_check(lags, scores, best)
    half = 0.5 * (sc[best] + float(np.median(scores[finite])))
    lo_p, hi_p = best, best
    while lo_p > 0 and sc[lo_p - 1] > half:
        lo_p -= 1
    while hi_p < sc.size - 1 and sc[hi_p + 1] > half:
        hi_p += 1
    others = peaks.copy()
    others[lo_p : hi_p + 1] = False
    ambiguous = False
    if others.any():
        r_k = int(np.argmin(np.where(others, chi2, np.inf)))
        runner_lag, runner = float(lags[r_k]), float(scores[r_k])
        ambiguous = bool(chi2[r_k] < 4.0)
    # The lags not significantly worse than the best (95 %) bound it whatever the residual's
    # spectrum: a broad feature (a long transition, a slow speed change) under noise gives a
    # wide interval where the formal sigma stays small.
    local = misfit(n_eff, local=True)
    near = local - local[best] < 4.0
    lo_i, hi_i = best, best
    while lo_i > 0 and near[lo_i - 1]:
        lo_i -= 1
    while hi_i < near.size - 1 and near[hi_i + 1]:
        hi_i += 1
    ci_sigma = 0.25 * float(lags[hi_i] - lags[lo_i])  # a 95 % interval spans four sigma
    if math.isfinite(sigma):
        sigma = max(sigma, ci_sigma)
    prominence = scores[best] - float(np.median(scores[finite]))
    weak = bool(peak < min_correlation or ambiguous or not math.isfinite(sigma))
    note = f"peak {peak:.2f}"
    if math.isfinite(runner):
        note += f", runner-up {runner:.2f} at {runner_lag - offset:+.2f} s"
    if prior is not None:
        note += f", prior {prior[0] - offset:+.2f} s away (sigma {prior[1]:.2f} s)"
    if weak:
        widened = max(sigma if math.isfinite(sigma) else 0.0, spread)
        if ambiguous:
            widened = max(widened, abs(runner_lag - offset))
        if peak < min_correlation:
            # A low peak may be any of the lags that score nearly as well: at least the spread of the search.
            widened = max(widened, float(np.std(lags[finite & (scores >= peak - 0.5 * prominence)])))
        sigma = max(widened, step)
        note += f" (weak: {'ambiguous' if ambiguous else 'low'} peak, sigma widened to {sigma:.2f} s)"
    return ClockOffset(float(offset), sigma, method, float(peak), weak, note)


def offset_from_speed_correlation(
    video_t: FloatArray,
    visual_speed: FloatArray,
    gnss_t: FloatArray,
    gnss_speed: FloatArray,
    search: tuple[float, float] | None = None,
    step_s: float | None = None,
    min_overlap: float = 0.8,
    smooth_s: float = 0.2,
    min_correlation: float = 0.6,
    prior: tuple[float, float] | None = None,
) -> ClockOffset:
    """Find the offset that best aligns the visual and GNSS speed profiles.

    Parameters
    ----------
    video_t, visual_speed
        Video times and a quantity proportional to speed (any unit); NaNs ignored.
    gnss_t, gnss_speed
        GNSS times and speed (m/s), increasing times.
    search, step_s, min_overlap, smooth_s, min_correlation, prior
        See :func:`correlate_profiles`.

    Returns
    -------
    ClockOffset
        With ``method="speed-correlation"``; ``weak`` (and a widened sigma)
        when the peak is low or ambiguous.

    Raises
    ------
    ProcessingError
        When the speed does not vary at all, or no lag fits.
    """
    gs = np.asarray(gnss_speed, dtype=float)
    vs = np.asarray(visual_speed, dtype=float)
    if np.nanstd(gs) < 0.02 * max(float(np.nanmean(np.abs(gs))), 0.1) or np.nanstd(vs) < 1e-6:
        raise ProcessingError("the speed hardly varies, so the video clock cannot be matched to GNSS by speed")
    return correlate_profiles(
        video_t, vs, gnss_t, gs, "speed-correlation", search, step_s, min_overlap, smooth_s, min_correlation, prior
    )


def heading_rate(gnss_t: FloatArray, ve: FloatArray, vn: FloatArray, min_speed_mps: float = 0.5) -> FloatArray:
    """Rate of the GNSS heading (rad/s, clockwise positive) from the track velocity; 0 where stopped."""
    t = np.asarray(gnss_t, dtype=float)
    hd = np.unwrap(np.arctan2(np.asarray(ve, float), np.asarray(vn, float)))
    rate = np.gradient(hd, t) if t.size > 1 else np.zeros_like(hd)
    return np.where(np.hypot(ve, vn) >= min_speed_mps, rate, 0.0)


def offset_from_heading_rate(
    video_t: FloatArray,
    visual_yaw_rate: FloatArray,
    gnss_t: FloatArray,
    gnss_heading_rate: FloatArray,
    search: tuple[float, float] | None = None,
    step_s: float | None = None,
    min_overlap: float = 0.8,
    smooth_s: float = 0.5,
    min_correlation: float = 0.6,
    systematic_s: float = 0.5,
    prior: tuple[float, float] | None = None,
) -> ClockOffset:
    """Find the offset that aligns the yaw rate seen in the video with the GNSS heading rate.

    In a curve the body turns at ``speed × curvature``; the ground's image
    moves sideways in proportion (rotation, and the sideways swing of a camera
    ahead of the pivots).  Entering or leaving a curve (a transition) changes
    that rate, which fixes the lag even at a constant speed.

    Parameters
    ----------
    video_t, visual_yaw_rate
        Video times and a quantity proportional to the yaw rate, positive
        turning right (clockwise), any unit; NaNs ignored.
    gnss_t, gnss_heading_rate
        GNSS times and heading rate (:func:`heading_rate`).
    search, step_s, min_overlap, smooth_s, min_correlation, prior
        See :func:`correlate_profiles` (the yaw signal is noisier than the
        speed, so the default low-pass is wider).
    systematic_s
        Added (in quadrature) to the formal sigma.  The sideways image motion
        mixes the body's rotation with the sideways motion of a camera ahead
        of the pivots, seen over ground at various depths, and the two do not
        keep time on a transition: on the simulator's test-curve (30 km/h)
        the seen yaw ran 0.16 s behind the body's true yaw rate (0.10 s on
        the far half of the ground, 0.31 s on the near half), and the sync
        came out 0.19 s (60 m run) and 0.78 s (40 m run) early.  Until the
        depth is modelled (rotation = the lateral flow's part that does not
        grow with inverse depth), the estimate is a prior of this width
        (reconstruct refines it), not a final sync.

        Re-measured against the truth poses (issue 15, constant speed, no
        creation time): 60 m at 30 km/h, sync -0.177 s (seen yaw 0.146 s
        behind the camera's true yaw rate, GNSS heading rate 0.011 s ahead
        of it; the camera's true sideways velocity runs 0.133 s behind its
        yaw rate, as a body steered by a 12 m chord predicts, 0.168 s);
        40 m at 30 km/h, -0.777 s (seen yaw 0.217 s behind, and the GNSS
        heading rate 0.388 s behind the true yaw: one curve entry in a 5 s
        clip); 40 m at 10 km/h, +0.588 s.  A correction by the chord model's
        mean lag (``chord / (12 speed)``) gave -0.057, -0.657 and +0.948 s:
        not made.  The true errors lie within 1.6 sigma of this default.

    Returns
    -------
    ClockOffset
        With ``method="heading-rate-correlation"``.

    Raises
    ------
    ProcessingError
        No curve (the heading rate hardly varies), or no lag fits.
    """
    hr = np.asarray(gnss_heading_rate, dtype=float)
    # 0.2 degrees per second of variation: below that no transition lies in the log.
    if not np.isfinite(hr).any() or np.nanstd(hr) < math.radians(0.2):
        raise ProcessingError("no curve in the GNSS log (the heading rate hardly varies)")
    got = correlate_profiles(
        video_t, visual_yaw_rate, gnss_t, hr, "heading-rate-correlation", search, step_s, min_overlap, smooth_s,
        min_correlation, prior,
    )
    if systematic_s <= 0:
        return got
    sigma = math.hypot(got.sigma_s, systematic_s)
    return replace(got, sigma_s=sigma, note=f"{got.note}; sigma {got.sigma_s:.3f} s + {systematic_s:g} s systematic")


def _crossings(t: FloatArray, v: FloatArray, level: float) -> tuple[FloatArray, NDArray[np.int8]]:
    """Times where ``v`` crosses ``level`` (linear interpolation) and their kind (+1 start, -1 stop)."""
    above = v > level
    k = np.flatnonzero(above[1:] != above[:-1])
    if k.size == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int8)
    v0, v1 = v[k], v[k + 1]
    frac = np.clip((level - v0) / np.where(v1 != v0, v1 - v0, 1.0), 0.0, 1.0)
    return t[k] + frac * (t[k + 1] - t[k]), np.where(above[k + 1], 1, -1).astype(np.int8)


def offset_from_stops(
    video_t: FloatArray,
    visual_speed: FloatArray,
    gnss_t: FloatArray,
    gnss_speed: FloatArray,
    search: tuple[float, float] | None = None,
    stop_speed_mps: float = 0.5,
    window_s: float = 4.0,
    smooth_s: float = 0.2,
) -> ClockOffset:
    """The offset from the train's stops and starts, seen in the video and in GNSS.

    A standstill is zero in both speeds whatever the visual scale, so the
    moments the train stops or starts are found in each (where the speed
    crosses a quarter of its cruising level, at least ``stop_speed_mps``)
    and matched, kind for kind, at the one offset that pairs the most of
    them.  That coarse offset is then refined by correlating the two speed
    profiles over ``window_s`` around the matched events only.

    Parameters
    ----------
    video_t, visual_speed
        Video times and image speed (any unit); NaNs ignored.
    gnss_t, gnss_speed
        GNSS times and speed (m/s).
    search
        Range of offsets allowed; default: any.
    stop_speed_mps
        The GNSS speed below which the train counts as stopped (the floor of the level).
    window_s
        Half-width of the refinement window around each event.
    smooth_s
        Low-pass of both profiles (see :func:`correlate_profiles`).

    Returns
    -------
    ClockOffset
        With ``method="stops"``; ``correlation`` is that of the refinement.

    Raises
    ------
    ProcessingError
        No stop or start in the video or in GNSS, or none that match.
    """
    good = np.isfinite(visual_speed)
    vt = np.asarray(video_t, float)[good]
    vs = np.asarray(visual_speed, float)[good]
    gt = np.asarray(gnss_t, float)
    gs = np.asarray(gnss_speed, float)
    if vt.size < 20 or gt.size < 5:
        raise ProcessingError("too few samples to find stops")
    clean = _hampel(vs)
    keep = np.isfinite(clean)
    vt, vs = vt[keep], vs[keep]
    vs_s, _inner = _gauss_smooth(vt, clean[keep], smooth_s)
    gs_s = _gauss_grid(gt, gs, smooth_s)
    g_cruise = float(np.percentile(gs_s, 90))
    v_cruise = float(np.percentile(np.abs(vs_s), 90))
    if g_cruise <= stop_speed_mps or v_cruise <= 0:
        raise ProcessingError("the train hardly moves")
    g_level = max(stop_speed_mps, 0.25 * g_cruise)
    v_level = g_level / g_cruise * v_cruise
    ev_t, ev_k = _crossings(vt, vs_s, v_level)
    eg_t, eg_k = _crossings(gt, gs_s, g_level)
    if ev_t.size == 0:
        raise ProcessingError("the train neither stops nor starts during the video")
    if eg_t.size == 0:
        raise ProcessingError("the train neither stops nor starts in the GNSS log")
    # Candidate offsets: every same-kind pairing; keep the one that pairs the most events.
    tol = 1.0
    best: tuple[int, float, float] | None = None  # (matched, -spread, offset)
    for i in range(ev_t.size):
        for j in np.flatnonzero(eg_k == ev_k[i]):
            off = float(eg_t[j] - ev_t[i])
            if search is not None and not search[0] <= off <= search[1]:
                continue
            diffs = []
            for m in range(ev_t.size):
                same = eg_k == ev_k[m]
                if same.any():
                    d = eg_t[same] - ev_t[m] - off
                    if np.abs(d).min() <= tol:
                        diffs.append(float(d[np.argmin(np.abs(d))]))
            cand = (len(diffs), -float(np.std(diffs)), off + float(np.mean(diffs)))
            if best is None or cand[:2] > best[:2]:
                best = cand
    if best is None:
        raise ProcessingError("no stop or start of the video matches one in the GNSS log")
    matched, _spread, coarse = best
    near = np.zeros(vt.size, dtype=bool)
    for e in ev_t:
        near |= np.abs(vt - e) <= window_s
    v_near = np.where(near, vs, np.nan)
    try:
        fine = correlate_profiles(
            vt, v_near, gt, gs, "stops", (coarse - 1.0, coarse + 1.0), None, 0.0, smooth_s, 0.6,
        )
    except ProcessingError:
        fine = None
    note = f"{matched} of {ev_t.size} stop/start events matched"
    if fine is not None and abs(fine.offset_s - coarse) < 1.0 and not fine.weak:
        return replace(fine, note=f"{note}; refined by the speed around them ({fine.note})")
    # The crossings alone: timing within a sample interval or two, and the level's scale.
    dt = max(float(np.median(np.diff(vt))), float(np.median(np.diff(gt))))
    return ClockOffset(coarse, max(dt, 0.1) / math.sqrt(matched), "stops", float("nan"), True, f"{note}; not refined")


def choose_offset(
    candidates: list[ClockOffset],
    prefer: str | None = None,
    weak_sigma_s: float = 0.1,
) -> tuple[ClockOffset, list[str]]:
    """The best of the clock offsets, cross-checked against the others.

    The one with the smallest sigma is taken (or the ``prefer``-red method,
    when present: a hand-set offset is the user's decision).  Every other
    estimate is compared with it: a disagreement beyond three combined
    sigmas is reported, and widens the chosen sigma to cover it (which of
    two disagreeing sources is wrong is not known here; reconstruct refines
    the offset from the GCPs within that sigma).

    Parameters
    ----------
    candidates
        The estimates found (at least one).
    prefer
        A ``method`` to take whatever its sigma, if present.
    weak_sigma_s
        A chosen sigma above this is reported as a weak sync.

    Returns
    -------
    chosen, warnings
        The offset used (``sigma_s`` possibly widened, ``weak`` set when it is
        weak) and the warnings to show.

    Raises
    ------
    ProcessingError
        ``candidates`` is empty.
    """
    if not candidates:
        raise ProcessingError("no source for the clock offset")
    ranked = sorted(candidates, key=lambda c: (c.sigma_s, c.weak))
    chosen = next((c for c in candidates if c.method == prefer), ranked[0])
    warnings: list[str] = []
    sigma = chosen.sigma_s
    for other in candidates:
        if other is chosen:
            continue
        diff = other.offset_s - chosen.offset_s
        combined = math.hypot(other.sigma_s, chosen.sigma_s)
        if abs(diff) > 3.0 * combined:
            warnings.append(
                f"the clock offset from {other.source} ({diff:+.3f} s from {chosen.source}, sigma {other.sigma_s:.3f} s) "
                f"disagrees with the one used ({chosen.source}, sigma {chosen.sigma_s:.3f} s)"
            )
            sigma = max(sigma, abs(diff))
    weak = chosen.weak or sigma > weak_sigma_s
    out = replace(chosen, sigma_s=sigma, weak=weak)
    return out, warnings


def provisional_offset(
    video_t0: float, video_t1: float, gnss_t0: float, gnss_t1: float, min_sigma_s: float = 1.0
) -> ClockOffset:
    """A provisional clock offset when no source gives one: the video placed in the middle of the GNSS log.

    Only usable where something else fixes the clock later (GCPs seen in the
    video: reconstruct fits the offset to them).  The video must lie inside
    the log to be mapped at all, so the middle is wrong by at most half the
    log's slack around it; the sigma says that (at least ``min_sigma_s``).

    Parameters
    ----------
    video_t0, video_t1
        First and last video time (s).
    gnss_t0, gnss_t1
        First and last GNSS time (s, the clock of the offset).
    min_sigma_s
        Floor of the sigma (a log that just covers the video is no sharper a clock).

    Returns
    -------
    ClockOffset
        ``method="none-gcp-pending"``, ``weak=True``.
    """
    duration = float(video_t1 - video_t0)
    slack = float(gnss_t1 - gnss_t0) - duration
    offset = 0.5 * (gnss_t0 + gnss_t1) - 0.5 * (video_t0 + video_t1)
    # A log shorter than the video: the video still has to overlap it.
    sigma = max(0.5 * abs(slack), min_sigma_s)
    note = (
        f"no sync source: the video placed in the middle of the GNSS log ({slack:.1f} s of log beyond the video), "
        "sigma half that slack; reconstruct fits the clock to the GCPs"
    )
    return ClockOffset(offset, sigma, GCP_PENDING, weak=True, note=note)


def offset_from_gpsu(video_t: FloatArray, utc: FloatArray, min_sigma_s: float = 0.001) -> ClockOffset:
    """Fit one robust ``utc = offset + video_t`` line to a GoPro's GPS time stamps.

    GoPro writes one ``GPSU`` (UTC of a fix) per telemetry packet of about a
    second; it is often stale (the last fix, not the packet's start) and
    jitters by a fix period, and the first packets of a recording may carry a
    time from before the fix settled.  The slope is fixed at one (both clocks
    run at the same rate to a few ppm) and the intercept is the median of the
    per-packet differences, refined as the mean of those within 3 robust
    standard deviations.

    Parameters
    ----------
    video_t
        Video times (s) of the samples (or packet starts).
    utc
        Their GPSU-based UTC (POSIX s); NaN where a packet had no UTC.
    min_sigma_s
        Floor of the reported uncertainty (GPSU has a millisecond resolution).

    Returns
    -------
    ClockOffset
        ``method="gpsu"``; ``correlation`` is the fraction of packets kept.

    Raises
    ------
    ProcessingError
        When no sample has a valid UTC.
    """
    vt = np.asarray(video_t, dtype=float)
    ut = np.asarray(utc, dtype=float)
    good = np.isfinite(vt) & np.isfinite(ut)
    if not good.any():
        raise ProcessingError("the GoPro telemetry carries no valid GPS time (GPSU)")
    diff = ut[good] - vt[good]
    # Samples of one packet share its difference exactly: one value per packet,
    # so that long packets do not outvote short ones and n counts packets.
    packets = diff[np.r_[True, np.abs(np.diff(diff)) > 1e-4]]
    med = float(np.median(packets))
    mad = 1.4826 * float(np.median(np.abs(packets - med)))
    scale = max(mad, min_sigma_s)
    inliers = packets[np.abs(packets - med) <= 3.0 * scale]
    offset = float(np.mean(inliers))
    spread = float(np.std(inliers, ddof=1)) if inliers.size > 1 else scale
    sigma = float(max(spread / np.sqrt(inliers.size), min_sigma_s))
    return ClockOffset(offset, sigma, "gpsu", float(inliers.size / packets.size))


# --------------------------------------------------------------------------- synchronising one video


@dataclass(frozen=True)
class ClockSync:
    """Settings of the clock synchronisation (:func:`sync_clock`; ``ingest.*`` in railsight.yaml).

    Attributes
    ----------
    clock_offset_s, clock_offset_sigma_s
        A hand-set offset (None: not set) and its 1-sigma.
    creation_time_sigma_s
        1-sigma of the MP4 ``creation_time`` prior.
    sync_search_s
        Offsets searched around a prior, seconds either way.
    sync_min_correlation
        Weakest correlation accepted from the speed and heading-rate profiles.
    stop_speed_mps
        Below this speed the train counts as stopped.
    """

    clock_offset_s: float | None
    clock_offset_sigma_s: float
    creation_time_sigma_s: float
    sync_search_s: float
    sync_min_correlation: float
    stop_speed_mps: float


SOURCES = ("manual", "gpsu", "creation_time", "speed", "heading_rate", "stops", GCP_PENDING)


@dataclass
class ClockCandidate:
    """One source of the clock offset as tried (``ingest.json``'s ``clock_candidates``)."""

    source: str
    clock: ClockOffset | None  # absolute offset; None where the source gave none
    note: str
    used: bool = False

    def as_json(self) -> dict[str, Any]:
        c = self.clock
        score = c.correlation if c is not None and math.isfinite(c.correlation) else None
        return {
            "source": self.source,
            "offset_s": c.offset_s if c is not None else None,
            "sigma_s": c.sigma_s if c is not None else None,
            "score": score,
            "used": self.used,
            "note": self.note,
        }


def _search_window(
    vt: FloatArray, track: Track, prior: ClockOffset | None, cfg: ClockSync
) -> tuple[float, float] | None:
    """Offsets (relative clock) worth searching: inside the GNSS log, and near a prior when there is one."""
    t0, t1 = track.smooth.t0, track.smooth.t1
    if not vt.size or vt[-1] <= vt[0]:
        return None
    slack = 0.2 * (vt[-1] - vt[0])
    full = (t0 - vt[0] - slack, t1 - vt[-1] + slack)
    if prior is None:
        return full
    # A prior can be badly wrong (a camera clock minutes off): search well beyond its sigma.
    reach = min(cfg.sync_search_s, max(10.0 * prior.sigma_s, 2.0)) if prior.method == "manual" else cfg.sync_search_s
    rel = prior.offset_s - track.t_ref
    lo, hi = max(full[0], rel - reach), min(full[1], rel + reach)
    return (lo, hi) if lo < hi else full


def _creation_prior(times_s: FloatArray, created: float | None, track: Track, cfg: ClockSync) -> ClockCandidate:
    name = "creation_time"
    if created is None:
        return ClockCandidate(name, None, "the video has no creation_time")
    stamp = f"{datetime.fromtimestamp(created, UTC):%Y-%m-%dT%H:%M:%SZ}"
    duration = float(times_s[-1] - times_s[0]) if times_s.size else 0.0
    rel = created - track.t_ref
    if rel + duration < track.smooth.t0 - cfg.sync_search_s or rel > track.smooth.t1 + cfg.sync_search_s:
        return ClockCandidate(name, None, f"creation_time {stamp} is far from the GNSS log (another clock or time zone); not used")
    # A whole-second stamp of the start: on average half a second early.
    clock = ClockOffset(
        created + 0.5, cfg.creation_time_sigma_s, "creation-time", weak=True,
        note=f"{stamp} + 0.5 s (whole-second stamp), sigma ingest.creation_time_sigma_s",
    )
    return ClockCandidate(name, clock, clock.note)


def _measured(
    name: str, fn: Any, track: Track, *args: Any, **kwargs: Any
) -> ClockCandidate:
    """Run one data-driven estimator (relative clock); its failure is a note, not a stop."""
    try:
        rel: ClockOffset = fn(*args, **kwargs)
    except ProcessingError as exc:
        return ClockCandidate(name, None, exc.message)
    clock = ClockOffset(
        rel.offset_s + track.t_ref, rel.sigma_s, rel.method, rel.correlation, rel.weak, rel.note
    )
    return ClockCandidate(name, clock, rel.note)


def sync_clock(
    path: Path,
    times_s: FloatArray,
    creation_time: float | None,
    motion: tuple[FloatArray, FloatArray, FloatArray] | None,
    track: Track,
    gpsu: ClockOffset | None,
    cfg: ClockSync,
    warnings: list[str],
    count_gcps: Callable[[], int] = lambda: 0,
) -> tuple[ClockOffset, list[ClockCandidate]]:
    """The clock offset of one video from every source there is, the best taken and cross-checked.

    Parameters
    ----------
    path
        The video (for the messages).
    times_s
        Its frame times (video clock).
    creation_time
        Its container's ``creation_time`` (POSIX seconds), or None.
    motion
        Image motion ``(time, speed, yaw rate)`` on the video clock; None
        where not measured (the GPS time or a sharp hand-set offset fixes the clock).
    track
        The GNSS track.
    gpsu
        The GoPro GPS-time offset of this video, if any.
    cfg
        Hand-set offset and search settings.
    warnings
        Appended to: disagreements, a weak or provisional clock.
    count_gcps
        The project's GCP count (asked only when no source gives the offset).

    Returns
    -------
    tuple
        The offset chosen (absolute: GNSS POSIX time = video time + offset)
        and every candidate as tried.

    With no source at all but 3 or more GCPs (``count_gcps``), a provisional
    offset (:func:`railsight.core.timesync.provisional_offset`, source
    ``none-gcp-pending``) that reconstruct replaces with one fitted to the GCPs.

    Raises
    ------
    ProcessingError
        No source at all gave an offset, and fewer than 3 GCPs.
    """
    cands: dict[str, ClockCandidate] = {}
    manual = None
    if cfg.clock_offset_s is not None:
        manual = ClockOffset(
            float(cfg.clock_offset_s), float(cfg.clock_offset_sigma_s), "manual",
            note="ingest.clock_offset_s, sigma ingest.clock_offset_sigma_s",
        )
        cands["manual"] = ClockCandidate("manual", manual, manual.note)
    else:
        cands["manual"] = ClockCandidate("manual", None, "ingest.clock_offset_s not set")
    cands["gpsu"] = (
        ClockCandidate("gpsu", gpsu, f"GoPro GPS time, {gpsu.correlation:.0%} of the packets agree")
        if gpsu is not None
        else ClockCandidate("gpsu", None, "no GoPro GPS time for this video")
    )
    cands["creation_time"] = _creation_prior(times_s, creation_time, track, cfg)
    if motion is None:
        why = "not measured: the GoPro GPS time or a hand-set offset within a frame period fixes the clock"
        for name in ("speed", "heading_rate", "stops"):
            cands[name] = ClockCandidate(name, None, why)
    else:
        vt, vs, vy = motion
        prior = manual or cands["creation_time"].clock
        search = _search_window(vt, track, prior, cfg)
        rel_prior = (prior.offset_s - track.t_ref, prior.sigma_s) if prior is not None else None
        t0, t1 = track.smooth.t0, track.smooth.t1
        gt = np.arange(t0, t1, 0.05)
        ve, vn, _ = track.smooth.velocity(gt)
        gs = np.hypot(ve, vn)
        step = None
        if search is not None and vt.size > 1:
            # Cap the lag count: the coarse grid only has to land beside the peak.
            step = max(float(np.median(np.diff(vt))), (search[1] - search[0]) / 20_000)
        cands["speed"] = _measured(
            "speed", offset_from_speed_correlation, track, vt, vs, gt, gs, search=search, step_s=step,
            min_correlation=cfg.sync_min_correlation, prior=rel_prior,
        )
        cands["heading_rate"] = _measured(
            "heading_rate", offset_from_heading_rate, track, vt, vy, gt,
            heading_rate(gt, ve, vn, max(cfg.stop_speed_mps, 0.3)), search=search, step_s=step,
            min_correlation=cfg.sync_min_correlation, prior=rel_prior,
        )
        cands["stops"] = _measured(
            "stops", offset_from_stops, track, vt, vs, gt, gs, search=search, stop_speed_mps=cfg.stop_speed_mps,
        )
    found = [c.clock for c in cands.values() if c.clock is not None]
    if not found:
        notes = "; ".join(f"{c.source}: {c.note}" for c in cands.values())
        n_gcps = count_gcps()
        if n_gcps < 3 or not times_s.size:
            raise ProcessingError(
                f"{path}: cannot synchronise the video with GNSS: no source gives the clock offset ({notes}), "
                f"and the project has {n_gcps} GCPs (kind gcp in inputs.gcps; 3 seen in the video would fix the clock)",
                hint="set ingest.clock_offset_s (GNSS UTC POSIX seconds at video time 0) and ingest.clock_offset_sigma_s "
                "in railsight.yaml, or give at least 3 GCPs in inputs.gcps",
            )
        # GCPs seen in the video are a source too: reconstruct fits the clock to them.  Until
        # then the video sits in the middle of the log, flagged (the key frames do not need
        # the precise clock: they are picked by image overlap).
        rel = provisional_offset(float(times_s[0]), float(times_s[-1]), track.smooth.t0, track.smooth.t1)
        pending = replace(rel, offset_s=rel.offset_s + track.t_ref)
        cands[GCP_PENDING] = ClockCandidate(GCP_PENDING, pending, pending.note, used=True)
        warnings.append(
            f"{path.name}: no source gives the clock offset ({notes}); a provisional clock (the video in the middle of the "
            f"GNSS log, +-{pending.sigma_s:.1f} s, clock_source {GCP_PENDING}) is used until reconstruct fits it to the "
            f"{n_gcps} GCPs; positions in frames.csv are provisional"
        )
        return pending, list(cands.values())
    chosen, disagree = choose_offset(found, prefer="manual" if manual is not None else None)
    for c in cands.values():
        c.used = c.clock is not None and c.clock.method == chosen.method
    warnings.extend(f"{path.name}: {w}" for w in disagree)
    if chosen.weak:
        warnings.append(
            f"{path.name}: weak clock sync: {chosen.source} gives the offset only to +-{chosen.sigma_s:.2f} s "
            f"({chosen.note}); reconstruct refines it from the GCPs within that sigma, or set ingest.clock_offset_s "
            "and ingest.clock_offset_sigma_s"
        )
    return chosen, list(cands.values())
