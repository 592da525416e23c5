"""``camera.json``: a calibrated lens and how it was obtained.

Keys (DESIGN.md, "Data contracts"):

- ``model``: ``"opencv"`` (default when absent) or ``"fisheye"``;
- ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``: image size and intrinsics in pixels;
- ``model: opencv``: ``k1``, ``k2``, ``k3``, ``p1``, ``p2`` (OpenCV's convention,
  see :mod:`railsight.core.lens`);
- ``model: fisheye``: ``k1``, ``k2``, ``k3``, ``k4`` of ``cv2.fisheye``
  (``θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)``); there is no ``p1``/``p2``,
  so a reader that only knows the Brown model fails loudly instead of
  silently mis-reading a fisheye lens;
- ``rms_px``, ``per_view_rms_px`` (image name → RMS), ``std`` (intrinsic → standard deviation);
- ``valid_radius_norm`` (normalised distorted radius inside which the distortion
  is monotonic; null: everywhere), ``valid_half_angle_deg``, ``valid_frame_share``;
- ``views_used`` (names), ``views_dropped`` (name → reason), ``coverage``, ``pattern``.

Only the lens keys are required when reading (a simulator's truth camera has
no calibration report); unknown keys are kept in ``extra``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from railsight.core.calibration import AnyCamera, FisheyeModel, model_name
from railsight.core.lens import CameraModel
from railsight.errors import FormatError, InputError, RailsightError
from railsight.io.atomic import write_json_atomic

_SIZE_KEYS = ("width", "height")
_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")
_DIST_KEYS = {"opencv": ("k1", "k2", "k3", "p1", "p2"), "fisheye": ("k1", "k2", "k3", "k4")}
_KNOWN = {
    "model", *_SIZE_KEYS, *_INTRINSIC_KEYS, "k1", "k2", "k3", "k4", "p1", "p2",
    "rms_px", "per_view_rms_px", "std", "valid_radius_norm", "valid_half_angle_deg",
    "valid_frame_share", "views_used", "views_dropped", "coverage", "pattern",
}  # fmt: skip


@dataclass(frozen=True)
class CameraRecord:
    """The content of a ``camera.json``.

    Attributes
    ----------
    camera
        The lens: :class:`~railsight.core.lens.CameraModel` (``model: opencv``)
        or :class:`~railsight.core.calibration.FisheyeModel`.
    rms_px
        Overall RMS reprojection error of the calibration (None if unknown).
    per_view_rms_px
        RMS of each used view, by image name.
    std
        Standard deviation of each intrinsic.
    valid_radius_norm
        Normalised distorted radius of the valid field (None: unbounded).
    valid_half_angle_deg
        Off-axis angle of the valid field's edge in degrees.
    valid_frame_share
        Share of the frame inside the valid field.
    views_used
        Names of the views the calibration used.
    views_dropped
        Name → reason for each view left out.
    coverage
        Coverage measures and warnings (see :class:`~railsight.core.calibration.Coverage`).
    pattern
        ``cols``, ``rows`` (inner corners) and ``square_mm``.
    extra
        Keys this version does not know, kept as read.
    """

    camera: AnyCamera
    rms_px: float | None = None
    per_view_rms_px: dict[str, float] = field(default_factory=dict)
    std: dict[str, float] = field(default_factory=dict)
    valid_radius_norm: float | None = None
    valid_half_angle_deg: float | None = None
    valid_frame_share: float | None = None
    views_used: tuple[str, ...] = ()
    views_dropped: dict[str, str] = field(default_factory=dict)
    coverage: dict[str, Any] = field(default_factory=dict)
    pattern: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def model(self) -> str:
        """``"opencv"`` or ``"fisheye"``."""
        return model_name(self.camera)


def _finite_or_none(value: float | None) -> float | None:
    # JSON has no inf/NaN (and write_json_atomic refuses them): unbounded → null.
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def record_to_dict(record: CameraRecord) -> dict[str, Any]:
    """Return the JSON object of ``record`` (lens keys first)."""
    cam = record.camera
    out: dict[str, Any] = {"model": record.model, "width": cam.width, "height": cam.height}
    for key in (*_INTRINSIC_KEYS, *_DIST_KEYS[record.model]):
        out[key] = float(getattr(cam, key))
    out["rms_px"] = _finite_or_none(record.rms_px)
    out["per_view_rms_px"] = {k: float(v) for k, v in record.per_view_rms_px.items()}
    out["std"] = {k: _finite_or_none(v) for k, v in record.std.items()}
    out["valid_radius_norm"] = _finite_or_none(record.valid_radius_norm)
    out["valid_half_angle_deg"] = _finite_or_none(record.valid_half_angle_deg)
    out["valid_frame_share"] = _finite_or_none(record.valid_frame_share)
    out["views_used"] = list(record.views_used)
    out["views_dropped"] = dict(record.views_dropped)
    out["coverage"] = record.coverage
    out["pattern"] = record.pattern
    out.update(record.extra)
    return out


def write_camera_json(path: str | os.PathLike[str], record: CameraRecord) -> Path:
    """Write ``record`` to ``path`` atomically and return the path."""
    return write_json_atomic(path, record_to_dict(record))


def _number(data: dict[str, Any], key: str, source: str, positive: bool = False) -> float:
    if key not in data:
        raise FormatError(f"{source}: missing key '{key}'")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FormatError(f"{source}: key '{key}' must be a finite number, found {value!r}")
    if positive and value <= 0:
        raise FormatError(f"{source}: key '{key}' must be positive, found {value!r}")
    return float(value)


def _optional_number(data: dict[str, Any], key: str, source: str) -> float | None:
    if data.get(key) is None:
        return None
    return _number(data, key, source)


def _mapping(data: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    value = data.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise FormatError(f"{source}: key '{key}' must be an object, found {type(value).__name__}")
    return value


def record_from_dict(data: Any, source: str = "camera.json") -> CameraRecord:
    """Validate a parsed ``camera.json`` object and return its record.

    Raises
    ------
    FormatError
        Naming ``source`` and the first missing or bad key.
    """
    if not isinstance(data, dict):
        raise FormatError(f"{source}: expected a JSON object, found {type(data).__name__}")
    model = data.get("model", "opencv")
    if model not in _DIST_KEYS:
        raise FormatError(f"{source}: key 'model' must be 'opencv' or 'fisheye', found {model!r}")
    size = {}
    for key in _SIZE_KEYS:
        value = _number(data, key, source, positive=True)
        if value != int(value):
            raise FormatError(f"{source}: key '{key}' must be a whole number of pixels, found {data[key]!r}")
        size[key] = int(value)
    intr = {k: _number(data, k, source, positive=k in ("fx", "fy")) for k in _INTRINSIC_KEYS}
    dist = {k: _number(data, k, source) for k in _DIST_KEYS[model]}
    try:
        camera: AnyCamera = (FisheyeModel if model == "fisheye" else CameraModel)(
            width=size["width"], height=size["height"], **intr, **dist
        )
    except RailsightError as exc:
        raise FormatError(f"{source}: {exc.message}") from None
    per_view = _mapping(data, "per_view_rms_px", source)
    std = _mapping(data, "std", source)
    dropped = _mapping(data, "views_dropped", source)
    used = data.get("views_used") or []
    if not isinstance(used, list) or not all(isinstance(v, str) for v in used):
        raise FormatError(f"{source}: key 'views_used' must be a list of image names")
    try:
        per_view_f = {str(k): float(v) for k, v in per_view.items()}
        std_f = {str(k): (math.nan if v is None else float(v)) for k, v in std.items()}
    except (TypeError, ValueError):
        raise FormatError(f"{source}: keys 'per_view_rms_px' and 'std' must map names to numbers") from None
    return CameraRecord(
        camera=camera,
        rms_px=_optional_number(data, "rms_px", source),
        per_view_rms_px=per_view_f,
        std=std_f,
        valid_radius_norm=_optional_number(data, "valid_radius_norm", source),
        valid_half_angle_deg=_optional_number(data, "valid_half_angle_deg", source),
        valid_frame_share=_optional_number(data, "valid_frame_share", source),
        views_used=tuple(used),
        views_dropped={str(k): str(v) for k, v in dropped.items()},
        coverage=_mapping(data, "coverage", source),
        pattern=_mapping(data, "pattern", source),
        extra={k: v for k, v in data.items() if k not in _KNOWN},
    )


def read_camera_json(path: str | os.PathLike[str]) -> CameraRecord:
    """Read and validate a ``camera.json``.

    Raises
    ------
    InputError
        If the file is missing or unreadable.
    FormatError
        If it is not JSON or a key is missing or bad (naming the file and the key).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such camera file", hint="calibrate with 'railsight calibrate'") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read camera file ({exc.__class__.__name__})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    return record_from_dict(data, source=str(path))
