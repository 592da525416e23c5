"""The detector on real imagery: bird's-eye views of two real cab photos (issue 14).

``../shared/data/cabview`` holds two forward photos from train cabs (its
README).  tests/cabview_views.py turns each into a top-down GeoTIFF in a local
metric CRS, through a ground homography fixed by the ego rails' 1435 mm gauge
(src/railsight/core/birdseye.py), once with the ego track along the raster's
columns and once turned to a bearing off the raster's axes.  ``detect_file``
(what ``railsight detect --ortho`` runs) must then find, **over the counted
part of each view**:

* egopath.jpg (ballast, timber sleepers): from 11 m to 18 m ahead of the
  camera, i.e. from the bottom of the photo to just short of the switch toe of
  the turnout ahead (beyond it the view holds real turnout rails, left out);
* viaduct-4k.jpg (slab track, rusty rails): from 48 m to 62 m ahead, the
  straight near stretch the edges were measured on (the photo's ground starts
  at ~47 m: a long lens);

both ego rails, as two rails of one track, each covering >= 95 % of the
counted length, each within the gauge tolerance of where the view puts it;
every gauge value there within that tolerance of 1435 mm; and no other rail
line in the counted part.  The tolerance (``gauge_tolerance_mm``: ±25 mm
egopath, ±38 mm viaduct) is what the homography's own accuracy allows: 3 σ
of the hand-measured edges' scatter propagated through it, a systematic
1-2 photo pixels per edge, and one view pixel.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyogrio.raw
import pytest
import shapely

from cabview_views import BuiltView, build_view, gauge_tolerance_mm
from railsight.config import Settings
from railsight.stages.detect import detect_file


def _read_layer(path: Path, layer: str) -> tuple[list, dict[str, np.ndarray]]:
    meta, _, wkb, values = pyogrio.raw.read(str(path), layer=layer)
    geoms = list(shapely.from_wkb(wkb)) if wkb is not None else []
    return geoms, {str(k): np.asarray(v) for k, v in zip(meta["fields"], values, strict=True)}


# Each view north-up (the track along the raster's columns) and turned off the raster's axes.
CASES = [("egopath", 0.0), ("egopath", 33.0), ("viaduct", 0.0), ("viaduct", 118.0)]


@pytest.fixture(scope="module", params=CASES, ids=[f"{n}-{b:g}deg" for n, b in CASES])
def detected(request: pytest.FixtureRequest, shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[BuiltView, Path]:
    name, bearing = request.param
    root = tmp_path_factory.mktemp(f"real-{name}")
    built = build_view(shared_data / "cabview", name, root, bearing_deg=bearing)
    detect_file(built.path, root / "out", Settings())
    return built, root / "out"


def check_ego_track(built: BuiltView, out: Path) -> str:
    """Assert what the module docstring requires of a detection folder ``out`` on ``built``; return a one-line summary."""
    settings = Settings().detect
    name = built.spec.file
    y0, y1 = built.spec.counted_m
    # the counted part in the ground frame (X across, Y along the track), the view's whole width
    counted = shapely.box(-50.0, y0, 50.0, y1)
    length = y1 - y0
    tol_mm = gauge_tolerance_mm(built)
    xl, xr = built.model.x_rails_m  # running edges in the view
    half_head = 0.5 * settings.rail_head_width_m
    want = {"left": xl - half_head, "right": xr + half_head}  # head centre lines

    summary = json.loads((out / "detect.json").read_text())
    rails, rattr = _read_layer(out / "rails.gpkg", "rails")
    gpts, gattr = _read_layer(out / "rails.gpkg", "gauge")
    report = f"{name} at {built.bearing_deg:g} deg: detect.json tracks={summary['tracks']} rail_pieces={summary.get('details', {}).get('rail_pieces')} " \
             f"unpaired={summary['unpaired_rails']} warnings={summary['warnings']}"
    print(report)

    found: dict[str, list[tuple[int, str, float]]] = {"left": [], "right": []}
    false_m = 0.0
    for line, tid, side in zip(rails, rattr["track_id"], rattr["side"], strict=True):
        part = shapely.LineString(built.to_ground(shapely.get_coordinates(line))).intersection(counted)
        if part.is_empty:
            continue
        x = shapely.get_coordinates(part)[:, 0]
        ego = [e for e, xw in want.items() if np.all(np.abs(x - xw) <= tol_mm / 1000.0)]
        if ego:
            found[ego[0]].append((int(tid), str(side), float(part.length)))
        else:
            false_m += float(part.length)
    assert false_m == 0.0, f"{report}: {false_m:.2f} m of rail lines in the counted part that are not the ego rails"
    for ego in ("left", "right"):
        cover = sum(m for _, _, m in found[ego])
        assert cover >= 0.95 * length, f"{report}: {ego} ego rail found over {cover:.2f} of {length:.1f} m"
    tids = {t for e in found for t, _, _ in found[e]}
    assert len(tids) == 1, f"{report}: the ego rails belong to tracks {sorted(tids)}, not one track"
    # the two ego rails are the two sides of that track (which is "left" depends on the chainage direction)
    sides = {e: {s for _, s, _ in found[e]} for e in found}
    assert len(sides["left"]) == 1 and len(sides["right"]) == 1 and sides["left"] != sides["right"], f"{report}: sides {sides}"
    (tid,) = tids
    gxy = built.to_ground(shapely.get_coordinates(np.asarray(gpts, dtype=object))) if gpts else np.zeros((0, 2))
    tid_col = np.asarray(gattr.get("track_id", np.zeros(0)), dtype=np.int64)
    inside = (tid_col == tid) & (gxy[:, 1] >= y0) & (gxy[:, 1] <= y1)
    gauge = np.asarray(gattr.get("gauge_mm", np.zeros(0)), dtype=np.float64)[inside]
    assert len(gauge) >= 0.9 * length / settings.gauge_step_m, f"{report}: {len(gauge)} gauge values in {length:.1f} m"
    worst = float(np.max(np.abs(gauge - 1435.0)))
    assert worst <= tol_mm, f"{report}: gauge {worst:.1f} mm off 1435 (tolerance {tol_mm:.1f})"
    return f"{name} at {built.bearing_deg:g} deg: gauge {np.median(gauge):.1f} mm median, worst {worst:.1f} mm off, tolerance {tol_mm:.1f} mm"


# Measured with the i14-detect detector: viaduct at 118 deg passes; these do not yet (what they miss, in the reason).
STILL_MISSED = {
    ("egopath", 33.0): "the right ego rail found over 6.29 of the 7 m counted (needs 6.65; the merged edge model drops stations there)",
    ("viaduct", 0.0): "the left ego rail is not paired (rusty rails on light concrete, pieces shorter than detect.min_track_m)",
}


def test_ego_track_found_on_real_birdseye_views(detected: tuple[BuiltView, Path], request: pytest.FixtureRequest) -> None:
    built, _ = detected
    why = STILL_MISSED.get((built.path.stem, float(built.bearing_deg)))
    if why is not None:
        request.applymarker(pytest.mark.xfail(strict=True, raises=AssertionError, reason=why))
    print(check_ego_track(*detected))


def test_detector_runs_on_real_birdseye_views(detected: tuple[BuiltView, Path]) -> None:
    """Whatever it finds, the detector reads the real views and writes its three outputs (no refusal of the CRS or layout)."""
    built, out = detected
    summary = json.loads((out / "detect.json").read_text())
    assert summary["gsd_m"] == pytest.approx(built.spec.params.gsd_m)
    assert (out / "rails.gpkg").is_file() and (out / "quicklook.png").stat().st_size > 1000


@pytest.fixture(scope="module")
def egopath_view(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> BuiltView:
    return build_view(shared_data / "cabview", "egopath", tmp_path_factory.mktemp("view-only"), bearing_deg=33.0)


def _fake_detection(built: BuiltView, out: Path, *, right_to: float | None = None, extra_x: float | None = None,
                    gauge_off_mm: float = 0.0, split_tracks: bool = False) -> Path:
    """A detection folder as detect writes it, drawn from the view's own rails (to test the checker itself)."""
    from railsight.core import seams as sm
    from railsight.io.gpkg import write_gpkg
    from railsight.io.rails_gpkg import rails_layers

    rng = np.random.default_rng(0)
    y0, y1 = built.spec.counted_m[0] - 2.0, built.spec.counted_m[1] + 2.0
    ys = np.arange(y0, y1 + 1e-9, 0.25)
    half = 0.5 * Settings().detect.rail_head_width_m
    xl, xr = built.model.x_rails_m

    def world(xy: np.ndarray) -> np.ndarray:
        t = np.radians(built.bearing_deg)
        return np.column_stack([xy[:, 0] * np.cos(t) + xy[:, 1] * np.sin(t), -xy[:, 0] * np.sin(t) + xy[:, 1] * np.cos(t)])

    def line(x: float, top: float = y1) -> np.ndarray:
        y = ys[ys <= top]
        return world(np.column_stack([x + rng.normal(0, 0.002, len(y)), y]))

    vec = sm.TrackVectors()
    vec.rails = [sm.RailLine(line(xl - half), 0, "left"), sm.RailLine(line(xr + half, right_to or y1), 1 if split_tracks else 0, "right")]
    if extra_x is not None:
        vec.rails.append(sm.RailLine(line(extra_x), 2, "left"))
    vec.centerlines = [sm.CentreLine(world(np.column_stack([np.full_like(ys, 0.5 * (xl + xr)), ys])), 0)]
    gy = np.arange(y0, y1, 1.0)
    n = len(gy)
    vec.gauge = sm.GaugeTable(
        world(np.column_stack([np.full(n, 0.5 * (xl + xr)), gy])), np.zeros(n, np.int64), gy - y0,
        1435.0 + gauge_off_mm + rng.normal(0, 2.0, n), np.full(n, gauge_off_mm), np.array(["ok"] * n, dtype=object),
    )
    out.mkdir(parents=True)
    write_gpkg(out / "rails.gpkg", rails_layers(vec), "EPSG:32636")
    (out / "detect.json").write_text(json.dumps({"tracks": 1, "unpaired_rails": 0, "warnings": [], "details": {}}))
    return out


def test_the_checker_passes_a_right_detection_and_fails_wrong_ones(egopath_view: BuiltView, tmp_path: Path) -> None:
    """The strict-xfail test above can pass: a detection of the view's own rails passes it, and each kind of miss fails it."""
    b = egopath_view
    print(check_ego_track(b, _fake_detection(b, tmp_path / "right")))
    tol = gauge_tolerance_mm(b)
    xr = b.model.x_rails_m[1]
    y0, y1 = b.spec.counted_m
    wrong = {
        "half a rail": {"right_to": 0.5 * (y0 + y1)},
        "a false rail 0.4 m beside": {"extra_x": xr + 0.4},
        "gauge off": {"gauge_off_mm": tol + 3.0},
        "rails of two tracks": {"split_tracks": True},
    }
    for k, (what, kw) in enumerate(wrong.items()):
        with pytest.raises(AssertionError):
            check_ego_track(b, _fake_detection(b, tmp_path / f"wrong{k}", **kw))
        print(f"refused: {what}")
