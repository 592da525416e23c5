"""Visual speed from consecutive-frame ground flow, and the speed-correlation sync built on it."""

from __future__ import annotations

import cv2
import numpy as np

from railsight.core.frames import MotionMeter, flow_scale
from railsight.core.timesync import offset_from_speed_correlation


def _texture(rng: np.random.Generator, h: int, w: int, period_px: float) -> np.ndarray:
    """Random ground with strong periodic bars (sleepers) across its middle third."""
    small = rng.random((h // 4 + 1, w // 4 + 1)) * 255
    tex = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    rows = np.arange(h)[:, None]
    bars = 80.0 * (np.sin(2 * np.pi * rows / period_px) > 0)
    tex[:, w // 3 : 2 * w // 3] = 90 + bars
    return tex.astype(np.float32)


def test_flow_scale_recovers_ratios_despite_outliers() -> None:
    rng = np.random.default_rng(1)
    pattern = rng.normal(0.0, 1.0, (150, 2)) + np.array([0.0, 3.0])
    scale = 1.0 + 0.1 * np.sin(np.linspace(0, 6, 40))
    flows = scale[:, None, None] * pattern[None] + rng.normal(0, 0.02, (40, 150, 2))
    flows[:, :30] = -0.5 * flows[:, :30]  # a block of aliased points
    flows[rng.random((40, 150)) < 0.1] = np.nan
    s = flow_scale(flows)
    ratio = s / scale
    assert np.all(np.isfinite(s))
    assert np.std(ratio) / np.mean(ratio) < 0.003


def test_motion_meter_is_alias_free_on_periodic_texture() -> None:
    """Shifts of 0.7 bar period: a search from zero would lock onto the bars' alias."""
    rng = np.random.default_rng(2)
    h, w, period = 180, 320, 10.0
    base = _texture(rng, 3 * h, w, period)
    n = 40
    shift = 7.0 * (1.0 + 0.08 * np.sin(np.linspace(0, 2 * np.pi, n)))  # px per frame
    pos = np.concatenate([[0.0], np.cumsum(shift)])
    meter = MotionMeter(ground_fraction=0.9, threaded=True)
    starts = np.arange(0, n, 3)  # pairs (k, k + 1) for every third k
    for k in starts:
        for j in (k, k + 1):
            m = np.float32([[1, 0, 0], [0, 1, pos[j] - 2 * h]])
            img = cv2.warpAffine(base, m, (w, h), flags=cv2.INTER_CUBIC)
            meter.add(j, j / 30.0, np.clip(img, 0, 255).astype(np.uint8))
    t, v = meter.result()
    truth = shift[starts] * 30.0
    assert v.size == truth.size
    ratio = v / truth
    assert np.std(ratio) / np.mean(ratio) < 0.01
    assert np.corrcoef(v, truth)[0, 1] > 0.98


def test_correlation_sync_sees_through_shake() -> None:
    """A few-hertz shake three times the size of the speed variation still gives the lag to within a frame period."""
    rng = np.random.default_rng(3)
    gt = np.arange(0.0, 30.0, 0.05)

    def speed(t: np.ndarray) -> np.ndarray:
        return 6.0 * (1 + 0.05 * np.sin(2 * np.pi * t / 6.0) + 0.03 * np.sin(2 * np.pi * t / 15.0))

    vt = np.arange(0.0, 8.0, 1.0 / 30.0)
    true_offset = 11.3
    shake = 0.06 * np.sin(2 * np.pi * 5.3 * vt + 1.0) + 0.04 * np.sin(2 * np.pi * 3.1 * vt)
    vs = 40.0 * speed(vt + true_offset) * (1 + shake + rng.normal(0, 0.01, vt.size))
    vs[::37] *= 0.3  # gross outliers
    r = offset_from_speed_correlation(vt, vs, gt, speed(gt), search=(5.0, 20.0))
    assert abs(r.offset_s - true_offset) < 1.0 / 30.0
    assert 0 < r.sigma_s < 1.0 / 30.0


def test_motion_meter_pairs_every_and_deferred_images() -> None:
    """Every frame given with ``pairs_every=2`` measures pairs (0, 1), (2, 3), ... only; callables are made once."""
    rng = np.random.default_rng(4)
    base = _texture(rng, 400, 160, 13.0)
    calls: list[int] = []

    def frame(j: int):  # type: ignore[no-untyped-def]
        def make() -> np.ndarray:
            calls.append(j)
            m = np.float32([[1, 0, 0], [0, 1, 3.0 * j - 100]])
            return np.clip(cv2.warpAffine(base, m, (160, 90), flags=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)

        return make

    meter = MotionMeter(ground_fraction=0.9, threaded=True, pairs_every=2)
    for j in range(24):
        meter.add(j, j / 30.0, frame(j))
    t, v = meter.result()
    assert np.allclose(t, (np.arange(0, 24, 2) + 0.5) / 30.0)
    assert sorted(calls) == list(range(24))
    assert np.all(np.isfinite(v))
