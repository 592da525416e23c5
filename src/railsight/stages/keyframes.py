"""The ``keyframes`` stage: the fewest frames that still overlap by the target (paper section 2.1).

Reads ``inputs.video``, the lens (``calibration/camera.json`` from the
calibrate stage, else ``inputs.camera``; without one the raw frames are used,
with a warning) and ``ingest/frames.csv`` when ingest ran (positions, and the
speed that predicts the next key frame).  Writes into ``keyframes/``:

``keyframes.csv``
    ``frame, video_time_s, image, e, n, h, overlap, inliers`` (DESIGN.md);
    ``overlap`` is the share of the previous key frame's ground region that
    this one covers (empty for the first key frame and after a gap); ``e, n,
    h`` come from frames.csv (empty without it).
``images/000123.jpg``
    The key frames, undistorted, at full resolution (pixels outside the valid
    field black).
``masks/000123.jpg.png``
    The reconstruction mask of each image (255 = use: inside the picture,
    below the sky line, above the hood), named as COLMAP expects
    (``<image name>.png`` in a mask folder).
``keyframes.json``
    Settings used, the pinhole camera of the undistorted images, counts, the
    stretches without overlap, the frames considered of each video
    (``videos``: ``first_frame``, ``last_frame``, global numbers, and
    whether it was entered by a seek), and timings.

The frames considered are those frames.csv lists: per video, the range from
its first to its last listed frame (numbered in the video by ingest.json's
``first_frame``); a video with no listed frame is not opened.  A normal
project lists every frame; a chunk of a corridor run lists a slice.  A range
that starts inside a video is entered by a seek to the key frame (IDR) before
it, and the frames are identified by their timestamps (constant frame rate)
and checked against frames.csv's ``video_time_s``; when that does not check
out the video is decoded from its start instead, with a warning.  Decoding
from an IDR frame gives the same pixels as decoding from the start, so the
key frame images do not depend on how the range was entered.

How: each range is decoded once, forward (PyAV, FFmpeg threads); only
frames the search asks for are converted (the luma plane, area-downscaled to
``match_width`` by libswscale, then undistorted with maps built once per
video size), features are detected once per frame inside the overlap
region's bounding box and kept for as long as the frame is the key frame,
and only key frames are converted at full size: colour conversion,
undistortion (fixed-point maps) and JPEG coding run in a worker thread.  The search (:mod:`railsight.core.keyframe_selection`)
predicts the next key frame from the speed in frames.csv (same distance as the
last spacing) or the last spacing in frames, brackets and bisects, so a few
overlap measurements (:mod:`railsight.core.overlap`) per key frame suffice.
Decoded frames are held only between the current key frame and the search
front.

The overlap target: ``keyframes.overlap`` in ``railsight.yaml``;
``railsight keyframes PROJECT --overlap 0.85`` overrides it for one run
without editing the file (the manifest records the setting used, so a later
``railsight run`` with the file's value reruns the stage).
"""

from __future__ import annotations

import json
import logging
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import KeyframesSettings, Settings
from railsight.core import overlap as ov
from railsight.core.keyframe_geometry import (
    GeometryParams,
    KeyframeGeometry,
    build_geometry,
    small_size,
)
from railsight.core.keyframe_selection import (
    Gap,
    KeyFrame,
    Measurement,
    predict_step,
    select_keyframes,
)
from railsight.errors import InputError, ParameterError
from railsight.io.atomic import atomic_dir
from railsight.io.camera_json import read_camera_json
from railsight.io.products.frames import read_frames
from railsight.io.products.keyframes import KeyframesTable, write_keyframes
from railsight.io.video_reader import FrameSource, SeekMismatch, small_luma
from railsight.pipeline import Progress, Stage, StageResult
from railsight.project import Project, camera_path

log = logging.getLogger(__name__)

__all__ = ["STAGE", "run"]

MIN_FRAMES = 2
#: Key frames queued for writing at most (each holds a decoded full-size frame).
MAX_PENDING_WRITES = 8


# --------------------------------------------------------------------------- frames.csv


@dataclass
class _FrameTable:
    """What ingest/frames.csv says about the frames, by global frame number."""

    time_s: dict[int, float]
    enh: dict[int, tuple[float, float, float]]
    speed: dict[int, float]
    video: dict[int, int]


