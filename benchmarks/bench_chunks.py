"""Benchmark of chunked runs (issue 9): speed-up of 2 local Dask workers over 1, and cost per km as the corridor grows.

Usage::

    python benchmarks/bench_chunks.py [--lengths 60 100] [--workers 1 2] [--chunk-m 20] [--overlap-m 8] [--keep DIR]

For each corridor length a ``test-recon`` campaign (10 km/h, half
resolution) is simulated and calibrated and ingested once (not timed); then
``railsight run --scheduler local --workers N`` maps it in chunks of
``--chunk-m`` from the ingested state, once per worker count, each in its
own copy.  Printed per run: wall time of the whole run, of the chunks stage,
the number of chunks, seconds per km of corridor and per chunk; then the
speed-up of each worker count over the first, and the cost per km of each
length relative to the shortest (flat = 1.0).  The rail and check-point
RMSE against the truth show that every run mapped the corridor.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _railsight(*args: str) -> subprocess.CompletedProcess[str]:
    res = subprocess.run([sys.executable, "-m", "railsight", *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"railsight {' '.join(args)} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
    return res


def _ingested(root: Path, length_m: float, chunk_m: float, overlap_m: float) -> tuple[Path, float]:
    camp = root / f"campaign_{length_m:g}"
    project = root / f"ingested_{length_m:g}"
    if not camp.is_dir():
        _railsight("simulate", str(camp), "--preset", "test-recon", "--length-m", f"{length_m:g}")
    if not project.is_dir():
        _railsight("init", str(project), "--campaign", str(camp))
        from railsight.config import Settings, load_settings, settings_to_yaml

        data = load_settings(project / "railsight.yaml").model_dump(mode="json")
        data["chunks"].update(length_m=chunk_m, overlap_m=overlap_m)
        (project / "railsight.yaml").write_text(settings_to_yaml(Settings.model_validate(data)), encoding="utf-8")
        _railsight("run", str(project), "--until", "ingest")
    # The corridor mapped: the camera path of frames.csv.
    import csv
    import math

    pts = []
    with (project / "ingest/frames.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            if row["e"] and row["n"]:
                pts.append((float(row["e"]), float(row["n"])))
    km = sum(math.dist(a, b) for a, b in zip(pts, pts[1:])) / 1000.0
    return project, km


def _run(ingested: Path, target: Path, workers: int) -> dict[str, float]:
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(ingested, target)
    t0 = time.perf_counter()
    _railsight("run", str(target), "--scheduler", "local", "--workers", str(workers))
    wall = time.perf_counter() - t0
    stages = json.loads((target / "manifest.json").read_text())["stages"]
    summary = json.loads((target / "chunks/summary.json").read_text())
    metrics = json.loads((target / "evaluate/metrics.json").read_text())
    return {
        "wall_s": wall,
        "chunks_s": stages["chunks"]["seconds"],
        "merge_s": sum(stages[s]["seconds"] for s in ("reconstruct", "ortho", "detect")),
        "chunks": summary["mapped"],
        "rail_rmse_m": metrics.get("rail_rmse_m") or float("nan"),
        "checkpoint_rmse_m": metrics.get("checkpoint_rmse_m") or float("nan"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[60.0, 100.0], help="corridor lengths (m)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local worker counts to compare")
    ap.add_argument("--chunk-m", type=float, default=20.0, help="chunks.length_m")
    ap.add_argument("--overlap-m", type=float, default=8.0, help="chunks.overlap_m")
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (campaigns are reused)")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_chunks_"))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for length in args.lengths:
        ingested, km = _ingested(root, length, args.chunk_m, args.overlap_m)
        for workers in args.workers:
            r = _run(ingested, root / f"run_{length:g}_{workers}", workers)
            r.update(length_m=length, km=km, workers=workers)
            rows.append(r)
            print(
                f"{length:5.0f} m  {workers} worker(s): {r['chunks']:.0f} chunks, run {r['wall_s']:6.1f} s, chunks stage {r['chunks_s']:6.1f} s "
                f"({r['chunks_s'] / max(r['chunks'], 1):5.1f} s/chunk, {r['chunks_s'] / km:7.0f} s/km), merge {r['merge_s']:5.1f} s; "
                f"rail RMSE {r['rail_rmse_m'] * 1000:.1f} mm, check points {r['checkpoint_rmse_m'] * 1000:.1f} mm",
                flush=True,
            )
    print("\nspeed-up over", args.workers[0], "worker(s), chunks stage (whole run):")
    for length in args.lengths:
        base = next(r for r in rows if r["length_m"] == length and r["workers"] == args.workers[0])
        for r in rows:
            if r["length_m"] == length and r["workers"] != args.workers[0]:
                print(f"  {length:5.0f} m, {r['workers']} workers: {base['chunks_s'] / r['chunks_s']:.2f}x ({base['wall_s'] / r['wall_s']:.2f}x)")
    print("\ncost per km relative to the shortest corridor (flat = 1.00), whole run:")
    for workers in args.workers:
        mine = [r for r in rows if r["workers"] == workers]
        base = mine[0]["wall_s"] / mine[0]["km"]
        runs = (f"{r['length_m']:.0f} m {r['wall_s'] / r['km'] / base:.2f} ({r['wall_s'] / r['km']:.0f} s/km)" for r in mine)
        print("  " + f"{workers} worker(s): " + ", ".join(runs))
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
