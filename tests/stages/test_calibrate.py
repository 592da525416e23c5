"""Tests of the calibrate stage and camera.json, on files in tmp_path and the real webcam photos."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from railsight.core.calibration import FisheyeModel, find_corners
from railsight.core.lens import CameraModel
from railsight.errors import FormatError, InputError, ParameterError, ProcessingError, ProjectError
from railsight.io.camera_json import CameraRecord, read_camera_json, record_from_dict, write_camera_json
from railsight.stages.calibrate import CalibrateResult, calibrate_files, parse_pattern

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "chessboard-6x5"
SQUARE_MM = 25.0  # unknown for these photos; it scales only the poses


@pytest.fixture(scope="module")
def real_photos() -> list[Path]:
    files = sorted(REAL.glob("*.jpg")) if REAL.is_dir() else []
    if len(files) < 10:
        pytest.skip(f"real chessboard photos absent ({REAL.resolve()} is not there on this machine)")
    return files


@pytest.fixture(scope="module")
def real_result(real_photos: list[Path], tmp_path_factory: pytest.TempPathFactory) -> CalibrateResult:
    out = tmp_path_factory.mktemp("real") / "camera.json"
    return calibrate_files(real_photos, 6, 5, SQUARE_MM, out)


def _opencv_baseline_rms(files: list[Path]) -> float:
    """OpenCV's own recipe: findChessboardCorners + cornerSubPix + calibrateCamera."""
    obj = np.zeros((30, 3), np.float32)
    obj[:, :2] = np.mgrid[0:6, 0:5].T.reshape(-1, 2) * SQUARE_MM
    objs, imgs = [], []
    size = None
    for f in files:
        gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        size = gray.shape[::-1]
        ok, corners = cv2.findChessboardCorners(gray, (6, 5))
        if ok:
            corners = cv2.cornerSubPix(
                gray, corners, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
            )
            objs.append(obj)
            imgs.append(corners)
    rms, *_ = cv2.calibrateCamera(objs, imgs, size, None, None)
    return float(rms)


def test_real_photos_rms_no_worse_than_opencv(real_photos: list[Path], real_result: CalibrateResult) -> None:
    baseline = _opencv_baseline_rms(real_photos)
    rec = real_result.record
    assert rec.rms_px is not None
    assert rec.rms_px <= baseline + 1e-9, (rec.rms_px, baseline)
    assert len(rec.views_used) >= 15
    assert set(rec.per_view_rms_px) == set(rec.views_used)
    assert set(rec.views_used) | set(rec.views_dropped) == {p.name for p in real_photos}


def test_real_camera_json_contract(real_result: CalibrateResult) -> None:
    data = json.loads(real_result.camera_path.read_text())
    for key in ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2", "rms_px", "per_view_rms_px", "model"):
        assert key in data, key
    assert data["model"] == "opencv"
    assert (data["width"], data["height"]) == (640, 480)
    assert set(data["std"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"}
    assert "valid_radius_norm" in data and "valid_half_angle_deg" in data
    assert {"hull_share", "cell_share", "sector_reach", "warnings"} <= set(data["coverage"])
    assert data["pattern"] == {"cols": 6, "rows": 5, "square_mm": SQUARE_MM}
    back = read_camera_json(real_result.camera_path)
    assert back.camera == real_result.record.camera
    assert back.rms_px == pytest.approx(real_result.record.rms_px)
    # These webcam boards stay near the centre: the user is told so.
    assert any("extrapolated" in w or "cover" in w for w in real_result.warnings)
    assert "RMS" in real_result.describe()


def test_real_preview(real_result: CalibrateResult) -> None:
    assert real_result.preview_path == real_result.camera_path.with_name("camera_preview.png")
    img = cv2.imread(str(real_result.preview_path))
    assert img is not None and img.shape == (480, 640, 3)


def test_fisheye_on_real_photos(real_photos: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "fish.json"
    res = calibrate_files(real_photos[:8], 6, 5, SQUARE_MM, out, model="fisheye", preview_path=None)
    data = json.loads(out.read_text())
    assert data["model"] == "fisheye"
    assert {"k1", "k2", "k3", "k4"} <= set(data) and "p1" not in data
    assert res.preview_path is None and not (tmp_path / "fish_preview.png").exists()
    assert isinstance(read_camera_json(out).camera, FisheyeModel)
    assert data["rms_px"] < 0.5


def test_fisheye_fit_lands_on_the_lens_from_any_set_of_views(real_photos: list[Path], real_result: CalibrateResult, tmp_path: Path) -> None:
    # A mis-linked corner grid (found from two threads at once) once sent the
    # fisheye fit to fx = -44529 in CI; every window of 8 views must land near
    # the pinhole fx, and the corner grids found before and after those fits
    # must be the same, to the last bit.
    def grids() -> list[np.ndarray | None]:
        found = [find_corners(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), 6, 5) for p in real_photos]
        return [None if c is None else c.points for c in found]

    before = grids()
    fx_pinhole = real_result.record.camera.fx
    for start in range(0, len(real_photos) - 7, 2):
        res = calibrate_files(real_photos[start : start + 8], 6, 5, SQUARE_MM, tmp_path / f"fish{start}.json", model="fisheye", preview_path=None)
        assert abs(res.record.camera.fx / fx_pinhole - 1) < 0.03, (start, res.record.camera.fx, fx_pinhole)
    after = grids()
    assert all(a is not None and b is not None and np.array_equal(a, b) for a, b in zip(before, after, strict=True))


def test_wrong_pattern(real_photos: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "camera.json"
    with pytest.raises(ProcessingError, match="no image shows a 9x6 chessboard") as err:
        calibrate_files(real_photos[:3], 9, 6, SQUARE_MM, out)
    assert "inner corners" in str(err.value) and "--pattern" in str(err.value)
    assert "\n" not in str(err.value)
    assert not out.exists()


def test_too_few_views(real_photos: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "camera.json"
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 127, np.uint8))
    with pytest.raises(ProcessingError, match=r"only 4 of 5 images .* need 6; not found in blank.png"):
        calibrate_files([*real_photos[:4], blank], 6, 5, SQUARE_MM, out)
    assert not out.exists()


def test_unreadable_and_missing_images(real_photos: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "camera.json"
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="cannot read image: junk.jpg"):
        calibrate_files([*real_photos[:6], junk], 6, 5, SQUARE_MM, out)
    with pytest.raises(InputError, match="no such image file: nowhere.jpg"):
        calibrate_files([*real_photos[:6], tmp_path / "nowhere.jpg"], 6, 5, SQUARE_MM, out)
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 100), np.uint8))
    with pytest.raises(InputError, match="differ in size .*small.png"):
        calibrate_files([*real_photos[:6], small], 6, 5, SQUARE_MM, out)
    assert not out.exists()


