"""The simulator's track geometry (issue 18): cant, twist / alignment / level faults, track shifts, in the truth."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from railsight.core.lens import pixel_rays
from railsight.errors import ParameterError
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.campaign import campaign_lens, motion_spec_for, simulate_campaign, world_spec_for
from railsight.sim.motion import Motion
from railsight.sim.ortho import OrthoSpec, ortho_truth, render_ortho
from railsight.sim.presets import CampaignSpec, campaign_spec, parse_track_shift
from railsight.sim.render import RAIL_TOP, Renderer, RenderSettings
from railsight.sim.truth_model import surface_height
from railsight.sim.world import GeometryFault, TrackShift, World, WorldSpec, world_spec_from_dict

# The module's fixtures are built once: keep its tests on one xdist worker.
pytestmark = pytest.mark.xdist_group("world_geometry")

ALIGN = AlignmentSpec(length_m=200.0, radius_m=300.0, turn="left", transition_m=30.0, curve_length_m=60.0, lead_in_m=40.0)
# Elements: straight 0-40, clothoid 40-70, arc 70-130, clothoid 130-160, straight 160-200.
FAULTS = (
    GeometryFault("level", chainage_m=10.0, length_m=8.0, amplitude_mm=-15.0),
    GeometryFault("twist", chainage_m=90.0, length_m=6.0, amplitude_mm=12.0),
    GeometryFault("twist", chainage_m=110.0, length_m=6.0, amplitude_mm=9.0, rail="right"),
    GeometryFault("alignment", chainage_m=170.0, length_m=10.0, amplitude_mm=20.0),
)


def _world(**kw: object) -> World:
    base = {"alignment": ALIGN, "cant_mm": 100.0, "geometry_faults": FAULTS}
    return World(WorldSpec(**(base | kw)))  # type: ignore[arg-type]


def _lateral(world: World, plain: World, key: tuple[int, str], step: float = 0.25) -> np.ndarray:
    """Signed lateral move (m, + left) of a truth rail line against the plain world's, per station."""
    a = world.rail_lines(step)[key]
    b = plain.rail_lines(step)[key]
    nrm = plain.alignment.normal(plain.chainages(step))
    return np.einsum("ij,ij->i", a[:, :2] - b[:, :2], nrm)


def test_cross_level_on_the_arc_is_the_cant_outer_rail_high() -> None:
    for turn, sign in (("left", -1.0), ("right", 1.0)):
        w = World(WorldSpec(alignment=replace(ALIGN, turn=turn), cant_mm=100.0))
        s = np.arange(70.0, 130.0, 0.25)
        assert np.allclose(1000 * w.cross_level(0, s), sign * 100.0, atol=1e-9)
        rails = w.rail_lines(0.25)
        i = (w.chainages(0.25) >= 70) & (w.chainages(0.25) <= 130)
        h = w.alignment.height(w.chainages(0.25))[i]
        # The outer rail (right on a left-hand curve) is 50 mm up, the inner 50 mm down.
        assert np.allclose(rails[(0, "left")][i, 2] - h, sign * 0.05, atol=1e-9)
        assert np.allclose(rails[(0, "right")][i, 2] - h, -sign * 0.05, atol=1e-9)
        straight = np.r_[np.arange(0, 40, 0.5), np.arange(160, 200, 0.5)]
        assert np.all(w.cross_level(0, straight) == 0.0)


def test_cant_ramps_linearly_along_the_transitions() -> None:
    w = World(WorldSpec(alignment=ALIGN, cant_mm=120.0))
    for a, b, c0, c1 in ((40.0, 70.0, 0.0, -120.0), (130.0, 160.0, -120.0, 0.0)):
        s = np.linspace(a, b, 61)
        cl = 1000 * w.cross_level(0, s)
        assert cl[0] == pytest.approx(c0, abs=1e-9) and cl[-1] == pytest.approx(c1, abs=1e-9)
        fit = np.polyfit(s, cl, 1)
        assert np.max(np.abs(np.polyval(fit, s) - cl)) < 1e-9
        # Linear in chainage means proportional to the clothoid's curvature.
        assert np.allclose(cl, -120.0 * w.alignment.curvature(s) * 300.0, atol=1e-9)


