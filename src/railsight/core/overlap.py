"""Overlap of two frames as the paper defines it (section 2.1), on arrays only.

Detect and match feature points between the key frame and a candidate (SIFT
or ORB from OpenCV), estimate the image transformation matrix — a homography,
robustly (RANSAC) — warp the candidate onto the key frame, and take the share
of the key frame's *region* pixels that the warped candidate's valid image
covers.

A homography describes one plane.  For a camera looking forward along the
track that plane is the track bed, so the region (where features are taken and
where coverage is counted) is the lower part of the image: rows below
``ground_top`` (a fraction of the height) inside the valid image, above the
locomotive hood.  The *valid image* is where the picture has content: inside
the lens's calibrated field and not black (a field stop or vignette); see
:func:`content_mask`.

Direction: the homography ``H`` maps key-frame pixels to candidate pixels, so
each region pixel ``x`` of the key frame is covered when ``H x`` lands (in
front, ``w > 0``) inside the candidate's valid image.  This equals warping the
candidate's valid mask onto the key frame with ``H⁻¹``.

Everything here works on the (downscaled, undistorted) gray images the caller
hands in; nothing reads files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import cv2.typing
import numpy as np
from numpy.typing import NDArray

from railsight.errors import ParameterError

FeatureKind = Literal["sift", "orb"]
Mask = NDArray[np.bool_]
Gray = NDArray[np.uint8]

__all__ = [
    "FeatureKind",
    "Features",
    "OverlapResult",
    "RegionMasks",
    "content_mask",
    "coverage_share",
    "detect_features",
    "drop_static",
    "estimate_homography",
    "make_detector",
    "mask_bounds",
    "match_features",
    "overlap",
    "region_masks",
]


# --------------------------------------------------------------------------- masks


def content_mask(samples: list[Gray] | NDArray[np.uint8], threshold: int = 12, erode_px: int = 2) -> Mask:
    """Pixels that carry picture in any of a few sample frames (not the black of a field stop).

    Parameters
    ----------
    samples
        Gray frames of one video (a handful spread over it).
    threshold
        Gray level above which a pixel counts as lit.
    erode_px
        Shrink the lit area by this many pixels (the soft vignette edge and
        compression ringing are not usable picture).

    Returns
    -------
    ndarray of bool
        True where at least one sample is lit, eroded; holes inside are filled
        (a dark object in all samples is still picture).
    """
    stack = np.asarray(samples)
    if stack.ndim == 2:
        stack = stack[None]
    lit = (stack.max(axis=0) > threshold).astype(np.uint8)
    # Fill holes: everything not reachable from the border through unlit pixels is picture.
    h, w = lit.shape
    flood = np.zeros((h + 2, w + 2), np.uint8)
    flood[1:-1, 1:-1] = lit
    cv2.floodFill(flood, None, (0, 0), 2)
    filled = (flood[1:-1, 1:-1] != 2).astype(np.uint8)
    if erode_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1, 2 * erode_px + 1))
        filled = cv2.erode(filled, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return filled.astype(bool)


@dataclass(frozen=True, eq=False)
class RegionMasks:
    """The masks of one image geometry.

    Attributes
    ----------
    valid
        Where the image has picture (inside the calibrated field, not black).
    image
        ``valid`` minus the sky and the hood: what reconstruction may use
        (the mask written beside each key frame).
    region
        ``image`` restricted to the ground rows (below ``ground_top``): where
        features are matched and coverage is counted.
    """

    valid: Mask
    image: Mask
    region: Mask
    target: Mask | None = None
    target_offset: tuple[int, int] = (0, 0)

    @property
    def target_valid(self) -> Mask:
        """Where a candidate has picture, on a canvas that may extend past the image (see :func:`region_masks`)."""
        return self.valid if self.target is None else self.target


def region_masks(
    valid: Mask,
    sky_fraction: float = 0.30,
    ground_top: float = 0.36,
    hood_fraction: float = 0.0,
    target: Mask | None = None,
    target_offset: tuple[int, int] = (0, 0),
) -> RegionMasks:
    """Build the image and overlap-region masks from the valid-image mask.

    Parameters
    ----------
    valid
        Valid-image mask (True where there is picture).
    sky_fraction
        Rows above this fraction of the height are sky (masked for reconstruction).
    ground_top
        Rows above this fraction are not part of the overlap region (the part
        a ground-plane homography does not describe).
    hood_fraction
        Rows in the bottom ``hood_fraction`` of the image show the locomotive (masked everywhere).
    target, target_offset
        Where a candidate frame has picture, on a larger canvas whose pixel
        ``(0, 0)`` is image pixel ``-target_offset`` (x, y).  An undistorted
        wide-angle frame has picture beyond its rectangle (the corners of the
        distorted frame): a key-frame pixel that lands there is still seen by
        the candidate.  Default: ``valid``.

    Raises
    ------
    ParameterError
        If the fractions leave no region.
    """
    h = valid.shape[0]
    if not (0.0 <= sky_fraction < 1.0 and 0.0 <= ground_top < 1.0 and 0.0 <= hood_fraction < 1.0):
        raise ParameterError("mask fractions must lie in [0, 1)")
    bottom = h - int(round(hood_fraction * h))
    rows = np.arange(h)[:, None]
    image = valid & (rows >= int(round(sky_fraction * h))) & (rows < bottom)
    region = image & (rows >= int(round(ground_top * h)))
    if region.sum() < 100:
        raise ParameterError(
            f"the overlap region (rows {ground_top:.2f}..{1 - hood_fraction:.2f} of the height, inside the valid image) "
            "has almost no pixels",
            hint="lower keyframes.ground_top or keyframes.hood_fraction",
        )
    return RegionMasks(valid, image, region, target, (int(target_offset[0]), int(target_offset[1])))


# --------------------------------------------------------------------------- features


@dataclass(frozen=True, eq=False)
class Features:
    """Key points (pixel coordinates, ``(N, 2)`` float32) and their descriptors."""

    points: NDArray[np.float32]
    descriptors: cv2.typing.MatLike | None  # as detectAndCompute returns them: uint8 (ORB) or float32 (SIFT)
    kind: FeatureKind

    def __len__(self) -> int:
        return int(self.points.shape[0])


def make_detector(kind: FeatureKind = "orb", max_features: int = 500, levels: int = 4) -> cv2.Feature2D:
    """An OpenCV detector/descriptor: ``cv2.SIFT`` or ``cv2.ORB``.

    Parameters
    ----------
    kind
        ``"orb"`` (binary, fast) or ``"sift"``.
    max_features
        Most key points kept per image (the strongest).
    levels
        ORB pyramid levels (scale factor 1.2 each).  Consecutive key frames at
        the overlaps used here differ in scale by well under 1.2² on the track
        bed, so four levels (1.7×) suffice; each level costs detection time.
    """
    if kind == "sift":
        return cv2.SIFT.create(nfeatures=max_features, contrastThreshold=0.02)
    if kind == "orb":
        return cv2.ORB.create(nfeatures=max_features, scaleFactor=1.2, nlevels=levels, edgeThreshold=15, patchSize=15, fastThreshold=10)
    raise ParameterError(f"feature {kind!r} is not sift or orb")


#: Rows/columns kept around a detection mask's bounding box when cropping: at
#: least ORB's ``edgeThreshold``, so that cropping finds the same points as
#: detecting in the whole image.
_CROP_MARGIN = 16


def mask_bounds(mask: Mask, margin: int = _CROP_MARGIN) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the bounding box of ``mask``'s True pixels, grown by ``margin`` (clipped).

    The whole image when the mask is empty.
    """
    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return 0, 0, w, h
    return (
        max(0, int(cols[0]) - margin),
        max(0, int(rows[0]) - margin),
        min(w, int(cols[-1]) + 1 + margin),
        min(h, int(rows[-1]) + 1 + margin),
    )


