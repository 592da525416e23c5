"""The Brown–Conrady camera model of OpenCV (k1 k2 k3 p1 p2) and its valid field.

Conventions are OpenCV's: normalised undistorted coordinates ``(x, y)`` map to
normalised distorted coordinates ``(xd, yd)`` by

    xd = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)
    yd = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y

and pixels are ``u = fx xd + cx``, ``v = fy yd + cy`` (pixel centres at integer
coordinates).  A polynomial with negative k3 folds back beyond some radius
(see DESIGN.md, "A trap in the paper's camera"): :func:`valid_field` finds
that radius, and :func:`undistort_normalized` refuses to invert beyond it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Self

import numpy as np
from numpy.typing import ArrayLike, NDArray

from railsight.errors import ParameterError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    """Image size, focal lengths and principal point shared by every lens model.

    Attributes
    ----------
    width, height
        Image size in pixels.
    fx, fy, cx, cy
        Focal lengths and principal point in pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ParameterError(f"camera size {self.width}x{self.height} must be positive")
        if not (self.fx > 0 and self.fy > 0):
            raise ParameterError(f"camera focal lengths fx={self.fx}, fy={self.fy} must be positive")

    def matrix(self) -> FloatArray:
        """Return the 3×3 calibration matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, float | int]:
        """Return the fields as a plain dict (camera.json keys)."""
        return asdict(self)

    def scaled(self, factor: float, factor_y: float | None = None) -> Self:
        """Return the same lens for images resampled by ``factor`` (e.g. 0.5).

        ``factor_y`` scales the rows differently (default: as the columns).
        Pixel centres sit at integer coordinates, so the principal point
        moves by half a pixel on each side of the resampling.
        """
        fy_scale = factor if factor_y is None else factor_y
        return replace(
            self,
            width=int(round(self.width * factor)),
            height=int(round(self.height * fy_scale)),
            fx=self.fx * factor,
            fy=self.fy * fy_scale,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * fy_scale - 0.5,
        )


@dataclass(frozen=True)
class CameraModel(Intrinsics):
    """Intrinsics of a frame camera with OpenCV's 5-coefficient distortion.

    Attributes
    ----------
    width, height, fx, fy, cx, cy
        See :class:`Intrinsics`.
    k1, k2, k3, p1, p2
        Radial and tangential distortion coefficients (OpenCV order is
        ``k1, k2, p1, p2, k3``; see :meth:`dist_coeffs`).
    """

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def dist_coeffs(self) -> FloatArray:
        """Return distortion coefficients in OpenCV order ``(k1, k2, p1, p2, k3)``."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

#: The paper's GoPro HERO5 Black calibration (Table 1), 1920×1080.
PAPER_HERO5 = CameraModel(
    width=1920,
    height=1080,
    fx=1014.40,
    fy=1025.30,
    cx=966.32,
    cy=556.42,
    k1=-0.2485,
    k2=0.0546,
    k3=-0.0889,
    p1=-0.00045,
    p2=-0.00053,
)


@dataclass(frozen=True)
class ValidField:
    """Where the radial polynomial is monotonic (invertible).

    Attributes
    ----------
    undistorted_radius
        Largest undistorted normalised radius ``r = tan(angle)`` that is valid
        (``inf`` when the polynomial never folds back).
    distorted_radius
        The distorted normalised radius at that point: pixels farther than
        this from the principal point (in normalised units) are outside the
        calibrated field.
    half_angle_deg
        The off-axis angle of the limit in degrees.
    """

    undistorted_radius: float
    distorted_radius: float
    half_angle_deg: float


def radial_factor(r2: ArrayLike, model: CameraModel) -> FloatArray:
    """Return ``1 + k1 r² + k2 r⁴ + k3 r⁶`` for squared radii ``r2``."""
    r2 = np.asarray(r2, dtype=np.float64)
    return 1.0 + r2 * (model.k1 + r2 * (model.k2 + r2 * model.k3))


