"""Where detect's time goes: cProfile of :func:`railsight.stages.detect.detect_rails` on bench_detect's corridor.

Usage::

    python benchmarks/profile_detect.py [--length 250] [--cache DIR] [--top 25]

The straight single-track corridor at 1 cm of ``bench_detect.py`` (rendered
once into ``--cache``) is detected with ``detect.workers: 1`` (cProfile sees
only the thread it runs in) under a CPU-time profiler, in a fresh process
(so the modules detect imports on first use are counted, as a user's run
pays them).  Prints the CPU time and km per CPU-minute, then the share of
the CPU time of each step of the chain (cumulative, so nested steps
overlap), the one-off imports made during detection, and the costliest
functions by own time.  The machine's load average is printed: on a shared
machine the absolute seconds vary, the shares much less.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

# (file, function, what it is): the chain's steps, in order.
STEPS = [
    ("detect.py", "_train", "training (bootstrap + classifier)"),
    ("rails.py", "bootstrap_labels", "  bootstrap labels (its own chain on the first blocks)"),
    ("rails.py", "train_classifier", "  fit the classifier"),
    ("detect.py", "_find_pieces", "the block pass"),
    ("detect.py", "_read_block", "  read + fill no-data gaps"),
    ("detect.py", "_chain_inputs", "  classification, grey, Canny, dilation (both greys)"),
    ("rails.py", "pixel_features", "    pixel features"),
    ("rails.py", "all_window_segments", "  window chain: Hough, slope, eq. 7, final Hough (both greys)"),
    ("rails.py", "orientation_peaks", "    edge orientation peaks"),
    ("rails.py", "hough_lines", "    Hough"),
    ("rails.py", "rail_points", "    eq. 7 rail points"),
    ("rails.py", "thickness_constraint", "      thickness constraint"),
    ("rails.py", "final_lines", "    final Hough"),
    ("track.py", "chain_segments", "  chain segments into polylines"),
    ("rails.py", "project_grey", "  heads' colour-axis grey (full resolution)"),
    ("track.py", "refine_rail", "  sub-pixel head profiles"),
    ("track.py", "_fit_box_lines", "    box-and-lines edge model fit"),
    ("track.py", "_local_residuals", "    local residuals"),
    ("track.py", "_extend", "    extension past the ends"),
    ("track.py", "assemble_tracks", "pairing, tracks, gauge"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=250.0, help="corridor length (m)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "railsight_bench_detect", help="folder for the rendered orthos")
    ap.add_argument("--top", type=int, default=20, help="functions listed by own time")
    args = ap.parse_args()
    os.environ.setdefault("GDAL_CACHEMAX", "128")
    args.cache.mkdir(parents=True, exist_ok=True)
    from bench_detect import _corridor

    path = _corridor(args.cache, args.length)
    import sklearn.linear_model  # noqa: F401  # as bench_detect: this import is not detection

    from railsight.config import DetectSettings
    from railsight.io.geotiff import OrthoReader
    from railsight.stages.detect import detect_rails

    load = os.getloadavg()
    prof = cProfile.Profile(time.process_time)
    wall = time.perf_counter()
    prof.enable()
    with OrthoReader(path) as reader:
        res = detect_rails(reader, DetectSettings(workers=1), 100.0)
    prof.disable()
    wall = time.perf_counter() - wall
    stats = pstats.Stats(prof)
    total = float(stats.total_tt)  # type: ignore[attr-defined]
    km = args.length / 1000.0
    found = sum(float(t.chainage_m[-1] - t.chainage_m[0]) for t in res.tracks)
    print(f"== detect on a {args.length:.0f} m corridor at 1 cm, 1 worker, profiled (load {load[0]:.1f} {load[1]:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after); found {found:.0f} m")
    print(f"  CPU {total:.2f} s = {km / (total / 60):.2f} km per CPU-min; wall {wall:.2f} s (with the profiler's overhead)")
    table = stats.stats  # type: ignore[attr-defined]
    cum: dict[tuple[str, str], float] = {}
    for (fn, _, name), (_, _, _, ct, _) in table.items():
        for f, n, _ in STEPS:
            if fn.endswith(f) and name == n:
                cum[(f, n)] = cum.get((f, n), 0.0) + ct
    print("  step (cumulative CPU, nested steps inside their parent):")
    for f, n, what in STEPS:
        ct = cum.get((f, n), 0.0)
        print(f"    {what:62s} {ct:6.2f} s {100 * ct / total:5.1f} %")
    imports: dict[str, float] = {}
    for (_fn, _, name), (_, _, _, _, callers) in table.items():
        if name == "_find_and_load":
            for (cfn, _, cname), (_, _, _, cct) in callers.items():
                if "railsight" in cfn:
                    key = f"{cfn.rsplit('railsight/', 1)[-1]}:{cname}"
                    imports[key] = imports.get(key, 0.0) + cct
    print(f"  one-off imports during detection: {sum(imports.values()):.2f} s {100 * sum(imports.values()) / total:.1f} %")
    for key, ct in sorted(imports.items(), key=lambda kv: -kv[1]):
        if ct >= 0.01:
            print(f"    imported from {key:56s} {ct:6.2f} s")
    print(f"  top {args.top} by own CPU time:")
    own = sorted(table.items(), key=lambda kv: -kv[1][2])[: args.top]
    for (fn, line, name), (_, nc, tt, _ct, _) in own:
        where = fn.rsplit("site-packages/", 1)[-1].rsplit("src/", 1)[-1]
        print(f"    {tt:6.2f} s {100 * tt / total:5.1f} %  {nc:7d} calls  {name} ({where}:{line})")


if __name__ == "__main__":
    main()
