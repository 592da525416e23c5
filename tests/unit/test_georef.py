"""Similarity fits and triangulation of :mod:`railsight.core.georef` on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from railsight.core.gcp_adjust import adjust_bundle, cam_from_world_from_poses, poses_from_cam_from_world
from railsight.core.georef import Similarity, fit_similarity_robust, project_points, triangulate_dlt, triangulate_point, umeyama


def _random_similarity(rng: np.random.Generator) -> Similarity:
    return Similarity(float(rng.uniform(0.5, 2.0)), Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(0, 50, 3))


def test_umeyama_recovers_an_exact_similarity() -> None:
    rng = np.random.default_rng(1)
    t = _random_similarity(rng)
    x = rng.normal(0, 10, (12, 3))
    fit = umeyama(x, t.apply(x))
    assert fit.scale == pytest.approx(t.scale, rel=1e-10)
    np.testing.assert_allclose(fit.rotation, t.rotation, atol=1e-10)
    np.testing.assert_allclose(fit.translation, t.translation, atol=1e-8)
    np.testing.assert_allclose(fit.inverse().apply(t.apply(x)), x, atol=1e-8)
    np.testing.assert_allclose(fit.compose(fit.inverse()).matrix(), np.eye(4), atol=1e-10)


def test_umeyama_never_returns_a_reflection() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(0, 1, (6, 3))
    y = x * np.array([1, 1, -1])  # a mirror image
    assert np.linalg.det(umeyama(x, y).rotation) == pytest.approx(1.0)


def test_umeyama_rejects_degenerate_input() -> None:
    with pytest.raises(ValueError):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(ValueError):
        umeyama(line, line)


def test_robust_fit_ignores_gross_outliers() -> None:
    rng = np.random.default_rng(3)
    t = _random_similarity(rng)
    x = rng.normal(0, 20, (15, 3))
    y = t.apply(x) + rng.normal(0, 0.01, x.shape)
    y[[2, 7]] += np.array([[3.0, 0, 0], [0, -5.0, 2.0]])
    fit = fit_similarity_robust(x, y, threshold=0.1)
    assert not fit.inliers[2] and not fit.inliers[7] and fit.inliers.sum() == 13
    assert fit.rmse < 0.03
    np.testing.assert_allclose(fit.transform.apply(x[:1]), t.apply(x[:1]), atol=0.03)


def test_robust_fit_with_few_points_tries_every_triple() -> None:
    rng = np.random.default_rng(4)
    t = _random_similarity(rng)
    x = rng.normal(0, 20, (5, 3))
    y = t.apply(x)
    y[0] += 10
    fit = fit_similarity_robust(x, y, threshold=0.05)
    assert fit.inliers.tolist() == [False, True, True, True, True]


def _cameras(n: int) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Cameras driving along +y, looking forward and down (like the locomotive camera)."""
    k = np.array([[800.0, 0, 480], [0, 800.0, 270], [0, 0, 1]])
    ks, rs, ts = [], [], []
    base = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # camera z = world +y, camera y = world -z
    tilt = Rotation.from_euler("x", 15, degrees=True).as_matrix()
    for i in range(n):
        r = tilt @ base
        c = np.array([0.0, 1.5 * i, 2.5])
        ks.append(k)
        rs.append(r)
        ts.append(-r @ c)
    return ks, rs, ts


def test_triangulation_of_a_ground_target() -> None:
    ks, rs, ts = _cameras(6)
    x = np.array([3.0, 20.0, 0.0])
    uv = np.vstack([project_points(x, k, r, t) for k, r, t in zip(ks, rs, ts)])
    rng = np.random.default_rng(5)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    ps = [k @ np.column_stack([r, t]) for k, r, t in zip(ks, rs, ts)]
    assert np.linalg.norm(triangulate_dlt(ps, uv) - x) < 1e-6
    tri = triangulate_point(ks, rs, ts, noisy)
    assert tri is not None and tri.inliers.all()
    assert np.linalg.norm(tri.xyz - x) < 0.05
    assert tri.rms_px < 1.0


def test_triangulation_drops_a_wrong_observation() -> None:
    ks, rs, ts = _cameras(6)
    x = np.array([-3.0, 25.0, 0.0])
    uv = np.vstack([project_points(x, k, r, t) for k, r, t in zip(ks, rs, ts)])
    uv[3] += [40.0, -25.0]
    tri = triangulate_point(ks, rs, ts, uv, max_error_px=3.0)
    assert tri is not None and not tri.inliers[3] and tri.inliers.sum() == 5
    assert np.linalg.norm(tri.xyz - x) < 1e-4


