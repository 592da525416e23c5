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


def decode_only(path: Path) -> tuple[float, int]:
    """Seconds to decode every frame of ``path`` (FFmpeg threads, as the stage), and the frame count."""
    t = time.perf_counter()
    n = 0
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for _ in c.decode(s):
            n += 1
    return time.perf_counter() - t, n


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("campaign", nargs="?", type=Path, help="simulated campaign folder (default: simulate a short one)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs of each (medians are reported)")
    ap.add_argument("--speed-kph", type=float, default=10.0, help="speed of the simulated corridor (no CAMPAIGN_DIR)")
    ap.add_argument("--length-m", type=float, default=20.0, help="length of the simulated corridor (no CAMPAIGN_DIR)")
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
    video, camera = _as_1080p(camp, work)
    settings = settings_for_inputs(video=[video], camera=camera)
    project = create_project(work / "project", settings)
    _, frames = decode_only(video)  # warm the file cache
    dec: list[float] = []
    stage: list[float] = []
    for _ in range(max(1, args.runs)):
        dec.append(decode_only(video)[0])
        t = time.perf_counter()
        run_stage(STAGE, project, settings, force=True)
        stage.append(time.perf_counter() - t)
    info = json.loads((project.root / "keyframes/keyframes.json").read_text())
    _, _, fps = _video_size(video)
    t_dec, t_kf = statistics.median(dec), statistics.median(stage)
    print(f"video: {video} ({frames} frames, {frames / fps:.1f} s, 1920x1080 at {fps:g} fps)")
    print(f"key frames: {info['keyframes']}  overlap measurements: {info['measurements']}  median overlap: {info['overlap_median']:.3f}")
    print("decode only (PyAV), s:  " + "  ".join(f"{x:.2f}" for x in dec) + f"   median {t_dec:.2f}")
    print("keyframes stage, s:     " + "  ".join(f"{x:.2f}" for x in stage) + f"   median {t_kf:.2f}")
    print(f"ratio keyframes / decode (medians): {t_kf / t_dec:.2f}  (target <= 1.5)")


if __name__ == "__main__":
    main()
