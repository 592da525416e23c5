"""Simulated calibration photos: a chessboard seen through the campaign's lens.

Each pixel is ray-cast through the *same* :class:`~railsight.core.lens.CameraModel`
the video uses (:func:`~railsight.core.lens.pixel_rays`), so calibrating on
these photos must give back that model.  The board plane maps undistorted
normalised image coordinates to board coordinates by a homography, so the
expensive part — undistorting every pixel — is done once per lens
(:func:`_undistorted_grid`, cached) and every view costs only a few array
operations per sub-sample.

Rendering: ``supersample × supersample`` samples per pixel (box filter),
a white paper margin around the squares, a smooth random background, mild
vignetting and illumination gradient, a slight optical blur and Gaussian
sensor noise.  Pixels outside the lens's valid field (beyond the fold of the
distortion polynomial, see DESIGN.md) are black: the model is never
extrapolated there.

Poses: a few boards near the centre at 0.3–0.5 m filling much of the frame,
the others placed around the edge of the valid field (including its
corners, where the circle of the valid field meets the top and bottom of
the frame); all tilted up to ±40° about both board axes and rolled up to
±25°.  Every pose is checked so that all squares lie inside the frame and
the valid field (so a detector can find every inner corner).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.lens import PAPER_HERO5, CameraModel, pixel_rays, project_camera_points, valid_field
from railsight.errors import ParameterError

__all__ = ["BoardSpec", "ChessboardSet", "render_chessboards", "render_view", "sample_poses"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BoardSpec:
    """A printed chessboard.

    Attributes
    ----------
    cols, rows
        Inner corners along the board's x (long) and y axes (OpenCV's pattern size ``(cols, rows)``).
    square_m
        Square size in metres.
    margin_m
        White paper margin around the outer squares, in metres.
    """

    cols: int = 9
    rows: int = 6
    square_m: float = 0.030
    margin_m: float = 0.030

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3 or not self.square_m > 0 or self.margin_m < 0:
            raise ParameterError(f"impossible chessboard {self.cols}x{self.rows}, square {self.square_m} m")

    @property
    def size_m(self) -> tuple[float, float]:
        """Paper size (width, height) in metres including the margin."""
        return (
            (self.cols + 1) * self.square_m + 2 * self.margin_m,
            (self.rows + 1) * self.square_m + 2 * self.margin_m,
        )

    def object_points(self) -> FloatArray:
        """Inner corners in board coordinates (metres, z = 0), x fastest — OpenCV's order."""
        j, i = np.mgrid[0 : self.rows, 0 : self.cols]
        return np.column_stack([i.ravel(), j.ravel(), np.zeros(i.size)]) * np.array([self.square_m, self.square_m, 1.0])

    def to_dict(self) -> dict[str, float | int]:
        """``calibration/board.json`` content (DESIGN.md): ``cols``, ``rows``, ``square_mm``."""
        return {"cols": self.cols, "rows": self.rows, "square_mm": round(self.square_m * 1000.0, 6)}


@dataclass
class ChessboardSet:
    """Rendered calibration photos and their truth.

    Attributes
    ----------
    images
        Grey-scale ``uint8`` images, ``(height, width)`` each.
    model
        The lens they were rendered through.
    board
        The board.
    object_points
        ``(N, 3)`` inner corners in board coordinates (metres), OpenCV order.
    rotations
        ``(V, 3, 3)`` board-to-camera rotations: ``X_cam = R X_board + t``.
    rvecs, tvecs
        ``(V, 3)`` the same poses as Rodrigues vectors and translations (metres).
    image_points
        ``(V, N, 2)`` exact projected inner corners (pixels, OpenCV convention).
    """

    images: list[NDArray[np.uint8]]
    model: CameraModel
    board: BoardSpec
    object_points: FloatArray
    rotations: FloatArray
    rvecs: FloatArray
    tvecs: FloatArray
    image_points: FloatArray