def _read_frames_csv(path: Path) -> _FrameTable | None:
    """frames.csv (:func:`railsight.io.products.frames.read_frames`) as look-ups by frame; None without the file."""
    if not path.is_file():
        return None
    frames = read_frames(path)
    numbers = frames.frame.tolist()
    return _FrameTable(
        time_s={f: t for f, t in zip(numbers, frames.video_time_s.tolist(), strict=True) if math.isfinite(t)},
        enh={f: (e, n, h) for f, e, n, h in zip(numbers, frames.e.tolist(), frames.n.tolist(), frames.h.tolist(), strict=True)},
        speed={f: v for f, v in zip(numbers, frames.speed_mps.tolist(), strict=True) if math.isfinite(v)},
        video={f: v for f, v in zip(numbers, frames.video.tolist(), strict=True) if v >= 0},
    )


@dataclass(frozen=True)
class _Range:
    """The frames of one video that keyframes considers."""

    first_frame: int | None  # global number of the video's frame 0; None: on from the previous video's last
    start: int  # first frame of the range, numbered in the video
    stop: int | None  # last frame of the range, in the video; None: to the video's end


def _plan_ranges(ingest_dir: Path, table: _FrameTable | None, n_videos: int) -> tuple[list[_Range | None], list[str]]:
    """Per video, the range of frames that frames.csv lists (None: no frame listed, the video is not opened).

    A chunk's frames.csv lists a slice of the campaign's frames; a normal
    project's lists them all (each range is then the whole video, decoded as
    always).  Without frames.csv, or one without the ``video`` column, every
    video is taken whole.
    """
    whole = [_Range(None, 0, None) for _ in range(n_videos)]
    frames_csv = ingest_dir / "frames.csv"
    if table is None:
        return list(whole), []
    if not table.enh:
        raise InputError(f"{frames_csv}: lists no frames", hint="rerun 'railsight ingest' (or give the chunk a slice with frames)")
    if not table.video:
        return list(whole), []
    bounds: dict[int, tuple[int, int]] = {}
    for f, v in table.video.items():
        lo, hi = bounds.get(v, (f, f))
        bounds[v] = (min(lo, f), max(hi, f))
    outside = sorted(v for v in bounds if not 0 <= v < n_videos)
    if outside:
        raise InputError(
            f"{frames_csv}: lists frames of video {outside[0]} but inputs.video has {n_videos} video(s)",
            hint="rerun 'railsight ingest' after changing inputs.video",
        )
    info_path = ingest_dir / "ingest.json"
    try:
        entries = json.loads(info_path.read_text(encoding="utf-8"))["videos"]
        spans = {v: (int(entries[v]["first_frame"]), int(entries[v]["frames"])) for v in bounds}
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise InputError(
            f"{info_path}: missing, or without the first frame and frame count of every video ({exc.__class__.__name__})",
            hint="rerun 'railsight ingest'; a chunk needs the campaign's ingest.json beside its frames.csv",
        ) from None
    plan: list[_Range | None] = []
    warnings: list[str] = []
    for v in range(n_videos):
        if v not in bounds:
            plan.append(None)
            continue
        first, count = spans[v]
        lo, hi = bounds[v][0] - first, bounds[v][1] - first
        if lo < 0 or hi >= count:
            raise InputError(
                f"{frames_csv}: frames {bounds[v][0]}..{bounds[v][1]} of video {v} lie outside it "
                f"(frames {first}..{first + count - 1} by {info_path.name})",
                hint="frames.csv and ingest.json must come from the same ingest run",
            )
        whole_video = lo == 0 and hi == count - 1
        if not whole_video and hi - lo + 1 < MIN_FRAMES:
            warnings.append(f"video {v}: only {hi - lo + 1} frame(s) listed in frames.csv; not used")
            plan.append(None)
            continue
        plan.append(_Range(first, lo, None if hi == count - 1 else hi))
    if all(r is None for r in plan):
        raise InputError(f"{frames_csv}: lists fewer than {MIN_FRAMES} frames of any video", hint="give the chunk a longer slice")
    return plan, warnings


# --------------------------------------------------------------------------- one video


@dataclass
class _VideoSelection:
    keyframes: list[KeyFrame]
    gaps: list[Gap]
    times: list[float]
    measurements: int
    warnings: list[str]


