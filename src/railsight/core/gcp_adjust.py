"""Bundle adjustment constrained by GNSS camera centres and ground control points (pure NumPy/SciPy).

Why this exists: pycolmap 4.2.1 cannot add GCP observations to an image that
already has ``points2D`` (``image.cc:83 Check failed: points2D_.empty()``), so
COLMAP's own bundle adjuster cannot see the control.  This module solves the
same problem with :func:`scipy.optimize.least_squares` on arrays taken from
the model:

* unknowns: every camera's centre ``C`` and rotation vector ``r``
  (``x_cam = R(r) (X - C)``, so a GNSS prior touches only ``C``) and the
  selected tie points ``X``;
* residuals, each divided by its standard deviation so that one robust loss
  (in sigma units) suits them all:

  - tie-point reprojections (pixels / ``tie_sigma_px``),
  - GNSS camera-centre priors (metres / ``prior_sigma_m``), optionally moved
    by a few global unknowns (clock-offset correction along the trajectory,
    lever arm) that have priors of their own,
  - GCP reprojections of the surveyed (fixed) GCP coordinates
    (pixels / ``gcp_sigma_px``).

The Jacobian is analytic and sparse (each reprojection row touches one camera
and one point), so the trust-region solver with LSMR stays fast for tens of
thousands of unknowns.  Coordinates are local metres (never raw UTM).  Check
points must never be passed in: they measure the result.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

__all__ = ["AdjustmentResult", "adjust_bundle", "poses_from_cam_from_world", "cam_from_world_from_poses"]

Array = NDArray[np.float64]
Index = NDArray[np.integer[Any]]  # camera, point and row indices


@dataclass
class AdjustmentResult:
    """Outcome of :func:`adjust_bundle`.

    Attributes
    ----------
    rotations
        ``(N, 3, 3)`` adjusted world→camera rotations.
    centres
        ``(N, 3)`` adjusted camera centres (world).
    points
        ``(M, 3)`` adjusted tie points.
    success
        Whether the solver reported convergence.
    iterations
        Function evaluations used (both passes).
    tie_rms_px, gnss_rms_m, gcp_rms_px
        RMS of each residual group after the adjustment (NaN when a group is empty);
        ``*_before`` the same before it.
    message
        The solver's message.
    params
        ``(P,)`` the adjusted GNSS corrections (see ``gnss_design`` of
        :func:`adjust_bundle`; empty when none).
    """

    rotations: Array
    centres: Array
    points: Array
    success: bool
    iterations: int
    tie_rms_px: float
    gnss_rms_m: float
    gcp_rms_px: float
    tie_rms_px_before: float
    gnss_rms_m_before: float
    gcp_rms_px_before: float
    message: str
    params: Array = field(default_factory=lambda: np.zeros(0))

    def to_dict(self) -> dict[str, object]:
        """JSON-ready statistics (no arrays)."""

        def f(x: float) -> float | None:
            return None if not np.isfinite(x) else round(float(x), 5)

        return {
            "success": bool(self.success),
            "iterations": int(self.iterations),
            "tie_rms_px": f(self.tie_rms_px),
            "gnss_rms_m": f(self.gnss_rms_m),
            "gcp_rms_px": f(self.gcp_rms_px),
            "tie_rms_px_before": f(self.tie_rms_px_before),
            "gnss_rms_m_before": f(self.gnss_rms_m_before),
            "gcp_rms_px_before": f(self.gcp_rms_px_before),
            "message": self.message,
        }


def poses_from_cam_from_world(rotations: ArrayLike, translations: ArrayLike) -> tuple[Array, Array]:
    """World→camera ``(R, t)`` → (rotation vectors, camera centres ``C = -Rᵀ t``)."""
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    centres = -np.einsum("nji,nj->ni", r, t)
    return Rotation.from_matrix(r).as_rotvec(), centres


def cam_from_world_from_poses(rotvecs: ArrayLike, centres: ArrayLike) -> tuple[Array, Array]:
    """(rotation vectors, centres) → world→camera ``(R, t = -R C)``."""
    r = Rotation.from_rotvec(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 3)).as_matrix()
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    return r, -np.einsum("nij,nj->ni", r, c)


def _skew(v: Array) -> Array:
    """``(L, 3)`` → ``(L, 3, 3)`` cross-product matrices."""
    s = np.zeros(v.shape[:-1] + (3, 3))
    s[..., 0, 1], s[..., 0, 2] = -v[..., 2], v[..., 1]
    s[..., 1, 0], s[..., 1, 2] = v[..., 2], -v[..., 0]
    s[..., 2, 0], s[..., 2, 1] = -v[..., 1], v[..., 0]
    return s


def _rms(v: Array) -> float:
    v = v.reshape(len(v), -1) if v.size else v
    return float(np.sqrt(np.mean(np.sum(v * v, axis=1)))) if len(v) else float("nan")


def adjust_bundle(
    intrinsics: ArrayLike,
    rotations: ArrayLike,
    translations: ArrayLike,
    points: ArrayLike,
    obs_camera: ArrayLike,
    obs_point: ArrayLike,
    obs_uv: ArrayLike,
    *,
    gnss_centres: ArrayLike | None = None,
    gcp_xyz: ArrayLike | None = None,
    gcp_obs_camera: ArrayLike | None = None,
    gcp_obs_point: ArrayLike | None = None,
    gcp_obs_uv: ArrayLike | None = None,
    gnss_design: ArrayLike | None = None,
    param_prior: ArrayLike | None = None,
    param_sigma: ArrayLike | None = None,
    param_start: ArrayLike | None = None,
    tie_sigma_px: float = 1.0,
    prior_sigma_m: float = 0.05,
    gcp_sigma_px: float = 0.5,
    loss: str = "huber",
    loss_scale: float = 2.0,
    max_nfev: int = 50,
) -> AdjustmentResult:
    """Adjust camera poses and tie points under tie, GNSS and GCP residuals.

    Parameters
    ----------
    intrinsics
        ``(3, 3)`` pinhole matrix shared by all cameras, or ``(N, 3, 3)`` one per
        camera.  Pixel coordinates of all observations must use the same
        convention as these matrices.
    rotations, translations
        ``(N, 3, 3)`` and ``(N, 3)`` initial world→camera poses.
    points
        ``(M, 3)`` initial tie points (M may be 0).
    obs_camera, obs_point, obs_uv
        Tie observations: camera index, point index, ``(L, 2)`` pixel.
    gnss_centres
        ``(N, 3)`` GNSS camera centres (NaN rows: no prior); None: no priors.
    gcp_xyz
        ``(G, 3)`` surveyed GCP coordinates, held fixed (they define the datum).
    gcp_obs_camera, gcp_obs_point, gcp_obs_uv
        GCP image observations: camera index, GCP index, ``(K, 2)`` pixel.
    gnss_design
        ``(N, 3, P)``: P global unknowns ``p`` that move the GNSS priors,
        ``C_i ≈ g_i + D_i p`` (a clock-offset correction along the trajectory's
        velocity, a lever arm's lateral and vertical parts); None: none.
    param_prior, param_sigma
        ``(P,)`` prior value and standard deviation of ``p`` (default 0 and 1).
    param_start
        ``(P,)`` where ``p`` starts (default: its prior).  The priors of
        :func:`gnss_design`'s corrections are ingest's values, which may be
        metres along the track from where the GCPs put the cameras: started
        there, the solver spends its iterations walking back (seen: 40
        iterations, unconverged, GCPs 10 cm off).
    tie_sigma_px, prior_sigma_m, gcp_sigma_px
        Standard deviations that weight the three residual groups.
    loss, loss_scale
        SciPy robust loss and its scale in sigma units (applied to every
        whitened residual: mismatched tie points and GNSS outliers both lose weight).
    max_nfev
        Most solver iterations.

    Returns
    -------
    AdjustmentResult
        Adjusted poses and points with residual statistics.

    Raises
    ------
    ValueError
        If the arrays do not fit together or no residual constrains the gauge.
    """
    rot0 = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    n = len(rot0)
    rv0, c0 = poses_from_cam_from_world(rot0, translations)
    x0_pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    m = len(x0_pts)
    k = np.asarray(intrinsics, dtype=np.float64)
    k_all = np.broadcast_to(k, (n, 3, 3)) if k.ndim == 2 else k.reshape(n, 3, 3)
    oc = np.asarray(obs_camera, dtype=np.int64).reshape(-1)
    op = np.asarray(obs_point, dtype=np.int64).reshape(-1)
    ouv = np.asarray(obs_uv, dtype=np.float64).reshape(-1, 2)
    if not (len(oc) == len(op) == len(ouv)):
        raise ValueError("obs_camera, obs_point and obs_uv differ in length")
    if len(oc) and (oc.max() >= n or op.max() >= m or oc.min() < 0 or op.min() < 0):
        raise ValueError("an observation refers to a camera or point that does not exist")
    g = np.full((n, 3), np.nan) if gnss_centres is None else np.asarray(gnss_centres, dtype=np.float64).reshape(n, 3)
    has_g = np.all(np.isfinite(g), axis=1)
    gi = np.flatnonzero(has_g)
    gx = np.zeros((0, 3)) if gcp_xyz is None else np.asarray(gcp_xyz, dtype=np.float64).reshape(-1, 3)
    gc = np.zeros(0, np.int64) if gcp_obs_camera is None else np.asarray(gcp_obs_camera, dtype=np.int64).reshape(-1)
    gp = np.zeros(0, np.int64) if gcp_obs_point is None else np.asarray(gcp_obs_point, dtype=np.int64).reshape(-1)
    guv = np.zeros((0, 2)) if gcp_obs_uv is None else np.asarray(gcp_obs_uv, dtype=np.float64).reshape(-1, 2)
    if not (len(gc) == len(gp) == len(guv)):
        raise ValueError("gcp_obs_camera, gcp_obs_point and gcp_obs_uv differ in length")
    if len(gc) and (gc.max() >= n or gp.max() >= len(gx)):
        raise ValueError("a GCP observation refers to a camera or GCP that does not exist")
    if len(gi) < 3 and len(np.unique(gp)) < 3:
        # Without 3 GNSS centres or 3 GCPs the similarity gauge (7 dof) is free.
        raise ValueError("fewer than 3 GNSS centres and fewer than 3 GCPs: the datum is undetermined")

    n_cam = 6 * n
    lt, lg, lk = len(oc), len(gi), len(gc)
    dmat = np.zeros((n, 3, 0)) if gnss_design is None else np.asarray(gnss_design, dtype=np.float64).reshape(n, 3, -1)
    npar = dmat.shape[2]
    p_prior = np.zeros(npar) if param_prior is None else np.asarray(param_prior, dtype=np.float64).reshape(npar)
    p_sigma = np.ones(npar) if param_sigma is None else np.asarray(param_sigma, dtype=np.float64).reshape(npar)
    n_x = n_cam + 3 * m

    def unpack(x: Array) -> tuple[Array, Array, Array]:
        cams = x[:n_cam].reshape(n, 6)
        return cams[:, :3], cams[:, 3:], x[n_cam:n_x].reshape(m, 3)

    def gnss_of(x: Array) -> Array:
        # GNSS priors moved by the global corrections (clock, lever arm).
        return g + dmat @ x[n_x:] if npar else g

    def reproj(rmat: Array, cen: Array, cam: Index, xyz: Array, uv: Array, sigma: float) -> tuple[Array, Array, Array, Array]:
        # x_cam = R (X - C); pixel = K x_cam / z.  Returns residuals and their
        # derivatives w.r.t. the rotation-vector perturbation, C and X.
        d = xyz - cen[cam]
        r = rmat[cam]
        xc = np.einsum("lij,lj->li", r, d)
        kk = k_all[cam]
        z = xc[:, 2]
        z = np.where(np.abs(z) < 1e-9, 1e-9, z)
        p = np.einsum("lij,lj->li", kk, xc)
        uvp = p[:, :2] / p[:, 2:3]
        res = (uvp - uv) / sigma
        # d(pixel)/d(xc): K is upper-triangular with K[2] = (0, 0, 1), so p[2] = z.
        inv_z = 1.0 / z
        j_p = np.zeros((len(cam), 2, 3))
        j_p[:, 0, :] = (kk[:, 0, :] - uvp[:, 0:1] * kk[:, 2, :]) * inv_z[:, None]
        j_p[:, 1, :] = (kk[:, 1, :] - uvp[:, 1:2] * kk[:, 2, :]) * inv_z[:, None]
        j_p /= sigma
        # Left perturbation R ← exp([w]) R: d(xc)/dw = -[R(X - C)]×.
        j_w = -np.einsum("lij,ljk->lik", j_p, _skew(xc))
        j_x = np.einsum("lij,ljk->lik", j_p, r)
        return res.reshape(-1), j_w, -j_x, j_x

    # Rotations are stored as rotation vectors; jac() maps the analytic
    # world-frame perturbation derivative through the left Jacobian of SO(3).
    def rotations_of(rv: Array) -> Array:
        return Rotation.from_rotvec(rv).as_matrix()

    def fun(x: Array) -> Array:
        rv, cen, xyz = unpack(x)
        rmat = rotations_of(rv)
        parts = []
        if lt:
            parts.append(reproj(rmat, cen, oc, xyz[op], ouv, tie_sigma_px)[0])
        if lg:
            parts.append(((cen[gi] - gnss_of(x)[gi]) / prior_sigma_m).reshape(-1))
        if lk:
            parts.append(reproj(rmat, cen, gc, gx[gp], guv, gcp_sigma_px)[0])
        if npar:
            parts.append((x[n_x:] - p_prior) / p_sigma)
        return np.concatenate(parts) if parts else np.zeros(0)

    def rotvec_left_jacobian_inv(rv: Array) -> Array:
        # Maps a left (world-frame) perturbation w to the rotation-vector change:
        # exp(w) exp(r) = exp(r + J_l(r)^-1 w); J_l^-1 = I - [r]/2 + (1/θ² - (1+cosθ)/(2θ sinθ)) [r]².
        theta = np.linalg.norm(rv, axis=1)
        s = _skew(rv)
        small = theta < 1e-6
        th = np.where(small, 1.0, theta)
        coef = np.where(small, 1.0 / 12.0, 1.0 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(th)))
        return np.eye(3)[None] - 0.5 * s + coef[:, None, None] * (s @ s)

    def jac(x: Array) -> sparse.csr_matrix:
        rv, cen, xyz = unpack(x)
        rmat = rotations_of(rv)
        # d(residual)/d(rotvec) = d/dw · dw/drv with dw/drv = J_l(r) = inverse of the map above.
        jl = np.linalg.inv(rotvec_left_jacobian_inv(rv))
        rows: list[Index] = []
        cols: list[Index] = []
        vals: list[Array] = []
        row0 = 0

        def add_reproj(cam: Index, pidx: Index | None, xyz_obs: Array, uv: Array, sigma: float) -> None:
            nonlocal row0
            _, j_w, j_c, j_x = reproj(rmat, cen, cam, xyz_obs, uv, sigma)
            j_r = np.einsum("lij,ljk->lik", j_w, jl[cam])
            nl = len(cam)
            r_idx = row0 + 2 * np.arange(nl)[:, None, None] + np.arange(2)[None, :, None]  # (L, 2, 1)
            for blk, base in ((j_r, 6 * cam), (j_c, 6 * cam + 3)):
                rows.append(np.broadcast_to(r_idx, (nl, 2, 3)).reshape(-1))
                cols.append(np.broadcast_to(base[:, None, None] + np.arange(3)[None, None, :], (nl, 2, 3)).reshape(-1))
                vals.append(blk.reshape(-1))
            if pidx is not None:
                rows.append(np.broadcast_to(r_idx, (nl, 2, 3)).reshape(-1))
                cols.append(np.broadcast_to(n_cam + 3 * pidx[:, None, None] + np.arange(3)[None, None, :], (nl, 2, 3)).reshape(-1))
                vals.append(j_x.reshape(-1))
            row0 += 2 * nl

        if lt:
            add_reproj(oc, op, xyz[op], ouv, tie_sigma_px)
        if lg:
            r_idx = row0 + np.arange(3 * lg)
            rows.append(r_idx)
            cols.append((6 * gi[:, None] + 3 + np.arange(3)[None, :]).reshape(-1))
            vals.append(np.full(3 * lg, 1.0 / prior_sigma_m))
            if npar:
                # Dense columns of the global corrections: d(C - g - D p)/dp = -D.
                rows.append(np.repeat(r_idx, npar))
                cols.append(np.tile(n_x + np.arange(npar), 3 * lg))
                vals.append((-dmat[gi] / prior_sigma_m).reshape(-1))
            row0 += 3 * lg
        if lk:
            add_reproj(gc, None, gx[gp], guv, gcp_sigma_px)
        if npar:
            rows.append(row0 + np.arange(npar))
            cols.append(n_x + np.arange(npar))
            vals.append(1.0 / p_sigma)
            row0 += npar
        return sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(row0, n_x + npar)
        )

    p_start = p_prior if param_start is None else np.asarray(param_start, dtype=np.float64).reshape(npar)
    x0 = np.concatenate([np.column_stack([rv0, c0]).reshape(-1), x0_pts.reshape(-1), p_start])

    def stats(x: Array) -> tuple[float, float, float]:
        rv, cen, xyz = unpack(x)
        rmat = rotations_of(rv)
        t = reproj(rmat, cen, oc, xyz[op], ouv, 1.0)[0].reshape(-1, 2) if lt else np.zeros((0, 2))
        gg = cen[gi] - gnss_of(x)[gi] if lg else np.zeros((0, 3))
        kk = reproj(rmat, cen, gc, gx[gp], guv, 1.0)[0].reshape(-1, 2) if lk else np.zeros((0, 2))
        return _rms(t), _rms(gg), _rms(kk)

    before = stats(x0)
    # Plain least squares first: started far from the GCPs (tens of sigma), a
    # robust loss gives their residuals almost no curvature and the solver
    # stalls.  The robust pass then starts from that solution, where only true
    # outliers (mismatched tie points, GNSS jumps) have large residuals.
    sol = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", max_nfev=max_nfev, xtol=1e-10, ftol=1e-8)
    nfev = int(sol.nfev)
    if loss != "linear":
        sol = least_squares(
            fun, sol.x, jac=jac, method="trf", tr_solver="lsmr", loss=loss, f_scale=loss_scale,
            max_nfev=max_nfev, xtol=1e-10, ftol=1e-8,
        )
        nfev += int(sol.nfev)
    after = stats(sol.x)
    rv, cen, xyz = unpack(sol.x)
    return AdjustmentResult(
        rotations=rotations_of(rv), centres=cen.copy(), points=xyz.copy(), success=bool(sol.success),
        iterations=nfev, tie_rms_px=after[0], gnss_rms_m=after[1], gcp_rms_px=after[2],
        tie_rms_px_before=before[0], gnss_rms_m_before=before[1], gcp_rms_px_before=before[2], message=str(sol.message),
        params=sol.x[n_x:].copy(),
    )
