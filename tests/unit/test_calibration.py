"""Tests of railsight.core.calibration on chessboards rendered through the paper's lens."""

from __future__ import annotations

import math

import numpy as np
import pytest

from railsight.core import calibration as cal
from railsight.core.lens import PAPER_HERO5, CameraModel, valid_field
from railsight.errors import ParameterError, ProcessingError
from railsight.sim.chessboard import ChessboardSet

TRUTH = PAPER_HERO5


@pytest.fixture(scope="module")
def boards(hero5_chessboards: ChessboardSet) -> ChessboardSet:
    """22 views at full 1920×1080 (the px targets would be loosened by downscaling)."""
    return hero5_chessboards


@pytest.fixture(scope="module")
def detected(boards: ChessboardSet) -> list[cal.Corners]:
    found = [cal.find_corners(img, boards.board.cols, boards.board.rows) for img in boards.images]
    assert all(f is not None for f in found), "every simulated view shows the whole board"
    return [f for f in found if f is not None]


@pytest.fixture(scope="module")
def object_mm(boards: ChessboardSet) -> np.ndarray:
    return boards.object_points * 1000.0


@pytest.fixture(scope="module")
def fit(detected: list[cal.Corners], object_mm: np.ndarray) -> cal.RobustCalibration:
    pts = [d.points for d in detected]
    return cal.calibrate_robust([object_mm] * len(pts), pts, (TRUTH.width, TRUTH.height))


def _matched_error(found: np.ndarray, truth: np.ndarray) -> float:
    """RMS error of detected corners, allowing OpenCV's 180°-rotated ordering."""
    e1 = np.sqrt(np.mean(np.sum((found - truth) ** 2, axis=1)))
    e2 = np.sqrt(np.mean(np.sum((found[::-1] - truth) ** 2, axis=1)))
    return float(min(e1, e2))


def test_board_points_order_and_scale() -> None:
    pts = cal.board_points(4, 3, 25.0)
    assert pts.shape == (12, 3)
    np.testing.assert_allclose(pts[1], [25.0, 0.0, 0.0])
    np.testing.assert_allclose(pts[4], [0.0, 25.0, 0.0])
    with pytest.raises(ParameterError):
        cal.board_points(1, 3, 25.0)
    with pytest.raises(ParameterError):
        cal.board_points(4, 3, 0.0)


def test_corners_are_subpixel(boards: ChessboardSet, detected: list[cal.Corners]) -> None:
    errors = [_matched_error(d.points, t) for d, t in zip(detected, boards.image_points, strict=True)]
    assert max(errors) < 0.15, errors
    assert float(np.median(errors)) < 0.08


def test_no_corners_on_blank_image() -> None:
    assert cal.find_corners(np.full((240, 320), 128, np.uint8), 9, 6) is None


def test_accuracy_targets(fit: cal.RobustCalibration) -> None:
    cam = fit.fit.camera
    assert isinstance(cam, CameraModel)
    assert abs(cam.fx / TRUTH.fx - 1) < 0.003
    assert abs(cam.fy / TRUTH.fy - 1) < 0.003
    assert abs(cam.cx - TRUTH.cx) < 1.5
    assert abs(cam.cy - TRUTH.cy) < 1.5
    assert fit.fit.rms_px < 0.2
    assert not fit.dropped
    assert len(fit.fit.per_view_rms_px) == 22
    # The standard deviations are reported for every intrinsic and are plausible.
    assert set(fit.fit.std) == set(cal.INTRINSIC_NAMES["opencv"])
    assert 0 < fit.fit.std["fx"] < 2.0 and 0 < fit.fit.std["cx"] < 2.0


def test_valid_field_matches_truth(fit: cal.RobustCalibration) -> None:
    got = cal.field_of(fit.fit.camera)
    want = valid_field(TRUTH)
    assert abs(got.half_angle_deg - want.half_angle_deg) < 0.5
    assert abs(got.distorted_radius - want.distorted_radius) < 0.005
    # DESIGN.md: about 32 % of the HERO5 frame lies beyond the fold.
    assert 0.6 < cal.valid_frame_share(fit.fit.camera) < 0.75


def test_undistortion_within_tolerance_of_truth(fit: cal.RobustCalibration) -> None:
    """Every undistorted pixel inside the valid field samples within 0.3 px of where the truth does."""
    k = TRUTH.matrix()
    ours = cal.undistortion_maps(fit.fit.camera, k)
    truth = cal.undistortion_maps(TRUTH, k)
    both = ours.valid & truth.valid
    # The valid fields agree: (almost) no pixel is valid in one and not the other.
    assert np.mean(ours.valid ^ truth.valid) < 0.002
    err = np.hypot(ours.map_x - truth.map_x, ours.map_y - truth.map_y)[both]
    assert float(err.max()) < 0.3, float(err.max())


