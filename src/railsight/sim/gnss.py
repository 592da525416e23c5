"""Simulated GNSS receiver: fixes from antenna truth with an RTK or standalone noise model.

The truth is the antenna phase centre in a projected CRS (``e, n`` metres,
``h`` ellipsoidal height in metres) as a function of UTC time in POSIX
seconds.  :func:`simulate_gnss` samples it on whole receiver epochs
(``k / rate_hz``), adds noise, converts to WGS 84 latitude/longitude with
pyproj and returns a :class:`GnssFixes` record, the same record the GNSS
file readers in :mod:`railsight.io` return.

Noise models (:data:`NOISE_MODELS`):

``rtk``
    RTK fixed (GGA quality 4): white noise σ 2 cm per horizontal axis and
    3 cm vertical, HDOP ≈ 0.7, 14–20 satellites.
``float``
    RTK float (quality 5): 4 cm / 6 cm white noise plus a 6 cm / 10 cm
    Gauss–Markov drift (time constant 60 s), HDOP ≈ 0.9, 10–16 satellites.
``standalone``
    Autonomous single-point fix (quality 1): a first-order Gauss–Markov
    drift (σ 1.4 m per horizontal axis, so ≈ 2 m horizontal RMS, and 3 m
    vertical, time constant 180 s) plus 0.3 m / 0.5 m white noise, HDOP ≈ 1.2,
    8–14 satellites.

Speed and course over ground come from the truth velocity (central
difference) plus white noise; course is NaN while the speed is below
``min_course_speed_mps`` (a receiver reports no course at standstill).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from railsight.core.gnss import GnssFixes, GnssReadStats, wgs84_transformer
from railsight.errors import ParameterError

FloatArray = NDArray[np.float64]
TruthFunction = Callable[[FloatArray], tuple[ArrayLike, ArrayLike, ArrayLike]]

__all__ = [
    "NOISE_MODELS",
    "GnssFixes",
    "GnssReadStats",
    "NoiseModel",
    "simulate_gnss",
    "truth_function",
]


@dataclass(frozen=True)
class NoiseModel:
    """Error model of a simulated receiver.

    Attributes
    ----------
    name
        Label.
    quality
        GGA fix quality reported.
    sigma_h_m, sigma_v_m
        White noise σ per horizontal axis and vertical (metres).
    drift_h_m, drift_v_m
        Stationary σ of the first-order Gauss–Markov drift per axis (metres).
    drift_tau_s
        Correlation time of the drift (seconds).
    hdop_mean
        Typical HDOP (the simulated HDOP wanders slowly around it).
    nsat_range
        Inclusive range of the number of satellites.
    sigma_speed_mps
        White noise on speed over ground (m/s).
    """

    name: str
    quality: int
    sigma_h_m: float
    sigma_v_m: float
    drift_h_m: float = 0.0
    drift_v_m: float = 0.0
    drift_tau_s: float = 180.0
    hdop_mean: float = 1.0
    nsat_range: tuple[int, int] = (8, 14)
    sigma_speed_mps: float = 0.05


#: Built-in noise models by name.
NOISE_MODELS: dict[str, NoiseModel] = {
    "rtk": NoiseModel("rtk", 4, 0.02, 0.03, hdop_mean=0.7, nsat_range=(14, 20), sigma_speed_mps=0.02),
    "float": NoiseModel(
        "float", 5, 0.04, 0.06, drift_h_m=0.06, drift_v_m=0.10, drift_tau_s=60.0,
        hdop_mean=0.9, nsat_range=(10, 16), sigma_speed_mps=0.04,
    ),
    "standalone": NoiseModel(
        "standalone", 1, 0.3, 0.5, drift_h_m=1.4, drift_v_m=3.0, drift_tau_s=180.0,
        hdop_mean=1.2, nsat_range=(8, 14), sigma_speed_mps=0.1,
    ),
}


def truth_function(t: ArrayLike, e: ArrayLike, n: ArrayLike, h: ArrayLike) -> TruthFunction:
    """Wrap dense truth samples as a callable by linear interpolation.

    Parameters
    ----------
    t
        Increasing UTC POSIX seconds.
    e, n, h
        Antenna positions at ``t``.

    Returns
    -------
    callable
        ``f(times) -> (e, n, h)``; times outside ``t`` are clamped to the ends.
    """
    t = np.asarray(t, float)
    cols = [np.asarray(c, float) for c in (e, n, h)]
    if t.ndim != 1 or t.size < 2 or any(c.shape != t.shape for c in cols):
        raise ParameterError("truth arrays t, e, n, h must be 1-D, of equal length >= 2")
    if np.any(np.diff(t) <= 0):
        raise ParameterError("truth times must be strictly increasing")

    def f(times: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        times = np.asarray(times, float)
        return tuple(np.interp(times, t, c) for c in cols)

    return f


def _gauss_markov(rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float) -> FloatArray:
    """Stationary first-order Gauss–Markov sequence with σ ``sigma`` and time constant ``tau``."""
    out = np.zeros(n)
    if sigma <= 0.0 or n == 0:
        return out
    phi = math.exp(-dt / tau)
    q = sigma * math.sqrt(1.0 - phi * phi)
    w = rng.standard_normal(n)
    out[0] = sigma * w[0]
    for i in range(1, n):  # recursion; n is at most a few 10⁵ epochs
        out[i] = phi * out[i - 1] + q * w[i]
    return out


def simulate_gnss(
    truth: TruthFunction | tuple[ArrayLike, ArrayLike, ArrayLike, ArrayLike],
    crs: str | int,
    t_start: float | None = None,
    t_end: float | None = None,
    rate_hz: float = 10.0,
    noise: str | NoiseModel = "rtk",
    seed: int = 0,
    min_course_speed_mps: float = 0.2,
) -> GnssFixes:
    """Sample antenna truth as a GNSS receiver would report it.

    Parameters
    ----------
    truth
        Either a callable ``f(t_utc) -> (e, n, h)`` (vectorised) or dense
        arrays ``(t_utc, e, n, h)``.
    crs
        Projected CRS of ``e, n`` (any EPSG projected CRS, e.g. ``"EPSG:32636"``).
    t_start, t_end
        Time span (POSIX seconds).  Default: the span of the truth arrays
        (required with a callable).
    rate_hz
        Fix rate, 1–10 Hz.  Epochs fall on multiples of ``1 / rate_hz``.
    noise
        ``"rtk"``, ``"standalone"`` or a :class:`NoiseModel`.
    seed
        Random seed; the same seed gives the same fixes.
    min_course_speed_mps
        Below this speed the course is reported as unknown (NaN).

    Returns
    -------
    GnssFixes
        The simulated fixes (``h`` ellipsoidal).
    """
    if not (1.0 <= rate_hz <= 10.0):
        raise ParameterError(f"GNSS rate {rate_hz} Hz is outside 1-10 Hz")
    if isinstance(noise, str):
        if noise not in NOISE_MODELS:
            raise ParameterError(f"unknown GNSS noise model {noise!r}", f"use one of {sorted(NOISE_MODELS)}")
        model = NOISE_MODELS[noise]
    else:
        model = noise
    vel: tuple[FloatArray, FloatArray, FloatArray] | None = None
    if callable(truth):
        f = truth
        if t_start is None or t_end is None:
            raise ParameterError("t_start and t_end are required when the truth is a callable")
    else:
        t_arr = np.asarray(truth[0], float)
        f = truth_function(*truth)
        # One-sided at the ends (a central difference would see the clamped ends as a stop).
        vel = (t_arr, np.gradient(np.asarray(truth[1], float), t_arr), np.gradient(np.asarray(truth[2], float), t_arr))
        t_start = float(t_arr[0]) if t_start is None else t_start
        t_end = float(t_arr[-1]) if t_end is None else t_end
    if t_end < t_start:
        raise ParameterError(f"GNSS time span ends ({t_end}) before it starts ({t_start})")

    dt = 1.0 / rate_hz
    # Whole epochs: receivers time-tag fixes on multiples of the output interval.
    k0 = math.ceil(round(t_start * rate_hz, 6))
    k1 = math.floor(round(t_end * rate_hz, 6))
    t = np.arange(k0, k1 + 1, dtype=np.float64) / rate_hz
    n = t.size
    if n == 0:
        return GnssFixes.empty()
    rng = np.random.default_rng(seed)

    e, nn, h = (np.asarray(c, float) for c in f(t))
    # Velocity by central difference on the truth itself (not on the noisy fixes).
    if vel is None:
        eps = 0.05
        ea, na, _ = (np.asarray(c, float) for c in f(t - eps))
        eb, nb, _ = (np.asarray(c, float) for c in f(t + eps))
        ve = (eb - ea) / (2 * eps)
        vn = (nb - na) / (2 * eps)
    else:
        ve = np.interp(t, vel[0], vel[1])
        vn = np.interp(t, vel[0], vel[2])

    de = rng.standard_normal(n) * model.sigma_h_m + _gauss_markov(rng, n, dt, model.drift_h_m, model.drift_tau_s)
    dn = rng.standard_normal(n) * model.sigma_h_m + _gauss_markov(rng, n, dt, model.drift_h_m, model.drift_tau_s)
    dh = rng.standard_normal(n) * model.sigma_v_m + _gauss_markov(rng, n, dt, model.drift_v_m, model.drift_tau_s)

    speed = np.hypot(ve, vn)
    speed_obs = np.maximum(0.0, speed + rng.standard_normal(n) * model.sigma_speed_mps)
    course_sigma_deg = np.degrees(model.sigma_speed_mps / np.maximum(speed, 1e-6))
    course = np.degrees(np.arctan2(ve, vn)) + rng.standard_normal(n) * np.minimum(course_sigma_deg, 5.0)
    course = np.mod(course, 360.0)
    course[speed < min_course_speed_mps] = np.nan

    # HDOP wanders slowly (satellite geometry changes over minutes), nsat steps with it.
    hdop = model.hdop_mean * np.exp(_gauss_markov(rng, n, dt, 0.15, 300.0))
    lo, hi = model.nsat_range
    frac = np.clip((model.hdop_mean * 1.3 - hdop) / (model.hdop_mean * 0.6) + 0.5, 0.0, 1.0)
    nsat = np.round(lo + frac * (hi - lo)).astype(np.int16)

    tr = wgs84_transformer(crs)
    lon, lat, hh = tr.transform(e + de, nn + dn, h + dh)
    lat = np.asarray(lat, float)
    lon = np.asarray(lon, float)
    if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
        raise ParameterError(f"GNSS truth does not convert from {crs} to latitude/longitude", "check the CRS")
    return GnssFixes(
        utc=t,
        lat=lat,
        lon=lon,
        h=np.asarray(hh, float),
        quality=np.full(n, model.quality, dtype=np.int16),
        hdop=np.round(hdop, 2),
        nsat=nsat,
        speed_mps=speed_obs,
        course_deg=course,
    )
