"""Pure overlap measure and the bracket/bisect key-frame search."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railsight.core import overlap as ov
from railsight.core.keyframe_selection import Measurement, select_keyframes
from railsight.errors import ParameterError


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def test_coverage_of_a_known_shift() -> None:
    region = np.ones((100, 200), bool)
    valid = np.ones((100, 200), bool)
    H = np.array([[1.0, 0, 0], [0, 1.0, 20.0], [0, 0, 1]])  # key pixels move 20 rows down
    assert ov.coverage_share(H, region, valid, step=1) == pytest.approx(0.8, abs=0.011)
    # The candidate's picture beyond the image (a canvas with an offset) still counts.
    canvas = np.ones((140, 200), bool)
    assert ov.coverage_share(H, region, canvas, step=1, offset=(0, 0)) == pytest.approx(1.0)


def test_overlap_recovers_a_synthetic_homography() -> None:
    key = _texture()
    H = np.array([[1.05, 0.01, -4.0], [0.0, 1.08, 12.0], [0.0, 0.0002, 1.0]])
    cand = cv2.warpPerspective(key, H, (key.shape[1], key.shape[0]))
    valid = np.ones(key.shape, bool)
    masks = ov.region_masks(valid, 0.0, 0.0, 0.0)
    det = ov.make_detector("orb", 1500)
    fk = ov.detect_features(key, masks.region, det, "orb")
    fc = ov.detect_features(cand, masks.region, det, "orb")
    res = ov.overlap(fk, fc, masks, min_inliers=20)
    expected = ov.coverage_share(H, masks.region, valid)
    assert res.overlap is not None and res.overlap == pytest.approx(expected, abs=0.01)
    assert res.inliers >= 50


def test_blank_frames_do_not_match() -> None:
    key = _texture()
    blank = np.full_like(key, 128)
    masks = ov.region_masks(np.ones(key.shape, bool), 0.0, 0.0, 0.0)
    det = ov.make_detector("orb")
    res = ov.overlap(ov.detect_features(key, None, det, "orb"), ov.detect_features(blank, None, det, "orb"), masks)
    assert res.overlap is None


def test_static_matches_are_left_out_when_others_move() -> None:
    moving_a = np.random.default_rng(1).random((40, 2)).astype(np.float32) * 100
    static = np.random.default_rng(2).random((60, 2)).astype(np.float32) * 100
    pa = np.vstack([moving_a, static])
    pb = np.vstack([moving_a + 5.0, static])
    qa, qb = ov.drop_static(pa, pb, 0.6, 20)
    assert len(qa) == 40
    qa, qb = ov.drop_static(static, static, 0.6, 20)  # a standing train keeps everything
    assert len(qa) == 60


def test_content_mask_ignores_the_black_outside_the_field() -> None:
    img = np.zeros((60, 80), np.uint8)
    cv2.circle(img, (40, 30), 25, 200, -1)
    img[28:32, 38:42] = 0  # a dark object inside the picture is still picture
    mask = ov.content_mask([img], threshold=12, erode_px=1)
    assert mask[30, 40] and not mask[0, 0] and mask.sum() < img.size * 0.6


def test_region_masks_reject_an_empty_region() -> None:
    with pytest.raises(ParameterError):
        ov.region_masks(np.zeros((50, 50), bool))


# --------------------------------------------------------------------------- selection


def _linear_world(speed: float, n: int, black: tuple[int, int] | None = None):
    """Overlap falls linearly with distance: overlap(k, c) = 1 - rate * (c - k) * speed."""
    calls: list[tuple[int, int]] = []

    def measure(k: int, c: int) -> Measurement | None:
        calls.append((k, c))
        if c >= n:
            return None
        if black and (black[0] <= c <= black[1] or black[0] <= k <= black[1]):
            return Measurement(None, 0, usable=not (black[0] <= c <= black[1]))
        if black and k < black[0] <= c:
            return Measurement(None, 0)
        return Measurement(max(0.0, 1.0 - 0.01 * speed * (c - k)), 100)

    def usable(f: int) -> bool | None:
        if f >= n:
            return None
        return not (black and black[0] <= f <= black[1])

    return measure, usable, calls


@settings(max_examples=30, deadline=None)
@given(speed=st.floats(0.3, 4.0), target=st.sampled_from([0.85, 0.90, 0.95]))
def test_selection_hits_the_target_with_few_measurements(speed: float, target: float) -> None:
    n = 400
    measure, usable, calls = _linear_world(speed, n)
    sel = select_keyframes(measure, target, lambda k, p: 3 if p is None else k - p, usable)
    step_overlap = 0.01 * speed
    for kf in sel.keyframes[1:]:
        assert kf.overlap is not None
        assert abs(kf.overlap - target) <= step_overlap / 2 + 1e-9
    plain_loop = n + len(sel.keyframes)  # matching every frame against the key frame until one falls short
    assert sel.measurements <= plain_loop
    if (1 - target) / step_overlap >= 10:  # key frames 10+ frames apart: far fewer than the plain loop
        assert sel.measurements < plain_loop / 2
    # Frames are asked for in a forward-moving window.
    assert all(c > k for k, c in calls)


def test_selection_steps_over_a_black_stretch_and_reports_it() -> None:
    measure, usable, _ = _linear_world(1.0, 300, black=(100, 140))
    sel = select_keyframes(measure, 0.9, lambda k, p: 3 if p is None else k - p, usable)
    assert len(sel.gaps) == 1
    gap = sel.gaps[0]
    assert gap.start < 100 and gap.end == 141
    frames = [k.frame for k in sel.keyframes]
    assert 141 in frames and frames[-1] > 250


def test_selection_rejects_an_impossible_target() -> None:
    measure, usable, _ = _linear_world(1.0, 10)
    with pytest.raises(ParameterError):
        select_keyframes(measure, 1.2, lambda k, p: 3, usable)
