"""The geometry key frames are matched in: undistortion at match and full size, and the region masks.

One :class:`KeyframeGeometry` per video size, built once from the first
frames (:func:`build_geometry`): the maps that undistort the small match
images and the full-size key frame images, the overlap region masks
(:func:`railsight.core.overlap.region_masks`) and the pinhole matrix of the
undistorted images.  Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core import overlap as ov
from railsight.core.calibration import AnyCamera, UndistortionMaps, undistortion_maps
from railsight.errors import InputError

__all__ = ["GeometryParams", "KeyframeGeometry", "build_geometry", "small_size"]


@dataclass(frozen=True)
class GeometryParams:
    """What shapes the match images and the masks (``keyframes.*`` in railsight.yaml).

    Attributes
    ----------
    match_width
        Width of the match images, pixels.
    black_level
        Grey level below which a pixel of the first frames is outside the picture.
    sky_fraction, ground_top, hood_fraction
        The region masks' fractions (:func:`railsight.core.overlap.region_masks`).
    """

    match_width: int
    black_level: int
    sky_fraction: float
    ground_top: float
    hood_fraction: float


@dataclass(eq=False)
class KeyframeGeometry:
    """Undistortion of one video size at match and full size, and the masks."""

    small_size: tuple[int, int]
    small_maps: UndistortionMaps | None
    full_maps: UndistortionMaps | None
    masks: ov.RegionMasks  # at match size, undistorted
    full_image_mask: NDArray[np.bool_]  # full size, undistorted
    matrix: NDArray[np.float64]  # pinhole K of the undistorted full-size images
    full_fixed: tuple[NDArray[np.int16], NDArray[np.uint16]] | None = None  # full_maps in OpenCV's fixed point

    def undistort_small(self, gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The match image undistorted (``gray`` at :attr:`small_size`; black outside the valid field)."""
        if self.small_maps is None:
            return gray
        out = cv2.remap(gray, self.small_maps.map_x, self.small_maps.map_y, cv2.INTER_LINEAR, borderValue=0)
        return cast(NDArray[np.uint8], out)

    def undistort_full(self, bgr: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The full-size undistorted image (black outside the valid field)."""
        if self.full_fixed is None:
            return bgr
        # Fixed-point maps: remap skips converting float coordinates per call.
        # Pixels outside the field map far outside the frame, so the constant
        # border paints them black without a separate masking pass.
        out = cv2.remap(bgr, self.full_fixed[0], self.full_fixed[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return cast(NDArray[np.uint8], out)


def small_size(width: int, height: int, match_width: int) -> tuple[int, int]:
    """Size of the match images: ``match_width`` wide at most, aspect kept, at least 16 rows."""
    w = min(match_width, width)
    h = max(16, int(round(height * w / width)))
    return w, h


def build_geometry(
    camera: AnyCamera | None, width: int, height: int, cfg: GeometryParams, samples: list[NDArray[np.uint8]]
) -> KeyframeGeometry:
    """Undistortion maps and masks of one video size, from its first frames.

    Parameters
    ----------
    camera
        The lens (scaled to the video when calibrated at another size of the
        same mode); None: the raw frames, with a nominal pinhole matrix.
    width, height
        The video's frame size.
    cfg
        Match size and mask fractions.
    samples
        The first frames' luma at match size (:func:`small_size`), distorted:
        the lit part of them is the picture area.

    Raises
    ------
    InputError
        The camera is for another aspect ratio, or the samples are (nearly) black.
    """
    sw, sh = small_size(width, height, cfg.match_width)
    small: UndistortionMaps | None
    full: UndistortionMaps | None
    lit = ov.content_mask(samples, threshold=cfg.black_level, erode_px=1)  # small, distorted
    if camera is not None:
        if (camera.width, camera.height) != (width, height):
            factor = width / camera.width
            if abs(height - camera.height * factor) > 1.5:
                raise InputError(
                    f"camera.json is for {camera.width}x{camera.height} frames but the video is {width}x{height}",
                    hint="calibrate with photos of the same mode, or give the matching camera.json",
                )
            camera = camera.scaled(factor)
        full = undistortion_maps(camera)
        factor = sw / width
        k_small = full.matrix.copy()
        k_small[0, :] *= factor
        k_small[1, :] *= sh / height
        k_small[0, 2] = (full.matrix[0, 2] + 0.5) * factor - 0.5
        k_small[1, 2] = (full.matrix[1, 2] + 0.5) * (sh / height) - 0.5
        # Maps from the undistorted small image to the distorted small image.
        scaled = camera.scaled(sw / width, sh / height)
        small = undistortion_maps(scaled, new_matrix=k_small, size=(sw, sh))
        valid_small = cv2.remap(lit.astype(np.uint8), small.map_x, small.map_y, cv2.INTER_NEAREST, borderValue=0).astype(bool)
        valid_small &= small.valid
        lit_full = cv2.resize(lit.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
        valid_full = cv2.remap(lit_full, full.map_x, full.map_y, cv2.INTER_NEAREST, borderValue=0).astype(bool) & full.valid
        matrix = full.matrix
    else:
        small = full = None
        valid_small = lit
        valid_full = cv2.resize(lit.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST).astype(bool)
        matrix = np.array([[float(max(width, height)), 0, (width - 1) / 2], [0, float(max(width, height)), (height - 1) / 2], [0, 0, 1]])
    # Shrink the valid image a little more at match size: its edge must not make features.
    kernel = np.ones((5, 5), np.uint8)
    valid_small = cv2.erode(valid_small.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    if valid_small.mean() < 0.05:
        raise InputError(
            "the first frames of the video are (nearly) black: no picture area could be found",
            hint="trim the video's dark start, or lower keyframes.black_level",
        )
    target, offset = valid_small, (0, 0)
    if camera is not None:
        # The candidate's picture on a canvas around the undistorted image: the
        # distorted frame sees past the undistorted rectangle.
        mx, my = sw // 2, sh // 2
        k_canvas = k_small.copy()
        k_canvas[0, 2] += mx
        k_canvas[1, 2] += my
        canvas = undistortion_maps(scaled, new_matrix=k_canvas, size=(sw + 2 * mx, sh + 2 * my))
        target = cv2.remap(lit.astype(np.uint8), canvas.map_x, canvas.map_y, cv2.INTER_NEAREST, borderValue=0).astype(bool)
        target &= canvas.valid
        target = cv2.erode(target.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        offset = (mx, my)
    masks = ov.region_masks(valid_small, cfg.sky_fraction, cfg.ground_top, cfg.hood_fraction, target, offset)
    full_masks = ov.region_masks(valid_full, cfg.sky_fraction, cfg.ground_top, cfg.hood_fraction)
    fixed: tuple[NDArray[np.int16], NDArray[np.uint16]] | None = None
    if full is not None:
        outside = -16.0  # farther than the bilinear footprint: exactly the border colour
        fixed = cast(tuple[NDArray[np.int16], NDArray[np.uint16]], cv2.convertMaps(
            np.where(full.valid, full.map_x, outside).astype(np.float32),
            np.where(full.valid, full.map_y, outside).astype(np.float32),
            cv2.CV_16SC2,
        ))
    return KeyframeGeometry((sw, sh), small, full, masks, full_masks.image, matrix, fixed)
