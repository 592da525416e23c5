"""KLT tracks, the mounting estimate and the triangulation of the posed path, on synthetic data with a known answer."""

from __future__ import annotations

import numpy as np

from railsight.core.klt_tracks import KltParams, track_sequence
from railsight.core.posed_mapping import (
    MountParams,
    base_rotations,
    estimate_mounting,
    rotation_angle_deg,
    triangulate_tracks,
)


def _texture(seed: int, shape: tuple[int, int] = (360, 480)) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (shape[0] // 4, shape[1] // 4)).astype(np.float32)
    img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)


def test_tracks_follow_a_known_shift_and_respect_the_mask() -> None:
    import cv2

    base = _texture(3, (400, 560))
    shift = np.array([3.25, 5.5])  # px per image, sub-pixel
    frames = []
    mask = np.zeros((360, 480), np.uint8)
    mask[100:, :] = 255  # features only below row 100
    for k in range(4):
        m = np.float32([[1, 0, -(40 - shift[0] * k)], [0, 1, -(20 - shift[1] * k)]])
        # Image k shows the texture moved by k * shift.
        frames.append((cv2.warpAffine(base, m, (480, 360), flags=cv2.INTER_CUBIC), mask))
    tracks = track_sequence(frames, KltParams(max_corners=300))
    assert tracks.n_images == 4 and tracks.n_tracks > 100
    assert np.all(tracks.uv[:, 1] >= 100 - 1)  # nothing outside the mask
    uv0, uv1, _ = tracks.common(0, 1)
    d = uv1 - uv0
    assert len(d) > 100
    assert np.median(np.abs(d - shift), axis=0).max() < 0.05, np.median(d, axis=0)


def test_forward_backward_check_cuts_tracks_on_an_unrelated_image() -> None:
    mask = np.full((360, 480), 255, np.uint8)
    tracks = track_sequence([(_texture(1), mask), (_texture(2), mask)], KltParams(max_corners=300))
    # Into an image with other content KLT still "converges" for most points; the check cuts all but a few
    # (the triangulation's reprojection test removes what is left).
    assert len(tracks.common(0, 1)[0]) < 0.1 * 300


def _ground_scene(mount: np.ndarray, n_cams: int = 6, step_m: float = 2.0, seed: int = 0, noise_px: float = 0.2) -> tuple:
    rng = np.random.default_rng(seed)
    heading = np.radians(35.0)
    fwd = np.array([np.sin(heading), np.cos(heading), 0.0])
    right = np.array([np.cos(heading), -np.sin(heading), 0.0])
    centres = np.array([[10.0, 20.0, 3.0] + fwd * step_m * i for i in range(n_cams)])
    base = base_rotations(np.repeat(fwd[None], n_cams, axis=0))
    rot = mount[None] @ base
    along = rng.uniform(5, 30 + step_m * n_cams, 3000)
    across = rng.uniform(-5, 5, 3000)
    pts = centres[0] + along[:, None] * fwd + across[:, None] * right
    pts[:, 2] = 0.0 + rng.normal(0, 0.005, len(pts))  # flat ground 3 m below the camera
    k = np.array([[800.0, 0, 480], [0, 800.0, 270], [0, 0, 1]])
    cam, trk, uv = [], [], []
    for i in range(n_cams):
        xc = (pts - centres[i]) @ rot[i].T
        px = (xc @ k.T)[:, :2] / xc[:, 2:3]
        ok = (xc[:, 2] > 1) & (px[:, 0] >= 0) & (px[:, 0] < 960) & (px[:, 1] >= 0) & (px[:, 1] < 540)
        cam.append(np.full(ok.sum(), i))
        trk.append(np.flatnonzero(ok))
        uv.append(px[ok] + rng.normal(0, noise_px, (ok.sum(), 2)))
    return k, rot, centres, base, pts, np.concatenate(cam), np.concatenate(trk), np.concatenate(uv)


def _rz_rx_ry(roll: float, pitch: float, yaw: float) -> np.ndarray:
    c, s = np.cos, np.sin
    rz = np.array([[c(roll), -s(roll), 0], [s(roll), c(roll), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, c(pitch), -s(pitch)], [0, s(pitch), c(pitch)]])
    ry = np.array([[c(yaw), 0, s(yaw)], [0, 1, 0], [-s(yaw), 0, c(yaw)]])
    return rz @ rx @ ry


def test_mounting_recovered_from_epipole_and_ground_plane() -> None:
    mount = _rz_rx_ry(np.radians(1.5), np.radians(14.0), np.radians(-2.0))
    k, _rot, centres, base, _pts, cam, trk, uv = _ground_scene(mount)
    pairs = []
    for a in range(len(centres) - 1):
        b = a + 1
        ia, ib = trk[cam == a], trk[cam == b]
        common, xa, xb = np.intersect1d(ia, ib, return_indices=True)
        pairs.append((uv[cam == a][xa], uv[cam == b][xb], base[a], centres[b] - centres[a]))
    est = estimate_mounting(pairs, k, MountParams(min_baseline_m=1.0, max_baseline_m=3.0))
    assert est is not None and est.pairs >= 3
    # Forward motion conditions each pair's epipole poorly (about 0.8 degrees apart here): their mean is the estimate.
    assert rotation_angle_deg(est.rotation, mount) < 0.5
    pitch, yaw, roll = est.angles_deg()
    assert abs(pitch - 14.0) < 0.5 and abs(yaw + 2.0) < 0.5 and abs(roll - 1.5) < 0.5


def test_triangulation_with_known_poses_recovers_the_ground() -> None:
    mount = _rz_rx_ry(0.0, np.radians(12.0), 0.0)
    k, rot, centres, _base, pts, cam, trk, uv = _ground_scene(mount)
    uv = uv.copy()
    uv[::50] += 25.0  # gross outliers must be dropped, not averaged in
    tri = triangulate_tracks(cam, trk, uv, k, rot, centres)
    assert len(tri.xyz) > 1000
    # Relative to the range from the nearest camera: forward motion measures depth as range² · σ / (f · baseline).
    err = np.linalg.norm(tri.xyz - pts[tri.track], axis=1)
    rng = np.min(np.linalg.norm(pts[tri.track][:, None] - centres[None], axis=2), axis=1)
    rel = err / rng
    # 0.2 px of noise, 2 m baselines at up to 40 m: a few tenths of a per cent (0.28 % median measured).
    assert np.median(rel) < 0.005 and np.percentile(rel, 95) < 0.03, (np.median(rel), np.percentile(rel, 95))
    assert not tri.obs[::50].any()



def test_triangulation_is_exact_without_noise() -> None:
    mount = _rz_rx_ry(np.radians(-0.7), np.radians(9.0), np.radians(1.0))
    k, rot, centres, _base, pts, cam, trk, uv = _ground_scene(mount, noise_px=0.0)
    tri = triangulate_tracks(cam, trk, uv, k, rot, centres)
    assert len(tri.xyz) > 1000
    assert np.abs(tri.xyz - pts[tri.track]).max() < 1e-6