def _select_in_video(
    source: FrameSource,
    first_frame: int,
    geometry_for: Any,
    cfg: KeyframesSettings,
    table: _FrameTable | None,
    write_key: Any,
    progress: Progress,
) -> _VideoSelection:
    warnings: list[str] = []
    samples = []
    for i in range(cfg.mask_sample_frames):
        fr = source.get(i)
        if fr is None:
            break
        samples.append(small_luma(fr, small_size(source.width, source.height, cfg.match_width)))
    if len(samples) < MIN_FRAMES:
        raise InputError(
            f"{source.path}: too short ({len(samples)} frame{'s' if len(samples) != 1 else ''}); key frames need at least {MIN_FRAMES}",
            hint="give a longer video",
        )
    geo: KeyframeGeometry = geometry_for(source.width, source.height, samples)
    detector = ov.make_detector(cfg.feature, cfg.max_features)
    region = geo.masks.region
    # The same for every frame: computed once.
    region_bounds = ov.mask_bounds(region)
    region_u8 = region.astype(np.uint8) * 255
    feats: dict[int, ov.Features] = {}

    def features(i: int) -> ov.Features | None:
        if i in feats:
            return feats[i]
        fr = source.get(i)
        if fr is None:
            return None
        small = geo.undistort_small(small_luma(fr, geo.small_size))
        f = ov.detect_features(small, region, detector, cfg.feature, bounds=region_bounds, mask_u8=region_u8)
        feats[i] = f
        return f

    def usable(i: int) -> bool | None:
        f = features(i)
        return None if f is None else len(f) >= cfg.min_inliers

    def measure(k: int, c: int) -> Measurement | None:
        fc = features(c)
        if fc is None:
            return None
        fk = features(k)
        assert fk is not None
        if len(fc) < cfg.min_inliers:
            return Measurement(None, 0, usable=False)
        r = ov.overlap(fk, fc, geo.masks, cfg.ratio, cfg.ransac_px, cfg.min_inliers)
        return Measurement(r.overlap, r.inliers)

    fps_guess = (len(samples) - 1) / max(1e-6, source.times[len(samples) - 1] - source.times[0]) if len(samples) > 1 else 30.0
    max_step = max(2, int(round(cfg.max_gap_s * fps_guess)))

    speed = table.speed if table is not None else None

    def predict(key: int, prev: int | None) -> int:
        return predict_step(key, prev, cfg.initial_step, fps_guess, speed, first_frame)

    done = [0]
    current_key = [0]

    def release(f: int) -> None:
        source.release(f)
        for i in [i for i in feats if i < f and i != current_key[0]]:
            del feats[i]
        if f > done[0]:
            progress.advance(f - done[0])
            done[0] = f

    def on_key(kf: KeyFrame) -> None:
        current_key[0] = kf.frame
        fr = source.get(kf.frame)
        assert fr is not None
        write_key(kf.frame, fr, geo)

    sel = select_keyframes(measure, cfg.overlap, predict, usable, first=0, max_step=max_step, release=release, on_key=on_key)
    source.drain()
    if source.error:
        warnings.append(source.error)
    progress.advance(max(0, len(source.times) - done[0]))
    return _VideoSelection(sel.keyframes, sel.gaps, list(source.times), sel.measurements, warnings)


# --------------------------------------------------------------------------- the stage


def _geometry_params(cfg: KeyframesSettings) -> GeometryParams:
    return GeometryParams(cfg.match_width, cfg.black_level, cfg.sky_fraction, cfg.ground_top, cfg.hood_fraction)


def _videos(project: Project, settings: Settings) -> list[Path]:
    return [project.resolve(p) for p in settings.inputs.video]


def _inputs(project: Project, settings: Settings) -> list[Path]:
    # calibration/ and ingest/ are fingerprinted through STAGE.after.
    paths = _videos(project, settings)
    if settings.inputs.camera:
        paths.append(project.resolve(settings.inputs.camera))
    return paths


def _check_overlap(cfg: KeyframesSettings) -> None:
    if not 0.5 < cfg.overlap < 0.99:
        raise ParameterError(f"keyframes.overlap {cfg.overlap} must lie between 0.5 and 0.99")


