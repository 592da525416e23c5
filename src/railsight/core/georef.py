"""Georeferencing algorithms: similarity transforms, robust fits, multi-view triangulation.

Everything here works on arrays (no file I/O).  Coordinates are local
Cartesian metres (project CRS minus an origin), never raw UTM numbers, so
that float64 keeps sub-millimetre resolution and solvers stay well scaled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

__all__ = [
    "Similarity",
    "Triangulation",
    "fit_similarity",
    "fit_similarity_robust",
    "project_points",
    "triangulate_dlt",
    "triangulate_point",
    "umeyama",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Similarity:
    """``y = scale * rotation @ x + translation``.

    Attributes
    ----------
    scale
        Positive scale factor.
    rotation
        3x3 proper rotation matrix.
    translation
        3-vector.
    """

    scale: float = 1.0
    rotation: Array = field(default_factory=lambda: np.eye(3))
    translation: Array = field(default_factory=lambda: np.zeros(3))

    def apply(self, points: ArrayLike) -> Array:
        """Transform ``(N, 3)`` (or ``(3,)``) points."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def inverse(self) -> Similarity:
        """The transform that undoes this one."""
        rt = self.rotation.T
        return Similarity(1.0 / self.scale, rt, -(rt @ self.translation) / self.scale)

    def compose(self, first: Similarity) -> Similarity:
        """``self ∘ first``: apply ``first``, then ``self``."""
        return Similarity(
            self.scale * first.scale,
            self.rotation @ first.rotation,
            self.scale * self.rotation @ first.translation + self.translation,
        )

    def matrix(self) -> Array:
        """The 4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_dict(self) -> dict[str, object]:
        """JSON-ready description."""
        return {
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "matrix": self.matrix().tolist(),
        }


def umeyama(src: ArrayLike, dst: ArrayLike, weights: ArrayLike | None = None, with_scale: bool = True) -> Similarity:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991), optionally weighted.

    Parameters
    ----------
    src, dst
        ``(N, 3)`` corresponding points, N >= 3 and not collinear.
    weights
        Non-negative weights per pair (None: equal).
    with_scale
        Estimate the scale; False fixes it to 1 (rigid transform).

    Returns
    -------
    Similarity
        The fitted transform.

    Raises
    ------
    ValueError
        If fewer than 3 pairs are given or the points are degenerate.
    """
    x = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if x.shape != y.shape or x.shape[0] < 3:
        raise ValueError("need at least 3 corresponding points")
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if np.sum(w > 0) < 3:
        raise ValueError("need at least 3 points with positive weight")
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    cov = (yc * w[:, None]).T @ xc
    u, d, vt = np.linalg.svd(cov)
    if d[1] < 1e-12 * max(d[0], 1e-300):
        raise ValueError("points are collinear")
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0  # keep a proper rotation (no reflection)
    r = u @ sign @ vt
    var_x = float(w @ np.sum(xc * xc, axis=1))
    s = float(np.trace(np.diag(d) @ sign) / var_x) if with_scale else 1.0
    t = my - s * r @ mx
    return Similarity(s, r, t)


def fit_similarity(src: ArrayLike, dst: ArrayLike) -> Similarity:
    """Plain least-squares similarity (see :func:`umeyama`)."""
    return umeyama(src, dst)


@dataclass
class RobustFit:
    """Result of :func:`fit_similarity_robust`.

    Attributes
    ----------
    transform
        The fitted similarity (src → dst).
    inliers
        Boolean mask of pairs kept.
    residuals
        ``(N, 3)`` residual vectors ``dst - transform(src)`` of all pairs.
    """

    transform: Similarity
    inliers: NDArray[np.bool_]
    residuals: Array

    @property
    def rmse(self) -> float:
        """RMS 3-D residual of the inliers."""
        r = self.residuals[self.inliers]
        return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if len(r) else float("nan")


