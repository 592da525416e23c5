"""Write a complete synthetic field campaign, and its exact truth.

The layout is DESIGN.md's campaign folder (``video.mp4``, ``gnss.nmea``,
``gnss.gpx``, ``calibration/``, ``gcps.csv``, ``survey.csv``,
``campaign.json``) plus ``truth/``.  Everything is built in a temporary folder
beside ``out_dir`` and renamed into place at the end, so an interrupted run
leaves nothing that looks like a campaign.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from railsight.core.lens import PAPER_HERO5, CameraModel, valid_field
from railsight.errors import InputError, ParameterError
from railsight.io.atomic import atomic_dir, write_json_atomic, write_text_atomic
from railsight.io.geojson import write_lines_geojson
from railsight.io.gpx import write_gpx
from railsight.io.nmea import write_nmea
from railsight.io.survey import SurveyPoints, write_survey_csv
from railsight.io.table import csv_text
from railsight.io.video import write_video
from railsight.pipeline import NullProgress, Progress
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.chessboard import BoardSpec, render_chessboards
from railsight.sim.gnss import simulate_gnss
from railsight.sim.motion import Motion, MotionSpec
from railsight.sim.presets import CampaignSpec
from railsight.sim.render import RenderSettings, render_sequence
from railsight.sim.survey import simulate_gcp_survey, simulate_rail_survey
from railsight.sim.world import GEOMETRY_COLUMNS, GaugeDefect, World, WorldSpec, as_faults, as_shifts

#: Chainage of the camera when the video starts; the world extends behind it.
START_CHAINAGE_M = 10.0
#: Track beyond the end of the run, so the last frames still see rails ahead.
LOOKAHEAD_M = 120.0
#: GNSS logging starts before and ends after the video, as in the field.
GNSS_MARGIN_S = 5.0
#: Line speed written to campaign.json (selects the gauge tolerance class).
LINE_SPEED_KPH = 100.0


@dataclass(frozen=True)
class CampaignSummary:
    """What :func:`simulate_campaign` wrote."""

    out_dir: Path
    frames: int
    duration_s: float
    gnss_fixes: int
    targets: int
    calibration_views: int
    seconds: float

    def __str__(self) -> str:
        return (
            f"{self.frames} frames ({self.duration_s:.1f} s), {self.gnss_fixes} GNSS fixes, "
            f"{self.targets} targets, {self.calibration_views} chessboard photos in {self.seconds:.0f} s"
        )


def origin_for_crs(crs: str) -> tuple[float, float]:
    """A world origin in ``crs``: near Cairo for UTM 36N, else the centre of the CRS's area of use."""
    from pyproj import CRS, Transformer

    if crs == "EPSG:32636":
        return 330_000.0, 3_330_000.0
    target = CRS.from_user_input(crs)
    area = target.area_of_use
    lon, lat = (31.25, 30.05) if area is None else (0.5 * (area.west + area.east), 0.5 * (area.south + area.north))
    e, n = Transformer.from_crs("EPSG:4326", target, always_xy=True).transform(lon, lat)
    if not (math.isfinite(e) and math.isfinite(n)):
        raise ParameterError(f"--crs: cannot place a world in {crs}")
    return round(float(e), -2), round(float(n), -2)


def world_spec_for(spec: CampaignSpec) -> WorldSpec:
    """The world of a campaign: alignment, track furniture, targets and defects."""
    line_length = START_CHAINAGE_M + spec.length_m + LOOKAHEAD_M
    e0, n0 = origin_for_crs(spec.crs)
    if spec.radius_m > 0:
        transition = min(60.0, 0.1 * line_length)
        alignment = AlignmentSpec(
            length_m=line_length,
            radius_m=spec.radius_m,
            transition_m=transition,
            lead_in_m=START_CHAINAGE_M + 0.15 * spec.length_m,
            curve_length_m=max(0.35 * spec.length_m, 10.0),
            origin=(e0, n0, 20.0),
        )
    else:
        alignment = AlignmentSpec(length_m=line_length, radius_m=None, origin=(e0, n0, 20.0))
    defects: tuple[GaugeDefect, ...] = ()
    if spec.gauge_defect:
        defects = (
            GaugeDefect(
                chainage_m=START_CHAINAGE_M + 0.6 * spec.length_m,
                length_m=spec.gauge_defect_length_m,
                amplitude_mm=spec.gauge_defect_mm,
            ),
        )
    return WorldSpec(
        alignment=alignment,
        second_track="left" if spec.second_track else None,
        gauge_defects=defects,
        target_spacing_m=spec.gcp_spacing_m,
        target_start_m=START_CHAINAGE_M + 8.0,
        target_size_m=spec.target_size_m,
        target_dictionary=spec.target_dictionary,
        seed=spec.seed,
        cant_mm=spec.cant_mm,
        # A spec read back from world.json carries these as dicts.
        geometry_faults=as_faults(spec.geometry_faults),
        track_shifts=as_shifts(spec.track_shifts),
    )