def detect_features(
    gray: Gray,
    mask: Mask | None,
    detector: cv2.Feature2D,
    kind: FeatureKind,
    bounds: tuple[int, int, int, int] | None = None,
    mask_u8: NDArray[np.uint8] | None = None,
) -> Features:
    """Detect and describe features of ``gray`` inside ``mask``.

    Parameters
    ----------
    gray, mask
        The image and where key points may lie (None: anywhere).
    detector, kind
        From :func:`make_detector`.
    bounds
        :func:`mask_bounds` of ``mask``, when the caller has it (it is the
        same for every frame of a video).  Detection runs on that crop only:
        the pyramid and corner search of the sky rows would be wasted.
    mask_u8
        ``mask`` as 0/255 ``uint8`` (saves the conversion per call).

    Returns
    -------
    Features
        Points in ``gray``'s pixel coordinates.
    """
    if mask is None:
        kps, desc = detector.detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        return Features(pts, desc, kind)
    x0, y0, x1, y1 = mask_bounds(mask) if bounds is None else bounds
    m = mask.astype(np.uint8) * 255 if mask_u8 is None else mask_u8
    kps, desc = detector.detectAndCompute(gray[y0:y1, x0:x1], m[y0:y1, x0:x1])
    pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
    pts += np.array([x0, y0], np.float32)
    return Features(pts, desc, kind)


