"""Similarity fits and triangulation of :mod:`railsight.core.georef` on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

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
