"""Camera poses from what is known (GNSS, heading, one mounting rotation) and tracks triangulated with them.

A locomotive camera's centre is known from GNSS at every key frame and its
attitude follows the body: forward along the heading (the bogie chord ingest
computes), pitched by the grade, no roll of its own.  What is not known is how
the camera is mounted on the body: ONE rotation per campaign,
``R_cam = R_mount · R_base``, where ``R_base`` looks straight along the body
(camera x = body right, y = body down, z = body forward).  It is estimated
here from the images, never assumed:

* the direction of travel seen by the camera (the epipole of two-view
  geometry between key frames a few metres apart) against the body's forward
  axis fixes its pitch and yaw;
* the ground under the track, triangulated from the same pair and scaled by the
  GNSS baseline, is a plane whose normal is the body's up axis: that fixes
  its roll (a track without cant; a canted curve tilts the normal, so the
  pairs' rotations are combined robustly).

Arrays only; the stage builds the COLMAP model from them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MountParams", "MountEstimate", "TriangulationParams", "Triangulated", "base_rotations", "estimate_mounting",
    "rotation_angle_deg", "triangulate_tracks",
]

Array = NDArray[np.float64]


def base_rotations(forward: Array) -> Array:
    """``(N, 3, 3)`` world→camera rotations of a camera looking straight along each body forward axis, without roll.

    Parameters
    ----------
    forward
        ``(N, 3)`` body forward axes in world coordinates (E, N, up), any length.

    Returns
    -------
    ndarray
        Rows: camera x (body right), camera y (body down), camera z (forward).
    """
    f = np.asarray(forward, dtype=np.float64).reshape(-1, 3)
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    up = np.cross(right, f)
    return np.stack([right, -up, f], axis=1)


def rotation_angle_deg(a: Array, b: Array) -> float:
    """Angle of the rotation ``a · bᵀ`` (degrees)."""
    c = (np.trace(np.asarray(a) @ np.asarray(b).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


@dataclass(frozen=True)
class MountParams:
    """Parameters of :func:`estimate_mounting`.

    Attributes
    ----------
    min_baseline_m, max_baseline_m
        GNSS baselines of the key-frame pairs used.
    max_pairs
        Most pairs used (from the start of the sequence).
    min_tracks
        Fewest common tracks of a pair.
    ransac_px
        RANSAC threshold of the essential matrix (pixels).
    plane_tol_m
        Distance from the ground plane within which a point is ground (m).
    max_range_m
        Points farther than this from the first camera are not used for the plane (m).
    seed
        Random seed of OpenCV's RANSAC.
    """

    min_baseline_m: float = 1.5
    max_baseline_m: float = 4.0
    max_pairs: int = 20
    min_tracks: int = 60
    ransac_px: float = 1.0
    plane_tol_m: float = 0.03
    max_range_m: float = 20.0
    seed: int = 0


@dataclass
class MountEstimate:
    """The camera mounting rotation and how well the pairs agreed on it.

    Attributes
    ----------
    rotation
        ``(3, 3)`` R_mount: camera = R_mount · base camera.
    pairs
        Key-frame pairs that gave an estimate.
    spread_deg
        Median angle of the pairs' estimates from the combined one.
    pitch_deg, yaw_deg, roll_deg
        The mounting as angles: optical axis pitched down, turned left, rolled clockwise seen from behind.
    """

    rotation: Array
    pairs: int
    spread_deg: float

    def angles_deg(self) -> tuple[float, float, float]:
        """``(pitch down, yaw left, roll)`` of ``R_mount = Rz(roll) · Rx(pitch) · Ry(yaw)`` (degrees)."""
        r = self.rotation
        # Rz(c) Rx(a) Ry(b): its last row is [-cos a sin b, sin a, cos a cos b], its middle column [-sin c cos a, cos c cos a, sin a].
        pitch = float(np.degrees(np.arcsin(np.clip(r[2, 1], -1.0, 1.0))))
        yaw = float(np.degrees(np.arctan2(-r[2, 0], r[2, 2])))
        roll = float(np.degrees(np.arctan2(-r[0, 1], r[1, 1])))
        return pitch, yaw, roll


def _wahba(a: Array, b: Array, w: Array) -> Array:
    """Rotation R minimising Σ w |a - R b|² (Kabsch)."""
    h = (b * w[:, None]).T @ a
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return np.asarray(vt.T @ np.diag([1.0, 1.0, d]) @ u.T)


def _rotation_mean(rs: list[Array]) -> Array:
    """Chordal L2 mean of rotations (projection of their sum onto SO(3))."""
    u, _, vt = np.linalg.svd(np.sum(rs, axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt)


def _ground_normal(x: Array, tol: float, rng: np.random.Generator) -> Array | None:
    """Unit normal (towards the camera at the origin) of the dominant plane of points ``x`` (RANSAC, then least squares)."""
    if len(x) < 30:
        return None
    best = np.zeros(len(x), bool)
    for _ in range(200):
        s = x[rng.choice(len(x), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs((x - s[0]) @ n) < tol
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 30:
        return None
    c = x[best].mean(axis=0)
    _, _, vt = np.linalg.svd(x[best] - c)
    n = vt[2]
    return n if n @ (-c) > 0 else -n


def estimate_mounting(
    pairs: list[tuple[Array, Array, Array, Array]], k: Array, params: MountParams | None = None
) -> MountEstimate | None:
    """Estimate the camera mounting rotation from key-frame pairs with known GNSS centres and body axes.

    Parameters
    ----------
    pairs
        Per pair ``(uv_a, uv_b, base_a, baseline)``: the common track pixels
        (OpenCV convention, ``(M, 2)`` each), the base rotation of image ``a``
        (:func:`base_rotations`) and the GNSS centre of ``b`` minus that of ``a``.
    k
        ``(3, 3)`` camera matrix of the (undistorted) images.
    params
        :class:`MountParams`; defaults when None.

    Returns
    -------
    MountEstimate or None
        None when no pair gave both the direction of travel and the ground plane.
    """
    import cv2

    p = params or MountParams()
    rng = np.random.default_rng(p.seed)
    kinv = np.linalg.inv(k)
    focal = float((k[0, 0] + k[1, 1]) / 2)
    estimates: list[Array] = []
    for uv_a, uv_b, base_a, baseline in pairs:
        if len(uv_a) < p.min_tracks:
            continue
        dist = float(np.linalg.norm(baseline))
        if not (p.min_baseline_m <= dist <= p.max_baseline_m):
            continue
        cv2.setRNGSeed(p.seed)
        e, inl = cv2.findEssentialMat(uv_a, uv_b, k, method=cv2.RANSAC, prob=0.999, threshold=p.ransac_px)
        if e is None or e.shape != (3, 3):
            continue
        _, r, t, inl2 = cv2.recoverPose(e, uv_a, uv_b, k, mask=inl.copy())
        good = inl2.reshape(-1) > 0
        if good.sum() < p.min_tracks:
            continue
        t = t.reshape(3)
        centre_b = -r.T @ t  # camera b's centre in camera a's frame (unit length)
        # Scale by the GNSS baseline and triangulate the inliers in camera a's frame.
        p_a = np.hstack([np.eye(3), np.zeros((3, 1))])
        p_b = np.hstack([r, t.reshape(3, 1) * dist])
        xa = (kinv @ np.column_stack([uv_a[good], np.ones(good.sum())]).T)[:2]
        xb = (kinv @ np.column_stack([uv_b[good], np.ones(good.sum())]).T)[:2]
        xh = cv2.triangulatePoints(p_a, p_b, xa, xb)
        x = (xh[:3] / xh[3]).T
        ok = (x[:, 2] > 0.5) & (np.linalg.norm(x, axis=1) < p.max_range_m)
        # Points whose rays are nearly parallel are too deep to trust for the plane.
        par = np.degrees(np.arccos(np.clip(np.sum(_unit(x) * _unit(x - centre_b * dist), axis=1), -1, 1)))
        ok &= par > np.degrees(1.5 / focal * 20)
        normal = _ground_normal(x[ok], p.plane_tol_m, rng)
        if normal is None:
            continue
        b_fwd = base_a @ (baseline / dist)
        b_up = np.array([0.0, -1.0, 0.0])  # body up in base-camera axes
        estimates.append(_wahba(np.stack([centre_b, normal]), np.stack([b_fwd, b_up]), np.array([1.0, 1.0])))
        if len(estimates) >= p.max_pairs:
            break
    if not estimates:
        return None
    mean = _rotation_mean(estimates)
    # Robust: drop the pairs far from the median agreement, then average again.
    ang = np.array([rotation_angle_deg(e, mean) for e in estimates])
    keep = ang <= max(3.0 * float(np.median(ang)), 0.05)
    mean = _rotation_mean([e for e, kp in zip(estimates, keep) if kp])
    spread = float(np.median([rotation_angle_deg(e, mean) for e in estimates]))
    return MountEstimate(mean, int(keep.sum()), spread)


def _unit(v: Array) -> Array:
    return np.asarray(v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12))


@dataclass(frozen=True)
class TriangulationParams:
    """Parameters of :func:`triangulate_tracks`.

    Attributes
    ----------
    max_reproj_px
        Observations reprojecting worse than this are dropped (pixels).
    min_angle_deg
        Tracks whose widest ray angle is smaller are dropped.
    max_range_m
        Points farther than this from every camera that sees them are dropped (m).
    min_views
        Fewest observations a triangulated track keeps.
    """

    max_reproj_px: float = 2.0
    min_angle_deg: float = 1.0
    max_range_m: float = 40.0
    min_views: int = 2


@dataclass
class Triangulated:
    """Triangulated tracks and the observations kept.

    Attributes
    ----------
    xyz
        ``(P, 3)`` points.
    track
        ``(P,)`` id of each point's track.
    obs
        ``(M,)`` bool: which of the input observations support their point.
    """

    xyz: Array
    track: NDArray[np.int64]
    obs: NDArray[np.bool_]


def _midpoints(cam: NDArray[np.int64], trk: NDArray[np.int64], n: int, centres: Array, dirs: Array, use: NDArray[np.bool_]) -> Array:
    """Least-squares intersection of each track's rays (the point nearest to all of them)."""
    proj = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
    a = np.zeros((n, 3, 3))
    b = np.zeros((n, 3))
    np.add.at(a, trk[use], proj[use])
    np.add.at(b, trk[use], np.einsum("mij,mj->mi", proj[use], centres[cam[use]]))
    a += np.eye(3)[None] * 1e-12
    return np.asarray(np.linalg.solve(a, b[..., None])[..., 0])


