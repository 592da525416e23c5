"""Reading videos with PyAV: probe, and frames with their presentation times.

Frame times come from each frame's presentation timestamp (``pts × time_base``,
relative to the stream's start), never from ``index / fps``, so variable frame
rate recordings are timed correctly.  Frames can be handed out as small
grayscale images (scaled by libswscale inside the decoder's output path, which
is much cheaper than converting full-size RGB) and only for the frames asked
for, so that a caller measuring image motion on every n-th frame pays for the
conversion on those only.

A file cut off mid-way (a camera that lost power) keeps the frames that could
be decoded and reports the cut in :attr:`FrameScan.warnings`; a file with no
decodable frame is an :class:`~railsight.errors.InputError`.

:func:`scan_video` decodes a whole video once (ingest); :class:`FrameSource`
decodes a range of frames on demand with a window of held frames, entered by
a checked seek (keyframes); :func:`iter_bgr_frames` hands out whole colour
frames (the simulator's checks).  The writer is :mod:`railsight.io.video`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from fractions import Fraction
from functools import partial
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.errors import InputError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

__all__ = [
    "FrameScan", "FrameSource", "SeekMismatch", "VideoFrame", "VideoInfo", "crop_rows", "gray_size", "iter_bgr_frames",
    "iter_frames", "luma", "probe_video", "pts_frame_index", "scan_video", "seek_before_frame", "small_luma",
    "stream_frame_rate", "video_info",
]


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video, before decoding.

    Attributes
    ----------
    path
        The file.
    width, height
        Frame size in pixels.
    frame_count
        Frames the container declares (0 when it does not say).
    duration_s
        Duration of the video stream in seconds (NaN when unknown).
    fps
        Average frame rate the container declares (NaN when unknown); for
        information only: frame times come from presentation timestamps.
    codec
        Codec name, e.g. ``h264``.
    creation_time
        The container's ``creation_time`` metadata as POSIX seconds, or None.
        Cameras' clocks are often seconds off or in local time: use it as a
        coarse prior only.
    start_s
        Presentation time of the stream's start (subtracted from frame times).
    """

    path: Path
    width: int
    height: int
    frame_count: int
    duration_s: float
    fps: float
    codec: str
    creation_time: float | None
    start_s: float = 0.0


@dataclass(frozen=True)
class VideoFrame:
    """One decoded frame.

    Attributes
    ----------
    index
        Frame number in presentation order (0-based).
    time_s
        Presentation time in seconds from the stream's start.
    gray
        Downscaled grayscale image (uint8, ``height × width``) when it was
        asked for, else None.
    """

    index: int
    time_s: float
    gray: NDArray[np.uint8] | None = None


@dataclass
class FrameScan:
    """Result of :func:`scan_video`: every frame's time, and gray images of the chosen ones.

    Attributes
    ----------
    info
        The probe of the file.
    times_s
        Presentation time of every decoded frame, seconds, increasing.
    gray
        ``{frame index: gray image}`` for the frames selected.
    truncated
        True when decoding stopped early (file cut off or damaged).
    warnings
        One-line messages for the user (e.g. the file is cut off).
    """

    info: VideoInfo
    times_s: FloatArray
    gray: dict[int, NDArray[np.uint8]] = field(default_factory=dict)
    truncated: bool = False
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.times_s.size)


def _open(path: Path):  # type: ignore[no-untyped-def]
    import av

    if not path.is_file():
        raise InputError(f"{path}: no such video file", hint="check inputs.video in railsight.yaml")
    try:
        container = av.open(str(path), metadata_errors="replace")
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise InputError(
            f"{path}: cannot open the video ({exc.__class__.__name__}: {exc}); it may be cut off before its index was written",
            hint="check the file plays; re-copy it from the camera",
        ) from None
    if not container.streams.video:
        container.close()
        raise InputError(f"{path}: has no video stream", hint="give the camera's MP4 file")
    return container


def _parse_creation_time(text: str | None) -> float | None:
    if not text:
        return None
    try:
        stamp = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        return None
    if stamp.tzinfo is None:  # MP4 creation times are UTC by the standard

        stamp = stamp.replace(tzinfo=UTC)
    value = stamp.timestamp()
    # A camera that never had its clock set writes 1904/1970: no information.
    return value if value > 946_684_800 else None


def probe_video(path: str | os.PathLike[str]) -> VideoInfo:
    """Read a video's header: size, declared frame count, duration, fps, creation time.

    Raises
    ------
    InputError
        Missing file, not a video, or no video stream.
    """
    path = Path(path)
    with _open(path) as container:
        return _info_of(path, container)