def test_triangulation_needs_two_views() -> None:
    ks, rs, ts = _cameras(1)
    assert triangulate_point(ks, rs, ts, np.array([[480.0, 300.0]])) is None


# --------------------------------------------------------------------------- GCP-constrained bundle adjustment (core.gcp_adjust)

K_BA = np.array([[500.0, 0.0, 480.0], [0.0, 500.0, 270.0], [0.0, 0.0, 1.0]])


def _ba_scene(seed: int = 0, n: int = 12, m: int = 300):
    """A forward-moving camera 2.5 m above a 6 m wide corridor, looking down the track (as on a locomotive)."""
    rng = np.random.default_rng(seed)
    centres = np.column_stack([np.zeros(n), np.arange(n) * 1.5, np.full(n, 2.5)])
    # Camera axes: x = east, y = image down, z = forward (north) tilted 15° down.
    tilt = np.radians(15)
    fwd = np.array([0.0, np.cos(tilt), -np.sin(tilt)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    r_wc = np.stack([right, down, fwd])  # rows: camera axes in world → world→camera rotation
    rots = np.repeat(r_wc[None], n, axis=0)
    pts = np.column_stack([rng.uniform(-3, 3, m), rng.uniform(3, n * 1.5 + 12, m), rng.uniform(-0.3, 0.5, m)])
    gcps = np.array([[-2.0, 6.0, 0.0], [2.0, 10.0, 0.0], [-2.0, 14.0, 0.0], [2.0, 19.0, 0.0]])
    return rng, rots, centres, pts, gcps


def _ba_observe(rots, centres, pts, rng, sigma_px):
    oc, op, uv = [], [], []
    for i, (r, c) in enumerate(zip(rots, centres)):
        xc = (pts - c) @ r.T
        p = xc @ K_BA.T
        px = p[:, :2] / p[:, 2:3]
        ok = (xc[:, 2] > 1.0) & (xc[:, 2] < 25) & (px[:, 0] > 0) & (px[:, 0] < 960) & (px[:, 1] > 0) & (px[:, 1] < 540)
        for j in np.flatnonzero(ok):
            oc.append(i)
            op.append(j)
            uv.append(px[j] + rng.normal(0, sigma_px, 2))
    return np.asarray(oc), np.asarray(op), np.asarray(uv)


def test_pose_conversions_round_trip() -> None:
    rng = np.random.default_rng(1)
    r = Rotation.random(4, random_state=2).as_matrix()
    t = rng.normal(size=(4, 3))
    rv, c = poses_from_cam_from_world(r, t)
    r2, t2 = cam_from_world_from_poses(rv, c)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)


def test_recovers_poses_and_points_with_gcps_and_gnss() -> None:
    rng, rots, centres, pts, gcps = _ba_scene()
    oc, op, uv = _ba_observe(rots, centres, pts, rng, 0.3)
    gc, gp, guv = _ba_observe(rots, centres, gcps, rng, 0.3)
    assert len(np.unique(gp)) == 4
    # Perturb: a bent, shifted model (what SfM + a similarity leaves behind).
    n = len(centres)
    c0 = centres + np.column_stack([0.05 * np.sin(np.arange(n)), 0.04 * np.ones(n), 0.06 * np.cos(np.arange(n) / 2)])
    r0 = np.einsum("nij,njk->nik", Rotation.from_rotvec(rng.normal(0, 0.004, (n, 3))).as_matrix(), rots)
    t0 = -np.einsum("nij,nj->ni", r0, c0)
    p0 = pts + rng.normal(0, 0.05, pts.shape)
    gnss = centres + rng.normal(0, 0.03, centres.shape)
    res = adjust_bundle(
        K_BA, r0, t0, p0, oc, op, uv, gnss_centres=gnss, gcp_xyz=gcps, gcp_obs_camera=gc, gcp_obs_point=gp, gcp_obs_uv=guv,
        tie_sigma_px=0.3, prior_sigma_m=0.03, gcp_sigma_px=0.3,
    )
    assert res.iterations > 0
    centre_err = np.sqrt(np.mean(np.sum((res.centres - centres) ** 2, axis=1)))
    assert centre_err < 0.02, centre_err
    ang = Rotation.from_matrix(np.einsum("nij,nkj->nik", res.rotations, rots)).magnitude()
    assert np.max(ang) < np.radians(0.05)
    # Forward motion: a point seen twice far ahead has a poor depth; judge the well-observed ones.
    seen = np.flatnonzero(np.bincount(op, minlength=len(pts)) >= 4)
    pt_err = np.median(np.linalg.norm(res.points[seen] - pts[seen], axis=1))
    assert pt_err < 0.02, pt_err
    assert res.tie_rms_px < 0.5 < res.tie_rms_px_before
    assert res.gcp_rms_px < 0.6


def test_gcps_correct_a_gnss_bias() -> None:
    """A common GNSS offset (as from a wrong lever arm) is overruled by tightly weighted GCPs."""
    rng, rots, centres, pts, gcps = _ba_scene(seed=3)
    oc, op, uv = _ba_observe(rots, centres, pts, rng, 0.3)
    gc, gp, guv = _ba_observe(rots, centres, gcps, rng, 0.2)
    bias = np.array([0.08, -0.06, 0.05])
    gnss = centres + bias
    t0 = -np.einsum("nij,nj->ni", rots, gnss)
    res = adjust_bundle(
        K_BA, rots, t0, pts + bias, oc, op, uv, gnss_centres=gnss, gcp_xyz=gcps, gcp_obs_camera=gc, gcp_obs_point=gp,
        gcp_obs_uv=guv, tie_sigma_px=0.3, prior_sigma_m=0.2, gcp_sigma_px=0.2,
    )
    err = np.sqrt(np.mean(np.sum((res.centres - centres) ** 2, axis=1)))
    assert err < 0.03, err
    assert res.gnss_rms_m > 0.05  # the priors were overruled, not obeyed


def test_rejects_undetermined_datum() -> None:
    rng, rots, centres, pts, gcps = _ba_scene()
    oc, op, uv = _ba_observe(rots, centres, pts, rng, 0.3)
    t = -np.einsum("nij,nj->ni", rots, centres)
    with pytest.raises(ValueError, match="datum"):
        adjust_bundle(K_BA, rots, t, pts, oc, op, uv)
    with pytest.raises(ValueError, match="length"):
        adjust_bundle(K_BA, rots, t, pts, oc, op[:-1], uv, gnss_centres=centres)


def test_within_track_span_tells_points_beside_the_track_from_those_beyond_its_ends() -> None:
    from railsight.core.georef import within_track_span

    track = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    pts = np.array([[5.0, 3.0], [15.0, -1.0], [-1.0, 2.0], [22.0, 7.0], [0.0, 4.0], [20.0, 5.0]])
    assert within_track_span(pts, track).tolist() == [True, True, False, False, True, True]


# --------------------------------------------------------------------------- GCPs against each other; GNSS clock and lever arm


def _gcp_pairs(seed: int, n: int = 7, noise: float = 0.01):
    rng = np.random.default_rng(seed)
    # Targets alternating either side of a 60 m line, as laid along a railway.
    dst = np.column_stack([np.where(np.arange(n) % 2, 2.0, -2.0) + rng.normal(0, 0.3, n), np.linspace(0, 60, n), rng.normal(0, 0.2, n)])
    t = _random_similarity(rng)
    src = t.inverse().apply(dst + rng.normal(0, noise, dst.shape))
    return src, dst


@pytest.mark.parametrize("seed", range(4))
def test_a_gcp_that_disagrees_with_the_others_is_rejected_and_only_it(seed: int) -> None:
    from railsight.core.georef import reject_gcp_outliers

    src, dst = _gcp_pairs(seed)
    bad = seed % len(dst)
    dst_bad = dst.copy()
    dst_bad[bad] += np.array([0.3, -0.4, 0.0])  # 0.5 m: a mistyped coordinate
    out = reject_gcp_outliers(src, dst_bad, factor=4.0, min_m=0.25)
    assert [i for i, _ in out.rejected] == [bad]
    assert 0.35 < out.rejected[0][1] < 0.8  # reported by how much (the others absorb a little of it)
    assert out.inliers.sum() == len(dst) - 1
    # Consistent GCPs (1 cm survey noise): none rejected, and never the set.
    clean = reject_gcp_outliers(src, dst, factor=4.0, min_m=0.25)
    assert clean.rejected == [] and clean.inliers.all()
    assert np.nanmax(clean.loo_residuals) < 0.1


def _curved_trajectory(seed: int):
    """A 300 m radius curve driven at a varying speed, sampled at 30 fps in video time."""
    from railsight.core.georef import Trajectory

    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 20.0, 1 / 30)
    speed = float(rng.uniform(2.0, 9.0)) * (1 + 0.3 * np.sin(2 * np.pi * t / float(rng.uniform(8, 20))))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
    radius = 300.0 * rng.choice([-1.0, 1.0])
    ang = s / radius
    xyz = np.column_stack([radius * (1 - np.cos(ang)), radius * np.sin(ang), 0.002 * s])
    heading = np.degrees(np.arctan2(np.gradient(xyz[:, 0]), np.gradient(xyz[:, 1])))
    return Trajectory(t, xyz), heading


