"""Choice of the mapper's initial pair: forward-motion test and ranking."""

from __future__ import annotations

import numpy as np
import pytest

from railsight.core.initial_pair import PairCandidate, choose_initial_pair, forward_fraction

K = np.array([[500.0, 0.0, 480.0], [0.0, 500.0, 270.0], [0.0, 0.0, 1.0]])


def _project(points: np.ndarray, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = (points - c) @ r.T
    ok = cam[:, 2] > 0.5
    uv = cam[:, :2] / cam[:, 2:3] * K[0, 0] + K[:2, 2]
    return uv, ok


def _scene(seed: int = 0) -> np.ndarray:
    """Ground 1.5-40 m ahead of a camera 2.5 m up looking along +y (world z up), a few objects above it."""
    rng = np.random.default_rng(seed)
    n = 600
    ground = np.c_[rng.uniform(-6, 6, n), rng.uniform(3, 40, n), np.zeros(n)]
    posts = np.c_[rng.uniform(-5, 5, 60), rng.uniform(5, 30, 60), rng.uniform(0, 3, 60)]
    return np.vstack([ground, posts])


def _r_looking_along_y(pitch_deg: float) -> np.ndarray:
    p = np.radians(pitch_deg)
    # Camera axes in world coordinates: x right, y down, z forward (pitched down by p).
    fwd = np.array([0.0, np.cos(p), -np.sin(p)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    return np.vstack([right, down, fwd])


@pytest.mark.parametrize("motion, forward", [(np.array([0.0, 1.0, 0.0]), True), (np.array([1.0, 0.0, 0.0]), False)])
def test_forward_fraction_tells_forward_from_sideways_motion(motion: np.ndarray, forward: bool) -> None:
    pts = _scene()
    r = _r_looking_along_y(12.0)
    c1 = np.array([0.0, 0.0, 2.5])
    uv1, ok1 = _project(pts, r, c1)
    uv2, ok2 = _project(pts, r, c1 + motion)
    ok = ok1 & ok2 & (uv1[:, 0] > 0) & (uv1[:, 0] < 960) & (uv2[:, 0] > 0) & (uv2[:, 0] < 960)
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 0.3, (ok.sum(), 2))
    f = forward_fraction(uv1[ok], uv2[ok] + noise, K)
    # The truth: the motion expressed in the camera frame.
    t = r @ motion
    assert f == pytest.approx(abs(t[2]) / np.linalg.norm(t), abs=0.15)  # ~9° at worst: enough to tell the two apart
    assert (f >= 0.8) is forward


def test_forward_fraction_needs_five_matches() -> None:
    assert np.isnan(forward_fraction(np.zeros((4, 2)), np.zeros((4, 2)), K))


def test_choose_initial_pair_ranks_and_filters() -> None:
    cands = [
        PairCandidate(1, 2, 1200, 0.5, True, 0.5),  # too short a baseline
        PairCandidate(3, 5, 800, 2.0, True, 0.5),
        PairCandidate(4, 6, 900, 2.0, False, 0.5),  # planar: excluded
        PairCandidate(7, 9, 800, 2.0, True, 0.05),  # same but at the start of the sequence
        PairCandidate(8, 20, 500, 9.0, True, 0.5),  # too long
        PairCandidate(10, 11, 50, 2.0, True, 0.5),  # too few inliers
        PairCandidate(12, 13, 800, float("nan"), True, 0.5),  # no GNSS
    ]
    ranked = choose_initial_pair(cands, min_baseline_m=1.0, max_baseline_m=6.0, min_inliers=100)
    assert [(c.image1, c.image2) for c in ranked] == [(3, 5), (7, 9)]
    assert choose_initial_pair([], 1.0, 6.0) == []
