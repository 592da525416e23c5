"""Speed, memory and accuracy of the detect stage on simulated true orthophotos; the paper's plain chain beside ours.

Usage::

    python benchmarks/bench_detect.py [--lengths 250 500] [--cache DIR] [--skip-speed] [--skip-accuracy]

Speed: a straight single-track corridor at 1 cm GSD (rendered once into
``--cache``, along the image's x axis so the raster is the corridor), run
through :func:`railsight.stages.detect.detect_rails` in a fresh process per
length; prints wall time, CPU time (the process and its block workers), km of
track per minute of wall time and per CPU minute, and the peak resident
memory of the process (blocks run in threads).  The target is >= 5 km/min
on this (2-core, shared) machine; the machine's load average is printed with
each figure, since other work on it slows the wall time.  Memory is bounded
by tiling: the peak should hardly grow with the length (GDAL's tile cache is
capped at 128 MB here; by default it may take 5 % of the RAM).

Accuracy: the test suite's four scenarios (straight, R = 300 m curve, two
tracks with a cable trough and a +20 mm widening, 2 cm noisy; bearings off
the image axes), scored against the simulator's truth for ``method:
railsight`` and ``method: paper`` (the plain chain: one Hough per block at
full resolution, no windows along the track, no chaining, no sub-pixel
edges).  Prints rail centre-line RMSE, gauge RMSE, completeness and the
longest false rail line side by side, and how far ahead we are.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

CRS = "EPSG:32636"


def _corridor(cache: Path, length_m: float) -> Path:
    from railsight.sim.alignment import AlignmentSpec
    from railsight.sim.ortho import OrthoSpec, write_ortho
    from railsight.sim.world import World, WorldSpec

    path = cache / f"straight_{int(length_m)}m_1cm.tif"
    if not path.exists():
        world = World(WorldSpec(alignment=AlignmentSpec(length_m=length_m + 100.0, radius_m=None, azimuth_deg=90.0)))
        t = time.perf_counter()
        write_ortho(path, world, OrthoSpec(50.0, 50.0 + length_m, gsd_m=0.01), CRS)
        print(f"  rendered {length_m:.0f} m corridor in {time.perf_counter() - t:.0f} s -> {path}", flush=True)
    return path


def _run_speed(path: str, queue: Any) -> None:
    """In a fresh process: detect on ``path``, report times and peak memory."""
    import sklearn.linear_model  # noqa: F401  # import cost is not detection

    from railsight.config import DetectSettings
    from railsight.io.geotiff import OrthoReader
    from railsight.stages.detect import detect_rails

    wall = time.perf_counter()
    cpu = time.process_time()
    with OrthoReader(path) as reader:
        res = detect_rails(reader, DetectSettings(), 100.0)
        size = (reader.info.width, reader.info.height)
    wall = time.perf_counter() - wall
    cpu = time.process_time() - cpu
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    me = resource.getrusage(resource.RUSAGE_SELF)
    queue.put({
        "wall_s": wall, "cpu_s": cpu + kids.ru_utime + kids.ru_stime, "rss_mb": me.ru_maxrss / 1024.0,
        "worker_rss_mb": kids.ru_maxrss / 1024.0, "tracks": len(res.tracks), "size": size,
        "length_m": float(sum(t.chainage_m[-1] - t.chainage_m[0] for t in res.tracks)),
        "workers": res.info.get("workers"), "timings": res.timings,
    })


def speed(lengths: list[float], cache: Path) -> None:
    # GDAL keeps decoded tiles in a cache of up to 5 % of the RAM by default, which the
    # peak RSS would show as growth with the length; bound it to see the tiling's own bound.
    os.environ.setdefault("GDAL_CACHEMAX", "128")
    print(f"== speed and memory (1 cm GSD, single straight track; GDAL_CACHEMAX={os.environ['GDAL_CACHEMAX']} MB)")
    ctx = multiprocessing.get_context("spawn")  # a clean process per run: honest peak memory
    for length in lengths:
        path = _corridor(cache, length)
        q = ctx.Queue()
        p = ctx.Process(target=_run_speed, args=(str(path), q))
        load = os.getloadavg()[0]
        p.start()
        r = q.get()
        p.join()
        km = length / 1000.0
        print(
            f"  {length:6.0f} m ({r['size'][0]}x{r['size'][1]} px, {r['workers']} workers, load {load:.1f}): "
            f"wall {r['wall_s']:6.1f} s = {km / (r['wall_s'] / 60):5.2f} km/min; "
            f"CPU {r['cpu_s']:6.1f} s = {km / (r['cpu_s'] / 60):5.2f} km per CPU-min "
            f"(target >= 5 km/min: wall ratio {km / (r['wall_s'] / 60) / 5:.2f}); "
            f"peak RSS {r['rss_mb']:.0f} MB; "
            f"found {r['length_m']:.0f} m in {r['tracks']} track(s)",
            flush=True,
        )


def accuracy(cache: Path) -> None:
    import numpy as np
    import shapely

    from railsight.config import DetectSettings
    from railsight.io.geotiff import OrthoReader
    from railsight.sim.ortho import ortho_truth, score_detection, write_ortho
    from railsight.sim.world import World
    from railsight.stages.detect import detect_rails
    from stages.test_detect import SCENARIOS

    print("== accuracy: railsight vs the paper's plain chain (same orthos, same scoring)")
    header = f"  {'scenario':28s} {'method':9s} {'rail RMSE mm':>12s} {'gauge RMSE mm':>13s} {'complete %':>10s} {'false m':>8s} {'defects':>7s} {'s':>6s}"
    print(header)
    rows: dict[str, dict[str, Any]] = {}
    for name, sc in SCENARIOS.items():
        world = World(sc.world)
        path = cache / f"scenario_{name}.tif"
        if not path.exists():
            write_ortho(path, world, sc.ortho, CRS)
        truth = ortho_truth(world, sc.ortho)
        for method in ("railsight", "paper"):
            t = time.perf_counter()
            with OrthoReader(path) as reader:
                res = detect_rails(reader, DetectSettings(method=method), 100.0)
            dt = time.perf_counter() - t
            rails = [p.centre for trk in res.tracks for p in (trk.left, trk.right)]
            gxy = np.concatenate([trk.points for trk in res.tracks]) if res.tracks else np.zeros((0, 2))
            gmm = np.concatenate([trk.gauge_mm for trk in res.tracks]) if res.tracks else np.zeros(0)
            s = score_detection(truth, rails, gxy, gmm)
            n_def = sum(len(d) for d in res.defects)
            rows.setdefault(name, {})[method] = s
            print(
                f"  {name:28s} {method:9s} {1000 * s.rail_rmse_m:12.2f} {s.gauge_rmse_mm:13.2f} "
                f"{100 * s.completeness:10.1f} {s.longest_false_m:8.2f} {n_def:7d} {dt:6.1f}",
                flush=True,
            )
    print("  targets: rail RMSE <= 20 mm (paper: 50 mm), gauge RMSE <= 5 mm, completeness >= 98 %, no false line > 2 m")
    for name, r in rows.items():
        a, b = r["railsight"], r["paper"]
        if not b.completeness:
            print(f"  {name:28s} the plain chain found no track (straight Hough lines over whole tiles do not follow a curve)")
            continue
        print(
            f"  {name:28s} ahead of the plain chain: rail RMSE x{b.rail_rmse_m / a.rail_rmse_m:.0f} smaller, "
            f"gauge RMSE x{b.gauge_rmse_mm / a.gauge_rmse_mm:.0f} smaller, false line {b.longest_false_m:.1f} m -> {a.longest_false_m:.1f} m"
        )
    del shapely


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[250.0, 500.0], help="corridor lengths for speed and memory (m)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "railsight_bench_detect", help="folder for the rendered orthos")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-accuracy", action="store_true")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    if not args.skip_accuracy:
        accuracy(args.cache)
    if not args.skip_speed:
        speed(args.lengths, args.cache)


if __name__ == "__main__":
    main()