@pytest.mark.parametrize("seed", range(4))
def test_gnss_offsets_recover_clock_lever_arm_and_weight_on_a_curve(seed: int) -> None:
    from railsight.core.georef import fit_gnss_offsets, forward_vectors, right_vectors

    rng = np.random.default_rng(100 + seed)
    traj, heading = _curved_trajectory(seed)
    idx = np.arange(15, len(traj.t) - 15, 12)
    times = traj.t[idx]
    dt_true = float(rng.uniform(-0.6, 0.6))
    lever_true = rng.uniform(-1.0, 1.0, 2)
    sigma_true = float(rng.uniform(0.01, 0.04))
    right = right_vectors(heading[idx])
    pos, _ = traj.at(times + dt_true)
    centres = pos + lever_true[0] * right + np.array([0, 0, 1.0]) * lever_true[1] + rng.normal(0, sigma_true, pos.shape)
    fit = fit_gnss_offsets(centres, times, np.zeros(len(times), int), [traj], [1.0], right=right)
    assert abs(fit.clock_s[0] - dt_true) < 3 * fit.clock_sigma_s[0] + 1e-3, (fit.clock_s, dt_true)
    assert abs(fit.clock_s[0] - dt_true) < 0.005
    np.testing.assert_allclose(fit.lever_m[1:], lever_true, atol=max(4 * float(np.nanmax(fit.lever_sigma_m)), 0.01))
    assert fit.lever_m[0] == 0 and np.isnan(fit.lever_sigma_m[0])
    assert 0.6 * sigma_true < fit.gnss_sigma_m < 1.5 * sigma_true, (fit.gnss_sigma_m, sigma_true)
    assert fit.rms_m < 2.5 * sigma_true < fit.prior_rms_m
    # Lever arm known (not estimated): the clock alone, from centres without a lever offset.
    fit2 = fit_gnss_offsets(centres - lever_true[0] * right - np.array([0, 0, lever_true[1]]), times, np.zeros(len(times), int), [traj], [1.0])
    assert abs(fit2.clock_s[0] - dt_true) < 0.005 and np.isnan(fit2.lever_sigma_m).all()
    # A forward arm of metres too (an antenna on the roof 8 m behind the camera): at a varying
    # speed it is not a clock shift, and both separate.
    fwd_true = float(rng.uniform(-9.0, 9.0))
    fit3 = fit_gnss_offsets(centres + fwd_true * forward_vectors(heading[idx]), times, np.zeros(len(times), int), [traj], [1.0],
                            right=right, forward=forward_vectors(heading[idx]), lever_sigma_m=10.0)
    assert abs(fit3.clock_s[0] - dt_true) < max(4 * fit3.clock_sigma_s[0], 0.005), (fit3.clock_s, dt_true)
    assert abs(fit3.lever_m[0] - fwd_true) < max(4 * fit3.lever_sigma_m[0], 0.02), (fit3.lever_m, fwd_true)
    assert fit3.rms_m < 2.5 * sigma_true


