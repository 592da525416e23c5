"""The keyframes stage on small simulated campaigns, checked against the simulator's truth.

The truth overlap of two consecutive key frames is measured independently of
the homography: each pixel of the key frame's overlap region (the written mask
below ``keyframes.ground_top``) is turned into its 3-D point with the truth
pose and the renderer's range image (the real surface: ballast, rails,
sleepers, slopes, fields), projected into the next key frame with its truth
pose and the truth lens, and counted when it lands inside the picture (the
field stop of the simulated lens).
"""

from __future__ import annotations

import csv
import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from railsight.config import settings_for_inputs
from railsight.core.lens import CameraModel, project_camera_points
from railsight.errors import ConfigError, InputError, ParameterError, ProjectError
from railsight.io.campaign import read_campaign
from railsight.io.products.keyframes import KEYFRAMES_COLUMNS
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import create_project
from railsight.sim.campaign import simulate_campaign, world_spec_for
from railsight.sim.presets import CampaignSpec, campaign_spec
from railsight.sim.render import Renderer, RenderSettings
from railsight.sim.world import World

TARGET = 0.90


def _quat_to_r(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def truth_overlaps(campaign: Path, kf_dir: Path, step: int = 4) -> list[tuple[int, int, float, float]]:
    """(key, next key, stage's overlap, truth overlap) for each consecutive pair."""
    poses = {int(r["frame"]): r for r in csv.DictReader((campaign / "truth/poses.csv").open())}
    camj = json.loads((campaign / "truth/camera.json").read_text())
    lens = CameraModel(**{k: camj[k] for k in ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2")})
    spec = CampaignSpec(**json.loads((campaign / "truth/world.json").read_text())["spec"])
    renderer = Renderer(World(world_spec_for(spec)), lens, RenderSettings())
    rep = json.loads((kf_dir / "keyframes.json").read_text())
    c = rep["camera"]
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    rows = list(csv.DictReader((kf_dir / "keyframes.csv").open()))
    out = []
    import cv2

    for a, b in zip(rows, rows[1:]):
        fa, fb = int(a["frame"]), int(b["frame"])
        mask = cv2.imread(str(kf_dir / "masks" / (Path(a["image"]).name + ".png")), cv2.IMREAD_GRAYSCALE) > 127
        mask[: int(round(rep["settings"]["ground_top"] * mask.shape[0]))] = False
        v, u = np.nonzero(mask[::step, ::step])
        u, v = u * step, v * step
        pa, pb = poses[fa], poses[fb]
        ca = np.array([float(pa[k]) for k in "enh"])
        ra = _quat_to_r([float(pa[k]) for k in ("qw", "qx", "qy", "qz")])
        cb = np.array([float(pb[k]) for k in "enh"])
        rb = _quat_to_r([float(pb[k]) for k in ("qw", "qx", "qy", "qz")])
        _, tmap, _ = renderer.render_truth(ca, ra)
        rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(float))
        uvd, okd = project_camera_points(rays.T, lens)  # the distorted pixel that sees each ray
        ud, vd = np.rint(uvd[:, 0]).astype(int), np.rint(uvd[:, 1]).astype(int)
        inb = okd & (ud >= 0) & (ud < lens.width) & (vd >= 0) & (vd < lens.height)
        rng = np.full(u.shape, np.inf)
        rng[inb] = tmap[vd[inb], ud[inb]]
        good = np.isfinite(rng)
        dirs = rays / np.linalg.norm(rays, axis=0)
        xw = ca[:, None] + ra.T @ (dirs * np.where(good, rng, 0.0))
        uvb, okb = project_camera_points((rb @ (xw - cb[:, None])).T, lens)
        rd = np.hypot((uvb[:, 0] - lens.cx) / lens.fx, (uvb[:, 1] - lens.cy) / lens.fy)
        inside = okb & (rd < renderer.field_stop_radius)
        inside &= (uvb[:, 0] > -0.5) & (uvb[:, 0] < lens.width - 0.5) & (uvb[:, 1] > -0.5) & (uvb[:, 1] < lens.height - 0.5)
        out.append((fa, fb, float(b["overlap"]) if b["overlap"] else float("nan"), float(inside[good].mean())))
    return out


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    root = tmp_path_factory.mktemp("kf_campaigns")
    out = {}
    for speed, length in ((10, 6.0), (30, 15.0)):
        path = root / f"c{speed}"
        spec = campaign_spec("test-small", speed_kph=speed, length_m=length, image_scale=0.5, gauge_defect=False, calibration_views=6)
        simulate_campaign(path, spec)
        out[speed] = path
    return out


def _project(tmp: Path, campaign: Path, camera: bool = True):
    """A project of the campaign with ingest done (keyframes reads its frames.csv)."""
    settings = settings_for_inputs(campaign=read_campaign(campaign), camera=campaign / "truth/camera.json" if camera else None)
    project = create_project(tmp, settings)
    run_stage(stage_by_name("ingest"), project, settings)
    return project, settings


def test_refused_before_ingest(campaigns: dict[int, Path], tmp_path: Path) -> None:
    settings = settings_for_inputs(campaign=read_campaign(campaigns[10]), camera=campaigns[10] / "truth/camera.json")
    project = create_project(tmp_path / "p", settings)
    with pytest.raises(ProjectError, match="ingest"):
        run_stage(stage_by_name("keyframes"), project, settings)


@pytest.mark.parametrize("speed", [10, 30])
def test_overlap_matches_the_truth(campaigns: dict[int, Path], tmp_path: Path, speed: int) -> None:
    project, settings = _project(tmp_path / "p", campaigns[speed])
    report = run_stage(stage_by_name("keyframes"), project, settings)
    assert report.outcome == "ran"
    kf = project.root / "keyframes"
    rows = list(csv.DictReader((kf / "keyframes.csv").open()))
    assert tuple(rows[0]) == KEYFRAMES_COLUMNS
    assert len(rows) >= 4
    for r in rows:
        assert (kf / r["image"]).is_file() and (kf / "masks" / (Path(r["image"]).name + ".png")).is_file()
    pairs = truth_overlaps(campaigns[speed], kf)
    truth = np.array([p[3] for p in pairs])
    within = np.mean(np.abs(truth - TARGET) <= 0.03)
    print(f"{speed} km/h: {len(pairs)} pairs, {within:.0%} within ±3 %, worst {truth.min():.3f}, best {truth.max():.3f}")
    assert within >= 0.95, pairs
    assert truth.min() >= TARGET - 0.10
    # Fewer key frames than frames by a wide margin (not every frame).
    frames = sum(1 for _ in csv.DictReader((campaigns[speed] / "truth/poses.csv").open()))
    assert len(rows) < frames / 1.8


def test_plain_video_without_camera_or_gnss(campaigns: dict[int, Path], tmp_path: Path) -> None:
    settings = settings_for_inputs(video=[campaigns[10] / "video.mp4"])
    project = create_project(tmp_path / "p", settings)
    report = run_stage(stage_by_name("keyframes"), project, settings)
    assert any("raw" in w for w in report.warnings)
    assert any("frames.csv" in w for w in report.warnings)
    rows = list(csv.DictReader((project.root / "keyframes/keyframes.csv").open()))
    assert len(rows) >= 3 and rows[1]["e"] == "" and float(rows[1]["overlap"]) > 0.8
    # Unchanged inputs and settings: skipped.
    assert run_stage(stage_by_name("keyframes"), project, settings).outcome == "skipped"


def test_overlap_outside_its_range_is_refused(campaigns: dict[int, Path], tmp_path: Path) -> None:
    settings = settings_for_inputs(campaign=read_campaign(campaigns[10]))
    for bad in (0.5, 0.3, 0.99, 1.2):
        with pytest.raises(ParameterError, match="between 0.5 and 0.99"):
            settings.with_overrides({"keyframes.overlap": bad})
    from railsight.config import settings_from_mapping

    with pytest.raises(ConfigError, match="keyframes.overlap"):
        settings_from_mapping({"keyframes": {"overlap": 0.995}})


def _write_video(path: Path, frames: list[np.ndarray], fps: int = 30) -> Path:
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps, options={"crf": "18", "preset": "ultrafast"})
        s.height, s.width = frames[0].shape[:2]
        s.pix_fmt = "yuv420p"
        s.time_base = Fraction(1, fps)
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="bgr24")
            f.pts = i
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def test_too_short_video(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "one.mp4", [np.full((120, 160, 3), 90, np.uint8)])
    settings = settings_for_inputs(video=[video])
    project = create_project(tmp_path / "p", settings)
    with pytest.raises(InputError, match="too short"):
        run_stage(stage_by_name("keyframes"), project, settings)


