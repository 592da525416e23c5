"""Speed of ``ingest`` against PyAV decoding alone, on a synthetic 1080p30 video.

The issue's target: ingest (decode, frame times, image motion for the clock
synchronisation, GNSS, positions, outputs) within 1.2 × the time PyAV alone
needs to decode the same video.  The synthetic video is a textured ground
scrolling at a varying speed with RTK GNSS of the same motion, so ingest takes
its most expensive path (speed correlation, which needs the gray frames).

Usage::

    python benchmarks/bench_ingest.py [--seconds 10] [--workdir DIR] [--repeat 2]

Prints the decode time, the ingest time and their ratio (wall clock: the
target), then the same for the process's CPU time (all threads), which a
shared machine's load disturbs far less than the wall clock.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

from railsight.config import settings_for_inputs
from railsight.io.nmea import write_nmea
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import create_project
from railsight.sim.gnss import simulate_gnss

FPS = 30
W, H = 1920, 1080
PX_PER_M = 40.0
T0 = 1_700_000_000.0 + 2.345
CRS = "EPSG:32636"


def distance(t: np.ndarray) -> np.ndarray:
    """Distance travelled (m) for a speed 5 + 0.25 t + sin(2πt/7) m/s (not periodic: one best lag)."""
    return 5.0 * t + 0.125 * t * t + 7.0 / (2 * np.pi) * (1 - np.cos(2 * np.pi * t / 7.0))


def make_inputs(root: Path, seconds: float) -> tuple[Path, Path]:
    """Write the 1080p30 video and its NMEA log (once; reused when present)."""
    video, nmea = root / "bench1080.mp4", root / "bench1080.nmea"
    n = int(seconds * FPS)
    if not video.is_file():
        rng = np.random.default_rng(0)
        span = int(PX_PER_M * distance(np.array([n / FPS]))[0]) + H + 4
        small = (rng.random((span // 4 + 1, W // 4)) * 255).astype(np.uint8)
        tex = cv2.resize(small, (W, span + 4), interpolation=cv2.INTER_CUBIC)
        with av.open(str(video), "w") as c:
            s = c.add_stream("libx264", rate=FPS, options={"preset": "veryfast", "crf": "23"})
            s.width, s.height, s.pix_fmt = W, H, "yuv420p"
            for i in range(n):
                y = int(PX_PER_M * distance(np.array([i / FPS]))[0])
                top = span - H - y
                gray = tex[top : top + H]
                frame = av.VideoFrame.from_ndarray(np.dstack([gray] * 3), format="rgb24")
                for p in s.encode(frame):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)
    if not nmea.is_file():
        tt = np.arange(-5.0, seconds + 5.0, 0.01)
        s = distance(tt)
        fixes = simulate_gnss((tt + T0, 500_000.0 + s * 0.6, 3_500_000.0 + s * 0.8, 100.0 + 0 * s), CRS)
        write_nmea(nmea, fixes)
    return video, nmea


def decode_only(video: Path) -> tuple[float, float]:
    """Seconds PyAV needs to decode every frame (threaded, as ingest does): wall clock and process CPU."""
    start, cpu = time.perf_counter(), time.process_time()
    with av.open(str(video)) as c:
        stream = c.streams.video[0]
        stream.thread_type = "AUTO"
        for _ in c.decode(stream):
            pass
    return time.perf_counter() - start, time.process_time() - cpu


def ingest_once(root: Path, video: Path, nmea: Path) -> tuple[float, dict, float]:
    # The synthetic GNSS track is the camera's own path: the lever arm is zero, and said so
    # (ingest refuses to guess one for a log without GCPs).
    settings = settings_for_inputs(video=[video], gnss=[nmea], crs=CRS).with_overrides(
        {"inputs.lever_arm_m.forward": 0.0, "inputs.lever_arm_m.right": 0.0, "inputs.lever_arm_m.up": 0.0}, source="bench_ingest"
    )
    project = create_project(root / "project", settings, overwrite=True)
    start, cpu = time.perf_counter(), time.process_time()
    run_stage(stage_by_name("ingest"), project, project.settings(), force=True)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    return seconds, project.manifest().get("ingest").summary, cpu  # type: ignore[union-attr]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the synthetic video")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the inputs here (default: a temp folder)")
    parser.add_argument("--repeat", type=int, default=3, help="median of N runs of each")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        video, nmea = make_inputs(root, args.seconds)
        ingest_once(root, video, nmea)  # warm up: imports, page cache
        decodes, runs = [], []
        for _ in range(args.repeat):  # interleaved, so that a busy machine hurts both alike
            decodes.append(decode_only(video))
            runs.append(ingest_once(root, video, nmea))
        # Medians: the machine is shared and noisy; interleaving makes both sides suffer alike.
        decode = float(np.median([d[0] for d in decodes]))
        ingest = float(np.median([r[0] for r in runs]))
        decode_cpu = float(np.median([d[1] for d in decodes]))
        ingest_cpu = float(np.median([r[2] for r in runs]))
        summary = runs[0][1]
    frames = summary["frames"]
    err_ms = (summary["clock_offset_s"] - T0) * 1000
    print(f"video: {frames} frames 1920x1080 @ {FPS} fps")
    print(f"PyAV decode alone: {decode:.2f} s ({frames / decode:.0f} fps)")
    print(f"ingest:            {ingest:.2f} s ({frames / ingest:.0f} fps), clock offset error {err_ms:+.1f} ms "
          f"(sigma {summary['clock_sigma_s'] * 1000:.1f} ms)")
    print(f"ratio ingest / decode: {ingest / decode:.3f} (target <= 1.2)")
    print(f"CPU s (all threads): decode {decode_cpu:.2f}, ingest {ingest_cpu:.2f}, ratio {ingest_cpu / decode_cpu:.3f}")
    load = Path("/proc/loadavg")
    print(f"load: {' '.join(load.read_text().split()[:3]) if load.is_file() else 'n/a'}")


if __name__ == "__main__":
    main()
