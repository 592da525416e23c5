"""The ``ingest`` stage: video + GNSS → per-frame camera positions, clips, and a map of the track.

Reads ``inputs.video`` (PyAV, frame times from presentation timestamps) and
``inputs.gnss`` (NMEA 0183, GPX, CSV, or a GoPro MP4's own GPS5 telemetry,
recognised by content), and writes into ``ingest/``:

``frames.csv``
    One row per decoded frame: ``frame, video_time_s, utc, e, n, h,
    heading_deg, speed_mps, clip, gnss_ok`` (DESIGN.md), then ``stopped``
    and ``video`` (index into ``inputs.video``; frame numbers run on across
    videos, ``video_time_s`` is the time within its own video).  ``utc`` is
    ISO 8601; ``e, n, h`` are the camera centre in the project CRS, empty
    where the frame lies outside the GNSS track.
``trajectory.gpkg``
    Layers ``gnss_fixes`` (every fix, ``kept`` false for rejected
    outliers), ``antenna_track`` (the smoothed antenna line),
    ``camera_positions`` (per frame) and ``clips`` (one line per clip).
``ingest.json``
    CRS (the EPSG code chosen when ``project.crs`` is ``auto``), the clock
    offset of every video with its uncertainty and method, counts of fixes
    read / rejected / bad lines, and the coverage.

Clock synchronisation (``gnss_time = video_time + offset``), per video, from
every source there is (:func:`~railsight.core.timesync.sync_clock`): ``ingest.clock_offset_s`` with its
sigma (used when set, the user's decision; the data then cross-check it), the
camera's own GPS time (GPSU), the MP4 ``creation_time`` (a prior), the image
speed against the GNSS speed, the seen yaw against the GNSS heading rate, and
stops and starts.  The sharpest is taken and checked against the others; a
weak one is a warning, and only no source at all stops the run.
``ingest.json`` lists every candidate (``clock_candidates``).

Lever arm (:func:`lever_arm_for`): zero for the camera's own GPS, else
``inputs.lever_arm_m``; unset, zero is applied and recorded as ``unknown``
when there are >= 3 GCPs for reconstruct to estimate it from, else the stage
stops naming the setting.  It is applied in the body frame, the heading taken
at the body's centre, pitched by the grade
(:func:`~railsight.core.frames.frame_positions`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.config import IngestSettings, Settings
from railsight.core.frames import FramePositions, MotionMeter, frame_positions
from railsight.core.timesync import ClockCandidate, ClockOffset, ClockSync, sync_clock
from railsight.core.trajectory import PendingTrack, Track, TrackCleaning, clean_fixes
from railsight.errors import InputError, ParameterError
from railsight.io.atomic import write_json_atomic
from railsight.io.gnss_input import GnssData, read_gnss, same_file
from railsight.io.gpkg import line_layer, point_layer, write_gpkg
from railsight.io.products.frames import FramesTable, write_frames
from railsight.io.video_reader import (
    FrameScan,
    VideoInfo,
    crop_rows,
    gray_size,
    scan_video,
)
from railsight.pipeline import Progress, Stage, StageResult
from railsight.project import Project

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

__all__ = ["STAGE", "run"]


def motion_sampling(info: VideoInfo, cfg: IngestSettings) -> tuple[int, float, float]:
    """How the image motion of a video is sampled for the speed correlation.

    Returns
    -------
    every
        Measure the pairs of frames ``k, k + 1`` for every ``every``-th ``k``:
        at least ``motion_sample_every``, and sparse enough that about
        ``motion_max_pairs`` pairs cover the whole video.  The correlation
        needs the shape of the speed profile over the video, which a train's
        inertia keeps smooth over seconds; more pairs than that only cost
        decoding time (each pair stays one frame period apart: no aliasing
        on the sleepers, whatever the stride).
    top
        Fraction of the frame height cut off above the ground rows before
        downscaling (a margin of rows is kept for the flow search window).
    ground_fraction
        The ground's fraction of the cut image (for :class:`MotionMeter`).
    """
    every = max(1, int(cfg.motion_sample_every))
    frames = info.frame_count
    if not frames and math.isfinite(info.duration_s) and math.isfinite(info.fps):
        frames = int(round(info.duration_s * info.fps))
    if cfg.motion_max_pairs is not None and frames > 0:
        every = max(every, math.ceil(frames / cfg.motion_max_pairs))
    gf = float(cfg.motion_ground_fraction)
    top = max(0.0, 1.0 - gf - 0.06)
    _, gh = gray_size(info.width, info.height, cfg.motion_width)
    _, out_row = crop_rows(info.height, gh, top)
    ground_rows = gh - int(round(gh * (1.0 - gf)))
    return every, top, min(1.0, ground_rows / (gh - out_row))


# ----------------------------------------------------------------------------- outputs


def _iso(utc: FloatArray) -> list[str]:
    out = []
    for u in utc:
        if not math.isfinite(u):
            out.append("")
            continue
        stamp = datetime.fromtimestamp(round(float(u), 6), UTC)
        out.append(stamp.strftime("%Y-%m-%dT%H:%M:%S.%fZ"))
    return out




@dataclass
class _VideoResult:
    path: Path
    scan: FrameScan
    clock: ClockOffset  # absolute: gnss POSIX time = video time + offset_s
    pos: FramePositions
    first_frame: int
    candidates: list[ClockCandidate] = field(default_factory=list)


def _frames_table(results: list[_VideoResult]) -> FramesTable:
    """frames.csv's columns: every video's frames in order, numbered globally."""
    def cat(values: list[NDArray[Any]], dtype: type) -> NDArray[Any]:
        return np.concatenate(values).astype(dtype) if values else np.zeros(0, dtype)

    return FramesTable(
        frame=cat([r.first_frame + np.arange(r.scan.times_s.size) for r in results], np.int64),
        video_time_s=cat([r.scan.times_s for r in results], np.float64),
        utc=cat([r.scan.times_s + r.clock.offset_s for r in results], np.float64),
        e=cat([r.pos.e for r in results], np.float64),
        n=cat([r.pos.n for r in results], np.float64),
        h=cat([r.pos.h for r in results], np.float64),
        heading_deg=cat([r.pos.heading_deg for r in results], np.float64),
        speed_mps=cat([r.pos.speed_mps for r in results], np.float64),
        clip=cat([r.pos.clip for r in results], np.int64),
        gnss_ok=cat([r.pos.gnss_ok for r in results], np.bool_),
        stopped=cat([r.pos.stopped for r in results], np.bool_),
        video=cat([np.full(r.scan.times_s.size, k) for k, r in enumerate(results)], np.int64),
    )


def _write_gpkg(path: Path, gnss: GnssData, track: Track, results: list[_VideoResult]) -> None:
    # Fixes in time order after dedupe: map the kept flag back by time.
    kept_t = set(np.round(track.kept_t + track.t_ref, 6).tolist())
    kept = np.array([round(float(u), 6) in kept_t for u in gnss.utc])
    layers = [
        point_layer("gnss_fixes", gnss.e, gnss.n, np.nan_to_num(gnss.h), {
            "utc": np.array(_iso(gnss.utc)),
            "source": np.array([gnss.sources[i].path.name for i in gnss.source]),
            "quality": gnss.quality.astype(np.int64),
            "kept": kept,
        }),
    ]
    ts = np.arange(track.smooth.t0, track.smooth.t1, 0.1)
    if ts.size >= 2:
        ae, an, ah = track.smooth.position(ts)
        layers.append(line_layer("antenna_track", [np.column_stack([ae, an, ah])], {"fixes_kept": [int(track.kept.sum())]}))
    # Per video, the values of its frames with a position.
    hd: list[FloatArray]
    sp: list[FloatArray]
    ce: list[FloatArray]
    cn: list[FloatArray]
    ch: list[FloatArray]
    frames, vt, utc, hd, sp, clip, ok, stop, vid, ce, cn, ch = ([] for _ in range(12))
    clip_lines: list[FloatArray] = []
    clip_attr: dict[str, list[Any]] = {k: [] for k in ("clip", "stopped", "first_frame", "last_frame", "speed_mps", "length_m")}
    for k, r in enumerate(results):
        has = np.isfinite(r.pos.e)
        idx = np.flatnonzero(has)
        frames.append(r.first_frame + idx)
        vt.append(r.scan.times_s[idx])
        utc.extend(_iso(r.scan.times_s[idx] + r.clock.offset_s))
        for dst, src in ((hd, r.pos.heading_deg), (sp, r.pos.speed_mps), (ce, r.pos.e), (cn, r.pos.n), (ch, r.pos.h)):
            dst.append(src[idx])
        clip.append(r.pos.clip[idx])
        ok.append(r.pos.gnss_ok[idx])
        stop.append(r.pos.stopped[idx])
        vid.append(np.full(idx.size, k))
        for c in np.unique(r.pos.clip[idx]):
            sel = idx[r.pos.clip[idx] == c]
            if sel.size < 2:
                continue
            xyz = np.column_stack([r.pos.e[sel], r.pos.n[sel], r.pos.h[sel]])
            clip_lines.append(xyz)
            clip_attr["clip"].append(int(c))
            clip_attr["stopped"].append(bool(np.median(r.pos.stopped[sel]) > 0.5))
            clip_attr["first_frame"].append(int(r.first_frame + sel[0]))
            clip_attr["last_frame"].append(int(r.first_frame + sel[-1]))
            clip_attr["speed_mps"].append(float(np.median(r.pos.speed_mps[sel])))
            clip_attr["length_m"].append(float(np.sum(np.hypot(np.diff(xyz[:, 0]), np.diff(xyz[:, 1])))))
    cat = np.concatenate
    if frames and cat(frames).size:
        layers.append(point_layer("camera_positions", cat(ce), cat(cn), cat(ch), {
            "frame": cat(frames).astype(np.int64), "video_time_s": cat(vt), "utc": np.array(utc),
            "heading_deg": cat(hd), "speed_mps": cat(sp), "clip": cat(clip).astype(np.int64),
            "gnss_ok": cat(ok), "stopped": cat(stop), "video": cat(vid).astype(np.int64),
        }))
    if clip_lines:
        layers.append(line_layer("clips", clip_lines, {k: np.array(v) for k, v in clip_attr.items()}))
    write_gpkg(path, layers, gnss.crs)


# ----------------------------------------------------------------------------- lever arm


@dataclass(frozen=True)
class LeverArmUsed:
    """The lever arm applied to the frames and where it came from.

    Attributes
    ----------
    arm
        Camera relative to the antenna (forward, right, up), body axes, metres.
    source
        ``camera`` (GNSS from the camera's own telemetry: zero), ``settings``
        (``inputs.lever_arm_m``, from railsight.yaml or campaign.json) or
        ``unknown`` (none given for an external receiver: zero applied,
        reconstruct estimates it from the GCPs).
    body_centre_ahead_m
        The body's centre ahead of the antenna along the track, where the
        body heading is taken (0 when ``inputs.camera_ahead_of_body_centre_m``
        is unset: the antenna is taken to sit there).
    heading_chord_m
        The chord of the body heading (``ingest.heading_chord_m``).
    """

    arm: tuple[float, float, float]
    source: str
    body_centre_ahead_m: float = 0.0
    heading_chord_m: float = 12.0


def _count_gcps(project: Project, settings: Settings) -> int:
    if not settings.inputs.gcps:
        return 0
    from railsight.io.survey import read_survey_csv

    points = read_survey_csv(project.resolve(settings.inputs.gcps))
    return int(np.count_nonzero(np.asarray(points.kind) == "gcp"))


def lever_arm_for(
    project: Project, settings: Settings, gnss: GnssData, videos: list[Path], warnings: list[str]
) -> LeverArmUsed:
    """Decide the lever arm: zero for the camera's own GPS, the settings' for an external receiver.

    Raises
    ------
    ParameterError
        An external receiver, no ``inputs.lever_arm_m``, and fewer than 3 GCPs
        to estimate it from.
    """
    given = settings.inputs.lever_arm_m
    chord = float(settings.ingest.heading_chord_m)
    own = bool(gnss.sources) and all(
        s.kind == "gopro" and any(same_file(s.path, v) for v in videos) for s in gnss.sources
    )
    if own:
        if given is not None and any((given.forward, given.right, given.up)):
            # The GPS sits inside the camera: an arm can only be a leftover of another set-up.
            warnings.append(
                f"inputs.lever_arm_m ({given.forward:g}, {given.right:g}, {given.up:g}) ignored: the GNSS is the camera's "
                "own GPS (GoPro telemetry), so the lever arm is zero"
            )
        return LeverArmUsed((0.0, 0.0, 0.0), "camera", 0.0, chord)
    if given is not None:
        ahead = settings.inputs.camera_ahead_of_body_centre_m
        centre = given.forward - ahead if ahead is not None else 0.0
        return LeverArmUsed((given.forward, given.right, given.up), "settings", centre, chord)
    gcps = _count_gcps(project, settings)
    if gcps >= 3:
        warnings.append(
            f"inputs.lever_arm_m not set: no lever arm applied; reconstruct estimates its lateral and vertical parts "
            f"from the {gcps} GCPs (its forward part goes into the clock offset)"
        )
        return LeverArmUsed((0.0, 0.0, 0.0), "unknown", 0.0, chord)
    raise ParameterError(
        f"inputs.lever_arm_m is not set and the project has {gcps} GCPs (kind gcp; 3 are needed to estimate it)",
        hint="set inputs.lever_arm_m {forward, right, up} (camera relative to the GNSS antenna, metres) in railsight.yaml, "
        "or give at least 3 GCPs in inputs.gcps",
    )


# ----------------------------------------------------------------------------- the stage


def _videos(project: Project, settings: Settings) -> list[Path]:
    return [project.resolve(p) for p in settings.inputs.video]


def _gnss_paths(project: Project, settings: Settings) -> list[Path]:
    given = [project.resolve(p) for p in settings.inputs.gnss]
    # No log given: a GoPro records its own GPS; try the videos' telemetry.
    return given or _videos(project, settings)


def _track_cleaning(cfg: IngestSettings) -> TrackCleaning:
    return TrackCleaning(cfg.max_speed_mps, cfg.max_accel_mps2, cfg.gnss_noise_m, cfg.smoothing_s)


def _clock_sync(cfg: IngestSettings) -> ClockSync:
    return ClockSync(
        cfg.clock_offset_s, cfg.clock_offset_sigma_s, cfg.creation_time_sigma_s, cfg.sync_search_s,
        cfg.sync_min_correlation, cfg.stop_speed_mps,
    )


def _gnss_names(gnss: GnssData) -> str:
    return ", ".join(str(s.path) for s in gnss.sources)


def _inputs(project: Project, settings: Settings) -> list[Path]:
    seen: list[Path] = []
    # The GCP count decides whether ingest may go on without a lever arm or without a clock source.
    gcps = [project.resolve(settings.inputs.gcps)] if settings.inputs.gcps else []
    for p in [*_videos(project, settings), *_gnss_paths(project, settings), *gcps]:
        if p not in seen:
            seen.append(p)
    return seen


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Ingest the project's video(s) and GNSS log(s) into ``ingest/``.

    Raises
    ------
    InputError
        Missing/empty/damaged video, GNSS file without a fix, GNSS that does
        not cover any frame, a GoPro file without GPS5.
    ProcessingError
        The clocks cannot be synchronised (set ``ingest.clock_offset_s``).
    """
    cfg = settings.ingest
    videos = _videos(project, settings)
    if not videos:
        raise InputError("no video in the project settings", hint="give --video or --campaign to 'railsight init'")
    if cfg.clock_offset_s is not None and len(videos) > 1:
        raise ParameterError(
            "ingest.clock_offset_s is one offset but the project has several videos",
            hint="leave it null to synchronise each video, or ingest one video per project",
        )
    warnings: list[str] = []
    if not settings.inputs.gnss:
        warnings.append("no GNSS log given; using the GoPro telemetry of the video(s)")
    gnss = read_gnss(
        _gnss_paths(project, settings), settings.project.crs, cfg.min_fix_quality, cfg.nmea_date,
        cfg.gopro_min_fix, cfg.gopro_max_precision,
    )
    warnings.extend(gnss.warnings)
    lever = lever_arm_for(project, settings, gnss, videos, warnings)
    with ThreadPoolExecutor(1, thread_name_prefix="track") as pool:
        pending = clean_fixes(
            gnss.utc, gnss.e, gnss.n, gnss.h, _track_cleaning(cfg), _gnss_names(gnss), pool, follow=lever.source == "camera"
        )
        results = _ingest_videos(
            videos, gnss, pending, cfg, lever, progress, warnings, lambda: _count_gcps(project, settings)
        )
    return _write_outputs(project, gnss, pending.result(), results, lever, warnings)


def _ingest_videos(
    videos: list[Path], gnss: GnssData, pending: PendingTrack, cfg: IngestSettings, lever: LeverArmUsed,
    progress: Progress, warnings: list[str], count_gcps: Callable[[], int] = lambda: 0,
) -> list[_VideoResult]:
    """Decode each video, find its clock offset, and place its frames on the track."""
    from railsight.io.video_reader import FrameSource

    results: list[_VideoResult] = []
    next_frame, next_clip = 0, 0
    for path in videos:
        # One open for the probe and the decoding (each open probes the stream: about a frame's decoding).
        # Times and downscaled motion images only: the deblocking filter is not needed.
        source = FrameSource(path, stream_origin=True, fast_decode=True)
        try:
            info = source.info
            gpsu = gnss.gopro_clock(path)
            # A clock known to a frame (GPSU, a sharp hand-set value) needs no image at all: times only.
            frame_s = 1.0 / info.fps if math.isfinite(info.fps) and info.fps > 0 else 0.0
            sharp_manual = cfg.clock_offset_s is not None and cfg.clock_offset_sigma_s <= frame_s
            need_motion = gpsu is None and not sharp_manual
            progress.start(info.frame_count or None, f"decoding {path.name}")
            every, top, fraction = motion_sampling(info, cfg)
            # Downscaling runs in the meter's worker (gray_lazy), beside the decoder.
            meter = MotionMeter(fraction, pairs_every=every) if need_motion else None
            scan = scan_video(
                path,
                gray_width=cfg.motion_width if need_motion else None,
                gray_pairs_every=every,
                progress=progress.advance,
                on_gray=meter.add if meter is not None else None,
                info=info,
                gray_top=top,
                gray_lazy=meter is not None,
                source=source,
            )
        except BaseException:
            source.close()  # scan_video closes it once it started
            raise
        warnings.extend(scan.warnings)
        track = pending.result()
        motion = meter.result_with_yaw() if meter is not None else None
        clock, candidates = sync_clock(
            path, scan.times_s, scan.info.creation_time, motion, track, gpsu, _clock_sync(cfg), warnings, count_gcps
        )
        pos = frame_positions(
            track.smooth, scan.times_s + (clock.offset_s - track.t_ref), track.kept_t, lever.arm,
            cfg.max_gap_s, cfg.stop_speed_mps, cfg.clip_speed_tolerance, cfg.min_clip_frames, next_clip,
            cfg.heading_chord_m, lever.body_centre_ahead_m,
        )
        results.append(_VideoResult(path, scan, clock, pos, next_frame, candidates))
        next_frame += len(scan)
        if (pos.clip >= 0).any():
            next_clip = int(pos.clip.max()) + 1
        log.info("%s: %d frames, clock offset %.4f ± %.4f s (%s)", path, len(scan), clock.offset_s, clock.sigma_s, clock.method)
    return results


def _write_outputs(
    project: Project, gnss: GnssData, track: Track, results: list[_VideoResult], lever: LeverArmUsed, warnings: list[str]
) -> StageResult:
    """Check the coverage and write ``frames.csv``, ``trajectory.gpkg`` and ``ingest.json``."""
    total, ok = _check_coverage(gnss, results, warnings)
    out_dir = project.stage_dir(STAGE.folder)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames_csv = write_frames(out_dir / "frames.csv", _frames_table(results))
    gpkg = out_dir / "trajectory.gpkg"
    _write_gpkg(gpkg, gnss, track, results)
    report_path = write_json_atomic(out_dir / "ingest.json", _ingest_report(gnss, track, results, lever, total, ok))
    return StageResult(outputs=[frames_csv, gpkg, report_path], warnings=warnings, summary=_summary(gnss, track, results, lever, total, ok))


def _check_coverage(gnss: GnssData, results: list[_VideoResult], warnings: list[str]) -> tuple[int, int]:
    """Frames in all, and frames the GNSS covers.

    Raises
    ------
    InputError
        The GNSS covers no frame.
    """
    total = sum(len(r.scan) for r in results)
    ok = sum(int(r.pos.gnss_ok.sum()) for r in results)
    if ok == 0:
        r = results[0]
        v0 = float(r.scan.times_s[0] + r.clock.offset_s)
        v1 = float(results[-1].scan.times_s[-1] + results[-1].clock.offset_s)
        g0, g1 = float(gnss.utc[0]), float(gnss.utc[-1])
        raise InputError(
            f"the GNSS log(s) {', '.join(str(s.path) for s in gnss.sources)} do not cover the video "
            f"(GNSS {_iso(np.array([g0]))[0]} to {_iso(np.array([g1]))[0]}, video {_iso(np.array([v0]))[0]} "
            f"to {_iso(np.array([v1]))[0]})",
            hint="give the log recorded during this video, or check ingest.clock_offset_s",
        )
    if ok < total:
        warnings.append(f"GNSS covers {ok} of {total} frames; the others are flagged gnss_ok = false")
    return total, ok


def _video_entry(r: _VideoResult) -> dict[str, Any]:
    """One video's entry in ingest.json."""
    return {
        "path": str(r.path),
        "frames": len(r.scan),
        "first_frame": r.first_frame,
        "declared_frames": r.scan.info.frame_count,
        "truncated": r.scan.truncated,
        "duration_s": float(r.scan.times_s[-1] - r.scan.times_s[0]),
        "clock_offset_s": r.clock.offset_s,
        "clock_sigma_s": r.clock.sigma_s,
        "clock_method": r.clock.method,
        "clock_source": r.clock.source,
        "clock_weak": r.clock.weak,
        "clock_correlation": r.clock.correlation if math.isfinite(r.clock.correlation) else None,
        "clock_candidates": [c.as_json() for c in r.candidates],
        "start_utc": _iso(np.array([r.clock.offset_s + r.scan.times_s[0]]))[0],
        "creation_time": _iso(np.array([r.scan.info.creation_time]))[0] if r.scan.info.creation_time else None,
        "frames_gnss_ok": int(r.pos.gnss_ok.sum()),
    }


def _ingest_report(
    gnss: GnssData, track: Track, results: list[_VideoResult], lever: LeverArmUsed, total: int, ok: int
) -> dict[str, Any]:
    """ingest.json."""
    forward, right, up = lever.arm
    return {
        "crs": gnss.crs,
        "crs_auto": gnss.crs_auto,
        "videos": [_video_entry(r) for r in results],
        "gnss": [
            {
                "path": str(s.path), "kind": s.kind, "fixes": s.fixes, "records": s.records,
                "bad_records": s.bad, "dropped_quality": s.dropped_quality,
            }
            for s in gnss.sources
        ],
        "fixes_read": len(gnss),
        "fixes_used": int(track.kept.sum()),
        "fixes_rejected": int((~track.kept).sum()),
        "frames": total,
        "frames_gnss_ok": ok,
        "coverage": ok / total,
        "lever_arm_m": {"forward": forward, "right": right, "up": up},
        "lever_arm_source": lever.source,
        "body_heading": {
            "chord_m": lever.heading_chord_m,
            "centre_ahead_of_antenna_m": lever.body_centre_ahead_m,
        },
    }


def _summary(
    gnss: GnssData, track: Track, results: list[_VideoResult], lever: LeverArmUsed, total: int, ok: int
) -> dict[str, Any]:
    """The stage's summary (the first video's clock)."""
    first = results[0].clock
    return {
        "crs": gnss.crs,
        "frames": total,
        "frames_gnss_ok": ok,
        "coverage": round(ok / total, 4),
        "clock_offset_s": first.offset_s,
        "clock_sigma_s": first.sigma_s,
        "clock_method": first.method,
        "clock_source": first.source,
        "lever_arm_source": lever.source,
        "fixes": len(gnss),
        "fixes_rejected": int((~track.kept).sum()),
    }


def _applies(project: Project, settings: Settings) -> str | None:
    """Ingest needs GNSS: a log, or GoPro telemetry inside the video(s)."""
    if settings.inputs.gnss:
        return None
    from railsight.errors import RailsightError
    from railsight.io.gpmf import find_gpmd_tracks

    for video in settings.inputs.video:
        try:
            if find_gpmd_tracks(project.resolve(video)):
                return None
        except RailsightError:
            return None  # let the run report what is wrong with the file
    return "no GNSS log and no GoPro telemetry in the video: key frames get no positions"


STAGE = Stage(
    name="ingest",
    folder="ingest",
    section="ingest",
    after=(),
    inputs=_inputs,
    run=run,
    applies=_applies,
)
