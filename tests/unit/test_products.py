"""The product tables' readers and writers: byte-identical round trips, and errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from railsight.errors import InputError
from railsight.io.products.frames import (
    FRAMES_COLUMNS,
    FramesTable,
    read_frames,
    write_frames,
)
from railsight.io.products.keyframes import (
    KEYFRAMES_COLUMNS,
    read_keyframes,
    write_keyframes,
)
from railsight.io.table import csv_text

# As ingest and keyframes write them: a frame without GNSS, a second video, a first key frame without overlap.
FRAMES = csv_text(FRAMES_COLUMNS, [
    [0, "0.000000", "2026-03-14T08:00:03.250000Z", "500000.1234", "3600000.5678", "101.2500", "45.0000", "2.7778", 0, "true", "false", 0],
    [1, "0.033367", "2026-03-14T08:00:03.283367Z", "500000.1500", "3600000.5900", "101.2510", "45.0100", "2.7800", 0, "true", "true", 0],
    [2, "0.066733", "", "", "", "", "", "", 1, "false", "false", 0],
    [3, "0.000000", "2026-03-14T08:01:00.000001Z", "500010.0000", "3600010.0000", "100.0000", "44.9999", "0.0000", 0, "true", "false", 1],
])
KEYFRAMES = csv_text(KEYFRAMES_COLUMNS, [
    ["0", "0.000000", "images/000000.jpg", "500000.1234", "3600000.5678", "101.2500", "", "0"],
    ["3", "0.000000", "images/000003.jpg", "", "", "", "0.8512", "412"],
])


def test_frames_round_trip_is_byte_identical(tmp_path: Path) -> None:
    src = tmp_path / "frames.csv"
    src.write_text(FRAMES, encoding="utf-8")
    table = read_frames(src)
    assert len(table) == 4
    assert table.frame.tolist() == [0, 1, 2, 3] and table.video.tolist() == [0, 0, 0, 1]
    assert np.isnan(table.e[2]) and np.isnan(table.utc[2]) and not table.gnss_ok[2] and table.stopped[1]
    assert table.positions().tolist() == [True, True, False, True]
    out = write_frames(tmp_path / "again" / "frames.csv", table)
    assert out.read_bytes() == src.read_bytes()
    part = table.select(slice(1, 3))
    assert isinstance(part, FramesTable) and part.frame.tolist() == [1, 2]


def test_frames_without_the_later_columns(tmp_path: Path) -> None:
    src = tmp_path / "frames.csv"
    src.write_text("frame,video_time_s,e,n\n5,0.5,1.0,2.0\n", encoding="utf-8")
    table = read_frames(src)
    assert table.video.tolist() == [-1] and table.gnss_ok.tolist() == [True] and np.isnan(table.speed_mps[0])


def test_keyframes_round_trip_is_byte_identical(tmp_path: Path) -> None:
    src = tmp_path / "keyframes.csv"
    src.write_text(KEYFRAMES, encoding="utf-8")
    table = read_keyframes(src)
    assert table.image.tolist() == ["images/000000.jpg", "images/000003.jpg"]
    assert np.isnan(table.overlap[0]) and table.inliers.tolist() == [0, 412]
    assert write_keyframes(tmp_path / "k" / "keyframes.csv", table).read_bytes() == src.read_bytes()


@pytest.mark.parametrize(
    ("reader", "text", "message", "hint"),
    [
        (read_frames, None, "not found", "railsight ingest"),
        (read_frames, "video_time_s,e\n0.1,2\n", "has no 'frame' column", "rerun 'railsight ingest'"),
        (read_frames, "frame,e\nx,2\n", "bad frame number 'x'", "rerun 'railsight ingest'"),
        (read_frames, "frame,video\n1,a\n", "bad video index 'a' of frame 1", "rerun 'railsight ingest'"),
        (read_frames, b"frame\n\xff\xfe\n", "cannot read (UnicodeDecodeError)", "rerun 'railsight ingest'"),
        (read_keyframes, None, "no key frames", "run 'railsight keyframes' first"),
        (read_keyframes, "frame,e\n1,2\n", "has no 'image' column", "rerun 'railsight keyframes'"),
        (read_keyframes, "frame,image\n1.5,a.jpg\n", "bad frame number '1.5'", "rerun 'railsight keyframes'"),
    ],
)
def test_a_bad_file_names_itself(tmp_path: Path, reader, text, message: str, hint: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "table.csv"
    if isinstance(text, bytes):
        path.write_bytes(text)
    elif text is not None:
        path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as info:
        reader(path)
    assert str(path) in str(info.value) and message in str(info.value)
    assert hint in (info.value.hint or "")