def _info_of(path: Path, container: Any) -> VideoInfo:
    """The :class:`VideoInfo` of an open PyAV container (header fields only, no decoding)."""
    stream = container.streams.video[0]
    ctx = stream.codec_context
    tb = stream.time_base
    start = float(stream.start_time * tb) if stream.start_time is not None and tb else 0.0
    if stream.duration is not None and tb:
        duration = float(stream.duration * tb)
    elif container.duration:
        duration = container.duration / 1e6
    else:
        duration = float("nan")
    rate = stream.average_rate
    created = stream.metadata.get("creation_time") or container.metadata.get("creation_time")
    return VideoInfo(
        path=path,
        width=int(ctx.width),
        height=int(ctx.height),
        frame_count=int(stream.frames or 0),
        duration_s=duration,
        fps=float(rate) if rate else float("nan"),
        codec=str(ctx.name),
        creation_time=_parse_creation_time(created),
        start_s=start,
    )


def gray_size(width: int, height: int, target_width: int) -> tuple[int, int]:
    """Size of the downscaled gray image: ``target_width`` wide (even), aspect kept."""
    w = min(int(target_width), width)
    w -= w % 2
    h = max(2, int(round(height * w / width)))
    return w, h - h % 2


#: 8-bit pixel formats whose first plane is the full-size luma (gray) image.
_LUMA_FIRST = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21", "gray"})


def crop_rows(height: int, gray_height: int, top: float) -> tuple[int, int]:
    """Rows kept when the top fraction ``top`` of a frame is cut off before downscaling.

    Returns ``(first full-size row, first row of the gray image)``.  The cut
    falls on a whole output row, so that the kept part of the gray image is
    the same as the one of the uncropped image (area averaging with an
    integer factor works on aligned blocks).
    """
    if top <= 0:
        return 0, 0
    out_row = min(int(top * gray_height), gray_height - 2)
    return int(round(out_row * height / gray_height)), out_row


def _small_gray(frame: Any, size: tuple[int, int], top: float = 0.0) -> NDArray[np.uint8]:
    """Downscaled gray image of a decoded frame, without its top fraction ``top``.

    For YUV frames the luma plane *is* the gray image: area-averaging it with
    OpenCV costs a fraction of a libswscale conversion of the whole frame, and
    cutting rows off before the averaging saves their share of it.
    """
    row, out_row = crop_rows(frame.height, size[1], top)
    if frame.format.name in _LUMA_FIRST:
        return cast(NDArray[np.uint8], cv2.resize(luma(frame)[row:], (size[0], size[1] - out_row), interpolation=cv2.INTER_AREA))
    small = frame.reformat(width=size[0], height=size[1], format="gray")
    gray = small.to_ndarray()[out_row:]
    return np.ascontiguousarray(gray[:, : size[0]]) if gray.shape[1] != size[0] else gray


def iter_frames(
    path: str | os.PathLike[str],
    gray_width: int | None = None,
    want_gray: Callable[[int], bool] | None = None,
    threads: bool = True,
    on_error: Callable[[str], None] | None = None,
    gray_top: float = 0.0,
    gray_lazy: bool = False,
    fast_decode: bool = False,
    source: FrameSource | None = None,
) -> Iterator[VideoFrame]:
    """Decode a video's frames in presentation order with their times.

    Parameters
    ----------
    path
        The video.
    gray_width
        Width of the grayscale images to hand out (aspect kept); None: no
        images, times only.
    want_gray
        ``want_gray(index)`` says whether frame ``index`` needs its gray
        image; default: every frame (when ``gray_width`` is set).
    threads
        Let FFmpeg decode with frame and slice threads (``thread_type="AUTO"``).
    on_error
        Called with a message when decoding stops early on damaged data; the
        frames decoded up to there have been yielded.  Default: log a warning.
    gray_top
        Cut this fraction of the height off the top of the gray images (e.g.
        the sky, when only the ground is measured): the image is
        ``gray_size(...)`` less the rows of :func:`crop_rows`, and costs less.
    gray_lazy
        Hand out ``gray`` as a zero-argument callable that makes the image
        (holding the decoded frame until then), so that a consumer can
        downscale in another thread while decoding goes on.
    fast_decode
        Skip H.264's in-loop deblocking filter (see :class:`FrameSource`):
        about a quarter less decoding, for frames that are only downscaled
        (motion) or not looked at (times).
    source
        An unread ``FrameSource(path, stream_origin=True, ...)`` of the
        file, opened by the caller for its :attr:`FrameSource.info` (saves
        opening the file twice: each open probes the stream); its own
        ``threads`` and ``fast_decode`` apply.  It is closed at the end.

    Yields
    ------
    VideoFrame
        With ``time_s`` relative to the stream's start.

    Raises
    ------
    InputError
        The file cannot be opened or has no video stream.
    """
    path = Path(path)
    if source is None:
        source = FrameSource(path, threads=threads, stream_origin=True, fast_decode=fast_decode)
    elif source.times or not source.stream_origin:
        raise ValueError("iter_frames needs an unread FrameSource with stream_origin=True")
    try:
        size = None
        if gray_width is not None:
            size = gray_size(source.width, source.height, gray_width)
        index = 0
        while (frame := source.get(index)) is not None:
            # Handed out, not held: the consumer keeps what it needs.
            source.release(index + 1)
            gray: Any = None  # an image, or (gray_lazy) a callable that makes it
            if size is not None and (want_gray is None or want_gray(index)):
                if gray_lazy:
                    gray = partial(_small_gray, frame, size, gray_top)
                else:
                    gray = _small_gray(frame, size, gray_top)
            yield VideoFrame(index, source.times[index], gray)
            index += 1
        if source.error_kind is not None:
            message = f"{path}: decoding stopped after {index} frames ({source.error_kind}); the file seems cut off or damaged"
            if on_error is not None:
                on_error(message)
            else:
                log.warning("%s", message)
    finally:
        source.close()


