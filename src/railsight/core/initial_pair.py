"""Choice of the initial image pair of incremental SfM for a camera moving along its optical axis.

A locomotive camera sees mostly flat ground.  For such a pair the essential
matrix has a second, false decomposition (the camera "moving towards the
ground plane" with a pitch rotation), and a pair that COLMAP classifies as
planar is posed from its homography, whose decomposition is two-fold.  When
the mapper starts from such a pair it builds a self-consistent but wrong
model: measured on the simulated 10 km/h straight campaign, a spiral with a
−10° pitch step per key frame, 1.45 px reprojection error and 15 m from the
truth, against 0.30 px and 0.03 m from a well-chosen pair.  So the pair is
chosen here: calibrated two-view geometry, a GNSS baseline long enough for
parallax, and a relative translation that points along the optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["PairCandidate", "choose_initial_pair", "forward_fraction", "inlier_pixels"]


@dataclass(frozen=True)
class PairCandidate:
    """A verified image pair.

    Attributes
    ----------
    image1, image2
        Image ids.
    inliers
        Number of verified (inlier) matches.
    baseline_m
        Distance between the two GNSS camera positions (NaN if unknown).
    calibrated
        True when the two-view geometry is an essential matrix of a general
        (not planar, not panoramic) scene.
    order
        Position of the pair along the sequence in [0, 1] (mean of the two
        images' indices over the number of images); pairs near the middle let
        the model grow both ways.
    """

    image1: int
    image2: int
    inliers: int
    baseline_m: float
    calibrated: bool
    order: float


def forward_fraction(x1: ArrayLike, x2: ArrayLike, k: ArrayLike, threshold_px: float = 1.0, seed: int = 0) -> float:
    """How much of the pair's relative translation lies along the optical axis, ``|t_z| / |t|``.

    Parameters
    ----------
    x1, x2
        ``(N, 2)`` matched pixel positions (OpenCV convention, undistorted
        pinhole images), N >= 5.
    k
        ``3×3`` camera matrix shared by both images.
    threshold_px
        RANSAC threshold of the essential-matrix fit.
    seed
        Seed of OpenCV's RNG, so that the result repeats.

    Returns
    -------
    float
        In [0, 1]; NaN when no essential matrix could be fitted.
    """
    import cv2

    a = np.asarray(x1, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(x2, dtype=np.float64).reshape(-1, 2)
    km = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if len(a) < 5 or len(a) != len(b):
        return float("nan")
    cv2.setRNGSeed(seed)
    e, mask = cv2.findEssentialMat(a, b, km, cv2.RANSAC, 0.999, threshold_px)
    if e is None or e.shape != (3, 3):
        return float("nan")  # several solutions stacked or none: ambiguous
    _, _, t, _ = cv2.recoverPose(e, a, b, km, mask=mask)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(t))
    return abs(float(t[2])) / norm if norm > 0 else float("nan")


def choose_initial_pair(
    candidates: list[PairCandidate],
    min_baseline_m: float = 1.0,
    max_baseline_m: float = 6.0,
    min_inliers: int = 100,
) -> list[PairCandidate]:
    """Rank the candidate initial pairs, best first.

    Only calibrated pairs with at least ``min_inliers`` inliers and a GNSS
    baseline in ``[min_baseline_m, max_baseline_m]`` qualify.  The score
    favours many inliers, a baseline up to 3 m (more parallax), and the middle
    of the sequence.

    Parameters
    ----------
    candidates
        Verified pairs.
    min_baseline_m, max_baseline_m
        Baseline window (m).
    min_inliers
        Fewest inlier matches.

    Returns
    -------
    list of PairCandidate
        The qualifying pairs ordered by decreasing score (empty if none).
    """
    scored: list[tuple[float, PairCandidate]] = []
    for c in candidates:
        if not (c.calibrated and c.inliers >= min_inliers and np.isfinite(c.baseline_m)):
            continue
        if not (min_baseline_m <= c.baseline_m <= max_baseline_m):
            continue
        centrality = 1.0 - 0.5 * abs(2.0 * c.order - 1.0)
        score = c.inliers * min(c.baseline_m, 3.0) * centrality
        scored.append((score, c))
    scored.sort(key=lambda sc: (-sc[0], sc[1].image1, sc[1].image2))
    return [c for _, c in scored]


def inlier_pixels(
    keypoints1: NDArray[np.floating[Any]], keypoints2: NDArray[np.floating[Any]], matches: NDArray[np.int64], pixel_offset: float
) -> tuple[NDArray[np.floating[Any]], NDArray[np.floating[Any]]]:
    """The matched keypoint positions of a pair, shifted by ``-pixel_offset`` (COLMAP → OpenCV: 0.5)."""
    m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    return keypoints1[m[:, 0], :2] - pixel_offset, keypoints2[m[:, 1], :2] - pixel_offset