def test_adjustment_fits_a_clock_error_along_the_trajectory() -> None:
    """GNSS priors 0.4 s late on a camera that accelerates: the clock correction is fitted, the GCPs win."""
    from railsight.core.georef import gnss_design

    rng, rots, centres, pts, gcps = _ba_scene(seed=5)
    n = len(centres)
    # Accelerating along the line: key frames every 1.5 m, times from s = v0 t + a t^2 / 2.
    v0, acc = 2.0, 0.3
    s = centres[:, 1]
    times = (-v0 + np.sqrt(v0 * v0 + 2 * acc * s)) / acc
    vel = np.column_stack([np.zeros(n), v0 + acc * times, np.zeros(n)])
    dt = 0.4
    # The GNSS says where the camera was dt later (a wrong clock): position at t + dt.
    s_late = v0 * (times + dt) + 0.5 * acc * (times + dt) ** 2
    gnss = np.column_stack([np.zeros(n), s_late, np.full(n, 2.5)]) + rng.normal(0, 0.01, (n, 3))
    vel_late = np.column_stack([np.zeros(n), v0 + acc * (times + dt), np.zeros(n)])
    oc, op, uv = _ba_observe(rots, centres, pts, rng, 0.3)
    gc, gp, guv = _ba_observe(rots, centres, gcps, rng, 0.2)
    t0 = -np.einsum("nij,nj->ni", rots, gnss)
    res = adjust_bundle(
        K_BA, rots, t0, pts + (gnss - centres).mean(axis=0), oc, op, uv, gnss_centres=gnss, gcp_xyz=gcps, gcp_obs_camera=gc,
        gcp_obs_point=gp, gcp_obs_uv=guv, gnss_design=gnss_design(vel_late, np.zeros(n, int), 1, None),
        param_prior=[0.0], param_sigma=[1.0], tie_sigma_px=0.3, prior_sigma_m=0.01, gcp_sigma_px=0.2,
    )
    assert abs(res.params[0] + dt) < 0.02, res.params  # the priors move back by -dt along the velocity
    err = np.sqrt(np.mean(np.sum((res.centres - centres) ** 2, axis=1)))
    assert err < 0.02, err
    assert res.gnss_rms_m < 0.03
    del vel


