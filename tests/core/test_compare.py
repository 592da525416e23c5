"""core.compare on campaigns made from the simulator's truth lines with a known change.

Each seed draws another corridor (radius, turn, azimuth, a second track or not, where the shift sits and its
sign, whether the second campaign was driven the other way), writes both campaigns through
``railsight.io.rails_gpkg`` and reads them back through ``railsight.io.change_gpkg``, so the files' path is
tested too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from railsight.core import compare as cc
from railsight.core import seams as sm
from railsight.io.change_gpkg import read_campaign, write_change_gpkg
from railsight.io.gpkg import point_layer, write_gpkg
from railsight.io.layers import read_layer
from railsight.io.rails_gpkg import rails_layers
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.world import GaugeDefect, World, WorldSpec

CRS = "EPSG:32636"
SEEDS = range(6)


def plateau(a: float, b: float, amp: float, ramp: float = 2.0) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """``amp`` over ``[a, b]``, linear ramps of ``ramp`` outside it, 0 elsewhere."""
    return lambda s: np.interp(s, [a - ramp, a, b, b + ramp], [0.0, amp, amp, 0.0], left=0.0, right=0.0)


def zero(s: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.zeros_like(s)


@dataclass(frozen=True)
class Change:
    """What the second campaign changed: per-chainage lateral (m, left +) and vertical (m) shift of track 0."""

    lateral: Callable[[NDArray[np.float64]], NDArray[np.float64]] = zero
    vertical: Callable[[NDArray[np.float64]], NDArray[np.float64]] = zero
    reverse: bool = False


def campaign_file(path: Path, world: World, change: Change, geometry: bool = True, from_m: float = 0.0,
                  to_m: float | None = None, crs: str = CRS) -> Path:
    """A rails.gpkg of the world's truth lines (track 0 changed), chainage along the alignment (or reversed)."""
    a = world.alignment
    end = a.length_m if to_m is None else to_m
    s = np.arange(from_m, end + 1e-9, 0.25)
    length = a.length_m
    vec = sm.TrackVectors()
    gx, gt, gch, gg = [], [], [], []
    geo_xy, geo_t, geo_ch, zl, zr = [], [], [], [], []
    for k in range(len(world.track_offsets)):
        lat = change.lateral(s) if k == 0 else np.zeros_like(s)
        dz = change.vertical(s) if k == 0 else np.zeros_like(s)
        order = slice(None, None, -1) if change.reverse else slice(None)
        ch = (length - s) if change.reverse else s
        for side in ("left", "right"):
            xyz = a.offset_points(s, world.rail_offset(k, side, s) + lat, dz)
            # Driven the other way, the old left rail is the new right one.
            label = {"left": "right", "right": "left"}[side] if change.reverse else side
            vec.rails.append(sm.RailLine(xyz[order, :2], k, label))
        c = a.offset_points(s, world.track_offsets[k] + lat, dz)
        vec.centerlines.append(sm.CentreLine(c[order, :2], k))
        g = (world.running_edge_offset(k, "left", s) - world.running_edge_offset(k, "right", s)) * 1000.0
        every = np.arange(0, len(s), 4)  # a gauge point every metre
        gx.append(c[every, :2])
        gt.append(np.full(len(every), k))
        gch.append(ch[every])
        gg.append(g[every])
        top = a.offset_points(s, world.track_offsets[k], 0.0)[:, 2] + dz
        geo_xy.append(c[every, :2])
        geo_t.append(np.full(len(every), k))
        geo_ch.append(ch[every])
        zl.append(top[every])
        zr.append(top[every])
    gxy = np.vstack(gx)
    gmm = np.concatenate(gg)
    vec.gauge = sm.GaugeTable(gxy, np.concatenate(gt).astype(np.int64), np.concatenate(gch), gmm, gmm - 1435.0,
                              np.where(np.abs(gmm - 1435.0) > 10, "alert", "ok").astype(object))
    for d in world.spec.gauge_defects:
        sel = (s >= d.chainage_m) & (s <= d.chainage_m + d.length_m)
        if not sel.any():
            continue
        xy = a.offset_points(s[sel], world.track_offsets[d.track], 0.0)[:, :2]
        fr, to = (length - d.chainage_m - d.length_m, length - d.chainage_m) if change.reverse else (d.chainage_m, d.chainage_m + d.length_m)
        vec.defects.append(sm.DefectLine(xy, d.track, fr, to, d.amplitude_mm, "alert"))
    layers = rails_layers(vec)
    if geometry:
        z_left, z_right = np.concatenate(zl), np.concatenate(zr)
        if change.reverse:
            z_left, z_right = z_right, z_left
        xy = np.vstack(geo_xy)
        layers.append(point_layer("geometry", xy[:, 0], xy[:, 1], attributes={
            "track_id": np.concatenate(geo_t).astype(np.int64), "chainage_m": np.concatenate(geo_ch),
            "z_left_m": z_left, "z_right_m": z_right, "cross_level_mm": (z_left - z_right) * 1000.0,
        }))
    return write_gpkg(path, layers, crs)


