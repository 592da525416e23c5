"""Benchmark of the reconstruct stage: seconds per key frame, and accuracy against the truth.

Usage::

    python benchmarks/bench_reconstruct.py [PROJECT] [--preset demo] [--speed-kph 10] [--length-m 60] [--scale 1.0]
                                           [--method incremental|posed|both]

With a PROJECT that has run keyframes, only reconstruct runs (forced).
With ``--campaign DIR`` that campaign is used; without either, a campaign is simulated into a temporary folder and taken through
calibrate, ingest and keyframes first (not timed).  Prints the summary,
seconds per key frame (wall and CPU), camera-centre RMS against
truth/poses.csv, the check-point RMSE and the load; ``--method both`` runs
``incremental`` then ``posed`` on the same key frames and prints their ratio.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _prepare(root: Path, preset: str, speed: float, length: float, scale: float, campaign: Path | None = None) -> tuple[Path, Path]:
    from railsight.config import settings_for_inputs
    from railsight.errors import RailsightError
    from railsight.io.campaign import read_campaign
    from railsight.pipeline import run_stage, stage_by_name
    from railsight.project import create_project
    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec

    if campaign is None:
        campaign = root / "campaign"
        simulate_campaign(campaign, campaign_spec(preset, speed_kph=speed, length_m=length, image_scale=scale), overwrite=True)
    settings = settings_for_inputs(campaign=read_campaign(campaign))
    project = create_project(root / "project", settings, overwrite=True)
    for name in ("calibrate", "ingest", "keyframes"):
        try:
            run_stage(stage_by_name(name), project, settings)
        except RailsightError as exc:
            if name != "ingest" or "clock" not in str(exc):
                raise
            offset = json.loads((campaign / "truth/world.json").read_text())["clock_offset_s"]
            settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update={"clock_offset_s": offset})})
            project.config_path.write_text(__import__("railsight.config", fromlist=["x"]).settings_to_yaml(settings))
            run_stage(stage_by_name(name), project, settings)
    return campaign, project.root


def _centre_rms(campaign: Path, project: Path) -> float | None:
    import pycolmap

    poses = campaign / "truth/poses.csv"
    if not poses.is_file():
        return None
    out = project / "reconstruction"
    origin = np.array(json.loads((out / "georef.json").read_text())["origin"])
    frames = {r["image"]: int(r["frame"]) for r in csv.DictReader((project / "keyframes/keyframes.csv").open())}
    truth = {int(r["frame"]): np.array([float(r[k]) for k in "enh"]) for r in csv.DictReader(poses.open())}
    d = []
    for model in sorted((out / "sparse").iterdir()):
        rec = pycolmap.Reconstruction(str(model))
        d += [np.asarray(i.projection_center()) + origin - truth[frames[i.name]] for i in rec.images.values() if i.has_pose]
    return float(np.sqrt(np.mean(np.sum(np.square(d), axis=1)))) if d else None


def main() -> None:
    """Run the benchmark and print its numbers."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", nargs="?", type=Path)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--speed-kph", type=float, default=10.0)
    ap.add_argument("--length-m", type=float, default=60.0)
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--campaign", type=Path, help="an already simulated campaign to take through the stages (instead of simulating one)")
    ap.add_argument("--method", choices=("incremental", "posed", "both"), help="reconstruct.method (default: the project's)")
    args = ap.parse_args()
    from railsight.project import open_project

    if args.project is None:
        root = Path(tempfile.mkdtemp(prefix="bench_reconstruct_"))
        campaign, project_dir = _prepare(root, args.preset, args.speed_kph, args.length_m, args.scale, args.campaign)
    else:
        project_dir = args.project
        project = open_project(project_dir)
        campaign = Path(project.settings().inputs.campaign or project_dir)
    project = open_project(project_dir)
    methods = ["incremental", "posed"] if args.method == "both" else [args.method or project.settings().reconstruct.method]
    figures = {m: _run(project, campaign, m) for m in methods}
    if len(figures) == 2:
        inc, pos = figures["incremental"], figures["posed"]
        print(f"posed / incremental: wall {pos['seconds'] / inc['seconds']:.3f}, CPU {pos['cpu_s'] / inc['cpu_s']:.3f}")
        for key in ("checkpoint_rmse_m", "centre_rms_m"):
            print(f"{key}: incremental {inc[key]}  posed {pos[key]}")


def _run(project: Any, campaign: Path, method: str) -> dict[str, Any]:
    """Run reconstruct with ``method`` on the project's key frames; print and return its figures."""
    from railsight.pipeline import NullProgress
    from railsight.stages import reconstruct

    settings = project.settings()
    settings = settings.model_copy(update={"reconstruct": settings.reconstruct.model_copy(update={"method": method})})
    load = os.getloadavg()[0]
    started, cpu0 = time.perf_counter(), time.process_time()
    # The stage's own work only (no manifest bookkeeping), so the time is the stage's.
    report = reconstruct.run(project, settings, NullProgress())
    seconds, cpu = time.perf_counter() - started, time.process_time() - cpu0
    summary = json.loads((project.root / "reconstruction/summary.json").read_text())
    n = summary["total"]
    print(f"==== reconstruct.method: {method}")
    print(json.dumps({k: summary[k] for k in ("registered", "total", "points", "reprojection_px", "gcp_rmse_m", "checkpoint_rmse_m",
                                              "gnss_rmse_m", "timings") if k in summary}, indent=2))
    if "posed" in summary:
        print("posed:", json.dumps(summary["posed"]["mounting"]))
    for w in report.warnings:
        print("warning:", w)
    print(f"key frames: {n}  registered: {summary['registered']} ({100 * summary['registered'] / n:.1f} %)")
    print(f"seconds: {seconds:.1f} (CPU {cpu:.1f})  seconds per key frame: {seconds / n:.3f}")
    print(f"load: {load:.2f} before, {os.getloadavg()[0]:.2f} after, {os.cpu_count()} cores")
    print(f"check point RMSE: {summary['checkpoint_rmse_m']} m  GCP RMSE: {summary['gcp_rmse_m']} m")
    rms = _centre_rms(campaign, project.root)
    if rms is not None:
        print(f"camera centre RMS vs truth: {rms:.4f} m")
    return {"seconds": seconds, "cpu_s": cpu, "checkpoint_rmse_m": summary["checkpoint_rmse_m"], "centre_rms_m": rms}

if __name__ == "__main__":
    main()