def scan_video(
    path: str | os.PathLike[str],
    gray_width: int | None = None,
    gray_every: int = 1,
    threads: bool = True,
    progress: Callable[[int], None] | None = None,
    on_gray: Callable[[int, float, NDArray[np.uint8]], None] | None = None,
    info: VideoInfo | None = None,
    gray_pairs_every: int | None = None,
    gray_top: float = 0.0,
    gray_lazy: bool = False,
    fast_decode: bool = False,
    source: FrameSource | None = None,
) -> FrameScan:
    """Decode a whole video: every frame's time, and gray images of every ``gray_every``-th frame.

    Parameters
    ----------
    path
        The video.
    gray_width
        Width of the gray images; None: times only.
    gray_every
        Keep the gray image of frames ``0, k, 2k, ...``.
    threads
        Multithreaded decoding.
    progress
        Called with the number of frames decoded since the last call (every 32).
    on_gray
        If given, called as ``on_gray(index, time_s, image)`` for each selected
        frame as it is decoded (e.g. to measure motion while decoding goes on),
        and the images are not kept in :attr:`FrameScan.gray`.
    info
        The file's :func:`probe_video`, if the caller has it already (saves opening it again).
    gray_pairs_every
        Instead of ``gray_every``: keep pairs of consecutive frames
        ``(0, 1), (n, n + 1), (2n, 2n + 1), ...`` (image motion measured over
        one frame period, every n-th frame); 1: every frame.
    gray_top
        Cut this fraction of the height off the top of the gray images (see :func:`iter_frames`).
    gray_lazy
        With ``on_gray``: hand it a zero-argument callable that makes the
        image instead of the image (see :func:`iter_frames`).
    fast_decode
        Skip the deblocking filter (see :func:`iter_frames`); frame times are
        the same either way.
    source
        An unread frame source of the file (see :func:`iter_frames`); its
        :attr:`FrameSource.info` is used when ``info`` is None.

    Returns
    -------
    FrameScan
        Times and images; ``truncated`` and ``warnings`` say whether the file is cut off.

    Raises
    ------
    InputError
        No frame could be decoded, or the file cannot be opened.
    """
    path = Path(path)
    if info is None:
        info = source.info if source is not None else probe_video(path)
    errors: list[str] = []
    every = max(1, int(gray_every))
    times: list[float] = []
    gray: dict[int, NDArray[np.uint8]] = {}
    if gray_pairs_every is not None:
        n = max(1, int(gray_pairs_every))
        want = (lambda i: i % n <= 1) if n > 1 else (lambda i: True)
    else:
        want = lambda i: i % every == 0  # noqa: E731
    if gray_lazy and on_gray is None:
        raise ValueError("gray_lazy needs on_gray")
    for fr in iter_frames(path, gray_width, want, threads, errors.append, gray_top, gray_lazy, fast_decode, source):
        times.append(fr.time_s)
        if fr.gray is not None:
            if on_gray is not None:
                on_gray(fr.index, fr.time_s, fr.gray)
            else:
                gray[fr.index] = fr.gray
        if progress is not None and len(times) % 32 == 0:
            progress(32)
    if progress is not None and len(times) % 32:
        progress(len(times) % 32)
    if not times:
        raise InputError(
            f"{path}: no video frame could be decoded",
            hint="the file is empty or damaged; re-copy it from the camera",
        )
    warnings = list(errors)
    truncated = bool(errors)
    if info.frame_count and len(times) < info.frame_count:
        truncated = True
        if not errors:
            warnings.append(
                f"{path}: only {len(times)} of the {info.frame_count} frames the file declares could be decoded; "
                "it seems cut off (kept the decoded frames)"
            )
    t = np.asarray(times, dtype=np.float64)
    # Decoders output frames in presentation order; equal or falling stamps mean a broken mux.
    if t.size > 1 and np.any(np.diff(t) <= 0):
        warnings.append(f"{path}: frame timestamps are not strictly increasing; repeated ones were kept in order")
    return FrameScan(info=info, times_s=t, gray=gray, truncated=truncated, warnings=warnings)