def test_black_stretch_is_reported_and_selection_goes_on(campaigns: dict[int, Path], tmp_path: Path) -> None:
    frames = []
    with av.open(str(campaigns[10] / "video.mp4")) as c:
        for f in c.decode(video=0):
            frames.append(f.to_ndarray(format="bgr24"))
    n = len(frames)
    a, b = n // 3, n // 3 + 12
    for i in range(a, b):
        frames[i] = np.zeros_like(frames[i])
    video = _write_video(tmp_path / "black.mp4", frames)
    settings = settings_for_inputs(video=[video], camera=campaigns[10] / "truth/camera.json")
    project = create_project(tmp_path / "p", settings)
    report = run_stage(stage_by_name("keyframes"), project, settings)
    gaps = [w for w in report.warnings if "no matches" in w or "no features" in w]
    assert gaps, report.warnings
    assert f"{a / 30:.2f}"[:3] in gaps[0] or "s to" in gaps[0]
    rows = list(csv.DictReader((project.root / "keyframes/keyframes.csv").open()))
    frames_sel = [int(r["frame"]) for r in rows]
    assert any(f >= b for f in frames_sel) and not any(a <= f < b for f in frames_sel)
    info = json.loads((project.root / "keyframes/keyframes.json").read_text())
    assert info["gaps"] and info["gaps"][0]["start_s"] <= a / 30 + 0.01 and info["gaps"][0]["end_s"] >= b / 30 - 0.01
