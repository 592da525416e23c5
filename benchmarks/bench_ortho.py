"""Speed and peak memory of the ortho stage at 1 cm GSD, on two corridor lengths.

Usage::

    python benchmarks/bench_ortho.py [--lengths 20 50] [--gsd 0.01] [--runs 1] [--work DIR] [--real]
                                     [--project DIR ...] [--baseline SRC]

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

``--project`` adds existing projects (e.g. a copy of the demo's; its ortho
folder is overwritten).  ``--baseline SRC`` runs every measurement also with
another checkout's ``src`` folder (e.g. ``git archive main src | tar -x -C
/tmp/base``), alternating the two run by run so that both see the same load,
and prints the ratios.  The machine's load average is printed as it goes.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _measure(proj: Path, gsd: float, src: str | None) -> dict:
    """One ortho run of ``proj`` in a fresh subprocess (``src``: another checkout's ``src`` on the path)."""
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = src
    out = subprocess.run([sys.executable, __file__, "--child", str(proj), "--gsd", str(gsd)],
                         capture_output=True, text=True, check=True, env=env)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def _print(label: str, runs: list[dict], gsd: float) -> None:
    med = statistics.median(r["seconds"] for r in runs)
    cpu = statistics.median(r["cpu_s"] for r in runs)
    rss = statistics.median(r["rss_mb"] for r in runs)
    corridor = runs[0]["length_m"]
    print(f"{label}: corridor {corridor:.1f} m, {runs[0]['tiles']} tiles, grid {runs[0]['px'] / 1e6:.1f} Mpx, "
          f"coverage {runs[0]['coverage']:.3f}")
    print(f"      median {med:.2f} s over {len(runs)} run(s) -> {corridor / med:.2f} m/s at {gsd:g} m GSD "
          f"(target >= 20 m/s: ratio {corridor / med / 20:.2f}); CPU {cpu:.2f} s = {corridor / cpu:.2f} m per CPU-second; "
          f"peak RSS {rss:.0f} MB")
    print(f"      timings (last run): {runs[-1]['timings']}")


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs=2, default=[20.0, 50.0])
    ap.add_argument("--gsd", type=float, default=0.01)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--work", type=Path, default=Path("/tmp/railsight_bench_ortho"))
    ap.add_argument("--real", action="store_true", help="reconstruct with the real stage instead of the truth")
    ap.add_argument("--project", type=Path, nargs="*", default=[], help="also measure these existing projects")
    ap.add_argument("--baseline", help="another checkout's src folder, measured alternately for comparison")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.gsd)
        return
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"load average before: {_load()}", flush=True)
    results: dict[float, list[dict]] = {}
    todo = [(f"{length:5.0f} m campaign", _prepare(args.work, length, args.real), length) for length in args.lengths]
    todo += [(f"project {p}", p, None) for p in args.project]
    for label, proj, length in todo:
        runs, base = [], []
        for _ in range(args.runs):
            if args.baseline:
                base.append(_measure(proj, args.gsd, args.baseline))
            runs.append(_measure(proj, args.gsd, None))
        if length is not None:
            results[length] = runs
        if args.baseline:
            _print(label + " [baseline]", base, args.gsd)
        _print(label, runs, args.gsd)
        if args.baseline:
            bw, nw = (statistics.median(r["seconds"] for r in x) for x in (base, runs))
            bc, nc = (statistics.median(r["cpu_s"] for r in x) for x in (base, runs))
            br, nr = (statistics.median(r["rss_mb"] for r in x) for x in (base, runs))
            print(f"      vs baseline: wall {bw / nw:.2f}x faster, CPU {bc / nc:.2f}x less, peak RSS {nr:.0f} / {br:.0f} MB")
        print(f"      load average: {_load()}", flush=True)
    a, b = args.lengths
    ra = statistics.median(r["rss_mb"] for r in results[a])
    rb = statistics.median(r["rss_mb"] for r in results[b])
    print(f"peak memory {b:g} m / {a:g} m: {rb:.0f} / {ra:.0f} MB = {rb / ra:.2f} (should stay near 1)")


if __name__ == "__main__":
    main()
