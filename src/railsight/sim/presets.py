"""Named scenarios for ``railsight simulate`` and the checks on their parameters.

A :class:`CampaignSpec` is everything that decides a simulated campaign; the
same spec (seed included) gives the same campaign, byte for byte in its
tables and frame for frame in its video.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal

from railsight.errors import ParameterError

GnssNoise = Literal["rtk", "standalone"]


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
        :class:`railsight.sim.motion.MotionSpec`).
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

    @property
    def speed_mps(self) -> float:
        """Train speed in m/s."""
        return self.speed_kph / 3.6

    @property
    def duration_s(self) -> float:
        """Length of the video in seconds."""
        return self.length_m / self.speed_mps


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
    _check(spec.gnss_noise in ("rtk", "standalone"), "--gnss-noise", f"must be rtk or standalone (got {spec.gnss_noise!r})")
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
    try:
        crs = validate_crs(spec.crs)
    except ParameterError as exc:
        raise ParameterError(f"--crs: {exc.message}", hint=exc.hint) from None
    if crs == "auto":
        raise ParameterError("--crs: the simulator needs an explicit projected CRS, e.g. EPSG:32636")
    from pyproj import CRS

    _check(CRS.from_user_input(crs).is_projected, "--crs", f"{crs} is not a projected CRS (metres)")
    return replace(spec, crs=crs)


def campaign_spec(preset: str = "demo", **overrides: object) -> CampaignSpec:
    """The spec of a preset with the non-None overrides applied, validated.

    Raises
    ------
    ParameterError
        For an unknown preset or an impossible parameter.
    """
    if preset not in PRESETS:
        raise ParameterError(f"--preset: unknown preset {preset!r}", hint=f"presets: {', '.join(PRESETS)}")
    given = {k: v for k, v in overrides.items() if v is not None}
    unknown = sorted(set(given) - {f.name for f in fields(CampaignSpec)})
    if unknown:
        raise ParameterError(f"unknown simulation parameter(s): {', '.join(unknown)}")
    return validate_spec(replace(PRESETS[preset], **given))  # type: ignore[arg-type]