def valid_field(model: CameraModel) -> ValidField:
    """Find the radius up to which the radial distortion is monotonic.

    The distorted radius ``rd(r) = r (1 + k1 r² + k2 r⁴ + k3 r⁶)`` has
    ``drd/dr = 1 + 3 k1 r² + 5 k2 r⁴ + 7 k3 r⁶``; its first positive root in
    ``r²`` is where the model folds back.

    Parameters
    ----------
    model
        The camera model.

    Returns
    -------
    ValidField
        The limit in undistorted and distorted normalised radius and in degrees.
    """
    coeffs = [7.0 * model.k3, 5.0 * model.k2, 3.0 * model.k1, 1.0]
    while coeffs and coeffs[0] == 0.0:
        coeffs.pop(0)
    roots = np.roots(coeffs) if len(coeffs) > 1 else np.array([])
    positive = [float(z.real) for z in roots if abs(z.imag) < 1e-12 and z.real > 0.0]
    if not positive:
        return ValidField(math.inf, math.inf, 90.0)
    r = math.sqrt(min(positive))
    rd = r * float(radial_factor(r * r, model))
    return ValidField(r, rd, math.degrees(math.atan(r)))


def distort_normalized(x: ArrayLike, y: ArrayLike, model: CameraModel) -> tuple[FloatArray, FloatArray]:
    """Apply the distortion to normalised undistorted coordinates."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r2 = x * x + y * y
    radial = radial_factor(r2, model)
    xd = x * radial + 2.0 * model.p1 * x * y + model.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + model.p1 * (r2 + 2.0 * y * y) + 2.0 * model.p2 * x * y
    return xd, yd


def undistort_normalized(
    xd: ArrayLike,
    yd: ArrayLike,
    model: CameraModel,
    iterations: int = 20,
    tolerance: float = 1e-12,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Invert the distortion by Newton's method, only inside the valid field.

    Parameters
    ----------
    xd, yd
        Normalised distorted coordinates.
    model
        The camera model.
    iterations
        Maximum Newton steps.
    tolerance
        Convergence threshold on the residual (normalised units).

    Returns
    -------
    x, y
        Normalised undistorted coordinates (NaN where not valid).
    valid
        True where the point lies inside the valid field and Newton converged.
    """
    xd = np.asarray(xd, dtype=np.float64)
    yd = np.asarray(yd, dtype=np.float64)
    field = valid_field(model)
    inside = np.hypot(xd, yd) < field.distorted_radius
    # Start from the radial-only inverse of a first-order model, clamped into the field.
    x = xd.copy()
    y = yd.copy()
    p1, p2 = model.p1, model.p2
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = radial_factor(r2, model)
        dradial = model.k1 + r2 * (2.0 * model.k2 + 3.0 * r2 * model.k3)  # d(radial)/d(r²)
        fx_ = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy_ = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j21 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j21
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (j22 * fx_ - j12 * fy_) / det
            dy = (j11 * fy_ - j21 * fx_) / det
        x = x - dx
        y = y - dy
        if np.nanmax(np.abs(np.concatenate([dx.ravel(), dy.ravel()])), initial=0.0) < tolerance:
            break
    rx, ry = distort_normalized(x, y, model)
    converged = np.hypot(rx - xd, ry - yd) < 1e-9
    valid = inside & converged & (np.hypot(x, y) < field.undistorted_radius)
    x = np.where(valid, x, np.nan)
    y = np.where(valid, y, np.nan)
    return x, y, valid


def project_camera_points(points_cam: ArrayLike, model: CameraModel) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Project points given in the camera frame (x right, y down, z forward) to pixels.

    Returns
    -------
    uv
        ``(N, 2)`` pixel coordinates (NaN for points behind the camera).
    valid
        True where the point is in front of the camera and inside the valid field.
    """
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = pts[:, 2]
    front = z > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(front, pts[:, 0] / z, np.nan)
        y = np.where(front, pts[:, 1] / z, np.nan)
    xd, yd = distort_normalized(x, y, model)
    uv = np.column_stack([model.fx * xd + model.cx, model.fy * yd + model.cy])
    field = valid_field(model)
    valid = front & (np.hypot(x, y) < field.undistorted_radius)
    return uv, valid


def pixel_rays(u: ArrayLike, v: ArrayLike, model: CameraModel) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Unit ray directions in the camera frame for pixel coordinates ``(u, v)``.

    Returns
    -------
    rays
        ``(..., 3)`` unit vectors (NaN outside the valid field).
    valid
        True where the pixel lies inside the valid field.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    xd = (u - model.cx) / model.fx
    yd = (v - model.cy) / model.fy
    x, y, valid = undistort_normalized(xd, yd, model)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays, valid
