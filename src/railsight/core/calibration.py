"""Camera calibration by Zhang's method (OpenCV), on arrays only.

The pieces, each a pure function returning a frozen record:

- :func:`find_corners`: sub-pixel inner corners of a chessboard in a grayscale image;
- :func:`board_points`: the board's corners in its own plane (object points);
- :func:`calibrate`: one fit, the paper's model (k1 k2 k3 p1 p2) or the fisheye
  model (k1..k4), with the RMS of every view and the standard deviation of
  every intrinsic;
- :func:`calibrate_robust`: fits, drops the worst outlier view, refits, until
  no view stands out;
- :func:`coverage`: how much of the usable field the corners cover (distortion
  is extrapolated where no corner was seen);
- :func:`field_of` / :func:`fisheye_valid_field`: the radius inside which the
  fitted distortion is monotonic;
- :func:`undistortion_maps` / :func:`undistort_image`: remap tables that set
  pixels outside the valid field invalid (black) instead of extrapolating.

Nothing here reads or writes files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from railsight.core.lens import CameraModel, Intrinsics, ValidField, distort_normalized, valid_field
from railsight.errors import ParameterError, ProcessingError

FloatArray = NDArray[np.float64]
#: The pixel type of an image to undistort (OpenCV remaps integer and floating images).
_PixelT = TypeVar("_PixelT", bound=np.integer[Any] | np.floating[Any])
LensModelName = Literal["opencv", "fisheye"]

#: Names of the intrinsics whose standard deviations are reported, per model.
INTRINSIC_NAMES: dict[str, tuple[str, ...]] = {
    "opencv": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"),
    "fisheye": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
}


@dataclass(frozen=True)
class FisheyeModel(Intrinsics):
    """Intrinsics of OpenCV's fisheye (equidistant + polynomial) model.

    A ray at angle ``θ`` off the optical axis lands at normalised distorted
    radius ``θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)``; pixels are
    ``u = fx xd + cx``, ``v = fy yd + cy`` (no skew).

    Attributes
    ----------
    width, height
        Image size in pixels.
    fx, fy, cx, cy
        Focal lengths and principal point in pixels.
    k1, k2, k3, k4
        Coefficients of the angle polynomial.
    """

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0

    def dist_coeffs(self) -> FloatArray:
        """Return the coefficients in OpenCV's fisheye order ``(k1, k2, k3, k4)``."""
        return np.array([self.k1, self.k2, self.k3, self.k4])


AnyCamera = CameraModel | FisheyeModel


def model_name(camera: AnyCamera) -> LensModelName:
    """Return ``"fisheye"`` or ``"opencv"`` for a camera record."""
    return "fisheye" if isinstance(camera, FisheyeModel) else "opencv"


# --------------------------------------------------------------------------- corners


@dataclass(frozen=True, eq=False)
class Corners:
    """Inner corners of a chessboard found in one image.

    Attributes
    ----------
    points
        ``(cols*rows, 2)`` sub-pixel pixel coordinates, row by row as OpenCV orders them.
    method
        ``"sb"`` (``findChessboardCornersSB``) or ``"classic"``
        (``findChessboardCorners`` + ``cornerSubPix``).
    """

    points: FloatArray
    method: str


def _check_pattern(cols: int, rows: int) -> None:
    if cols < 2 or rows < 2:
        raise ParameterError(f"chessboard pattern {cols}x{rows} needs at least 2x2 inner corners")


