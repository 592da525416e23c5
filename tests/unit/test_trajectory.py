from __future__ import annotations

import numpy as np
import pytest

from railsight.core.timesync import offset_from_speed_correlation
from railsight.core.trajectory import (
    TrackFixes,
    apply_lever_arm,
    group_clips,
    heading_deg,
    reject_outliers,
    smooth_track,
)
from railsight.errors import ProcessingError


def _arc_track(rate_hz: float = 10.0, noise: float = 0.02, seed: int = 0) -> tuple[TrackFixes, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 60.0, 1.0 / rate_hz)
    s = 5.0 * t + 0.02 * t**2
    radius = 400.0
    e = 1000.0 + radius * np.sin(s / radius)
    n = 2000.0 + radius * (1 - np.cos(s / radius))
    h = 20.0 + 0.002 * s
    truth = np.column_stack([e, n, h])
    fixes = TrackFixes(t, e + rng.normal(0, noise, t.size), n + rng.normal(0, noise, t.size), h + rng.normal(0, noise, t.size))
    return fixes, truth


def test_smoothing_beats_raw_noise() -> None:
    fixes, truth = _arc_track()
    track = smooth_track(fixes)
    e, n, h = track.position(fixes.t)
    raw = np.sqrt(np.mean((fixes.e - truth[:, 0]) ** 2 + (fixes.n - truth[:, 1]) ** 2))
    smooth = np.sqrt(np.mean((e - truth[:, 0]) ** 2 + (n - truth[:, 1]) ** 2))
    assert smooth < 0.5 * raw
    ve, vn, _ = track.velocity(fixes.t)
    speed = np.hypot(ve, vn)
    assert np.allclose(speed[10:-10], 5.0 + 0.04 * fixes.t[10:-10], atol=0.05)


def test_outliers_inconsistent_with_dynamics_are_rejected() -> None:
    fixes, _ = _arc_track()
    e = fixes.e.copy()
    bad = [50, 200, 201, 400]
    e[bad] += np.array([3.0, -1.0, -1.2, 0.5])
    keep = reject_outliers(TrackFixes(fixes.t, e, fixes.n, fixes.h), noise_m=0.02)
    assert not keep[bad].any()
    assert keep.mean() > 0.98


def test_heading_and_lever_arm() -> None:
    ve = np.array([1.0, 0.0, -1.0, 0.0, 0.0])
    vn = np.array([0.0, 1.0, 0.0, 0.0, -2.0])
    hd = heading_deg(ve, vn)
    assert np.allclose(hd, [90.0, 0.0, 270.0, 270.0, 180.0])
    e, n, h = apply_lever_arm(np.zeros(2), np.zeros(2), np.zeros(2), np.array([90.0, 0.0]), 8.0, 0.5, -1.5)
    assert np.allclose(e, [8.0, 0.5]) and np.allclose(n, [-0.5, 8.0]) and np.allclose(h, -1.5)


def test_clips_split_on_speed_change_and_stops() -> None:
    speed = np.r_[np.full(100, 2.8), np.full(60, 0.0), np.full(100, 8.3)]
    clip, stopped = group_clips(speed)
    assert stopped[100:160].all() and not stopped[:100].any()
    assert len(np.unique(clip)) == 3
    assert (clip[:100] == clip[0]).all() and (clip[160:] == clip[-1]).all()


def test_speed_correlation_recovers_offset() -> None:
    rng = np.random.default_rng(3)
    true_offset = 1234.567
    video_t = np.arange(0, 40, 1 / 30)
    gnss_t = np.arange(1200, 1300, 0.1)
    def speed(t: np.ndarray) -> np.ndarray:
        return 5.0 + 0.6 * np.sin(2 * np.pi * (t - 1200) / 9.0) + 0.3 * np.sin(2 * np.pi * (t - 1200) / 23.0)

    visual = 3.7 * speed(video_t + true_offset) + rng.normal(0, 0.2, video_t.size)
    gnss_speed = speed(gnss_t) + rng.normal(0, 0.05, gnss_t.size)
    est = offset_from_speed_correlation(video_t, visual, gnss_t, gnss_speed)
    assert abs(est.offset_s - true_offset) < 1 / 30
    assert 0 < est.sigma_s < 1 / 30
    assert abs(est.offset_s - true_offset) < 5 * est.sigma_s


