"""The rail-detection chain's pure functions on small synthetic images (pixel units, x right, y down)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from railsight.config import DetectSettings, settings_from_mapping
from railsight.core import rails as rc
from railsight.core import track as tc
from railsight.errors import ConfigError
from railsight.stages.detect import track_params

GSD = 0.01
T_PX = 7.2  # 72 mm head at 1 cm


def band_image(
    shape: tuple[int, int], theta: float, rhos: list[float], width: float, *, bg: float = 100.0, fg: float = 200.0,
    supersample: int = 8,
) -> np.ndarray:
    """Bright bands of ``width`` px centred on the lines ``x cos θ + y sin θ = ρ`` (antialiased by supersampling)."""
    h, w = shape
    s = supersample
    yy, xx = np.mgrid[0:h * s, 0:w * s]
    x = (xx + 0.5) / s - 0.5
    y = (yy + 0.5) / s - 0.5
    d = x * math.cos(theta) + y * math.sin(theta)
    inside = np.zeros(d.shape, bool)
    for r in rhos:
        inside |= np.abs(d - r) <= 0.5 * width
    img = np.where(inside, fg, bg).astype(np.float32)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def chain_inputs(img: np.ndarray, st: DetectSettings) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    g = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    edges, dil = rc.edge_image(g, st.canny_low, st.canny_high, st.dilate_px, st.dilate_iterations)
    return edges, dil, rc.gradient(g)


def test_normal_distance_is_eq7() -> None:
    theta, rho = math.radians(30.0), 10.0
    # A point on the line, and points 3 px either side along the normal (cos θ, sin θ).
    p = np.array([rho * math.cos(theta), rho * math.sin(theta)])
    n = np.array([math.cos(theta), math.sin(theta)])
    x = np.array([p[0], p[0] + 3 * n[0], p[0] - 3 * n[0]])
    y = np.array([p[1], p[1] + 3 * n[1], p[1] - 3 * n[1]])
    assert np.allclose(rc.normal_distance(rho, theta, x, y), [0.0, 3.0, -3.0])


@pytest.mark.parametrize("angle_deg", [17.0, 63.5, 131.0])
def test_rail_pair_at_known_angle_gives_known_rho_theta(angle_deg: float) -> None:
    st = DetectSettings()
    theta = math.radians(angle_deg)
    centre = 200.0 * math.cos(theta) + 200.0 * math.sin(theta)  # the line through the window centre
    gauge_px = (st.gauge_mm / 1000 + st.rail_head_width_m) / GSD
    rhos = [centre - 0.5 * gauge_px * 0.5, centre + 0.5 * gauge_px * 0.5]  # two rails 75 px apart (half gauge: fits)
    img = band_image((400, 400), theta, rhos, T_PX)
    edges, dil, grad = chain_inputs(img, st)
    segs = rc.window_segments(dil, edges, grad, GSD, track_params(st).hough)
    assert len(segs) == 2
    for seg in segs:
        dth = abs((seg.theta - theta + math.pi / 2) % math.pi - math.pi / 2)
        assert math.degrees(dth) <= 0.3
        # ρ of the head centre line, within 1.5 px (the accumulator's 1 px cells, rail points on whole pixels)
        rho = seg.rho if abs(seg.theta - theta) < math.pi / 2 else -seg.rho
        assert min(abs(rho - r) for r in rhos) <= 1.5
        assert seg.length >= 300  # it spans the window


def test_thickness_constraint_accepts_a_head_and_rejects_a_single_thick_edge() -> None:
    st = DetectSettings()
    theta = math.radians(40.0)
    # A rail head: a bright band t wide.
    head = band_image((300, 300), theta, [200.0], T_PX)
    # A single edge (bright half-plane, e.g. a cable trough's side), dilated into a thick line.
    yy, xx = np.mgrid[0:300, 0:300]
    step = np.where(xx * math.cos(theta) + yy * math.sin(theta) > 200.0, 200.0, 100.0).astype(np.float32)
    # A wide bright band (a sleeper's or trough lid's two edges 3 t apart).
    wide = band_image((300, 300), theta, [200.0], 3 * T_PX)
    results = {}
    for name, img in (("head", head), ("step", step), ("wide", wide)):
        edges, dil, grad = chain_inputs(img, st)
        ey, ex = np.nonzero(edges)
        gx, gy = grad[0][ey, ex], grad[1][ey, ex]
        g = np.hypot(gx, gy) + 1e-9
        lines = rc.hough_lines(dil, 0.25, 100, 10)
        assert len(lines), name
        sides = [
            rc.thickness_constraint(
                r, th, ex.astype(float), ey.astype(float), (gx * math.cos(th) + gy * math.sin(th)) / g,
                T_PX, 1.5, st.partner_ratio, 10,
            )[0]
            for r, th in lines
        ]
        results[name] = sides
        segs = rc.window_segments(dil, edges, grad, GSD, track_params(st).hough)
        if name == "head":
            assert len(segs) == 1 and abs(abs(segs[0].rho) - 200.0) <= 1.0
        else:
            assert segs == [], name
    assert any(s != 0 for s in results["head"])
    assert all(s == 0 for s in results["step"])
    assert all(s == 0 for s in results["wide"])


def test_subpixel_running_edges() -> None:
    st = DetectSettings(smooth_m=0.0, extend_m=0.0)
    theta = math.radians(-25.0 + 90.0)  # rail running at -25° from the x axis
    rho = 150.3  # a sub-pixel position
    img = band_image((300, 300), theta, [rho], T_PX, supersample=16)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    d = np.array([-math.sin(theta), math.cos(theta)])
    p0 = rho * np.array([math.cos(theta), math.sin(theta)])
    # A rough prediction 2 px off the true centre line.
    guess = np.array([p0 - 140 * d, p0 + 140 * d]) + 2.0 * np.array([math.cos(theta), math.sin(theta)])
    piece = tc.refine_rail(img.astype(np.float32), np.ones(img.shape, bool), guess, GSD, track_params(st).profile)
    assert piece is not None and len(piece) >= 10  # a station every 25 px
    centre = rc.normal_distance(rho, theta, piece.centre[:, 0], piece.centre[:, 1])
    assert np.abs(centre).max() <= 0.05  # px: half a millimetre at 1 cm
    for edge in (piece.left, piece.right):
        assert np.allclose(np.abs(rc.normal_distance(rho, theta, edge[:, 0], edge[:, 1])), 0.5 * T_PX, atol=0.1)
    width = np.hypot(*(piece.left - piece.right).T)
    assert np.allclose(width, T_PX, atol=0.15)


def test_gauge_classes_for_line_speed() -> None:
    st = DetectSettings()
    row = tc.tolerance_row(st.tolerances, 100.0)
    assert row[0] == 120.0 and row[3:] == [-9.0, 35.0]  # EN 13848-5: 80-120 km/h, immediate action -9/+35
    dev = np.array([0.0, 14.0, 20.0, 36.0, -4.0, -6.0, -10.0])
    assert list(tc.gauge_status(dev, row)) == ["ok", "ok", "alert", "intervention", "ok", "alert", "intervention"]
    assert tc.tolerance_row(st.tolerances, 60.0)[0] == 80.0
    assert tc.tolerance_row(st.tolerances, 400.0)[0] == 300.0


def test_defect_stretches_along_the_centre_line() -> None:
    centre = np.stack([np.linspace(0, 30, 61), np.zeros(61)], axis=1)
    piece = tc.RailPiece(centre, centre, centre)
    chain = np.arange(0.0, 31.0)
    gauge = np.full(chain.shape, 1435.0)
    gauge[10:19] += 20.0  # +20 mm over 8 m
    trk = tc.Track(piece, piece, centre, chain, gauge, np.stack([chain, np.zeros_like(chain)], axis=1))
    dev = gauge - 1435.0
    status = tc.gauge_status(dev, tc.tolerance_row(DetectSettings().tolerances, 100.0))
    defects = tc.defect_stretches(trk, dev, status, 1.0)
    assert len(defects) == 1
    d = defects[0]
    assert (d.from_m, d.to_m, d.max_deviation_mm, d.status) == (10.0, 18.0, 20.0, "alert")
    assert d.line[0][0] == pytest.approx(9.5) and d.line[-1][0] == pytest.approx(18.5)


def test_tolerance_table_is_validated() -> None:
    with pytest.raises(ConfigError, match="detect.tolerances"):
        settings_from_mapping({"detect": {"tolerances": [[100, 5, 15, -9, 35]]}})
    with pytest.raises(ConfigError, match="unknown setting 'detect.gauge'"):
        settings_from_mapping({"detect": {"gauge": 1435}})


def test_pairing_by_gauge_and_sides() -> None:
    st = DetectSettings()
    x = np.linspace(0, 20, 81)

    def rail(y: float) -> tc.RailPiece:
        c = np.stack([x, np.full_like(x, y)], axis=1)
        return tc.orient_edges(tc.RailPiece(c, c + [0, 0.036], c - [0, 0.036]))

    half = 0.5 * (1.435 + 0.072)
    pieces = [rail(half), rail(-half), rail(-half - 0.6), rail(4.5 + half)]  # a track, a distractor, a lone rail
    pairs = tc.pair_rails(pieces, track_params(st).pair)
    assert pairs == [(0, 1)]
    trk = tc.track_geometry(pieces[0], pieces[1], track_params(st).gauge)
    assert trk is not None
    assert np.allclose(trk.gauge_mm, 1435.0, atol=1e-6)
    assert trk.left.centre[0, 1] > 0 > trk.right.centre[0, 1]  # east-going (bearing 90°): left is north
    assert np.allclose(trk.centerline[:, 1], 0.0)
    assert trk.chainage_m[0] == 0.0 and trk.chainage_m[-1] >= 19.0  # every metre of the 20 m track


def test_fill_small_gaps_fills_the_hole_beside_a_rail_head_but_not_the_outside() -> None:
    from railsight.core.rails import fill_small_gaps

    rgb = np.full((60, 80, 3), 120, np.uint8)
    rgb[:, 30:37] = 200  # a 7 px rail head
    valid = np.ones((60, 80), bool)
    valid[:, 24:30] = False  # the 6 px hole the head hides from every camera
    valid[:, 60:] = False  # outside the corridor: 20 px wide
    out, ok = fill_small_gaps(rgb, valid, max_gap_px=12)
    assert ok[:, 24:30].all() and not ok[:, 62:].any()
    assert (out[:, 24:30] == 120).all()  # flat fill with the median, not the head's colour
    assert (out[:, 30:37] == 200).all() and (out[:, 29] != out[:, 30]).all()  # the head's edge stays a sharp step
    same, same_ok = fill_small_gaps(rgb, valid, max_gap_px=0)
    assert same is rgb and same_ok is valid


@pytest.mark.parametrize(
    ("head", "ballast"),
    [
        ((120.0, 125.0, 135.0), (140.0, 120.0, 80.0)),  # dull grey-blue head on brown ballast, equal luminance
        ((150.0, 70.0, 40.0), (150.0, 150.0, 150.0)),  # rust-red head on grey ballast: darker in grey
        ((230.0, 230.0, 230.0), (110.0, 105.0, 100.0)),  # polished head: brighter in grey
    ],
)
def test_head_axis_shows_the_head_whatever_its_colour(head: tuple[float, float, float], ballast: tuple[float, float, float]) -> None:
    """Along the heads' colour axis a head is brighter than what lies beside it, by many noise levels."""
    rng = np.random.default_rng(3)
    h, w = 96, 96
    x0, x1 = 44, 51  # a 7 px head along y
    rgb = np.empty((h, w, 3), np.float64)
    rgb[:] = ballast
    rgb[:, x0:x1] = head
    rgb = np.clip(rgb + rng.normal(0.0, 6.0, rgb.shape), 0, 255).astype(np.uint8)
    labels = np.zeros((h, w), np.int8)
    labels[:, x0 + 1 : x1 - 1] = 1
    labels[:, [x0, x1 - 1]] = -1
    hs, bs = rc.head_samples(rgb, labels, GSD, 0.072, 5000, rng)
    assert len(hs) > 100 and len(bs) > 100
    axis = rc.head_axis(hs, bs)
    assert axis is not None and abs(float(np.linalg.norm(axis)) - 1.0) < 1e-9
    g = rc.project_grey(rgb, axis)
    inside, outside = g[:, x0 + 1 : x1 - 1], np.concatenate([g[:, : x0 - 1], g[:, x1 + 1 :]], axis=1)
    contrast = float(inside.mean() - outside.mean())
    assert contrast > 0
    assert contrast > 5.0 * float(outside.std())
    # The plain grey shows the equal-luminance head hardly at all: the axis is what makes it visible.
    plain = rc.grey(rgb).astype(np.float64)
    plain_contrast = abs(float(plain[:, x0 + 1 : x1 - 1].mean() - plain[:, : x0 - 1].mean()))
    if abs(np.dot([0.299, 0.587, 0.114], np.subtract(head, ballast))) < 5:
        assert plain_contrast < 2.0 * float(plain[:, : x0 - 1].std())


def test_head_axis_refuses_too_few_samples() -> None:
    """No axis from a handful of pixels (the plain grey is used then)."""
    assert rc.head_axis(np.ones((5, 3)), np.zeros((500, 3))) is None
    assert rc.project_grey(np.full((4, 4, 3), 9, np.uint8), None).dtype == np.float32