def _to_gray8(image: NDArray[np.generic]) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        # 16-bit or float images: stretch to 8 bits, the detectors want uint8.
        lo, hi = float(np.nanmin(img)), float(np.nanmax(img))
        img = np.clip((img - lo) * (255.0 / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)
    return img


def _min_spacing(points: FloatArray, cols: int, rows: int) -> float:
    grid = points.reshape(rows, cols, 2)
    d_row = np.linalg.norm(np.diff(grid, axis=1), axis=-1)
    d_col = np.linalg.norm(np.diff(grid, axis=0), axis=-1)
    return float(min(d_row.min(), d_col.min()))


def find_corners(
    image: NDArray[np.generic],
    cols: int,
    rows: int,
    method: Literal["auto", "sb", "classic"] = "auto",
    max_detect_side: int = 1000,
) -> Corners | None:
    """Find the inner corners of a ``cols``×``rows`` chessboard to sub-pixel accuracy.

    ``"auto"`` tries the sector-based detector first (it localises corners
    more accurately on blurred or distorted boards) and falls back to the
    classic detector refined by ``cornerSubPix``.

    Parameters
    ----------
    image
        Grayscale (or BGR) image.
    cols, rows
        Inner corners along a row and along a column.
    method
        ``"auto"``, ``"sb"`` or ``"classic"``.
    max_detect_side
        Images larger than this (pixels, longer side) are searched on a
        reduced copy; the corners are then refined on the full image.

    Returns
    -------
    Corners or None
        None when the whole pattern is not found.
    """
    _check_pattern(cols, rows)
    gray = _to_gray8(image)
    size = (cols, rows)
    # Large frames: detect on a reduced copy (the detectors slow down steeply
    # with size, and fail slowest), then refine at full resolution.
    scale = min(1.0, max_detect_side / max(gray.shape))
    small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1.0 else gray
    found: NDArray[np.float64] | None = None
    used = ""
    if method in ("auto", "sb"):
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        ok, pts = cv2.findChessboardCornersSB(small, size, flags=flags)
        if ok and pts is not None and len(pts) == cols * rows:
            found, used = np.asarray(pts, dtype=np.float64).reshape(-1, 2), "sb"
            if scale == 1.0:
                # At full resolution the sector-based estimate beats cornerSubPix.
                return Corners(found, used)
    if found is None and method in ("auto", "classic"):
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, pts = cv2.findChessboardCorners(small, size, flags=flags)
        if ok and pts is not None and len(pts) == cols * rows:
            found, used = np.asarray(pts, dtype=np.float64).reshape(-1, 2), "classic"
    if found is None:
        return None
    full = ((found + 0.5) / scale - 0.5).astype(np.float32).reshape(-1, 1, 2)
    # The search window must stay inside one square, or it locks onto the neighbour.
    half = int(np.clip(0.35 * _min_spacing(full.reshape(-1, 2).astype(np.float64), cols, rows), 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    refined = cv2.cornerSubPix(gray, full, (half, half), (-1, -1), criteria)
    return Corners(np.asarray(refined, dtype=np.float64).reshape(-1, 2), used)


def board_points(cols: int, rows: int, square: float) -> FloatArray:
    """Return the board's inner corners in its own plane, in OpenCV's corner order.

    Parameters
    ----------
    cols, rows
        Inner corners along a row and along a column.
    square
        Side of one square (the unit of the result, e.g. mm).

    Returns
    -------
    ndarray
        ``(cols*rows, 3)`` points with ``z = 0``.
    """
    _check_pattern(cols, rows)
    if not square > 0:
        raise ParameterError(f"chessboard square size {square} must be positive")
    gx, gy = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
    return np.column_stack([gx.ravel() * square, gy.ravel() * square, np.zeros(cols * rows)])


# --------------------------------------------------------------------------- fitting


@dataclass(frozen=True, eq=False)
class CalibrationFit:
    """One calibration fit.

    Attributes
    ----------
    camera
        The fitted lens (:class:`~railsight.core.lens.CameraModel` or :class:`FisheyeModel`).
    rms_px
        RMS reprojection error over all corners of all views (pixels).
    per_view_rms_px
        RMS reprojection error of each view, in input order (pixels).
    std
        Standard deviation of each intrinsic (name → value, units of the parameter).
    rvecs, tvecs
        Board pose of each view (Rodrigues vector, translation in board units).
    """

    camera: AnyCamera
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    std: dict[str, float]
    rvecs: tuple[FloatArray, ...]
    tvecs: tuple[FloatArray, ...]

    @property
    def model(self) -> LensModelName:
        """``"opencv"`` or ``"fisheye"``."""
        return model_name(self.camera)


def _prepare(object_points: Sequence[ArrayLike], image_points: Sequence[ArrayLike]) -> tuple[list[FloatArray], list[FloatArray]]:
    if len(object_points) != len(image_points):
        raise ParameterError(f"{len(object_points)} object point sets for {len(image_points)} image point sets")
    obj = [np.asarray(o, dtype=np.float64).reshape(-1, 3) for o in object_points]
    img = [np.asarray(i, dtype=np.float64).reshape(-1, 2) for i in image_points]
    for k, (o, i) in enumerate(zip(obj, img, strict=True)):
        if len(o) != len(i) or len(o) < 4:
            raise ParameterError(f"view {k}: {len(o)} object points for {len(i)} image points (need equal, at least 4)")
    return obj, img


def _fisheye_project(obj: FloatArray, rvec: FloatArray, tvec: FloatArray, params: FloatArray) -> FloatArray:
    fx, fy, cx, cy = params[:4]
    k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    proj, _ = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec.reshape(3, 1), tvec.reshape(3, 1), k, params[4:8].copy())
    return np.asarray(proj, dtype=np.float64).reshape(-1, 2)


def _fisheye_std(
    obj: list[FloatArray], img: list[FloatArray], rvecs: list[FloatArray], tvecs: list[FloatArray], params: FloatArray
) -> FloatArray:
    """Standard deviations of the fisheye intrinsics from the Jacobian at the optimum.

    cv2.fisheye.calibrate does not return them; this is the same estimate as
    calibrateCameraExtended's: ``σ² (JᵀJ)⁻¹`` with ``σ²`` the residual variance.
    """
    n_int = len(params)
    n_views = len(obj)
    sizes = [len(o) for o in obj]
    offsets = np.concatenate([[0], np.cumsum(sizes)]) * 2
    n_res = int(offsets[-1])
    n_par = n_int + 6 * n_views
    jac = np.zeros((n_res, n_par))
    residuals = np.concatenate([(_fisheye_project(o, r, t, params) - i).ravel() for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True)])
    steps = np.maximum(np.abs(params) * 1e-6, 1e-8)
    for j in range(n_int):
        hi, lo = params.copy(), params.copy()
        hi[j] += steps[j]
        lo[j] -= steps[j]
        for v in range(n_views):
            d = _fisheye_project(obj[v], rvecs[v], tvecs[v], hi) - _fisheye_project(obj[v], rvecs[v], tvecs[v], lo)
            jac[offsets[v] : offsets[v + 1], j] = d.ravel() / (2 * steps[j])
    for v in range(n_views):
        pose = np.concatenate([rvecs[v].ravel(), tvecs[v].ravel()])
        for j in range(6):
            step = 1e-7 if j < 3 else max(abs(pose[j]) * 1e-7, 1e-7)
            hi, lo = pose.copy(), pose.copy()
            hi[j] += step
            lo[j] -= step
            d = _fisheye_project(obj[v], hi[:3], hi[3:], params) - _fisheye_project(obj[v], lo[:3], lo[3:], params)
            jac[offsets[v] : offsets[v + 1], n_int + 6 * v + j] = d.ravel() / (2 * step)
    dof = max(n_res - n_par, 1)
    sigma2 = float(residuals @ residuals) / dof
    try:
        cov = sigma2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full(n_int, math.nan)
    return np.sqrt(np.maximum(np.diag(cov)[:n_int], 0.0))


def _fisheye_plausible(k: FloatArray, dist: FloatArray, width: int, height: int) -> bool:
    """True when a fisheye fit has positive focal lengths, finite terms and its centre on the image."""
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    finite = bool(np.all(np.isfinite(k)) and np.all(np.isfinite(dist)))
    return finite and fx > 0 and fy > 0 and 0 <= cx <= width and 0 <= cy <= height


def _fisheye_fit(
    obj: list[FloatArray], img: list[FloatArray], width: int, height: int
) -> tuple[FloatArray, FloatArray, Sequence[FloatArray], Sequence[FloatArray]]:
    """Run ``cv2.fisheye.calibrate`` from a closed-form start, then from OpenCV's own.

    OpenCV's own start (f = width / pi at the image centre) is far from a
    narrow lens; Zhang's closed-form focal length from the board homographies
    (``cv2.initCameraMatrix2D``) starts the fit near the answer for any lens.
    A fit that still ends at an impossible lens (a negative focal length, a
    centre off the image: seen once from a mis-ordered view) is refused with
    a message instead of reaching the camera model.
    """
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    starts: list[tuple[FloatArray, int]] = []
    try:
        k0 = cv2.initCameraMatrix2D([o.astype(np.float32) for o in obj], [i.astype(np.float32) for i in img], (width, height))
        if _fisheye_plausible(np.asarray(k0, np.float64), np.zeros(4), width, height):
            starts.append((np.asarray(k0, np.float64), flags | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS))
    except cv2.error:
        pass  # a degenerate homography: OpenCV's own start below
    starts.append((np.eye(3), flags))
    last_error = "the fit ran off to an impossible lens"
    for k_start, start_flags in starts:
        try:
            _rms, k_fit, dist_fit, rvecs, tvecs = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3) for o in obj],
                [i.reshape(-1, 1, 2) for i in img],
                (width, height),
                k_start.copy(),
                np.zeros(4),
                flags=start_flags,
                criteria=criteria,
            )
        except cv2.error as exc:
            last_error = str(exc).strip().splitlines()[-1]
            continue
        k = np.asarray(k_fit, dtype=np.float64)
        dist = np.asarray(dist_fit, dtype=np.float64).ravel()
        if _fisheye_plausible(k, dist, width, height):
            return k, dist, tuple(np.asarray(r, dtype=np.float64) for r in rvecs), tuple(np.asarray(t, dtype=np.float64) for t in tvecs)
    raise ProcessingError(
        f"OpenCV could not calibrate the fisheye model from {len(obj)} views ({last_error})",
        hint="use more views that tilt the board and reach the image corners, or model: opencv for a narrow lens",
    )


