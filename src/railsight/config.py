"""Typed, validated settings of a project (``railsight.yaml``).

Every setting has a default; ``railsight init`` writes them all out with their
descriptions as comments.  An unknown or mistyped key is an error that names
the key and lists the valid ones, so a typo never silently falls back to a
default.  Settings are pydantic models (pydantic already comes with typer) with
``extra="forbid"``; each stage reads only its own section.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from railsight.errors import ConfigError, ParameterError

CONFIG_FILENAME = "railsight.yaml"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def validate_crs(value: str) -> str:
    """Return ``value`` normalised (``EPSG:XXXX`` upper-case, or ``auto``) if pyproj knows it.

    Raises
    ------
    ParameterError
        If the code is not a CRS pyproj knows.
    """
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    text = str(value).strip()
    if text.lower() == "auto":
        return "auto"
    if text.isdigit():
        text = f"EPSG:{text}"
    try:
        CRS.from_user_input(text)
    except CRSError:
        raise ParameterError(f"unknown CRS {value!r}", hint="give an EPSG code such as EPSG:32636, or 'auto'") from None
    return text.upper() if text.lower().startswith("epsg:") else text


class LeverArm(_Section):
    """Camera position relative to the GNSS antenna, in the body frame (metres)."""

    forward: float = Field(0.0, description="camera ahead of the antenna (m)")
    right: float = Field(0.0, description="camera right of the antenna (m)")
    up: float = Field(0.0, description="camera above the antenna (m); negative: below")


class Board(_Section):
    """The calibration chessboard."""

    cols: int = Field(9, ge=2, description="inner corners along a row")
    rows: int = Field(6, ge=2, description="inner corners along a column")
    square_mm: float = Field(30.0, gt=0, description="side of one square (mm)")


class GcpTargets(_Section):
    """How ground control targets look in the images."""

    type: Literal["aruco", "none"] = Field("aruco", description="target kind: aruco markers, or none")
    dictionary: str = Field("DICT_4X4_50", description="OpenCV ArUco dictionary name")
    size_m: float = Field(0.6, gt=0, description="side of the marker's black square (m)")


class ProjectSection(_Section):
    """Where the outputs live in the world, and which line speed applies."""

    crs: str = Field("EPSG:32636", description="EPSG code of survey files and outputs, or 'auto' (UTM zone of the data)")
    line_speed_kph: float = Field(100.0, gt=0, description="line speed; selects the gauge tolerance class")

    @field_validator("crs")
    @classmethod
    def _check_crs(cls, value: str) -> str:
        try:
            return validate_crs(value)
        except ParameterError as exc:
            raise ValueError(exc.message) from None


class Inputs(_Section):
    """The field data; relative paths are relative to the project folder."""

    campaign: str | None = Field(None, description="campaign folder the inputs came from")
    video: list[str] = Field(default_factory=list, description="video files (MP4)")
    gnss: list[str] = Field(default_factory=list, description="GNSS logs: NMEA, GPX, CSV, or a GoPro MP4 with GPS5")
    camera: str | None = Field(None, description="camera.json from an earlier calibration (skips calibrate)")
    calibration_images: list[str] = Field(default_factory=list, description="chessboard photos")
    gcps: str | None = Field(None, description="ground control CSV id,e,n,h,kind")
    gcp_list: str | None = Field(None, description="ODM gcp_list.txt with hand-picked image observations")
    survey: str | None = Field(None, description="total-station survey CSV id,e,n,h,kind")
    board: Board = Field(default_factory=Board)
    gcp_targets: GcpTargets = Field(default_factory=GcpTargets)
    camera_ahead_of_body_centre_m: float | None = Field(
        None,
        description="camera ahead of the middle between the vehicle's bogie pivots (m), where the body heading is taken "
        "on curves; null: the GNSS antenna is taken to sit there",
    )
    lever_arm_m: LeverArm | None = Field(
        None,
        description="camera relative to an external GNSS antenna (body axes, m); null: unknown (ingest applies none and "
        "reconstruct estimates it from >= 3 GCPs); not used for a GoPro's own GPS (zero)",
    )


class CalibrateSettings(_Section):
    """Camera calibration from chessboard photos (Zhang's method)."""

    model: Literal["opencv", "fisheye"] = Field("opencv", description="lens model: opencv (k1 k2 k3 p1 p2) or fisheye")
    min_views: int = Field(6, ge=3, description="fewest usable views to accept a calibration")
    outlier_factor: float = Field(3.0, gt=1, description="drop a view whose RMS exceeds this times the median")


class IngestSettings(_Section):
    """Video decoding, GNSS reading, clock synchronisation and per-frame positions."""

    clock_offset_s: float | None = Field(
        None, description="GNSS time minus video time (s); null: estimate it (GoPro GPS time, creation time, speed, "
        "heading rate, stops)"
    )
    clock_offset_sigma_s: float = Field(
        0.5, gt=0, description="1-sigma of a hand-set clock_offset_s (s); a sync by eye is good to a few tenths"
    )
    creation_time_sigma_s: float = Field(
        2.0, gt=0, description="1-sigma of the camera clock behind the MP4 creation_time (s), as a prior of the sync"
    )
    sync_min_correlation: float = Field(
        0.6, gt=0, lt=1, description="a speed or heading-rate correlation peak below this is weak (warning, wide sigma)"
    )
    min_fix_quality: int = Field(1, ge=0, description="drop GNSS fixes of lower GGA quality (1 any fix, 4 RTK fixed only)")
    gopro_min_fix: int = Field(3, ge=0, le=3, description="GoPro GPS5: drop samples with a lower fix (2 = 2-D, 3 = 3-D)")
    gopro_max_precision: float = Field(500.0, gt=0, description="GoPro GPS5: drop samples with DOP x 100 above this")
    nmea_date: str | None = Field(None, description="UTC date (YYYY-MM-DD) of NMEA logs that have GGA but no RMC/ZDA")
    max_speed_mps: float = Field(70.0, gt=0, description="reject fixes implying a faster train (m/s)")
    max_accel_mps2: float = Field(1.5, gt=0, description="reject fixes needing a larger acceleration (m/s2)")
    gnss_noise_m: float = Field(0.05, gt=0, description="receiver noise floor for the outlier test (m)")
    smoothing_s: float | None = Field(
        None, gt=0, description="bandwidth of the track smoothing (s); null: chosen from the data by (fast) cross-validation"
    )
    max_gap_s: float = Field(2.0, gt=0, description="frames in a GNSS gap longer than this are flagged gnss_ok = false (s)")
    heading_chord_m: float = Field(
        12.0, ge=0, description="body heading = direction of the antenna track's chord this long (about the bogie spacing, m); 0: velocity"
    )
    stop_speed_mps: float = Field(0.5, ge=0, description="below this speed a frame counts as stopped (m/s)")
    clip_speed_tolerance: float = Field(0.15, gt=0, description="a clip ends when the speed leaves +-this fraction of its median")
    min_clip_frames: int = Field(15, ge=1, description="shorter clips are merged into the one before")
    motion_sample_every: int = Field(1, ge=1, le=30, description="measure image motion on the pair of frames k, k+1 for every n-th k at least (speed correlation)")
    motion_max_pairs: int | None = Field(
        900, ge=20, description="measure at most about this many frame pairs per video (spread evenly; a long video needs no more for the sync); null: no limit"
    )
    motion_width: int = Field(320, ge=64, description="width of the gray frames used for image motion (px)")
    motion_ground_fraction: float = Field(
        0.45, gt=0.05, le=1.0, description="lower fraction of the image (the ground) where motion is measured"
    )
    sync_search_s: float = Field(
        120.0, gt=0, description="with a creation_time in the video, search the offset within +-this of it (s)"
    )


class KeyframesSettings(_Section):
    """Key-frame selection by feature-matched homography overlap (paper section 2.1)."""

    overlap: float = Field(
        0.90, description="overlap wanted between consecutive key frames (0.5..0.99; the paper tried 0.85, 0.90, 0.95)"
    )
    feature: Literal["sift", "orb"] = Field("orb", description="feature detector/descriptor: orb (fast) or sift")
    match_width: int = Field(480, ge=160, le=1920, description="width of the downscaled gray frames used for matching (px)")
    max_features: int = Field(500, ge=100, description="most feature points per frame (more: slower matching, hardly more accurate overlap)")
    ratio: float = Field(0.8, gt=0, lt=1, description="Lowe's ratio test for a match")
    ransac_px: float = Field(1.5, gt=0, description="RANSAC inlier threshold of the homography, at match_width (px)")
    min_inliers: int = Field(25, ge=8, description="fewest homography inliers for two frames to count as matched")
    sky_fraction: float = Field(
        0.30, ge=0, lt=1, description="top fraction of the (undistorted) image that is sky: masked for reconstruction"
    )
    ground_top: float = Field(
        0.36, ge=0, lt=1, description="overlap is measured on the ground below this fraction of the height (the plane a homography describes)"
    )
    hood_fraction: float = Field(0.0, ge=0, lt=0.5, description="bottom fraction of the image showing the locomotive hood (masked)")
    black_level: int = Field(12, ge=0, le=128, description="gray level at or below which a pixel in every sample frame is outside the picture")
    mask_sample_frames: int = Field(15, ge=1, description="frames at the start of each video whose brightest pixels define the picture area")
    initial_step: int = Field(3, ge=1, description="first guess of the key-frame spacing (frames) when nothing predicts it")
    max_gap_s: float = Field(10.0, gt=0, description="a key frame at least this often (s), even when the train stands still")
    jpeg_quality: int = Field(95, ge=50, le=100, description="JPEG quality of the written key frames")

    # A validator rather than Field(gt=, lt=) so that railsight.yaml and --overlap share one message that says the range.
    @field_validator("overlap")
    @classmethod
    def _check_overlap(cls, value: float) -> float:
        if not (math.isfinite(value) and 0.5 < value < 0.99):
            raise ValueError("must lie between 0.5 and 0.99 (exclusive); the paper studied 0.85, 0.90 and 0.95")
        return value


class ReconstructSettings(_Section):
    """Structure from motion (pycolmap, CPU), GNSS pose priors and GCP georeferencing."""

    max_image_size: int = Field(1280, ge=320, description="SIFT runs on images downscaled to this longest side (px)")
    max_features: int = Field(2000, ge=200, description="most SIFT features per key frame")
    sift_first_octave: int = Field(
        0, ge=-1, le=1, description="first SIFT octave: -1 doubles the image first (more small features, about 8x slower), 0 starts at full size"
    )
    sequential_overlap: int = Field(4, ge=1, description="match each key frame with this many following ones")
    gnss_pair_radius_m: float = Field(5.0, ge=0, description="also match key frames whose GNSS positions are this close (m); 0: off")
    mapper_pose_priors: bool = Field(
        False, description="give the GNSS positions to COLMAP's mapper as pose priors (else: aligned after mapping by a robust similarity)"
    )
    init_min_baseline_m: float = Field(1.0, gt=0, description="shortest GNSS baseline of the mapper's initial pair (m)")
    init_max_baseline_m: float = Field(6.0, gt=0, description="longest GNSS baseline of the mapper's initial pair (m)")
    init_min_forward: float = Field(
        0.8, ge=0, le=1, description="the initial pair's relative translation must lie this much along the optical axis (|t_z|/|t|)"
    )
    init_pair_trials: int = Field(10, ge=1, description="best-ranked candidate initial pairs tested before COLMAP chooses itself")
    refine_intrinsics: bool = Field(False, description="refine focal length and principal point in bundle adjustment (else held fixed)")
    prior_sigma_m: float = Field(0.05, gt=0, description="standard deviation of a GNSS camera position used as pose prior (m)")
    min_keyframes: int = Field(5, ge=3, description="fewest key frames to attempt a reconstruction")
    gcp_max_distance_m: float = Field(30.0, gt=0, description="GCPs farther than this from the GNSS track are reported and ignored (m)")
    gcp_ransac_m: float = Field(
        0.25, gt=0, description="a GCP is left out only when the other GCPs place it at least this far from its survey (m; leave-one-out)"
    )
    gcp_outlier_factor: float = Field(
        4.0, gt=1, description="... and that far exceeds this many times the scale at which the other GCPs agree with each other"
    )
    gcp_gnss_max_rms_m: float = Field(
        1.0, gt=0, description="GCP-tied cameras farther than this RMS from their GNSS positions, after fitting clock, lever arm and GNSS weight: an error (m)"
    )
    lever_arm_sigma_m: float = Field(5.0, gt=0, description="prior standard deviation of an unknown lever arm's lateral and vertical parts (m)")
    gnss_sigma_min_m: float = Field(0.005, gt=0, description="floor of the GNSS standard deviation fitted to the GCPs (m)")
    gcp_max_reproj_px: float = Field(4.0, gt=0, description="GCP image observations reprojecting worse than this are dropped (px)")
    gcp_bundle_adjustment: bool = Field(
        True, description="bundle-adjust poses and tie points with the GCPs as fixed control and the GNSS centres as priors (SciPy)"
    )
    gnss_shift_min_gcps: int = Field(
        3, ge=0, description="fit the clock offset, an unknown lever arm and the GNSS weight to the GCPs when at least this many lie along the driven track; 0: never"
    )
    gcp_sigma_px: float = Field(0.5, gt=0, description="standard deviation of a GCP target's image position in the adjustment (px)")
    tie_sigma_px: float = Field(1.0, gt=0, description="standard deviation of a tie-point image position in the adjustment (px)")
    adjust_loss_scale: float = Field(2.0, gt=0, description="robust (Huber) loss scale of the GCP adjustment, in standard deviations")
    adjust_max_iterations: int = Field(20, ge=1, description="most solver iterations per pass of the GCP adjustment")
    adjust_max_points: int = Field(
        2000, ge=0, description="tie points in the GCP adjustment (longest tracks first; the rest follow by a points-only BA); 0: all"
    )
    max_gnss_offset_m: float = Field(1000.0, gt=0, description="a survey farther than this from the GNSS track is in the wrong CRS (error, m)")
    num_threads: int = Field(-1, description="CPU threads for pycolmap (-1: all)")
    seed: int = Field(0, description="random seed of RANSAC and the mapper, so runs repeat")
    method: Literal["incremental", "posed"] = Field(
        "incremental",
        description="incremental: SIFT, matching and COLMAP's incremental mapper; posed: KLT tracks between key frames, poses from GNSS, "
        "heading and one estimated camera mounting, triangulated and bundle-adjusted with pose priors (fast)",
    )
    klt_max_image_size: int = Field(960, ge=320, description="posed: KLT runs on key frames downscaled to this longest side (px)")
    klt_max_corners: int = Field(1500, ge=100, description="posed: most live KLT tracks per key frame")
    klt_window_px: int = Field(15, ge=5, le=101, description="posed: side of the KLT search window (px, at the KLT resolution)")
    klt_fb_max_px: float = Field(0.5, gt=0, description="posed: a KLT point whose forward-backward flow disagrees by more than this is cut (px)")
    posed_max_reproj_px: float = Field(2.0, gt=0, description="posed: observations reprojecting worse than this with the known poses are dropped (px)")
    posed_min_angle_deg: float = Field(1.0, gt=0, description="posed: tracks whose rays meet at a smaller angle are not triangulated (degrees)")
    mount_min_baseline_m: float = Field(1.5, gt=0, description="posed: shortest GNSS baseline of the key-frame pairs that estimate the camera mounting (m)")
    mount_max_baseline_m: float = Field(4.0, gt=0, description="posed: longest GNSS baseline of those pairs (m)")
    posed_ba_iterations: int = Field(50, ge=1, description="posed: most iterations of the bundle adjustment with GNSS pose priors")
    posed_min_track_length: int = Field(
        3, ge=2, description="posed: fewest key frames a KLT track must be seen in to become a tie point (shorter ones are many and weak)"
    )
    posed_max_range_m: float = Field(
        40.0, gt=0, description="posed: tracks farther than this from the cameras that see them are not triangulated (m)"
    )
    gcp_max_rmse_m: float = Field(
        0.25, gt=0, description="the final model missing its GCPs (along the driven track) by more than this RMS is an error, not a warning (m)"
    )


class ChunksSettings(_Section):
    """``chunks``: mapping a long corridor in overlapping pieces, each on its own worker."""

    length_m: float = Field(
        200.0, gt=0, description="longest chunk along the line (m); a corridor that fits in one is mapped whole, without chunks"
    )
    overlap_m: float = Field(
        20.0, ge=5.0,
        description="overlap of neighbouring chunks (m); the seam is cut in its middle, where both chunks see the ground well (the camera is blind for a few metres ahead)",
    )
    threads: int = Field(
        1, ge=1, le=64,
        description="CPU threads of one chunk's task (SfM, ortho, detect); results repeat bit for bit only with the same value",
    )
    core_half_width_m: float = Field(
        30.0, gt=0, description="half width across the track of the region each chunk owns in the merge (m); keep it below the sharpest curve radius"
    )


class EvaluateSettings(_Section):
    """Accuracy against the survey and, for a simulated campaign, the exact truth."""

    truth: str | None = Field(
        None, description="truth/ folder of a simulated campaign; null: the campaign's truth/ if it has one"
    )
    rail_line: Literal["head_centre", "running_edge"] = Field(
        "head_centre",
        description="what detect's rails follow: the rail-head centre line, or the running edge (surveyed points lie on running edges)",
    )
    rail_head_width_m: float = Field(0.072, gt=0, description="rail-head width (60E1: 72 mm); running edges lie half of it inside the head centre")
    match_distance_m: float = Field(0.3, gt=0, description="a surveyed rail point farther than this from every detected rail counts as not found (m)")
    buffer_m: float = Field(0.1, gt=0, description="buffer of completeness and false detections: detected and true rails closer than this match (m)")
    corridor_half_width_m: float = Field(10.0, gt=0, description="half width of the driven corridor around the camera path where rails are expected (m)")
    truth_step_m: float = Field(0.25, gt=0, description="spacing of the truth rail points compared with the detected rails (m)")
    nominal_gauge_mm: float = Field(1435.0, gt=0, description="nominal gauge; survey pairs farther than 100 mm from it are not one track's rails (mm)")
    gauge_match_m: float = Field(0.75, gt=0, description="a surveyed gauge is compared with the detected gauge point nearest to it, up to this far (m)")


class ReportSettings(_Section):
    """The HTML report."""

    title: str = Field("railsight report", description="title of the report page")
    image_width_px: int = Field(1400, ge=400, le=4000, description="width of the plots and the ortho overview (px)")
    max_warnings: int = Field(20, ge=1, description="warnings listed per stage at most (the rest are counted)")
    gauge_bands_mm: list[float] | None = Field(
        None,
        description="gauge deviation limits drawn as bands: [intervention low, alert low, alert high, intervention high] (mm); null: where detect's classification changes",
    )

    @field_validator("gauge_bands_mm")
    @classmethod
    def _check_bands(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and (len(value) != 4 or sorted(value) != list(value)):
            raise ValueError("give four increasing numbers: intervention low, alert low, alert high, intervention high")
        return value


class OrthoSettings(_Section):
    """True orthophoto and surface model (DSM) of the corridor, as Cloud Optimized GeoTIFFs."""

    gsd_m: float = Field(0.01, description="ground sampling distance of ortho.tif and dsm.tif (m)")
    half_width_m: float = Field(4.0, gt=0, description="corridor half-width either side of the camera track (m)")
    ahead_m: float = Field(6.0, ge=0, description="the corridor goes on this far beyond the last key frame, which looks ahead (m)")
    max_range_m: float = Field(15.0, gt=0, description="ground farther than this from a key frame is not sampled from it (m)")
    tile_px: int = Field(512, ge=64, le=4096, description="side of a processing tile and of a GeoTIFF block (px, multiple of 16)")
    blend_band: float = Field(
        0.15, ge=0, le=1, description="views whose pixel footprint is within this fraction of the best view's are blended (seams)"
    )
    feather_px: float = Field(12.0, ge=0, description="a view's weight falls to 0 over this distance from its mask edge (image px)")
    ground_cell_m: float = Field(0.25, gt=0, description="cell of the ground surface gridded from the sparse points (m)")
    ground_max_above_m: float = Field(
        0.1, gt=0, description="sparse points more than this above the local ground are not ground (rails, masts; m)"
    )
    rails: bool = Field(True, description="model the rail heads as raised boxes in the surface (else: ground only)")
    gauge_m: float = Field(1.435, gt=0, description="nominal gauge between running edges (m): where to look for the rails")
    rail_head_width_m: float = Field(0.072, gt=0, description="width of a rail head (m; 60E1: 0.072)")
    rail_height_m: float = Field(
        0.18, gt=0, description="rail top above the sleeper-level surface (m; 60E1 on a pad: 0.18), unless the sparse points show it"
    )
    rail_search_m: float = Field(0.15, gt=0, description="search the rails this far either side of their nominal place (m)")
    rail_window_m: float = Field(2.0, gt=0, description="the rails are fitted in pieces of this length along the track (m)")
    max_cached_images: int = Field(24, ge=2, description="decoded key frames held in memory at most (a tile needs about ten)")
    workers: int = Field(0, ge=0, description="threads rendering tiles (0: one per CPU core)")
    quicklook_px: int = Field(1600, ge=100, description="longest side of quicklook.png (px)")
    seam_tolerance_m: float = Field(
        0.05, gt=0, description="chunked runs: neighbouring chunks whose orthos are shifted, or DSMs differ, by more than this at their seam give a warning (m)"
    )

    # A validator rather than Field(gt=0) so that the message names the command-line option too.
    @field_validator("gsd_m")
    @classmethod
    def _check_gsd(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError("the ground sampling distance must be a positive number of metres (e.g. --gsd 0.01)")
        return value


#: Gauge tolerance table, EN 13848-5 style: per line-speed band (up to ``max_speed_kph``),
#: the alert limits and the immediate-action (``intervention``) limits of the
#: gauge deviation from nominal (mm).  The immediate-action limits follow
#: EN 13848-5's isolated-defect table; alert limits are an infrastructure
#: manager's choice (these are typical).
DEFAULT_GAUGE_TOLERANCES: list[list[float]] = [
    [80.0, -7.0, 18.0, -11.0, 35.0],
    [120.0, -5.0, 15.0, -9.0, 35.0],
    [160.0, -4.0, 12.0, -8.0, 35.0],
    [230.0, -3.0, 10.0, -7.0, 28.0],
    [300.0, -3.0, 8.0, -5.0, 28.0],
]


class DetectSettings(_Section):
    """Rails and gauge from the orthophoto: the paper's chain (classify, grey, Canny, dilate, Hough, eq. 7, Hough) and its extensions."""

    method: Literal["railsight", "paper"] = Field(
        "railsight", description="railsight: windows along the track, chained curves, sub-pixel running edges; paper: the plain chain per tile"
    )
    fill_gap_m: float = Field(
        0.12, ge=0, description="no-data gaps narrower than this are filled before detection (the hole a true ortho has beside each rail head; m)"
    )
    training: str | None = Field(
        None, description="training polygons (GeoPackage/GeoJSON) with a 'class' field (track / non-track); null: bootstrap labels from rail pairs at gauge"
    )
    head_polarity: Literal["auto", "bright", "dark"] = Field(
        "auto", description="rail heads brighter (polished) or darker (rusty) than what lies beside them; auto: the bootstrap finds out per ortho"
    )
    classifier: Literal["logistic", "forest"] = Field("logistic", description="scikit-learn pixel classifier: logistic regression (fast) or random forest")
    training_samples: int = Field(40000, ge=1000, description="most labelled pixels used to train the classifier")
    bootstrap_blocks: int = Field(4, ge=1, description="blocks searched for rail pairs to bootstrap training labels (without polygons)")
    track_probability: float = Field(0.5, gt=0, lt=1, description="pixels whose track probability exceeds this are track")
    canny_low: int = Field(20, ge=1, le=254, description="Canny lower hysteresis threshold on the grey image near the track class (stretched 1-99 % to 0..255)")
    canny_high: int = Field(50, ge=2, le=255, description="Canny upper hysteresis threshold on the grey image near the track class (stretched 1-99 % to 0..255)")
    dilate_px: int = Field(3, ge=1, le=15, description="side of the square kernel of the morphological dilation after Canny (px)")
    dilate_iterations: int = Field(1, ge=0, le=5, description="dilation iterations (0: none)")
    chain_gsd_m: float = Field(
        0.02, gt=0, le=0.05, description="railsight method: classification and Hough run on the ortho resampled to this GSD when finer (speed); edges are measured at full resolution"
    )
    window_m: float = Field(4.0, ge=1.0, le=50.0, description="side of the Hough windows along the track (m); the paper method uses whole tiles")
    window_overlap: float = Field(
        0.0, ge=0, lt=0.9, description="overlap of neighbouring Hough windows (fraction); rails are followed across window borders anyway"
    )
    hough_theta_deg: float = Field(0.25, gt=0, le=2, description="angle step of the Hough accumulator (degrees)")
    hough_votes: float = Field(0.3, gt=0, le=1, description="Hough threshold as a fraction of the window side (votes per pixel of length)")
    hough_max_lines: int = Field(60, ge=2, description="most Hough lines examined per window")
    slope_tolerance_deg: float = Field(2.0, gt=0, le=20, description="slope constraint: lines must be within this of the window's dominant track direction (degrees)")
    rail_head_width_m: float = Field(0.072, gt=0.02, lt=0.2, description="rail-head thickness t of eq. 7 (60E1: 72 mm)")
    thickness_tolerance_px: float = Field(1.5, gt=0, le=5, description="eq. 7: edge pixels this close to distance 0 or t from a line count (px)")
    partner_ratio: float = Field(0.4, gt=0, le=1, description="eq. 7: a rail edge needs at least this share of its pixels repeated at distance t")
    min_segment_m: float = Field(0.8, gt=0, description="shortest rail piece kept from a window (m)")
    max_gap_m: float = Field(1.0, gt=0, description="gaps in a rail's support up to this length are bridged (m)")
    subpixel: bool = Field(True, description="locate the rail-head edges to a fraction of a pixel on cross profiles (railsight method)")
    station_step_m: float = Field(0.25, gt=0.01, le=2, description="spacing of the cross profiles along a rail (m)")
    smooth_m: float = Field(1.0, ge=0, le=10, description="running-mean length applied to measured rail edges (m); 0: none")
    extend_m: float = Field(30.0, ge=0, description="follow a rail beyond its last window for up to this far while its head is found (m)")
    min_contrast: float = Field(10.0, ge=0, description="least rail-head contrast on a cross profile (grey levels)")
    link_gap_m: float = Field(2.0, gt=0, description="rail pieces whose ends are this close and aligned are chained (m)")
    seam_tolerance_m: float = Field(
        0.3, gt=0, le=2, description="chunked runs: two chunks' tracks are one when their centre lines meet at the cut this close; rail ends this close are spliced (m)"
    )
    seam_taper_m: float = Field(
        2.0, ge=0, le=20, description="chunked runs: the small step between two chunks' copies of a rail is shared out over this length each side of the cut (m)"
    )
    gauge_mm: float = Field(1435.0, gt=500, lt=2000, description="nominal track gauge (mm)")
    pair_tolerance_mm: float = Field(60.0, gt=0, description="rails are paired into a track when their gauge is within this of nominal (mm)")
    min_track_m: float = Field(2.0, gt=0, description="shortest paired stretch reported as a track (m)")
    gauge_step_m: float = Field(1.0, gt=0, description="gauge reported every this along the centre line (m)")
    tolerances: list[list[float]] = Field(
        default_factory=lambda: [list(r) for r in DEFAULT_GAUGE_TOLERANCES],
        description="gauge tolerance table rows [max_speed_kph, alert_low_mm, alert_high_mm, intervention_low_mm, intervention_high_mm]; the row for project.line_speed_kph applies",
    )
    debug: bool = Field(
        False, description="also write debug.png: classification, grey, Canny, dilation, Hough, eq. 7 and final rails on one window (command line: --debug)"
    )
    block_px: int = Field(4096, ge=256, le=8192, description="the ortho is processed in blocks of this many pixels square (memory)")
    workers: int = Field(0, ge=0, le=64, description="threads working on blocks in parallel (each reads its own blocks); 0: one per CPU core (at most 4); 1: none")
    max_gsd_m: float = Field(0.03, gt=0, description="refuse orthos coarser than this (m/px): a rail head must span 2 px or more")
    reproject_crs: str | None = Field(None, description="read an ortho in a geographic or non-metric CRS reprojected to this projected CRS (EPSG:XXXX); null: refuse it")
    debug_centre: tuple[float, float] | None = Field(
        None, description="debug.png: world x, y (the ortho's CRS) of the centre of its window; null: the middle of the first track found, else of the first rail, else of the ortho's data"
    )

    @field_validator("tolerances")
    @classmethod
    def _check_tolerances(cls, rows: list[list[float]]) -> list[list[float]]:
        if not rows:
            raise ValueError("needs at least one row")
        for row in rows:
            if len(row) != 5 or not (row[3] <= row[1] <= 0 <= row[2] <= row[4]):
                raise ValueError(
                    "each row is [max_speed_kph, alert_low, alert_high, intervention_low, intervention_high] with "
                    "intervention_low <= alert_low <= 0 <= alert_high <= intervention_high"
                )
        return sorted(rows, key=lambda r: r[0])

    @field_validator("reproject_crs")
    @classmethod
    def _check_reproject(cls, value: str | None) -> str | None:
        if value is None:
            return None
        try:
            return validate_crs(value)
        except ParameterError as exc:
            raise ValueError(exc.message) from None


class Settings(_Section):
    """All settings of a project; one section per concern."""

    project: ProjectSection = Field(default_factory=ProjectSection)
    inputs: Inputs = Field(default_factory=Inputs)
    calibrate: CalibrateSettings = Field(default_factory=CalibrateSettings)
    ingest: IngestSettings = Field(default_factory=IngestSettings)
    keyframes: KeyframesSettings = Field(default_factory=KeyframesSettings)
    reconstruct: ReconstructSettings = Field(default_factory=ReconstructSettings)
    ortho: OrthoSettings = Field(default_factory=OrthoSettings)
    detect: DetectSettings = Field(default_factory=DetectSettings)
    chunks: ChunksSettings = Field(default_factory=ChunksSettings)
    evaluate: EvaluateSettings = Field(default_factory=EvaluateSettings)
    report: ReportSettings = Field(default_factory=ReportSettings)

    def section_hash(self, name: str, *more: str) -> str:
        """Hash of what a stage's results depend on: its section(s), ``project`` and ``inputs``.

        ``inputs`` is included because stages read its values (lever arm,
        board, target description), not only the files it names.
        """
        payload = {key: getattr(self, key).model_dump(mode="json") for key in ("project", "inputs", name, *more)}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, overrides: Mapping[str, Any], source: str = "the command line") -> Settings:
        """These settings with some values replaced for one run (``railsight.yaml`` is not touched).

        Parameters
        ----------
        overrides
            Dotted setting names and their new values, e.g.
            ``{"ingest.clock_offset_s": 1.5, "keyframes.overlap": 0.9, "inputs.lever_arm_m.up": -0.5}``.
            A section left null in the file (such as ``inputs.lever_arm_m``) starts from its defaults.
        source
            Where the values came from, named in error messages.

        Returns
        -------
        Settings
            A new, fully validated object; ``self`` is unchanged.

        Raises
        ------
        ParameterError
            Naming the first unknown setting (and the valid keys there) or invalid value, in the
            words a bad ``railsight.yaml`` gets.
        """
        data = self.model_dump()
        for key, value in overrides.items():
            *sections, name = key.split(".")
            node = data
            for depth, part in enumerate(sections):
                child = node.get(part, {})
                if child is None:  # an optional section not set: its defaults, then the override
                    child = node[part] = {}
                if not isinstance(child, dict):
                    where = ".".join(sections[: depth + 1])
                    raise ParameterError(f"{source}: setting '{where}' has no keys", hint=f"'{key}' is not a setting")
                node = node.setdefault(part, child)
            node[name] = value
        try:
            return Settings.model_validate(data)
        except ValidationError as exc:
            message, hint = _describe_error(exc, source)
            raise ParameterError(message, hint=hint) from None


def _format_location(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(part) for part in loc)


def _valid_keys(model: type[BaseModel], loc: tuple[int | str, ...]) -> list[str]:
    current: type[BaseModel] | None = model
    for part in loc[:-1]:
        if current is None or not isinstance(part, str) or part not in current.model_fields:
            return []
        annotation = current.model_fields[part].annotation
        current = annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None
    return sorted(current.model_fields) if current is not None else []


def _describe_error(exc: ValidationError, source: str) -> tuple[str, str | None]:
    """The message and hint of the first error: a settings file and the command line word it alike."""
    err = exc.errors()[0]
    key = _format_location(err["loc"])
    if err["type"] == "extra_forbidden":
        valid = ", ".join(_valid_keys(Settings, err["loc"]))
        return f"{source}: unknown setting '{key}'", f"valid keys here: {valid}"
    return f"{source}: setting '{key}': {err['msg']}", None


def settings_from_mapping(data: dict[str, Any] | None, source: str = CONFIG_FILENAME) -> Settings:
    """Validate a mapping of settings (as read from YAML).

    Raises
    ------
    ConfigError
        Naming the first unknown or invalid key, and what is valid there.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections, found {type(data).__name__}")
    try:
        return Settings.model_validate(data)
    except ValidationError as exc:
        message, hint = _describe_error(exc, source)
        raise ConfigError(message, hint=hint) from None


def load_settings(path: Path) -> Settings:
    """Read and validate ``railsight.yaml``."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no settings file", hint="create the project with 'railsight init'") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where} is not valid YAML", hint="fix the syntax or re-create it with 'railsight init'") from None
    return settings_from_mapping(data, source=str(path))