# --------------------------------------------------------------------------- seeking


def stream_frame_rate(stream: Any) -> Fraction | None:
    """The frame rate of a PyAV video stream as an exact fraction (average, else guessed), or None."""
    for rate in (stream.average_rate, stream.guessed_rate):
        if rate:
            return Fraction(rate)
    return None


def pts_frame_index(pts: int, start_pts: int, time_base: Fraction, fps: Fraction) -> int:
    """Frame number of a presentation timestamp in a constant-frame-rate stream.

    ``round((pts - start_pts) * time_base * fps)``, computed in exact
    fractions (no float rounding for hour-long videos).
    """
    return round((Fraction(pts) - start_pts) * Fraction(time_base) * Fraction(fps))


def seek_before_frame(container: Any, stream: Any, index: int, fps: Fraction) -> None:
    """Seek ``stream`` to the key frame at or before frame ``index`` (constant frame rate assumed).

    The next ``container.decode(stream)`` starts at that key frame (an IDR
    frame for H.264, from which decoding is exact); the caller identifies the
    frames it gets by their timestamps (:func:`pts_frame_index`) and must
    check them, since a variable frame rate or a poor index can land
    elsewhere.
    """
    start = int(stream.start_time or 0)
    tb = Fraction(stream.time_base)
    target = start + math.floor(Fraction(max(0, index)) / (Fraction(fps) * tb))
    container.seek(target, backward=True, any_frame=False, stream=stream)


# --------------------------------------------------------------------------- seekable frame source


class SeekMismatch(Exception):
    """A frame decoded after a seek is not the frame its number says (variable frame rate, bad index)."""