def test_undistortion_masks_beyond_the_fold() -> None:
    maps = cal.undistortion_maps(TRUTH)
    vf = valid_field(TRUTH)
    v, u = np.mgrid[0 : TRUTH.height, 0 : TRUTH.width]
    r_u = np.hypot((u - TRUTH.cx) / TRUTH.fx, (v - TRUTH.cy) / TRUTH.fy)
    assert not maps.valid[r_u >= vf.undistorted_radius].any()
    assert (maps.map_x[~maps.valid] == -1).all()
    src = np.full((TRUTH.height, TRUTH.width), 200, np.uint8)
    out = cal.undistort_image(src, maps)
    assert (out[~maps.valid] == 0).all()
    assert (out[maps.valid] > 0).mean() > 0.99


def test_outlier_view_is_dropped(detected: list[cal.Corners], object_mm: np.ndarray) -> None:
    pts = [d.points for d in detected]
    rng = np.random.default_rng(3)
    bad = pts[5] + rng.normal(0.0, 2.5, pts[5].shape)
    views = pts[:12] + [bad]
    rob = cal.calibrate_robust([object_mm] * len(views), views, (TRUTH.width, TRUTH.height))
    assert [d.index for d in rob.dropped] == [12]
    assert "outlier" in rob.dropped[0].reason
    assert rob.used == tuple(range(12))
    assert rob.fit.rms_px < 0.2


def test_outlier_threshold_rules() -> None:
    clean = [0.03, 0.031, 0.029, 0.035, 0.033, 0.05]
    assert cal.outlier_threshold(clean) == pytest.approx(0.3)  # the floor: clean views stay
    noisy = [0.4, 0.45, 0.5, 0.42, 0.48, 0.41]
    thr = cal.outlier_threshold(noisy, factor=3.0)
    assert 0.5 < thr <= 3.0 * np.median(noisy)


def test_too_few_views(detected: list[cal.Corners], object_mm: np.ndarray) -> None:
    pts = [d.points for d in detected[:4]]
    with pytest.raises(ProcessingError, match="only 4 usable views"):
        cal.calibrate_robust([object_mm] * 4, pts, (TRUTH.width, TRUTH.height), min_views=6)
    with pytest.raises(ProcessingError):
        cal.calibrate([object_mm] * 2, pts[:2], (TRUTH.width, TRUTH.height))


def test_coverage(detected: list[cal.Corners], fit: cal.RobustCalibration) -> None:
    full = cal.coverage([d.points for d in detected], fit.fit.camera)
    assert full.warnings == ()
    assert full.cell_share > 0.9
    # Only the boards near the centre: the edges are not seen.
    centre = [d.points for d in detected if np.all(np.hypot(*(d.points - [TRUTH.cx, TRUTH.cy]).T) < 450)]
    assert centre, "the simulator puts a few boards near the centre"
    poor = cal.coverage(centre, fit.fit.camera)
    assert any("extrapolated" in w for w in poor.warnings)
    assert poor.hull_share < full.hull_share


def test_fisheye_model(detected: list[cal.Corners], object_mm: np.ndarray) -> None:
    pts = [d.points for d in detected]
    rob = cal.calibrate_robust([object_mm] * len(pts), pts, (TRUTH.width, TRUTH.height), model="fisheye")
    cam = rob.fit.camera
    assert isinstance(cam, cal.FisheyeModel)
    # A different lens model than the truth's, so only close, not exact.
    assert rob.fit.rms_px < 0.2
    assert abs(cam.fx / TRUTH.fx - 1) < 0.01
    assert set(rob.fit.std) == set(cal.INTRINSIC_NAMES["fisheye"])
    assert all(math.isfinite(v) and v > 0 for v in rob.fit.std.values())
    maps = cal.undistortion_maps(cam)
    assert 0.5 < maps.valid.mean() < 1.0


def test_fisheye_valid_field() -> None:
    plain = cal.FisheyeModel(640, 480, 300.0, 300.0, 320.0, 240.0)
    vf = cal.fisheye_valid_field(plain)
    assert vf.half_angle_deg == pytest.approx(90.0)
    assert math.isinf(vf.undistorted_radius)
    folding = cal.FisheyeModel(640, 480, 300.0, 300.0, 320.0, 240.0, k1=-0.3)
    vf = cal.fisheye_valid_field(folding)
    theta = math.sqrt(1 / 0.9)
    assert vf.half_angle_deg == pytest.approx(math.degrees(theta))
    assert vf.distorted_radius == pytest.approx(theta * (1 - 0.3 * theta**2))
