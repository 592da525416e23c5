"""Surface model of the corridor: track axis, robust ground grid, rail-edge location."""

from __future__ import annotations

import math

import numpy as np
import pytest

from railsight.core.surface import (
    GroundGrid,
    RailBand,
    TrackSurface,
    grid_ground,
    locate_rail_edge,
    rail_top_heights,
    savgol_interp,
    theil_sen,
    track_axis,
)


def _arc(radius: float, length: float, step: float = 0.5) -> np.ndarray:
    s = np.arange(0, length, step)
    th = s / radius
    return np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), np.zeros_like(s)], axis=1)


def test_track_axis_follows_a_curve_and_measures_offsets() -> None:
    rng = np.random.default_rng(0)
    centres = _arc(300.0, 60.0) + np.r_[0.003, 0.003, 0][None] * rng.standard_normal((120, 3))
    axis = track_axis(centres, smooth_m=3.0, ahead_m=5.0, behind_m=1.0)
    assert abs(axis.length - (60.0 - 0.5 + 6.0)) < 0.2
    # Points 0.7175 m left of the true arc at several chainages come out at d = 0.7175.
    s = np.array([10.0, 30.0, 50.0])
    th = s / 300.0
    normal = np.stack([-np.sin(th), np.cos(th)], axis=1)
    p = np.stack([300 * np.sin(th), 300 * (1 - np.cos(th))], axis=1) + 0.7175 * normal
    ss, dd = axis.to_track(p[:, 0], p[:, 1])
    assert np.allclose(dd, 0.7175, atol=0.003)
    assert np.allclose(ss - ss[0], s - s[0], atol=0.01)
    x, y = axis.to_world(ss, dd)
    assert np.allclose(np.stack([x, y], 1), p, atol=1e-3)


def test_ground_grid_ignores_raised_points_and_fills_gaps() -> None:
    rng = np.random.default_rng(1)
    n = 4000
    s = rng.uniform(0, 20, n)
    d = rng.uniform(-3, 3, n)
    z = 0.02 * s - 0.1 * np.abs(d) + rng.normal(0, 0.005, n)
    # A mast (points up to 7 m) and a gap without points.
    mast = np.column_stack([np.full(60, 5.0), np.full(60, 2.0), np.linspace(0, 7, 60)])
    keep = ~((s > 12) & (s < 14))
    s, d, z = np.r_[s[keep], mast[:, 0]], np.r_[d[keep], mast[:, 1]], np.r_[z[keep], mast[:, 2]]
    g = grid_ground(s, d, z, (0, 20), 3.0, 0.25, 0.1)
    for ss, dd in ((5.0, 2.0), (13.0, 0.0), (13.0, -2.0), (8.0, 1.0)):
        want = 0.02 * ss - 0.1 * abs(dd)
        assert abs(float(g.height(np.array([ss]), np.array([dd]))[0]) - want) < 0.03, (ss, dd)


def test_surface_raises_the_rail_bands() -> None:
    axis = track_axis(np.column_stack([np.zeros(20), np.arange(20.0), np.zeros(20)]), smooth_m=0, behind_m=0, ahead_m=0)
    ground = GroundGrid(-1.0, 0.25, -3.0, 0.25, np.full((100, 25), -0.2, np.float32), np.ones((100, 25), np.int32))
    st = np.array([0.0, 19.0])
    left = RailBand(st, np.full(2, 0.7175), np.full(2, 0.7895), np.zeros(2))
    surf = TrackSurface(axis, ground, (left,))
    z = surf.heights(np.full(4, 5.0), np.array([0.70, 0.72, 0.78, 0.80]))
    assert np.allclose(z, [-0.2, 0.0, 0.0, -0.2])


