"""H.264 MP4 writing with PyAV (no ffmpeg binary needed).

Frames are BGR ``uint8`` arrays (OpenCV's layout).  Written files use libx264,
``yuv420p``, constant rate factor ``crf`` (18 keeps ballast texture good
enough for feature matching) and a time base of ``1/fps`` so that the
presentation time of frame ``k`` is exactly ``k / fps``.  Writing goes to a
temporary name that is renamed into place only when the file is complete.
Reading is :mod:`railsight.io.video_reader`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from datetime import UTC, datetime
from fractions import Fraction

import av
import numpy as np
from numpy.typing import NDArray

from railsight.errors import ParameterError
from railsight.io.atomic import atomic_path


def _fps_fraction(fps: float) -> Fraction:
    if not (0 < fps <= 1000):
        raise ParameterError(f"fps={fps} must be between 0 and 1000")
    frac = Fraction(fps).limit_denominator(1001)
    if abs(float(frac) - fps) > 1e-6:
        raise ParameterError(f"fps={fps} is not a rational frame rate")
    return frac


def write_video(
    path: str | os.PathLike[str],
    frames: Iterable[NDArray[np.uint8]],
    fps: float = 30.0,
    crf: int = 18,
    preset: str = "veryfast",
    threads: int = 0,
    creation_time: datetime | None = None,
) -> int:
    """Encode BGR frames to an H.264 MP4 atomically.

    Parameters
    ----------
    path
        Output ``.mp4`` path.
    frames
        Iterable of ``(H, W, 3)`` uint8 BGR frames, all of the same even size.
    fps
        Frame rate; frame ``k`` gets the presentation time ``k / fps``.
    crf
        x264 constant rate factor (0–51, lower is better quality).
    preset
        x264 speed preset.
    threads
        Encoder threads (0 = automatic).
    creation_time
        Written as the file's ``creation_time`` tag, as cameras do (their
        clocks are seldom exact: readers may use it only as a coarse prior).

    Returns
    -------
    int
        Number of frames written.

    Raises
    ------
    ParameterError
        On a bad frame rate, CRF, frame shape or an empty sequence.
    """
    rate = _fps_fraction(fps)
    if not (0 <= int(crf) <= 51):
        raise ParameterError(f"crf={crf} must be between 0 and 51")
    count = 0
    with atomic_path(path) as tmp:
        container = av.open(str(tmp), mode="w", format="mp4")
        if creation_time is not None:
            stamp = creation_time.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.000000Z")
            container.metadata["creation_time"] = stamp
        try:
            stream = None
            for frame in frames:
                arr = np.asarray(frame)
                if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
                    raise ParameterError(f"frame {count} must be (H, W, 3) uint8 BGR, got {arr.dtype} {arr.shape}")
                if stream is None:
                    h, w = arr.shape[:2]
                    if h % 2 or w % 2:
                        raise ParameterError(f"frame size {w}x{h} must be even for yuv420p")
                    stream = container.add_stream("libx264", rate=rate)
                    stream.width, stream.height = w, h
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(int(crf)), "preset": preset}
                    if threads:
                        stream.codec_context.thread_count = int(threads)
                elif arr.shape[:2] != (stream.height, stream.width):
                    raise ParameterError(f"frame {count} has size {arr.shape[1]}x{arr.shape[0]}, expected {stream.width}x{stream.height}")
                vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format="bgr24")
                vf.pts = count
                vf.time_base = 1 / rate  # pts in frames: exact k / fps after muxing
                for packet in stream.encode(vf):
                    container.mux(packet)
                count += 1
            if stream is None:
                raise ParameterError("write_video got no frames")
            for packet in stream.encode():
                container.mux(packet)
        finally:
            container.close()
    return count
