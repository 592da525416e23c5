"""Benchmark of the reconstruct stage: seconds per key frame, and accuracy against the truth.

Usage::

    python benchmarks/bench_reconstruct.py [PROJECT] [--preset demo] [--speed-kph 10] [--length-m 60] [--scale 1.0]

With a PROJECT that has run keyframes, only reconstruct runs (forced).
With ``--campaign DIR`` that campaign is used; without either, a campaign is simulated into a temporary folder and taken through
calibrate, ingest and keyframes first (not timed).  Prints the summary,
seconds per key frame, camera-centre RMS against truth/poses.csv and the
check-point RMSE.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import time
from pathlib import Path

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
    args = ap.parse_args()
    from railsight.pipeline import NullProgress
    from railsight.project import open_project
    from railsight.stages import reconstruct

    if args.project is None:
        root = Path(tempfile.mkdtemp(prefix="bench_reconstruct_"))
        campaign, project_dir = _prepare(root, args.preset, args.speed_kph, args.length_m, args.scale, args.campaign)
    else:
        project_dir = args.project
        project = open_project(project_dir)
        campaign = Path(project.settings().inputs.campaign or project_dir)
    project = open_project(project_dir)
    started = time.perf_counter()
    # The stage's own work only (no manifest bookkeeping), so the time is the stage's.
    report = reconstruct.run(project, project.settings(), NullProgress())
    seconds = time.perf_counter() - started
    summary = json.loads((project.root / "reconstruction/summary.json").read_text())
    n = summary["total"]
    print(json.dumps(summary, indent=2))
    for w in report.warnings:
        print("warning:", w)
    print(f"key frames: {n}  registered: {summary['registered']} ({100 * summary['registered'] / n:.1f} %)")
    print(f"seconds: {seconds:.1f}  seconds per key frame: {seconds / n:.3f}")
    print(f"check point RMSE: {summary['checkpoint_rmse_m']} m  GCP RMSE: {summary['gcp_rmse_m']} m")
    rms = _centre_rms(campaign, project.root)
    if rms is not None:
        print(f"camera centre RMS vs truth: {rms:.4f} m")


if __name__ == "__main__":
    main()