def test_each_fault_has_its_amplitude_and_place_in_the_rail_lines() -> None:
    w = _world()
    plain = _world(cant_mm=0.0, geometry_faults=())
    s = w.chainages(0.25)
    rails = w.rail_lines(0.25)
    h = w.alignment.height(s)
    cant = w.design_cant(s)
    dz_l = rails[(0, "left")][:, 2] - h - 0.5 * cant
    dz_r = rails[(0, "right")][:, 2] - h + 0.5 * cant
    # Level: both rails dip 15 mm, peaking at 14 m, nothing outside 10-18 m.
    for dz in (dz_l, dz_r):
        win = (s >= 0) & (s <= 40)
        k = int(np.argmin(np.where(win, dz, np.inf)))
        assert s[k] == pytest.approx(14.0, abs=0.25) and 1000 * dz[k] == pytest.approx(-15.0, abs=0.01)
        assert np.all(dz[win & ((s < 10) | (s > 18))] == 0)
    # Twist (rail "both" = the left rail): +12 mm on the left rail at 93 m; the right rail's twist
    # at 113 m drops the right rail by 9 mm; both raise the cross-level.
    k = int(np.argmax(np.where((s > 80) & (s < 100), dz_l, -np.inf)))
    assert s[k] == pytest.approx(93.0, abs=0.25) and 1000 * dz_l[k] == pytest.approx(12.0, abs=0.01)
    assert np.all(np.abs(dz_r[(s > 80) & (s < 100)]) < 1e-12)
    k = int(np.argmin(np.where((s > 100) & (s < 125), dz_r, np.inf)))
    assert s[k] == pytest.approx(113.0, abs=0.25) and 1000 * dz_r[k] == pytest.approx(-9.0, abs=0.01)
    cl = 1000 * (w.cross_level(0, s) - cant)
    assert cl[np.argmin(np.abs(s - 93.0))] == pytest.approx(12.0, abs=0.01)
    assert cl[np.argmin(np.abs(s - 113.0))] == pytest.approx(9.0, abs=0.01)
    # Alignment: both rails and the centre line 20 mm to the left at 175 m, the gauge unchanged.
    for side in ("left", "right"):
        lat = _lateral(w, plain, (0, side))
        k = int(np.argmax(lat))
        assert s[k] == pytest.approx(175.0, abs=0.25) and 1000 * lat[k] == pytest.approx(20.0, abs=0.05)
        assert np.all(np.abs(lat[(s < 170) | (s > 180)]) < 1e-6)
    cen = w.centerlines(0.25)[0] - plain.centerlines(0.25)[0]
    assert 1000 * float(np.max(np.einsum("ij,ij->i", cen[:, :2], plain.alignment.normal(s)))) == pytest.approx(20.0, abs=0.05)
    assert np.allclose(w.gauge_profile(0)[1], plain.gauge_profile(0)[1], atol=1e-9)
    # Running edges follow the rail tops (14 mm below them).
    edges = w.running_edges(0.25)
    assert np.allclose(edges[(0, "left")][:, 2], rails[(0, "left")][:, 2] - 0.014, atol=1e-9)


def test_one_rail_alignment_fault_changes_the_gauge() -> None:
    w = World(WorldSpec(alignment=ALIGN, geometry_faults=(GeometryFault("alignment", 50.0, 10.0, -8.0, rail="right"),)))
    s, g = w.gauge_profile(0, 0.25)
    assert g[np.argmin(np.abs(s - 55.0))] == pytest.approx(1435.0 + 8.0, abs=1e-6)  # right rail 8 mm further right
    assert np.allclose(w.centre_offset(0, s), 0.0)