def calibrate(
    object_points: Sequence[ArrayLike],
    image_points: Sequence[ArrayLike],
    image_size: tuple[int, int],
    model: LensModelName = "opencv",
) -> CalibrationFit:
    """Fit the intrinsics to chessboard views by Zhang's method.

    Parameters
    ----------
    object_points
        Per view, ``(N, 3)`` board points (``z = 0``), e.g. from :func:`board_points`.
    image_points
        Per view, ``(N, 2)`` detected corners in pixels.
    image_size
        ``(width, height)`` of the images.
    model
        ``"opencv"``: the paper's model, k1 k2 k3 p1 p2 (no rational or prism
        terms), zero skew.  ``"fisheye"``: ``cv2.fisheye`` with k1..k4.

    Returns
    -------
    CalibrationFit

    Raises
    ------
    ProcessingError
        If OpenCV cannot fit the views (degenerate poses, too few views).
    """
    obj, img = _prepare(object_points, image_points)
    width, height = int(image_size[0]), int(image_size[1])
    if len(obj) < 3:
        raise ProcessingError(f"calibration needs at least 3 views, got {len(obj)}")
    if model == "opencv":
        try:
            # OpenCV takes None for "no initial camera matrix / distortion"; its stubs do not.
            rms, k, dist, rvecs, tvecs, std_int, _std_ext, per_view = cv2.calibrateCameraExtended(  # type: ignore[call-overload]
                [o.astype(np.float32) for o in obj],
                [i.astype(np.float32) for i in img],
                (width, height),
                None,
                None,
                flags=0,  # k1 k2 p1 p2 k3: exactly the paper's model
                criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12),
            )
        except cv2.error as exc:
            raise ProcessingError(f"OpenCV could not calibrate from {len(obj)} views ({str(exc).strip().splitlines()[-1]})") from None
        d = np.asarray(dist, dtype=np.float64).ravel()
        camera: AnyCamera = CameraModel(
            width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
            k1=float(d[0]), k2=float(d[1]), k3=float(d[4]), p1=float(d[2]), p2=float(d[3]),
        )  # fmt: skip
        s = np.asarray(std_int, dtype=np.float64).ravel()
        # OpenCV's order: fx fy cx cy k1 k2 p1 p2 k3 ...
        std = {"fx": s[0], "fy": s[1], "cx": s[2], "cy": s[3], "k1": s[4], "k2": s[5], "p1": s[6], "p2": s[7], "k3": s[8]}
        per = tuple(float(e) for e in np.asarray(per_view).ravel())
        rv = tuple(np.asarray(r, dtype=np.float64).ravel() for r in rvecs)
        tv = tuple(np.asarray(t, dtype=np.float64).ravel() for t in tvecs)
        return CalibrationFit(camera, float(rms), per, {n: float(std[n]) for n in INTRINSIC_NAMES["opencv"]}, rv, tv)
    if model != "fisheye":
        raise ParameterError(f"unknown lens model {model!r}", hint="use opencv or fisheye")
    k, dist, rvecs, tvecs = _fisheye_fit(obj, img, width, height)
    d = np.asarray(dist, dtype=np.float64).ravel()
    camera = FisheyeModel(width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), *map(float, d[:4]))
    params = np.array([camera.fx, camera.fy, camera.cx, camera.cy, *d[:4]])
    rv_l = [np.asarray(r, dtype=np.float64).ravel() for r in rvecs]
    tv_l = [np.asarray(t, dtype=np.float64).ravel() for t in tvecs]
    sq = [np.sum((_fisheye_project(o, r, t, params) - i) ** 2, axis=1) for o, i, r, t in zip(obj, img, rv_l, tv_l, strict=True)]
    per = tuple(float(math.sqrt(np.mean(s))) for s in sq)
    rms = float(math.sqrt(np.mean(np.concatenate(sq))))
    std_arr = _fisheye_std(obj, img, rv_l, tv_l, params)
    std_f = dict(zip(INTRINSIC_NAMES["fisheye"], map(float, std_arr), strict=True))
    return CalibrationFit(camera, rms, per, std_f, tuple(rv_l), tuple(tv_l))


