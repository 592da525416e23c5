"""Per-frame quantities for ingest: visual speed, GNSS coverage, camera positions, CRS choice.

Pure functions on arrays (times in seconds on one clock, coordinates in metres
of a projected CRS); the ingest stage does the file work around them.
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.timesync import ground_motion_px
from railsight.core.trajectory import SmoothTrack, apply_lever_arm, group_clips, heading_deg

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "FramePositions", "MotionMeter", "chord_heading", "coverage_mask", "frame_positions", "ground_mask", "utm_epsg", "visual_speed",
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
        lit = cv2.erode(lit, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
        mask[lit == 0] = 0
    return mask


def visual_speed(
    times_s: FloatArray,
    grays: Mapping[int, NDArray[np.uint8]],
    ground_fraction: float = 0.45,
) -> tuple[FloatArray, FloatArray]:
    """Image motion speed (pixels per second) between consecutive sampled frames.

    Parameters
    ----------
    times_s
        Presentation time of every frame.
    grays
        ``{frame index: gray image}`` for the sampled frames (same size).
    ground_fraction
        Lower fraction of the image measured.

    Returns
    -------
    t, speed
        Mid-times of each pair of consecutive sampled frames and the median
        feature motion divided by their time difference (NaN where too few
        features were tracked).
    """
    idx = sorted(grays)
    if len(idx) < 2:
        return np.zeros(0), np.zeros(0)
    h, w = grays[idx[0]].shape[:2]
    mask = ground_mask(h, w, ground_fraction, grays[idx[0]])
    t_out = np.empty(len(idx) - 1)
    v_out = np.empty(len(idx) - 1)
    for k, (a, b) in enumerate(zip(idx[:-1], idx[1:], strict=True)):
        ta, tb = float(times_s[a]), float(times_s[b])
        t_out[k] = 0.5 * (ta + tb)
        dt = tb - ta
        v_out[k] = ground_motion_px(grays[a], grays[b], mask) / dt if dt > 0 else np.nan
    return t_out, v_out


class MotionMeter:
    """Ground motion between consecutive sampled frames, measured as frames arrive.

    With ``threaded`` the measurement runs in one worker thread (OpenCV
    releases the GIL), overlapping the decoder, so that synchronising by
    speed costs little more than decoding.

    Parameters
    ----------
    ground_fraction
        Lower fraction of the image measured.
    max_corners
        Features tracked per pair.
    threaded
        Measure in a worker thread.
    """

    def __init__(self, ground_fraction: float = 0.45, max_corners: int = 100, threaded: bool = True) -> None:
        self._fraction = ground_fraction
        self._corners = max_corners
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="motion") if threaded else None
        self._prev: tuple[float, NDArray[np.uint8]] | None = None
        self._mask: NDArray[np.uint8] | None = None
        self._pairs: list[tuple[float, float, Future[float] | float]] = []

    def add(self, index: int, time_s: float, gray: NDArray[np.uint8]) -> None:
        """Take the next sampled frame (``index`` unused; the signature fits ``scan_video``'s ``on_gray``)."""
        if self._mask is None:
            self._mask = ground_mask(gray.shape[0], gray.shape[1], self._fraction, gray)
        if self._prev is not None:
            t0, g0 = self._prev
            if self._pool is not None:
                job: Future[float] | float = self._pool.submit(ground_motion_px, g0, gray, self._mask, self._corners)
            else:
                job = ground_motion_px(g0, gray, self._mask, self._corners)
            self._pairs.append((0.5 * (t0 + time_s), time_s - t0, job))
        self._prev = (time_s, gray)

    def result(self) -> tuple[FloatArray, FloatArray]:
        """Mid-times of the pairs and image speed (px/s; NaN where untrackable)."""
        t = np.array([p[0] for p in self._pairs], dtype=float)
        v = np.empty(t.size)
        for k, (_, dt, job) in enumerate(self._pairs):
            px = job.result() if isinstance(job, Future) else job
            v[k] = px / dt if dt > 0 else np.nan
        if self._pool is not None:
            self._pool.shutdown()
        return t, v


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


def chord_heading(track: SmoothTrack, t: FloatArray, chord_m: float = 12.0, step_s: float = 0.02) -> FloatArray:
    """Body heading at times ``t``: direction of the track chord of ``chord_m`` centred on the antenna.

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

    Returns
    -------
    numpy.ndarray
        Degrees clockwise from grid north, in ``[0, 360)``.
    """
    t = np.asarray(t, float)
    grid = np.arange(track.t0, track.t1 + step_s, step_s)
    grid[-1] = min(grid[-1], track.t1)
    ve, vn, _ = track.velocity(grid)
    sp = np.hypot(ve, vn)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(grid))])
    s += 1e-9 * np.arange(s.size)  # strictly increasing for the inverse interpolation
    st = np.interp(t, grid, s)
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
            heading = chord_heading(track, ti, heading_chord_m)
        else:
            heading = heading_deg(ve, vn, min_speed_mps=max(0.3, 0.5 * stop_speed_mps))
        if np.isnan(heading).all():
            heading = np.zeros_like(heading)  # never moved: the lever arm's direction is unknown
        ce, cn, ch = apply_lever_arm(ae, an, ah, heading, *lever_arm)
        speed = np.hypot(ve, vn)
        e[inside], n[inside], h[inside], hd[inside], sp[inside] = ce, cn, ch, heading, speed
        c, s = group_clips(speed, stop_speed_mps, clip_tolerance, min_clip_frames)
        clip[inside] = c + first_clip
        stopped[inside] = s
    return FramePositions(e, n, h, hd, sp, covered, clip, stopped)
