"""Speed of the synthetic-frame renderer at 1080p (and with H.264 encoding).

Run: ``.venv/bin/python benchmarks/bench_render.py [--frames N] [--workers W]``.
Prints seconds per frame and frames per second for: the sharp render, the full
render (motion blur + noise), the full render piped into ``write_video``, and
the same with a process pool.  The machine's load is printed too: on a shared
machine the numbers scale with the CPU actually available.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from railsight.core.lens import PAPER_HERO5
from railsight.io.video import write_video
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.motion import Motion, MotionSpec
from railsight.sim.render import Renderer, RenderSettings, render_sequence
from railsight.sim.world import GaugeDefect, World, WorldSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--speed-kph", type=float, default=40.0)
    args = ap.parse_args()
    world = World(WorldSpec(alignment=AlignmentSpec(length_m=800.0, radius_m=300.0),
                            gauge_defects=(GaugeDefect(chainage_m=200.0),)))
    motion = Motion(world.alignment, MotionSpec(speed_kph=args.speed_kph))
    t0_s = 14.0  # on the transition into the curve: the general (slowest) case
    times = [t0_s + i / 30.0 for i in range(args.frames)]
    traj = motion.trajectory(times)
    poses = list(zip(traj.center, traj.rotation))
    print(f"load average: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; {args.frames} frames 1920x1080")

    t = time.perf_counter()
    rend = Renderer(world, PAPER_HERO5, RenderSettings())
    print(f"renderer set-up: {time.perf_counter() - t:.2f} s ({len(rend.pix)} rays in the field stop)")

    t = time.perf_counter()
    cpu = time.process_time()
    for c, r in poses:
        rend.render(c, r, blur=False, noise=False)
    sharp = (time.perf_counter() - t) / args.frames
    cpu = (time.process_time() - cpu) / args.frames
    print(f"sharp render:           {sharp:.3f} s/frame  {1 / sharp:6.2f} fps  (CPU {cpu:.3f} s/frame, all threads)")

    t = time.perf_counter()
    for i, (c, r) in enumerate(poses):
        rend.render(c, r, frame_index=i, pose_fn=motion.pose_at, time_s=times[i])
    full = (time.perf_counter() - t) / args.frames
    print(f"blur + noise:           {full:.3f} s/frame  {1 / full:6.2f} fps")

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mp4"

        def frames_one():
            for i, (c, r) in enumerate(poses):
                yield rend.render(c, r, frame_index=i, pose_fn=motion.pose_at, time_s=times[i])

        t = time.perf_counter()
        write_video(out, frames_one(), fps=30, crf=18)
        enc = (time.perf_counter() - t) / args.frames
        print(f"render + H.264 encode:  {enc:.3f} s/frame  {1 / enc:6.2f} fps  ({out.stat().st_size / args.frames / 1e3:.0f} kB/frame)")

        if args.workers > 1:
            t = time.perf_counter()
            seq = render_sequence(world, poses, PAPER_HERO5, RenderSettings(), times=times,
                                  pose_fn=motion.pose_at, workers=args.workers)
            write_video(out, seq, fps=30, crf=18)
            pool = (time.perf_counter() - t) / args.frames
            print(f"{args.workers} workers + encode:    {pool:.3f} s/frame  {1 / pool:6.2f} fps  (incl. worker set-up)")


if __name__ == "__main__":
    main()
