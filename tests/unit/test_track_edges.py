"""The head-edge model of :func:`railsight.core.track.refine_rail`: a dark web or shadow line beside the head.

On a real rail (and in the simulator's looks with the foot visible) a narrow
dark line runs right beside each edge of the head: the web and the shadow
under the head's overhang.  Blurred, it pulls a 50 % level, or a single
blurred box, inside the edge (heads measured 60 mm for 66 mm).  The fitted
model has such a line along each outer edge.  A head without a line must
measure right; with a web of about a pixel under a blur of about a pixel it
still measures 0.4 px short (the line is not resolved): strict xfails.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from railsight.config import DetectSettings
from railsight.core import rails as rc
from railsight.core import track as tc
from railsight.stages.detect import track_params

sys.path.insert(0, str(Path(__file__).parent))
from test_rails_polarity import bands  # noqa: E402

GSD = 0.01


UNRESOLVED = pytest.mark.xfail(strict=True, raises=AssertionError, reason="issue 14 open: a web narrower than the blur is not resolved (width 0.4-0.9 px off)")


@pytest.mark.parametrize(
    ("head_mm", "line_px", "sides", "blur"),
    [
        pytest.param(66.0, 1.0, "both", 0.8, id="66mm-web-both", marks=UNRESOLVED),
        pytest.param(75.0, 0.6, "both", 1.0, id="75mm-web-both", marks=UNRESOLVED),
        pytest.param(70.0, 0.8, "left", 1.2, id="70mm-line-one-side", marks=UNRESOLVED),
        pytest.param(68.0, 0.0, "none", 1.0, id="68mm-no-line"),
        pytest.param(74.0, 0.0, "none", 0.6, id="74mm-no-line-sharp"),
    ],
)
def test_head_width_and_centre_with_a_dark_line_beside_the_edges(head_mm: float, line_px: float, sides: str, blur: float) -> None:
    st = DetectSettings(smooth_m=0.0, extend_m=0.0)
    t = head_mm / 1000.0 / GSD
    theta = math.radians(70.0)
    rho = 160.4
    foot = ([rho], 15.0, 120.0)  # the rail foot, 150 mm, lighter than the web
    layers = [foot]
    if sides == "both":
        layers.append(([rho], t + 2 * line_px, 40.0))
    elif sides == "left":
        layers.append(([rho - 0.5 * (t + line_px)], line_px, 40.0))
    layers.append(([rho], t, 170.0))
    img = cv2.GaussianBlur(bands((320, 320), theta, layers, 100.0, s=16), (0, 0), blur)
    noise = np.random.default_rng(3).normal(0.0, 2.0, img.shape).astype(np.float32)
    d = np.array([-math.sin(theta), math.cos(theta)])
    p0 = rho * np.array([math.cos(theta), math.sin(theta)])
    guess = np.array([p0 - 120 * d, p0 + 120 * d]) + 1.5 * np.array([math.cos(theta), math.sin(theta)])
    piece = tc.refine_rail((img + noise).astype(np.float32), np.ones(img.shape, bool), guess, GSD, track_params(st).profile)
    assert piece is not None and len(piece) >= 10
    width = np.hypot(*(piece.left - piece.right).T)
    centre = rc.normal_distance(rho, theta, piece.centre[:, 0], piece.centre[:, 1])
    # 0.15 px = 1.5 mm at 1 cm: the gauge figure (3 mm RMS) takes two such edges.
    assert abs(float(np.median(width)) - t) <= 0.15, (np.median(width), t)
    assert abs(float(np.median(centre))) <= 0.1, np.median(centre)


@pytest.mark.parametrize("which", ["left", "right"])
def test_gauge_every_metre_where_one_rail_lost_its_stations(which: str) -> None:
    """A rail whose stations dropped out over a metre: the gauge there comes from the other rail's stations."""
    st = DetectSettings()
    x = np.linspace(0.0, 20.0, 81)  # a station every 0.25 m
    half = 0.5 * (1.435 + 0.072)
    widen = np.where((x > 9.0) & (x < 12.0), 0.010, 0.0)  # the right rail 10 mm out from 9 to 12 m

    def rail(y: np.ndarray, keep: np.ndarray) -> tc.RailPiece:
        c = np.stack([x[keep], y[keep]], axis=1)
        return tc.orient_edges(tc.RailPiece(c, c + [0, 0.036], c - [0, 0.036]))

    hole = (x > 9.8) & (x < 11.2)  # 1.2 m without stations: four of them
    left = rail(np.full_like(x, half), ~hole if which == "left" else np.ones_like(hole))
    right = rail(-half - widen, ~hole if which == "right" else np.ones_like(hole))
    trk = tc.track_geometry(left, right, track_params(st).gauge)
    assert trk is not None
    # every metre of the 20 m track
    assert np.allclose(np.diff(trk.chainage_m), 1.0, atol=0.02) and trk.chainage_m[-1] >= 19.0, trk.chainage_m
    at = trk.chainage_m  # = x: the track runs east from x = 0
    in_hole = (at >= 9.9) & (at <= 11.1)
    assert in_hole.sum() == 2, at
    # the widening is measured in the hole as elsewhere
    assert np.allclose(trk.gauge_mm[in_hole], 1445.0, atol=0.5), trk.gauge_mm[in_hole]
    assert np.allclose(trk.gauge_mm[(at < 8.0) | (at > 13.0)], 1435.0, atol=1e-6)


