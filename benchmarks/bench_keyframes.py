"""Speed of the keyframes stage against plain PyAV decoding of the same 1080p30 video.

Usage: ``python benchmarks/bench_keyframes.py [CAMPAIGN_DIR] [--speed-kph 10]``

Without a campaign folder it simulates a short half-resolution ``test-small``
corridor; its video is upscaled to 1920x1080 (H.264, x264 ``veryfast``, as
io.video writes) with the lens scaled to match, so the decoder does 1080p work.
Prints the decode-only time, the stage's time and their ratio (target <= 1.5).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import av
import cv2


def decode_only(path: Path) -> float:
    t = time.perf_counter()
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for _ in c.decode(s):
            pass
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("campaign", nargs="?", type=Path)
    ap.add_argument("--speed-kph", type=float, default=10.0)
    ap.add_argument("--length-m", type=float, default=20.0)
    args = ap.parse_args()
    from railsight.config import settings_for_inputs
    from railsight.io.video import write_video
    from railsight.pipeline import run_stage, stage_by_name
    from railsight.project import create_project

    work = Path(tempfile.mkdtemp(prefix="bench_kf_"))
    camp = args.campaign
    if camp is None:
        from railsight.sim.campaign import simulate_campaign
        from railsight.sim.presets import campaign_spec

        camp = work / "campaign"
        simulate_campaign(camp, campaign_spec("test-small", speed_kph=args.speed_kph, length_m=args.length_m, image_scale=0.5))
    cam = json.loads((camp / "truth/camera.json").read_text())
    factor = 1920 / cam["width"]
    for k in ("width", "height", "fx", "fy"):
        cam[k] = round(cam[k] * factor) if k in ("width", "height") else cam[k] * factor
    cam["cx"] = (cam["cx"] + 0.5) * factor - 0.5
    cam["cy"] = (cam["cy"] + 0.5) * factor - 0.5
    (work / "camera.json").write_text(json.dumps(cam))
    video = work / "video1080.mp4"

    def frames():
        with av.open(str(camp / "video.mp4")) as c:
            for f in c.decode(video=0):
                yield cv2.resize(f.to_ndarray(format="bgr24"), (1920, 1080), interpolation=cv2.INTER_CUBIC)

    n = write_video(video, frames(), fps=30.0)
    settings = settings_for_inputs(video=[video], camera=work / "camera.json")
    project = create_project(work / "project", settings)
    decode_only(video)  # warm the file cache
    t_dec = min(decode_only(video) for _ in range(2))
    t = time.perf_counter()
    report = run_stage(stage_by_name("keyframes"), project, settings, force=True)
    t_kf = time.perf_counter() - t
    rows = (project.root / "keyframes/keyframes.csv").read_text().count("\n") - 1
    print(f"video: {n} frames 1920x1080 ({args.speed_kph:g} km/h), {rows} key frames")
    print(f"decode only (PyAV): {t_dec:.2f} s   keyframes stage: {t_kf:.2f} s")
    print(f"ratio keyframes / decode: {t_kf / t_dec:.2f}  (target <= 1.5)")


if __name__ == "__main__":
    main()
