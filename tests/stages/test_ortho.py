"""The ortho stage on a small simulated campaign, scored against the simulator's truth.

The stage is scored in isolation: its input reconstruction is made from the
truth (:func:`railsight.sim.truth_model.write_truth_reconstruction`: the key
frames' truth poses and truth surface points, written as the reconstruct
stage writes a model), so the figures measure the ortho alone; the key frames
are the real keyframes stage's (undistorted with the truth lens).

* Running edges: every 0.5 m of each rail, the truth running edge is
  projected into the ortho; across the rail, the grey-level profile (median
  of a few profiles along a 0.2 m piece) is searched within ±6 cm for its
  steepest rise from the inside (ballast, sleeper) to the bright head,
  located to a fraction of a cell by a parabola.  The RMS of the offsets
  must stay within 1.5 GSD (the issue's figure); without the rail heads in
  the surface the edges move outward by ≈ 5 cm, which this test also shows.
* Absolute error: ArUco targets detected in the ortho, their centres
  against the survey's truth; at most the reconstruction's check-point RMSE
  (0 here) + 1 GSD.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio

from railsight.config import settings_for_inputs
from railsight.errors import ParameterError, ProjectError
from railsight.io.campaign import read_campaign
from railsight.io.geojson import read_lines_geojson
from railsight.pipeline import NullProgress, run_stage, stage_by_name
from railsight.project import Project, create_project
from railsight.sim.matrix import ortho_edge_offsets as edge_offsets
from railsight.sim.truth_model import write_truth_reconstruction
from railsight.stages import ortho

GSD = 0.01


def _keyframes_project(campaign: Path, root: Path) -> tuple[Project, object]:
    settings = settings_for_inputs(campaign=read_campaign(campaign), camera=campaign / "truth" / "camera.json")
    project = create_project(root, settings)
    for name in ("ingest", "keyframes"):
        run_stage(stage_by_name(name), project, settings)
    return project, settings


@pytest.fixture(scope="module")
def truth_project(small_campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Project, object]:
    """A project with real key frames and a reconstruction made from the truth."""
    project, settings = _keyframes_project(small_campaign, tmp_path_factory.mktemp("ortho") / "project")
    write_truth_reconstruction(small_campaign, project)
    return project, settings


@pytest.fixture(scope="module")
def ortho_done(truth_project: tuple[Project, object]) -> tuple[Project, object]:
    project, settings = truth_project
    report = run_stage(ortho.STAGE, project, settings.with_overrides({"ortho.gsd_m": GSD}))  # type: ignore[attr-defined]
    assert report.outcome == "ran"
    return project, settings


def target_errors(ortho_tif: Path, campaign: Path) -> np.ndarray:
    """Horizontal errors (dE, dN) of the ArUco targets found in the ortho against their truth centres."""
    info = json.loads((campaign / "truth" / "world.json").read_text())
    truth = {t["id"]: (t["e"], t["n"]) for t in info["targets"]}
    with rasterio.open(ortho_tif) as src:
        t = src.transform
        out = []
        for tid, (e, n) in truth.items():
            col, row = ~t @ (e, n)
            half = 120
            c0, r0 = int(col) - half, int(row) - half
            if c0 < 0 or r0 < 0 or c0 + 2 * half > src.width or r0 + 2 * half > src.height:
                continue
            win = rasterio.windows.Window(c0, r0, 2 * half, 2 * half)
            data = src.read(window=win)
            if (data[3] == 0).mean() > 0.2:
                continue  # the target is not (fully) in the mapped stretch
            grey = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(data[:3], 0, 2)), cv2.COLOR_RGB2GRAY)
            aruco = cv2.aruco
            params = aruco.DetectorParameters()
            params.cornerRefinementMethod = aruco.CORNER_REFINE_SUBPIX
            det = aruco.ArucoDetector(aruco.getPredefinedDictionary(aruco.DICT_4X4_50), params)
            corners, ids, _ = det.detectMarkers(grey)
            if ids is None or tid not in ids.ravel():
                continue
            q = corners[list(ids.ravel()).index(tid)].reshape(4, 2)
            # OpenCV corner coordinates have pixel centres at integers; the transform's at +0.5.
            u, v = (float(c) + 0.5 for c in q.astype(np.float64).mean(axis=0))
            we, wn = t @ (c0 + u, r0 + v)
            out.append((we - e, wn - n))
    return np.asarray(out).reshape(-1, 2)


def test_outputs_are_cogs_a_gis_opens(ortho_done: tuple[Project, object], small_campaign: Path) -> None:
    project, _ = ortho_done
    folder = project.stage_dir("ortho")
    with rasterio.open(folder / "ortho.tif") as src:
        assert src.count == 4 and src.dtypes == ("uint8",) * 4
        assert [c.name for c in src.colorinterp] == ["red", "green", "blue", "alpha"]
        assert src.crs.to_epsg() == 32636
        assert abs(src.transform.a - GSD) < 1e-12 and abs(src.transform.e + GSD) < 1e-12
        assert src.overviews(1), "internal overviews"
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.compression.name.lower() == "deflate"
        alpha = src.read(4, out_shape=(src.height // 8, src.width // 8))
        ortho_shape = (src.width, src.height, src.transform)
    with rasterio.open(folder / "dsm.tif") as dsm:
        assert (dsm.width, dsm.height, dsm.transform) == ortho_shape
        assert dsm.dtypes == ("float32",) and dsm.nodata == ortho.DSM_NODATA and dsm.crs.to_epsg() == 32636
        assert dsm.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG" and dsm.overviews(1)
        z = dsm.read(1, out_shape=(dsm.height // 8, dsm.width // 8))
    # Heights are absolute (project CRS): the truth rail tops are near h = 20 m (alignment origin).
    rails = [c for c, _ in read_lines_geojson(small_campaign / "truth" / "rails.geojson")]
    h_rail = float(np.median(np.concatenate([c[:, 2] for c in rails])))
    valid = z != ortho.DSM_NODATA
    assert valid.any() and abs(float(np.median(z[valid])) - (h_rail - 0.2)) < 0.5
    assert 0 < (alpha > 0).mean() < 1  # nodata outside the corridor
    look = cv2.imread(str(folder / "quicklook.png"), cv2.IMREAD_UNCHANGED)
    assert look is not None and max(look.shape[:2]) <= project.settings().ortho.quicklook_px + 1
    # Unchanged inputs and settings: the pipeline skips it.
    assert run_stage(ortho.STAGE, project, project.settings().with_overrides({"ortho.gsd_m": GSD})).outcome == "skipped"
    summary = json.loads((folder / "ortho.json").read_text())
    # No holes inside the corridor where the frames saw the ground: the only cells left empty are the
    # narrow strips the rail heads hide from every camera, and the far corners no frame reached.
    assert summary["coverage"] > 0.85


def test_running_edges_within_1_5_gsd(ortho_done: tuple[Project, object], small_campaign: Path) -> None:
    project, _ = ortho_done
    off = edge_offsets(project.stage_dir("ortho") / "ortho.tif", small_campaign)
    assert len(off) > 100  # both rails over most of the 40 m
    rms = float(np.sqrt(np.mean(off**2)))
    print(f"running edges: {len(off)} measurements, RMS {rms / GSD:.2f} GSD, mean {np.mean(off) * 1000:+.1f} mm")
    assert rms <= 1.5 * GSD


def test_absolute_error_within_checkpoint_rmse_plus_1_gsd(ortho_done: tuple[Project, object], small_campaign: Path) -> None:
    project, _ = ortho_done
    err = target_errors(project.stage_dir("ortho") / "ortho.tif", small_campaign)
    assert len(err) >= 1
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    check = json.loads((project.stage_dir("reconstruction") / "summary.json").read_text())["checkpoint_rmse_m"]
    print(f"targets: {len(err)}, horizontal RMSE {rmse * 1000:.1f} mm")
    assert rmse <= check + GSD


def _copy(project: Project, tmp_path: Path) -> Project:
    """A copy of the project without its ortho (so tests that rerun the stage leave the shared one alone)."""
    shutil.copytree(project.root, tmp_path / "copy", ignore=shutil.ignore_patterns("ortho", ".ortho*"))
    return Project((tmp_path / "copy").resolve())


def test_without_rail_heads_the_edges_move_outward(truth_project: tuple[Project, object], small_campaign: Path, tmp_path: Path) -> None:
    """The issue's 5 cm: a sleeper-level surface pushes each rail outward (a narrow corridor at 2 cm GSD)."""
    project, settings = truth_project
    project = _copy(project, tmp_path)
    cfg = settings.ortho.model_copy(update={"rails": False, "gsd_m": 0.02, "half_width_m": 1.5})  # type: ignore[attr-defined]
    flat = settings.model_copy(update={"ortho": cfg})  # type: ignore[attr-defined]
    result = ortho.run(project, flat, NullProgress())
    off = edge_offsets(project.stage_dir("ortho") / "ortho.tif", small_campaign, search_m=0.09)
    assert result.summary["gsd_m"] == 0.02 and len(off) > 50
    print(f"sleeper-level surface: running edges {np.median(off) * 1000:+.1f} mm (median, outward)")
    # Outward by about 0.75 m x 0.18 / 2.5 (a little more: the sleeper-level surface lies below the sleeper tops).
    assert 0.03 < float(np.median(off)) < 0.09