@functools.lru_cache(maxsize=2)
def _undistorted_grid(model: CameraModel) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Undistorted normalised ``x, y`` at pixel centres, with a one-pixel border (NaN outside the valid field)."""
    u = np.arange(-1, model.width + 1, dtype=np.float64)
    v = np.arange(-1, model.height + 1, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    x = np.full(uu.shape, np.nan, np.float32)
    y = np.full(uu.shape, np.nan, np.float32)
    # Pixels beyond the fold are invalid anyway: undistort only the others (a third fewer).
    rd = np.hypot((uu - model.cx) / model.fx, (vv - model.cy) / model.fy)
    cand = rd < valid_field(model).distorted_radius
    rays, valid = pixel_rays(uu[cand], vv[cand], model)
    with np.errstate(invalid="ignore", divide="ignore"):
        x[cand] = np.where(valid, rays[:, 0] / rays[:, 2], np.nan)
        y[cand] = np.where(valid, rays[:, 1] / rays[:, 2], np.nan)
    return x, y


def _rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)


def _rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], float)


def _rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], float)


def _look_rotation(d: FloatArray) -> FloatArray:
    """Rotation whose board z axis is the ray ``d`` and board x axis is as close to camera x as possible."""
    z = d / np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _pose_fits(model: CameraModel, board: BoardSpec, rot: FloatArray, t: FloatArray, margin_px: float) -> bool:
    """All squares inside the frame and the valid field, corners far enough apart to detect."""
    s = board.square_m
    x0, x1 = -s, board.cols * s
    y0, y1 = -s, board.rows * s
    k = np.linspace(0.0, 1.0, 12)
    outline = np.concatenate([
        np.column_stack([x0 + (x1 - x0) * k, np.full(k.size, y0)]),
        np.column_stack([x0 + (x1 - x0) * k, np.full(k.size, y1)]),
        np.column_stack([np.full(k.size, x0), y0 + (y1 - y0) * k]),
        np.column_stack([np.full(k.size, x1), y0 + (y1 - y0) * k]),
    ])
    pts = np.column_stack([outline, np.zeros(len(outline))])
    cam = pts @ rot.T + t
    uv, valid = project_camera_points(cam, model)
    if not valid.all():
        return False
    u, v = uv[:, 0], uv[:, 1]
    if u.min() < margin_px or v.min() < margin_px or u.max() > model.width - 1 - margin_px or v.max() > model.height - 1 - margin_px:
        return False
    # Stay clear of the fold: the distorted radius is flat there, so use a margin in it.
    field = valid_field(model)
    rd = np.hypot((u - model.cx) / model.fx, (v - model.cy) / model.fy)
    if rd.max() > 0.96 * field.distorted_radius:
        return False
    corners, _ = project_camera_points(board.object_points() @ rot.T + t, model)
    g = corners.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=-1).min(), np.linalg.norm(np.diff(g, axis=1), axis=-1).min())
    return bool(spacing >= 14.0)


def _field_extent(model: CameraModel, theta: float) -> float:
    """Distorted normalised radius, in direction ``theta``, to the edge of frame ∩ valid field."""
    c, s = math.cos(theta), math.sin(theta)
    limits = [valid_field(model).distorted_radius]
    if c > 1e-9:
        limits.append((model.width - 1 - model.cx) / model.fx / c)
    elif c < -1e-9:
        limits.append(model.cx / model.fx / -c)
    if s > 1e-9:
        limits.append((model.height - 1 - model.cy) / model.fy / s)
    elif s < -1e-9:
        limits.append(model.cy / model.fy / -s)
    return min(limits)


def sample_poses(
    model: CameraModel,
    board: BoardSpec,
    n_views: int,
    rng: np.random.Generator,
    max_tilt_deg: float = 40.0,
    distance_m: tuple[float, float] = (0.3, 1.2),
) -> tuple[FloatArray, FloatArray]:
    """Draw board poses that cover the valid field (see the module docstring).

    Returns
    -------
    rotations, translations
        ``(V, 3, 3)`` and ``(V, 3)``, board to camera.
    """
    n_center = max(3, n_views // 5)
    cb = np.array([(board.cols - 1) * board.square_m / 2, (board.rows - 1) * board.square_m / 2, 0.0])
    tilt = math.radians(max_tilt_deg)
    rots: list[FloatArray] = []
    ts: list[FloatArray] = []
    phase = rng.uniform(0, 2 * math.pi)
    for i in range(n_views):
        if i < n_center:
            theta, frac = rng.uniform(0, 2 * math.pi), rng.uniform(0.0, 0.15)
            dist = (distance_m[0], min(distance_m[1], distance_m[0] + 0.25))
        else:
            theta = phase + 2 * math.pi * (i - n_center) / (n_views - n_center) + rng.uniform(-0.15, 0.15)
            frac = rng.uniform(0.55, 0.8)
            dist = distance_m
        for attempt in range(400):
            if attempt and attempt % 100 == 0:
                frac *= 0.85  # could not fit out there: come a little closer to the centre
            r = frac * _field_extent(model, theta)
            u = model.cx + model.fx * r * math.cos(theta)
            v = model.cy + model.fy * r * math.sin(theta)
            d, ok = pixel_rays(np.array([u]), np.array([v]), model)
            if not ok[0]:
                continue
            # Sample tilts and roll; bias distance small so boards fill the frame.
            rot = (
                _look_rotation(d[0])
                @ _rot_x(rng.uniform(-tilt, tilt))
                @ _rot_y(rng.uniform(-tilt, tilt))
                @ _rot_z(math.radians(rng.uniform(-25, 25)))
            )
            depth = dist[0] + (dist[1] - dist[0]) * rng.uniform() ** 1.5
            t = depth * d[0] - rot @ cb
            if _pose_fits(model, board, rot, t, margin_px=4.0):
                rots.append(rot)
                ts.append(t)
                break
        else:
            raise ParameterError(
                f"cannot place a {board.cols}x{board.rows} board of {board.square_m * 1000:.0f} mm squares "
                f"in the valid field of a {model.width}x{model.height} camera",
                "use a smaller board or a wider distance range",
            )
    return np.array(rots), np.array(ts)


def _background(model: CameraModel, rng: np.random.Generator) -> NDArray[np.float32]:
    """Smooth random texture (a wall or desk) in grey levels."""
    w, h = model.width, model.height
    out = np.zeros((h, w), np.float32)
    for cells, amp in ((8, 40.0), (40, 15.0), (160, 6.0)):
        small = rng.standard_normal((max(2, cells * h // w), cells)).astype(np.float32)
        out += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return 120.0 + out


def render_view(
    model: CameraModel,
    board: BoardSpec,
    rot: FloatArray,
    t: FloatArray,
    rng: np.random.Generator,
    supersample: int = 3,
    noise_sigma: float = 2.0,
    blur_sigma_px: float = 0.6,
) -> NDArray[np.uint8]:
    """Render one chessboard photo by ray casting every sub-sample through the lens.

    Parameters
    ----------
    model
        The lens.
    board
        The board.
    rot, t
        Board-to-camera pose (``X_cam = rot X_board + t``, metres).
    rng
        Random generator (background, lighting, noise).
    supersample
        Sub-samples per pixel along each axis (box-filter anti-aliasing).
    noise_sigma
        Sensor noise σ in grey levels.
    blur_sigma_px
        Optical blur σ in pixels (0: none).

    Returns
    -------
    ndarray
        ``(height, width)`` ``uint8`` image; black outside the valid field.
    """
    if supersample < 1:
        raise ParameterError(f"supersample {supersample} must be >= 1")
    gx, gy = _undistorted_grid(model)
    w, h = model.width, model.height
    hom = np.column_stack([rot[:, 0], rot[:, 1], t])  # board (a, b, 1) -> camera ray (λx, λy, λ)
    hi = np.linalg.inv(hom).astype(np.float32)
    sq = np.float32(board.square_m)
    pw, ph = board.size_m
    a_lo = b_lo = -board.square_m - board.margin_m
    a_sq_hi, b_sq_hi = board.cols * board.square_m, board.rows * board.square_m
    white = np.float32(rng.uniform(200, 235))
    black = np.float32(rng.uniform(20, 40))
    ga, gb = (np.float32(g) for g in rng.uniform(-0.12, 0.12, 2))  # illumination gradient across the paper
    bg = _background(model, rng)

    def shade(x: NDArray[np.float32], y: NDArray[np.float32], bgv: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """Radiance and a label (0 outside the field, 1 background, 2 paper, 3 dark square) per sample."""
        with np.errstate(invalid="ignore", divide="ignore"):
            wgt = hi[2, 0] * x + hi[2, 1] * y + hi[2, 2]
            a = (hi[0, 0] * x + hi[0, 1] * y + hi[0, 2]) / wgt
            b = (hi[1, 0] * x + hi[1, 1] * y + hi[1, 2]) / wgt
            on_paper = (wgt > 0) & (a >= a_lo) & (a <= a_lo + pw) & (b >= b_lo) & (b <= b_lo + ph)
            in_squares = on_paper & (a >= -sq) & (a < a_sq_hi) & (b >= -sq) & (b < b_sq_hi)
            dark = in_squares & (np.mod(np.floor(a / sq) + np.floor(b / sq), 2.0) == 0.0)
        light = white * (1 + ga * (a / np.float32(pw) - 0.5) + gb * (b / np.float32(ph) - 0.5))
        outside = np.isnan(x)
        val = np.where(on_paper, np.where(dark, black, light), bgv)
        val = np.where(outside, np.float32(0.0), val).astype(np.float32)
        label = np.where(outside, 0, np.where(dark, 3, np.where(on_paper, 2, 1))).astype(np.uint8)
        return val, label

    # One sample at each pixel centre; only pixels whose 3x3 neighbourhood is not of one
    # label (edges of squares, paper and field) are supersampled — the rest are uniform.
    img, label = shade(gx[1:-1, 1:-1], gy[1:-1, 1:-1], bg)
    if supersample > 1:
        kernel = np.ones((3, 3), np.uint8)
        edge = cv2.dilate(label, kernel) != cv2.erode(label, kernel)
        vi, ui = np.nonzero(edge)
        bge = bg[vi, ui]
        acc = np.zeros(vi.size, np.float32)
        offs = [(k + 0.5) / supersample - 0.5 for k in range(supersample)]
        for oy in offs:
            iy = math.floor(oy)
            fy = np.float32(oy - iy)
            r0 = vi + 1 + iy
            for ox in offs:
                ix = math.floor(ox)
                fx = np.float32(ox - ix)
                c0 = ui + 1 + ix
                # Bilinear interpolation of the (smooth) undistortion map between pixel centres.
                x = (1 - fy) * ((1 - fx) * gx[r0, c0] + fx * gx[r0, c0 + 1]) + fy * ((1 - fx) * gx[r0 + 1, c0] + fx * gx[r0 + 1, c0 + 1])
                y = (1 - fy) * ((1 - fx) * gy[r0, c0] + fx * gy[r0, c0 + 1]) + fy * ((1 - fx) * gy[r0 + 1, c0] + fx * gy[r0 + 1, c0 + 1])
                acc += shade(np.asarray(x, dtype=np.float32), np.asarray(y, dtype=np.float32), bge)[0]  # float32 already: no copy
        img[vi, ui] = acc / np.float32(supersample * supersample)
    # Mild vignetting: real wide lenses darken towards the corners.
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((uu - model.cx) / model.fx) ** 2 + ((vv - model.cy) / model.fy) ** 2
    img *= 1.0 - 0.25 * r2
    if blur_sigma_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_sigma_px), dtype=np.float32)
    if noise_sigma > 0:
        img += rng.standard_normal(img.shape).astype(np.float32) * np.float32(noise_sigma)
    # Outside the valid field stays exactly black (no sensor noise): it is not part of the image.
    img[label == 0] = 0.0
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_chessboards(
    model: CameraModel = PAPER_HERO5,
    n_views: int = 22,
    board: BoardSpec | None = None,
    seed: int = 0,
    supersample: int = 3,
    noise_sigma: float = 2.0,
) -> ChessboardSet:
    """Render a calibration set of chessboard photos through ``model``.

    Parameters
    ----------
    model
        The lens (default: the paper's GoPro HERO5 at 1920×1080).
    n_views
        Number of photos (at least 20 for a well-posed calibration; default 22).
    board
        The board (default 9×6 inner corners, 30 mm squares, 30 mm margin).
    seed
        Random seed; the same seed gives the same images and truth.
    supersample
        Sub-samples per pixel along each axis.
    noise_sigma
        Sensor noise σ in grey levels.

    Returns
    -------
    ChessboardSet
        Images and truth (poses, object points, exact image corners).
    """
    if n_views < 1:
        raise ParameterError(f"n_views {n_views} must be >= 1")
    board = board or BoardSpec()
    rng = np.random.default_rng(seed)
    rots, ts = sample_poses(model, board, n_views, rng)
    obj = board.object_points()
    images: list[NDArray[np.uint8]] = []
    uvs: list[FloatArray] = []
    rvecs: list[FloatArray] = []
    for rot, t in zip(rots, ts, strict=True):
        images.append(render_view(model, board, rot, t, rng, supersample=supersample, noise_sigma=noise_sigma))
        uv, _ = project_camera_points(obj @ rot.T + t, model)
        uvs.append(uv)
        rvecs.append(cv2.Rodrigues(rot)[0].ravel())
    return ChessboardSet(images, model, board, obj, rots, np.array(rvecs), ts, np.array(uvs))
