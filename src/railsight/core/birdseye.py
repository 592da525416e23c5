"""Bird's-eye (top-down) views of the track from one forward cab photo.

A forward photo of straight track sees the rail-top plane through a
homography.  Here that homography comes from the two ego rails alone plus a
pinhole camera:

* the image lines of the two rails' running edges meet in the vanishing point
  of the track direction ``d``;
* the camera is assumed to have **no roll relative to the track plane** (its
  image x axis lies in that plane), so the plane's normal is ``d × x``;
* the rails' known gauge (running-edge distance, 1435 mm for standard gauge)
  fixes the camera's height above the rail tops, hence the metric scale
  across the track;
* the focal length ``f`` (pixels) is the one thing the rails do not fix: it
  scales distances *along* the track (to first order ``Y ∝ f``) and leaves
  the scale across the track, hence the gauge, unchanged.  Give it from the
  camera, or fix it with :func:`focal_from_spacing` from features of known
  spacing along the track (sleepers, fastenings).

The plane is the rail-top (running-surface) plane, where the gauge is
defined; ballast and sleepers lie ~0.15–0.2 m below it and show slightly
displaced, as in any ortho on a surface model of the rail tops.  Lens
distortion is ignored: undistort the photo first if the camera has any.

Ground frame: ``X`` across the track (right positive), ``Y`` along it
(forward), origin at the camera's foot on the rail-top plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

FloatArray = NDArray[np.float64]

STANDARD_GAUGE_M = 1.435


@dataclass(frozen=True)
class GroundModel:
    """The rail-top plane seen by a pinhole camera.

    Attributes
    ----------
    K
        3×3 camera matrix.
    ground_to_image
        3×3 homography from ground ``(X, Y, 1)`` (metres) to image pixels.
    height_m
        Camera height above the rail-top plane (from the gauge).
    vanishing_point
        Image point where the rails meet (pixels).
    x_rails_m
        ``(X_left, X_right)`` of the two running edges (their difference is the gauge).
    """

    K: FloatArray
    ground_to_image: FloatArray
    height_m: float
    vanishing_point: FloatArray
    x_rails_m: tuple[float, float]

    def image_to_ground(self, uv: FloatArray) -> FloatArray:
        """Ground ``(X, Y)`` in metres of image points ``(N, 2)``."""
        H = np.asarray(np.linalg.inv(self.ground_to_image), dtype=np.float64)
        return _apply(H, np.asarray(uv, dtype=np.float64))

    def ground_to_image_pts(self, xy: FloatArray) -> FloatArray:
        """Image pixels of ground points ``(N, 2)`` (metres)."""
        return _apply(self.ground_to_image, np.asarray(xy, dtype=np.float64))


@dataclass(frozen=True)
class BirdseyeParams:
    """What bird's-eye view to render.

    Attributes
    ----------
    gsd_m
        Ground sample distance of the view (metres per pixel).
    x_half_width_m
        Half width of the view across the track, about the track centre.
    y_near_m, y_far_m
        Range along the track from the camera's foot (metres).
    max_across_footprint_m, max_along_footprint_m
        A view pixel is no-data (alpha 0) where one photo pixel covers more
        than this on the ground across / along the track: too far ahead to be
        sharp.  The along-track footprint grows with the square of the
        distance, the across-track one linearly.
    photo_resolution_px
        Photo pixels per resolved detail: 1 for a sharp photo, more for an
        upscaled or heavily compressed one (a "4K" frame blown up from video
        with 8×8-pixel JPEG blocks resolves ~4 px); multiplies the footprint.
    bearing_deg
        Azimuth (clockwise from north) of the track's forward direction in the
        north-up view: 0 runs the track up the columns; any other value tests
        a detector off the raster's axes.
    """

    gsd_m: float = 0.005
    x_half_width_m: float = 2.5
    y_near_m: float = 0.0
    y_far_m: float = 40.0
    max_across_footprint_m: float = 0.02
    max_along_footprint_m: float = 0.08
    photo_resolution_px: float = 1.0
    bearing_deg: float = 0.0


def _apply(H: FloatArray, pts: FloatArray) -> FloatArray:
    p = np.column_stack([pts, np.ones(len(pts))]) @ H.T
    return p[:, :2] / p[:, 2:3]


def fit_image_line(points: FloatArray) -> FloatArray:
    """Homogeneous image line ``(a, b, c)``, ``a u + b v + c = 0``, through points ``(N, 2)`` (total least squares)."""
    # SVD in float64 rather than cv2.fitLine, whose float32 costs ~1e-6 of a line's offset
    pts = np.asarray(points, dtype=np.float64)
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c)
    a, b = vt[1]  # the normal: the direction of least spread
    return np.array([a, b, -(a * c[0] + b * c[1])])


def camera_matrix(focal_px: float, image_size: tuple[int, int], principal_point: tuple[float, float] | None = None) -> FloatArray:
    """Pinhole ``K`` of square pixels; the principal point defaults to the image centre.

    ``image_size`` is ``(width, height)``.
    """
    w, h = image_size
    cx, cy = principal_point if principal_point is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    return np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])


def ground_model(
    left_edge: FloatArray,
    right_edge: FloatArray,
    image_size: tuple[int, int],
    focal_px: float,
    gauge_m: float = STANDARD_GAUGE_M,
    principal_point: tuple[float, float] | None = None,
) -> GroundModel:
    """The rail-top plane from image points on the two ego rails' running edges.

    Parameters
    ----------
    left_edge, right_edge
        ``(N, 2)`` image points (pixels, ``u`` right, ``v`` down) on the running
        edge of the left and right rail of a straight stretch, ``N ≥ 2``.
    image_size
        ``(width, height)`` of the photo.
    focal_px
        Focal length in pixels: fixes the along-track scale only (see the module).
    gauge_m
        Running-edge distance of the track.
    principal_point
        ``(cx, cy)``; default the image centre.

    Returns
    -------
    GroundModel
        The plane, with ``ground_to_image = K [x̂ d h·n]``.

    Raises
    ------
    ValueError
        The two lines do not meet ahead of the camera (not a rail pair seen from the cab).
    """
    K = camera_matrix(focal_px, image_size, principal_point)
    lines = [fit_image_line(left_edge), fit_image_line(right_edge)]
    v = np.cross(lines[0], lines[1])
    if abs(v[2]) < 1e-12:
        raise ValueError("the rail lines are parallel in the image: no vanishing point")
    v = v / v[2]
    d = np.linalg.solve(K, v)
    d /= np.linalg.norm(d)
    if d[2] <= 0:
        raise ValueError("the rails' vanishing point lies behind the camera")
    # No roll: the camera's x axis lies in the plane, so the normal (pointing
    # from the camera down to the plane, +y in camera axes) is d × x.
    n = np.cross(d, [1.0, 0.0, 0.0])
    n /= np.linalg.norm(n)
    if n[1] < 0:
        n = -n
    x_axis = np.cross(d, -n)  # right-handed X (right), Y = d (forward), Z = -n (up)
    x_axis /= np.linalg.norm(x_axis)
    Kinv = np.linalg.inv(K)

    def x_on_plane(line: FloatArray, pts: FloatArray) -> float:
        # The points' centroid, dropped onto the line, cast onto the plane at
        # unit height; the rail is parallel to d, so its X is the same all along it.
        a, b, c = line
        q = np.mean(np.asarray(pts, dtype=np.float64), axis=0)
        s = (a * q[0] + b * q[1] + c) / (a * a + b * b)
        r = Kinv @ np.array([q[0] - a * s, q[1] - b * s, 1.0])
        P = r / float(n @ r)
        return float(x_axis @ P)

    xl, xr = x_on_plane(lines[0], left_edge), x_on_plane(lines[1], right_edge)
    if xr <= xl:
        raise ValueError("the 'left' rail lies right of the 'right' one")
    height = gauge_m / (xr - xl)
    H = K @ np.column_stack([x_axis, d, height * n])
    return GroundModel(K, H, height, v[:2], (xl * height, xr * height))


def focal_from_spacing(
    left_edge: FloatArray,
    right_edge: FloatArray,
    image_size: tuple[int, int],
    features_uv: FloatArray,
    spacing_m: float,
    gauge_m: float = STANDARD_GAUGE_M,
    principal_point: tuple[float, float] | None = None,
    focal_range_px: tuple[float, float] | None = None,
) -> float:
    """Focal length (pixels) at which evenly spaced features along the track come out ``spacing_m`` apart.

    ``features_uv`` are image points ``(N, 2)``, ``N ≥ 3``, on consecutive features
    (e.g. sleepers, on the track centre), in order.  The mean spacing of their
    along-track positions (least-squares slope against their index) is set to
    ``spacing_m`` by a 1-D root search over ``f``.

    Raises
    ------
    ValueError
        No focal length in ``focal_range_px`` (default 0.2–10 image widths) gives that spacing.
    """
    feats = np.asarray(features_uv, dtype=np.float64)
    if len(feats) < 3:
        raise ValueError("need at least 3 features to measure a spacing")
    idx = np.arange(len(feats), dtype=np.float64)
    w = float(image_size[0])
    lo, hi = focal_range_px if focal_range_px is not None else (0.2 * w, 10.0 * w)

    def err(f: float) -> float:
        m = ground_model(left_edge, right_edge, image_size, f, gauge_m, principal_point)
        y = m.image_to_ground(feats)[:, 1]
        return abs(float(np.polyfit(idx, y, 1)[0])) - spacing_m

    e_lo, e_hi = err(lo), err(hi)
    if e_lo * e_hi > 0:
        raise ValueError(f"no focal length in {lo:.0f}-{hi:.0f} px gives a spacing of {spacing_m} m")
    return float(brentq(err, lo, hi, xtol=1e-3))


def _rotation(bearing_deg: float) -> FloatArray:
    """Ground ``(X, Y)`` → world ``(E, N)``: the track's forward ``Y`` points to azimuth ``bearing_deg`` (clockwise from north)."""
    t = np.radians(bearing_deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def view_transform(model: GroundModel, params: BirdseyeParams) -> tuple[FloatArray, FloatArray, tuple[int, int], tuple[float, float]]:
    """Pixel grid of the (north-up) view.

    Returns
    -------
    to_photo, to_ground, size, origin
        Homographies view pixel → photo pixel and view pixel → ground ``(X, Y)``
        (pixel centres at ``col + 0.5, row + 0.5``), ``(width, height)``, and the
        world ``(E, N)`` of the top-left pixel corner.  The grid is the
        bounding box of the ground rectangle (track centre ± ``x_half_width_m``,
        ``y_near_m``–``y_far_m``) turned to ``bearing_deg``.
    """
    g = params.gsd_m
    xc = 0.5 * (model.x_rails_m[0] + model.x_rails_m[1])
    hw = params.x_half_width_m
    corners = np.array([[xc - hw, params.y_near_m, 1], [xc + hw, params.y_near_m, 1],
                        [xc - hw, params.y_far_m, 1], [xc + hw, params.y_far_m, 1]]).T
    R = _rotation(params.bearing_deg)
    en = (R @ corners)[:2]
    e0, n_top = float(en[0].min()), float(en[1].max())
    width = int(np.ceil((en[0].max() - e0) / g - 1e-6))
    height = int(np.ceil((n_top - en[1].min()) / g - 1e-6))
    A = np.array([[g, 0.0, e0 + 0.5 * g], [0.0, -g, n_top - 0.5 * g], [0.0, 0.0, 1.0]])  # view pixel → world
    to_ground = np.linalg.inv(R) @ A
    return model.ground_to_image @ to_ground, to_ground, (width, height), (e0, n_top)


def birdseye(
    image: NDArray[np.uint8],
    model: GroundModel,
    params: BirdseyeParams,
    invalid: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.uint8], tuple[float, float]]:
    """Warp a forward photo to a top-down, north-up RGBA view of the rail-top plane.

    Parameters
    ----------
    image
        ``(H, W, 3)`` photo (any channel order; kept as given).
    model
        From :func:`ground_model`.
    params
        Grid, bearing and the sharpness limits.
    invalid
        Optional ``(H, W)`` mask of photo pixels to leave out (a burnt-in
        caption, the cab's own bonnet).

    Returns
    -------
    view, origin
        ``(h, w, 4)`` uint8 view whose alpha is 0 outside the photo, on
        ``invalid`` pixels, outside the ground rectangle, behind the camera and
        where the photo is too coarse (see :class:`BirdseyeParams`); ``origin``
        is the world ``(E, N)`` of the view's top-left pixel corner, where world
        is the ground frame turned to ``bearing_deg`` (at 0: ``E = X``, ``N = Y``).
    """
    M, to_ground, (w, h), origin = view_transform(model, params)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    rgb = cv2.warpPerspective(image, M, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    valid_src: NDArray[np.uint8] = np.full(image.shape[:2], 255, np.uint8)
    if invalid is not None:
        valid_src[invalid] = 0
    # erode by one pixel so the interpolated border (half photo, half black) is no-data too
    valid_src = np.asarray(cv2.erode(valid_src, np.ones((3, 3), np.uint8)), dtype=np.uint8)
    valid = cv2.warpPerspective(valid_src, M, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0) > 0
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    X = to_ground[0, 0] * cols + to_ground[0, 1] * rows + to_ground[0, 2]
    Y = to_ground[1, 0] * cols + to_ground[1, 1] * rows + to_ground[1, 2]
    xc = 0.5 * (model.x_rails_m[0] + model.x_rails_m[1])
    valid &= (np.abs(X - xc) <= params.x_half_width_m) & (Y >= params.y_near_m) & (Y <= params.y_far_m)
    valid &= _sharp_enough(model.ground_to_image, X, Y, params)
    view = np.dstack([rgb, np.where(valid, 255, 0).astype(np.uint8)])
    view[~valid, :3] = 0
    return view, origin


def _sharp_enough(H: FloatArray, X: FloatArray, Y: FloatArray, params: BirdseyeParams) -> NDArray[np.bool_]:
    """Where one photo pixel covers at most the allowed ground footprint across / along the track (and lies ahead)."""
    p = [H[i, 0] * X + H[i, 1] * Y + H[i, 2] for i in range(3)]
    ahead = p[2] > 0

    def photo_px_per_m(j: int) -> FloatArray:
        # Jacobian of (u, v) = (p0/p2, p1/p2) with respect to ground X (j = 0) or Y (j = 1)
        du = (H[0, j] * p[2] - p[0] * H[2, j]) / p[2] ** 2
        dv = (H[1, j] * p[2] - p[1] * H[2, j]) / p[2] ** 2
        return np.hypot(du, dv)

    k = params.photo_resolution_px
    with np.errstate(divide="ignore", invalid="ignore"):
        across = k / photo_px_per_m(0)  # ground metres per resolved photo detail, across the track
        along = k / photo_px_per_m(1)
    return ahead & (across <= params.max_across_footprint_m) & (along <= params.max_along_footprint_m)