def motion_spec_for(spec: CampaignSpec) -> MotionSpec:
    """The train's run: speed profile, camera mounting and lever arm."""
    profile = spec.speed_profile
    return MotionSpec(
        speed_kph=spec.speed_kph,
        fps=spec.fps,
        duration_s=spec.duration_s,
        start_chainage_m=START_CHAINAGE_M,
        accel_mps2=None if profile == "cruise" else spec.accel_mps2,
        stop_at_m=START_CHAINAGE_M + 0.5 * spec.length_m if profile == "stop" else None,
        stop_s=spec.stop_s if profile == "stop" else 0.0,
        speed_variation=spec.speed_variation if profile == "cruise" else 0.0,
        camera_height_m=spec.camera_height_m,
        pitch_deg=spec.camera_pitch_deg,
        lever_arm=(float(spec.lever_arm_m[0]), float(spec.lever_arm_m[1]), float(spec.lever_arm_m[2])),
        seed=spec.seed,
    )


def campaign_lens(spec: CampaignSpec) -> CameraModel:
    """The campaign's lens at full resolution: the paper's HERO5 with the spec's focal and distortion scales."""
    if spec.focal_scale == 1.0 and spec.distortion_scale == 1.0:
        return PAPER_HERO5
    from dataclasses import replace

    k = spec.distortion_scale
    return replace(
        PAPER_HERO5,
        fx=PAPER_HERO5.fx * spec.focal_scale,
        fy=PAPER_HERO5.fy * spec.focal_scale,
        k1=PAPER_HERO5.k1 * k,
        k2=PAPER_HERO5.k2 * k,
        k3=PAPER_HERO5.k3 * k,
    )


def video_start_utc(spec: CampaignSpec) -> tuple[float, float]:
    """UTC (POSIX s) of video time 0 and the camera clock's error, both seeded.

    The pipeline is not told either: it must find the offset from the data.
    """
    rng = np.random.default_rng([spec.seed, 101])
    day = datetime(2026, 3, 14, 8, 0, 0, tzinfo=UTC).timestamp()
    start = day + float(rng.uniform(0, 3600)) + float(rng.uniform(0, 1))
    camera_clock_error = float(rng.uniform(-3.0, 3.0))
    if spec.creation_time == "present":
        camera_clock_error *= 0.2 / 3.0  # a camera set from GPS time, within ±0.2 s
    return start, camera_clock_error


def _concat_points(parts: list[SurveyPoints]) -> SurveyPoints:
    return SurveyPoints(
        id=np.concatenate([p.id for p in parts]),
        e=np.concatenate([p.e for p in parts]),
        n=np.concatenate([p.n for p in parts]),
        h=np.concatenate([p.h for p in parts]),
        kind=np.concatenate([p.kind for p in parts]),
    )


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ParameterError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise ParameterError(f"{out_dir}: exists and is not empty", hint="use --overwrite to replace it")


