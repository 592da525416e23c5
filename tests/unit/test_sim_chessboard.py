"""Simulated chessboards: OpenCV's own calibration recovers the lens they were rendered through."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from railsight.core.lens import PAPER_HERO5, valid_field
from railsight.sim.chessboard import BoardSpec, ChessboardSet, render_chessboards

PATTERN = (9, 6)


@pytest.fixture(scope="module")
def boards(hero5_chessboards: ChessboardSet) -> ChessboardSet:
    return hero5_chessboards


@pytest.fixture(scope="module")
def detections(boards: ChessboardSet) -> list[tuple[int, np.ndarray]]:
    found = []
    for i, img in enumerate(boards.images):
        ok, corners = cv2.findChessboardCornersSB(img, PATTERN)
        if ok:
            found.append((i, corners.reshape(-1, 2).astype(np.float64)))
    return found


def test_set_shape(boards: ChessboardSet) -> None:
    assert len(boards.images) == 22
    assert all(im.shape == (1080, 1920) and im.dtype == np.uint8 for im in boards.images)
    assert boards.object_points.shape == (54, 3)
    assert boards.image_points.shape == (22, 54, 2)
    np.testing.assert_allclose(boards.object_points[1] - boards.object_points[0], [0.03, 0, 0])
    assert boards.board.to_dict() == {"cols": 9, "rows": 6, "square_mm": 30.0}


def test_poses_cover_the_field(boards: ChessboardSet) -> None:
    m = boards.model
    depth = boards.tvecs[:, 2]
    assert depth.min() < 0.5 and depth.max() <= 1.3
    tilt = np.degrees(np.arccos(np.abs(boards.rotations[:, 2, 2])))
    assert tilt.max() > 25.0
    uv = boards.image_points.reshape(-1, 2)
    rd = np.hypot((uv[:, 0] - m.cx) / m.fx, (uv[:, 1] - m.cy) / m.fy)
    # Corners reach well out towards the edge of the valid field (0.718 in normalised distorted radius).
    assert rd.max() > 0.8 * valid_field(m).distorted_radius
    # All four quadrants of the frame are used.
    for su in (-1, 1):
        for sv in (-1, 1):
            assert np.any((su * (uv[:, 0] - m.cx) > 300) & (sv * (uv[:, 1] - m.cy) > 200))


def test_outside_valid_field_is_black(boards: ChessboardSet) -> None:
    m = boards.model
    vv, uu = np.mgrid[0 : m.height, 0 : m.width]
    rd = np.hypot((uu - m.cx) / m.fx, (vv - m.cy) / m.fy)
    outside = rd > valid_field(m).distorted_radius * 1.01
    inside = rd < valid_field(m).distorted_radius * 0.9
    for img in boards.images[:3]:
        assert img[outside].max() == 0
        assert img[inside].mean() > 60


def test_detected_corners_match_truth(boards: ChessboardSet, detections: list[tuple[int, np.ndarray]]) -> None:
    assert len(detections) >= 20
    errs = []
    for i, c in detections:
        truth = boards.image_points[i]
        # The detector may start from either end of the (180°-symmetric) grid.
        e = min(np.linalg.norm(c - truth, axis=1).mean(), np.linalg.norm(c[::-1] - truth, axis=1).mean())
        errs.append(e)
    assert np.median(errs) < 0.25


def test_opencv_calibration_recovers_truth(boards: ChessboardSet, detections: list[tuple[int, np.ndarray]]) -> None:
    m = boards.model
    obj = [boards.object_points.astype(np.float32) for _ in detections]
    img = [c.astype(np.float32) for _, c in detections]
    # flags=0: OpenCV's default 5-coefficient model k1 k2 p1 p2 k3, no initial guess.
    rms, k, dist, _, _ = cv2.calibrateCamera(obj, img, (m.width, m.height), None, None, flags=0)
    d = dist.ravel()
    assert rms < 0.5
    assert abs(k[0, 0] / m.fx - 1) < 0.005 and abs(k[1, 1] / m.fy - 1) < 0.005
    assert abs(k[0, 2] - m.cx) < 2.0 and abs(k[1, 2] - m.cy) < 2.0
    assert abs(d[0] - m.k1) < 0.01 and abs(d[1] - m.k2) < 0.02


def test_same_seed_same_images() -> None:
    small = PAPER_HERO5.scaled(0.25)
    board = BoardSpec(cols=5, rows=4, square_m=0.04)
    a = render_chessboards(small, n_views=2, board=board, seed=11)
    b = render_chessboards(small, n_views=2, board=board, seed=11)
    c = render_chessboards(small, n_views=2, board=board, seed=12)
    assert all(np.array_equal(x, y) for x, y in zip(a.images, b.images, strict=True))
    np.testing.assert_array_equal(a.image_points, b.image_points)
    assert not np.array_equal(a.image_points, c.image_points)