def match_features(a: Features, b: Features, ratio: float = 0.8) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Match ``a`` to ``b``: nearest neighbour with Lowe's ratio test, one to one.

    Each point of ``b`` keeps only the closest of the points of ``a`` that
    chose it.  That is the part of a mutual (reverse) check that matters for
    the homography vote, without a second, equally expensive, matching pass.

    Returns
    -------
    pa, pb
        ``(M, 2)`` matched points in ``a`` and in ``b``.
    """
    empty = np.zeros((0, 2), np.float32)
    if a.descriptors is None or b.descriptors is None or len(a) < 2 or len(b) < 2:
        return empty, empty
    norm = cv2.NORM_HAMMING if a.kind == "orb" else cv2.NORM_L2
    knn = cv2.BFMatcher(norm).knnMatch(a.descriptors, b.descriptors, k=2)
    pairs = [(m.queryIdx, m.trainIdx, m.distance) for m, n in (p for p in knn if len(p) == 2) if m.distance < ratio * n.distance]
    if not pairs:
        return empty, empty
    arr = np.array(pairs, dtype=np.float64)
    qi, ti, dist = arr[:, 0].astype(np.intp), arr[:, 1].astype(np.intp), arr[:, 2]
    # One to one: sort by (train index, distance) and keep the first of each train index.
    order = np.lexsort((dist, ti))
    keep = order[np.r_[True, ti[order][1:] != ti[order][:-1]]]
    return a.points[qi[keep]], b.points[ti[keep]]


def estimate_homography(
    src: NDArray[np.float32], dst: NDArray[np.float32], threshold_px: float = 2.0, min_inliers: int = 20
) -> tuple[NDArray[np.float64] | None, int]:
    """Robust homography ``dst ~ H src`` (RANSAC, then refined on the inliers).

    Returns
    -------
    H, inliers
        The 3×3 matrix (None when fewer than ``min_inliers`` agree or it is
        degenerate) and the number of inliers.
    """
    if len(src) < max(4, min_inliers):
        return None, int(len(src))
    H, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, threshold_px, maxIters=2000, confidence=0.999)
    if H is None or inl is None:
        return None, 0
    n = int(inl.sum())
    if n < min_inliers or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-8:
        return None, n
    return H / H[2, 2], n


def drop_static(
    pa: NDArray[np.float32], pb: NDArray[np.float32], static_px: float, min_moving: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Leave out matches that moved less than ``static_px`` when at least ``min_moving`` others moved.

    A standing train (nearly nothing moves) keeps all its matches.
    """
    if static_px <= 0 or len(pa) == 0:
        return pa, pb
    moving = np.linalg.norm(pa - pb, axis=1) >= static_px
    if moving.sum() >= min_moving and not moving.all():
        return pa[moving], pb[moving]
    return pa, pb


def coverage_share(
    H: NDArray[np.float64], region: Mask, target_valid: Mask, step: int = 2, offset: tuple[int, int] = (0, 0)
) -> float:
    """Share of ``region``'s pixels that ``H`` maps (in front) inside ``target_valid``.

    ``H`` maps pixels of the region's image to the target image; the region
    is sampled every ``step`` pixels; ``target_valid``'s pixel ``(0, 0)`` is
    target pixel ``-offset``.
    """
    rows, cols = np.nonzero(region[::step, ::step])
    if cols.size == 0:
        return 0.0
    u = cols.astype(np.float64) * step
    v = rows.astype(np.float64) * step
    x = H[0, 0] * u + H[0, 1] * v + H[0, 2]
    y = H[1, 0] * u + H[1, 1] * v + H[1, 2]
    w = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    front = w > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = np.rint(np.where(front, x / w + offset[0], -1.0))
        yi = np.rint(np.where(front, y / w + offset[1], -1.0))
    hh, ww = target_valid.shape
    inside = front & (xi >= 0) & (xi < ww) & (yi >= 0) & (yi < hh)
    hit = np.zeros_like(inside)
    hit[inside] = target_valid[yi[inside].astype(np.intp), xi[inside].astype(np.intp)]
    return float(hit.mean())


@dataclass(frozen=True)
class OverlapResult:
    """Overlap of a candidate with a key frame.

    Attributes
    ----------
    overlap
        Share (0..1) of the key frame's region covered by the candidate; None
        when the frames could not be matched.
    inliers
        RANSAC inliers of the homography.
    matches
        Putative matches before RANSAC.
    homography
        Key → candidate pixels (None when not matched).
    """

    overlap: float | None
    inliers: int
    matches: int
    homography: NDArray[np.float64] | None = None


def overlap(
    key: Features,
    cand: Features,
    masks: RegionMasks,
    ratio: float = 0.8,
    threshold_px: float = 2.0,
    min_inliers: int = 20,
    static_px: float = 0.6,
) -> OverlapResult:
    """The paper's overlap of ``cand`` with ``key`` (both detected inside ``masks.region``).

    Matches that do not move (``static_px``, see :func:`drop_static`) are left
    out while enough others move: dirt on the windscreen, dashboard
    reflections, a burnt-in overlay or the locomotive's hood would otherwise
    win the RANSAC vote with the identity and report full overlap.  (Cheap:
    one norm per match.)
    """
    pk, pc = match_features(key, cand, ratio)
    pk, pc = drop_static(pk, pc, static_px, min_inliers)
    H, n = estimate_homography(pk, pc, threshold_px, min_inliers)
    if H is None:
        return OverlapResult(None, n, len(pk))
    share = coverage_share(H, masks.region, masks.target_valid, offset=masks.target_offset)
    return OverlapResult(share, n, len(pk), H)
