"""Speed of the keyframes stage against plain PyAV decoding of the same 1080p30 video.

Usage::

    python benchmarks/bench_keyframes.py [CAMPAIGN_DIR] [--runs 3] [--speed-kph 10] [--length-m 20]

``CAMPAIGN_DIR`` is a simulated campaign (``video.mp4`` and ``truth/camera.json``),
e.g. one made with ``railsight simulate`` or::

    simulate_campaign(OUT, campaign_spec("demo", length_m=60, speed_kph=20), overwrite=True)

A video that is not 1920x1080 is first upscaled to it (H.264, x264
``veryfast``, as io.video writes) with the lens scaled to match, so the
decoder does 1080p work.  Without a folder a short half-resolution
``test-small`` corridor is simulated and upscaled.

Decode-only runs and stage runs alternate (decode, stage, decode, stage, ...)
in one process after one warm-up decode, so that the load of a shared machine
hits both alike; the medians are printed, with the ratio of the medians
(target <= 1.5).

Then the seek figure (a chunk of a corridor run considers only its slice of
the frames): the corridor's frames repeated ``--seek-repeat`` times at
1920x1080 (a stand-in for a long recording), H.264 with an IDR frame every
``--seek-gop`` frames (x264's default is 250), and the last ``--seek-fraction``
of it decoded by the stage's frame source through a seek to the IDR before
it, and from the video's start (frames before the range dropped), alternating;
medians and their ratio.  ``--seek-only`` skips the first comparison,
``--no-seek`` the seek figure.  CPU seconds (all threads) are printed beside
the wall-clock medians: a shared machine's load disturbs them far less.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import av
import cv2
import numpy as np


def decode_only(path: Path) -> tuple[float, int, float]:
    """Seconds to decode every frame of ``path`` (FFmpeg threads, as the stage), the frame count, and the process's CPU seconds."""
    t, cpu = time.perf_counter(), time.process_time()
    n = 0
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for _ in c.decode(s):
            n += 1
    return time.perf_counter() - t, n, time.process_time() - cpu


def _video_size(path: Path) -> tuple[int, int, float]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return int(s.codec_context.width), int(s.codec_context.height), float(s.average_rate or 30)


def _as_1080p(camp: Path, work: Path) -> tuple[Path, Path]:
    """The campaign's video and lens at 1920x1080 (upscaled when the video is smaller)."""
    w, h, fps = _video_size(camp / "video.mp4")
    if (w, h) == (1920, 1080):
        return camp / "video.mp4", camp / "truth/camera.json"
    from railsight.io.video import write_video

    cam = json.loads((camp / "truth/camera.json").read_text())
    factor = 1920 / cam["width"]
    for k in ("width", "height"):
        cam[k] = round(cam[k] * factor)
    for k in ("fx", "fy"):
        cam[k] = cam[k] * factor
    cam["cx"] = (cam["cx"] + 0.5) * factor - 0.5
    cam["cy"] = (cam["cy"] + 0.5) * factor - 0.5
    (work / "camera.json").write_text(json.dumps(cam))

    def frames() -> Iterator[np.ndarray]:
        with av.open(str(camp / "video.mp4")) as c:
            for f in c.decode(video=0):
                yield cv2.resize(f.to_ndarray(format="bgr24"), (1920, 1080), interpolation=cv2.INTER_CUBIC)

    video = work / "video1080.mp4"
    write_video(video, frames(), fps=fps)
    return video, work / "camera.json"


def _long_video(camp: Path, work: Path, repeat: int, gop: int) -> Path:
    """The campaign's frames ``repeat`` times over at 1920x1080, an IDR frame every ``gop`` frames."""
    from fractions import Fraction

    with av.open(str(camp / "video.mp4")) as c:
        stream = c.streams.video[0]
        fps = Fraction(stream.average_rate or 30)
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(stream)]
    video = work / f"long_g{gop}.mp4"
    with av.open(str(video), "w") as out:
        s = out.add_stream("libx264", rate=fps, options={"crf": "18", "preset": "veryfast", "g": str(gop)})
        s.width, s.height, s.pix_fmt = 1920, 1080, "yuv420p"
        k = 0
        for _ in range(max(1, repeat)):
            for img in frames:
                vf = av.VideoFrame.from_ndarray(cv2.resize(img, (1920, 1080), interpolation=cv2.INTER_CUBIC), format="bgr24")
                vf.pts, vf.time_base = k, 1 / fps
                k += 1
                for packet in s.encode(vf):
                    out.mux(packet)
        for packet in s.encode():
            out.mux(packet)
    return video