def test_track_shift_moves_exactly_the_stretch() -> None:
    shift = TrackShift(from_m=60.0, to_m=72.0, lateral_mm=15.0, vertical_mm=-6.0, ramp_m=2.0)
    w = World(WorldSpec(alignment=ALIGN, track_shifts=(shift,)))
    plain = World(WorldSpec(alignment=ALIGN))
    s = w.chainages(0.25)
    outside = (s < 60.0) | (s > 72.0)
    full = (s >= 62.0) & (s <= 70.0)
    for side in ("left", "right"):
        lat = _lateral(w, plain, (0, side))
        dz = w.rail_lines(0.25)[(0, side)][:, 2] - plain.rail_lines(0.25)[(0, side)][:, 2]
        assert np.all(np.abs(lat[outside]) < 1e-9) and np.all(dz[outside] == 0)
        assert np.allclose(lat[full], 0.015, atol=2e-6) and np.allclose(dz[full], -0.006, atol=1e-12)
        ramp = (s > 60.0) & (s < 62.0)
        assert np.allclose(dz[ramp], -0.006 * (s[ramp] - 60.0) / 2.0, atol=1e-12)
    assert np.allclose(w.cross_level(0, s), 0.0)


def test_bad_track_geometry_is_refused_naming_it() -> None:
    with pytest.raises(ParameterError, match="geometry fault kind"):
        World(WorldSpec(alignment=ALIGN, geometry_faults=(GeometryFault("warp", 10.0, 5.0, 5.0),)))
    with pytest.raises(ParameterError, match="track shift"):
        World(WorldSpec(alignment=ALIGN, track_shifts=(TrackShift(10.0, 12.0, 5.0, ramp_m=2.0),)))
    with pytest.raises(ParameterError, match="cant_mm"):
        World(WorldSpec(alignment=ALIGN, cant_mm=-5.0))
    for text in ("40:50", "40:50:x", "40:50:1:2:3", "a:b:c"):
        with pytest.raises(ParameterError, match="--track-shift"):
            parse_track_shift(text)
    assert parse_track_shift("40:50:15") == TrackShift(40.0, 50.0, 15.0, 0.0)
    assert parse_track_shift("40:50:15:-5") == TrackShift(40.0, 50.0, 15.0, -5.0)
    with pytest.raises(ParameterError, match="--track-shift"):
        campaign_spec("demo", track_shifts=(TrackShift(40.0, 42.0, 15.0),))  # too short for its ramps


@pytest.mark.parametrize("text", ["40:50", "40:fifty:15", "50:40:15"])
def test_cli_bad_track_shift_is_one_line_naming_the_option(tmp_path: Path, text: str) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "railsight", "simulate", str(tmp_path / "c"), "--preset", "test-small", "--track-shift", text],
        capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and "--track-shift" in lines[0] and "Traceback" not in res.stderr, lines
    assert not (tmp_path / "c").exists()


def test_no_new_fields_keep_the_design_exactly() -> None:
    """A world with cant 0, no faults and no shifts keeps the plain truth to the bit."""
    spec = world_spec_for(campaign_spec("demo"))
    w = World(spec)
    s = w.chainages(0.5)
    for (k, side), line in w.rail_lines().items():
        assert np.array_equal(line[:, 2], w.alignment.height(s))
        assert np.array_equal(line, w.alignment.offset_points(s, w.rail_offset(k, side, s), 0.0))
    zero = World(replace(spec, cant_mm=0.0, track_shifts=(TrackShift(30.0, 40.0, 0.0, 0.0),)))
    for key, line in zero.rail_lines().items():
        assert np.array_equal(line, w.rail_lines()[key])
    assert not w.has_heights


