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


def _shadowed_track(gsd: float = 0.02, size: int = 400) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """Two rust heads, each with its shadow (dark, 15 cm) on the same side, on lighter brown ballast.

    Returns the image, the head mask and ``(θ, ρ of the first head, ρ of its shadow's outer rim)``.

    In grey each head is a step between its shadow and the ballast, not a
    line, while the rims of the two shadows on the ballast lie at gauge
    distance like the heads.
    """
    st = DetectSettings()
    theta = math.radians(120.0)
    t = st.rail_head_width_m / gsd
    c = 0.5 * size * (math.cos(theta) + math.sin(theta))
    half = 0.5 * (st.gauge_mm / 1000.0 + st.rail_head_width_m) / gsd
    rhos = [c - half, c + half]
    shadow = [r - 0.5 * t - 0.075 / gsd for r in rhos]
    colours = {"ballast": (150.0, 132.0, 112.0), "shadow": (42.0, 40.0, 44.0), "head": (125.0, 72.0, 44.0)}
    planes = [
        bands((size, size), theta, [(shadow, 0.15 / gsd, colours["shadow"][k]), (rhos, t, colours["head"][k])], colours["ballast"][k], s=4)
        for k in range(3)
    ]
    rng = np.random.default_rng(7)
    noise = cv2.GaussianBlur(rng.normal(0, 6, (size, size)).astype(np.float32), (0, 0), 0.8)
    rgb = np.clip(np.stack(planes, axis=2) + noise[..., None] + 0.5, 0, 255).astype(np.uint8)
    head = bands((size, size), theta, [(rhos, t, 1.0)], 0.0, s=4) > 0.5
    return rgb, head, (theta, rhos[0], shadow[0] - 0.075 / gsd)


def test_bootstrap_tells_heads_from_shadow_rims() -> None:
    """Matrix scene 7's look: rust heads between their shadows and lighter ballast.

    A segment along a head is a line on the colour channel, one along a
    shadow's rim is no line in grey (of either polarity), and the bootstrap's
    labels lie on the heads.  (On scene 7 itself the grey's paired "heads"
    were all shadow rims; there the old rule kept them and found nothing.)
    """
    st = DetectSettings()
    rgb, head, rails_rhos = _shadowed_track()
    t_px = st.rail_head_width_m / 0.02
    g = rc.grey(rgb)
    # The rule itself: a segment along a head's centre is a line in colour, one along a shadow's rim is not one in grey.
    lab_a = np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB)[..., 1])
    valid = np.ones(g.shape, bool)
    theta, rho, rim = rails_rhos

    def along(r: float) -> rc.Segment:
        """200 px of the line ``x cos θ + y sin θ = r`` about the image's middle."""
        n, d = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
        mid = r * n + float(np.array([200.0, 200.0]) @ d) * d
        p0, p1 = mid - 100 * d, mid + 100 * d
        return rc.Segment((float(p0[0]), float(p0[1])), (float(p1[0]), float(p1[1])), 0, r, theta)

    assert rc._is_line(lab_a, valid, along(rho), t_px, 1)
    assert not rc._is_line(g, valid, along(rim), t_px, 1) and not rc._is_line(g, valid, along(rim), t_px, -1)
    labels, pairs, _ = rc.bootstrap_labels(rgb, valid, 0.02, track_params(st).bootstrap)
    assert pairs >= 2
    # The labels lie on the heads, not on the rims of the shadows beside them.
    on = labels == 1
    assert float(np.mean(head[on])) > 0.8, float(np.mean(head[on]))


def test_a_head_between_dark_lines_on_brighter_ground_is_measured_on_the_top_hat() -> None:
    """Matrix scene 8's look: a dull head flanked by the dark lines of its web, brighter ground beyond.

    On the grey the profiles' background (a few pixels out) is the ground,
    brighter than the head, so no station measures; on the grey's top-hat at
    the head's scale (what detect falls back to) the head stands on the dark
    lines and its centre is measured where it is.
    """
    from railsight.stages.detect import _hat_greys

    st = DetectSettings(smooth_m=0.0, extend_m=0.0, head_polarity="bright")
    theta = math.radians(-25.0 + 90.0)
    rho = 150.3
    layers = [([rho], T_PX + 4.0, 45.0), ([rho], T_PX, 70.0)]
    img = cv2.GaussianBlur(bands((300, 300), theta, layers, 140.0, s=16), (0, 0), 0.6)
    d = np.array([-math.sin(theta), math.cos(theta)])
    p0 = rho * np.array([math.cos(theta), math.sin(theta)])
    guess = np.array([p0 - 140 * d, p0 + 140 * d]) + 1.0 * np.array([math.cos(theta), math.sin(theta)])
    valid = np.ones(img.shape, bool)
    profile = track_params(st).profile
    plain = tc.refine_rail(img.astype(np.float32), valid, guess, GSD, profile)
    assert plain is None or len(plain) < 10
    rgb = np.repeat(np.clip(img + 0.5, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    (hat, hat_profile), = _hat_greys(rgb, GSD, profile)
    piece = tc.refine_rail(hat, valid, guess, GSD, hat_profile)
    assert piece is not None and len(piece) >= 10
    centre = rc.normal_distance(rho, theta, piece.centre[:, 0], piece.centre[:, 1])
    assert np.abs(centre).max() <= 0.1, np.abs(centre).max()
    # Its width is not the head's: the opening follows the dark lines' blurred flanks into the head's
    # shoulders (6.3 px for 7.2 here), so a gauge from these edges comes out wide.
