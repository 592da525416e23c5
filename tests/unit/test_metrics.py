"""The accuracy measures of core.metrics on geometry with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railsight.core import metrics as mt

HALF = 0.7175  # half the running-edge gauge of 1.435 m


def arc(radius: float, offset: float, start: float, stop: float, step: float, bearing: float = 0.0, origin=(0.0, 0.0)) -> np.ndarray:
    """Points every ``step`` of the track's chainage on a circle, ``offset`` left of the centre line."""
    s = np.arange(start, stop + 1e-9, step)
    ang = s / radius  # the centre line turns left around (0, radius)
    r = radius - offset
    x, y = r * np.sin(ang), radius - r * np.cos(ang)
    c, si = math.cos(bearing), math.sin(bearing)
    return np.column_stack([origin[0] + c * x - si * y, origin[1] + si * x + c * y])


def test_point_stats_by_hand() -> None:
    d = np.array([[0.03, -0.04, 0.12], [-0.03, 0.04, 0.0]])
    s = mt.point_stats(d)
    assert s is not None and s.n == 2
    assert s.rmse_e_m == pytest.approx(0.03) and s.rmse_n_m == pytest.approx(0.04)
    assert s.rmse_h_m == pytest.approx(math.sqrt(0.12**2 / 2))
    assert s.rmse_planimetric_m == pytest.approx(0.05)
    assert s.rmse_3d_m == pytest.approx(math.sqrt((0.05**2 + 0.13**2) / 2))
    assert s.max_3d_m == pytest.approx(0.13)
    assert s.mean_e_m == pytest.approx(0.0)
    assert mt.point_stats(np.zeros((0, 3))) is None
    assert mt.point_stats([[np.nan, 0, 0]]) is None
    assert mt.rms([]) is None and mt.rms([3.0, -4.0]) == pytest.approx(math.sqrt(12.5))


def test_rail_errors_signed_towards_the_inside() -> None:
    # Head centre lines at +-(HALF + 0.036); running-edge points 36 mm inside, some moved.
    head = HALF + 0.036
    left = np.array([[0.0, head], [50.0, head]])
    right = np.array([[0.0, -head], [50.0, -head]])
    pts = np.array([
        [10.0, HALF],          # on the left running edge: error 0
        [20.0, HALF - 0.01],   # 1 cm further inside: +0.01
        [30.0, -HALF - 0.02],  # 2 cm outside of the right running edge: -0.02
        [60.0, HALF],          # beyond the rails' end: unmatched
        [25.0, 3.0],           # far from every rail: unmatched
    ])
    m = mt.match_points_to_rails(pts, [left, right], partners=[1, 0], max_distance_m=0.3, expected_offset_m=0.036)
    assert m.matched.tolist() == [True, True, True, False, False]
    assert m.rail[:3].tolist() == [0, 0, 1]
    np.testing.assert_allclose(m.error_m[:3], [0.0, 0.01, -0.02], atol=1e-9)
    np.testing.assert_allclose(m.offset_m[:3], [0.036, 0.046, 0.016], atol=1e-9)
    # Without partners the sign is unknown: the distance minus the expected offset.
    m2 = mt.match_points_to_rails(pts[:3], [left, right], None, 0.3, 0.036)
    np.testing.assert_allclose(m2.error_m, [0.0, 0.01, -0.02], atol=1e-9)


def test_coverage_and_false_detections() -> None:
    truth = [np.array([[0.0, 0.0], [100.0, 0.0]])]
    detected = [np.array([[20.0, 0.03], [70.0, 0.03]]), np.array([[0.0, 5.0], [4.0, 5.0]])]
    covered, total = mt.coverage(truth, detected, buffer_m=0.1)
    assert total == pytest.approx(100.0)
    # The buffer's round ends reach sqrt(0.1² - 0.03²) beyond each end of the detection.
    assert covered == pytest.approx(50.0 + 2 * math.sqrt(0.1**2 - 0.03**2), abs=1e-3)
    ok, det_total = mt.coverage(detected, truth, buffer_m=0.1)
    assert det_total == pytest.approx(54.0) and det_total - ok == pytest.approx(4.0)
    assert mt.coverage(truth, [], 0.1) == (0.0, 100.0)


