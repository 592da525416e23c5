"""keyframes on a chunk: only the frames its ingest/frames.csv lists, entered by a seek.

A chunk project's frames.csv is a slice of the campaign's (global frame
numbers kept) and its ingest.json is the campaign's.  The campaign video is
re-encoded here with an IDR frame every 30 frames (x264's default is 250:
the test corridor's video would be one GOP and a seek would always land on
frame 0), keeping x264's B-frames, so that decoding timestamps lag
presentation ones as in a camera's file.
"""

from __future__ import annotations

import csv
import json
import shutil
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from railsight.config import Settings, settings_for_inputs
from railsight.errors import InputError
from railsight.io.campaign import read_campaign
from railsight.io.video_reader import FrameSource
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import Project, create_project, open_project

GOP = 30
TARGET = 0.90


def _reencode(src: Path, dst: Path, gop: int) -> None:
    """``src`` as H.264 with an IDR frame every ``gop`` frames, pts = frame number / 30 s."""
    with av.open(str(src)) as ci, av.open(str(dst), "w") as co:
        si = ci.streams.video[0]
        co.metadata["creation_time"] = ci.metadata.get("creation_time", "")
        so = co.add_stream("libx264", rate=30, options={"crf": "18", "preset": "veryfast", "g": str(gop)})
        so.width, so.height, so.pix_fmt = si.codec_context.width, si.codec_context.height, "yuv420p"
        for i, frame in enumerate(ci.decode(si)):
            out = av.VideoFrame.from_ndarray(frame.to_ndarray(format="bgr24"), format="bgr24")
            out.pts, out.time_base = i, Fraction(1, 30)
            for packet in so.encode(out):
                co.mux(packet)
        for packet in so.encode():
            co.mux(packet)


def _sequential(video: Path) -> list[np.ndarray]:
    with av.open(str(video)) as c:
        return [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]


@pytest.fixture(scope="module")
def campaign(small_campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small campaign with its video re-encoded to short GOPs (the rest linked)."""
    out = tmp_path_factory.mktemp("kf_range") / "campaign"
    out.mkdir()
    for item in small_campaign.iterdir():
        if item.name != "video.mp4":
            (out / item.name).symlink_to(item)
    _reencode(small_campaign / "video.mp4", out / "video.mp4", GOP)
    return out


@pytest.fixture(scope="module")
def full(campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Project, Settings, Path]:
    """The whole campaign: ingest, a copy of the project after ingest, then keyframes (sequential decoding)."""
    root = tmp_path_factory.mktemp("kf_range_projects")
    settings = settings_for_inputs(campaign=read_campaign(campaign), camera=campaign / "truth/camera.json")
    project = create_project(root / "full", settings)
    run_stage(stage_by_name("ingest"), project, settings)
    after_ingest = root / "after_ingest"
    shutil.copytree(project.root, after_ingest)
    run_stage(stage_by_name("keyframes"), project, settings)
    return project, settings, after_ingest


def _chunk(full: tuple[Project, Settings, Path], dst: Path, a: int, b: int, shift_from: int | None = None, shift: int = 0) -> Project:
    """A chunk project: frames.csv rows a..b of the campaign's; video_time_s shifted by ``shift`` frames from ``shift_from`` on."""
    shutil.copytree(full[2], dst)
    path = dst / "ingest/frames.csv"
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        columns = list(reader.fieldnames or [])
        rows = list(reader)
    times = {int(r["frame"]): r["video_time_s"] for r in rows}
    kept = [r for r in rows if a <= int(r["frame"]) <= b]
    for r in kept:
        if shift_from is not None and int(r["frame"]) >= shift_from:
            r["video_time_s"] = times[int(r["frame"]) + shift]
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, columns)
        w.writeheader()
        w.writerows(kept)
    return open_project(dst)


def _keyframes(project: Project) -> tuple[list[dict[str, str]], dict]:
    rows = list(csv.DictReader((project.root / "keyframes/keyframes.csv").open()))
    return rows, json.loads((project.root / "keyframes/keyframes.json").read_text())


def _slice_start(full: tuple[Project, Settings, Path]) -> int:
    """A key frame of the full run well past the second IDR, not on one (the seek must decode up to it)."""
    frames = [int(r["frame"]) for r in _keyframes(full[0])[0]]
    return next(f for f in frames if f > 2 * GOP + 5 and f % GOP)


def _same_images(a: Project, b: Project) -> int:
    """Frames that are key frames in both: their images must be the same bytes; returns how many."""
    rows_a = {r["frame"]: r for r in _keyframes(a)[0]}
    common = [r for r in _keyframes(b)[0] if r["frame"] in rows_a]
    for r in common:
        assert (a.root / "keyframes" / r["image"]).read_bytes() == (b.root / "keyframes" / r["image"]).read_bytes(), r["frame"]
    return len(common)


