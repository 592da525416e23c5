"""``railsight compare`` end to end on files: outputs, the one-line refusals and their exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import shapely

from core.test_compare import Change, campaign_file, plateau, random_world
from railsight.core.seams import Polyline, TrackVectors
from railsight.io.layers import layer_names, read_layer
from railsight.io.rails_gpkg import write_rails_gpkg
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.ortho import OrthoSpec, write_ortho
from railsight.sim.world import TrackShift, World, WorldSpec


def railsight(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "railsight", *map(str, args)], capture_output=True, text=True, timeout=300)


def one_line_error(result: subprocess.CompletedProcess[str], code: int, *words: str) -> None:
    assert result.returncode == code, result.stderr
    lines = [ln for ln in result.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_compare_writes_change_and_page(tmp_path: Path) -> None:
    world = random_world(2)
    (tmp_path / "old" / "detect").mkdir(parents=True)
    (tmp_path / "new").mkdir()
    campaign_file(tmp_path / "old" / "detect" / "rails.gpkg", world, Change())  # a project's layout
    campaign_file(tmp_path / "new" / "rails.gpkg", world, Change(lateral=plateau(80, 90, 0.015)), geometry=False)  # detect --ortho's
    out = tmp_path / "change"
    r = railsight("compare", tmp_path / "old", tmp_path / "new", "-o", out)
    assert r.returncode == 0, r.stderr
    note = " ".join(r.stderr.split())  # the note goes to stderr, wrapped to the terminal
    assert "no 'geometry' layer in" in note and "new/rails.gpkg" in note
    assert sorted(p.name for p in out.iterdir()) == ["change.gpkg", "compare.html", "compare.json"]
    s = json.loads((out / "compare.json").read_text())
    assert s["vertical"] is False and "lateral shift and gauge only" in s["vertical_note"]
    assert s["fields"]["vertical_centre_mm"] is None and s["fields"]["cant_change_mm"] is None
    c = s["fields"]["lateral_centre_mm"]
    assert abs(c["max_abs_mm"] - 15.0) <= 5.0 and c["at_track"] == 0 and 80 <= c["at_chainage_m"] <= 90
    assert {x["parameter"] for x in s["changes"]} == {"lateral_left_mm", "lateral_right_mm", "lateral_centre_mm"}
    assert set(layer_names(out / "change.gpkg")) == {"stations", "tracks", "changes", "defects"}
    st = read_layer(out / "change.gpkg", "stations", "EPSG:32636")
    a = st.attributes
    shifted = (a["track_id"] == 0) & (a["chainage_m"] >= 80) & (a["chainage_m"] <= 90)
    assert np.all(np.abs(a["lateral_centre_mm"][shifted] - 15.0) <= 5.0)
    assert np.all(np.abs(a["lateral_centre_mm"][(a["chainage_m"] < 78) | (a["chainage_m"] > 92)]) <= 10.0)
    page = (out / "compare.html").read_text()
    assert page.count("data:image/png;base64,") == len(s["tracks"])
    assert "http://" not in page and "https://" not in page and "<link" not in page and "<script" not in page

    again = railsight("compare", tmp_path / "old", tmp_path / "new", "-o", out)
    one_line_error(again, 2, str(out), "--overwrite")
    assert railsight("compare", tmp_path / "old", tmp_path / "new", "-o", out, "--overwrite").returncode == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_compare_refuses_other_crs_no_overlap_and_missing(tmp_path: Path) -> None:
    world = random_world(1)
    old = campaign_file(tmp_path / "old.gpkg", world, Change(), to_m=80.0)
    other = campaign_file(tmp_path / "utm33.gpkg", world, Change(), crs="EPSG:32633")
    far = campaign_file(tmp_path / "far.gpkg", world, Change(), from_m=100.0)
    out = tmp_path / "out"
    one_line_error(railsight("compare", old, other, "-o", out), 3, "EPSG:32636", "EPSG:32633", "one CRS")
    one_line_error(railsight("compare", old, far, "-o", out), 5, "do not overlap")
    one_line_error(railsight("compare", old, tmp_path / "nothing", "-o", out), 3, "NEW", "rails.gpkg")
    one_line_error(railsight("compare", old, old, "-o", out, "--step-m", "0"), 2, "step_m")
    empty = write_rails_gpkg(tmp_path / "empty.gpkg", TrackVectors(), "EPSG:32636")  # detect found no track
    one_line_error(railsight("compare", old, empty, "-o", out), 5, "empty.gpkg", "no track")
    assert not out.exists()


E2E_SEEDS = (0, 1)


@pytest.mark.slow
@pytest.mark.parametrize("seed", E2E_SEEDS)
def test_compare_detected_orthos_find_track_shift(tmp_path: Path, seed: int) -> None:
    """Two top-down orthos of one corridor, the second with TrackShift(15 mm over 10 m); detect --ortho each, compare.

    The figure of issue 18: the shift found within ±5 mm where it is full, no change over 10 mm elsewhere.
    Each seed draws the curve (R 300-1000 m, either way), the azimuth, the side and place of the shift and the
    two renders' noise.
    """
    rng = np.random.default_rng(seed)
    crs = "EPSG:32636"
    spec = AlignmentSpec(length_m=200.0, radius_m=float(rng.uniform(300, 1000)), turn=str(rng.choice(["left", "right"])),
                         transition_m=20.0, lead_in_m=30.0, curve_length_m=60.0, azimuth_deg=float(rng.uniform(0, 360)))
    a = float(rng.uniform(60, 80))
    lateral = float(rng.choice([-1.0, 1.0])) * 15.0
    shift = TrackShift(from_m=a, to_m=a + 10.0, lateral_mm=lateral)
    base = WorldSpec(alignment=spec, seed=seed)
    window = OrthoSpec(50.0, 100.0, seed=10 * seed + 1)
    write_ortho(tmp_path / "old.tif", World(base), window, crs)
    write_ortho(tmp_path / "new.tif", World(replace(base, track_shifts=(shift,))), replace(window, seed=10 * seed + 2), crs)
    for name in ("old", "new"):
        r = railsight("detect", "--ortho", tmp_path / f"{name}.tif", "-o", tmp_path / name)
        assert r.returncode == 0, r.stderr
    out = tmp_path / "cmp"
    r = railsight("compare", tmp_path / "old", tmp_path / "new", "-o", out)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "compare.json").read_text())
    assert not s["vertical"]  # detect --ortho has no surface model: no geometry layer
    assert len(s["tracks"]) == 1 and s["tracks"][0]["overlap_m"] >= 45.0
    lay = read_layer(out / "change.gpkg", "stations", crs)
    st = lay.attributes
    # Where each station is on the alignment, and whether the old campaign's chainage runs along it (left is + then).
    truth = Polyline(World(base).alignment.offset_points(np.arange(0.0, 200.01, 0.25), 0.0)[:, :2])
    ch = truth.locate(shapely.get_coordinates(np.asarray(lay.geometries, dtype=object)))[0]
    expect = lateral * float(np.sign(np.polyfit(st["chainage_m"], ch, 1)[0]))
    full = (ch >= a + 2.0) & (ch <= a + 8.0)  # the ramps are inside the stretch
    assert full.sum() >= 5
    for name in ("lateral_left_mm", "lateral_right_mm", "lateral_centre_mm"):
        v = st[name]
        assert np.all(np.isfinite(v[full])) and np.abs(v[full] - expect).max() <= 5.0, (name, v[full])
        elsewhere = v[(ch < a) | (ch > a + 10.0)]
        assert np.isfinite(elsewhere).sum() >= 30 and np.nanmax(np.abs(elsewhere)) <= 10.0, name
    g = st["gauge_change_mm"]
    assert np.nanmax(np.abs(g)) <= 10.0
    keys = ("lateral_left_mm", "lateral_right_mm", "lateral_centre_mm")
    worst_in = max(float(np.nanmax(np.abs(st[k][full] - expect))) for k in keys)
    worst_out = max(float(np.nanmax(np.abs(st[k][(ch < a) | (ch > a + 10)]))) for k in (*keys, "gauge_change_mm"))
    print(f"seed {seed}: shift {expect:+.0f} mm at {a:.1f} m: worst error in the shift {worst_in:.2f} mm, largest elsewhere {worst_out:.2f} mm")