def test_ortho_renderer_places_the_rails_where_the_truth_says() -> None:
    """Top-down ortho: the bright rail heads sit on the truth lines, alignment fault included."""
    fault = GeometryFault("alignment", chainage_m=20.0, length_m=10.0, amplitude_mm=30.0)
    w = World(WorldSpec(alignment=replace(ALIGN, radius_m=None), geometry_faults=(fault,)))
    spec = OrthoSpec(s_from_m=18.0, s_to_m=32.0, gsd_m=0.004, noise_dn=0.0)
    rgba, transform = render_ortho(w, spec)
    truth = ortho_truth(w, spec, step_m=0.5)
    grey = rgba[..., :3].astype(float).mean(axis=2)
    inv = ~transform
    for s0 in (19.0, 25.0, 31.0):
        for side in ("left", "right"):
            d_true = float(w.rail_offset(0, side, np.array([s0]))[0])
            dd = d_true + np.arange(-0.1, 0.1, 0.001)
            pts = w.alignment.offset_points(np.full(dd.size, s0), dd)
            col, row = inv @ (pts[:, 0], pts[:, 1])
            prof = grey[np.asarray(row, int), np.asarray(col, int)]
            head = prof > 0.5 * (prof.max() + np.median(prof))
            centre = float(np.mean(dd[head]))
            assert abs(centre - d_true) < 0.004, (s0, side, centre, d_true)
        i = int(np.argmin(np.abs(truth.chainage_m - s0)))
        c = truth.centerlines[0][i] - w.alignment.offset_points(np.array([s0]), 0.0)[0, :2]
        nrm = w.alignment.normal(np.array([s0]))[0]
        assert float(c @ nrm) == pytest.approx(float(fault.bump(np.array([s0]))[0]), abs=1e-6)


def test_camera_render_puts_each_rail_top_at_its_truth_height() -> None:
    """Range image of a camera render: rail-top pixels back-project onto the canted / faulted rail tops."""
    spec = campaign_spec("geometry", image_scale=0.3)
    w = World(world_spec_for(spec))
    motion = Motion(w.alignment, motion_spec_for(spec))
    lens = campaign_lens(spec).scaled(spec.image_scale)
    rend = Renderer(w, lens, RenderSettings(read_noise=0.0, shot_noise=0.0, exposure_s=0.0, aa_samples=1, seed=1))
    for s_cam in (70.0, 100.0):  # the arc (cant), the twist ahead, and the run-out of the cant
        c, r = motion.pose_at(motion.time_at_chainage(s_cam))
        _, tmap, mat = rend.render_truth(c, r)
        v, u = np.nonzero(mat == RAIL_TOP)
        rays, ok = pixel_rays(u.astype(float), v.astype(float), lens)
        x = c + (tmap[v, u][:, None] * rays) @ r
        s, d = w.alignment.to_track(x[:, 0], x[:, 1], s_hint=s_cam + 10.0)
        z = x[:, 2] - w.alignment.height(s)
        near = (s > s_cam + 6.0) & (s < s_cam + 25.0)
        for side in ("left", "right"):
            on = near & (np.abs(d - w.rail_offset(0, side, s)) < 0.03)
            assert on.sum() > 100
            err = z[on] - w.rail_top_dz(0, side, s[on])
            assert np.median(np.abs(err)) < 0.5e-3 and np.percentile(np.abs(err), 95) < 2e-3, (s_cam, side)
            assert np.median(np.abs(w.rail_top_dz(0, side, s[on]))) > 0.02  # the cant is really there


def test_truth_surface_raises_the_canted_rail_tops() -> None:
    w = _world()
    s = np.full(2, 100.0)
    d = np.array([w.rail_offset(0, "left", s[:1])[0], w.rail_offset(0, "right", s[:1])[0]])
    assert np.allclose(surface_height(w, s, d), [w.rail_top_dz(0, "left", s[:1])[0], w.rail_top_dz(0, "right", s[:1])[0]])