def settings_to_yaml(settings: Settings) -> str:
    """Render every setting, defaults included, with descriptions as comments."""
    lines = ["# railsight project settings; every key is listed with its value.", ""]

    def emit(model: BaseModel, indent: int) -> None:
        pad = "  " * indent
        for name, field in type(model).model_fields.items():
            value = getattr(model, name)
            if isinstance(value, BaseModel):
                doc = (type(value).__doc__ or "").strip().splitlines()
                if doc:
                    lines.append(f"{pad}# {doc[0]}")
                lines.append(f"{pad}{name}:")
                emit(value, indent + 1)
                if indent == 0:
                    lines.append("")
                continue
            if field.description:
                lines.append(f"{pad}# {field.description}")
            dumped = yaml.safe_dump({name: value}, default_flow_style=True, width=10_000).strip()
            if dumped.startswith("{") and dumped.endswith("}"):
                dumped = dumped[1:-1]
            lines.append(f"{pad}{dumped}")

    emit(settings, 0)
    return "\n".join(lines).rstrip() + "\n"


def settings_for_inputs(
    *,
    campaign: Any = None,
    video: list[Path] | None = None,
    gnss: list[Path] | None = None,
    camera: Path | None = None,
    gcps: Path | None = None,
    survey: Path | None = None,
    crs: str | None = None,
) -> Settings:
    """Settings for a new project: defaults, then the campaign's values, then explicit ones.

    Parameters
    ----------
    campaign
        A :class:`railsight.io.campaign.CampaignFiles` (its ``campaign.json``
        values fill ``project`` and ``inputs``), or None.
    video, gnss, camera, gcps, survey
        Explicit input files; they override the campaign's.
    crs
        ``EPSG:XXXX`` or ``auto``; overrides the campaign's ``crs``.

    Raises
    ------
    ConfigError
        If the campaign's values are invalid (naming the key).
    """
    data: dict[str, Any] = {"project": {}, "inputs": {}}

    def paths(items: list[Path] | None) -> list[str]:
        return [str(Path(p).resolve()) for p in items or []]

    if campaign is not None:
        info = dict(campaign.info)
        if "crs" in info:
            data["project"]["crs"] = str(info["crs"])
        if "line_speed_kph" in info:
            data["project"]["line_speed_kph"] = info["line_speed_kph"]
        inputs = data["inputs"]
        inputs["campaign"] = str(Path(campaign.root).resolve())
        inputs["video"] = paths(campaign.videos)
        inputs["gnss"] = paths(campaign.gnss)
        inputs["calibration_images"] = paths(campaign.calibration_images)
        for key, value in (("gcps", campaign.gcps), ("gcp_list", campaign.gcp_list), ("survey", campaign.survey)):
            if value is not None:
                inputs[key] = str(Path(value).resolve())
        if campaign.board:
            inputs["board"] = {k: campaign.board[k] for k in ("cols", "rows", "square_mm") if k in campaign.board}
        for key in ("lever_arm_m", "camera_ahead_of_body_centre_m", "gcp_targets"):
            if key in info:
                inputs[key] = info[key]
    if video:
        data["inputs"]["video"] = paths(video)
    if gnss:
        data["inputs"]["gnss"] = paths(gnss)
    if camera is not None:
        data["inputs"]["camera"] = str(Path(camera).resolve())
    if gcps is not None:
        data["inputs"]["gcps"] = str(Path(gcps).resolve())
    if survey is not None:
        data["inputs"]["survey"] = str(Path(survey).resolve())
    if crs is not None:
        data["project"]["crs"] = crs
    source = "campaign.json" if campaign is not None else "the command line"
    return settings_from_mapping(data, source=source)