def simulate_campaign(
    out_dir: str | Path,
    spec: CampaignSpec,
    progress: Progress | None = None,
    overwrite: bool = False,
) -> CampaignSummary:
    """Simulate a campaign into ``out_dir``.

    Parameters
    ----------
    out_dir
        Folder to create; must be absent or empty unless ``overwrite``.
    spec
        The scenario (see :func:`railsight.sim.presets.campaign_spec`).
    progress
        Progress sink (frames rendered).
    overwrite
        Replace an existing folder.

    Returns
    -------
    CampaignSummary
        Counts and timing.

    Raises
    ------
    ParameterError
        If ``out_dir`` exists (and not ``overwrite``) or a parameter is impossible.
    """
    import time

    started = time.time()
    out_dir = Path(out_dir)
    progress = progress or NullProgress()
    _check_out_dir(out_dir, overwrite)
    world = World(world_spec_for(spec))
    motion = Motion(world.alignment, motion_spec_for(spec))
    trajectory = motion.trajectory()
    lens = campaign_lens(spec)
    camera = lens if spec.image_scale == 1.0 else lens.scaled(spec.image_scale)
    utc0, clock_error = video_start_utc(spec)
    try:
        with atomic_dir(out_dir) as tmp:
            _write_video(tmp, world, motion, trajectory, camera, spec, utc0 + clock_error, progress)
            fixes = _write_gnss(tmp, motion, spec, utc0)
            views = _write_chessboards(tmp, lens, spec, progress)
            targets = _write_survey(tmp, world, spec)
            _write_campaign_json(tmp, world, spec)
            _write_truth(tmp, world, motion, trajectory, camera, spec, utc0, clock_error)
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write the campaign ({exc.strerror})") from None
    return CampaignSummary(
        out_dir, len(trajectory), float(trajectory.time_s[-1]), fixes, targets, views, time.time() - started
    )


def _write_video(
    tmp: Path,
    world: World,
    motion: Motion,
    trajectory: Any,
    camera: CameraModel,
    spec: CampaignSpec,
    camera_clock_utc0: float,
    progress: Progress,
) -> None:
    settings = RenderSettings(exposure_s=spec.exposure_s, seed=spec.seed)
    progress.start(len(trajectory), "rendering video")
    # One rendering process per core pays off once start-up is amortised.
    workers = min(2, os.cpu_count() or 1) if len(trajectory) >= 90 else 1
    rendered = render_sequence(
        world,
        zip(trajectory.center, trajectory.rotation, strict=True),
        camera,
        settings,
        times=trajectory.time_s,
        pose_fn=motion.pose_at,
        workers=workers,
    )

    def frames() -> Any:
        for frame in rendered:
            progress.advance(1)
            yield frame

    created = (
        None if spec.creation_time == "absent" else datetime.fromtimestamp(math.floor(camera_clock_utc0), tz=UTC)
    )
    write_video(tmp / "video.mp4", frames(), fps=spec.fps, creation_time=created)