def test_level_about_track_turns_a_rolled_rig_upright() -> None:
    from railsight.core.georef import level_about_track

    # Cameras along x whose image-down axis is rolled 20 deg about the track: the rotation undoes it.
    centres = np.column_stack([np.linspace(0, 30, 11), np.zeros(11), np.zeros(11)])
    roll = Rotation.from_rotvec([np.radians(20.0), 0, 0]).as_matrix()
    downs = np.tile(roll @ np.array([0.0, 0.0, -1.0]), (11, 1))
    level = level_about_track(centres, downs)
    np.testing.assert_allclose(level.rotation @ downs[0], [0.0, 0.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(level.apply(centres), centres, atol=1e-9)  # about the track axis: the centres stay


def test_tie_to_gcps_leaves_out_the_gcp_that_disagrees() -> None:
    from railsight.core.georef import GcpTieParams, tie_to_gcps

    rng = np.random.default_rng(5)
    t = _random_similarity(rng)
    model = rng.normal(0, 10, (6, 3))
    survey = t.apply(model)
    survey[2] += [0.0, 0.0, 1.0]
    tie = tie_to_gcps(model, survey, GcpTieParams(outlier_factor=4.0, outlier_min_m=0.25))
    assert [i for i, _ in tie.outliers.rejected] == [2]
    assert tie.transform is not None
    np.testing.assert_allclose(tie.transform.apply(model[[0, 1, 3, 4, 5]]), survey[[0, 1, 3, 4, 5]], atol=1e-8)


def test_fit_corrections_recovers_a_clock_error_and_corrected_positions_apply_it() -> None:
    from railsight.core.georef import (
        ClockModel,
        CorrectionParams,
        Trajectory,
        corrected_positions,
        fit_corrections,
    )

    t = np.linspace(0.0, 20.0, 201)
    traj = Trajectory(t, np.column_stack([3.0 * t, 0.02 * t**2, np.zeros_like(t)]))
    kf_t = np.linspace(2.0, 18.0, 17)
    n = len(kf_t)
    clock = ClockModel(np.zeros(n, dtype=np.int64), kf_t, [traj], np.tile([0.0, -1.0, 0.0], (n, 1)), np.tile([1.0, 0.0, 0.0], (n, 1)), False)
    centres, _ = traj.at(kf_t + 0.05)  # the cameras were where the GNSS is 50 ms later
    corr = fit_corrections(centres, np.arange(n), clock, [0.1], CorrectionParams(lever_arm_sigma_m=5.0, gnss_sigma_min_m=0.005))
    assert corr.n_videos == 1 and corr.params[0] == pytest.approx(0.05, abs=1e-3)
    assert corr.rms_m < 0.01 < corr.prior_rms_m
    pos, design = corrected_positions(clock, np.arange(n, dtype=np.int64), corr.params)
    np.testing.assert_allclose(pos, centres, atol=0.01)
    assert design.shape == (n, 3, 1)