class FrameSource:
    """Decoding of one video's frames ``[start, stop]`` with a window of held frames.

    Frames are numbered from ``start`` (index 0 is the video's frame
    ``start``).  Frames ``[released, decoded)`` are held as PyAV frames (no
    conversion); :meth:`get` decodes forward to a frame, :meth:`release`
    forgets the frames below one.  Asking for a released frame is a bug.

    With ``start > 0`` and ``seek``, the video is entered at the key frame at
    or before ``start`` and each decoded frame is identified by its
    timestamp (constant frame rate); the frame ``start`` must also lie
    within half a frame of its ``expect_s`` time (frames.csv).  When that
    does not check out the video is decoded from its start instead
    (:attr:`seek_warning` says why); a frame later in the range that does
    not check out raises :class:`SeekMismatch` (the caller starts over
    without seeking).  ``stop`` None: to the end of the video.

    Times count from the first decoded frame, or with ``stream_origin``
    from the stream's declared start (:func:`iter_frames`, ingest's
    ``video_time_s``); ``threads`` lets FFmpeg decode with frame and slice
    threads; :attr:`info` is the file's :func:`probe_video` (read from the
    same open file); ``fast_decode`` skips H.264's in-loop deblocking filter (the
    pixels then drift from the encoder's within a group of pictures: for
    images that are only downscaled or not used, never for key frames).
    A decoding error ends the range: :attr:`error` says so and
    :attr:`error_kind` names the exception.
    """

    def __init__(
        self,
        path: Path,
        start: int = 0,
        stop: int | None = None,
        expect_s: dict[int, float] | None = None,
        seek: bool = True,
        threads: bool = True,
        stream_origin: bool = False,
        fast_decode: bool = False,
    ) -> None:
        self.path = path
        self.start = start
        self._limit = None if stop is None else max(0, stop - start + 1)
        self._expect = expect_s or {}
        self._held: dict[int, Any] = {}
        self.times: list[float] = []
        self._start: float | None = None
        self.ended = False
        self.error: str | None = None
        self.error_kind: str | None = None  # the exception that stopped decoding
        self._threads = threads
        self.stream_origin = stream_origin
        self._fast = fast_decode
        self.released = 0
        self.seeked = False
        self.seek_warning: str | None = None
        self._skip = 0
        # Set by a seek that checks out: frame numbers from timestamps.
        self._fps = Fraction(1)
        self._tb = Fraction(1)
        self._start_pts = 0
        self._next = 0
        self._open()
        if start > 0 and seek:
            reason = self._seek()
            if reason is not None:
                self.seek_warning = (
                    f"{path.name}: seeking to frame {start} did not check out ({reason}); decoded from the video's start instead"
                )
                self._container.close()
                self._open()
                self._held.clear()
                self.times.clear()
        if start > 0 and not self.seeked:
            self._skip = start

    def _open(self) -> None:
        self._container = _open(self.path)
        # Read before decoding starts, as probe_video does.
        self.info = _info_of(self.path, self._container)
        stream = self._container.streams.video[0]
        if self._threads:
            stream.thread_type = "AUTO"
        if self._fast:
            # H.264's deblocking filter is a large share of decoding and shapes edges at the scale
            # of a block; frames that are only downscaled for motion measurement do not need it.
            stream.codec_context.options = {"skip_loop_filter": "all"}
        tb = stream.time_base
        if self.stream_origin and stream.start_time is not None and tb:
            self._start = float(stream.start_time * tb)
        self._stream = stream
        self.width = int(stream.codec_context.width)
        self.height = int(stream.codec_context.height)
        self.frame_count = int(stream.frames or 0)
        self._iter = self._container.decode(stream)

    @property
    def expected_frames(self) -> int:
        """Frames the range should hold (the declared count less ``start`` when open-ended)."""
        if self._limit is not None:
            return self._limit
        return max(0, self.frame_count - self.start)

    def _seek(self) -> str | None:
        """Enter the video at frame ``start`` by a seek; None when it checked out, else why not."""
        import av

        stream = self._stream
        fps = stream_frame_rate(stream)
        if fps is None or stream.time_base is None:
            return "the stream declares no frame rate"
        if self.start not in self._expect:
            return f"frames.csv gives no video_time_s for frame {self.start}"
        self._fps, self._tb = fps, Fraction(stream.time_base)
        self._start_pts = int(stream.start_time or 0)
        back = 0
        # A demuxer's index may place the key frame found after the wanted
        # frame (B-frame delay); step back further and try again.
        for _ in range(4):
            try:
                seek_before_frame(self._container, stream, self.start - back, fps)
                self._iter = self._container.decode(stream)
                prev: int | None = None
                for frame in self._iter:
                    if frame.pts is None:
                        return "a frame without a timestamp"
                    idx = pts_frame_index(frame.pts, self._start_pts, self._tb, fps)
                    if prev is not None and idx != prev + 1:
                        return f"frame numbers from timestamps jump from {prev} to {idx}: not a constant frame rate"
                    if prev is None and idx > self.start:
                        break
                    prev = idx
                    if idx == self.start:
                        t = float((frame.pts - self._start_pts) * self._tb)
                        want = self._expect[self.start]
                        if abs(t - want) > 0.5 / float(fps):
                            return f"it is at {t:.4f} s in the video, frames.csv says {want:.4f} s"
                        self.seeked = True
                        self._next = idx
                        self._record(frame, t)
                        return None
                else:
                    return "the video ended before the frame"
            except (av.FFmpegError, EOFError, OSError) as exc:
                return f"{exc.__class__.__name__} while seeking"
            back = max(2 * back, int(round(float(fps))))
        return "every seek landed after the frame"

    def _record(self, frame: Any, t: float) -> None:
        index = len(self.times)
        self.times.append(t)
        if index >= self.released:
            self._held[index] = frame

    def _decode_one(self) -> bool:
        import av

        if self.ended:
            return False
        if self._limit is not None and len(self.times) >= self._limit:
            self.ended = True
            return False
        try:
            frame = next(self._iter)
            while self._skip > 0:
                # Sequential decoding into a range: frames before it are dropped.
                self._note_start(frame)
                self._skip -= 1
                frame = next(self._iter)
        except StopIteration:
            self.ended = True
            return False
        except (av.FFmpegError, EOFError, OSError) as exc:
            self.ended = True
            self.error_kind = exc.__class__.__name__
            self.error = f"{self.path}: decoding stopped after {self.start + len(self.times)} frames ({exc.__class__.__name__}); the file seems cut off"
            return False
        if self.seeked:
            self._next += 1
            idx = None if frame.pts is None else pts_frame_index(frame.pts, self._start_pts, self._tb, self._fps)
            if idx != self._next:
                raise SeekMismatch(f"frame {self._next} after the seek has the timestamp of frame {idx}")
            t = float((frame.pts - self._start_pts) * self._tb)
            want = self._expect.get(idx)
            if want is not None and abs(t - want) > 0.5 / float(self._fps):
                raise SeekMismatch(f"frame {idx} is at {t:.4f} s in the video, frames.csv says {want:.4f} s")
            self._record(frame, t)
            return True
        self._note_start(frame)
        assert self._start is not None
        self._record(frame, self._ts(frame) - self._start)
        return True

    @staticmethod
    def _ts(frame: Any) -> float:
        return float(frame.pts * frame.time_base) if frame.pts is not None else float(frame.time or 0.0)

    def _note_start(self, frame: Any) -> None:
        # Times count from the first decoded frame of the video (as ingest's).
        if self._start is None:
            self._start = self._ts(frame)

    def get(self, index: int) -> Any | None:
        """The PyAV frame ``index`` (None past the end)."""
        if index < self.released:
            raise RuntimeError(f"frame {index} was released")
        while len(self.times) <= index:
            if not self._decode_one():
                return None
        return self._held[index]

    def release(self, below: int) -> None:
        """Forget frames below ``below``."""
        for i in range(self.released, min(below, len(self.times))):
            self._held.pop(i, None)
        self.released = max(self.released, below)

    def drain(self) -> None:
        """Decode to the end of the range (for the frame count and times) without holding anything."""
        self.release(1 << 62)
        while self._decode_one():
            pass

    def close(self) -> None:
        self._held.clear()
        self._container.close()