@pytest.fixture(scope="module")
def geometry_campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small campaign of the ``geometry`` preset with a track shift, written to disk."""
    out = tmp_path_factory.mktemp("geom") / "c"
    spec = campaign_spec(
        "geometry", length_m=24.0, image_scale=0.2, fps=5.0, calibration_views=6,
        track_shifts=(TrackShift(20.0, 30.0, 15.0, 5.0),),
    )
    simulate_campaign(out, spec)
    return out


def _geometry_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def test_geometry_csv_holds_the_planted_geometry(geometry_campaign: Path) -> None:
    g = _geometry_csv(geometry_campaign / "truth" / "geometry.csv")
    assert list(g) == ["track_id", "chainage_m", "cross_level_mm", "lateral_left_mm", "lateral_right_mm",
                       "dz_left_mm", "dz_right_mm", "curvature_per_km"]
    s = g["chainage_m"]
    assert np.allclose(np.diff(s), 0.25)
    info = json.loads((geometry_campaign / "truth" / "world.json").read_text())
    w = World(world_spec_from_dict(info["world"]))
    assert np.allclose(g["cross_level_mm"], 1000 * w.cross_level(0, s), atol=1e-3)
    for f in info["geometry"]["faults"]:
        k = int(np.argmin(np.abs(s - f["peak_chainage_m"])))
        base = w.design_cant(s[k : k + 1])[0] * 500.0
        if f["kind"] == "level":
            assert g["dz_left_mm"][k] - base == pytest.approx(f["amplitude_mm"], abs=1e-3)
            assert g["dz_right_mm"][k] + base == pytest.approx(f["amplitude_mm"], abs=1e-3)
        elif f["kind"] == "twist":
            assert g["cross_level_mm"][k] - 2 * base == pytest.approx(f["amplitude_mm"], abs=1e-3)
        else:
            assert g["lateral_left_mm"][k] == pytest.approx(f["amplitude_mm"], abs=1e-3)
            assert g["lateral_right_mm"][k] == pytest.approx(f["amplitude_mm"], abs=1e-3)
    # The track shift: 15 mm left and 5 mm up over 22-28 m (the level fault ends at 24 m),
    # nothing outside 20-30 m but the faults.
    full = (s > 24.0) & (s <= 28.0)
    assert np.allclose(g["lateral_left_mm"][full], 15.0, atol=1e-3) and np.allclose(
        g["dz_right_mm"][full] + 500 * w.design_cant(s[full]), 5.0, atol=1e-3
    )
    quiet = (s < 20.0) | ((s > 30.0) & (s < 140.0))
    assert np.all(g["lateral_left_mm"][quiet] == 0) and np.all(g["lateral_right_mm"][quiet] == 0)
    # Curvature: 1000 / 300 m on the arc, + left.
    assert np.max(g["curvature_per_km"]) == pytest.approx(1000 / 300, abs=1e-4)


def test_world_from_the_truth_json_reproduces_the_geometry(geometry_campaign: Path) -> None:
    info = json.loads((geometry_campaign / "truth" / "world.json").read_text())
    original = world_spec_for(campaign_spec(
        "geometry", length_m=24.0, image_scale=0.2, fps=5.0, calibration_views=6,
        track_shifts=(TrackShift(20.0, 30.0, 15.0, 5.0),),
    ))
    assert world_spec_from_dict(info["world"]) == original
    assert world_spec_for(CampaignSpec(**info["spec"])) == original
    assert original.cant_mm == 100.0 and len(original.geometry_faults) == 3 and len(original.track_shifts) == 1
    assert [f["peak_chainage_m"] for f in info["geometry"]["faults"]] == [20.0, 87.0, 149.0]
    # The truth rail lines on disk carry the heights.
    rails = json.loads((geometry_campaign / "truth" / "rails.geojson").read_text())
    w = World(original)
    for feat in rails["features"]:
        key = (feat["properties"]["track_id"], feat["properties"]["side"])
        assert np.allclose(np.array(feat["geometry"]["coordinates"]), w.rail_lines()[key], atol=1e-3)
