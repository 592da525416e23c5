"""io.video_reader: frame times from presentation timestamps, gray frames, damaged files."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from railsight.errors import InputError
from railsight.io.video_reader import gray_size, iter_frames, probe_video, scan_video

W, H = 64, 48


def write_video(path: Path, pts_s: np.ndarray, faststart: bool = False, creation_time: str | None = None) -> Path:
    """An H.264 MP4 whose frame i has presentation time pts_s[i] (90 kHz ticks) and brightness 3*i."""
    options = {"movflags": "faststart"} if faststart else {}
    with av.open(str(path), "w", options=options) as c:
        if creation_time:
            c.metadata["creation_time"] = creation_time
        s = c.add_stream("libx264", rate=30, options={"preset": "ultrafast", "bf": "2"})
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.time_base = Fraction(1, 90000)
        s.codec_context.time_base = Fraction(1, 90000)
        rng = np.random.default_rng(0)
        for i, t in enumerate(pts_s):
            img = (rng.random((H, W, 3)) * 60 + 3 * i).clip(0, 255).astype(np.uint8)
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts = int(round(t * 90000))
            frame.time_base = Fraction(1, 90000)
            for p in s.encode(frame):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


@pytest.fixture(scope="module")
def cfr(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video(tmp_path_factory.mktemp("v") / "cfr.mp4", np.arange(90) / 30.0,
                       creation_time="2024-05-01T10:00:00.000000Z")


def test_probe(cfr: Path) -> None:
    info = probe_video(cfr)
    assert (info.width, info.height, info.frame_count) == (W, H, 90)
    assert info.fps == pytest.approx(30.0)
    assert info.duration_s == pytest.approx(3.0, abs=0.04)
    assert info.codec == "h264"
    assert info.creation_time == pytest.approx(1714557600.0)


def test_constant_rate_times_and_gray_subsampling(cfr: Path) -> None:
    scan = scan_video(cfr, gray_width=32, gray_every=3)
    assert len(scan) == 90 and not scan.truncated and scan.warnings == []
    assert np.allclose(scan.times_s, np.arange(90) / 30.0, atol=1e-4)
    assert sorted(scan.gray) == list(range(0, 90, 3))
    img = scan.gray[30]
    assert img.shape == (24, 32) and img.dtype == np.uint8
    # Brightness grows 3 per frame: frames are in presentation order.
    means = [scan.gray[i].mean() for i in sorted(scan.gray)]
    assert np.all(np.diff(means) > 0)


def test_variable_frame_rate_uses_timestamps(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    # Irregular steps, and a fast then a slow stretch (as a camera dropping its rate).
    steps = np.concatenate([rng.uniform(0.012, 0.022, 30), rng.uniform(0.05, 0.08, 29)])
    pts = np.concatenate([[0.0], np.cumsum(steps)])
    path = write_video(tmp_path / "vfr.mp4", pts)
    scan = scan_video(path)
    assert len(scan) == 60
    assert np.abs(scan.times_s - pts).max() < 2e-5  # 90 kHz ticks, not index / fps
    assert np.abs(np.arange(60) / probe_video(path).fps - pts).max() > 0.1


def test_iter_frames_selected_gray(cfr: Path) -> None:
    frames = list(iter_frames(cfr, gray_width=16, want_gray=lambda i: i in (0, 5)))
    assert [f.index for f in frames] == list(range(90))
    assert [f.index for f in frames if f.gray is not None] == [0, 5]
    assert gray_size(1920, 1080, 320) == (320, 180)


def test_cut_off_file_keeps_decoded_frames(tmp_path: Path) -> None:
    path = write_video(tmp_path / "full.mp4", np.arange(90) / 30.0, faststart=True)
    data = path.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    scan = scan_video(cut)
    assert 10 < len(scan) < 90
    assert scan.truncated and len(scan.warnings) == 1
    assert "cut.mp4" in scan.warnings[0] and "cut off" in scan.warnings[0]
    assert np.allclose(scan.times_s, np.arange(len(scan)) / 30.0, atol=1e-4)


def test_cut_off_before_index_is_an_input_error(cfr: Path, tmp_path: Path) -> None:
    cut = tmp_path / "noindex.mp4"
    cut.write_bytes(cfr.read_bytes()[:2000])  # moov at the end: never written
    with pytest.raises(InputError, match="noindex.mp4"):
        scan_video(cut)


def test_no_frames_is_an_input_error(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mp4"
    with av.open(str(empty), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
    with pytest.raises(InputError, match="empty.mp4") as exc:
        scan_video(empty)
    assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match="no such video"):
        probe_video(tmp_path / "missing.mp4")


def test_fast_decode_same_times_near_same_gray(tmp_path: Path) -> None:
    # x264's veryfast keeps the deblocking filter (ultrafast turns it off); crf 23 as io.video writes.
    path = tmp_path / "deblock.mp4"
    n, w, h = 40, 320, 192
    rng = np.random.default_rng(3)
    tex = (rng.random((h // 8 + 1, (w + 4 * n) // 8 + 1)) * 255).astype(np.uint8).repeat(8, 0).repeat(8, 1)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30, options={"preset": "veryfast", "crf": "23"})
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        for i in range(n):
            img = np.ascontiguousarray(tex[:h, 4 * i : 4 * i + w])
            for p in s.encode(av.VideoFrame.from_ndarray(np.dstack([img] * 3), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    # At a quarter of the width, as ingest measures motion (320 px of 1280-1920).
    full = scan_video(path, gray_width=w // 4)
    fast = scan_video(path, gray_width=w // 4, fast_decode=True)
    assert np.array_equal(full.times_s, fast.times_s) and len(fast) == n
    diffs = [np.abs(full.gray[i].astype(int) - fast.gray[i].astype(int)) for i in range(n)]
    assert max(float(d.max()) for d in diffs) > 0  # the filter was skipped
    # ... and the picture stays the same one: the drift grows through a group of pictures (measured 0.2 to
    # 0.5 grey levels over these 40 frames; 2.5-2.8 at the end of the demo's and bench_ingest's 250).
    assert max(float(d.mean()) for d in diffs) < 1.0


def test_scan_through_an_open_source(cfr: Path) -> None:
    from railsight.io.video_reader import FrameSource

    source = FrameSource(cfr, stream_origin=True)
    assert source.info == probe_video(cfr)
    scan = scan_video(cfr, gray_width=32, gray_every=3, source=source)
    plain = scan_video(cfr, gray_width=32, gray_every=3)
    assert np.array_equal(scan.times_s, plain.times_s) and scan.info == plain.info
    assert sorted(scan.gray) == sorted(plain.gray) and all(np.array_equal(scan.gray[i], plain.gray[i]) for i in plain.gray)
    used = FrameSource(cfr, stream_origin=True)
    used.get(0)
    with pytest.raises(ValueError, match="unread"):
        scan_video(cfr, source=used)
    used.close()