@pytest.mark.parametrize(
    ("head_mm", "band", "shift", "ground"),
    [
        pytest.param(66.0, 0.6, 0.1, 150.0, id="66mm-band0.6-shift0.1-ground-lighter"),
        pytest.param(70.0, 0.5, -0.12, 60.0, id="70mm-band0.5-shift-0.12-ground-darker"),
        pytest.param(74.0, 0.45, 0.0, 150.0, id="74mm-band0.45-centred"),
    ],
)
def test_head_edges_beyond_a_narrow_polished_band_off_the_centre(head_mm: float, band: float, shift: float, ground: float) -> None:
    """A polished band narrower than the head and off its centre: the head's shoulders, not the band, give its edges."""
    st = DetectSettings(smooth_m=0.0, extend_m=0.0)  # nominal head 72 mm: the real one differs
    w = head_mm / 1000.0 / GSD
    theta = math.radians(70.0)
    rho = 160.4
    layers = [([rho], w, 100.0), ([rho + shift * w], band * w, 210.0)]  # the head's rusty top, then its band
    img = cv2.GaussianBlur(bands((320, 320), theta, layers, ground, s=16), (0, 0), 0.8)
    noise = np.random.default_rng(5).normal(0.0, 2.0, img.shape).astype(np.float32)
    d = np.array([-math.sin(theta), math.cos(theta)])
    p0 = rho * np.array([math.cos(theta), math.sin(theta)])
    guess = np.array([p0 - 120 * d, p0 + 120 * d]) + 1.0 * np.array([math.cos(theta), math.sin(theta)])
    piece = tc.refine_rail((img + noise).astype(np.float32), np.ones(img.shape, bool), guess, GSD, track_params(st).profile)
    assert piece is not None and len(piece) >= 10
    width = np.hypot(*(piece.left - piece.right).T)
    centre = rc.normal_distance(rho, theta, piece.centre[:, 0], piece.centre[:, 1])
    # The band's centre ± 36 mm (what the head got before) is shift·w (up to 0.9 px) and 72 - head_mm off.
    # 0.3 px = 3 mm at 1 cm on the width; the synthetic profiles without texture land within 0.1 px.
    assert abs(float(np.median(width)) - w) <= 0.3, (np.median(width), w)
    assert abs(float(np.median(centre))) <= 0.2, np.median(centre)