def seek_figure(video: Path, fraction: float, runs: int) -> None:
    """Print seconds to decode the last ``fraction`` of ``video`` through a seek and from its start."""
    from railsight.io.video_reader import FrameSource

    with av.open(str(video)) as c:
        s = c.streams.video[0]
        # Presentation times from the packets (no decoding), as ingest's video_time_s.
        pts = sorted(p.pts for p in c.demux(s) if p.pts is not None)
        tb, t0 = s.time_base, s.start_time or 0
        times = [float((p - t0) * tb) for p in pts]
        fps = float(s.average_rate)
    n = len(times)
    start, stop = int(round(n * (1 - fraction))), n - 1
    expect = {i: times[i] for i in range(start, n)}

    def decode(seek: bool) -> float:
        t = time.perf_counter()
        src = FrameSource(video, start, stop, expect, seek=seek)
        try:
            if seek and not src.seeked:
                raise SystemExit(f"the seek did not check out: {src.seek_warning}")
            src.drain()
            if len(src.times) != stop - start + 1:
                raise SystemExit(f"decoded {len(src.times)} frames of the range, not {stop - start + 1}")
        finally:
            src.close()
        return time.perf_counter() - t

    decode(True)  # warm the file cache
    seeks, froms = [], []
    for _ in range(max(1, runs)):
        seeks.append(decode(True))
        froms.append(decode(False))
    t_seek, t_from = statistics.median(seeks), statistics.median(froms)
    print(f"seek figure: {video.name}, {n} frames ({n / fps:.1f} s); the last {fraction:.0%} = frames {start}..{stop}")
    print("last part through the seek, s:   " + "  ".join(f"{x:.2f}" for x in seeks) + f"   median {t_seek:.2f}")
    print("last part from the start, s:     " + "  ".join(f"{x:.2f}" for x in froms) + f"   median {t_from:.2f}")
    print(f"ratio from-start / seek (medians): {t_from / t_seek:.2f}  (about 1 / {fraction:g} expected for a long video)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("campaign", nargs="?", type=Path, help="simulated campaign folder (default: simulate a short one)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs of each (medians are reported)")
    ap.add_argument("--speed-kph", type=float, default=10.0, help="speed of the simulated corridor (no CAMPAIGN_DIR)")
    ap.add_argument("--length-m", type=float, default=20.0, help="length of the simulated corridor (no CAMPAIGN_DIR)")
    ap.add_argument("--seek-only", action="store_true", help="only the seek figure")
    ap.add_argument("--no-seek", action="store_true", help="skip the seek figure")
    ap.add_argument("--seek-repeat", type=int, default=4, help="the corridor's frames this many times over (seek figure)")
    ap.add_argument("--seek-gop", type=int, default=30, help="frames from one IDR frame to the next (seek figure)")
    ap.add_argument("--seek-fraction", type=float, default=0.2, help="the last part of the video decoded (seek figure)")
    args = ap.parse_args()
    from railsight.config import settings_for_inputs
    from railsight.pipeline import run_stage
    from railsight.project import create_project
    from railsight.stages.keyframes import STAGE

    work = Path(tempfile.mkdtemp(prefix="bench_kf_"))
    camp = args.campaign
    if camp is None:
        from railsight.sim.campaign import simulate_campaign
        from railsight.sim.presets import campaign_spec

        camp = work / "campaign"
        simulate_campaign(camp, campaign_spec("test-small", speed_kph=args.speed_kph, length_m=args.length_m, image_scale=0.5))
    if args.seek_only:
        seek_figure(_long_video(camp, work, args.seek_repeat, args.seek_gop), args.seek_fraction, args.runs)
        return
    video, camera = _as_1080p(camp, work)
    settings = settings_for_inputs(video=[video], camera=camera)
    project = create_project(work / "project", settings)
    _, frames, _ = decode_only(video)  # warm the file cache
    dec: list[float] = []
    stage: list[float] = []
    dec_cpu: list[float] = []
    stage_cpu: list[float] = []
    for _ in range(max(1, args.runs)):
        wall, _, cpu = decode_only(video)
        dec.append(wall)
        dec_cpu.append(cpu)
        t, cpu = time.perf_counter(), time.process_time()
        run_stage(STAGE, project, settings, force=True)
        stage.append(time.perf_counter() - t)
        stage_cpu.append(time.process_time() - cpu)
    info = json.loads((project.root / "keyframes/keyframes.json").read_text())
    _, _, fps = _video_size(video)
    t_dec, t_kf = statistics.median(dec), statistics.median(stage)
    print(f"video: {video} ({frames} frames, {frames / fps:.1f} s, 1920x1080 at {fps:g} fps)")
    print(f"key frames: {info['keyframes']}  overlap measurements: {info['measurements']}  median overlap: {info['overlap_median']:.3f}")
    print("decode only (PyAV), s:  " + "  ".join(f"{x:.2f}" for x in dec) + f"   median {t_dec:.2f}")
    print("keyframes stage, s:     " + "  ".join(f"{x:.2f}" for x in stage) + f"   median {t_kf:.2f}")
    print(f"ratio keyframes / decode (medians): {t_kf / t_dec:.2f}  (target <= 1.5)")
    # CPU seconds of all threads: far less disturbed by a shared machine's load than the wall clock.
    c_dec, c_kf = statistics.median(dec_cpu), statistics.median(stage_cpu)
    print(f"CPU s (all threads, medians): decode {c_dec:.2f}, keyframes {c_kf:.2f}, ratio {c_kf / c_dec:.2f}")
    print(f"load: {' '.join(Path('/proc/loadavg').read_text().split()[:3]) if Path('/proc/loadavg').is_file() else 'n/a'}")
    if not args.no_seek:
        seek_figure(_long_video(camp, work, args.seek_repeat, args.seek_gop), args.seek_fraction, args.runs)


if __name__ == "__main__":
    main()