def _write_gnss(tmp: Path, motion: Motion, spec: CampaignSpec, utc0: float) -> int:
    duration = float(motion.duration_s)

    def antenna(t_utc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = motion.antenna_at(np.clip(np.asarray(t_utc) - utc0, -GNSS_MARGIN_S, duration + GNSS_MARGIN_S))
        return pos[..., 0], pos[..., 1], pos[..., 2]

    fixes = simulate_gnss(
        antenna,
        spec.crs,
        t_start=utc0 - GNSS_MARGIN_S,
        t_end=utc0 + duration + GNSS_MARGIN_S,
        rate_hz=spec.gnss_rate_hz,
        noise=spec.gnss_noise,
        seed=spec.seed,
    )
    write_nmea(tmp / "gnss.nmea", fixes)
    write_gpx(tmp / "gnss.gpx", fixes)
    return len(fixes.utc)


def _write_chessboards(tmp: Path, lens: CameraModel, spec: CampaignSpec, progress: Progress) -> int:
    board = BoardSpec()
    progress.start(spec.calibration_views, "rendering chessboards")
    # Chessboards are photographed at full resolution (through the campaign's lens) even when the video is scaled.
    boards = render_chessboards(lens, n_views=spec.calibration_views, board=board, seed=spec.seed)
    calib = tmp / "calibration"
    calib.mkdir()
    for i, image in enumerate(boards.images):
        ok, data = cv2.imencode(".png", image)
        if not ok:
            raise InputError("cannot encode a chessboard image as PNG")
        (calib / f"board_{i:02d}.png").write_bytes(data.tobytes())
        progress.advance(1)
    write_json_atomic(calib / "board.json", {"cols": board.cols, "rows": board.rows, "square_mm": board.square_m * 1000})
    return len(boards.images)


def _write_survey(tmp: Path, world: World, spec: CampaignSpec) -> int:
    edges = world.running_edges()
    observed, truth = [], []
    tracks = sorted({track for track, _ in edges})
    for track in tracks:
        obs, tru = simulate_rail_survey(
            edges[(track, "left")], edges[(track, "right")], seed=spec.seed + 7 * track, id_prefix=f"T{track}-"
        )
        observed.append(obs)
        truth.append(tru)
    write_survey_csv(tmp / "survey.csv", _concat_points(observed))
    gcp_obs, gcp_truth = simulate_gcp_survey(
        world.target_centers(), ids=world.target_ids(), check_every=spec.check_every, seed=spec.seed
    )
    write_survey_csv(tmp / "gcps.csv", gcp_obs)
    (tmp / "truth").mkdir(exist_ok=True)
    write_survey_csv(tmp / "truth" / "survey.csv", _concat_points(truth))
    write_survey_csv(tmp / "truth" / "gcps.csv", gcp_truth)
    return len(gcp_obs.id)


def _write_campaign_json(tmp: Path, world: World, spec: CampaignSpec) -> None:
    forward, right, up = (float(v) for v in spec.lever_arm_m)
    info: dict[str, Any] = {"crs": spec.crs}
    if spec.lever_arm_measured:
        # A field team writes the lever arm only when it measured one.
        info["lever_arm_m"] = {"forward": forward, "right": right, "up": up}
    ms = motion_spec_for(spec)
    # A vehicle dimension off its drawing: where ingest takes the body heading on curves.
    info["camera_ahead_of_body_centre_m"] = ms.camera_overhang_m + ms.bogie_spacing_m / 2
    info |= {
        "line_speed_kph": LINE_SPEED_KPH,
        "gcp_targets": {
            "type": "aruco",
            "dictionary": world.spec.target_dictionary,
            "size_m": world.spec.target_size_m,
        },
        "notes": f"simulated by railsight (preset {spec.preset}, seed {spec.seed}); truth/ is for evaluation only",
    }
    write_json_atomic(tmp / "campaign.json", info)


def _write_truth(
    tmp: Path,
    world: World,
    motion: Motion,
    trajectory: Any,
    camera: CameraModel,
    spec: CampaignSpec,
    utc0: float,
    clock_error: float,
) -> None:
    truth = tmp / "truth"
    truth.mkdir(exist_ok=True)
    rails = world.rail_lines()
    edges = world.running_edges()
    keys = sorted(rails)
    props = [{"track_id": track, "side": side} for track, side in keys]
    write_lines_geojson(truth / "rails.geojson", [rails[k] for k in keys], props, spec.crs)
    write_lines_geojson(truth / "edges.geojson", [edges[k] for k in keys], props, spec.crs)
    centre = world.centerlines()
    write_lines_geojson(
        truth / "centerlines.geojson", [centre[k] for k in sorted(centre)], [{"track_id": k} for k in sorted(centre)], spec.crs
    )
    gauge_rows: list[list[Any]] = []
    for track in sorted(centre):
        chainage, gauge_mm = world.gauge_profile(track)
        gauge_rows += [[track, f"{c:.3f}", f"{g:.2f}"] for c, g in zip(chainage, gauge_mm, strict=True)]
    write_text_atomic(truth / "gauge.csv", csv_text(["track_id", "chainage_m", "gauge_mm"], gauge_rows))
    write_text_atomic(truth / "geometry.csv", csv_text(list(GEOMETRY_COLUMNS), world.geometry_rows(0.25)))
    pose_rows = []
    for i in range(len(trajectory)):
        c = trajectory.center[i]
        o, p, k = trajectory.opk_deg[i]
        q = trajectory.quaternion[i]
        a = trajectory.antenna[i]
        pose_rows.append(
            [i, f"{trajectory.time_s[i]:.6f}", f"{utc0 + trajectory.time_s[i]:.6f}", f"{c[0]:.4f}", f"{c[1]:.4f}",
             f"{c[2]:.4f}", f"{o:.6f}", f"{p:.6f}", f"{k:.6f}", *(f"{v:.9f}" for v in q), f"{a[0]:.4f}",
             f"{a[1]:.4f}", f"{a[2]:.4f}", f"{trajectory.speed_mps[i]:.4f}", f"{trajectory.chainage_m[i]:.4f}"]
        )
    header = ["frame", "video_time_s", "utc", "e", "n", "h", "omega", "phi", "kappa", "qw", "qx", "qy", "qz",
              "antenna_e", "antenna_n", "antenna_h", "speed_mps", "chainage_m"]
    write_text_atomic(truth / "poses.csv", csv_text(header, pose_rows))
    field = valid_field(camera)
    renderer_settings = RenderSettings(exposure_s=spec.exposure_s, seed=spec.seed)
    cam = camera.to_dict() | {
        "model": "opencv",
        "valid_radius_norm": field.distorted_radius,
        "valid_half_angle_deg": field.half_angle_deg,
        "field_stop_radius_norm": field.distorted_radius * renderer_settings.field_stop_fraction,
        "note": "the lens has a field stop just inside the fold of the distortion polynomial; "
        "pixels beyond it are black, never rendered by extrapolating the model",
    }
    write_json_atomic(truth / "camera.json", cam)
    world_info = {
        "crs": spec.crs,
        "spec": asdict(spec),
        "video_start_utc": utc0,
        "video_start_iso": datetime.fromtimestamp(utc0, tz=UTC).isoformat(),
        "clock_offset_s": utc0,
        "camera_clock_error_s": clock_error,
        "creation_time": spec.creation_time,
        "mp4_creation_time_utc": None if spec.creation_time == "absent" else math.floor(utc0 + clock_error),
        "clock_note": "gnss_time = video_time + clock_offset_s; the MP4 creation_time is "
        "floor(video_start_utc + camera_clock_error_s), or absent",
        "world": _jsonable(asdict(world.spec)),
        # The planted track geometry, also in "world" (the spec): each fault's peak and each shift's stretch.
        "geometry": {
            "cant_mm": world.spec.cant_mm,
            "faults": [asdict(f) | {"peak_chainage_m": f.peak_chainage_m} for f in world.spec.geometry_faults],
            "track_shifts": [asdict(sh) for sh in world.spec.track_shifts],
            "note": "chainages along track 0's alignment; geometry.csv has the values every 0.25 m",
        },
        "motion": _jsonable(asdict(motion.spec)),
        "targets": [
            {"id": int(i), "e": float(c[0]), "n": float(c[1]), "h": float(c[2])}
            for i, c in zip(world.target_ids(), world.target_centers(), strict=True)
        ],
    }
    write_json_atomic(truth / "world.json", world_info)
    # The set-up as it really was, beside what campaign.json tells the pipeline.
    set_up = {
        "clock_offset_s": utc0,
        "creation_time": spec.creation_time,
        "creation_time_error_s": None if spec.creation_time == "absent" else math.floor(utc0 + clock_error) - utc0,
        "lever_arm_m": dict(zip(("forward", "right", "up"), (float(v) for v in spec.lever_arm_m), strict=True)),
        "lever_arm_in_campaign_json": spec.lever_arm_measured,
        "speed_profile": "constant" if spec.speed_profile == "cruise" and spec.speed_variation == 0 else spec.speed_profile,
        "speed_kph": spec.speed_kph,
        "gnss": {"rate_hz": spec.gnss_rate_hz, "noise": spec.gnss_noise},
        "lens": {"focal_scale": spec.focal_scale, "distortion_scale": spec.distortion_scale,
                 "hfov_deg": _hfov_deg(campaign_lens(spec))},
        "mounting": {"height_m": spec.camera_height_m, "pitch_deg": spec.camera_pitch_deg},
        "targets": {"dictionary": spec.target_dictionary, "size_m": spec.target_size_m,
                    "spacing_m": spec.gcp_spacing_m, "count": len(world.target_ids())},
    }
    write_json_atomic(truth / "campaign.json", set_up)


def _hfov_deg(lens: CameraModel) -> float:
    """Horizontal field of view (degrees) inside the valid field of ``lens``."""
    from railsight.core.lens import pixel_rays

    u = np.array([0.0, lens.width - 1.0])
    rays, ok = pixel_rays(u, np.full(2, lens.cy), lens)
    field = valid_field(lens)
    if not ok.all():  # the frame edge lies beyond the fold: the field stop limits the view
        return round(2.0 * field.half_angle_deg, 2)
    ang = np.degrees(np.arctan2(np.abs(rays[:, 0]), rays[:, 2]))
    return round(float(ang.sum()), 2)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