def test_no_reconstruction_yet(small_campaign: Path, tmp_path: Path) -> None:
    settings = settings_for_inputs(campaign=read_campaign(small_campaign))
    project = create_project(tmp_path / "p", settings)
    with pytest.raises(ProjectError) as err:
        ortho.run(project, settings, NullProgress())
    assert "reconstruction" in str(err.value) and "railsight reconstruct" in str(err.value)
    assert not project.stage_dir("ortho").exists()


def test_gsd_must_be_positive(truth_project: tuple[Project, object]) -> None:
    _, settings = truth_project
    for bad in (0.0, -0.01, math.nan):
        with pytest.raises(ParameterError, match="--gsd"):
            settings.with_overrides({"ortho.gsd_m": bad})  # type: ignore[attr-defined]


def test_gsd_finer_than_the_frames_warns(truth_project: tuple[Project, object], tmp_path: Path) -> None:
    project, settings = truth_project
    project = _copy(project, tmp_path)
    fine = settings.model_copy(  # type: ignore[attr-defined]
        update={"ortho": settings.ortho.model_copy(update={"gsd_m": 0.004, "half_width_m": 0.2, "rails": False})}  # type: ignore[attr-defined]
    )
    result = ortho.run(project, fine, NullProgress())
    warn = [w for w in result.warnings if "finer than the key frames support" in w]
    assert warn, result.warnings
    finest = result.summary["finest_sensible_gsd_m"]
    assert 0.004 < finest < 0.05 and f"{math.ceil(finest * 1000) / 1000:g} m" in warn[0]