def test_locate_rail_edge_to_a_fraction_of_a_sample() -> None:
    step = 0.004
    offs = np.arange(0.55, 0.95, step)
    for edge in (0.7175, 0.7213, 0.7301):
        # A bright head 72 mm wide over a darker, textured ground, edges blurred over about one sample.
        x = offs
        head = 1 / (1 + np.exp(-(x - edge) / 0.002)) - 1 / (1 + np.exp(-(x - edge - 0.072) / 0.002))
        prof = 120 + 10 * np.sin(97 * x) + 90 * head
        found, score = locate_rail_edge(prof, step, float(offs[0]), 0.072, +1)
        assert abs(found - edge) < 0.0015 and score > 0
        # The right rail: mirrored.
        mirrored, _ = locate_rail_edge(prof[::-1], step, -float(offs[-1]), 0.072, -1)
        assert abs(mirrored - (-edge)) < 0.0015, (mirrored, edge)
    assert math.isnan(locate_rail_edge(np.ones(5), step, 0.0, 0.072, 1)[0])


def test_locate_rail_edge_beside_the_dark_inner_face() -> None:
    # At rail-top height a low camera sees the head's dark inner face as a band ~7 cm wide just inside
    # the running edge: ballast 150, face 60, head 200, then the ground beyond at 140.
    step = 0.004
    offs = np.arange(0.50, 0.95, step)

    def s(x: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-x / 0.003))

    for edge in (0.7175, 0.7240):
        x = offs
        prof = 150 + (60 - 150) * s(x - (edge - 0.068)) + (200 - 60) * s(x - edge) + (140 - 200) * s(x - edge - 0.072)
        found, score = locate_rail_edge(prof, step, float(offs[0]), 0.072, +1)
        assert abs(found - edge) < 0.002 and score > 0, (found, edge)
        mirrored, _ = locate_rail_edge(prof[::-1], step, -float(offs[-1]), 0.072, -1)
        assert abs(mirrored - (-edge)) < 0.002, (mirrored, edge)
        # A dark (rusty) head over a bright ground, when told so.
        dark, _ = locate_rail_edge(300 - prof, step, float(offs[0]), 0.072, +1, bright_head=False)
        assert abs(dark - edge) < 0.002, (dark, edge)


def test_rail_tops_ignore_points_standing_far_above_the_heads() -> None:
    # Sleepers at z = 0 between the rails, true rail heads at 0.18 m, and a cluster of points 2.3 m up
    # over the left head band at the first station (a mast, or the camera's own blind spot).
    rng = np.random.default_rng(3)
    s_mid = rng.uniform(0, 10, 400)
    d_mid = rng.uniform(-0.6, 0.6, 400)
    z_mid = rng.normal(0.0, 0.003, 400)
    s_head = rng.uniform(0, 10, 200)
    d_head = np.where(rng.random(200) < 0.5, 1, -1) * rng.uniform(0.72, 0.79, 200)
    z_head = 0.18 + rng.normal(0, 0.002, 200)
    s_high = rng.uniform(0, 2, 60)
    d_high = rng.uniform(0.72, 0.79, 60)
    z_high = rng.uniform(2.2, 2.4, 60)
    s = np.r_[s_mid, s_head, s_high]
    d = np.r_[d_mid, d_head, d_high]
    z = np.r_[z_mid, z_head, z_high]
    ground = grid_ground(s, d, z, (0.0, 10.0), 3.0, 0.25, 0.1)
    tops = rail_top_heights(s, d, z, np.array([1.0, 5.0, 9.0]), ground, 0.7175, 0.072, 0.18, 2.0)
    np.testing.assert_allclose(tops, 0.18, atol=0.005)