def test_slice_is_entered_by_a_seek(full: tuple[Project, Settings, Path], tmp_path: Path) -> None:
    project, settings, _ = full
    a = _slice_start(full)
    b = a + 75
    chunk = _chunk(full, tmp_path / "chunk", a, b)
    # A second video of which no frame is listed: never opened (it need not exist).
    missing = str(tmp_path / "no_such_second_video.mp4")
    two = settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"video": [*settings.inputs.video, missing]})})
    report = run_stage(stage_by_name("keyframes"), chunk, two)
    assert not any("seek" in w for w in report.warnings), report.warnings
    rows, info = _keyframes(chunk)
    frames = [int(r["frame"]) for r in rows]
    assert frames[0] == a and all(a <= f <= b for f in frames) and frames == sorted(frames)
    assert frames[-1] > b - 10
    assert info["videos"] == [{"path": str(settings.inputs.video[0]), "first_frame": a, "last_frame": b, "seeked": True}]
    assert info["frames"] == b - a + 1 and not info["gaps"]
    assert [r["image"] for r in rows] == [f"images/{f:06d}.jpg" for f in frames]
    # e, n, h of the global frame, as frames.csv gives them.
    full_rows = {int(r["frame"]): r for r in csv.DictReader((project.root / "ingest/frames.csv").open())}
    assert all(r["e"] == full_rows[int(r["frame"])]["e"] and r["e"] for r in rows)
    overlaps = np.array([float(r["overlap"]) for r in rows[1:]])
    assert overlaps.size >= 10
    assert np.mean(np.abs(overlaps - TARGET) <= 0.03) >= 0.95 and overlaps.min() >= TARGET - 0.10, overlaps
    assert _same_images(project, chunk) >= 3
    # The full project decoded sequentially, from frame 0 to the end.
    assert _keyframes(project)[1]["videos"][0] == {
        "path": str(settings.inputs.video[0]), "first_frame": 0, "last_frame": _keyframes(project)[1]["frames"] - 1, "seeked": False,
    }


def test_frames_after_a_seek_are_bit_identical(campaign: Path) -> None:
    video = campaign / "video.mp4"
    frames = _sequential(video)
    with av.open(str(video)) as c:
        times = [float(f.pts * f.time_base) for f in c.decode(video=0)]
    assert np.allclose(times, np.arange(len(times)) / 30, atol=1e-9)
    # On an IDR frame, one before it (its decoding timestamp lies before the
    # wanted frame's presentation), and mid-GOP.
    for start in (3 * GOP, 3 * GOP - 1, 2 * GOP + 13):
        stop = min(start + 40, len(frames) - 1)
        src = FrameSource(video, start, stop, {i: times[i] for i in range(start, stop + 1)})
        try:
            assert src.seeked and src.seek_warning is None
            got = [src.get(i) for i in range(stop - start + 2)]
            assert got[-1] is None  # stops after the range
            for i, fr in enumerate(got[:-1]):
                assert np.array_equal(fr.to_ndarray(format="bgr24"), frames[start + i]), (start, i)
                assert abs(src.times[i] - times[start + i]) < 1e-9
        finally:
            src.close()


def _vfr_video(path: Path, n: int = 90) -> tuple[list[np.ndarray], list[float]]:
    """A small video at 30 fps for 40 frames, then 15 fps (a variable frame rate)."""
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (64, 400, 3), dtype=np.uint8)
    frames = [np.ascontiguousarray(np.roll(base, 3 * i, axis=1)[:, :96]) for i in range(n)]
    pts = np.cumsum([0] + [33 if i < 40 else 67 for i in range(n - 1)])
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30, options={"crf": "18", "preset": "ultrafast", "g": "10"})
        s.width, s.height, s.pix_fmt = 96, 64, "yuv420p"
        s.codec_context.time_base = s.time_base = Fraction(1, 1000)
        for img, p in zip(frames, pts, strict=True):
            f = av.VideoFrame.from_ndarray(img, format="bgr24")
            f.pts, f.time_base = int(p), Fraction(1, 1000)
            for packet in s.encode(f):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)
    decoded = _sequential(path)
    with av.open(str(path)) as c:
        times = [float(f.pts * f.time_base) for f in c.decode(video=0)]
    return decoded, times


def test_variable_frame_rate_falls_back_to_decoding_from_the_start(tmp_path: Path) -> None:
    frames, times = _vfr_video(tmp_path / "vfr.mp4")
    start = 50
    src = FrameSource(tmp_path / "vfr.mp4", start, 70, {i: times[i] for i in range(start, 71)})
    try:
        assert not src.seeked and src.seek_warning and "did not check out" in src.seek_warning
        for i in range(21):
            assert np.array_equal(src.get(i).to_ndarray(format="bgr24"), frames[start + i])
        assert src.get(21) is None
    finally:
        src.close()