def fit_similarity_robust(
    src: ArrayLike,
    dst: ArrayLike,
    threshold: float,
    iterations: int = 500,
    seed: int = 0,
    irls_steps: int = 10,
) -> RobustFit:
    """Similarity robust to gross outliers: RANSAC on minimal sets, then IRLS (Huber) on the inliers.

    Parameters
    ----------
    src, dst
        ``(N, 3)`` corresponding points.
    threshold
        Inlier distance (same units as ``dst``); also the Huber scale of the IRLS.
    iterations
        RANSAC trials (3 pairs each); with N <= 8 all triples are tried.
    seed
        Random seed, so results repeat.
    irls_steps
        Re-weighting iterations after RANSAC.

    Returns
    -------
    RobustFit

    Raises
    ------
    ValueError
        If fewer than 3 pairs are given or no non-degenerate triple exists.
    """
    x = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    n = len(x)
    if n < 3:
        raise ValueError("need at least 3 corresponding points")
    if n == 3:
        t = umeyama(x, y)
        return RobustFit(t, np.ones(3, bool), y - t.apply(x))
    rng = np.random.default_rng(seed)
    if n <= 8:
        from itertools import combinations

        triples = [np.array(c) for c in combinations(range(n), 3)]
    else:
        triples = [rng.choice(n, 3, replace=False) for _ in range(iterations)]
    best: tuple[int, float] = (-1, np.inf)
    best_mask = np.zeros(n, bool)
    for idx in triples:
        try:
            t = umeyama(x[idx], y[idx])
        except ValueError:
            continue
        err = np.linalg.norm(y - t.apply(x), axis=1)
        mask = err < threshold
        score = (int(mask.sum()), float(np.sum(np.minimum(err, threshold) ** 2)))
        if score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
            best, best_mask = score, mask
    if best[0] < 3:
        # No consensus: fall back to all pairs, let the IRLS down-weight the worst.
        best_mask = np.ones(n, bool)
    t = umeyama(x[best_mask], y[best_mask])
    w = best_mask.astype(float)
    for _ in range(irls_steps):
        err = np.linalg.norm(y - t.apply(x), axis=1)
        # Huber weights on the consensus set; points far outside stay out.
        w = np.where(err <= threshold, 1.0, threshold / np.maximum(err, 1e-12))
        w[err > 3 * threshold] = 0.0
        if np.sum(w > 0) < 3:
            break
        t = umeyama(x, y, w)
    res = y - t.apply(x)
    inliers = np.linalg.norm(res, axis=1) < threshold
    if inliers.sum() < 3:
        inliers = best_mask
    return RobustFit(t, inliers, res)


# --------------------------------------------------------------------------- triangulation