def _load_camera(project: Project, settings: Settings, warnings: list[str]) -> tuple[Any, Path | None]:
    """The lens to undistort with and its file (None, None: the raw frames, with a warning)."""
    cam_file = camera_path(project, settings)
    if cam_file is None:
        warnings.append("no camera calibration (calibration/camera.json or inputs.camera): key frames are the raw, distorted frames")
        return None, None
    if not cam_file.is_file():
        raise InputError(f"{cam_file}: no such camera.json", hint="check inputs.camera, or run 'railsight calibrate'")
    return read_camera_json(cam_file).camera, cam_file


def _load_frame_table(project: Project, warnings: list[str]) -> _FrameTable | None:
    table = _read_frames_csv(project.stage_dir("ingest") / "frames.csv")
    if table is None:
        warnings.append("no ingest/frames.csv: key frames have no positions, and spacing is predicted from the frames alone")
    return table


class _KeyWriter:
    """Writes the key frames' images and masks in a worker thread (at most ``MAX_PENDING_WRITES`` queued)."""

    def __init__(self, folder: Path, pool: ThreadPoolExecutor, jpeg_quality: int) -> None:
        self.folder, self.pool, self.jpeg_quality = folder, pool, jpeg_quality
        (folder / "images").mkdir()
        (folder / "masks").mkdir()
        self.pending: list[Future[None]] = []
        self.mask_png: dict[int, bytes] = {}
        self.written: list[str] = []  # names written for the current video

    def write(self, name: str, frame: Any, geo: KeyframeGeometry) -> None:
        """Queue key frame ``name`` (a PyAV frame) for undistortion and writing."""
        self.written.append(name)
        key = id(geo)
        if key not in self.mask_png:
            _, buf = cv2.imencode(".png", geo.full_image_mask.astype(np.uint8) * 255)
            self.mask_png[key] = buf.tobytes()
        png = self.mask_png[key]
        folder, quality = self.folder, self.jpeg_quality

        def work() -> None:
            # The colour conversion, undistortion and JPEG coding (the
            # bulk of a key frame's cost; OpenCV and libswscale release
            # the GIL) overlap with decoding and matching.
            img = geo.undistort_full(frame.to_ndarray(format="bgr24"))
            _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
            (folder / "images" / name).write_bytes(buf.tobytes())
            (folder / "masks" / f"{name}.png").write_bytes(png)

        # Bound the backlog: each queued key frame holds a decoded frame.
        while len(self.pending) >= MAX_PENDING_WRITES:
            self.pending.pop(0).result()
        self.pending.append(self.pool.submit(work))

    def wait(self) -> None:
        """Wait for every queued write."""
        for fut in self.pending:
            fut.result()
        self.pending.clear()

    def discard(self) -> None:
        """Wait for the queued writes, then delete what the current video wrote."""
        self.wait()
        for name in self.written:
            (self.folder / "images" / name).unlink(missing_ok=True)
            (self.folder / "masks" / f"{name}.png").unlink(missing_ok=True)
        self.written.clear()


def _select_video(
    path: Path, rng: _Range, base: int, expect: dict[int, float], geometry_for: Any, cfg: KeyframesSettings,
    table: _FrameTable | None, writer: _KeyWriter, progress: Progress, warnings: list[str],
) -> tuple[_VideoSelection, FrameSource]:
    """The key frames of one video's range: entered by a seek, else (identity lost inside it) decoded from its start."""
    writer.written = []

    def write_key(local: int, frame: Any, geo: KeyframeGeometry) -> None:
        writer.write(f"{base + local:06d}.jpg", frame, geo)

    def select(seek: bool) -> tuple[_VideoSelection, FrameSource]:
        source = FrameSource(path, rng.start, rng.stop, expect, seek=seek)
        if source.seek_warning:
            log.warning("%s", source.seek_warning)
            warnings.append(source.seek_warning)
        progress.start(float(max(source.expected_frames, 1)), f"key frames of {path.name}")
        try:
            return _select_in_video(source, base, geometry_for, cfg, table, write_key, progress), source
        finally:
            source.close()

    try:
        res, source = select(seek=True)
    except SeekMismatch as exc:
        # Identity lost inside the range: start this video over from
        # its start, dropping what the attempt wrote.
        writer.discard()
        message = f"{path.name}: {exc} (seeked to frame {rng.start}); decoded from the video's start instead"
        log.warning("%s", message)
        warnings.append(message)
        res, source = select(seek=False)
    writer.wait()
    return res, source