@dataclass(frozen=True)
class DroppedView:
    """A view left out of the calibration.

    Attributes
    ----------
    index
        Position of the view in the input lists.
    reason
        Why, in words (e.g. ``"outlier: RMS 1.92 px > 0.61 px"``).
    rms_px
        Its RMS reprojection error in the fit that rejected it (None if it was never fitted).
    """

    index: int
    reason: str
    rms_px: float | None = None


def outlier_threshold(per_view_rms: ArrayLike, factor: float = 3.0, mad_k: float = 4.0, floor_px: float = 0.3) -> float:
    """The per-view RMS above which a view is an outlier.

    A view stands out if its RMS exceeds ``factor`` × the median, or the
    median plus ``mad_k`` robust standard deviations (1.4826 × MAD), whichever
    is lower; views under ``floor_px`` are never outliers (with clean views
    the MAD is tiny and would flag views that are merely good rather than
    excellent).

    Parameters
    ----------
    per_view_rms
        RMS of each view (pixels).
    factor, mad_k, floor_px
        See above.

    Returns
    -------
    float
        The threshold in pixels.
    """
    rms = np.asarray(per_view_rms, dtype=np.float64)
    med = float(np.median(rms))
    sigma = 1.4826 * float(np.median(np.abs(rms - med)))
    return max(min(factor * med, med + mad_k * sigma), floor_px)


