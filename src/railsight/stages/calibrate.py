"""Stage ``calibrate``: chessboard photos → ``calibration/camera.json``.

Zhang's method through OpenCV with the paper's lens model (k1 k2 k3 p1 p2),
or ``cv2.fisheye`` (k1..k4) with ``model: fisheye``.  Views without the whole
pattern, or whose residual stands out, are dropped by name; the valid
(monotonic) field of the fitted distortion is reported, and the undistorted
preview masks everything outside it.  See :mod:`railsight.core.calibration`
for the algorithms and :mod:`railsight.io.camera_json` for the file.

Used two ways: ``railsight calibrate IMAGES... --pattern 9x6 --square-mm 30 -o
camera.json`` (:func:`calibrate_files`), and as the first pipeline stage on a
project (:data:`STAGE`), reading ``inputs.calibration_images`` and
``inputs.board`` and writing ``calibration/camera.json`` and
``calibration/camera_preview.png``.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import Settings
from railsight.core import calibration as cal
from railsight.errors import InputError, ParameterError, ProcessingError, ProjectError
from railsight.io.atomic import write_bytes_atomic
from railsight.io.camera_json import CameraRecord, write_camera_json
from railsight.pipeline import NullProgress, Progress, Stage, StageResult
from railsight.project import Project

log = logging.getLogger(__name__)

CAMERA_FILENAME = "camera.json"
PREVIEW_FILENAME = "camera_preview.png"


def parse_pattern(text: str) -> tuple[int, int]:
    """Parse ``COLSxROWS`` (inner corners), e.g. ``"9x6"``.

    Raises
    ------
    ParameterError
        If the text is not two whole numbers ≥ 2 separated by ``x``.
    """
    match = re.fullmatch(r"\s*(\d+)\s*[xX×*]\s*(\d+)\s*", text)
    if not match:
        raise ParameterError(f"--pattern {text!r} is not COLSxROWS", hint="give inner corners, e.g. --pattern 9x6")
    cols, rows = int(match.group(1)), int(match.group(2))
    if cols < 2 or rows < 2:
        raise ParameterError(f"--pattern {text}: a chessboard needs at least 2x2 inner corners")
    return cols, rows


@dataclass(frozen=True)
class CalibrateResult:
    """What :func:`calibrate_files` produced.

    Attributes
    ----------
    record
        The content of the written ``camera.json``.
    camera_path
        Where ``camera.json`` was written.
    preview_path
        Where the undistorted preview PNG was written (None if not wanted).
    warnings
        Lines for the user (dropped views, poor coverage).
    """

    record: CameraRecord
    camera_path: Path
    preview_path: Path | None
    warnings: tuple[str, ...] = field(default=())

    def describe(self) -> str:
        """A few lines summarising the calibration for the terminal."""
        rec = self.record
        cam = rec.camera
        lines = [f"camera written to {self.camera_path} (model {rec.model}, {cam.width}x{cam.height})"]
        lines.append(
            f"  fx {cam.fx:.2f} ± {rec.std.get('fx', float('nan')):.2f}  fy {cam.fy:.2f} ± {rec.std.get('fy', float('nan')):.2f}  "
            f"cx {cam.cx:.2f} ± {rec.std.get('cx', float('nan')):.2f}  cy {cam.cy:.2f} ± {rec.std.get('cy', float('nan')):.2f} px"
        )
        dist_keys = ("k1", "k2", "k3", "k4") if rec.model == "fisheye" else ("k1", "k2", "k3", "p1", "p2")
        lines.append("  " + "  ".join(f"{k} {getattr(cam, k):+.5f} ± {rec.std.get(k, float('nan')):.5f}" for k in dist_keys))
        lines.append(f"  RMS {rec.rms_px:.3f} px over {len(rec.views_used)} views")
        worst = sorted(rec.per_view_rms_px.items(), key=lambda kv: -kv[1])[:3]
        lines.append("  worst views: " + ", ".join(f"{name} {rms:.3f} px" for name, rms in worst))
        bounded = rec.valid_radius_norm is not None and math.isfinite(rec.valid_radius_norm)
        if bounded and rec.valid_half_angle_deg is not None and rec.valid_frame_share is not None:
            lines.append(
                f"  distortion monotonic up to {rec.valid_half_angle_deg:.1f}° off axis (normalised radius "
                f"{rec.valid_radius_norm:.3f}); {rec.valid_frame_share:.0%} of the frame is inside, the rest is masked"
            )
        else:
            lines.append("  distortion monotonic over the whole frame")
        for name, reason in rec.views_dropped.items():
            lines.append(f"  dropped {name}: {reason}")
        if self.preview_path is not None:
            lines.append(f"  undistorted preview: {self.preview_path}")
        lines.extend(f"  warning: {w}" for w in self.warnings if not w.startswith("dropped "))
        return "\n".join(lines)


def _view_names(paths: Sequence[Path]) -> list[str]:
    names = [p.name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(p) for p in paths]  # the same file name in two folders: keep them apart


def _read_gray(path: Path) -> NDArray[np.uint8] | None:
    # imdecode from bytes: cv2.imread fails silently on some non-ASCII paths.
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    gray = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    return None if gray is None else np.asarray(gray, dtype=np.uint8)


def _list_names(names: Sequence[str], limit: int = 6) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def calibrate_files(
    image_paths: Sequence[str | os.PathLike[str]],
    cols: int,
    rows: int,
    square_mm: float,
    output_path: str | os.PathLike[str],
    model: str = "opencv",
    min_views: int = 6,
    outlier_factor: float = 3.0,
    preview_path: str | os.PathLike[str] | None | bool = True,
    progress: Progress | None = None,
) -> CalibrateResult:
    """Calibrate a camera from chessboard photos and write ``camera.json``.

    Parameters
    ----------
    image_paths
        Chessboard photos (all the same size).
    cols, rows
        Inner corners along a row and along a column.
    square_mm
        Side of one square in mm (scales the poses, not the intrinsics).
    output_path
        Where to write ``camera.json``.
    model
        ``"opencv"`` (k1 k2 k3 p1 p2) or ``"fisheye"`` (k1..k4).
    min_views
        Fewest usable views to accept a calibration.
    outlier_factor
        A view whose RMS exceeds this times the median (or stands out by the
        MAD rule, see :func:`railsight.core.calibration.outlier_threshold`) is dropped.
    preview_path
        Where to write the undistorted preview of one view: True (default) for
        ``camera_preview.png`` beside ``camera.json``, a path, or None/False for none.
    progress
        Progress sink (one unit per image).

    Returns
    -------
    CalibrateResult

    Raises
    ------
    InputError
        If images are missing, unreadable or of different sizes.
    ProcessingError
        If no image shows the pattern, or fewer than ``min_views`` views remain.
    ParameterError
        If the pattern, square size or model are impossible.
    """
    progress = progress or NullProgress()
    if model not in ("opencv", "fisheye"):
        raise ParameterError(f"unknown lens model {model!r}", hint="use --model opencv or --model fisheye")
    lens: cal.LensModelName = "fisheye" if model == "fisheye" else "opencv"  # the CLI's string, checked above
    if not square_mm > 0:
        raise ParameterError(f"square size {square_mm} mm must be positive")
    cal.board_points(cols, rows, square_mm)  # validates the pattern
    paths = [Path(p) for p in image_paths]
    if not paths:
        raise InputError("no chessboard photos given")
    names = _view_names(paths)
    output_path = Path(output_path)

    missing = [n for n, p in zip(names, paths, strict=True) if not p.is_file()]
    if missing:
        raise InputError(f"no such image file: {_list_names(missing)}")
    images = [_read_gray(p) for p in paths]
    unreadable = [n for n, img in zip(names, images, strict=True) if img is None]
    if unreadable:
        raise InputError(f"cannot read image: {_list_names(unreadable)}", hint="remove them or replace them with PNG/JPEG photos")
    shapes = [img.shape for img in images if img is not None]
    common = max(set(shapes), key=shapes.count)
    odd = [n for n, s in zip(names, shapes, strict=True) if s != common]
    if odd:
        raise InputError(
            f"images differ in size from {common[1]}x{common[0]}: {_list_names(odd)}",
            hint="calibrate each camera/resolution separately",
        )
    height, width = common

    progress.start(len(paths), "finding chessboard corners")

    def detect(img: NDArray[np.uint8] | None) -> cal.Corners | None:
        found = cal.find_corners(img, cols, rows) if img is not None else None
        progress.advance()
        return found

    # One image at a time: findChessboardCornersSB run from two threads at once
    # (OpenCV 5.1) now and then returns a mis-linked grid (3 runs in 16 on the
    # webcam photos), which sent the fisheye fit to fx = -44529 in CI.
    corners = [detect(img) for img in images]
    found_corners = {i: c for i, c in enumerate(corners) if c is not None}
    found_idx = list(found_corners)
    not_found = [names[i] for i, c in enumerate(corners) if c is None]
    if not found_idx:
        raise ProcessingError(
            f"no image shows a {cols}x{rows} chessboard ({len(paths)} images searched)",
            hint="check --pattern: it counts inner corners (where four squares meet), COLSxROWS",
        )
    if len(found_idx) < min_views:
        raise ProcessingError(
            f"only {len(found_idx)} of {len(paths)} images show the whole {cols}x{rows} chessboard, need {min_views}"
            + (f"; not found in {_list_names(not_found)}" if not_found else ""),
            hint="take more photos with the whole board in view, or check --pattern (inner corners)",
        )

    obj = cal.board_points(cols, rows, square_mm)
    img_pts = [found_corners[i].points for i in found_idx]
    robust = cal.calibrate_robust(
        [obj] * len(img_pts), img_pts, (width, height), model=lens, min_views=min_views, factor=outlier_factor
    )
    fit = robust.fit
    used = [found_idx[k] for k in robust.used]
    dropped: dict[str, str] = {n: "chessboard not found" for n in not_found}
    for d in robust.dropped:
        dropped[names[found_idx[d.index]]] = d.reason

    cover = cal.coverage([found_corners[i].points for i in used], fit.camera)
    vf = cal.field_of(fit.camera)
    share = cal.valid_frame_share(fit.camera)
    warnings = [f"dropped {n}: {r}" for n, r in dropped.items()]
    warnings.extend(cover.warnings)
    if share < 0.999:
        warnings.append(
            f"the fitted distortion folds back beyond {vf.half_angle_deg:.1f}° off axis: "
            f"{1 - share:.0%} of the frame lies outside the valid field and is masked"
        )
    for w in warnings:
        log.info("%s", w)  # returned to the caller too, who shows them once

    record = CameraRecord(
        camera=fit.camera,
        rms_px=fit.rms_px,
        per_view_rms_px={names[i]: rms for i, rms in zip(used, fit.per_view_rms_px, strict=True)},
        std=dict(fit.std),
        valid_radius_norm=vf.distorted_radius,
        valid_half_angle_deg=vf.half_angle_deg,
        valid_frame_share=share,
        views_used=tuple(names[i] for i in used),
        views_dropped=dropped,
        coverage={
            "hull_share": round(cover.hull_share, 4),
            "cell_share": round(cover.cell_share, 4),
            "sector_reach": {k: round(v, 4) for k, v in cover.sector_reach.items()},
            "warnings": list(cover.warnings),
        },
        pattern={"cols": cols, "rows": rows, "square_mm": float(square_mm)},
    )

    preview: Path | None
    if preview_path is True:
        preview = output_path.with_name(output_path.stem + "_preview.png")  # camera.json → camera_preview.png
    elif preview_path is None or preview_path is False:
        preview = None
    else:
        preview = Path(preview_path)
    if preview is not None:
        # The best view makes the clearest preview.
        best = used[int(np.argmin(fit.per_view_rms_px))]
        # It decoded as grey above, so it decodes: np.asarray only narrows OpenCV's MatLike | None.
        colour = np.asarray(cv2.imdecode(np.fromfile(str(paths[best]), dtype=np.uint8), cv2.IMREAD_COLOR), dtype=np.uint8)
        undistorted = cal.undistort_image(colour, cal.undistortion_maps(fit.camera))
        ok, png = cv2.imencode(".png", undistorted)
        if not ok:  # pragma: no cover - OpenCV always encodes uint8 BGR
            raise ProcessingError("could not encode the undistorted preview as PNG")
        write_bytes_atomic(preview, png.tobytes())
    # camera.json last: its presence means the calibration finished.
    write_camera_json(output_path, record)
    return CalibrateResult(record, output_path, preview, tuple(warnings))


# --------------------------------------------------------------------------- pipeline stage


def _inputs(project: Project, settings: Settings) -> list[Path]:
    return [project.resolve(p) for p in settings.inputs.calibration_images]


def _applies(project: Project, settings: Settings) -> str | None:
    if settings.inputs.camera:
        return f"camera given ({settings.inputs.camera})"
    if not settings.inputs.calibration_images:
        return "no chessboard photos and no camera.json: later stages use the raw frames"
    return None


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Calibrate from the project's chessboard photos into ``calibration/``.

    Raises
    ------
    ProjectError
        If the project has neither chessboard photos nor a camera.json.
    """
    images = _inputs(project, settings)
    if not images:
        raise ProjectError(
            "no chessboard photos (inputs.calibration_images) and no camera (inputs.camera) in the settings",
            hint="add photos to the campaign's calibration/ folder, or give --camera camera.json to 'railsight init'",
        )
    board = settings.inputs.board
    out_dir = project.stage_dir("calibration")
    result = calibrate_files(
        images,
        board.cols,
        board.rows,
        board.square_mm,
        out_dir / CAMERA_FILENAME,
        model=settings.calibrate.model,
        min_views=settings.calibrate.min_views,
        outlier_factor=settings.calibrate.outlier_factor,
        preview_path=out_dir / PREVIEW_FILENAME,
        progress=progress,
    )
    rec = result.record
    outputs = [result.camera_path] + ([result.preview_path] if result.preview_path else [])
    summary = {
        "model": rec.model,
        "rms_px": rec.rms_px,
        "views_used": len(rec.views_used),
        "views_dropped": len(rec.views_dropped),
        "valid_half_angle_deg": rec.valid_half_angle_deg,
    }
    return StageResult(outputs=outputs, warnings=list(result.warnings), summary=summary)


STAGE = Stage(
    name="calibrate",
    folder="calibration",
    section="calibrate",
    after=(),
    inputs=_inputs,
    run=run,
    applies=_applies,
)
