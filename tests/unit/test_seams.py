"""Merging chunk detections across seams (:mod:`railsight.core.seams`, ``detect.merge_chunk_detections``).

Synthetic detections, no simulator: a 600 m line (straight, or one R = 300 m
curve) cut into three chunks at 200 m and 400 m with 10 m of data beyond each
cut.  Each chunk's copy is shifted by a few centimetres (independent
georeferencing) and has its own track ids; the middle chunk's lines run
against travel (so its sides are swapped); a second track is seen by the
middle chunk only; the last chunk has a real 5 m gap in its left rail; a
+20 mm gauge widening straddles the first seam.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyogrio
import pytest
import shapely
from shapely.geometry import Polygon

from railsight.config import DetectSettings, Settings
from railsight.core import seams as sm
from railsight.core import track as tc
from railsight.core.chunking import core_polygon
from railsight.errors import ParameterError, ProjectError
from railsight.io.geotiff import write_geotiff
from railsight.io.gpkg import point_layer, write_gpkg
from railsight.io.layers import read_layer
from railsight.io.rails_gpkg import rails_layers
from railsight.stages.merge.detect import merge_chunk_detections

HALF = (1.435 + 0.072) / 2  # head centre to track centre (m)
LENGTH = 600.0
CUTS = (200.0, 400.0)
OVERLAP = 10.0  # data beyond each cut (m)
SHIFTS = np.array([[0.0, 0.0], [0.021, -0.016], [-0.012, 0.024]])  # each chunk's georeferencing error (m)
LOCAL_IDS = ({0: 3}, {0: 1, 1: 0}, {0: 5})  # global track -> the chunk's own id
SECOND = (250.0, 330.0, 4.5)  # the second track: chainage range and lateral offset (left), chunk 1 only
GAP = (470.0, 475.0)  # no left rail here (chunk 2)
WIDENING = (195.0, 206.0, 20.0)  # gauge +20 mm over this stretch, across the first seam
STEP = 1.0
ROW = tc.tolerance_row(DetectSettings().tolerances, 100.0)


# --------------------------------------------------------------------------- the synthetic corridor
@dataclass
class Line:
    """An analytic line: heading ``h0 + kappa * s``, positions and left normals."""

    kappa: float
    h0: float = math.radians(60.0)
    origin: tuple[float, float] = (500_000.0, 4_400_000.0)

    def at(self, s: np.ndarray, lat: float = 0.0) -> np.ndarray:
        s = np.asarray(s, float)
        h = self.h0 + self.kappa * s
        if self.kappa == 0:
            p = np.stack([s * math.cos(self.h0), s * math.sin(self.h0)], axis=1)
        else:
            k = self.kappa
            p = np.stack([(np.sin(h) - math.sin(self.h0)) / k, -(np.cos(h) - math.cos(self.h0)) / k], axis=1)
        n = np.stack([-np.sin(h), np.cos(h)], axis=1)
        return np.asarray(self.origin) + p + lat * n

    def normal(self, s: float) -> np.ndarray:
        h = self.h0 + self.kappa * s
        return np.array([-math.sin(h), math.cos(h)])


@dataclass
class Campaign:
    line: Line
    path_xy: np.ndarray
    cores: list[Polygon]
    chunks: list[sm.TrackVectors]


def _gauge_mm(s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    g = 1435.0 + rng.normal(0.0, 0.5, s.shape)
    g[(s >= WIDENING[0]) & (s <= WIDENING[1])] += WIDENING[2]
    return g


def campaign(kappa: float, seed: int = 0) -> Campaign:
    rng = np.random.default_rng(seed)
    line = Line(kappa)
    path_xy = line.at(np.arange(0.0, LENGTH + 0.5, 1.0))
    bounds = [-50.0, *CUTS, LENGTH + 50.0]
    cores = [core_polygon(path_xy, bounds[i], bounds[i + 1], 30.0) for i in range(3)]
    chunks = []
    for c in range(3):
        a, b = max(0.0, bounds[c] - OVERLAP), min(LENGTH, bounds[c + 1] + OVERLAP)
        reverse = c == 1
        vec = sm.TrackVectors()
        tracks = [(0, a, b, 0.0)] + ([(1, *SECOND)] if c == 1 else [])
        tabs = []
        for g, s0, s1, lat in tracks:
            tid = LOCAL_IDS[c][g]
            s = np.arange(s0, s1 + 1e-9, 0.25)
            for side, sign in (("left", 1.0), ("right", -1.0)):
                runs = [s]
                if c == 2 and side == "left" and g == 0:
                    runs = [s[s < GAP[0]], s[s > GAP[1]]]
                for run in runs:
                    xy = line.at(run, lat + sign * HALF) + SHIFTS[c]
                    label = side
                    if reverse:
                        xy, label = xy[::-1], {"left": "right", "right": "left"}[side]
                    vec.rails.append(sm.RailLine(xy, tid, label))
            centre = line.at(s, lat) + SHIFTS[c]
            # Gauge every metre along the chunk's own centre line, from its own start (the far end when reversed).
            off = rng.uniform(0.0, 1.0)
            stretch = 1.0 - kappa * lat  # length along an offset line per metre of path chainage
            marks = np.arange(0.0, s1 - s0 - off, STEP / stretch)
            sg = (s1 - off - marks) if reverse else (s0 + off + marks)
            if c == 2 and g == 0:
                sg = sg[(sg < GAP[0]) | (sg > GAP[1])]
            local = stretch * np.abs(sg - (s1 if reverse else s0))
            gmm = _gauge_mm(sg, rng)
            dev = gmm - 1435.0
            status = tc.gauge_status(dev, ROW)
            if reverse:
                centre = centre[::-1]
            vec.centerlines.append(sm.CentreLine(centre, tid))
            tabs.append(sm.GaugeTable(line.at(sg, lat) + SHIFTS[c], np.full(len(sg), tid, np.int64), local, gmm, dev, status.astype(object)))
            for d in tc.defect_stretches_along(centre, local, dev, status, STEP):
                vec.defects.append(sm.DefectLine(d.line, tid, d.from_m, d.to_m, d.max_deviation_mm, d.status))
        vec.gauge = sm.GaugeTable(
            *(np.concatenate([getattr(t, f) for t in tabs]) for f in ("xy", "track_id", "chainage_m", "gauge_mm", "deviation_mm", "status"))
        )
        chunks.append(vec)
    return Campaign(line, path_xy, cores, chunks)


def _merge(camp: Campaign) -> sm.MergeResult:
    st = DetectSettings()
    return sm.merge_detections(
        camp.chunks, camp.cores, camp.path_xy, gauge_step_m=STEP, tolerance_m=st.seam_tolerance_m,
        link_gap_m=st.link_gap_m, taper_m=st.seam_taper_m,
    )


# --------------------------------------------------------------------------- checks
def _running_together(a: np.ndarray, b: np.ndarray, within: float = 0.1) -> float:
    """Length (m) over which polyline ``b`` runs within ``within`` of ``a``."""
    dense = tc.resample_polyline(b, 0.05)
    d = shapely.distance(shapely.LineString(a), shapely.points(dense))
    return float(np.sum(d < within)) * 0.05


def _steps(xy: np.ndarray) -> np.ndarray:
    return np.hypot(*np.diff(xy, axis=0).T)


@pytest.fixture(scope="module", params=[0.0, -1.0 / 300.0], ids=["straight", "curve-r300"])
def merged(request: pytest.FixtureRequest) -> tuple[Campaign, sm.MergeResult]:
    camp = campaign(request.param)
    return camp, _merge(camp)


def test_one_rail_per_track_and_side_without_duplicates_or_gaps(merged: tuple[Campaign, sm.MergeResult]) -> None:
    camp, res = merged
    path = sm.PathChainage(camp.path_xy)
    rails = res.vectors.rails
    by = {}
    for r in rails:
        by.setdefault((r.track_id, r.side), []).append(r.coords)
    # Global ids 0.. in order of first appearance: the main track, then the second track (chunk 1 only).
    assert sorted(by) == [(0, "left"), (0, "right"), (1, "left"), (1, "right")]
    assert [len(by[k]) for k in sorted(by)] == [2, 1, 1, 1]  # the real 5 m gap stays: the main left rail is two lines
    for (t, side), lines in by.items():
        for xy in lines:
            s = path.chainage(xy)
            assert np.all(np.diff(s) > 0), f"track {t} {side}: runs back on itself (overlap at a splice)"
            assert _steps(xy).max() < 0.5, f"track {t} {side}: a gap inside a line"
    main_right = by[(0, "right")][0]
    s = path.chainage(main_right)
    assert s[0] == pytest.approx(0.0, abs=0.05) and s[-1] == pytest.approx(LENGTH, abs=0.05)
    left = sorted(by[(0, "left")], key=lambda xy: path.chainage(xy[:1])[0])
    s_a, s_b = path.chainage(left[0]), path.chainage(left[1])
    assert s_a[0] == pytest.approx(0.0, abs=0.05) and s_a[-1] == pytest.approx(GAP[0], abs=0.3)
    assert s_b[0] == pytest.approx(GAP[1], abs=0.3) and s_b[-1] == pytest.approx(LENGTH, abs=0.05)
    second = path.chainage(by[(1, "left")][0])
    assert second[0] == pytest.approx(SECOND[0], abs=0.05) and second[-1] == pytest.approx(SECOND[1], abs=0.05)
    # No duplicates: no two lines of one side run within 0.1 m of each other for more than 0.5 m.
    for side in ("left", "right"):
        same = [r.coords for r in rails if r.side == side]
        for i in range(len(same)):
            for j in range(len(same)):
                if i != j:
                    assert _running_together(same[i], same[j]) <= 0.5
    # Sides and positions: every rail within the chunks' few centimetres of the true one.
    for r in rails:
        lat0 = 0.0 if r.track_id == 0 else SECOND[2]
        want = lat0 + (HALF if r.side == "left" else -HALF)
        lat = path.lateral(r.coords)
        assert np.abs(lat - want).max() < 0.04, f"track {r.track_id} {r.side}: wrong side or place"


def test_centre_lines_and_lengths(merged: tuple[Campaign, sm.MergeResult]) -> None:
    camp, res = merged
    cls = {c.track_id: c for c in res.vectors.centerlines}
    assert sorted(cls) == [0, 1] and len(res.vectors.centerlines) == 2
    assert sm._length(cls[0].coords) == pytest.approx(LENGTH, abs=0.1)
    assert sm._length(cls[1].coords) == pytest.approx((SECOND[1] - SECOND[0]) * (1 - camp.line.kappa * SECOND[2]), abs=0.1)
    assert _steps(cls[0].coords).max() < 0.5
    assert res.members[0] == [(0, 3), (1, 1), (2, 5)] and res.members[1] == [(1, 0)]


def test_chainage_continuous_and_a_defect_across_a_seam_is_one_stretch(merged: tuple[Campaign, sm.MergeResult]) -> None:
    camp, res = merged
    g = res.vectors.gauge
    path = sm.PathChainage(camp.path_xy)
    for t in (0, 1):
        sel = g.track_id == t
        ch = g.chainage_m[sel]
        assert np.all(np.diff(ch) > 0)
        # Chainage runs along the merged centre line: here the path's own chainage (offset by the track start).
        start, lat = (0.0, 0.0) if t == 0 else SECOND[::2]
        s = path.chainage(g.xy[sel])
        assert np.abs(ch - (s - start) * (1 - camp.line.kappa * lat)).max() < 0.05
        steps = np.diff(ch)
        mid = s[:-1] + 0.5 * steps
        across_gap = (mid > GAP[0]) & (mid < GAP[1])
        assert np.all((steps[~across_gap] >= 0.5 * STEP) & (steps[~across_gap] <= 1.5 * STEP))
        near_seam = np.zeros_like(mid, bool)
        for c in CUTS:
            near_seam |= np.abs(mid - c) < 1.5
        assert np.abs(steps[~across_gap & ~near_seam] - STEP).max() < 0.01
        if t == 0:
            assert across_gap.sum() == 1 and 4.0 < steps[across_gap][0] < 7.0
            # One point per metre of track, no duplicates from the overlaps.
            assert abs(sel.sum() - (LENGTH - (GAP[1] - GAP[0]))) <= 3
    # Values kept: the points are the chunks' own.
    assert set(np.unique(g.status)) <= {"ok", "alert", "intervention"}
    assert np.allclose(g.deviation_mm, g.gauge_mm - 1435.0)
    defects = [d for d in res.vectors.defects if d.track_id == 0]
    assert len(defects) == 1, [(d.from_m, d.to_m) for d in defects]
    d = defects[0]
    assert d.status == "alert" and d.max_deviation_mm == pytest.approx(20.0, abs=2.0)
    assert d.from_m == pytest.approx(WIDENING[0], abs=1.0) and d.to_m == pytest.approx(WIDENING[1], abs=1.0)
    assert d.from_m < CUTS[0] < d.to_m
    assert not [x for x in res.vectors.defects if x.track_id == 1]


def test_seam_statistics_measure_the_chunks_offset(merged: tuple[Campaign, sm.MergeResult]) -> None:
    camp, res = merged
    assert [s.chunks for s in res.seams] == [(0, 1), (1, 2)]
    assert not res.warnings
    for k, seam in enumerate(res.seams):
        assert seam.chainage_m == pytest.approx(CUTS[k], abs=0.01)
        assert len(seam.matched) == 1 and seam.matched[0].track_id == 0 and not seam.ended and not seam.started
        # The later chunk relative to the earlier, across the track (left positive).
        want = 1000.0 * float(camp.line.normal(CUTS[k]) @ (SHIFTS[k + 1] - SHIFTS[k]))
        assert seam.matched[0].centre_at_cut_mm == pytest.approx(want, abs=1.0)
        sides = seam.matched[0].sides
        assert [x.side for x in sides] == ["left", "right"]
        for x in sides:
            assert x.at_cut_mm == pytest.approx(want, abs=1.0)
            assert x.overlap_median_mm == pytest.approx(want, abs=1.0)
            assert x.overlap_m == pytest.approx(2 * OVERLAP, abs=0.5)


def test_splice_joins_the_two_copies_smoothly(merged: tuple[Campaign, sm.MergeResult]) -> None:
    camp, res = merged
    path = sm.PathChainage(camp.path_xy)
    right = next(r.coords for r in res.vectors.rails if r.track_id == 0 and r.side == "right")
    lat = path.lateral(right)
    s = path.chainage(right)
    # Away from the seams each stretch is its chunk's copy; at a cut the lateral step is shared out, no jog.
    for k, c in enumerate(CUTS):
        n = camp.line.normal(c)
        lat_a = -HALF + float(n @ SHIFTS[k])
        lat_b = -HALF + float(n @ SHIFTS[k + 1])
        before = (s > c - 10) & (s < c - 3)
        after = (s > c + 3) & (s < c + 10)
        assert np.abs(lat[before] - lat_a).max() < 0.002 and np.abs(lat[after] - lat_b).max() < 0.002
        at = np.abs(s - c) < 2.5
        assert np.abs(np.diff(lat[at])).max() < 0.25 * abs(lat_b - lat_a) + 0.001


def test_unmatched_track_at_a_seam_is_reported() -> None:
    camp = campaign(0.0, seed=1)
    # The middle chunk's main track moved 1 m sideways: it can no longer continue chunk 0's or chunk 2's.
    ch = camp.chunks[1]
    n = camp.line.normal(300.0)
    moved = sm.TrackVectors(
        [sm.RailLine(r.coords + n, r.track_id, r.side) if r.track_id == 1 else r for r in ch.rails],
        [sm.CentreLine(c.coords + n, c.track_id) if c.track_id == 1 else c for c in ch.centerlines],
        ch.gauge, ch.defects,
    )
    camp.chunks[1] = moved
    res = _merge(camp)
    assert len(res.members) == 4  # chunk 0's, chunk 1's two, chunk 2's
    assert [s.ended for s in res.seams] == [[3], [1]] and [s.started for s in res.seams] == [[1], [5]]
    assert len(res.warnings) == 4 and "no continuation" in res.warnings[0]


def test_bad_arguments_are_refused() -> None:
    camp = campaign(0.0)
    with pytest.raises(ParameterError, match="3 chunk detections but 2 core"):
        sm.merge_detections(camp.chunks, camp.cores[:2], camp.path_xy, gauge_step_m=1.0)
    apart = [camp.cores[0], shapely.affinity.translate(camp.cores[1], 100.0, 0.0), camp.cores[2]]
    with pytest.raises(ParameterError, match="cores 0 and 1 share no edge"):
        sm.merge_detections(camp.chunks, apart, camp.path_xy, gauge_step_m=1.0)
    with pytest.raises(ParameterError, match="path_xy"):
        sm.merge_detections(camp.chunks, camp.cores, np.zeros((1, 2)), gauge_step_m=1.0)


# --------------------------------------------------------------------------- the stage function, through GeoPackages
CRS = "EPSG:32636"


def _fields(path: Path) -> dict[str, list[tuple[str, str]]]:
    out = {}
    for name, _ in pyogrio.list_layers(str(path)):
        info = pyogrio.read_info(str(path), layer=name)
        out[str(name)] = [(str(f), str(t)) for f, t in zip(info["fields"], info["dtypes"], strict=True)] + [("geometry", str(info["geometry_type"]))]
    return out


def test_merge_chunk_detections_writes_and_rereads(tmp_path: Path) -> None:
    camp = campaign(0.0)
    gpkgs = []
    for c, vec in enumerate(camp.chunks):
        gpkgs.append(write_gpkg(tmp_path / f"chunks/c{c:04d}/detect/rails.gpkg", rails_layers(vec), CRS))
    # The merged ortho: a plain grey raster over the corridor, 0.25 m pixels.
    lo = camp.path_xy.min(axis=0) - 20
    hi = camp.path_xy.max(axis=0) + 20
    from rasterio.transform import Affine

    w, h = int((hi[0] - lo[0]) / 0.25), int((hi[1] - lo[1]) / 0.25)
    ortho = write_geotiff(tmp_path / "ortho.tif", np.full((h, w, 3), 120, np.uint8), Affine(0.25, 0.0, lo[0], 0.0, -0.25, hi[1]), CRS)
    out = tmp_path / "detect"
    result = merge_chunk_detections(gpkgs, camp.cores, camp.path_xy, out, CRS, Settings(), ortho=ortho)
    assert sorted(p.name for p in result.outputs) == ["detect.json", "quicklook.png", "rails.gpkg"]
    assert all(p.is_file() for p in result.outputs)
    # Exactly the stage's own layers and fields.
    empty = write_gpkg(tmp_path / "empty.gpkg", rails_layers(sm.TrackVectors()), CRS)
    assert _fields(out / "rails.gpkg") == _fields(empty)
    rails = read_layer(out / "rails.gpkg", "rails", CRS)
    pairs = sorted(zip(rails.attributes["track_id"].tolist(), rails.attributes["side"].tolist(), strict=True))
    assert pairs == [(0, "left"), (0, "left"), (0, "right"), (1, "left"), (1, "right")]
    lengths = rails.attributes["length_m"]
    assert np.allclose(lengths, [g.length for g in rails.geometries], atol=1e-3)
    gauge = read_layer(out / "rails.gpkg", "gauge", CRS)
    ch = gauge.attributes["chainage_m"][gauge.attributes["track_id"] == 0]
    assert np.all(np.diff(ch) > 0) and ch[-1] > LENGTH - 2
    defects = read_layer(out / "rails.gpkg", "defects", CRS)
    assert len(defects.geometries) == 1 and defects.attributes["status"][0] == "alert"
    js = json.loads((out / "detect.json").read_text())
    assert js["tracks"] == 2 and js["chunks"] == 3 and len(js["seams"]) == 2
    want = 1000.0 * float(camp.line.normal(CUTS[0]) @ (SHIFTS[1] - SHIFTS[0]))
    assert js["seams"][0]["tracks"][0]["rails"][0]["overlap_median_mm"] == pytest.approx(want, abs=1.0)
    assert js["seam_offset_max_abs_mm"] == pytest.approx(max(abs(x) for x in js_offsets(js)), abs=0.1)
    img = cv2.imread(str(out / "quicklook.png"))
    assert img is not None
    red = (img[:, :, 2] > 200) & (img[:, :, 0] < 80)  # left rails drawn red on the grey ortho
    blue = (img[:, :, 0] > 200) & (img[:, :, 2] < 80)
    assert red.sum() > 100 and blue.sum() > 100


def js_offsets(js: dict) -> list[float]:
    return [r["overlap_median_mm"] for s in js["seams"] for t in s["tracks"] for r in t["rails"]]


def test_merge_with_an_empty_chunk_and_bad_inputs(tmp_path: Path) -> None:
    camp = campaign(0.0)
    gpkgs = [write_gpkg(tmp_path / f"c{c}.gpkg", rails_layers(vec), CRS) for c, vec in enumerate(camp.chunks)]
    # Chunk 1 found nothing: its file has no rails layer.
    gpkgs[1] = write_gpkg(tmp_path / "nothing.gpkg", [point_layer("other", [0.0], [0.0])], CRS)
    out = tmp_path / "detect"
    res = merge_chunk_detections(gpkgs, camp.cores, camp.path_xy, out, CRS, Settings())
    assert [p.name for p in res.outputs] == ["rails.gpkg", "detect.json"]
    rails = read_layer(out / "rails.gpkg", "rails", CRS)
    assert sorted(set(rails.attributes["track_id"].tolist())) == [0, 1]  # chunk 0's and chunk 2's: nothing joins them
    assert any("no continuation" in w for w in res.warnings)
    before = (out / "rails.gpkg").read_bytes()
    # A missing chunk file: a one-line error, and the earlier result stays whole.
    with pytest.raises(ProjectError, match="c9.gpkg: no detection for this chunk"):
        merge_chunk_detections([gpkgs[0], tmp_path / "c9.gpkg", gpkgs[2]], camp.cores, camp.path_xy, out, CRS, Settings())
    with pytest.raises(ParameterError, match="core 1: not a valid polygon"):
        merge_chunk_detections(gpkgs, [camp.cores[0], Polygon(), camp.cores[2]], camp.path_xy, out, CRS, Settings())
    from railsight.errors import FormatError

    with pytest.raises(FormatError, match="EPSG:32635"):
        merge_chunk_detections(gpkgs, camp.cores, camp.path_xy, out, "EPSG:32635", Settings())
    assert (out / "rails.gpkg").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["detect.json", "rails.gpkg"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".detect")]


def test_empty_layers_round_trip(tmp_path: Path) -> None:
    """A chunk whose detect found no track writes empty typed layers; merging such chunks gives empty layers."""
    camp = campaign(0.0)
    gpkgs = [write_gpkg(tmp_path / f"c{c}.gpkg", rails_layers(sm.TrackVectors()), CRS) for c in range(3)]
    res = merge_chunk_detections(gpkgs, camp.cores, camp.path_xy, tmp_path / "detect", CRS, Settings())
    assert res.summary["tracks"] == 0
    assert _fields(tmp_path / "detect/rails.gpkg") == _fields(gpkgs[0])


@pytest.mark.parametrize("kappa", [0.0, -1.0 / 300.0])
def test_core_polygons_tile_the_corridor(kappa: float) -> None:
    path = Line(kappa).at(np.arange(0.0, LENGTH + 0.5, 1.0))
    bounds = [-50.0, 137.3, 402.0, LENGTH + 50.0]
    cores = [core_polygon(path, bounds[i], bounds[i + 1], 30.0) for i in range(3)]
    assert all(c.is_valid for c in cores)
    for a, b in zip(cores, cores[1:], strict=False):
        shared = a.intersection(b)
        assert shared.area < 1e-6 and shared.length == pytest.approx(60.0, abs=1e-6)  # one 60 m cut line, no overlap
    corridor = shapely.LineString(path).buffer(25.0, cap_style="flat")
    assert shapely.union_all(cores).covers(corridor)
    assert sum(c.area for c in cores) == pytest.approx(shapely.union_all(cores).area, rel=1e-9)


# --------------------------------------------------------------------------- properties
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as hs  # noqa: E402


# Derandomized, no shrinking: the same examples every run, and a failure reports at once (shrinking one took minutes).
@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow], phases=[Phase.generate])
@given(
    kappa=hs.sampled_from([0.0, 1.0 / 300.0, -1.0 / 500.0]),
    cuts=hs.lists(hs.floats(30.0, 270.0), min_size=1, max_size=3).map(sorted).filter(lambda c: np.all(np.diff(c) > 25.0)),
    data=hs.data(),
)
def test_any_cuts_shifts_and_directions_merge_into_one_track(kappa: float, cuts: list[float], data: hs.DataObject) -> None:
    length = 300.0
    line = Line(kappa)
    path = line.at(np.arange(0.0, length + 0.5, 1.0))
    bounds = [-50.0, *cuts, length + 50.0]
    cores = [core_polygon(path, bounds[i], bounds[i + 1], 30.0) for i in range(len(bounds) - 1)]
    chunks = []
    for c in range(len(cores)):
        shift = np.array([data.draw(hs.floats(-0.03, 0.03)), data.draw(hs.floats(-0.03, 0.03))])
        reverse = data.draw(hs.booleans())
        tid = data.draw(hs.integers(0, 99))
        margin = data.draw(hs.floats(5.0, 12.0))
        a, b = max(0.0, bounds[c] - margin), min(length, bounds[c + 1] + margin)
        s = np.linspace(a, b, int(round((b - a) / 0.25)) + 1)
        vec = sm.TrackVectors()
        for side, sign in (("left", 1.0), ("right", -1.0)):
            xy = line.at(s, sign * HALF) + shift
            vec.rails.append(sm.RailLine(xy[::-1], tid, {"left": "right", "right": "left"}[side]) if reverse else sm.RailLine(xy, tid, side))
        centre = line.at(s) + shift
        vec.centerlines.append(sm.CentreLine(centre[::-1] if reverse else centre, tid))
        off = data.draw(hs.floats(0.0, 0.99))
        sg = (b - off - np.arange(0.0, b - a - off, STEP)) if reverse else (a + off + np.arange(0.0, b - a - off, STEP))
        gmm = np.full(len(sg), 1435.0)
        vec.gauge = sm.GaugeTable(
            line.at(sg) + shift, np.full(len(sg), tid, np.int64), np.abs(sg - (b if reverse else a)), gmm, gmm - 1435.0, np.full(len(sg), "ok", dtype=object)
        )
        chunks.append(vec)
    res = sm.merge_detections(chunks, cores, path, gauge_step_m=STEP)
    assert not res.warnings and list(res.members) == [0]
    pc = sm.PathChainage(path)
    assert sorted((r.track_id, r.side) for r in res.vectors.rails) == [(0, "left"), (0, "right")]
    for r in res.vectors.rails:
        s = pc.chainage(r.coords)
        assert np.all(np.diff(s) > 0) and _steps(r.coords).max() < 0.5
        assert s[0] == pytest.approx(0.0, abs=0.05) and s[-1] == pytest.approx(length, abs=0.05)
        want = HALF if r.side == "left" else -HALF
        assert np.abs(pc.lateral(r.coords) - want).max() < 0.045
    ch = res.vectors.gauge.chainage_m
    steps = np.diff(ch)
    assert np.all(steps >= 0.5 * STEP - 1e-6) and np.all(steps <= 1.5 * STEP + 1e-6)
    assert abs(len(ch) - length) <= len(cuts) + 1
    assert not res.vectors.defects