@dataclass(frozen=True, eq=False)
class RobustCalibration:
    """A calibration after dropping outlier views.

    Attributes
    ----------
    fit
        The final fit on the views kept (its per-view errors follow ``used``).
    used
        Indices (into the input lists) of the views kept, in input order.
    dropped
        The views dropped, in the order they were dropped.
    threshold_px
        The outlier threshold of the final fit.
    """

    fit: CalibrationFit
    used: tuple[int, ...]
    dropped: tuple[DroppedView, ...]
    threshold_px: float

    def per_view_rms(self) -> dict[int, float]:
        """RMS of each used view keyed by its input index."""
        return dict(zip(self.used, self.fit.per_view_rms_px, strict=True))


def calibrate_robust(
    object_points: Sequence[ArrayLike],
    image_points: Sequence[ArrayLike],
    image_size: tuple[int, int],
    model: LensModelName = "opencv",
    min_views: int = 6,
    factor: float = 3.0,
    mad_k: float = 4.0,
    floor_px: float = 0.3,
) -> RobustCalibration:
    """Calibrate, then repeatedly drop the worst outlier view and refit.

    Only the single worst view is dropped per round: one bad view inflates
    the residuals of the good ones, so dropping everything above the first
    threshold would throw good views away.

    Parameters
    ----------
    object_points, image_points, image_size, model
        As for :func:`calibrate`.
    min_views
        Fewest views to keep; no view is dropped below this.
    factor, mad_k, floor_px
        Outlier rule, see :func:`outlier_threshold`.

    Returns
    -------
    RobustCalibration

    Raises
    ------
    ProcessingError
        If fewer than ``min_views`` views are given, or OpenCV cannot fit.
    """
    if len(image_points) < min_views:
        raise ProcessingError(f"only {len(image_points)} usable views, need at least {min_views}")
    used = list(range(len(image_points)))
    dropped: list[DroppedView] = []
    while True:
        fit = calibrate([object_points[i] for i in used], [image_points[i] for i in used], image_size, model)
        per = np.asarray(fit.per_view_rms_px)
        thr = outlier_threshold(per, factor, mad_k, floor_px)
        worst = int(np.argmax(per))
        if per[worst] <= thr or len(used) <= min_views:
            return RobustCalibration(fit, tuple(used), tuple(dropped), thr)
        dropped.append(DroppedView(used[worst], f"outlier: RMS {per[worst]:.2f} px > {thr:.2f} px", float(per[worst])))
        del used[worst]