def test_bad_parameters(tmp_path: Path) -> None:
    with pytest.raises(ParameterError):
        calibrate_files([tmp_path / "a.png"], 6, 5, 0.0, tmp_path / "c.json")
    with pytest.raises(ParameterError):
        calibrate_files([tmp_path / "a.png"], 6, 5, 25.0, tmp_path / "c.json", model="kannala")


def test_parse_pattern() -> None:
    assert parse_pattern("9x6") == (9, 6)
    assert parse_pattern(" 6X5 ") == (6, 5)
    for bad in ("9", "9x", "axb", "1x6"):
        with pytest.raises(ParameterError):
            parse_pattern(bad)


def test_camera_json_round_trip_and_errors(tmp_path: Path) -> None:
    cam = CameraModel(1920, 1080, 1000.0, 1001.0, 960.0, 540.0, k1=-0.2, k2=0.05, k3=-0.08, p1=1e-4, p2=-2e-4)
    rec = CameraRecord(cam, rms_px=0.1, per_view_rms_px={"a.png": 0.1}, std={"fx": 0.5}, valid_radius_norm=float("inf"))
    path = write_camera_json(tmp_path / "camera.json", rec)
    data = json.loads(path.read_text())
    assert data["valid_radius_norm"] is None  # JSON has no inf
    assert read_camera_json(path).camera == cam
    # A minimal truth camera (no report) reads too; model defaults to opencv.
    minimal = {k: data[k] for k in ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2")}
    assert record_from_dict(minimal).camera == cam
    del data["fy"]
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError, match=r"camera\.json: missing key 'fy'"):
        read_camera_json(path)
    with pytest.raises(FormatError, match="key 'fx' must be positive"):
        record_from_dict({**minimal, "fx": -3.0}, "x.json")
    with pytest.raises(FormatError, match="key 'model'"):
        record_from_dict({**minimal, "model": "kannala"}, "x.json")
    with pytest.raises(FormatError, match="missing key 'k4'"):
        record_from_dict({**minimal, "model": "fisheye"}, "x.json")
    path.write_text("{not json")
    with pytest.raises(FormatError, match="not valid JSON"):
        read_camera_json(path)
    with pytest.raises(InputError, match="no such camera file"):
        read_camera_json(tmp_path / "none.json")


def test_pipeline_stage(real_photos: list[Path], tmp_path: Path) -> None:
    from railsight.config import settings_from_mapping
    from railsight.pipeline import NullProgress, run_stage
    from railsight.project import create_project
    from railsight.stages.calibrate import STAGE

    campaign = tmp_path / "campaign" / "calibration"
    campaign.mkdir(parents=True)
    for f in real_photos[:8]:  # enough for a stage run, and quick
        shutil.copy(f, campaign / f.name)
    settings = settings_from_mapping(
        {
            "inputs": {
                "calibration_images": [str(p) for p in sorted(campaign.glob("*.jpg"))],
                "board": {"cols": 6, "rows": 5, "square_mm": SQUARE_MM},
            }
        }
    )
    project = create_project(tmp_path / "proj", settings)
    stage = STAGE  # by module: the registry may list stages not written yet
    report = run_stage(stage, project, project.settings())
    assert report.outcome == "ran"
    cam_path = project.root / "calibration" / "camera.json"
    assert read_camera_json(cam_path).rms_px is not None
    assert (project.root / "calibration" / "camera_preview.png").is_file()
    assert run_stage(stage, project, project.settings()).outcome == "skipped"

    # Without photos or a camera the stage does not apply (later stages use raw frames) ...
    empty = create_project(tmp_path / "empty", settings_from_mapping({}))
    report = run_stage(stage, empty, empty.settings())
    assert report.outcome == "not applicable" and "raw frames" in report.reason
    assert not (empty.root / "calibration").exists()
    # ... and called directly it says what is missing.
    with pytest.raises(ProjectError, match="no chessboard photos"):
        stage.run(empty, empty.settings(), NullProgress())
