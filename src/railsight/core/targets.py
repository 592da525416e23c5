"""Automatic detection of ground-control targets (ArUco markers) in images.

Pure functions on arrays.  A detection's centre is the intersection of the
marker's two diagonals: for a flat square seen in perspective that is the
image of the square's centre exactly (a projective map keeps lines and their
intersections), whereas the mean of the four corners is biased towards the
nearer side.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.errors import ParameterError

__all__ = ["TargetDetection", "aruco_dictionary", "detect_aruco", "diagonal_intersection"]


@dataclass(frozen=True)
class TargetDetection:
    """One marker seen in one image.

    Attributes
    ----------
    id
        Marker id (the GCP id in gcps.csv).
    corners
        ``(4, 2)`` sub-pixel corners in OpenCV's order (clockwise from top-left of the marker).
    center
        Image of the marker centre (diagonal intersection), pixels.
    side_px
        Mean side length in the image (pixels), a size/quality measure.
    """

    id: int
    corners: NDArray[np.float64]
    center: NDArray[np.float64]
    side_px: float


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The OpenCV predefined dictionary called ``name`` (e.g. ``DICT_4X4_50``).

    Raises
    ------
    ParameterError
        If OpenCV has no dictionary of that name.
    """
    code = getattr(cv2.aruco, str(name).upper(), None)
    if not isinstance(code, int) or not str(name).upper().startswith("DICT_"):
        raise ParameterError(f"unknown ArUco dictionary {name!r}", hint="use an OpenCV name such as DICT_4X4_50")
    return cv2.aruco.getPredefinedDictionary(code)


def diagonal_intersection(corners: NDArray[np.float64]) -> NDArray[np.float64]:
    """Intersection of the diagonals 0–2 and 1–3 of a quadrilateral (falls back to the corner mean)."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    p0, p1, p2, p3 = (np.array([x, y, 1.0]) for x, y in c)
    x = np.cross(np.cross(p0, p2), np.cross(p1, p3))
    if abs(x[2]) < 1e-12:
        return c.mean(axis=0)
    return x[:2] / x[2]


def _detect_refined(gray: NDArray[np.uint8], dictionary: Any, params: Any) -> tuple[list[Any], Any]:
    """Markers with contour-refined corners.

    OpenCV 5.1's contour refinement fails an assertion for a marker whose side
    has too few contour points (a clipped or tiny one), losing the whole image:
    then each marker is refined on its own crop, and one that still fails keeps
    the detector's corners.
    """
    try:
        corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(gray)
        return list(corners), ids
    except cv2.error:
        pass
    plain = cv2.aruco.DetectorParameters()
    plain.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, plain).detectMarkers(gray)
    if ids is None:
        return [], None
    h, w = gray.shape
    refined_all = []
    for quad, mid in zip(corners, ids.reshape(-1)):
        c = np.asarray(quad, dtype=np.float32).reshape(4, 2)
        side = float(np.max(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
        x0, y0 = (np.floor(c.min(axis=0) - side)).astype(int).clip(0)
        x1, y1 = np.ceil(c.max(axis=0) + side).astype(int)
        crop = np.ascontiguousarray(gray[y0 : min(y1, h), x0 : min(x1, w)])
        best = c
        try:
            cc, ci, _ = cv2.aruco.ArucoDetector(dictionary, params).detectMarkers(crop)
            if ci is not None:
                hit = [q for q, i in zip(cc, ci.reshape(-1)) if int(i) == int(mid)]
                if len(hit) == 1:
                    best = np.asarray(hit[0], dtype=np.float32).reshape(4, 2) + np.asarray([x0, y0], dtype=np.float32)
        except cv2.error:
            pass
        refined_all.append(best.reshape(1, 4, 2))
    return refined_all, ids


def detect_aruco(
    gray: NDArray[np.uint8],
    dictionary: str = "DICT_4X4_50",
    mask: NDArray[np.bool_] | None = None,
    min_side_px: float = 12.0,
) -> list[TargetDetection]:
    """Detect ArUco markers in a gray image, corners refined to sub-pixel (OpenCV's contour refinement).

    Parameters
    ----------
    gray
        8-bit gray image.
    dictionary
        OpenCV dictionary name.
    mask
        Optional boolean mask (True = usable); markers with a corner outside are dropped.
    min_side_px
        Markers smaller than this are dropped (their corners are too uncertain).

    Returns
    -------
    list of TargetDetection
        One per marker id; a marker id seen twice in one image is dropped
        (ambiguous).
    """
    if gray.ndim != 2:
        gray = np.asarray(cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    params = cv2.aruco.DetectorParameters()
    # Corners from lines fitted to the marker's outer contour.  cornerSubPix with a
    # window of side/8 (of the mean side) crossed the black border of a ground target
    # foreshortened to a third of its height and was pulled by the inner bits: measured
    # against the simulator's true poses and target positions, per-target biases up to
    # 0.5 px (2-3 cm along the track at 10 m) and 0.86 / 0.76 px RMS in u / v, against
    # 0.37 / 0.11 px with the contour fit (bench matrix seed 2, 18 km/h, camera 2.5 m high).
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    corners, ids = _detect_refined(gray, aruco_dictionary(dictionary), params)
    if ids is None or len(ids) == 0:
        return []
    ids = ids.reshape(-1)
    counts = {int(i): int(np.sum(ids == i)) for i in ids}
    out: list[TargetDetection] = []
    h, w = gray.shape
    for quad, mid in zip(corners, ids):
        if counts[int(mid)] != 1:
            continue
        refined = np.asarray(quad, dtype=np.float32).reshape(4, 2)
        side = float(np.mean(np.linalg.norm(refined - np.roll(refined, -1, axis=0), axis=1)))
        if side < min_side_px:
            continue
        r = refined.astype(np.float64)
        if np.any(r[:, 0] < 0) or np.any(r[:, 1] < 0) or np.any(r[:, 0] > w - 1) or np.any(r[:, 1] > h - 1):
            continue
        if mask is not None:
            xi = np.clip(np.rint(r[:, 0]).astype(int), 0, w - 1)
            yi = np.clip(np.rint(r[:, 1]).astype(int), 0, h - 1)
            if not np.all(mask[yi, xi]):
                continue
        out.append(TargetDetection(int(mid), r, diagonal_intersection(r), side))
    return out
