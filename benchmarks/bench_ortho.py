"""Speed and peak memory of the ortho stage at 1 cm GSD, on two corridor lengths.

Usage::

    python benchmarks/bench_ortho.py [--lengths 20 50] [--gsd 0.01] [--runs 1] [--work DIR] [--real]

For each length a ``test-small``-like campaign (half-resolution video,
20 km/h, straight) is simulated, ingested and key-framed once (cached in
``--work``), and given a reconstruction made from the simulator's truth
(:mod:`railsight.sim.truth_model`; ``--real`` runs the reconstruct stage
instead, about 2 s per key frame).  Each ortho run is a fresh subprocess so
that its peak resident memory (``getrusage`` max RSS) is its own.  Printed:
metres of corridor per second (target >= 20 m/s) of wall time and of CPU time
(on a shared machine the CPU figure is the steadier one), the stage's own timing
split, and the peak memory of each length with the ratio long/short (the
memory should not grow with the corridor: ratio near 1).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _child(project_dir: str, gsd: float) -> None:
    from railsight.pipeline import NullProgress
    from railsight.project import open_project
    from railsight.stages import ortho

    project = open_project(project_dir)
    settings = project.settings().with_overrides({"ortho.gsd_m": gsd})
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t = time.perf_counter()
    result = ortho.run(project, settings, NullProgress())
    seconds = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
    report = json.loads((project.stage_dir("ortho") / "ortho.json").read_text())
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"seconds": seconds, "cpu_s": cpu, "length_m": result.summary["corridor_length_m"], "rss_mb": rss_mb,
                      "timings": report["timings"], "tiles": report["tiles"], "coverage": report["coverage"],
                      "px": report["width_px"] * report["height_px"]}))


def _prepare(work: Path, length: float, real: bool) -> Path:
    from railsight.config import settings_for_inputs
    from railsight.io.campaign import read_campaign
    from railsight.pipeline import run_stage, stage_by_name
    from railsight.project import create_project, open_project
    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec
    from railsight.sim.truth_model import write_truth_reconstruction

    camp = work / f"campaign_{length:g}"
    proj_dir = work / f"project_{length:g}{'_real' if real else ''}"
    if not (camp / "campaign.json").is_file():
        print(f"simulating {length:g} m ...", flush=True)
        simulate_campaign(camp, campaign_spec("test-small", length_m=length), overwrite=True)
    if (proj_dir / "reconstruction" / "georef.json").is_file():
        return proj_dir
    settings = settings_for_inputs(campaign=read_campaign(camp), camera=camp / "truth" / "camera.json")
    project = create_project(proj_dir, settings, overwrite=True)
    for name in ("ingest", "keyframes"):
        run_stage(stage_by_name(name), project, settings)
    if real:
        from railsight.stages import reconstruct

        run_stage(reconstruct.STAGE, project, settings)
    else:
        write_truth_reconstruction(camp, open_project(proj_dir))
    return proj_dir


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs=2, default=[20.0, 50.0])
    ap.add_argument("--gsd", type=float, default=0.01)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--work", type=Path, default=Path("/tmp/railsight_bench_ortho"))
    ap.add_argument("--real", action="store_true", help="reconstruct with the real stage instead of the truth")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.gsd)
        return
    args.work.mkdir(parents=True, exist_ok=True)
    results = {}
    for length in args.lengths:
        proj = _prepare(args.work, length, args.real)
        runs = []
        for _ in range(args.runs):
            out = subprocess.run([sys.executable, __file__, "--child", str(proj), "--gsd", str(args.gsd)],
                                 capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        results[length] = runs
        med = statistics.median(r["seconds"] for r in runs)
        cpu = statistics.median(r["cpu_s"] for r in runs)
        rss = statistics.median(r["rss_mb"] for r in runs)
        corridor = runs[0]["length_m"]
        print(f"{length:5.0f} m campaign: corridor {corridor:.1f} m, {runs[0]['tiles']} tiles, grid {runs[0]['px'] / 1e6:.1f} Mpx, "
              f"coverage {runs[0]['coverage']:.3f}")
        print(f"      median {med:.2f} s over {len(runs)} run(s) -> {corridor / med:.2f} m/s at {args.gsd:g} m GSD "
              f"(target >= 20 m/s: ratio {corridor / med / 20:.2f}); CPU {cpu:.2f} s = {corridor / cpu:.2f} m per CPU-second; "
              f"peak RSS {rss:.0f} MB")
        print(f"      timings (last run): {runs[-1]['timings']}")
    a, b = args.lengths
    ra = statistics.median(r["rss_mb"] for r in results[a])
    rb = statistics.median(r["rss_mb"] for r in results[b])
    print(f"peak memory {b:g} m / {a:g} m: {rb:.0f} / {ra:.0f} MB = {rb / ra:.2f} (should stay near 1)")


if __name__ == "__main__":
    main()
