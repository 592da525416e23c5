"""``detect --debug``: the PNG panel of every step of the chain (issue 14, "say where the rails were lost").

A 16 m straight corridor at 1 cm (railsight.sim.ortho), detected with both
methods; the panel (:mod:`railsight.io.detect_panel`) must hold one tile per
step (:func:`panel_steps`: a row for the heads' colour axis only when
detect.json says detect ran the chain on it), every tile showing something
and no two the same; it is written when nothing is found, and a window off
the ortho's data, or a bad ortho, is refused in one line.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from railsight.config import DetectSettings, Settings
from railsight.core.rails import downsample_ortho
from railsight.errors import InputError
from railsight.io.detect_panel import TILE_PX, TITLE_PX, _debug_window, debug_panel, panel_steps
from railsight.io.geotiff import OrthoReader, write_geotiff
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.ortho import OrthoSpec, render_ortho
from railsight.sim.world import World, WorldSpec
from railsight.stages.detect import _chain_images, detect_file, detect_rails, track_params

CRS = "EPSG:32636"
COLUMNS = 6


@pytest.fixture(scope="module")
def ortho(tmp_path_factory: pytest.TempPathFactory) -> Path:
    world = World(WorldSpec(alignment=AlignmentSpec(length_m=100, radius_m=None, azimuth_deg=57.0)))
    img, transform = render_ortho(world, OrthoSpec(40, 56))
    return write_geotiff(tmp_path_factory.mktemp("debug") / "o.tif", img, transform, CRS)


def _tiles(png: bytes | Path) -> list[np.ndarray]:
    """The panel's tiles' images (title bars cut off), row by row (RGB)."""
    data = png.read_bytes() if isinstance(png, Path) else png
    panel = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    th = TILE_PX + TITLE_PX
    assert panel.shape[1] == COLUMNS * TILE_PX and panel.shape[0] % th == 0, panel.shape
    return [
        panel[r * th + TITLE_PX : (r + 1) * th, c * TILE_PX : (c + 1) * TILE_PX]
        for r in range(panel.shape[0] // th) for c in range(COLUMNS)
    ]


def _check_tiles(tiles: list[np.ndarray], n: int) -> None:
    """``n`` tiles of content, no two alike; the rest of the last row blank.

    The final rails (tile 4) are drawn over the ortho (tile 0): those two differ only by the lines drawn.  The
    colour axis's row (tiles 12-17) repeats the grey's steps (6-11) on another grey scale: on a plain scene both
    find the same rails, so only their Canny inputs (6, 12) must differ.
    """
    assert len(tiles) == COLUMNS * -(-n // COLUMNS), (len(tiles), n)
    for i, t in enumerate(tiles[:n]):
        assert t.astype(float).std() > 3.0, f"tile {i} is blank"
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 6 and i > 6:
                continue
            diff = float(np.abs(tiles[i].astype(float) - tiles[j].astype(float)).mean())
            assert diff > (0.3 if (i, j) == (0, 4) else 2.0), f"tiles {i} and {j} are alike ({diff:.2f})"
    for t in tiles[n:]:
        assert (t == 255).all()


@pytest.mark.parametrize("method", ["railsight", "paper"])
def test_panel_has_one_tile_per_step_each_its_own(ortho: Path, method: str) -> None:
    st = DetectSettings(method=method)
    with OrthoReader(ortho) as reader:
        res = detect_rails(reader, st, 100.0)
        png = debug_panel(reader, res, st, track_params(st))
    assert len(res.tracks) == 1  # the panel's window is on the track found
    steps = panel_steps(res, st)
    axis = any(s.startswith("axis ") for s in steps)
    # A colour-axis row exactly when detect ran the chain on the axis (detect.json's head_axis_rgb, railsight method).
    assert axis == (method == "railsight" and "head_axis_rgb" in res.info)
    assert len(steps) == (18 if axis else 12)
    tiles = _tiles(png)
    _check_tiles(tiles, len(steps))
    # The final-rails tile draws the rails found: left red, right blue.
    final = tiles[steps.index("rails")].astype(int)
    red = (final[..., 0] > 200) & (final[..., 1] < 80) & (final[..., 2] < 80)
    blue = (final[..., 2] > 200) & (final[..., 0] < 80) & (final[..., 1] < 130)
    assert red.sum() > 100 and blue.sum() > 100, (red.sum(), blue.sum())


def test_panel_window_runs_the_stages_chain(ortho: Path) -> None:
    """The panel recomputes the chain with the core's functions: its images are the stage's own on the same window."""
    st = DetectSettings()
    params = track_params(st)
    with OrthoReader(ortho) as reader:
        res = detect_rails(reader, st, 100.0)
        factor = int(res.info["chain_factor"])
        centre = res.tracks[0].centerline[len(res.tracks[0].centerline) // 2]
        win = _debug_window(reader, res, st, params, centre, factor)
        from railsight.core import rails as rc

        full, ok = reader.read(win.origin[0], win.origin[1], win.rgb_full.shape[1], win.rgb_full.shape[0])
        full, ok = rc.fill_small_gaps(full, ok, int(round(st.fill_gap_m / reader.info.gsd_m)))
        rgb, valid = downsample_ortho(full, ok, factor)
    gsd = reader.info.gsd_m * factor
    assert np.array_equal(rgb, win.rgb) and np.array_equal(valid, win.valid)
    axes = [None] + ([res.classifier.head_axis] if res.classifier.head_axis is not None else [])
    assert len(win.runs) == len(axes)
    for run, axis in zip(win.runs, axes, strict=True):
        im = _chain_images(rgb, valid, res.classifier, gsd, st, axis=axis)
        assert np.array_equal(win.prob, im["prob"])
        assert np.array_equal(run.grey, im["grey"])
        assert np.array_equal(run.edges, im["edges"]) and np.array_equal(run.dilated, im["dilated"])
        assert run.edges.any() and run.trace  # the window holds the track: Canny and Hough found something


def test_panel_when_nothing_is_found(ortho: Path, tmp_path: Path) -> None:
    # A head width far from the rails' own: a classifier is trained, but no track comes out.
    st = DetectSettings(rail_head_width_m=0.16, debug=True)
    detect_file(ortho, tmp_path / "lost", Settings(detect=st))
    summary = json.loads((tmp_path / "lost" / "detect.json").read_text())
    assert summary["tracks"] == 0
    n = 18 if "head_axis_rgb" in summary["details"] else 12
    _check_tiles(_tiles(tmp_path / "lost" / "debug.png"), n)
    # No track in the ortho at all (grass only): no classifier; the panel still shows the ortho and the steps.
    rng = np.random.default_rng(1)
    grass = np.clip(rng.normal(90, 25, (600, 600, 3)) + [0, 30, 0], 0, 255).astype(np.uint8)
    with OrthoReader(ortho) as reader:
        transform = reader.info.transform
    path = write_geotiff(tmp_path / "grass.tif", grass, transform, CRS)
    res = detect_file(path, tmp_path / "none", Settings(detect=DetectSettings(debug=True)))
    assert any("no track found" in w for w in res.warnings)
    tiles = _tiles(tmp_path / "none" / "debug.png")
    assert len(tiles) == 12
    assert tiles[0].astype(float).std() > 3.0 and tiles[5].astype(float).std() > 3.0  # the ortho; detect.json's steps
    # The other tiles say why they are empty (one grey note each, alike), not black.
    assert all(abs(float(t.mean()) - 200) < 20 for t in tiles[2:4] + tiles[6:12])


def test_window_off_the_data_is_refused_in_one_line(ortho: Path, tmp_path: Path) -> None:
    with OrthoReader(ortho) as reader:
        t = reader.info.transform
        far = (t.c - 500.0, t.f + 500.0)
    st = DetectSettings(debug=True, debug_centre=far)
    with pytest.raises(InputError) as err:
        detect_file(ortho, tmp_path / "out", Settings(detect=st))
    assert "detect.debug_centre" in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()  # nothing half-written
    # A centre on the data gives the panel there.
    with OrthoReader(ortho) as reader:
        res = detect_rails(reader, DetectSettings(), 100.0)
    mid = res.tracks[0].centerline[len(res.tracks[0].centerline) // 3]
    detect_file(ortho, tmp_path / "ok", Settings(detect=DetectSettings(debug=True, debug_centre=(float(mid[0]), float(mid[1])))))
    assert (tmp_path / "ok" / "debug.png").is_file()


def test_cli_debug_writes_the_panel_and_refuses_a_bad_ortho(ortho: Path, tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "railsight", "detect", "--ortho", str(ortho), "-o", str(tmp_path / "out"), "--debug"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr
    tiles = _tiles(tmp_path / "out" / "debug.png")
    assert len(tiles) in (12, 18)
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"not a GeoTIFF at all")
    res = subprocess.run(
        [sys.executable, "-m", "railsight", "detect", "--ortho", str(bad), "-o", str(tmp_path / "bad"), "--debug"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode != 0
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "bad.tif" in err[0] and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "bad").exists()