# --------------------------------------------------------------------------- valid field


def _angle_poly(theta: ArrayLike, camera: FisheyeModel) -> FloatArray:
    t = np.asarray(theta, dtype=np.float64)
    t2 = t * t
    return t * (1.0 + t2 * (camera.k1 + t2 * (camera.k2 + t2 * (camera.k3 + t2 * camera.k4))))


def fisheye_valid_field(camera: FisheyeModel) -> ValidField:
    """The field where the fisheye angle polynomial is monotonic, capped at 90°.

    ``dθd/dθ = 1 + 3 k1 θ² + 5 k2 θ⁴ + 7 k3 θ⁶ + 9 k4 θ⁸``; its first positive
    root is where the model folds back.  Beyond 90° a pinhole (undistorted)
    image cannot show the ray, so the field stops there at the latest.

    Returns
    -------
    ValidField
        ``undistorted_radius`` is ``tan θmax`` (inf at 90°), ``distorted_radius`` is ``θd(θmax)``.
    """
    coeffs = [9.0 * camera.k4, 7.0 * camera.k3, 5.0 * camera.k2, 3.0 * camera.k1, 1.0]
    while coeffs and coeffs[0] == 0.0:
        coeffs.pop(0)
    roots = np.roots(coeffs) if len(coeffs) > 1 else np.array([])
    positive = [float(z.real) for z in roots if abs(z.imag) < 1e-12 and z.real > 0.0]
    theta = min([math.pi / 2] + [math.sqrt(p) for p in positive])
    r_u = math.inf if theta >= math.pi / 2 else math.tan(theta)
    return ValidField(r_u, float(_angle_poly(theta, camera)), math.degrees(theta))


def field_of(camera: AnyCamera) -> ValidField:
    """The valid (monotonic) field of either lens model."""
    return fisheye_valid_field(camera) if isinstance(camera, FisheyeModel) else valid_field(camera)


def distort_points(x: ArrayLike, y: ArrayLike, camera: AnyCamera) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Normalised undistorted → normalised distorted coordinates, with validity.

    Returns
    -------
    xd, yd
        Distorted normalised coordinates.
    valid
        True where the point lies inside the valid field (no extrapolation past the fold).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    vf = field_of(camera)
    r = np.hypot(x, y)
    valid = np.isfinite(r) & (r < vf.undistorted_radius)
    if isinstance(camera, FisheyeModel):
        theta = np.arctan(r)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 1e-12, _angle_poly(theta, camera) / r, 1.0)
        return x * scale, y * scale, valid
    xd, yd = distort_normalized(x, y, camera)
    return xd, yd, valid


