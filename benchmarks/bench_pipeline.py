"""Where the pipeline's time goes, and how it compares with the video's duration (goal: faster than real time).

Usage::

    python benchmarks/bench_pipeline.py [PROJECT] [--campaign DIR] [--work DIR] [--method incremental|posed]

With ``PROJECT`` (a project that has run, e.g. ``demo/project`` after ``make
demo``) the figures are read from its ``manifest.json``.  Without it, the
demo campaign is simulated (or ``--campaign DIR`` is used), a project is
made and every stage runs (the registered ones, then evaluate and report),
and that run's manifest is read.

Printed: each stage's seconds and share of the pipeline, the video's
duration (from ingest's frame times, else the key frames'), the ratio
pipeline time / video duration (< 1: faster than real time) and the
simulation's time for comparison, and the machine's load (1-minute load
average before and after; this machine has ``os.cpu_count()`` cores).
``--method`` sets ``reconstruct.method`` of the project it makes.  Times
are one run's on a shared machine: noisy; rerun for a median.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time
from pathlib import Path


def video_duration(project: Path) -> float | None:
    """Seconds of video in the project (frame times of ingest, else of the key frames)."""
    for rel in ("ingest/frames.csv", "keyframes/keyframes.csv"):
        p = project / rel
        if p.is_file():
            with p.open(newline="") as fh:
                t = [float(r["video_time_s"]) for r in csv.DictReader(fh) if r.get("video_time_s")]
            if len(t) > 1:
                # The last frame lasts one frame period too.
                return max(t) - min(t) + (max(t) - min(t)) / (len(t) - 1)
    return None


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.2f} (1 min) {five:.2f} (5 min) on {os.cpu_count()} cores"


def report(project: Path, simulate_s: float | None = None, load_before: str | None = None) -> dict[str, float | None]:
    """Print the stage shares and the real-time ratio of a project's last run; return the figures."""
    manifest = json.loads((project / "manifest.json").read_text())
    stages = {n: r for n, r in manifest["stages"].items() if r["status"] == "done"}
    total = sum(r["seconds"] for r in stages.values())
    duration = video_duration(project)
    print(f"project {project}")
    print(f"{'stage':<12} {'seconds':>9} {'share':>7} {'x video':>8}")
    for name, rec in stages.items():
        share = rec["seconds"] / total if total else 0.0
        rt = f"{rec['seconds'] / duration:8.2f}" if duration else "       -"
        print(f"{name:<12} {rec['seconds']:9.2f} {share:7.1%} {rt}")
    print(f"{'pipeline':<12} {total:9.2f} {1:7.0%}")
    ratio = total / duration if duration else None
    if duration:
        print(f"video duration {duration:.2f} s; pipeline / video = {ratio:.2f} ({'faster' if ratio < 1 else 'slower'} than real time; goal < 1)")
    without = total - stages.get("calibrate", {}).get("seconds", 0.0)
    if duration and "calibrate" in stages:
        print(f"pipeline without calibrate (once per camera): {without:.2f} s = {without / duration:.2f} x video (goal <= 3)")
    if simulate_s is not None:
        print(f"simulation of the campaign (not part of the pipeline): {simulate_s:.1f} s")
    print(f"reconstruct.method: {_method(project)}")
    if load_before is not None:
        print(f"before the run: {load_before}")
    print(f"now: {_load()}")
    missing = [s for s in ("calibrate", "ingest", "keyframes", "reconstruct", "ortho", "detect", "evaluate", "report") if s not in stages]
    if missing:
        print(f"stages not in this run (not registered, not applicable or failed): {', '.join(missing)}")
    return {"pipeline_s": total, "video_s": duration, "ratio": ratio}


def _method(project: Path) -> str:
    try:
        summary = json.loads((project / "reconstruction/summary.json").read_text())
    except (OSError, ValueError):
        return "-"
    return str(summary.get("method", "incremental"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("project", nargs="?", type=Path, help="a project that has run (else the demo is simulated and run)")
    parser.add_argument("--campaign", type=Path, help="use this campaign instead of simulating the demo")
    parser.add_argument("--work", type=Path, help="folder for the simulated campaign and the project (default: a temporary one)")
    parser.add_argument("--method", choices=("incremental", "posed"), help="reconstruct.method of the project made (default: the setting's default)")
    args = parser.parse_args()
    if args.project is not None:
        report(args.project)
        return

    from railsight.config import settings_for_inputs
    from railsight.io.campaign import read_campaign
    from railsight.project import create_project
    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec
    from railsight.study import run_everything

    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        simulate_s = None
        campaign = args.campaign
        if campaign is None:
            campaign = work / "campaign"
            t = time.perf_counter()
            simulate_campaign(campaign, campaign_spec("demo"), overwrite=True)
            simulate_s = time.perf_counter() - t
        settings = settings_for_inputs(campaign=read_campaign(campaign))
        if args.method:
            settings = settings.model_copy(update={"reconstruct": settings.reconstruct.model_copy(update={"method": args.method})})
        project = create_project(work / "project", settings, overwrite=True)
        before = _load()
        run_everything(project, force=True)
        report(project.root, simulate_s, before)


if __name__ == "__main__":
    main()