@dataclass
class _Tally:
    """What the videos' selections add up to (keyframes.csv's rows and keyframes.json's figures)."""

    rows: list[tuple[int, float, str, float, float, float, float, int]] = field(default_factory=list)
    gaps: list[dict[str, Any]] = field(default_factory=list)
    videos: list[dict[str, Any]] = field(default_factory=list)
    measurements: int = 0
    frames: int = 0
    matrix: NDArray[np.float64] | None = None
    image_size: tuple[int, int] | None = None


def _add_video(
    tally: _Tally, path: Path, base: int, res: _VideoSelection, source: FrameSource, geo: KeyframeGeometry,
    table: _FrameTable | None, cfg: KeyframesSettings, warnings: list[str],
) -> None:
    """Add one video's key frames, gaps and figures to ``tally``, with their warnings."""
    tally.videos.append({
        "path": str(path), "first_frame": base, "last_frame": base + len(res.times) - 1, "seeked": source.seeked,
    })
    warnings.extend(res.warnings)
    tally.matrix, tally.image_size = geo.matrix, (source.width, source.height)
    tally.measurements += res.measurements
    tally.frames += len(res.times)
    fps = (len(res.times) - 1) / max(1e-9, res.times[-1] - res.times[0]) if len(res.times) > 1 else 30.0
    for kf in res.keyframes:
        g = base + kf.frame
        t = table.time_s.get(g) if table is not None else None
        t = res.times[kf.frame] if t is None else t
        e, n, h = table.enh.get(g, (math.nan,) * 3) if table is not None else (math.nan,) * 3
        overlap = math.nan if kf.overlap is None else float(kf.overlap)
        tally.rows.append((g, float(t), f"images/{g:06d}.jpg", e, n, h, overlap, int(kf.inliers)))
    prev = None
    for kf in res.keyframes:
        if prev is not None and kf.frame - prev >= int(round(cfg.max_gap_s * fps)) - 1 and (kf.overlap or 0) >= cfg.overlap:
            warnings.append(
                f"{path.name}: no image motion from {res.times[prev]:.2f} s to {res.times[kf.frame]:.2f} s "
                "(train standing, or the picture frozen); one key frame per keyframes.max_gap_s"
            )
        prev = kf.frame
    for gap in res.gaps:
        t0, t1 = res.times[min(gap.start, len(res.times) - 1)], res.times[min(gap.end, len(res.times) - 1)]
        tally.gaps.append({"video": str(path), "start_frame": base + gap.start, "end_frame": base + gap.end,
                           "start_s": round(t0, 4), "end_s": round(t1, 4), "reason": gap.reason})
        warnings.append(f"{path.name}: {gap.reason} from {t0:.2f} s to {t1:.2f} s; the selection goes on after it")
    if len(res.keyframes) < 2:
        warnings.append(f"{path.name}: only {len(res.keyframes)} key frame(s)")


def _keyframes_table(rows: list[tuple[int, float, str, float, float, float, float, int]]) -> KeyframesTable:
    cols = list(zip(*rows, strict=True)) if rows else [()] * 8
    return KeyframesTable(
        frame=np.asarray(cols[0], dtype=np.int64), video_time_s=np.asarray(cols[1], dtype=np.float64),
        image=np.asarray(cols[2], dtype=np.str_), e=np.asarray(cols[3], dtype=np.float64), n=np.asarray(cols[4], dtype=np.float64),
        h=np.asarray(cols[5], dtype=np.float64), overlap=np.asarray(cols[6], dtype=np.float64), inliers=np.asarray(cols[7], dtype=np.int64),
    )