def test_shifted_times_fall_back_with_a_warning(full: tuple[Project, Settings, Path], tmp_path: Path) -> None:
    project, settings, _ = full
    a = _slice_start(full)
    b = a + 60
    # The seek lands on the frame the timestamps say, which is not the one
    # frames.csv's time says: decode from the start, numbering frames by count.
    chunk = _chunk(full, tmp_path / "chunk", a, b, shift_from=a, shift=10)
    report = run_stage(stage_by_name("keyframes"), chunk, settings)
    assert any("did not check out" in w and f"frame {a}" in w for w in report.warnings), report.warnings
    rows, info = _keyframes(chunk)
    frames = [int(r["frame"]) for r in rows]
    assert frames[0] == a and all(a <= f <= b for f in frames)
    assert info["videos"][0]["seeked"] is False
    assert _same_images(project, chunk) >= 3


def test_mismatch_inside_the_range_starts_over(full: tuple[Project, Settings, Path], tmp_path: Path) -> None:
    project, settings, _ = full
    a = _slice_start(full)
    b = a + 60
    chunk = _chunk(full, tmp_path / "chunk", a, b, shift_from=a + 30, shift=10)
    report = run_stage(stage_by_name("keyframes"), chunk, settings)
    assert any(f"frame {a + 30} is at" in w and "from the video's start" in w for w in report.warnings), report.warnings
    rows, info = _keyframes(chunk)
    assert info["videos"][0]["seeked"] is False and int(rows[0]["frame"]) == a
    # Nothing left over from the abandoned attempt.
    images = sorted(p.name for p in (chunk.root / "keyframes/images").iterdir())
    assert images == sorted(Path(r["image"]).name for r in rows)
    assert _same_images(project, chunk) >= 3


def test_second_video_of_a_campaign_without_the_first(full: tuple[Project, Settings, Path], tmp_path: Path) -> None:
    """A chunk inside the second video: the first (absent here) is never opened; frame numbers stay global."""
    project, settings, _ = full
    a = _slice_start(full)
    b = a + 45
    offset = 5000
    missing = tmp_path / "no_such_first_video.mp4"
    two = settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"video": [str(missing), *settings.inputs.video]})})
    chunk = _chunk(full, tmp_path / "chunk", a, b)
    path = chunk.root / "ingest/frames.csv"
    lines = path.read_text().splitlines()
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        rows = list(csv.reader(lines))
        w.writerow(rows[0])
        for r in rows[1:]:
            w.writerow([str(int(r[0]) + offset), *r[1:-1], "1"])
    info_path = chunk.root / "ingest/ingest.json"
    info = json.loads(info_path.read_text())
    info["videos"] = [{"path": str(missing), "first_frame": 0, "frames": offset}] + [
        {**v, "first_frame": v["first_frame"] + offset} for v in info["videos"]
    ]
    info_path.write_text(json.dumps(info))
    run_stage(stage_by_name("keyframes"), chunk, two)
    rows_kf, kinfo = _keyframes(chunk)
    frames = [int(r["frame"]) for r in rows_kf]
    assert frames[0] == offset + a and all(offset + a <= f <= offset + b for f in frames)
    assert kinfo["videos"][0]["seeked"] is True and kinfo["videos"][0]["path"] == str(settings.inputs.video[0])
    # The same pictures as the single-video chunk's frames a.. (image names global).
    full_rows = {int(r["frame"]): r for r in _keyframes(project)[0]}
    same = [f for f in frames if f - offset in full_rows]
    assert same and all(
        (chunk.root / "keyframes" / f"images/{f:06d}.jpg").read_bytes()
        == (project.root / "keyframes" / full_rows[f - offset]["image"]).read_bytes()
        for f in same
    )


def test_frames_csv_and_ingest_json_that_disagree(full: tuple[Project, Settings, Path], tmp_path: Path) -> None:
    _, settings, _ = full
    chunk = _chunk(full, tmp_path / "chunk", 100, 150)
    info_path = chunk.root / "ingest/ingest.json"
    info = json.loads(info_path.read_text())
    info["videos"][0]["frames"] = 120
    info_path.write_text(json.dumps(info))
    with pytest.raises(InputError, match=r"frames 100\.\.150 of video 0 lie outside it"):
        run_stage(stage_by_name("keyframes"), chunk, settings)
    info_path.unlink()
    with pytest.raises(InputError, match="ingest.json: missing"):
        run_stage(stage_by_name("keyframes"), chunk, settings, force=True)
    assert not (chunk.root / "keyframes").exists() and not list(chunk.root.glob(".keyframes*"))