def valid_frame_share(camera: AnyCamera, step: int = 4) -> float:
    """Share of the image's pixels that lie inside the valid field."""
    vf = field_of(camera)
    if not math.isfinite(vf.distorted_radius):
        return 1.0
    v, u = np.mgrid[0 : camera.height : step, 0 : camera.width : step].astype(np.float64)
    rd = np.hypot((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy)
    return float(np.mean(rd < vf.distorted_radius))


# --------------------------------------------------------------------------- coverage

_SECTOR_NAMES = ("right", "bottom-right", "bottom", "bottom-left", "left", "top-left", "top", "top-right")


@dataclass(frozen=True)
class Coverage:
    """How well the corners of the used views cover the usable image field.

    The usable field is the image inside the valid field of the fitted lens.

    Attributes
    ----------
    hull_share
        Share of the usable field inside the union of the views' convex hulls.
    cell_share
        Share of grid cells (of those inside the usable field) holding a corner.
    sector_reach
        Per 45° sector around the principal point (``right``, ``bottom-right``,
        …, image axes: v down), the farthest corner as a share of the usable
        field's extent in that direction (1 = corners reach the edge).
    warnings
        One line per shortfall; empty when coverage is good.
    """

    hull_share: float
    cell_share: float
    sector_reach: dict[str, float]
    warnings: tuple[str, ...] = field(default=())


def _usable_mask(camera: AnyCamera, scale: float) -> NDArray[np.bool_]:
    h = max(1, int(round(camera.height * scale)))
    w = max(1, int(round(camera.width * scale)))
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    u = (u + 0.5) / scale - 0.5
    v = (v + 0.5) / scale - 0.5
    vf = field_of(camera)
    rd = np.hypot((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy)
    return rd < vf.distorted_radius


def _extent_px(camera: AnyCamera, angle: float) -> float:
    """Distance from the principal point to the usable field's edge along ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    limits = []
    if c > 1e-12:
        limits.append((camera.width - 1 - camera.cx) / c)
    elif c < -1e-12:
        limits.append(-camera.cx / c)
    if s > 1e-12:
        limits.append((camera.height - 1 - camera.cy) / s)
    elif s < -1e-12:
        limits.append(-camera.cy / s)
    edge = max(min(limits), 1e-9)
    vf = field_of(camera)
    if math.isfinite(vf.distorted_radius):
        # Pixel length of the valid radius in this direction.
        edge = min(edge, vf.distorted_radius / math.hypot(c / camera.fx, s / camera.fy))
    return edge


def coverage(
    image_points: Sequence[ArrayLike],
    camera: AnyCamera,
    grid: tuple[int, int] = (8, 6),
    min_hull_share: float = 0.5,
    min_cell_share: float = 0.6,
    min_reach: float = 0.7,
) -> Coverage:
    """Measure how the corners cover the usable field, and warn where they do not.

    Distortion outside the corners is extrapolated, so a calibration whose
    boards never approached the edges can be badly wrong there even with a
    low RMS.

    Parameters
    ----------
    image_points
        Corners of each used view, ``(N, 2)`` pixels.
    camera
        The fitted lens (principal point and valid field).
    grid
        Cells across and down the frame for ``cell_share``.
    min_hull_share, min_cell_share, min_reach
        Thresholds below which a warning is given.

    Returns
    -------
    Coverage
    """
    scale = min(1.0, 320.0 / max(camera.width, camera.height))
    usable = _usable_mask(camera, scale)
    hulls = np.zeros(usable.shape, dtype=np.uint8)
    pts_all = []
    for pts in image_points:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        pts_all.append(p)
        hull = cv2.convexHull(((p + 0.5) * scale - 0.5).astype(np.float32))
        cv2.fillConvexPoly(hulls, np.round(hull).astype(np.int32), 1)
    n_usable = max(int(usable.sum()), 1)
    hull_share = float(np.sum((hulls > 0) & usable)) / n_usable
    allp = np.concatenate(pts_all) if pts_all else np.zeros((0, 2))

    gx, gy = grid
    cell_w, cell_h = camera.width / gx, camera.height / gy
    cu = (np.arange(gx) + 0.5) * cell_w
    cv_ = (np.arange(gy) + 0.5) * cell_h
    cu_g, cv_g = np.meshgrid(cu, cv_)
    vf = field_of(camera)
    cell_rd = np.hypot((cu_g - camera.cx) / camera.fx, (cv_g - camera.cy) / camera.fy)
    cell_usable = cell_rd < vf.distorted_radius
    hit = np.zeros((gy, gx), dtype=bool)
    if len(allp):
        ci = np.clip((allp[:, 0] / cell_w).astype(int), 0, gx - 1)
        cj = np.clip((allp[:, 1] / cell_h).astype(int), 0, gy - 1)
        hit[cj, ci] = True
    cell_share = float(np.sum(hit & cell_usable)) / max(int(cell_usable.sum()), 1)

    reach: dict[str, float] = {}
    if len(allp):
        du, dv = allp[:, 0] - camera.cx, allp[:, 1] - camera.cy
        ang = np.arctan2(dv, du)
        dist = np.hypot(du, dv)
        ratio = np.array([dist[k] / _extent_px(camera, float(ang[k])) for k in range(len(allp))])
        sector = np.round(ang / (math.pi / 4)).astype(int) % 8
    for s, name in enumerate(_SECTOR_NAMES):
        sel = sector == s if len(allp) else np.zeros(0, dtype=bool)
        reach[name] = float(min(ratio[sel].max(), 1.0)) if np.any(sel) else 0.0

    warnings = []
    if hull_share < min_hull_share:
        warnings.append(
            f"the boards cover only {hull_share:.0%} of the usable image; show the board in more places, close to the edges"
        )
    if cell_share < min_cell_share:
        warnings.append(f"corners fall in only {cell_share:.0%} of the image's {gx}x{gy} grid cells")
    short = [name for name, r in reach.items() if r < min_reach]
    if short:
        warnings.append(
            "no corners near the edge of the usable image to the " + ", ".join(short) + "; distortion there is extrapolated"
        )
    return Coverage(hull_share, cell_share, reach, tuple(warnings))


# --------------------------------------------------------------------------- undistortion


@dataclass(frozen=True, eq=False)
class UndistortionMaps:
    """Remap tables from an undistorted (pinhole) image to the source image.

    Attributes
    ----------
    map_x, map_y
        ``float32`` source pixel coordinates for every output pixel (``-1``
        where invalid, so ``cv2.remap`` with a constant border gives black).
    valid
        True where the output pixel's ray is inside the valid field and lands in the source image.
    matrix
        The 3×3 camera matrix of the undistorted image.
    """

    map_x: NDArray[np.float32]
    map_y: NDArray[np.float32]
    valid: NDArray[np.bool_]
    matrix: FloatArray


def undistortion_maps(
    camera: AnyCamera,
    new_matrix: ArrayLike | None = None,
    size: tuple[int, int] | None = None,
) -> UndistortionMaps:
    """Build remap tables that undistort ``camera``'s images, masking beyond the valid field.

    Built from the forward model (undistorted ray → distorted pixel), which
    needs no inversion; OpenCV's ``initUndistortRectifyMap`` would happily
    follow the polynomial past its fold and paint the wrong pixels there.

    Parameters
    ----------
    camera
        The lens.
    new_matrix
        Camera matrix of the undistorted image; default the lens's own K.
    size
        ``(width, height)`` of the undistorted image; default the lens's.

    Returns
    -------
    UndistortionMaps
    """
    k_new = camera.matrix() if new_matrix is None else np.asarray(new_matrix, dtype=np.float64).reshape(3, 3)
    width, height = (camera.width, camera.height) if size is None else (int(size[0]), int(size[1]))
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x = (u - k_new[0, 2]) / k_new[0, 0]
    y = (v - k_new[1, 2]) / k_new[1, 1]
    xd, yd, valid = distort_points(x, y, camera)
    su = camera.fx * xd + camera.cx
    sv = camera.fy * yd + camera.cy
    valid &= (su > -0.5) & (su < camera.width - 0.5) & (sv > -0.5) & (sv < camera.height - 0.5)
    map_x = np.where(valid, su, -1.0).astype(np.float32)
    map_y = np.where(valid, sv, -1.0).astype(np.float32)
    return UndistortionMaps(map_x, map_y, valid, k_new)


def undistort_image(image: NDArray[_PixelT], maps: UndistortionMaps) -> NDArray[_PixelT]:
    """Undistort ``image`` with ``maps``; pixels outside the valid field are black (0)."""
    # remap keeps the image's type: np.asarray only narrows OpenCV's MatLike (no copy).
    out = np.asarray(
        cv2.remap(image, maps.map_x, maps.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0), dtype=image.dtype
    )
    out[~maps.valid] = 0
    return out
