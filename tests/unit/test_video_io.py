"""Video writer/reader round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from railsight.errors import ParameterError
from railsight.io.video import write_video
from railsight.io.video_reader import iter_bgr_frames, video_info


def _frames(n: int, h: int = 72, w: int = 128) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    base = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    base = np.ascontiguousarray(np.repeat(np.repeat(base[::8, ::8], 8, 0), 8, 1)[:h, :w])
    return [np.roll(base, i, axis=1) for i in range(n)]


def test_round_trip_count_pts_and_content(tmp_path: Path) -> None:
    frames = _frames(45)
    out = tmp_path / "video.mp4"
    assert write_video(out, iter(frames), fps=30, crf=18) == 45
    info = video_info(out)
    assert (info["width"], info["height"], info["frames"]) == (128, 72, 45)
    assert abs(info["fps"] - 30.0) < 1e-9
    got = list(iter_bgr_frames(out))
    assert len(got) == 45
    pts = np.array([p for p, _ in got])
    np.testing.assert_allclose(pts, np.arange(45) / 30.0, atol=1e-9)
    err = np.abs(got[20][1].astype(int) - frames[20].astype(int)).mean()
    assert err < 6.0
    assert list(tmp_path.iterdir()) == [out]  # no temporary left behind


def test_interrupted_write_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "video.mp4"

    def gen():
        yield from _frames(5)
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        write_video(out, gen())
    assert list(tmp_path.iterdir()) == []


def test_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="no frames"):
        write_video(tmp_path / "a.mp4", [])
    with pytest.raises(ParameterError, match="even"):
        write_video(tmp_path / "b.mp4", [np.zeros((11, 16, 3), np.uint8)])
    with pytest.raises(ParameterError, match="fps"):
        write_video(tmp_path / "c.mp4", _frames(1), fps=0)
    assert list(tmp_path.iterdir()) == []