def random_world(seed: int, defects: tuple[GaugeDefect, ...] = ()) -> World:
    rng = np.random.default_rng(seed)
    spec = AlignmentSpec(length_m=180.0, radius_m=float(rng.uniform(300, 1000)), turn=str(rng.choice(["left", "right"])),
                         transition_m=30.0, lead_in_m=30.0, curve_length_m=60.0, azimuth_deg=float(rng.uniform(0, 360)))
    return World(WorldSpec(alignment=spec, second_track=[None, "left", "right"][seed % 3], gauge_defects=defects, seed=seed))


@pytest.mark.parametrize("seed", SEEDS)
def test_lateral_shift_found_and_nothing_elsewhere(tmp_path: Path, seed: int) -> None:
    """A 15 mm lateral shift over 10 m: found within ±5 mm on both rails and the centre line, no change over 10 mm elsewhere."""
    rng = np.random.default_rng(100 + seed)
    a = float(rng.uniform(30, 140))
    amp = float(rng.choice([-1, 1])) * 0.015
    world = random_world(seed)
    old, _ = read_campaign(campaign_file(tmp_path / "old.gpkg", world, Change()))
    new, crs = read_campaign(campaign_file(tmp_path / "new.gpkg", world, Change(lateral=plateau(a, a + 10, amp), reverse=bool(seed % 2))))
    assert crs == CRS
    res = cc.compare_campaigns(old, new)
    assert res.vertical
    st = res.stations
    m0 = [m for m in res.matches if m.old_track == 0]
    assert len(m0) == 1 and m0[0].new_track == 0 and m0[0].reversed == bool(seed % 2)
    assert len(res.matches) == len(world.track_offsets)
    t0 = st.track_id == 0
    inside = t0 & (st.chainage_m >= a) & (st.chainage_m <= a + 10)
    assert inside.sum() >= 10
    for name in ("lateral_left_mm", "lateral_right_mm", "lateral_centre_mm"):
        v = st.values[name]
        assert np.nanmax(np.abs(v[inside] - amp * 1000)) <= 5.0, name
    outside = ~((st.track_id == 0) & (st.chainage_m > a - 2) & (st.chainage_m < a + 12))
    for name in cc.CHANGE_FIELDS:
        v = st.values[name][outside]
        assert np.all(np.abs(v[np.isfinite(v)]) <= 10.0), name
    # Gauge and heights unchanged; stations cover the line every metre.
    assert np.nanmax(np.abs(st.values["gauge_change_mm"])) < 1.0
    assert np.nanmax(np.abs(st.values["vertical_centre_mm"])) < 1.0
    assert np.count_nonzero(np.isfinite(st.values["lateral_centre_mm"][t0])) >= 178
    lat = [x for x in res.stretches if x.parameter.startswith("lateral")]
    assert {x.parameter for x in lat} == {"lateral_left_mm", "lateral_right_mm", "lateral_centre_mm"}
    for x in lat:
        assert x.track_id == 0 and a - 2 <= x.from_m and x.to_m <= a + 12 and abs(x.peak_mm - amp * 1000) <= 5.0