def _railsight(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "railsight", *args], capture_output=True, text=True, timeout=300)


def test_cli_bad_input_is_one_line(small_campaign: Path, tmp_path: Path) -> None:
    project = tmp_path / "p"
    assert _railsight("init", str(project), "--campaign", str(small_campaign)).returncode == 0
    res = _railsight("ortho", str(project))
    assert res.returncode == 4, res.stderr
    assert "no reconstruction yet" in res.stderr and "railsight reconstruct" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    for bad in ("0", "-0.01"):
        res = _railsight("ortho", str(project), "--gsd", bad)
        assert res.returncode == 2 and "--gsd" in res.stderr and "Traceback" not in res.stderr
    assert not (project / "ortho").exists()


def test_dsm_holds_the_rail_heads_and_the_ground(ortho_done: tuple[Project, object], small_campaign: Path) -> None:
    """The surface model against the truth surface: rail tops at their height, the ground within the sleepers' relief."""
    from railsight.sim.campaign import world_spec_for
    from railsight.sim.presets import CampaignSpec
    from railsight.sim.truth_model import surface_height
    from railsight.sim.world import World

    project, _ = ortho_done
    info = json.loads((small_campaign / "truth" / "world.json").read_text())
    world = World(world_spec_for(CampaignSpec(**info["spec"])))
    s = np.arange(16.0, 44.0, 0.37)
    d = np.arange(-3.5, 3.5, 0.05)
    S, D = np.meshgrid(s, d, indexing="ij")
    S, D = S.ravel(), D.ravel()
    truth = world.alignment.offset_points(S, D, surface_height(world, S, D))
    with rasterio.open(project.stage_dir("ortho") / "dsm.tif") as src:
        z = np.array([v[0] for v in src.sample(truth[:, :2].tolist())])
    ok = z != ortho.DSM_NODATA
    err = z - truth[:, 2]
    # Rail heads: the head's middle third, where neither edge's placement matters.
    head = np.zeros(len(S), bool)
    for side in ("left", "right"):
        head |= np.abs(D - world.rail_offset(0, side, S)) <= 0.012
    assert ok.mean() > 0.95 and head.sum() > 50
    assert np.median(np.abs(err[ok & head])) < 0.02
    # Ground away from the heads (and their edges): the 0.25 m grid does not resolve the sleepers
    # (3 cm proud of the ballast, 0.24 m wide) nor the sharp breaks of the cross-section (ballast
    # crest, foot of the slope), so within about half the sleeper relief, and 5 cm at the breaks.
    edge = np.zeros(len(S), bool)
    for side in ("left", "right"):
        edge |= np.abs(D - world.rail_offset(0, side, S)) <= 0.06
    ground = ok & ~edge
    print(f"DSM: rail tops median |error| {np.median(np.abs(err[ok & head])) * 1000:.1f} mm, "
          f"ground median {np.median(np.abs(err[ground])) * 1000:.1f} mm, 95 % {np.percentile(np.abs(err[ground]), 95) * 1000:.1f} mm")
    assert np.median(np.abs(err[ground])) < 0.015 and np.percentile(np.abs(err[ground]), 95) < 0.05
