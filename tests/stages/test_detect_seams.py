"""Chunked detection merged across seams, on the real detector: simulated true orthos cut into three chunks.

A 56 m window of an R = 300 m curve with two tracks and a +20 mm widening
that straddles the first cut is rendered as three overlapping chunk orthos
(each reaching 6 m beyond its cuts), each georeferenced a few millimetres
off (as independently adjusted chunks are).  The detect stage runs on each;
``merge_chunk_detections`` joins them.  The merged result must score like a
single detection (issue 7's figures: rail RMSE <= 0.02 m, gauge RMSE <= 5 mm,
completeness >= 98 %, no false line over 2 m), with one line per rail, the
chunks' offsets measured at each seam, and the widening one defect stretch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
import shapely
from rasterio.transform import Affine

from railsight.config import Settings
from railsight.core import seams as sm
from railsight.core.chunking import core_polygon
from railsight.io.layers import read_layer
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.ortho import OrthoSpec, ortho_truth, score_detection, write_ortho
from railsight.sim.world import GaugeDefect, World, WorldSpec
from railsight.stages.detect import detect_file
from railsight.stages.merge.detect import merge_chunk_detections

CRS = "EPSG:32636"
S0, S1 = 42.0, 98.0  # the corridor's chainage window (m)
CUTS = (60.0, 80.0)  # world chainage of the two cuts
MARGIN = 6.0  # chunk data beyond each cut (m)
SHIFTS = [(0.0, 0.0), (0.006, -0.005), (-0.004, 0.007)]  # each chunk's georeferencing error (m)
DEFECT = GaugeDefect(chainage_m=58.0, length_m=8.0, amplitude_mm=20.0, ramp_m=2.0, rail="left", track=0)


@pytest.fixture(scope="module")
def merged(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object, np.ndarray, list[np.ndarray]]:
    root = tmp_path_factory.mktemp("seams")
    world = World(WorldSpec(
        alignment=AlignmentSpec(length_m=200, radius_m=300, transition_m=10, lead_in_m=20, curve_length_m=120, azimuth_deg=110.0),
        second_track="left", gauge_defects=(DEFECT,),
    ))
    truth = ortho_truth(world, OrthoSpec(S0, S1))
    path = truth.centerlines[0][::5]  # the camera path: along track 0, a point every 0.5 m
    bounds = [S0 - 50.0, *CUTS, S1 + 50.0]
    cores = [core_polygon(path, b0 - S0, b1 - S0, 30.0) for b0, b1 in zip(bounds, bounds[1:], strict=False)]
    gpkgs = []
    for c in range(3):
        lo, hi = max(S0, bounds[c] - MARGIN), min(S1, bounds[c + 1] + MARGIN)
        tif = root / f"c{c}" / "ortho.tif"
        tif.parent.mkdir()
        write_ortho(tif, world, OrthoSpec(lo, hi), CRS)
        with rasterio.open(tif, "r+") as ds:  # this chunk's own georeferencing error
            ds.transform = Affine.translation(*SHIFTS[c]) @ ds.transform
        detect_file(tif, root / f"c{c}" / "detect", Settings())
        gpkgs.append(root / f"c{c}" / "detect" / "rails.gpkg")
    merge_chunk_detections(gpkgs, cores, path, root / "detect", CRS, Settings(), ortho=None)
    return root / "detect", truth, path, [np.asarray(s) for s in SHIFTS]


def test_merged_chunks_score_like_one_detection(merged) -> None:  # type: ignore[no-untyped-def]
    out, truth, path, _ = merged
    rails = read_layer(out / "rails.gpkg", "rails", CRS)
    gauge = read_layer(out / "rails.gpkg", "gauge", CRS)
    keys = sorted(zip(rails.attributes["track_id"].tolist(), rails.attributes["side"].tolist(), strict=True))
    assert keys == [(0, "left"), (0, "right"), (1, "left"), (1, "right")]  # one line per rail across both seams
    coords = [shapely.get_coordinates(g) for g in rails.geometries]
    pc = sm.PathChainage(path)
    for xy, (t, side) in zip(coords, zip(rails.attributes["track_id"], rails.attributes["side"], strict=True), strict=True):
        assert np.all(np.diff(pc.chainage(xy)) > 0)
        assert np.hypot(*np.diff(xy, axis=0).T).max() < 0.5  # no gap at a seam
        lat = float(np.median(pc.lateral(xy)))
        want = (0.0 if t == 0 else 4.5) + (0.75 if side == "left" else -0.75)  # the second track lies left, at 4.5 m
        assert abs(lat - want) < 0.05, (t, side, lat)
    gxy = shapely.get_coordinates(np.asarray(gauge.geometries, dtype=object))
    score = score_detection(truth, coords, gxy, gauge.attributes["gauge_mm"])
    assert score.rail_rmse_m <= 0.02, score
    assert score.gauge_rmse_mm <= 5.0, score
    assert score.completeness >= 0.98, score
    assert score.longest_false_m <= 2.0, score
    for t in (0, 1):
        sel = gauge.attributes["track_id"] == t
        ch = gauge.attributes["chainage_m"][sel]
        steps = np.diff(ch)
        assert np.all(steps > 0)
        # Across a seam the series runs on at about the gauge step (elsewhere it is the chunk's own, gaps included).
        s = pc.chainage(gxy[sel])
        for cut in CUTS:
            at = np.abs(0.5 * (s[1:] + s[:-1]) - (cut - S0)) < 2.0
            assert at.sum() >= 2 and np.all((steps[at] >= 0.5) & (steps[at] <= 1.5)), (cut, steps[at])
        assert len(ch) >= 0.95 * (S1 - S0 - 1)


def test_seam_offsets_and_the_defect_across_a_seam(merged) -> None:  # type: ignore[no-untyped-def]
    out, truth, path, shifts = merged
    js = json.loads((out / "detect.json").read_text())
    assert js["tracks"] == 2 and len(js["seams"]) == 2 and not [w for w in js["warnings"] if "seam" in w]
    pc = sm.PathChainage(path)
    for k, seam in enumerate(js["seams"]):
        assert seam["tracks_matched"] == 2
        s_cut = CUTS[k] - S0
        assert seam["chainage_m"] == pytest.approx(s_cut, abs=0.05)
        # The injected offset of the later chunk across the track, at the cut (left positive).
        t = pc.poly.locate(pc.poly.at([s_cut + pc.extend_m]))[2][0]
        n = np.array([-t[1], t[0]])
        want = 1000.0 * float(n @ (shifts[k + 1] - shifts[k]))
        for trk in seam["tracks"]:
            for rail in trk["rails"]:
                assert rail["overlap_m"] >= 2 * MARGIN - 1.0
                assert rail["overlap_median_mm"] == pytest.approx(want, abs=2.0), (k, trk, want)
    defects = read_layer(out / "rails.gpkg", "defects", CRS)
    assert len(defects.geometries) == 1, defects.attributes
    d = defects.attributes
    assert int(d["track_id"][0]) == 0 and d["status"][0] == "alert"
    assert abs(float(d["max_deviation_mm"][0]) - 20.0) <= 4.0
    # In the merged chainage (from the track's start at S0) it covers the widening and the first cut.
    assert d["from_m"][0] < CUTS[0] - S0 < d["to_m"][0]
    assert DEFECT.chainage_m - S0 - 2.5 <= d["from_m"][0] and d["to_m"][0] <= DEFECT.chainage_m + DEFECT.length_m - S0 + 2.5