def test_corridor_and_clip() -> None:
    path = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    area = mt.corridor(path, 5.0)
    parts = mt.clip_lines([np.array([[-10.0, 1.0], [30.0, 1.0]]), np.array([[0.0, 8.0], [5.0, 8.0]])], area)
    assert len(parts) == 1 and parts[0].length == pytest.approx(20.0)
    with pytest.raises(ValueError):
        mt.corridor(np.array([[1.0, 1.0], [1.0, 1.0]]), 5.0)


def test_order_by_id_groups_and_sorts_numbers() -> None:
    ids = ["T0-RL0003", "T0-RL0001", "T1-RL0002", "T0-RL0002", "T1-RL0001"]
    assert mt.order_by_id(ids) == [[1, 3, 0], [4, 2]]
    assert mt.order_by_id(["a", "b"]) == [[0, 1]]


def test_gauge_on_a_curve_with_points_not_opposite() -> None:
    # Right-rail points start 1.7 m later: no right point lies opposite a left one.
    left = arc(300.0, HALF, 0.0, 100.0, 5.0)
    right = arc(300.0, -HALF, 1.7, 101.7, 5.0)
    ids = [f"RL{i:04d}" for i in range(len(left))]
    pairs = mt.gauge_from_rail_points(left, ids, right)
    assert len(pairs) >= len(left) - 1
    np.testing.assert_allclose([p.gauge_m for p in pairs], 1.435, atol=1e-4)
    # The midpoints lie on the centre line.
    centre = arc(300.0, 0.0, 0.0, 100.0, 0.05)
    d = np.min(np.hypot(*(np.array([[p.e, p.n] for p in pairs])[:, None, :] - centre[None]).transpose(2, 0, 1)), axis=1)
    assert d.max() < 0.01


def test_gauge_ignores_the_next_track_and_sees_a_widening() -> None:
    left = arc(500.0, HALF, 0.0, 60.0, 5.0)
    right = arc(500.0, -HALF, 0.0, 60.0, 5.0)
    other_right = arc(500.0, 4.5 - HALF, 0.0, 60.0, 5.0)  # the right rail of a track 4.5 m to the left
    ids = [f"RL{i:04d}" for i in range(len(left))]
    pairs = mt.gauge_from_rail_points(left, ids, np.concatenate([right, other_right]))
    np.testing.assert_allclose([p.gauge_m for p in pairs], 1.435, atol=1e-4)
    # A 20 mm widening over the right points 4..7 (chainage 20..35 m).
    wide = right.copy()
    ang = np.arange(0, 60.01, 5.0) / 500.0
    outward = np.column_stack([np.sin(ang), -np.cos(ang)])  # to the right of the direction of travel
    wide[4:8] += 0.02 * outward[4:8]
    g = {p.left_index: p.gauge_m for p in mt.gauge_from_rail_points(left, ids, wide)}
    assert g[0] == pytest.approx(1.435, abs=2e-4)
    assert max(g.values()) > 1.450


@settings(max_examples=25, deadline=None)
@given(
    radius=st.floats(150.0, 5000.0),
    bearing=st.floats(0.0, 2 * math.pi),
    shift=st.floats(0.0, 4.99),
)
def test_gauge_any_bearing_and_radius(radius: float, bearing: float, shift: float) -> None:
    origin = (500000.0, 3500000.0)
    left = arc(radius, HALF, 0.0, 40.0, 5.0, bearing, origin)
    right = arc(radius, -HALF, shift, 40.0 + shift, 5.0, bearing, origin)
    pairs = mt.gauge_from_rail_points(left, [f"L{i}" for i in range(len(left))], right)
    assert len(pairs) >= len(left) - 2
    np.testing.assert_allclose([p.gauge_m for p in pairs], 1.435, atol=3e-4)


def test_truth_gauge_and_nearest_values() -> None:
    left = arc(400.0, HALF, 0.0, 50.0, 0.5)
    right = arc(400.0, -HALF - 0.01, 0.0, 50.0, 0.5)  # 10 mm wide
    pts = arc(400.0, 0.02, 5.0, 45.0, 1.0)  # 2 cm off the centre line: the sum of distances is still the gauge
    np.testing.assert_allclose(mt.truth_gauge_at(pts, left, right), 1.445, atol=2e-5)
    values, dist = mt.nearest_values(np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[0.1, 0.0], [5.0, 0.0]]), [7.0, 9.0], 1.0)
    assert values[0] == 7.0 and math.isnan(values[1]) and dist[1] == pytest.approx(5.0)