def test_vertical_shift_and_cant(tmp_path: Path) -> None:
    """A 20 mm lift over 8 m (geometry layers in both): vertical shift found, no cant change; the gpkg holds it."""
    world = random_world(7)
    old, _ = read_campaign(campaign_file(tmp_path / "old.gpkg", world, Change()))
    new, _ = read_campaign(campaign_file(tmp_path / "new.gpkg", world, Change(vertical=plateau(100, 108, 0.020))))
    res = cc.compare_campaigns(old, new)
    st = res.stations
    inside = (st.track_id == 0) & (st.chainage_m >= 100) & (st.chainage_m <= 108)
    for name in ("vertical_left_mm", "vertical_right_mm", "vertical_centre_mm"):
        assert np.nanmax(np.abs(st.values[name][inside] - 20.0)) <= 1.0
    assert np.nanmax(np.abs(st.values["cant_change_mm"])) < 1.0
    assert np.nanmax(np.abs(st.values["lateral_centre_mm"])) < 1.0
    out = write_change_gpkg(tmp_path / "change.gpkg", res, CRS)
    lay = read_layer(out, "stations", CRS)
    assert len(lay.geometries) == len(st)
    np.testing.assert_allclose(lay.attributes["vertical_centre_mm"], np.round(st.values["vertical_centre_mm"], 2), equal_nan=True)
    assert set(read_layer(out, "changes").attributes["parameter"]) == {"vertical_left_mm", "vertical_right_mm", "vertical_centre_mm"}


def test_without_geometry_layer_lateral_and_gauge_only(tmp_path: Path) -> None:
    world = random_world(3)
    old, _ = read_campaign(campaign_file(tmp_path / "old.gpkg", world, Change(), geometry=False))
    new, _ = read_campaign(campaign_file(tmp_path / "new.gpkg", world, Change(vertical=plateau(50, 60, 0.02))))
    assert old.geometry is None and new.geometry is not None
    res = cc.compare_campaigns(old, new)
    assert not res.vertical
    assert np.all(np.isnan(res.stations.values["vertical_centre_mm"]))
    assert np.all(np.isnan(res.stations.values["cant_change_mm"]))
    assert np.isfinite(res.stations.values["gauge_change_mm"]).sum() > 150


def test_defects_new_grown_gone(tmp_path: Path) -> None:
    """Gauge defects: one grows 8 -> 16 mm, one disappears, one appears; unchanged stays unchanged."""
    keep = GaugeDefect(chainage_m=20.0, length_m=4.0, amplitude_mm=12.0)
    grow_old = GaugeDefect(chainage_m=60.0, length_m=5.0, amplitude_mm=8.0)
    grow_new = GaugeDefect(chainage_m=59.0, length_m=7.0, amplitude_mm=16.0)
    gone = GaugeDefect(chainage_m=100.0, length_m=3.0, amplitude_mm=10.0, rail="right")
    appear = GaugeDefect(chainage_m=140.0, length_m=6.0, amplitude_mm=14.0)
    old_w = random_world(4, (keep, grow_old, gone))
    new_w = random_world(4, (keep, grow_new, appear))
    old, _ = read_campaign(campaign_file(tmp_path / "old.gpkg", old_w, Change()))
    new, _ = read_campaign(campaign_file(tmp_path / "new.gpkg", new_w, Change(reverse=True)))
    res = cc.compare_campaigns(old, new)
    got = sorted((d.change, round(d.from_m)) for d in res.defects)
    assert got == [("gone", 100), ("grown", 59), ("new", 140), ("unchanged", 20)]
    grown = next(d for d in res.defects if d.change == "grown")
    assert (grown.old_max_mm, grown.new_max_mm) == (8.0, 16.0)
    # The gauge change is seen at the stations too (the appeared defect widens the gauge by 14 mm).
    st = res.stations
    at = (st.track_id == 0) & (st.chainage_m >= 141) & (st.chainage_m <= 145)
    np.testing.assert_allclose(st.values["gauge_change_mm"][at], 14.0, atol=0.5)


