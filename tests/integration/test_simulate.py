"""``railsight simulate``: the campaign folder's contract and its truth."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from datetime import UTC
from pathlib import Path

import gpxpy
import numpy as np
import pynmea2
import pytest
from pyproj import Transformer

from railsight.io.campaign import read_campaign
from railsight.io.video_reader import iter_bgr_frames
from railsight.sim.campaign import simulate_campaign
from railsight.sim.presets import campaign_spec


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_layout_and_contracts(small_campaign: Path) -> None:
    found = read_campaign(small_campaign)
    assert found.videos == [small_campaign / "video.mp4"]
    assert {p.name for p in found.gnss} == {"gnss.nmea", "gnss.gpx"}
    assert len(found.calibration_images) >= 20
    assert found.board == {"cols": 9, "rows": 6, "square_mm": 30.0}
    info = found.info
    assert info["crs"] == "EPSG:32636"
    assert set(info["lever_arm_m"]) == {"forward", "right", "up"}
    assert info["gcp_targets"]["type"] == "aruco" and info["gcp_targets"]["dictionary"] == "DICT_4X4_50"
    gcps = _rows(small_campaign / "gcps.csv")
    assert {row["kind"] for row in gcps} == {"gcp", "check"}
    survey = _rows(small_campaign / "survey.csv")
    assert {row["kind"] for row in survey} == {"rail_left", "rail_right"}
    truth = small_campaign / "truth"
    for name in ("rails.geojson", "edges.geojson", "gauge.csv", "poses.csv", "camera.json", "world.json"):
        assert (truth / name).is_file(), name
    camera = json.loads((truth / "camera.json").read_text())
    assert camera["valid_half_angle_deg"] == pytest.approx(44.30, abs=0.01)
    poses = _rows(truth / "poses.csv")
    frames = sum(1 for _ in iter_bgr_frames(small_campaign / "video.mp4"))
    assert len(poses) == frames
    gauge = np.array([float(r["gauge_mm"]) for r in _rows(truth / "gauge.csv")])
    assert np.median(gauge) == pytest.approx(1435.0, abs=0.01)
    assert gauge.max() == pytest.approx(1455.0, abs=0.01)  # the +20 mm defect


def test_survey_points_every_five_metres_on_the_running_edges(small_campaign: Path) -> None:
    survey = _rows(small_campaign / "survey.csv")
    left = np.array([[float(r["e"]), float(r["n"])] for r in survey if r["kind"] == "rail_left"])
    spacing = np.linalg.norm(np.diff(left, axis=0), axis=1)
    assert np.allclose(spacing, 5.0, atol=0.05)


def _truth_antenna(campaign: Path) -> tuple[np.ndarray, np.ndarray]:
    poses = _rows(campaign / "truth" / "poses.csv")
    utc = np.array([float(r["utc"]) for r in poses])
    antenna = np.array([[float(r["antenna_e"]), float(r["antenna_n"]), float(r["antenna_h"])] for r in poses])
    return utc, antenna


def _errors_vs_truth(campaign: Path, times: np.ndarray, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    utc, antenna = _truth_antenna(campaign)
    inside = (times >= utc[0]) & (times <= utc[-1])
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32636", always_xy=True)
    e, n = to_utm.transform(lon[inside], lat[inside])
    te = np.interp(times[inside], utc, antenna[:, 0])
    tn = np.interp(times[inside], utc, antenna[:, 1])
    return np.hypot(e - te, n - tn)


def test_nmea_parses_with_pynmea2_and_matches_truth(small_campaign: Path) -> None:
    times, lat, lon = [], [], []
    date = None
    for line in (small_campaign / "gnss.nmea").read_text().splitlines():
        msg = pynmea2.parse(line, check=True)
        if isinstance(msg, pynmea2.types.talker.RMC):
            date = msg.datestamp
        if isinstance(msg, pynmea2.types.talker.GGA) and date is not None:
            from datetime import datetime

            stamp = datetime.combine(date, msg.timestamp).replace(tzinfo=UTC)
            times.append(stamp.timestamp())
            lat.append(msg.latitude)
            lon.append(msg.longitude)
    err = _errors_vs_truth(small_campaign, np.array(times), np.array(lat), np.array(lon))
    assert err.size > 50
    # RTK noise model: about 2 cm per axis horizontally.
    assert np.sqrt(np.mean(err**2)) < 0.05


def test_gpx_parses_with_gpxpy_and_matches_truth(small_campaign: Path) -> None:
    gpx = gpxpy.parse((small_campaign / "gnss.gpx").read_text())
    points = [p for track in gpx.tracks for seg in track.segments for p in seg.points]
    times = np.array([p.time.timestamp() for p in points])
    err = _errors_vs_truth(
        small_campaign, times, np.array([p.latitude for p in points]), np.array([p.longitude for p in points])
    )
    assert err.size > 50
    assert np.sqrt(np.mean(err**2)) < 0.05


def test_same_seed_same_campaign(tmp_path: Path) -> None:
    spec = campaign_spec("test-small", length_m=4.0, image_scale=0.25, calibration_views=6)
    simulate_campaign(tmp_path / "a", spec)
    simulate_campaign(tmp_path / "b", spec)
    for name in ("gnss.nmea", "gnss.gpx", "gcps.csv", "survey.csv", "truth/poses.csv", "calibration/board_03.png"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    frames_a = [f for _, f in iter_bgr_frames(tmp_path / "a" / "video.mp4")]
    frames_b = [f for _, f in iter_bgr_frames(tmp_path / "b" / "video.mp4")]
    assert len(frames_a) == len(frames_b) and all(np.array_equal(x, y) for x, y in zip(frames_a, frames_b))
    other = campaign_spec("test-small", length_m=4.0, image_scale=0.25, calibration_views=6, seed=2)
    simulate_campaign(tmp_path / "c", other)
    assert (tmp_path / "a" / "gnss.nmea").read_bytes() != (tmp_path / "c" / "gnss.nmea").read_bytes()


def test_refuses_to_overwrite(small_campaign: Path) -> None:
    before = sorted(p.name for p in small_campaign.iterdir())
    result = subprocess.run(
        [sys.executable, "-m", "railsight", "simulate", str(small_campaign), "--preset", "test-small"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2 and "--overwrite" in result.stderr
    assert sorted(p.name for p in small_campaign.iterdir()) == before


def test_init_from_simulated_campaign(small_campaign: Path, tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "railsight", "init", str(tmp_path / "proj"), "--campaign", str(small_campaign)],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    import yaml

    data = yaml.safe_load((tmp_path / "proj" / "railsight.yaml").read_text())
    assert data["inputs"]["video"] == [str((small_campaign / "video.mp4").resolve())]
    assert data["inputs"]["lever_arm_m"] == {"forward": 8.0, "right": 0.0, "up": -1.5}
    assert len(data["inputs"]["calibration_images"]) >= 20
    assert "truth" not in json.dumps(data["inputs"])


@pytest.mark.parametrize("speed_kph", [10.0, 20.0, 30.0, 40.0])
def test_paper_speeds_all_work(tmp_path: Path, speed_kph: float) -> None:
    spec = campaign_spec("test-small", speed_kph=speed_kph, length_m=3.0, image_scale=0.2, calibration_views=6)
    summary = simulate_campaign(tmp_path / "c", spec)
    poses = _rows(tmp_path / "c" / "truth" / "poses.csv")
    speeds = np.array([float(r["speed_mps"]) for r in poses])
    assert summary.frames == len(poses) == sum(1 for _ in iter_bgr_frames(tmp_path / "c" / "video.mp4"))
    assert np.median(speeds) == pytest.approx(speed_kph / 3.6, rel=0.15)
    distance = np.array([float(r["chainage_m"]) for r in poses])
    assert distance[-1] - distance[0] == pytest.approx(3.0, abs=speed_kph / 3.6 / 30 + 0.01)
