"""Georeferencing algorithms: similarity transforms, robust fits, multi-view triangulation.

Everything here works on arrays (no file I/O).  Coordinates are local
Cartesian metres (project CRS minus an origin), never raw UTM numbers, so
that float64 keeps sub-millimetre resolution and solvers stay well scaled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

__all__ = [
    "ClockModel",
    "CorrectionParams",
    "GcpOutliers",
    "GcpTie",
    "GcpTieParams",
    "GnssCorrections",
    "GnssFit",
    "Similarity",
    "Trajectory",
    "Triangulation",
    "corrected_positions",
    "fit_corrections",
    "fit_gnss_offsets",
    "fit_similarity",
    "fit_similarity_robust",
    "forward_vectors",
    "gnss_design",
    "level_about_track",
    "project_points",
    "reject_gcp_outliers",
    "right_vectors",
    "tie_to_gcps",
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


# --------------------------------------------------------------------------- GCPs against each other


@dataclass
class GcpOutliers:
    """Result of :func:`reject_gcp_outliers`.

    Attributes
    ----------
    inliers
        Boolean mask of the GCPs kept.
    loo_residuals
        ``(N,)`` leave-one-out residual of each GCP (m): its distance from
        where the similarity fitted to the *other* kept GCPs puts it (NaN when
        it could not be computed: fewer than 5 GCPs, or the others collinear).
    scale
        The scale at which the other GCPs agree (m, at least ``min_m / factor``) in the last test.
    rejected
        ``(index, residual_m)`` of each rejected GCP, in rejection order.
    """

    inliers: NDArray[np.bool_]
    loo_residuals: Array
    scale: float
    rejected: list[tuple[int, float]]


def _loo_residuals(x: Array, y: Array, keep: NDArray[np.bool_]) -> Array:
    out = np.full(len(x), np.nan)
    idx = np.flatnonzero(keep)
    for i in idx:
        others = idx[idx != i]
        try:
            t = umeyama(x[others], y[others])
        except ValueError:
            continue
        out[i] = float(np.linalg.norm(y[i] - t.apply(x[i])))
    return out


def reject_gcp_outliers(src: ArrayLike, dst: ArrayLike, factor: float = 4.0, min_m: float = 0.25) -> GcpOutliers:
    """Find the GCPs that disagree with the other GCPs (leave-one-out residuals against a robust scale).

    Each GCP is predicted by the similarity (model → survey) fitted to the
    other GCPs.  The one with the largest such leave-one-out residual is
    rejected when that residual exceeds both ``factor`` × the scale at which
    the *other* GCPs agree with each other (the RMS 3-D residual of their own
    fit, corrected for the 7 unknowns it paid for) and ``min_m``; then the
    test repeats on the rest.  Only with 5 or more GCPs is one tested (each
    then predicted from at least 4), and the set as a whole is never rejected: GCPs are the survey's truth, checked only
    against each other.

    Parameters
    ----------
    src, dst
        ``(N, 3)`` triangulated (model) and surveyed GCP positions.
    factor
        Scales a residual must exceed to reject its GCP.
    min_m
        Smallest residual that can reject a GCP (m): a model's own bending
        moves good GCPs by centimetres, which must not count as a disagreement.

    Returns
    -------
    GcpOutliers
    """
    x = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    keep = np.ones(len(x), bool)
    rejected: list[tuple[int, float]] = []
    res = np.full(len(x), np.nan)
    scale = float("nan")
    first: Array | None = None
    # Each prediction comes from >= 4 others: 3 fit exactly (no redundancy) and would
    # extrapolate an end GCP wildly (seen: a good GCP rejected after a bad one).
    while keep.sum() >= 5:
        res = _loo_residuals(x, y, keep)
        if first is None:
            first = res.copy()
        r = res[keep]
        if not np.isfinite(r).all():
            break  # some subsets collinear: no fair prediction of every GCP
        worst = int(np.flatnonzero(keep)[np.argmax(r)])
        others = keep.copy()
        others[worst] = False
        t = umeyama(x[others], y[others])
        e = y[others] - t.apply(x[others])
        scale = max(float(np.sqrt(np.sum(e * e) / max(others.sum() - 7.0 / 3.0, 0.5))), min_m / factor)
        if res[worst] > factor * scale and res[worst] > min_m:
            keep[worst] = False
            rejected.append((worst, float(res[worst])))
            continue
        break
    loo = first if first is not None else res
    for i, r_m in rejected:
        loo[i] = r_m
    return GcpOutliers(keep, loo, scale, rejected)


# --------------------------------------------------------------------------- GNSS clock and lever arm


@dataclass(frozen=True)
class Trajectory:
    """A camera trajectory sampled in video time (ingest's frames.csv of one video).

    Attributes
    ----------
    t
        ``(M,)`` increasing video times (s).
    xyz
        ``(M, 3)`` positions at those times (local metres).
    """

    t: Array
    xyz: Array

    def at(self, times: ArrayLike) -> tuple[Array, Array]:
        """Positions and velocities at ``times`` (linear between samples, extrapolated by the end velocity).

        Velocities are the positions differentiated over time, so a shift
        along the trajectory by ``v dt`` is right on curves and at varying speed.
        """
        tq = np.asarray(times, dtype=np.float64).reshape(-1)
        if len(self.t) < 2:
            raise ValueError("a trajectory needs at least 2 samples")
        vel = np.gradient(self.xyz, self.t, axis=0)
        pos = np.column_stack([np.interp(tq, self.t, self.xyz[:, k]) for k in range(3)])
        v = np.column_stack([np.interp(tq, self.t, vel[:, k]) for k in range(3)])
        lo, hi = tq < self.t[0], tq > self.t[-1]
        pos[lo] = self.xyz[0] + (tq[lo] - self.t[0])[:, None] * vel[0]
        pos[hi] = self.xyz[-1] + (tq[hi] - self.t[-1])[:, None] * vel[-1]
        return pos, v


@dataclass
class GnssFit:
    """Result of :func:`fit_gnss_offsets`.

    Attributes
    ----------
    clock_s
        ``(V,)`` clock-offset corrections per video (s): a camera at video
        time ``t`` was where the GNSS trajectory is at ``t + clock_s``.
    clock_sigma_s
        ``(V,)`` their standard deviations (prior included).
    lever_m
        ``(3,)`` forward, right and up lever-arm corrections (m); zeros where not estimated.
    lever_sigma_m
        ``(3,)`` their standard deviations (NaN where not estimated).
    gnss_sigma_m
        The GNSS standard deviation (per coordinate) fitted to the residuals.
    rms_m
        RMS 3-D residual of the camera centres from the corrected GNSS positions (m).
    prior_rms_m
        The same with no correction.
    """

    clock_s: Array
    clock_sigma_s: Array
    lever_m: Array
    lever_sigma_m: Array
    gnss_sigma_m: float
    rms_m: float
    prior_rms_m: float


def right_vectors(heading_deg: ArrayLike) -> Array:
    """``(N, 3)`` unit vectors to the body's right for grid headings (degrees clockwise from north), as ingest applies a lever arm."""
    hd = np.radians(np.asarray(heading_deg, dtype=np.float64).reshape(-1))
    return np.column_stack([np.cos(hd), -np.sin(hd), np.zeros_like(hd)])


def forward_vectors(heading_deg: ArrayLike) -> Array:
    """``(N, 3)`` unit vectors along the body's heading (degrees clockwise from grid north)."""
    hd = np.radians(np.asarray(heading_deg, dtype=np.float64).reshape(-1))
    return np.column_stack([np.sin(hd), np.cos(hd), np.zeros_like(hd)])


def gnss_design(velocity: Array, video: ArrayLike, n_videos: int, right: Array | None, forward: Array | None = None) -> Array:
    """``(N, 3, P)`` derivative of each GNSS camera position w.r.t. the corrections (clock per video, then right, up, then forward).

    Parameters
    ----------
    velocity
        ``(N, 3)`` trajectory velocity at each camera (m/s).
    video
        ``(N,)`` video index of each camera.
    n_videos
        Number of videos (clock unknowns).
    right
        ``(N, 3)`` body right vectors, or None when the lever arm is not estimated.
    forward
        ``(N, 3)`` body forward vectors to estimate the arm's forward part too (None: not).
    """
    v = np.asarray(velocity, dtype=np.float64).reshape(-1, 3)
    vid = np.asarray(video, dtype=np.int64).reshape(-1)
    p = n_videos + (2 if right is not None else 0) + (1 if forward is not None else 0)
    d = np.zeros((len(v), 3, p))
    d[np.arange(len(v)), :, vid] = v
    k = n_videos
    if right is not None:
        d[:, :, k] = right
        d[:, 2, k + 1] = 1.0
        k += 2
    if forward is not None:
        d[:, :, k] = forward
    return d


def fit_gnss_offsets(
    centres: ArrayLike,
    times: ArrayLike,
    video: ArrayLike,
    trajectories: list[Trajectory],
    clock_sigma_s: ArrayLike,
    right: ArrayLike | None = None,
    forward: ArrayLike | None = None,
    lever_sigma_m: float = 5.0,
    min_sigma_m: float = 0.005,
    loss_scale: float = 3.0,
    iterations: int = 6,
) -> GnssFit:
    """Fit the clock offset(s), the lateral/vertical lever arm and the GNSS weight to camera centres tied to GCPs.

    Model: ``centre_i = traj(t_i + dt_v) + a_r right_i + a_u up + a_f forward_i + noise``
    with priors ``dt_v ~ N(0, clock_sigma_v)`` (a correction of ingest's
    offset) and ``a ~ N(0, lever_sigma_m)``.  The GNSS standard deviation is
    re-estimated from the residuals (a robust variance-component estimate:
    1.4826 × median absolute residual, with the redundancy) and the fit
    repeated, so the weight of GNSS against the priors is fitted, not assumed.
    The forward part of the lever arm moves the camera along the track like
    the clock does: the two separate only where the speed varies; at constant
    speed the priors share the move between them (the positions are right either way).

    Parameters
    ----------
    centres
        ``(N, 3)`` camera centres in the GCPs' datum (local metres).
    times
        ``(N,)`` video time of each camera (s).
    video
        ``(N,)`` index into ``trajectories`` / ``clock_sigma_s``.
    trajectories
        Per video, the GNSS camera trajectory as ingest placed it (its offset applied).
    clock_sigma_s
        ``(V,)`` prior standard deviation of each video's offset (s); 0 or
        less is read as 1 s (a prior with no stated sigma).
    right
        ``(N, 3)`` body right vectors (:func:`right_vectors`) to estimate the
        lever arm's lateral and vertical parts; None: the arm is known.
    forward
        ``(N, 3)`` body forward vectors (:func:`forward_vectors`) to estimate its forward part too.
    lever_sigma_m
        Prior standard deviation of each estimated lever-arm part (m).
    min_sigma_m
        Floor of the fitted GNSS standard deviation (m).
    loss_scale
        Soft-L1 loss scale (in standard deviations): a GNSS jump loses weight.
    iterations
        Re-weighting rounds of the variance-component estimate.

    Returns
    -------
    GnssFit
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    vid = np.asarray(video, dtype=np.int64).reshape(-1)
    nv = len(trajectories)
    cs = np.asarray(clock_sigma_s, dtype=np.float64).reshape(nv)
    cs = np.where(cs > 0, cs, 1.0)
    rv = None if right is None else np.asarray(right, dtype=np.float64).reshape(-1, 3)
    fv = None if forward is None else np.asarray(forward, dtype=np.float64).reshape(-1, 3)
    if len(c) < 3:
        raise ValueError("need at least 3 camera centres")
    np_ = nv + (2 if rv is not None else 0) + (1 if fv is not None else 0)
    prior_sig = np.concatenate([cs, np.full(np_ - nv, lever_sigma_m)])

    def model(p: Array) -> tuple[Array, Array]:
        g = np.zeros_like(c)
        v = np.zeros_like(c)
        for k, tr in enumerate(trajectories):
            m = vid == k
            if m.any():
                g[m], v[m] = tr.at(t[m] + p[k])
        k = nv
        if rv is not None:
            g = g + p[k] * rv
            g[:, 2] += p[k + 1]
            k += 2
        if fv is not None:
            g = g + p[k] * fv
        return g, v

    def fun(p: Array, sigma: float) -> Array:
        g, _ = model(p)
        return np.concatenate([((c - g) / sigma).reshape(-1), p / prior_sig])

    def jac(p: Array, sigma: float) -> Array:
        _, v = model(p)
        d = gnss_design(v, vid, nv, rv, fv)
        return np.vstack([-d.reshape(-1, np_) / sigma, np.diag(1.0 / prior_sig)])

    g0, _ = model(np.zeros(np_))
    prior_rms = float(np.sqrt(np.mean(np.sum((c - g0) ** 2, axis=1))))
    sigma = max(1.4826 * float(np.median(np.abs(c - g0))), min_sigma_m)
    p = np.zeros(np_)
    redundancy = max(3 * len(c) - np_, 1) / (3 * len(c))
    for _ in range(iterations):
        sol = least_squares(fun, p, jac=jac, args=(sigma,), loss="soft_l1", f_scale=loss_scale, method="trf")
        p = sol.x
        g, _ = model(p)
        # Robust variance component of the GNSS group, corrected for the unknowns it paid for.
        new = max(1.4826 * float(np.median(np.abs(c - g))) / np.sqrt(redundancy), min_sigma_m)
        done = abs(new - sigma) <= 0.02 * sigma
        sigma = new
        if done:
            break
    j = jac(p, sigma)
    cov = np.linalg.pinv(j.T @ j)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    g, _ = model(p)
    rms = float(np.sqrt(np.mean(np.sum((c - g) ** 2, axis=1))))
    lever, lever_sd = np.zeros(3), np.full(3, np.nan)
    k = nv
    if rv is not None:
        lever[1:], lever_sd[1:] = p[k : k + 2], sd[k : k + 2]
        k += 2
    if fv is not None:
        lever[0], lever_sd[0] = p[k], sd[k]
    return GnssFit(p[:nv].copy(), sd[:nv].copy(), np.asarray(lever, dtype=np.float64).copy(), np.asarray(lever_sd).copy(), sigma, rms, prior_rms)


def level_about_track(centres: ArrayLike, downs: ArrayLike) -> Similarity:
    """Rotation about the track axis (through the centroid) that turns the cameras' mean image-down axis to world down.

    Camera centres along a railway are nearly collinear, so a similarity
    fitted to them leaves the rotation about the track axis undetermined;
    the camera is mounted without roll, so its image-down axis points down.

    Parameters
    ----------
    centres
        ``(N, 3)`` camera centres.
    downs
        ``(N, 3)`` each camera's +y axis (image down) in world coordinates.

    Returns
    -------
    Similarity
        The rotation (scale 1); the identity when the axes are degenerate.
    """
    c = np.asarray(centres)
    centroid = c.mean(axis=0)
    _, _, vt = np.linalg.svd(c - centroid)
    axis = vt[0] / np.linalg.norm(vt[0])
    down = np.mean(np.asarray(downs), axis=0)
    a = down - axis * (axis @ down)
    b = np.array([0.0, 0.0, -1.0]) - axis * axis[2] * -1.0
    if np.linalg.norm(a) < 1e-6 or np.linalg.norm(b) < 1e-6:
        return Similarity()
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    angle = math.atan2(float(axis @ np.cross(a, b)), float(a @ b))
    r = Rotation.from_rotvec(axis * angle).as_matrix()
    return Similarity(1.0, r, centroid - r @ centroid)


@dataclass(frozen=True)
class GcpTieParams:
    """How GCPs are checked against each other (:func:`reject_gcp_outliers`)."""

    outlier_factor: float = 4.0
    outlier_min_m: float = 0.25


@dataclass(frozen=True)
class GcpTie:
    """Result of :func:`tie_to_gcps`: the leave-one-out check and the similarity (None: the inliers are collinear)."""

    outliers: GcpOutliers
    transform: Similarity | None


def tie_to_gcps(model_xyz: ArrayLike, survey_xyz: ArrayLike, params: GcpTieParams) -> GcpTie:
    """The similarity from triangulated GCPs (model) onto their survey coordinates, outliers left out.

    GCPs are the survey's truth: they are checked only against each other
    (leave-one-out), never rejected as a set for disagreeing with the GNSS.

    Parameters
    ----------
    model_xyz
        ``(N, 3)`` GCPs triangulated in the model, ``N >= 3``.
    survey_xyz
        ``(N, 3)`` their survey coordinates (local metres).
    params
        The outlier test's factor and floor.
    """
    s_arr, d_arr = np.asarray(model_xyz), np.asarray(survey_xyz)
    loo = reject_gcp_outliers(s_arr, d_arr, factor=params.outlier_factor, min_m=params.outlier_min_m)
    try:
        transform: Similarity | None = umeyama(s_arr[loo.inliers], d_arr[loo.inliers])
    except ValueError:
        transform = None
    return GcpTie(loo, transform)


# --------------------------------------------------------------------------- key frames' GNSS corrections


@dataclass(frozen=True)
class ClockModel:
    """How the key frames' GNSS positions depend on the clock offset and the lever arm.

    Attributes
    ----------
    video
        ``(N,)`` video index of each key frame.
    times
        ``(N,)`` video time of each key frame (s).
    trajectories
        Per video, the GNSS camera trajectory as ingest placed it.
    right, forward
        ``(N, 3)`` body right and forward vectors of each key frame.
    estimate_lever
        Whether the lever arm's parts are unknowns (ingest applied none).
    """

    video: NDArray[np.int64]
    times: Array
    trajectories: list[Trajectory]
    right: Array
    forward: Array
    estimate_lever: bool


@dataclass(frozen=True)
class CorrectionParams:
    """Priors of :func:`fit_corrections`: the lever arm's sigma (m) and the floor of the fitted GNSS sigma (m)."""

    lever_arm_sigma_m: float = 5.0
    gnss_sigma_min_m: float = 0.005


@dataclass
class GnssCorrections:
    """The GNSS corrections fitted to GCP-tied cameras: clock per video, then (lever arm unknown) right, up, forward.

    ``params`` and ``sigma`` in the order of :func:`gnss_design`;
    ``prior_sigma`` their priors; ``gnss_sigma_m`` the fitted GNSS sigma;
    ``rms_m`` and ``prior_rms_m`` the cameras' RMS from the corrected and
    the uncorrected GNSS positions.
    """

    params: Array
    sigma: Array
    prior_sigma: Array
    gnss_sigma_m: float
    rms_m: float
    prior_rms_m: float
    n_videos: int


def fit_corrections(
    centres: ArrayLike, keyframes: ArrayLike, clock: ClockModel, clock_sigma_s: list[float], params: CorrectionParams
) -> GnssCorrections:
    """Fit the clock offsets, the lever arm (when unknown) and the GNSS sigma to the cameras as the GCPs placed them.

    Parameters
    ----------
    centres
        ``(M, 3)`` camera centres (local metres).
    keyframes
        ``(M,)`` their key-frame indices into ``clock``.
    clock
        The key frames' clock model.
    clock_sigma_s
        Per video the prior sigma of ingest's offset (s; 0: none stated).
    params
        The lever arm's prior and the GNSS sigma's floor.
    """
    ii = np.asarray(keyframes, dtype=np.int64)
    # A prior without a stated sigma (a hand-set offset) is held loosely: 1 s.
    prior = np.asarray([sg if sg > 0 else 1.0 for sg in clock_sigma_s], dtype=np.float64)
    fit = fit_gnss_offsets(
        np.asarray(centres), clock.times[ii], clock.video[ii], clock.trajectories, prior,
        right=clock.right[ii] if clock.estimate_lever else None,
        # The forward part too: at a varying speed it is no clock shift (8 m at +-8 % speed: 0.6 m).
        forward=clock.forward[ii] if clock.estimate_lever else None, lever_sigma_m=params.lever_arm_sigma_m,
        min_sigma_m=params.gnss_sigma_min_m,
    )
    nv = len(clock.trajectories)
    if clock.estimate_lever:
        # Parameter order of gnss_design: clocks, right, up, forward.
        values = np.concatenate([fit.clock_s, fit.lever_m[[1, 2, 0]]])
        sigma = np.concatenate([fit.clock_sigma_s, fit.lever_sigma_m[[1, 2, 0]]])
        prior_all = np.concatenate([prior, [params.lever_arm_sigma_m] * 3])
    else:
        values, sigma, prior_all = fit.clock_s.copy(), fit.clock_sigma_s.copy(), prior
    return GnssCorrections(values, sigma, prior_all, fit.gnss_sigma_m, fit.rms_m, fit.prior_rms_m, nv)


def corrected_positions(clock: ClockModel, keyframes: NDArray[np.int64], params: Array) -> tuple[Array, Array]:
    """GNSS camera positions of key frames ``keyframes`` under the corrections ``params``, and the design matrix there.

    Returns
    -------
    positions
        ``(K, 3)`` local metres.
    design
        ``(K, 3, P)`` :func:`gnss_design` at those positions.
    """
    kf = keyframes
    nv = len(clock.trajectories)
    pos = np.zeros((len(kf), 3))
    vel = np.zeros((len(kf), 3))
    vid = clock.video[kf]
    for v, tr in enumerate(clock.trajectories):
        m = vid == v
        if m.any():
            pos[m], vel[m] = tr.at(clock.times[kf][m] + params[v])
    right = clock.right[kf] if clock.estimate_lever else None
    forward = clock.forward[kf] if clock.estimate_lever else None
    if right is not None and forward is not None:
        pos = pos + params[nv] * right + params[nv + 2] * forward
        pos[:, 2] += params[nv + 1]
    return pos, gnss_design(vel, vid, nv, right, forward)