def test_partial_overlap_and_no_overlap(tmp_path: Path) -> None:
    world = random_world(5)
    old, _ = read_campaign(campaign_file(tmp_path / "old.gpkg", world, Change(), to_m=100.0))
    new, _ = read_campaign(campaign_file(tmp_path / "new.gpkg", world, Change(), from_m=60.0))
    res = cc.compare_campaigns(old, new)
    m = next(m for m in res.matches if m.old_track == 0)
    assert 59.5 <= m.from_m <= 60.5 and 99.5 <= m.to_m <= 100.0
    assert res.stations.chainage_m.min() >= 60.0 and res.stations.chainage_m.max() <= 100.0
    far, _ = read_campaign(campaign_file(tmp_path / "far.gpkg", world, Change(), from_m=120.0))
    res = cc.compare_campaigns(old, far)
    assert res.matches == [] and len(res.stations) == 0 and res.unmatched_old == sorted(set(range(len(world.track_offsets))))


def test_params_validated() -> None:
    with pytest.raises(Exception, match="step_m"):
        cc.CompareParams(step_m=0)


def world_file(path: Path, world: World, heights: bool = True) -> Path:
    """A rails.gpkg straight from the simulator's truth (rail lines, centre lines, gauge, and a geometry layer of rail-top heights)."""
    s = world.chainages(0.25)
    every = np.arange(0, len(s), 4)
    rails, cls = world.rail_lines(0.25), world.centerlines(0.25)
    vec = sm.TrackVectors()
    gxy, gt, gch, gmm, z_l, z_r = [], [], [], [], [], []
    for k in range(len(world.track_offsets)):
        vec.rails += [sm.RailLine(rails[(k, side)][:, :2], k, side) for side in ("left", "right")]
        vec.centerlines.append(sm.CentreLine(cls[k][:, :2], k))
        gxy.append(cls[k][every, :2])
        gt.append(np.full(len(every), k, np.int64))
        gch.append(s[every])
        gmm.append(world.gauge_profile(k, 0.25)[1][every])
        z_l.append(rails[(k, "left")][every, 2])
        z_r.append(rails[(k, "right")][every, 2])
    g = np.concatenate(gmm)
    vec.gauge = sm.GaugeTable(np.vstack(gxy), np.concatenate(gt), np.concatenate(gch), g, g - 1435.0, np.full(len(g), "ok", dtype=object))
    zl, zr = np.concatenate(z_l), np.concatenate(z_r)
    if not heights:
        zl, zr = np.full_like(zl, np.nan), np.full_like(zr, np.nan)
    xy = np.vstack(gxy)
    geo = point_layer("geometry", xy[:, 0], xy[:, 1], attributes={
        "track_id": np.concatenate(gt), "chainage_m": np.concatenate(gch), "z_left_m": zl, "z_right_m": zr,
        "cross_level_mm": (zl - zr) * 1000.0})
    return write_gpkg(path, [*rails_layers(vec), geo], CRS)