def project_points(points: ArrayLike, k: ArrayLike, r: ArrayLike, t: ArrayLike) -> Array:
    """Pinhole projection ``K (R X + t)`` of ``(N, 3)`` world points → ``(N, 2)`` pixels."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ np.asarray(r).T + np.asarray(t)
    uv = x @ np.asarray(k).T
    return uv[:, :2] / uv[:, 2:3]


def triangulate_dlt(projections: list[Array], pixels: ArrayLike) -> Array:
    """Linear multi-view triangulation (DLT) of one point.

    Parameters
    ----------
    projections
        ``3x4`` projection matrices ``K [R | t]`` (world → pixel), one per view.
    pixels
        ``(M, 2)`` observed pixels, M >= 2.

    Returns
    -------
    ndarray
        The 3-D point.
    """
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    rows = []
    for p, (u, v) in zip(projections, uv):
        # Normalise each row pair so that views with different scales weigh alike.
        a = u * p[2] - p[0]
        b = v * p[2] - p[1]
        rows.append(a / np.linalg.norm(a))
        rows.append(b / np.linalg.norm(b))
    _, _, vt = np.linalg.svd(np.asarray(rows))
    x = vt[-1]
    return x[:3] / x[3]


@dataclass
class Triangulation:
    """A triangulated point and how well it fits its observations.

    Attributes
    ----------
    xyz
        The point.
    residuals_px
        Reprojection error of each observation (px).
    inliers
        Observations kept.
    """

    xyz: Array
    residuals_px: Array
    inliers: NDArray[np.bool_]

    @property
    def rms_px(self) -> float:
        """RMS reprojection error of the inliers."""
        r = self.residuals_px[self.inliers]
        return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


def triangulate_point(
    ks: list[Array],
    rs: list[Array],
    ts: list[Array],
    pixels: ArrayLike,
    max_error_px: float = 4.0,
) -> Triangulation | None:
    """Triangulate one point from M >= 2 views: DLT, outlier rejection, then Gauss-Newton (Huber) refinement.

    Parameters
    ----------
    ks, rs, ts
        Per view: intrinsic matrix, rotation and translation (world → camera).
    pixels
        ``(M, 2)`` observed pixels.
    max_error_px
        Observations reprojecting worse than this after refinement are dropped
        (and the point refined again on the rest).

    Returns
    -------
    Triangulation or None
        None when fewer than two consistent views remain or the point lies
        behind a camera.
    """
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    m = len(uv)
    if m < 2:
        return None
    ps = [np.asarray(k) @ np.column_stack([r, t]) for k, r, t in zip(ks, rs, ts)]
    keep = np.ones(m, bool)

    def residuals(x: Array, sel: NDArray[np.bool_]) -> Array:
        out = []
        for i in np.flatnonzero(sel):
            out.append(project_points(x, ks[i], rs[i], ts[i])[0] - uv[i])
        return np.concatenate(out)

    x = triangulate_dlt([ps[i] for i in range(m)], uv)
    for _ in range(3):
        if keep.sum() < 2:
            return None
        sol = least_squares(residuals, x, args=(keep,), loss="huber", f_scale=max(max_error_px / 2, 0.5), method="trf")
        x = sol.x
        err = np.array([np.linalg.norm(project_points(x, ks[i], rs[i], ts[i])[0] - uv[i]) for i in range(m)])
        new_keep = err <= max_error_px
        if np.array_equal(new_keep, keep) or new_keep.sum() < 2:
            break
        keep = new_keep
    depth = np.array([(np.asarray(r) @ x + np.asarray(t))[2] for r, t in zip(rs, ts)])
    if keep.sum() < 2 or np.any(depth[keep] <= 0):
        return None
    err = np.array([np.linalg.norm(project_points(x, ks[i], rs[i], ts[i])[0] - uv[i]) for i in range(m)])
    return Triangulation(x, err, err <= max_error_px)


# --------------------------------------------------------------------------- track span


def within_track_span(points: ArrayLike, track: ArrayLike) -> NDArray[np.bool_]:
    """Whether each point lies alongside the track polyline, not before its start or beyond its end.

    A point's foot on the polyline (nearest point, in plan) must fall inside
    it: a target ahead of the last key frame is only ever seen from a distance,
    along the viewing direction, so the model does not cover it the way it
    covers the ground it drove over.

    Parameters
    ----------
    points
        ``(N, 2+)`` positions (only e, n are used).
    track
        ``(M, 2+)`` polyline vertices in driving order, M >= 2.

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    p = np.asarray(points, dtype=np.float64).reshape(len(np.asarray(points)), -1)[:, :2]
    t = np.asarray(track, dtype=np.float64).reshape(len(np.asarray(track)), -1)[:, :2]
    if len(t) < 2:
        raise ValueError("the track needs at least 2 vertices")
    a, b = t[:-1], t[1:]
    ab = b - a
    len2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    # Parameter of each point's projection on each segment (unclamped), and the clamped distance.
    u = np.einsum("nsk,sk->ns", p[:, None, :] - a[None], ab) / len2[None]
    foot = a[None] + np.clip(u, 0.0, 1.0)[..., None] * ab[None]
    d = np.linalg.norm(p[:, None, :] - foot, axis=2)
    nearest = np.argmin(d, axis=1)
    un = u[np.arange(len(p)), nearest]
    before = (nearest == 0) & (un < 0.0)
    beyond = (nearest == len(ab) - 1) & (un > 1.0)
    return ~(before | beyond)