def triangulate_tracks(
    cam: NDArray[np.int64], trk: NDArray[np.int64], uv: Array, k: Array, rotations: Array, centres: Array,
    params: TriangulationParams | None = None,
) -> Triangulated:
    """Triangulate tracks with known poses: ray intersection, then observations that reproject badly dropped, twice.

    Parameters
    ----------
    cam, trk, uv
        Per observation: camera index, track id (0..T-1), pixel (same convention as ``k``).
    k
        ``(3, 3)`` camera matrix.
    rotations, centres
        ``(N, 3, 3)`` world→camera rotations and ``(N, 3)`` centres.
    params
        :class:`TriangulationParams`; defaults when None.

    Returns
    -------
    Triangulated
        The points of tracks still seen twice with a wide enough angle.
    """
    p = params or TriangulationParams()
    cam = np.asarray(cam, dtype=np.int64)
    trk = np.asarray(trk, dtype=np.int64)
    n = int(trk.max()) + 1 if len(trk) else 0
    rays = (np.linalg.inv(k) @ np.column_stack([uv, np.ones(len(uv))]).T).T
    dirs = _unit(np.einsum("mji,mj->mi", rotations[cam], rays))  # Rᵀ · ray: world directions
    use = np.ones(len(trk), bool)
    xyz = np.zeros((n, 3))
    for _ in range(3):
        xyz = _midpoints(cam, trk, n, centres, dirs, use)
        xc = np.einsum("mij,mj->mi", rotations[cam], xyz[trk] - centres[cam])
        depth = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = (k @ xc.T).T
            px = proj[:, :2] / proj[:, 2:3]
        err = np.linalg.norm(px - uv, axis=1)
        use = use & (depth > 0) & (err <= p.max_reproj_px) & (np.linalg.norm(xc, axis=1) <= p.max_range_m)
    count = np.bincount(trk[use], minlength=n)
    # Widest angle between a track's rays: between its first and last kept ray suffices for a forward-moving camera.
    first = np.full(n, -1)
    last = np.full(n, -1)
    order = np.flatnonzero(use)
    first[trk[order[::-1]]] = order[::-1]
    last[trk[order]] = order
    has = count >= max(p.min_views, 2)
    ang = np.zeros(n)
    ang[has] = np.degrees(np.arccos(np.clip(np.sum(dirs[first[has]] * dirs[last[has]], axis=1), -1.0, 1.0)))
    good = has & (ang >= p.min_angle_deg) & np.all(np.isfinite(xyz), axis=1)
    ids = np.flatnonzero(good).astype(np.int64)
    return Triangulated(xyz[ids], ids, use & good[trk])
