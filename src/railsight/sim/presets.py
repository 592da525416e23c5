"""Named scenarios for ``railsight simulate`` and the checks on their parameters.

A :class:`CampaignSpec` is everything that decides a simulated campaign; the
same spec (seed included) gives the same campaign, byte for byte in its
tables and frame for frame in its video.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Literal, TypeVar

from railsight.errors import ParameterError
from railsight.sim.world import GeometryFault, TrackShift

GnssNoise = Literal["rtk", "float", "standalone"]
SpeedProfile = Literal["cruise", "accelerate", "stop"]
CreationTime = Literal["off", "present", "absent"]
_T = TypeVar("_T")  # an option drawn by a preset
#: ArUco dictionaries a drawn campaign picks its targets from.
TARGET_DICTIONARIES = ("DICT_4X4_50", "DICT_5X5_50", "DICT_6X6_50", "DICT_4X4_100", "DICT_APRILTAG_36h11")


@dataclass(frozen=True)
class CampaignSpec:
    """The parameters of a simulated campaign.

    Attributes
    ----------
    preset
        Name of the preset this spec came from.
    length_m
        Corridor length the train runs, metres.
    speed_kph
        Constant train speed, km/h.
    seed
        Random seed for every noise source.
    radius_m
        Radius of the circular curve; 0 for a straight corridor.
    crs
        Projected CRS (``EPSG:XXXX``) of the world, the survey and the outputs.
    gnss_noise
        ``rtk`` (≈ 2 cm) or ``standalone`` (≈ 2 m with slow drift).
    gnss_rate_hz
        GNSS fix rate, 1–10 Hz.
    second_track
        Add a second track at 4.5 m spacing (to the left).
    gauge_defect
        Add a local gauge widening of ``gauge_defect_mm`` over ``gauge_defect_length_m``.
    gcp_spacing_m
        Distance between ground-control targets (alternately left and right).
    check_every
        Every n-th target is a check point (held out of georeferencing).
    image_scale
        Scale of the 1920×1080 frame (tests use 0.5 to stay fast).
    calibration_views
        Number of chessboard photos.
    camera_height_m, camera_pitch_deg
        Camera above rail top, and its downward pitch.
    exposure_s
        Exposure time, for motion blur.
    fps
        Video frame rate.
    speed_variation
        Relative amplitude of the driver's speed keeping (see
        :class:`railsight.sim.motion.MotionSpec`); 0 is a constant speed.
    speed_profile
        ``cruise`` (``speed_kph`` with ``speed_variation``), ``accelerate``
        (from standstill at ``accel_mps2``) or ``stop`` (brake at
        ``accel_mps2`` to a halt in mid-corridor, stand ``stop_s``, pull away).
    accel_mps2, stop_s
        Acceleration / braking rate and dwell of ``accelerate`` and ``stop``.
    focal_scale, distortion_scale
        The lens: the paper's HERO5 focal lengths times ``focal_scale`` (a
        narrower field of view above 1) and its radial distortion ``k1..k3``
        times ``distortion_scale``.
    lever_arm_m
        Camera relative to the GNSS antenna (forward, right, up, metres, body axes).
    lever_arm_measured
        Whether the field team measured the lever arm (then ``campaign.json``
        carries it; otherwise it is only in ``truth/``).
    creation_time
        The MP4's creation time: ``off`` (the camera clock seconds off,
        ±3 s), ``present`` (within ±0.2 s, then floored to the second as MP4
        stores it) or ``absent``.
    target_dictionary, target_size_m
        ArUco dictionary (OpenCV name) and printed side of the GCP targets.
    cant_mm
        Design cant on the curve (outer rail high), ramped along the
        transitions (:class:`railsight.sim.world.WorldSpec`).
    geometry_faults
        Twist / alignment / level faults, at absolute chainages of the world
        (the run starts at ``START_CHAINAGE_M`` = 10 m).
    track_shifts
        Shifts of the track over stretches (absolute chainages), for a second
        campaign of the same corridor with a known change.
    """

    preset: str = "demo"
    length_m: float = 120.0
    speed_kph: float = 20.0
    seed: int = 1
    radius_m: float = 400.0
    crs: str = "EPSG:32636"
    gnss_noise: GnssNoise = "rtk"
    gnss_rate_hz: float = 10.0
    second_track: bool = False
    gauge_defect: bool = True
    gauge_defect_mm: float = 20.0
    gauge_defect_length_m: float = 8.0
    gcp_spacing_m: float = 25.0
    check_every: int = 3
    image_scale: float = 1.0
    calibration_views: int = 20
    camera_height_m: float = 2.5
    camera_pitch_deg: float = 12.0
    exposure_s: float = 1.0 / 500.0
    fps: float = 30.0
    speed_variation: float = 0.08
    speed_profile: SpeedProfile = "cruise"
    accel_mps2: float = 0.8
    stop_s: float = 3.0
    focal_scale: float = 1.0
    distortion_scale: float = 1.0
    lever_arm_m: tuple[float, float, float] = (8.0, 0.0, -1.5)
    lever_arm_measured: bool = True
    creation_time: CreationTime = "off"
    target_dictionary: str = "DICT_4X4_50"
    target_size_m: float = 0.6
    cant_mm: float = 0.0
    geometry_faults: tuple[GeometryFault, ...] = ()
    track_shifts: tuple[TrackShift, ...] = ()

    @property
    def speed_mps(self) -> float:
        """Train speed in m/s."""
        return self.speed_kph / 3.6

    @property
    def duration_s(self) -> float:
        """Length of the video in seconds (the run covers ``length_m`` whatever the profile)."""
        cruise = self.length_m / self.speed_mps
        if self.speed_profile == "accelerate":
            return cruise + 0.5 * self.speed_mps / self.accel_mps2
        if self.speed_profile == "stop":
            return cruise + self.speed_mps / self.accel_mps2 + self.stop_s
        return cruise

    @property
    def braking_m(self) -> float:
        """Distance to reach ``speed_kph`` from standstill (or to stop from it) at ``accel_mps2``."""
        return 0.5 * self.speed_mps**2 / self.accel_mps2


PRESETS: dict[str, CampaignSpec] = {
    # Short corridor with a curve, so that `make demo` stays quick.
    "demo": CampaignSpec(preset="demo", length_m=70.0, speed_kph=25.0),
    # The paper's study speeds on a longer corridor (benchmarks).
    "paper-10kph": CampaignSpec(preset="paper-10kph", length_m=400.0, speed_kph=10.0, radius_m=600.0),
    "paper-30kph": CampaignSpec(preset="paper-30kph", length_m=400.0, speed_kph=30.0, radius_m=600.0),
    # Small campaigns for the test suite.
    "test-small": CampaignSpec(
        preset="test-small", length_m=40.0, speed_kph=20.0, radius_m=0.0, image_scale=0.5, calibration_views=20
    ),
    # Reconstruction in CI time: 36 m at 10 km/h with a target every 6 m, so
    # that the check point at 27 m has two control points on either side.
    "test-recon": CampaignSpec(
        preset="test-recon", length_m=36.0, speed_kph=10.0, radius_m=0.0, image_scale=0.5, gcp_spacing_m=6.0
    ),
    "test-curve": CampaignSpec(preset="test-curve", length_m=60.0, speed_kph=30.0, radius_m=300.0, image_scale=0.5),
    "two-track": CampaignSpec(preset="two-track", length_m=120.0, second_track=True),
    # Track geometry through the chain (issue 18), kept small: 150 m at 10 km/h, half-size
    # frames at 10 fps.  Straight (10-32.5 m), clothoid (to 60.5 m), R 300 m arc with
    # 100 mm cant (to 113 m), clothoid (to 141 m), straight; a 15 mm dip on the first
    # straight, a 15 mm twist (left rail) on the arc, a 20 mm alignment fault on the last
    # straight; no gauge defect, so lateral_*_mm in geometry.csv is the alignment fault alone.
    "geometry": CampaignSpec(
        preset="geometry", length_m=150.0, speed_kph=10.0, radius_m=300.0, image_scale=0.5, fps=10.0,
        gauge_defect=False, cant_mm=100.0,
        geometry_faults=(
            GeometryFault("level", chainage_m=16.0, length_m=8.0, amplitude_mm=-15.0),
            GeometryFault("twist", chainage_m=84.0, length_m=6.0, amplitude_mm=15.0, rail="left"),
            GeometryFault("alignment", chainage_m=144.0, length_m=10.0, amplitude_mm=20.0),
        ),
    ),
}


def _check(condition: bool, parameter: str, message: str) -> None:
    if not condition:
        raise ParameterError(f"{parameter}: {message}")


def validate_spec(spec: CampaignSpec) -> CampaignSpec:
    """Check a spec's parameters, naming the first impossible one.

    Raises
    ------
    ParameterError
        Exit code 2, message naming the parameter.
    """
    from railsight.config import validate_crs

    finite = all(
        math.isfinite(getattr(spec, f.name)) for f in fields(spec) if isinstance(getattr(spec, f.name), float)
    )
    _check(finite, "parameters", "must be finite numbers")
    _check(spec.speed_kph > 0, "--speed-kph", f"must be > 0 (got {spec.speed_kph:g})")
    _check(spec.speed_kph <= 160, "--speed-kph", f"must be <= 160 (got {spec.speed_kph:g})")
    _check(spec.length_m > 0, "--length-m", f"must be > 0 (got {spec.length_m:g})")
    _check(spec.length_m <= 20_000, "--length-m", f"must be <= 20000 (got {spec.length_m:g})")
    _check(
        spec.radius_m == 0 or spec.radius_m >= 100,
        "--radius-m",
        f"must be >= 100 m, or 0 for a straight line (got {spec.radius_m:g})",
    )
    _check(
        spec.gnss_noise in ("rtk", "float", "standalone"),
        "--gnss-noise",
        f"must be rtk, float or standalone (got {spec.gnss_noise!r})",
    )
    _check(1 <= spec.gnss_rate_hz <= 10, "--gnss-rate-hz", f"must be between 1 and 10 (got {spec.gnss_rate_hz:g})")
    _check(spec.gcp_spacing_m >= 5, "--gcp-spacing-m", f"must be >= 5 m (got {spec.gcp_spacing_m:g})")
    _check(spec.check_every >= 2, "check_every", "must be >= 2 (some targets must be control points)")
    _check(0.1 <= spec.image_scale <= 1.0, "image_scale", f"must be in [0.1, 1] (got {spec.image_scale:g})")
    _check(spec.calibration_views >= 6, "calibration_views", "must be >= 6")
    _check(0.5 <= spec.camera_height_m <= 6, "camera_height_m", "must be between 0.5 and 6 m")
    _check(0 <= spec.camera_pitch_deg <= 45, "camera_pitch_deg", "must be between 0 and 45 degrees")
    _check(0 < spec.exposure_s <= 1.0 / spec.fps, "exposure_s", "must be > 0 and at most one frame period")
    _check(0 <= spec.speed_variation < 0.5, "speed_variation", "must be in [0, 0.5)")
    _check(1 <= spec.fps <= 240, "fps", "must be between 1 and 240")
    _check(
        spec.speed_profile in ("cruise", "accelerate", "stop"),
        "speed_profile",
        f"must be cruise, accelerate or stop (got {spec.speed_profile!r})",
    )
    _check(0.1 <= spec.accel_mps2 <= 3.0, "accel_mps2", f"must be between 0.1 and 3 m/s² (got {spec.accel_mps2:g})")
    _check(0 <= spec.stop_s <= 600, "stop_s", f"must be between 0 and 600 s (got {spec.stop_s:g})")
    if spec.speed_profile != "cruise":
        # Braking (or pulling away) must fit in the part of the corridor it is given.
        room = 0.5 * spec.length_m if spec.speed_profile == "stop" else spec.length_m
        _check(
            spec.braking_m < 0.8 * room,
            "accel_mps2",
            f"{spec.speed_profile}: {spec.braking_m:.1f} m to reach {spec.speed_kph:g} km/h does not fit "
            f"a {spec.length_m:g} m corridor (raise accel_mps2 or lower --speed-kph)",
        )
    _check(0.5 <= spec.focal_scale <= 2.0, "focal_scale", f"must be between 0.5 and 2 (got {spec.focal_scale:g})")
    _check(0 <= spec.distortion_scale <= 1.5, "distortion_scale", f"must be between 0 and 1.5 (got {spec.distortion_scale:g})")
    _check(
        len(spec.lever_arm_m) == 3 and all(math.isfinite(v) and abs(v) <= 30 for v in spec.lever_arm_m),
        "lever_arm_m",
        "must be three finite numbers (forward, right, up), each within ±30 m",
    )
    _check(
        spec.creation_time in ("off", "present", "absent"),
        "creation_time",
        f"must be off, present or absent (got {spec.creation_time!r})",
    )
    import cv2

    _check(
        spec.target_dictionary.startswith("DICT_") and hasattr(cv2.aruco, spec.target_dictionary),
        "target_dictionary",
        f"{spec.target_dictionary!r} is not an OpenCV ArUco dictionary (e.g. DICT_4X4_50)",
    )
    _check(0 <= spec.cant_mm <= 200, "--cant-mm", f"must be between 0 and 200 mm (got {spec.cant_mm:g})")
    for sh in spec.track_shifts:
        sh = sh if isinstance(sh, TrackShift) else TrackShift(**sh)
        where = f"{sh.from_m:g}:{sh.to_m:g}:{sh.lateral_mm:g}:{sh.vertical_mm:g}"
        _check(
            sh.to_m - sh.from_m >= max(2 * sh.ramp_m, 1e-6),
            "--track-shift",
            f"{where}: TO_M must lie at least {2 * sh.ramp_m:g} m (its two {sh.ramp_m:g} m ramps) beyond FROM_M",
        )
        _check(abs(sh.lateral_mm) <= 200, "--track-shift", f"{where}: |LATERAL_MM| must be <= 200")
        _check(abs(sh.vertical_mm) <= 100, "--track-shift", f"{where}: |VERTICAL_MM| must be <= 100")
    _check(0.1 <= spec.target_size_m <= 2.0, "target_size_m", f"must be between 0.1 and 2 m (got {spec.target_size_m:g})")
    try:
        crs = validate_crs(spec.crs)
    except ParameterError as exc:
        raise ParameterError(f"--crs: {exc.message}", hint=exc.hint) from None
    if crs == "auto":
        raise ParameterError("--crs: the simulator needs an explicit projected CRS, e.g. EPSG:32636")
    from pyproj import CRS

    _check(CRS.from_user_input(crs).is_projected, "--crs", f"{crs} is not a projected CRS (metres)")
    return replace(spec, crs=crs)


def parse_track_shift(text: str) -> TrackShift:
    """A :class:`TrackShift` from ``--track-shift`` text ``FROM_M:TO_M:LATERAL_MM[:VERTICAL_MM]``.

    Raises
    ------
    ParameterError
        Naming ``--track-shift`` and the expected form.
    """
    parts = text.strip().split(":")
    form = "FROM_M:TO_M:LATERAL_MM[:VERTICAL_MM], e.g. 40:50:15 or 40:50:15:-5"
    if len(parts) not in (3, 4):
        raise ParameterError(f"--track-shift {text!r}: expected {form}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ParameterError(f"--track-shift {text!r}: every field must be a number ({form})") from None
    if not all(math.isfinite(v) for v in values):
        raise ParameterError(f"--track-shift {text!r}: every field must be a finite number ({form})")
    return TrackShift(values[0], values[1], values[2], values[3] if len(values) == 4 else 0.0)


def campaign_spec(preset: str = "demo", **overrides: object) -> CampaignSpec:
    """The spec of a preset with the non-None overrides applied, validated.

    Raises
    ------
    ParameterError
        For an unknown preset or an impossible parameter.
    """
    if preset not in PRESETS:
        raise ParameterError(f"--preset: unknown preset {preset!r}", hint=f"presets: {', '.join(PRESETS)}")
    # Values of mixed types, one per CampaignSpec field; validate_spec checks them.
    given: dict[str, Any] = {k: v for k, v in overrides.items() if v is not None}
    unknown = sorted(set(given) - {f.name for f in fields(CampaignSpec)})
    if unknown:
        raise ParameterError(f"unknown simulation parameter(s): {', '.join(unknown)}")
    return validate_spec(replace(PRESETS[preset], **given))


def draw_campaign(seed: int, base: CampaignSpec | str = "test-recon") -> CampaignSpec:
    """A campaign whose set-up is drawn at random: not one campaign's look.

    Everything a field campaign could differ in is drawn from ``seed``: the
    lens (field of view, distortion strength), the camera's mounting height
    and pitch, the lever arm and whether it was measured, straight or curved
    (radius 200–800 m), the speed profile
    (constant, varying, accelerating, stopping) and speed, the GNSS rate and
    quality, whether the video carries a creation time (and how far off it
    is), and the targets' dictionary, size and spacing.  The corridor's length,
    curve, resolution and other parameters come from ``base``.

    Parameters
    ----------
    seed
        The draw; the same seed and base give the same spec.
    base
        A preset name or a spec to take the rest from.

    Returns
    -------
    CampaignSpec
        Validated; ``preset`` reads ``random-<seed>``.
    """
    import numpy as np

    spec = PRESETS[base] if isinstance(base, str) and base in PRESETS else base
    if not isinstance(spec, CampaignSpec):
        raise ParameterError(f"--preset: unknown preset {base!r}", hint=f"presets: {', '.join(PRESETS)}")
    rng = np.random.default_rng([int(seed), 1515])

    def pick(options: tuple[_T, ...], p: tuple[float, ...]) -> _T:
        return options[int(rng.choice(len(options), p=np.asarray(p) / sum(p)))]

    profile: SpeedProfile | Literal["constant"] = pick(("constant", "cruise", "accelerate", "stop"), (0.3, 0.3, 0.2, 0.2))
    speed = float(rng.uniform(8.0, 25.0))
    accel = float(rng.uniform(0.6, 1.2))
    if profile in ("accelerate", "stop"):
        # Keep the braking distance inside a short corridor: v² / 2a <= 25 % of it.
        speed = min(speed, 3.6 * float(np.sqrt(2 * accel * 0.25 * spec.length_m)))
    roof = bool(rng.random() < 0.75)  # an antenna on the roof, else a receiver beside the camera
    lever = (
        (float(rng.uniform(2.0, 10.0)), float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-2.5, -0.8)))
        if roof
        else (float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.2, 0.2)), float(rng.uniform(-0.3, 0.1)))
    )
    rate = float(pick((1.0, 2.0, 5.0, 10.0), (0.15, 0.2, 0.35, 0.3)))
    radius = 0.0 if rng.random() < 0.4 else float(rng.uniform(200.0, 800.0))
    noise: GnssNoise = pick(("rtk", "float"), (0.75, 0.25))
    n_targets_span = spec.length_m / spec.gcp_spacing_m
    spacing = float(spec.length_m / max(3.0, n_targets_span * rng.uniform(0.8, 1.2)))
    drawn = replace(
        spec,
        preset=f"random-{int(seed)}",
        seed=int(seed),
        speed_kph=round(speed, 2),
        radius_m=round(radius, 1),
        speed_profile="cruise" if profile == "constant" else profile,
        speed_variation=float(rng.uniform(0.05, 0.12)) if profile == "cruise" else 0.0,
        accel_mps2=round(accel, 3),
        stop_s=round(float(rng.uniform(1.0, 4.0)), 2),
        focal_scale=round(float(rng.uniform(0.8, 1.3)), 3),
        distortion_scale=round(float(rng.uniform(0.2, 1.1)), 3),
        camera_height_m=round(float(rng.uniform(1.8, 3.5)), 3),
        camera_pitch_deg=round(float(rng.uniform(7.0, 18.0)), 2),
        lever_arm_m=(round(lever[0], 3), round(lever[1], 3), round(lever[2], 3)),
        lever_arm_measured=bool(rng.random() < 0.6),
        gnss_rate_hz=rate,
        gnss_noise=noise,
        creation_time=pick(("off", "present", "absent"), (0.35, 0.3, 0.35)),
        target_dictionary=str(rng.choice(TARGET_DICTIONARIES)),
        target_size_m=round(float(rng.uniform(0.4, 0.8)), 3),
        gcp_spacing_m=round(max(5.0, spacing), 2),
    )
    return validate_spec(drawn)
