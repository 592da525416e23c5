"""Alignment, world truth and motion tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railsight.errors import ParameterError
from railsight.sim.alignment import Alignment, AlignmentSpec, elements_from_spec
from railsight.sim.motion import Motion, MotionSpec, opk_from_rotation, quaternion_from_rotation, rotation_from_opk
from railsight.sim.world import GaugeDefect, World, WorldSpec


def make(radius: float = 300.0, turn: str = "left") -> Alignment:
    spec = AlignmentSpec(length_m=1000.0, radius_m=radius, turn=turn, transition_m=60.0)
    return Alignment(elements_from_spec(spec), origin=spec.origin, azimuth_deg=spec.azimuth_deg, grade=spec.grade)


@pytest.mark.parametrize("turn", ["left", "right"])
def test_continuity_and_radius(turn: str) -> None:
    al = make(300.0, turn)
    starts = np.cumsum([0.0] + [e.length_m for e in al.elements])[1:-1]
    for s in starts:
        eps = 1e-6
        e0, n0, _ = al.position(np.array([s - eps]))
        e1, n1, _ = al.position(np.array([s + eps]))
        assert math.hypot(e1[0] - e0[0], n1[0] - n0[0]) < 1e-5
        assert abs(al.heading(s + eps) - al.heading(s - eps)) < 1e-7
        assert abs(al.curvature(s + eps) - al.curvature(s - eps)) < 1e-6
    # Positions are consistent with headings (finite differences) everywhere.
    s = np.linspace(1.0, 999.0, 2000)
    e, n, _ = al.position(s)
    e2, n2, _ = al.position(s + 0.01)
    th = np.arctan2(n2 - n, e2 - e)
    assert np.abs(np.angle(np.exp(1j * (th - al.heading(s + 0.005))))).max() < 1e-5
    # The arc is a circle of the configured radius.
    arc = [el for el in al.elements if el.kind == "arc"][0]
    s0 = sum(el.length_m for el in al.elements[: al.elements.index(arc)])
    ss = np.linspace(s0 + 1, s0 + arc.length_m - 1, 60)
    e, n, _ = al.position(ss)
    a = np.column_stack([2 * e, 2 * n, np.ones_like(e)])
    c = np.linalg.lstsq(a, e**2 + n**2, rcond=None)[0]
    radius = math.sqrt(c[2] + c[0] ** 2 + c[1] ** 2)
    assert abs(radius - 300.0) < 0.01
    assert abs(abs(al.curvature(s0 + 10)) - 1 / 300.0) < 1e-12
    assert np.sign(al.curvature(s0 + 10)) == (1 if turn == "left" else -1)
    # Vertical profile.
    _, _, h = al.position(np.array([0.0, 500.0]))
    assert abs(h[1] - h[0] - 500 * al.grade) < 1e-9


def test_small_radius_rejected_naming_the_parameter() -> None:
    with pytest.raises(ParameterError, match="radius_m"):
        elements_from_spec(AlignmentSpec(radius_m=99.0))
    with pytest.raises(ParameterError, match="length_m"):
        elements_from_spec(AlignmentSpec(length_m=100.0, radius_m=300.0))
    elements_from_spec(AlignmentSpec(radius_m=300.0))


@settings(max_examples=25, deadline=None)
@given(
    station=st.floats(0.0, 900.0),
    ahead=st.floats(-20.0, 250.0),
    d=st.floats(-20.0, 20.0),
)
def test_track_coordinates_round_trip(station: float, ahead: float, d: float) -> None:
    al = _AL
    s = station + ahead
    p = al.offset_points(np.array([s]), d)
    s2, d2 = al.to_track(p[:, 0], p[:, 1], s_hint=station)
    assert abs(s2[0] - s) < 1e-3 and abs(d2[0] - d) < 1e-3


_AL = make(300.0)


def test_track_coordinates_vectorised_float32_near_track() -> None:
    al = make(300.0)
    rng = np.random.default_rng(1)
    for station in (100.0, 230.0, 420.0):
        lf = al.local_frame(station)
        s = station + rng.uniform(-10, 200, 200_000)
        d = rng.uniform(-6, 6, s.size)
        p = al.offset_points(s, d)
        x, y = lf.to_local(p[:, 0], p[:, 1])
        sr, dd, *_ = lf.track_coords(x.astype(np.float32), y.astype(np.float32), iterations=1)
        assert np.abs(dd - d).max() < 1e-3
        assert np.abs(sr + station - s).max() < 2e-3


def test_world_truth_gauge_defect_and_targets() -> None:
    defect = GaugeDefect(chainage_m=200.0, length_m=8.0, amplitude_mm=20.0, ramp_m=2.0, rail="left")
    w = World(WorldSpec(gauge_defects=(defect,), second_track="right"))
    s, g = w.gauge_profile()
    assert abs(g[(s > 201) & (s < 207)] - 1455.0).max() < 1e-6
    assert abs(g[(s < 190) | (s > 220)] - 1435.0).max() < 1e-6
    ramp = g[(s > 198.1) & (s < 199.9)]
    assert (ramp > 1435.0).all() and (ramp < 1455.0).all()
    edges = w.running_edges(step_m=0.25)
    left, right = edges[(0, "left")], edges[(0, "right")]
    width = np.linalg.norm(left[:, :2] - right[:, :2], axis=1)
    np.testing.assert_allclose(width * 1000.0, g, atol=1e-6)
    rails = w.rail_lines(step_m=0.25)
    head = np.linalg.norm(rails[(0, "left")][:, :2] - rails[(0, "right")][:, :2], axis=1)
    np.testing.assert_allclose(head - width, w.spec.rail_head_width_m, atol=1e-9)
    assert abs((rails[(0, "left")][:, 2] - left[:, 2]) - 0.014).max() < 1e-9
    assert set(k for k, _ in rails) == {0, 1}
    corners = w.target_corners()
    centres = w.target_centers()
    assert corners.shape == (len(w.targets), 4, 3)
    np.testing.assert_allclose(corners.mean(axis=1), centres, atol=1e-9)
    side = np.linalg.norm(corners[:, 0] - corners[:, 1], axis=1)
    np.testing.assert_allclose(side, w.spec.target_size_m, atol=1e-9)
    assert len(set(w.target_ids().tolist())) == len(w.targets)
    # Same seed, same world.
    w2 = World(WorldSpec(gauge_defects=(defect,), second_track="right"))
    np.testing.assert_array_equal(w2.target_corners(), corners)


def test_motion_poses_and_conventions() -> None:
    al = make(300.0)
    for v in (10.0, 20.0, 30.0, 40.0):
        m = Motion(al, MotionSpec(speed_kph=v, duration_s=2.0))
        tr = m.trajectory()
        assert len(tr) == 61
        np.testing.assert_allclose(np.diff(tr.time_s), 1 / 30.0)
        np.testing.assert_allclose(np.diff(tr.chainage_m), v / 3.6 / 30.0)
    tr = Motion(al, MotionSpec(speed_kph=20.0, duration_s=1.0)).trajectory()
    for r, opk, q in zip(tr.rotation, tr.opk_deg, tr.quaternion):
        np.testing.assert_allclose(rotation_from_opk(*opk), r, atol=1e-12)
        assert abs(np.dot(q, quaternion_from_rotation(r)) - 1.0) < 1e-12
        # The optical axis looks forward and about 12° down.
        assert abs(math.degrees(math.asin(-r[2, 2])) - 12.0) < 0.5
    # Antenna 8 m behind and 1.5 m above the camera.
    off = tr.antenna - tr.center
    assert np.allclose(np.linalg.norm(off, axis=1), math.hypot(8.0, 1.5), atol=0.05)
    assert np.allclose(off[:, 2], 1.5, atol=0.05)
    # Camera height above top of rail ≈ 2.5 m.
    _, _, h = al.position(tr.chainage_m)
    assert np.allclose(tr.center[:, 2] - h, 2.5, atol=0.05)
    acc = Motion(al, MotionSpec(speed_kph=40.0, accel_mps2=0.5, duration_s=30.0))
    assert acc.speed(np.array([0.0]))[0] == 0.0 and abs(acc.speed(np.array([29.0]))[0] - 40 / 3.6) < 1e-9
    with pytest.raises(ParameterError, match="speed_kph"):
        Motion(al, MotionSpec(speed_kph=0.0))


def test_opk_round_trip() -> None:
    r = rotation_from_opk(10.0, -20.0, 30.0)
    np.testing.assert_allclose(opk_from_rotation(r), (10.0, -20.0, 30.0), atol=1e-9)