def test_rail_tops_smoothed_along_the_line_follow_the_grade() -> None:
    # 40 m of track on a 0.5 % grade; sleeper tops at the grade, points with 2 cm of triangulation noise,
    # ~25 points per 2 m station: one station's percentile scatters, the smoothed line does not.
    rng = np.random.default_rng(11)
    n = 500
    s = rng.uniform(0, 40, n)
    d = rng.uniform(-0.6, 0.6, n)
    z = 0.005 * s + rng.normal(0.0, 0.02, n)
    ground = grid_ground(s, d, z, (0.0, 40.0), 3.0, 0.25, 0.1)
    stations = np.arange(1.0, 40.0, 2.0)
    truth = 0.005 * stations + 0.18
    raw = rail_top_heights(s, d, z, stations, ground, 0.7175, 0.072, 0.18, 2.0, level_percentile=50.0)
    smooth = rail_top_heights(s, d, z, stations, ground, 0.7175, 0.072, 0.18, 2.0, level_percentile=50.0, smooth_m=10.0)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(smooth - truth) < 0.6 * rms(raw - truth)
    assert rms(smooth - truth) < 0.004
    # The grade survives the smoothing, ends included.
    assert abs(np.polyfit(stations, smooth, 1)[0] - 0.005) < 0.0005


def test_smoothing_drops_stations_far_off_the_grade() -> None:
    # As under a campaign's first camera: the first two stations' points all stand 2.3 m up.
    rng = np.random.default_rng(5)
    s = rng.uniform(0, 30, 600)
    d = rng.uniform(-0.6, 0.6, 600)
    z = rng.normal(0.0, 0.01, 600)
    z[s < 4] += 2.3
    ground = grid_ground(s, d, z, (0.0, 30.0), 3.0, 0.25, 0.1)
    stations = np.arange(1.0, 30.0, 2.0)
    tops = rail_top_heights(s, d, z, stations, ground, 0.7175, 0.072, 0.18, 2.0, level_percentile=50.0, smooth_m=10.0)
    np.testing.assert_allclose(tops, 0.18, atol=0.006)


def test_sleeper_level_ignores_points_standing_far_above_the_ground() -> None:
    # As under the first cameras of a start from standstill (matrix seed 14): at every station a quarter to
    # a third of the points between the rails are mis-triangulated 1-2 m up. The 85th percentile of all of
    # them put the rail tops up to 1.75 m high; only the points near the ground measure the sleepers.
    rng = np.random.default_rng(14)
    n = 900
    s = rng.uniform(0, 30, n)
    d = rng.uniform(-0.6, 0.6, n)
    z = np.where(rng.random(n) < 0.5, 0.0, -0.03) + rng.normal(0.0, 0.003, n)  # sleeper tops and ballast
    high = rng.random(n) < 0.3
    z[high] = rng.uniform(1.0, 2.0, high.sum())
    ground = grid_ground(s, d, z, (0.0, 30.0), 3.0, 0.25, 0.1)
    stations = np.arange(1.0, 30.0, 2.0)
    tops = rail_top_heights(s, d, z, stations, ground, 0.7175, 0.072, 0.18, 2.0, level_percentile=85.0)
    assert np.all(np.abs(tops - 0.18) < 0.01), tops


def test_savgol_interp_matches_scipy_ends_included() -> None:
    # The stage's own Savitzky-Golay (it spares the import of scipy.signal) must smooth as SciPy's does.
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(3)
    for n, window, order in [(5, 5, 2), (12, 7, 2), (40, 33, 2), (333, 9, 1), (21, 3, 1)]:
        x = rng.normal(0.0, 50.0, (n, 2)) + 3.3e5  # UTM-sized values, as the camera centres
        np.testing.assert_allclose(savgol_interp(x, window, order), savgol_filter(x, window, order, axis=0, mode="interp"),
                                   rtol=0, atol=1e-8)
        np.testing.assert_allclose(savgol_interp(x[:, 0], window, order), savgol_filter(x[:, 0], window, order, mode="interp"),
                                   rtol=0, atol=1e-8)


def test_theil_sen_matches_scipy() -> None:
    from scipy.stats import theilslopes

    rng = np.random.default_rng(4)
    for n in (2, 9, 40):
        x = np.sort(rng.uniform(0.0, 60.0, n))
        y = 0.01 * x + rng.normal(0.0, 0.02, n)
        y[: n // 4] += 2.0  # outliers
        want = theilslopes(y, x)
        assert theil_sen(x, y) == pytest.approx((want[0], want[1]), abs=1e-12)
