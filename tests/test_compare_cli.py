"""``railsight compare`` end to end on files: outputs, the one-line refusals and their exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from core.test_compare import Change, campaign_file, plateau, random_world
from railsight.io.layers import layer_names, read_layer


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
    assert not out.exists()