def test_constant_speed_cannot_be_synchronised() -> None:
    video_t = np.arange(0, 20, 1 / 30)
    gnss_t = np.arange(0, 60, 0.1)
    with pytest.raises(ProcessingError, match="hardly varies"):
        offset_from_speed_correlation(video_t, np.full(video_t.size, 3.0), gnss_t, np.full(gnss_t.size, 5.0))


def test_lever_arm_is_pitched_by_the_grade() -> None:
    # Heading north, 2 per mille up: the 8 m forward arm rises 1.6 cm, the 1.5 m down arm leans back 3 mm.
    e, n, h = apply_lever_arm(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), 8.0, 0.0, -1.5, grade=0.002)
    p = np.arctan(0.002)
    assert np.allclose(n, 8.0 * np.cos(p) + 1.5 * np.sin(p)) and np.allclose(h, 8.0 * np.sin(p) - 1.5 * np.cos(p))
    assert np.allclose(e, 0.0)


@pytest.mark.parametrize("arm", [(12.0, 0.0, -2.0), (4.0, 0.5, -1.0), (0.5, -0.3, 0.4)])
def test_camera_positions_on_a_curve_against_the_simulated_body(arm: tuple[float, float, float]) -> None:
    # The simulator's locomotive: body along the chord of its bogie pivots (12 m apart), camera
    # 2.5 m ahead of the front pivot, so 8.5 m ahead of the body's centre; a 300 m curve with
    # 20 m transitions, a 2 per mille grade, 5 Hz RTK-like fixes of the antenna.
    from railsight.core.frames import frame_positions
    from railsight.core.trajectory import fast_gcv_bandwidth, sort_and_dedupe
    from railsight.sim.alignment import Alignment, AlignmentSpec, elements_from_spec
    from railsight.sim.motion import Motion, MotionSpec

    a = AlignmentSpec(length_m=200, radius_m=300, transition_m=20, lead_in_m=30, curve_length_m=60, origin=(5e5, 35e5, 20.0))
    line = Alignment(elements_from_spec(a), origin=a.origin, azimuth_deg=a.azimuth_deg, grade=a.grade)
    motion = Motion(line, MotionSpec(speed_kph=30, duration_s=14.0, start_chainage_m=25, lever_arm=arm, vibration_deg=0, bounce_m=0))
    truth = motion.trajectory()
    tg = np.arange(-1.0, motion.duration_s + 1.0, 0.2)
    ant = motion.antenna_at(tg) + np.random.default_rng(3).normal(0, 0.01, (tg.size, 3))
    fixes = sort_and_dedupe(TrackFixes(tg, ant[:, 0], ant[:, 1], ant[:, 2]))
    track = smooth_track(fixes, bandwidth_s=fast_gcv_bandwidth(fixes))
    centre_ahead = arm[0] - 8.5  # the body's centre relative to the antenna, along the track
    pos = frame_positions(track, truth.time_s, fixes.t, arm, body_centre_ahead_m=centre_ahead)
    d = np.linalg.norm(np.column_stack([pos.e, pos.n, pos.h]) - truth.center, axis=1)
    assert np.isfinite(d).all()
    assert np.sqrt(np.mean(d * d)) < 0.02 and d.max() < 0.04
    # The heading taken at the antenna instead is off by (distance to the centre) x curvature.
    at_antenna = frame_positions(track, truth.time_s, fixes.t, arm, body_centre_ahead_m=0.0)
    d0 = np.linalg.norm(np.column_stack([at_antenna.e, at_antenna.n, at_antenna.h]) - truth.center, axis=1)
    expected = abs(centre_ahead) / 300.0 * np.hypot(arm[0], arm[1])  # on the arc, metres
    if expected > 0.04:  # above the fixes' noise
        assert d0.max() > 0.8 * expected
