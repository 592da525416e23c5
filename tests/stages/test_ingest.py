"""The ingest stage on small synthetic inputs (and the real GoPro clip when present).

The synthetic scene: a camera looking at a random texture that scrolls at a
speed proportional to the train's (so image motion ∝ speed, as for the ground
in front of a locomotive), the train running a straight line at a varying
speed, and RTK GNSS of its antenna written as NMEA / GPX / CSV with a known
clock offset.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from railsight.config import LeverArm, settings_for_inputs
from railsight.errors import FormatError, InputError, RailsightError
from railsight.io.gnss_csv import write_gnss_csv
from railsight.io.gnss_input import detect_gnss_kind, read_gnss
from railsight.io.gpkg import read_layer_names
from railsight.io.gpx import write_gpx
from railsight.io.nmea import write_nmea
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import create_project
from railsight.sim.gnss import GnssFixes, simulate_gnss

FPS = 30
N_FRAMES = 240
T0 = 1_700_000_000.0
OFFSET = T0 + 3.217  # GNSS time of video time 0
CRS = "EPSG:32636"
E0, N0, H0 = 500_000.0, 3_500_000.0, 100.0
HEADING = 60.0  # degrees from grid north
PX_PER_M = 9.0
LEVER = (8.0, 0.0, -1.5)


def speed(t: np.ndarray) -> np.ndarray:
    """Train speed (m/s) at video time t: varies, so the clocks can be matched."""
    return 5.0 + 2.0 * np.sin(2 * np.pi * t / 5.0) + 0.8 * np.sin(2 * np.pi * t / 1.7)


def distance(t: np.ndarray) -> np.ndarray:
    """Distance travelled since video time 0 (the integral of :func:`speed`)."""
    return (
        5.0 * t
        + 2.0 * 5.0 / (2 * np.pi) * (1 - np.cos(2 * np.pi * t / 5.0))
        + 0.8 * 1.7 / (2 * np.pi) * (1 - np.cos(2 * np.pi * t / 1.7))
    )


def antenna(t_video: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = distance(np.asarray(t_video, float))
    hd = np.radians(HEADING)
    return E0 + s * np.sin(hd), N0 + s * np.cos(hd), H0 + 0.0 * s


def camera_truth(t_video: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    e, n, h = antenna(t_video)
    hd = np.radians(HEADING)
    return e + LEVER[0] * np.sin(hd), n + LEVER[0] * np.cos(hd), h + LEVER[2]


def write_scroll_video(
    path: Path, n_frames: int = N_FRAMES, size: tuple[int, int] = (192, 144), faststart: bool = False, dist: object = None
) -> Path:
    """A textured ground scrolling down the image by PX_PER_M × distance (``dist``: a profile other than :func:`distance`)."""
    distance = dist if callable(dist) else globals()["distance"]
    w, h = size
    rng = np.random.default_rng(3)
    span = int(PX_PER_M * distance(np.array([n_frames / FPS]))[0]) + h + 10
    tex = cv2.GaussianBlur((rng.random((span, w)) * 255).astype(np.uint8), (0, 0), 1.2)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    options = {"movflags": "faststart"} if faststart else {}
    with av.open(str(path), "w", options=options) as c:
        s = c.add_stream("libx264", rate=FPS, options={"crf": "18", "preset": "ultrafast"})
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        for i in range(n_frames):
            y = PX_PER_M * distance(np.array([i / FPS]))[0]
            y0 = int(np.floor(y))
            frac = y - y0
            # The scene moves towards the camera: rows come in from the top, sub-pixel shifted.
            top = span - h - y0 - 2
            a = tex[top : top + h].astype(np.float32)
            b = tex[top - 1 : top - 1 + h].astype(np.float32)
            img = ((1 - frac) * a + frac * b).astype(np.uint8)
            frame = av.VideoFrame.from_ndarray(np.dstack([img] * 3), format="rgb24")
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def gnss_fixes(t_from: float = -5.0, t_to: float = N_FRAMES / FPS + 5.0, seed: int = 1) -> GnssFixes:
    tt = np.arange(t_from, t_to, 0.01)
    e, n, h = antenna(tt)
    return simulate_gnss((tt + OFFSET, e, n, h), CRS, rate_hz=10.0, noise="rtk", seed=seed)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ingest-scene")
    fixes = gnss_fixes()
    paths = {
        "video": write_scroll_video(root / "video.mp4"),
        "nmea": write_nmea(root / "gnss.nmea", fixes),
        "gpx": write_gpx(root / "gnss.gpx", fixes),
        "csv": write_gnss_csv(root / "gnss.csv", fixes),
    }
    return paths


def make_project(
    root: Path, video: Path, gnss: list[Path], crs: str = CRS, lever: tuple[float, float, float] | None = LEVER, **ingest: object
) -> object:
    settings = settings_for_inputs(video=[video], gnss=gnss, crs=crs)
    if lever is not None:  # an external receiver with a measured arm
        arm = LeverArm(forward=lever[0], right=lever[1], up=lever[2])
        settings = settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"lever_arm_m": arm})})
    if ingest:
        settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update=ingest)})
    project = create_project(root, settings)
    return project, settings


def ingest(project: object, settings: object) -> object:
    return run_stage(stage_by_name("ingest"), project, settings, force=True)


def read_frames(project: object) -> list[dict[str, str]]:
    with open(project.root / "ingest" / "frames.csv", newline="") as fh:  # type: ignore[attr-defined]
        return list(csv.DictReader(fh))


def position_rms(rows: list[dict[str, str]]) -> float:
    ok = [r for r in rows if r["gnss_ok"] == "true"]
    t = np.array([float(r["video_time_s"]) for r in ok])
    e, n, h = camera_truth(t)
    de = np.array([float(r["e"]) for r in ok]) - e
    dn = np.array([float(r["n"]) for r in ok]) - n
    dh = np.array([float(r["h"]) for r in ok]) - h
    return float(np.sqrt(np.mean(de * de + dn * dn + dh * dh)))


def test_speed_correlation_sync_and_positions(scene: dict[str, Path], tmp_path: Path) -> None:
    project, settings = make_project(tmp_path / "p", scene["video"], [scene["nmea"]])
    report = ingest(project, settings)
    assert report.outcome == "ran"
    info = json.loads((project.root / "ingest" / "ingest.json").read_text())
    video = info["videos"][0]
    assert video["clock_method"] == "speed-correlation"
    assert abs(video["clock_offset_s"] - OFFSET) < 1.0 / FPS
    assert 0 < video["clock_sigma_s"] < 0.1
    rows = read_frames(project)
    assert len(rows) == N_FRAMES
    assert list(rows[0]) [:10] == ["frame", "video_time_s", "utc", "e", "n", "h", "heading_deg", "speed_mps", "clip", "gnss_ok"]
    assert all(r["gnss_ok"] == "true" for r in rows)
    assert position_rms(rows) < 0.05
    hd = np.array([float(r["heading_deg"]) for r in rows])
    assert np.allclose(hd, HEADING, atol=1.0)
    sp = np.array([float(r["speed_mps"]) for r in rows])
    assert np.abs(sp - speed(np.arange(N_FRAMES) / FPS)).max() < 0.3
    assert set(read_layer_names(project.root / "ingest" / "trajectory.gpkg")) >= {
        "gnss_fixes", "antenna_track", "camera_positions", "clips",
    }
    assert info["crs"] == CRS and info["fixes_rejected"] == 0
    assert project.manifest().get("ingest").summary["clock_method"] == "speed-correlation"
    # The contract with reconstruct: the source, an honest sigma, every candidate tried.
    assert video["clock_source"] == "speed" and not video["clock_weak"]
    cands = {c["source"]: c for c in video["clock_candidates"]}
    assert set(cands) == {"manual", "gpsu", "creation_time", "speed", "heading_rate", "stops"}
    assert cands["speed"]["used"] and sum(c["used"] for c in cands.values()) == 1
    assert set(cands["speed"]) == {"source", "offset_s", "sigma_s", "score", "used", "note"}
    assert cands["speed"]["offset_s"] == video["clock_offset_s"] and cands["speed"]["score"] > 0.9
    assert info["lever_arm_source"] == "settings"
    assert info["lever_arm_m"] == {"forward": LEVER[0], "right": LEVER[1], "up": LEVER[2]}


def test_gpx_csv_and_nmea_agree(scene: dict[str, Path]) -> None:
    kinds = {k: detect_gnss_kind(scene[k]) for k in ("nmea", "gpx", "csv", "video")}
    assert kinds == {"nmea": "nmea", "gpx": "gpx", "csv": "csv", "video": "gopro"}
    data = {k: read_gnss([scene[k]], "auto") for k in ("nmea", "gpx", "csv")}
    assert {d.crs for d in data.values()} == {"EPSG:32636"}
    assert all(d.crs_auto for d in data.values())
    ref = data["nmea"]
    for d in data.values():
        assert len(d) == len(ref)
        assert np.abs(d.utc - ref.utc).max() < 0.011  # NMEA keeps centiseconds
        assert np.hypot(d.e - ref.e, d.n - ref.n).max() < 0.002


def test_manual_offset_partial_coverage_and_outliers(scene: dict[str, Path], tmp_path: Path) -> None:
    # GNSS covers only video times 0..4.5 s, with two gross outliers.
    fixes = gnss_fixes(-2.0, 4.5, seed=5)
    fixes.lat[20] += 1e-4  # ~11 m jump
    fixes.lon[31] -= 2e-4
    log = write_nmea(tmp_path / "part.nmea", fixes)
    project, settings = make_project(tmp_path / "p", scene["video"], [log], crs="auto", clock_offset_s=OFFSET)
    report = ingest(project, settings)
    assert any("covers" in w for w in report.warnings)
    rows = read_frames(project)
    ok = np.array([r["gnss_ok"] == "true" for r in rows])
    t = np.array([float(r["video_time_s"]) for r in rows])
    assert ok[t < 4.4].all() and not ok[t > 4.6].any()
    assert all(r["e"] == "" and r["clip"] == "-1" for r, o, tt in zip(rows, ok, t, strict=True) if tt > 4.6)
    assert position_rms(rows) < 0.05
    info = json.loads((project.root / "ingest" / "ingest.json").read_text())
    assert info["videos"][0]["clock_method"] == "manual"
    assert info["fixes_rejected"] >= 2
    assert info["crs"] == "EPSG:32636" and info["crs_auto"]
    assert 0.5 < info["coverage"] < 0.65


def test_gnss_not_covering_video_is_a_clear_error(scene: dict[str, Path], tmp_path: Path) -> None:
    fixes = gnss_fixes(100.0, 110.0)
    log = write_nmea(tmp_path / "late.nmea", fixes)
    project, settings = make_project(tmp_path / "p", scene["video"], [log], clock_offset_s=OFFSET)
    with pytest.raises(InputError, match="do not cover the video") as exc:
        ingest(project, settings)
    assert "late.nmea" in str(exc.value) and "\n" not in str(exc.value)


def test_log_without_fix_is_a_clear_error(scene: dict[str, Path], tmp_path: Path) -> None:
    fixes = gnss_fixes()
    fixes.quality[:] = 0
    log = write_nmea(tmp_path / "nofix.nmea", fixes)
    project, settings = make_project(tmp_path / "p", scene["video"], [log])
    with pytest.raises(FormatError, match="no usable GNSS fix") as exc:
        ingest(project, settings)
    assert "nofix.nmea" in str(exc.value)


def test_video_without_telemetry_as_gnss_is_a_clear_error(scene: dict[str, Path], tmp_path: Path) -> None:
    project, settings = make_project(tmp_path / "p", scene["video"], [scene["video"]])
    with pytest.raises(InputError, match="no GoPro telemetry") as exc:
        ingest(project, settings)
    assert "video.mp4" in str(exc.value)


def test_empty_video_is_a_clear_error(scene: dict[str, Path], tmp_path: Path) -> None:
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    project, settings = make_project(tmp_path / "p", empty, [scene["nmea"]])
    with pytest.raises(InputError, match="empty.mp4"):
        ingest(project, settings)


def test_constant_speed_without_offset_asks_for_one(tmp_path: Path) -> None:
    video = tmp_path / "still.mp4"
    with av.open(str(video), "w") as c:
        s = c.add_stream("libx264", rate=FPS)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for _ in range(60):
            for p in s.encode(av.VideoFrame.from_ndarray(np.full((48, 64, 3), 90, np.uint8), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    tt = np.arange(-5, 10, 0.01)
    fixes = simulate_gnss((tt + OFFSET, E0 + 5 * tt, N0 + 0 * tt, H0 + 0 * tt), CRS, noise="rtk")
    log = write_nmea(tmp_path / "const.nmea", fixes)
    project, settings = make_project(tmp_path / "p", video, [log])
    with pytest.raises(RailsightError, match="clock_offset_s"):
        ingest(project, settings)


def test_gopro_file_with_its_own_gps(shared_data: Path, tmp_path: Path) -> None:
    clip = shared_data / "gopro" / "max-heromode.mp4"
    if not clip.is_file():
        pytest.skip(f"{clip} is absent")
    project, settings = make_project(tmp_path / "p", clip, [clip], crs="auto")
    report = ingest(project, settings)
    assert report.outcome == "ran"
    info = json.loads((project.root / "ingest" / "ingest.json").read_text())
    video = info["videos"][0]
    assert video["clock_method"] == "gpsu"
    assert video["clock_sigma_s"] < 0.05
    # The camera's clock (creation_time, local time) is hours off; GPS time is 2019-11-18 23:45 UTC.
    assert video["start_utc"].startswith("2019-11-18T23:45:1")
    assert info["crs"] == "EPSG:32611"  # California, UTM 11N
    rows = read_frames(project)
    assert len(rows) == video["declared_frames"] == info["frames"]
    assert info["frames_gnss_ok"] >= len(rows) - 3
    # The GPS sits in the camera: no lever arm, and the one in the settings (8 m) is ignored, with a warning.
    assert info["lever_arm_source"] == "camera"
    assert info["lever_arm_m"] == {"forward": 0.0, "right": 0.0, "up": 0.0}
    assert any("inputs.lever_arm_m" in w and "ignored" in w for w in report.warnings)
    assert video["clock_source"] == "gpsu"
    assert [c["source"] for c in video["clock_candidates"] if c["used"]] == ["gpsu"]
    # Every frame within 1 cm of the GPS5 samples at its time (samples timed by the GPMF's own
    # packet times, interpolated to the frame's video time; projected independently of ingest).
    from pyproj import Transformer

    from railsight.io.gpmf import read_gopro_gps

    gps = read_gopro_gps(clip)
    e, n, h = Transformer.from_crs("EPSG:4979", "EPSG:32611", always_xy=True).transform(gps.lon, gps.lat, gps.alt)
    placed = [r for r in rows if r["e"]]
    assert len(placed) >= len(rows) - 3
    t = np.array([float(r["video_time_s"]) for r in placed])
    got = np.array([[float(r[k]) for k in ("e", "n", "h")] for r in placed])
    want = np.column_stack([np.interp(t, gps.video_time_s, v) for v in (e, n, h)])
    assert np.linalg.norm(got - want, axis=1).max() < 0.01


def _gcps(path: Path, kinds: list[str]) -> Path:
    from railsight.io.survey import SurveyPoints, write_survey_csv

    k = np.arange(len(kinds), dtype=float)
    e, n, h = antenna(k)
    pts = SurveyPoints(np.array([f"T{i}" for i in range(len(kinds))]), e + 2.0, n, h - 3.0, np.array(kinds))
    return write_survey_csv(path, pts)


def _with_gcps(settings: object, gcps: Path) -> object:
    return settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcps": str(gcps)})})  # type: ignore[attr-defined]


def test_lever_arm_unset_with_gcps_applies_none_and_says_unknown(scene: dict[str, Path], tmp_path: Path) -> None:
    gcps = _gcps(tmp_path / "gcps.csv", ["gcp", "check", "gcp", "gcp"])
    project, settings = make_project(tmp_path / "p", scene["video"], [scene["nmea"]], lever=None, clock_offset_s=OFFSET, clock_offset_sigma_s=0.001)
    settings = _with_gcps(settings, gcps)
    report = ingest(project, settings)
    assert report.outcome == "ran"
    assert any("inputs.lever_arm_m not set" in w and "3 GCPs" in w for w in report.warnings)
    info = json.loads((project.root / "ingest" / "ingest.json").read_text())
    assert info["lever_arm_source"] == "unknown"
    assert info["lever_arm_m"] == {"forward": 0.0, "right": 0.0, "up": 0.0}
    # No arm applied: the frames sit on the antenna's track.
    rows = read_frames(project)
    t = np.array([float(r["video_time_s"]) for r in rows])
    got = np.array([[float(r[k]) for k in ("e", "n", "h")] for r in rows])
    want = np.column_stack(antenna(t))
    assert np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1))) < 0.05


@pytest.mark.parametrize("kinds", [None, ["gcp", "check", "gcp", "check"]])
def test_lever_arm_unset_without_three_gcps_stops(scene: dict[str, Path], tmp_path: Path, kinds: list[str] | None) -> None:
    project, settings = make_project(tmp_path / "p", scene["video"], [scene["nmea"]], lever=None, clock_offset_s=OFFSET)
    if kinds is not None:
        settings = _with_gcps(settings, _gcps(tmp_path / "gcps.csv", kinds))
    with pytest.raises(RailsightError, match="inputs.lever_arm_m") as exc:
        ingest(project, settings)
    assert f"{0 if kinds is None else 2} GCPs" in str(exc.value) and "\n" not in str(exc.value)
    assert exc.value.exit_code != 0


def _stop_start(t: np.ndarray) -> np.ndarray:
    """Distance of a train standing until 1.5 s, 1.2 m/s2 up to 4 m/s, constant, braking at 1 m/s2 from 6 s."""
    t = np.asarray(t, float)
    t_acc = 4.0 / 1.2
    t1 = 1.5 + t_acc
    d_acc = 0.5 * 1.2 * t_acc**2
    up = np.where(t < 1.5, 0.0, np.where(t < t1, 0.5 * 1.2 * (t - 1.5) ** 2, d_acc + 4.0 * (t - t1)))
    tb = np.clip(t - 6.0, 0.0, 4.0)
    return np.where(t < 6.0, up, d_acc + 4.0 * (6.0 - t1) + 4.0 * tb - 0.5 * tb**2)


def test_stop_and_start_sync(tmp_path: Path) -> None:
    n_frames = 300  # 10 s: standing, starting, cruising at constant speed, stopping, standing
    video = write_scroll_video(tmp_path / "stop.mp4", n_frames=n_frames, dist=_stop_start)
    tt = np.arange(-5.0, n_frames / FPS + 5.0, 0.01)
    s = _stop_start(tt)
    hd = np.radians(HEADING)
    fixes = simulate_gnss((tt + OFFSET, E0 + s * np.sin(hd), N0 + s * np.cos(hd), H0 + 0 * s), CRS, rate_hz=5.0, noise="rtk", seed=4)
    log = write_nmea(tmp_path / "stop.nmea", fixes)
    project, settings = make_project(tmp_path / "p", video, [log])
    report = ingest(project, settings)
    assert report.outcome == "ran"
    video_info = json.loads((project.root / "ingest" / "ingest.json").read_text())["videos"][0]
    cands = {c["source"]: c for c in video_info["clock_candidates"]}
    stops = cands["stops"]
    assert stops["offset_s"] is not None and "2 of 2" in stops["note"]
    assert abs(stops["offset_s"] - OFFSET) < 1.0 / FPS
    assert abs(stops["offset_s"] - OFFSET) <= 4.0 * stops["sigma_s"]
    assert abs(video_info["clock_offset_s"] - OFFSET) < 1.0 / FPS
    assert abs(video_info["clock_offset_s"] - OFFSET) <= 4.0 * video_info["clock_sigma_s"]


def test_a_hand_set_offset_is_cross_checked(scene: dict[str, Path], tmp_path: Path) -> None:
    # 0.5 s off, claimed to 0.05 s: it is used (the user's decision), but the speed says otherwise,
    # which is reported and widens the sigma that reconstruct starts from.
    project, settings = make_project(
        tmp_path / "p", scene["video"], [scene["nmea"]], clock_offset_s=OFFSET + 0.5, clock_offset_sigma_s=0.05
    )
    report = ingest(project, settings)
    video = json.loads((project.root / "ingest" / "ingest.json").read_text())["videos"][0]
    assert video["clock_source"] == "manual" and video["clock_offset_s"] == OFFSET + 0.5
    assert video["clock_sigma_s"] >= 0.5 and video["clock_weak"]
    speed = next(c for c in video["clock_candidates"] if c["source"] == "speed")
    assert not speed["used"] and abs(speed["offset_s"] - OFFSET) < 1.0 / FPS
    assert any("disagrees" in w and "speed" in w for w in report.warnings)