@pytest.mark.parametrize("seed", range(3))
def test_sim_truth_cant_twist_and_track_shift(tmp_path: Path, seed: int) -> None:
    """The simulator's own world (cant on the curve) twice, the second with a TrackShift (lateral and vertical) and a twist.

    Shifts and cant change come out as the world's truth says (World.centre_offset, rail_top_dz, cross_level), and
    the 100 mm design cant, the same in both, is no change.
    """
    from railsight.sim.world import GeometryFault, TrackShift

    rng = np.random.default_rng(200 + seed)
    spec = AlignmentSpec(length_m=180.0, radius_m=float(rng.uniform(300, 1000)), turn=str(rng.choice(["left", "right"])),
                         transition_m=30.0, lead_in_m=30.0, curve_length_m=60.0, azimuth_deg=float(rng.uniform(0, 360)))
    base = WorldSpec(alignment=spec, cant_mm=100.0, second_track=[None, "left", "right"][seed], seed=seed)
    a = float(rng.uniform(20, 60))
    shift = TrackShift(a, a + 10.0, lateral_mm=float(rng.choice([-15.0, 15.0])), vertical_mm=float(rng.uniform(-20, 20)))
    twist = GeometryFault("twist", 120.0, 9.0, float(rng.choice([-12.0, 12.0])), rail=str(rng.choice(["left", "right"])))
    w_old = World(base)
    w_new = World(replace(base, track_shifts=(shift,), geometry_faults=(twist,)))
    old, _ = read_campaign(world_file(tmp_path / "old.gpkg", w_old))
    new, _ = read_campaign(world_file(tmp_path / "new.gpkg", w_new))
    res = cc.compare_campaigns(old, new)
    assert res.vertical
    st = res.stations
    t0 = st.track_id == 0
    s = st.chainage_m[t0]
    v = {k: x[t0] for k, x in st.values.items()}
    truth = {
        "lateral_centre_mm": (w_new.centre_offset(0, s) - w_old.centre_offset(0, s)) * 1000,
        "lateral_left_mm": (w_new.rail_offset(0, "left", s) - w_old.rail_offset(0, "left", s)) * 1000,
        "lateral_right_mm": (w_new.rail_offset(0, "right", s) - w_old.rail_offset(0, "right", s)) * 1000,
        "vertical_left_mm": (w_new.rail_top_dz(0, "left", s) - w_old.rail_top_dz(0, "left", s)) * 1000,
        "vertical_right_mm": (w_new.rail_top_dz(0, "right", s) - w_old.rail_top_dz(0, "right", s)) * 1000,
        "vertical_centre_mm": (w_new.centre_dz(0, s) - w_old.centre_dz(0, s)) * 1000,
        "cant_change_mm": (w_new.cross_level(0, s) - w_old.cross_level(0, s)) * 1000,
        "cant_old_mm": w_old.cross_level(0, s) * 1000,
    }
    assert np.nanmax(np.abs(truth["cant_old_mm"])) == pytest.approx(100.0, abs=0.5)  # the design cant is there
    for name, want in truth.items():
        assert np.all(np.isfinite(v[name])), name
        # Medians over one metre of samples against the value at the station: a ramp of 15 mm over 2 m moves 3.75 mm per 0.5 m.
        assert np.max(np.abs(v[name] - want)) <= 2.0, (name, float(np.max(np.abs(v[name] - want))))
    peak = int(np.argmin(np.abs(s - twist.peak_chainage_m)))
    assert v["cant_change_mm"][peak] == pytest.approx(twist.amplitude_mm, abs=1.0)
    quiet = (s < a - 1) | ((s > a + 11) & (s < 119)) | (s > 130)
    for name in cc.CHANGE_FIELDS:
        assert np.nanmax(np.abs(v[name][quiet])) <= 1.0, name
    assert any(x.parameter == "cant_change_mm" and 119 <= x.from_m <= x.to_m <= 130 for x in res.stretches)


def test_geometry_layer_without_heights_is_no_vertical(tmp_path: Path) -> None:
    """A geometry layer whose heights are NaN (detect without a surface model) gives no vertical shift, not a NaN one."""
    w = random_world(0)
    old, _ = read_campaign(world_file(tmp_path / "old.gpkg", w, heights=False))
    new, _ = read_campaign(world_file(tmp_path / "new.gpkg", w))
    assert old.geometry is not None and not cc.has_heights(old) and cc.has_heights(new)
    res = cc.compare_campaigns(old, new)
    assert not res.vertical and np.all(np.isnan(res.stations.values["cant_change_mm"]))