def luma(frame: Any) -> NDArray[np.uint8]:
    """The full-size gray (luma) image of a PyAV frame, without a colour conversion where possible."""
    if frame.format.name in _LUMA_FIRST:
        plane = frame.planes[0]
        return np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[: frame.height, : frame.width]
    return frame.to_ndarray(format="gray")


def small_luma(frame: Any, size: tuple[int, int]) -> NDArray[np.uint8]:
    """The luma of a PyAV frame area-downscaled to ``size`` (``(width, height)``).

    libswscale scales in the frame's own pixel format (no range or colour
    conversion, so the values are the luma's, as :func:`luma` gives) and
    reads the 1080p plane about five times faster than ``cv2.resize``
    (INTER_AREA) on it; the two agree to one grey level.
    """
    w, h = size
    if frame.format.name in _LUMA_FIRST:
        small = frame.reformat(w, h, format=frame.format.name, interpolation="AREA")
        plane = small.planes[0]
        return np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[:h, :w].copy()
    return cast(NDArray[np.uint8], cv2.resize(luma(frame), size, interpolation=cv2.INTER_AREA))


def iter_bgr_frames(path: str | os.PathLike[str]) -> Iterator[tuple[float, NDArray[np.uint8]]]:
    """Decode a whole video, yielding ``(time_s, bgr_frame)`` in presentation order.

    Parameters
    ----------
    path
        The video.

    Yields
    ------
    tuple of float and ndarray
        The frame's time from the first frame (:class:`FrameSource`'s) and
        the frame as an ``(H, W, 3)`` uint8 BGR array.

    Raises
    ------
    InputError
        The file is missing, cannot be opened or has no video stream.
    """
    source = FrameSource(Path(path))
    try:
        index = 0
        while (frame := source.get(index)) is not None:
            yield source.times[index], frame.to_ndarray(format="bgr24")
            # Held frames are full-size: keep none behind the one handed out.
            source.release(index + 1)
            index += 1
    finally:
        source.close()


def video_info(path: str | os.PathLike[str]) -> dict[str, float | int]:
    """``width``, ``height``, ``fps`` (0 when not declared) and ``frames`` (declared) of a video.

    Raises
    ------
    InputError
        Missing file, not a video, or no video stream.
    """
    info = probe_video(path)
    return {
        "width": info.width,
        "height": info.height,
        "fps": info.fps if math.isfinite(info.fps) else 0.0,
        "frames": info.frame_count,
    }
