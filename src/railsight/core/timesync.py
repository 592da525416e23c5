"""Synchronising the video clock with GNSS time.

The offset is ``gnss_time = video_time + offset``.  Without GoPro GPSU time in
the file itself, it is found by correlating the speed seen in the video (the
image motion of the ground, proportional to speed with an unknown scale) with
the GNSS speed: the lag that best aligns the two profiles is the offset.  A
train's speed must vary during the video for this to be observable; the
result says how sharp the peak is.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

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
        ``gpsu`` (camera's own GPS time), ``speed-correlation``, or ``manual``.
    correlation
        Peak correlation of the speed profiles (1 = identical shape); NaN if not used.
    """

    offset_s: float
    sigma_s: float
    method: str
    correlation: float = float("nan")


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


def offset_from_speed_correlation(
    video_t: FloatArray,
    visual_speed: FloatArray,
    gnss_t: FloatArray,
    gnss_speed: FloatArray,
    search: tuple[float, float] | None = None,
    step_s: float | None = None,
    min_overlap: float = 0.8,
    smooth_s: float = 0.2,
) -> ClockOffset:
    """Find the offset that best aligns the visual and GNSS speed profiles.

    Parameters
    ----------
    video_t, visual_speed
        Video times and a quantity proportional to speed (any unit); NaNs ignored.
    gnss_t, gnss_speed
        GNSS times and speed (m/s), increasing times.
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
        carries the camera's shake (several hertz) on top of the speed, while
        a train's speed changes over seconds; the same zero-phase filter on
        both sides removes the shake without shifting the peak.  Visual
        samples nearer than ``2 × smooth_s`` to the ends of the video are
        left out, and gross outliers (Hampel test) are dropped first.

    Returns
    -------
    ClockOffset
        With ``method="speed-correlation"``.

    Raises
    ------
    ProcessingError
        When the speed does not vary enough to fix the offset, or no lag fits.
    """
    good = np.isfinite(visual_speed)
    vt = np.asarray(video_t, dtype=float)[good]
    vs = np.asarray(visual_speed, dtype=float)[good]
    if vt.size < 20:
        raise ProcessingError("too few frames with measurable image motion to synchronise the clocks")
    gt = np.asarray(gnss_t, dtype=float)
    gs = np.asarray(gnss_speed, dtype=float)
    if np.nanstd(gs) < 0.02 * max(float(np.nanmean(np.abs(gs))), 0.1) or np.std(vs) < 1e-6:
        raise ProcessingError(
            "the speed hardly varies, so the video clock cannot be matched to GNSS by speed",
            hint="set ingest.clock_offset_s by hand, or use a GoPro file with GPS time",
        )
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
        raise ProcessingError("the GNSS log is shorter than the video; cannot synchronise by speed")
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
    best = int(np.nanargmax(np.where(np.isfinite(scores), scores, -np.inf)))
    # Refine around the coarse peak (golden-section on the continuous score).
    a, b = lags[max(best - 1, 0)], lags[min(best + 1, lags.size - 1)]
    phi = (np.sqrt(5) - 1) / 2
    c, d = b - phi * (b - a), a + phi * (b - a)
    for _ in range(40):
        if score(c) > score(d):
            b = d
        else:
            a = c
        c, d = b - phi * (b - a), a + phi * (b - a)
    offset = 0.5 * (a + b)
    peak = score(offset)
    # Uncertainty of a time-delay estimate: residual noise over the speed slope,
    # with the sample count reduced to the number of independent residuals.
    tt = vt + offset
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
    sigma = float(np.sqrt(resid.var() / info)) if info > 0 else float("inf")
    return ClockOffset(float(offset), sigma, "speed-correlation", float(peak))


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