def _report(tally: _Tally, cfg: KeyframesSettings, camera: Any, cam_file: Path | None, seconds: float) -> dict[str, Any]:
    """keyframes.json."""
    overlaps = [r[6] for r in tally.rows if math.isfinite(r[6])]
    below = [o for o in overlaps if o < cfg.overlap - 0.10]
    matrix, image_size = tally.matrix, tally.image_size
    assert matrix is not None and image_size is not None
    return {
        "target_overlap": cfg.overlap,
        "settings": cfg.model_dump(mode="json"),
        "undistorted": camera is not None,
        "camera_source": str(cam_file) if cam_file else None,
        "camera": {
            "model": "pinhole" if camera is not None else "raw (distorted)",
            "width": image_size[0], "height": image_size[1],
            "fx": float(matrix[0, 0]), "fy": float(matrix[1, 1]), "cx": float(matrix[0, 2]), "cy": float(matrix[1, 2]),
        },
        "frames": tally.frames,
        "videos": tally.videos,
        "keyframes": len(tally.rows),
        "measurements": tally.measurements,
        "overlap_min": min(overlaps) if overlaps else None,
        "overlap_median": float(np.median(overlaps)) if overlaps else None,
        "pairs_below_target_minus_10pct": len(below),
        "gaps": tally.gaps,
        "seconds": round(seconds, 3),
    }


def _summary(report: dict[str, Any]) -> dict[str, Any]:
    return {
        "frames": report["frames"],
        "keyframes": report["keyframes"],
        "target_overlap": report["target_overlap"],
        "overlap_median": report["overlap_median"],
        "measurements": report["measurements"],
        "gaps": len(report["gaps"]),
        "undistorted": report["undistorted"],
    }


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Select the key frames of the project's video(s) and write ``keyframes/``.

    Raises
    ------
    InputError
        No video, a video too short, unreadable, or black from its start.
    ParameterError
        An overlap target outside (0.5, 0.99).
    """
    cfg = settings.keyframes
    _check_overlap(cfg)
    videos = _videos(project, settings)
    if not videos:
        raise InputError("no video in the project settings", hint="give --video or --campaign to 'railsight init'")
    warnings: list[str] = []
    camera, cam_file = _load_camera(project, settings, warnings)
    table = _load_frame_table(project, warnings)
    started = time.time()
    out_dir = project.stage_dir(STAGE.folder)
    tally = _Tally()
    geometries: dict[tuple[int, int], KeyframeGeometry] = {}

    def geometry_for(w: int, h: int, samples: list[NDArray[np.uint8]]) -> KeyframeGeometry:
        geometries[(w, h)] = build_geometry(camera, w, h, _geometry_params(cfg), samples)
        return geometries[(w, h)]

    with atomic_dir(out_dir) as tmp, ThreadPoolExecutor(max_workers=1) as pool:
        writer = _KeyWriter(tmp, pool, cfg.jpeg_quality)
        plan, plan_warnings = _plan_ranges(project.stage_dir("ingest"), table, len(videos))
        warnings.extend(plan_warnings)
        first_frame = 0
        for vi, path in enumerate(videos):
            rng = plan[vi]
            if rng is None:
                continue  # no frame of it listed (another chunk's video): not opened
            video_first = first_frame if rng.first_frame is None else rng.first_frame
            base = video_first + rng.start  # global number of the range's first frame
            expect: dict[int, float] = {}
            if rng.start > 0 and table is not None:
                # frames.csv's times of this video's listed frames, to check the seek by.
                expect = {g - video_first: t for g, t in table.time_s.items() if table.video.get(g) == vi}
            res, source = _select_video(path, rng, base, expect, geometry_for, cfg, table, writer, progress, warnings)
            _add_video(tally, path, base, res, source, geometries[(source.width, source.height)], table, cfg, warnings)
            first_frame = base + len(res.times)
        write_keyframes(tmp / "keyframes.csv", _keyframes_table(tally.rows))
        report = _report(tally, cfg, camera, cam_file, time.time() - started)
        (tmp / "keyframes.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return StageResult(outputs=[out_dir], warnings=warnings, summary=_summary(report))


STAGE = Stage(
    name="keyframes",
    folder="keyframes",
    section="keyframes",
    # Both may not apply (a plain video has no chessboards and no GNSS); the
    # pipeline then lets keyframes run on raw frames without positions.
    after=("calibrate", "ingest"),
    reads=("calibration/camera.json", "ingest/frames.csv", "ingest/ingest.json"),
    inputs=_inputs,
    run=run,
    # No merge hook: in a project mapped in chunks the stage does not apply.
    in_chunks="key frames are chosen per chunk (chunks/)",
)
