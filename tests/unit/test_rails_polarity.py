"""Issue 14: the chain does not rely on one look — heads darker than their surroundings, a foot beside the head.

Small synthetic images in pixel units (x right, y down), as in test_rails.py.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from railsight.config import DetectSettings
from railsight.core import rails as rc
from railsight.core import track as tc
from railsight.stages.detect import track_params

GSD = 0.01
T_PX = 7.2  # 72 mm head at 1 cm


def bands(shape: tuple[int, int], theta: float, layers: list[tuple[list[float], float, float]], bg: float, s: int = 8) -> np.ndarray:
    """Bands ``(rhos, width_px, level)`` painted in order over ``bg`` along ``x cos θ + y sin θ = ρ`` (supersampled)."""
    h, w = shape
    yy, xx = np.mgrid[0 : h * s, 0 : w * s]
    d = ((xx + 0.5) / s - 0.5) * math.cos(theta) + ((yy + 0.5) / s - 0.5) * math.sin(theta)
    img = np.full(d.shape, bg, np.float32)
    for rhos, width, level in layers:
        for r in rhos:
            img[np.abs(d - r) <= 0.5 * width] = level
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def edge_inputs(img: np.ndarray, st: DetectSettings) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    g = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    edges, dil = rc.edge_image(g, st.canny_low, st.canny_high, st.dilate_px, st.dilate_iterations)
    return edges, dil, rc.gradient(g)


@pytest.mark.parametrize("polarity", [1, -1])
def test_thickness_constraint_holds_for_dark_and_bright_heads(polarity: int) -> None:
    st = DetectSettings()
    theta = math.radians(35.0)
    head, bg = (200.0, 100.0) if polarity > 0 else (60.0, 170.0)
    img = bands((300, 300), theta, [([190.0], T_PX, head)], bg)
    edges, dil, grad = edge_inputs(img, st)
    ey, ex = np.nonzero(edges)
    gx, gy = grad[0][ey, ex], grad[1][ey, ex]
    g = np.hypot(gx, gy) + 1e-9
    lines = rc.hough_lines(dil, 0.25, 100, 10)
    assert len(lines)

    def sides(pol: int) -> list[int]:
        return [
            rc.thickness_constraint(
                r, th, ex.astype(float), ey.astype(float), (gx * math.cos(th) + gy * math.sin(th)) / g,
                T_PX, 1.5, st.partner_ratio, 10, polarity=pol,
            )[0]
            for r, th in lines
        ]

    assert any(sides(0)), "either polarity accepts the head"
    assert any(sides(polarity)), "its own polarity accepts it"
    assert not any(sides(-polarity)), "the other polarity alone rejects it"
    segs = rc.window_segments(dil, edges, grad, GSD, track_params(st).hough)
    assert len(segs) == 1 and abs(abs(segs[0].rho) - 190.0) <= 1.0


def test_a_wide_dark_band_is_not_a_head() -> None:
    st = DetectSettings()
    img = bands((300, 300), math.radians(35.0), [([190.0], 3 * T_PX, 60.0)], 170.0)
    edges, dil, grad = edge_inputs(img, st)
    assert rc.window_segments(dil, edges, grad, GSD, track_params(st).hough) == []


@pytest.mark.parametrize("look", ["dark-head", "bright-head-dark-foot"])
def test_subpixel_edges_of_a_dark_head_and_of_a_head_on_its_foot(look: str) -> None:
    st = DetectSettings(smooth_m=0.0, extend_m=0.0)
    theta = math.radians(-25.0 + 90.0)
    rho = 150.3
    if look == "dark-head":
        layers, bg = [([rho], T_PX, 70.0)], 160.0
    else:  # a polished head on a rusty foot 150 mm wide, on mid-grey ballast: no band of the background beside the head
        layers, bg = [([rho], 15.0, 85.0), ([rho], T_PX, 212.0)], 130.0
    img = cv2.GaussianBlur(bands((300, 300), theta, layers, bg, s=16), (0, 0), 0.6)
    d = np.array([-math.sin(theta), math.cos(theta)])
    p0 = rho * np.array([math.cos(theta), math.sin(theta)])
    guess = np.array([p0 - 140 * d, p0 + 140 * d]) + 2.0 * np.array([math.cos(theta), math.sin(theta)])
    piece = tc.refine_rail(img.astype(np.float32), np.ones(img.shape, bool), guess, GSD, track_params(st).profile)
    assert piece is not None and len(piece) >= 10
    centre = rc.normal_distance(rho, theta, piece.centre[:, 0], piece.centre[:, 1])
    assert np.abs(centre).max() <= 0.05
    width = np.hypot(*(piece.left - piece.right).T)
    assert np.allclose(width, T_PX, atol=0.15)
    # A head fixed to the wrong polarity is not measured.
    wrong = "bright" if look == "dark-head" else "dark"
    profile = track_params(st.model_copy(update={"head_polarity": wrong})).profile
    assert tc.refine_rail(img.astype(np.float32), np.ones(img.shape, bool), guess, GSD, profile) is None


def _track_image(head: float, bg: float, foot: float | None, gsd: float = 0.02, size: int = 400) -> np.ndarray:
    """Two rails at gauge along a line at 30°, at chain resolution, with textured ballast."""
    st = DetectSettings()
    theta = math.radians(120.0)
    t = st.rail_head_width_m / gsd
    c = 0.5 * size * (math.cos(theta) + math.sin(theta))
    half = 0.5 * (st.gauge_mm / 1000.0 + st.rail_head_width_m) / gsd
    rhos = [c - half, c + half]
    layers = ([(rhos, 0.15 / gsd, foot)] if foot is not None else []) + [(rhos, t, head)]
    img = bands((size, size), theta, layers, bg, s=4)
    rng = np.random.default_rng(5)
    img = img + cv2.GaussianBlur(rng.normal(0, 12, img.shape).astype(np.float32), (0, 0), 0.8)
    return np.repeat(np.clip(img + 0.5, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


@pytest.mark.parametrize(
    ("head", "bg", "foot", "want"),
    [(210.0, 130.0, None, 1), (70.0, 150.0, None, -1), (210.0, 130.0, 85.0, 1)],
    ids=["bright-head", "rusty-dark-head", "bright-head-dark-foot"],
)
def test_bootstrap_finds_the_heads_whatever_their_look(head: float, bg: float, foot: float | None, want: int) -> None:
    st = DetectSettings()
    rgb = _track_image(head, bg, foot)
    labels, pairs, pol = rc.bootstrap_labels(rgb, np.ones(rgb.shape[:2], bool), 0.02, track_params(st).bootstrap)
    assert pairs >= 2 and pol == want
    # The track labels lie on the heads (not on the foot's strips beside them).
    grey = rgb[..., 0].astype(float)
    on = grey[labels == 1]
    assert abs(float(np.median(on)) - head) < 0.25 * abs(head - bg), (np.median(on), head)
