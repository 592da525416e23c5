"""Issue 18's compare figure on detected rails: a 15 mm lateral shift over 10 m, per seed and the worst case.

Usage: .venv/bin/python benchmarks/bench_compare.py [--seeds 0-5 | 1,4] [--looks default|drawn] [--out DIR]

Each seed draws a corridor (R 300-1000 m either way, azimuth), where the shift sits and its side, and renders
two top-down orthos of it (:mod:`railsight.sim.ortho`, different noise; with ``--looks drawn`` both in one
look drawn by :func:`railsight.sim.appearance.draw_appearance`), the second with
``TrackShift(a, a + 10, ±15 mm)`` (full over its middle 6 m, ramps inside).  Detect runs on each
(:func:`railsight.stages.detect.detect_file`), then :func:`railsight.compare.compare_projects`.  Figures:
the rails' and centre line's shift within ±5 mm of the truth where it is full, and no lateral or gauge
change above 10 mm elsewhere.  Prints one row per seed, the worst of each column, and the seconds of
detect (both orthos) and of compare.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import shapely

from railsight.compare import compare_projects
from railsight.config import Settings
from railsight.core.seams import Polyline
from railsight.io.layers import read_layer
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.appearance import draw_appearance
from railsight.sim.ortho import OrthoSpec, write_ortho
from railsight.sim.world import TrackShift, World, WorldSpec
from railsight.stages.detect import detect_file

CRS = "EPSG:32636"
KEYS = ("lateral_left_mm", "lateral_right_mm", "lateral_centre_mm")


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(x) for x in text.split(",")]


def run_seed(root: Path, seed: int, looks: str) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    spec = AlignmentSpec(length_m=200.0, radius_m=float(rng.uniform(300, 1000)), turn=str(rng.choice(["left", "right"])),
                         transition_m=20.0, lead_in_m=30.0, curve_length_m=60.0, azimuth_deg=float(rng.uniform(0, 360)))
    a = float(rng.uniform(60, 80))
    lateral = float(rng.choice([-1.0, 1.0])) * 15.0
    base = WorldSpec(alignment=spec, seed=seed)
    look = draw_appearance(np.random.default_rng(1000 + seed)) if looks == "drawn" else None
    window = OrthoSpec(50.0, 100.0, seed=10 * seed + 1, appearance=look)
    write_ortho(root / "old.tif", World(base), window, CRS)
    write_ortho(root / "new.tif", World(replace(base, track_shifts=(TrackShift(a, a + 10.0, lateral),))), replace(window, seed=10 * seed + 2), CRS)
    t0 = time.perf_counter()
    for name in ("old", "new"):
        detect_file(root / f"{name}.tif", root / name, Settings(), overwrite=True)
    t1 = time.perf_counter()
    run = compare_projects(root / "old", root / "new", root / "cmp", overwrite=True)
    t2 = time.perf_counter()
    lay = read_layer(root / "cmp" / "change.gpkg", "stations", CRS)
    st = lay.attributes
    truth = Polyline(World(base).alignment.offset_points(np.arange(0.0, 200.01, 0.25), 0.0)[:, :2])
    ch = truth.locate(shapely.get_coordinates(np.asarray(lay.geometries, dtype=object)))[0]
    expect = lateral * float(np.sign(np.polyfit(st["chainage_m"], ch, 1)[0])) if len(ch) > 1 else lateral
    full = (ch >= a + 2.0) & (ch <= a + 8.0)
    out = (ch < a) | (ch > a + 10.0)

    def worst(v: np.ndarray) -> float:
        return float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else float("nan")

    return {
        "seed": seed, "radius_m": float(spec.radius_m or 0), "shift_mm": expect,
        "in_shift_err_mm": max(worst(st[k][full] - expect) for k in KEYS) if full.any() else float("nan"),
        "in_shift_missing": int(sum(np.count_nonzero(~np.isfinite(st[k][full])) for k in KEYS)),
        "elsewhere_max_mm": max(worst(st[k][out]) for k in (*KEYS, "gauge_change_mm")),
        "stations": len(ch), "tracks": len(run.summary["tracks"]), "detect_s": t1 - t0, "compare_s": t2 - t1,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-5")
    ap.add_argument("--looks", choices=("default", "drawn"), default="default")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = args.out or Path(tmp)
        for seed in parse_seeds(args.seeds):
            root = base / f"seed{seed}"
            root.mkdir(parents=True, exist_ok=True)
            try:
                rows.append(run_seed(root, seed, args.looks))
            except Exception as exc:  # a failed detect or compare is a row too, not the end of the benchmark
                print(f"seed {seed}: FAILED {type(exc).__name__}: {exc}")
                continue
            r = rows[-1]
            ok = r["in_shift_err_mm"] <= 5.0 and r["in_shift_missing"] == 0 and r["elsewhere_max_mm"] <= 10.0
            print(f"seed {r['seed']:>3}  R {r['radius_m']:6.0f} m  shift {r['shift_mm']:+5.0f} mm  error in shift {r['in_shift_err_mm']:5.2f} mm "
                  f"(missing {r['in_shift_missing']})  max elsewhere {r['elsewhere_max_mm']:5.2f} mm  stations {r['stations']:3d}  "
                  f"detect {r['detect_s']:5.1f} s  compare {r['compare_s']:4.2f} s  {'OK' if ok else 'MISS'}", flush=True)
    if rows:
        print(f"worst over {len(rows)} seeds ({args.looks} looks): error in the shift {max(r['in_shift_err_mm'] for r in rows):.2f} mm (figure 5), "
              f"max change elsewhere {max(r['elsewhere_max_mm'] for r in rows):.2f} mm (figure 10); "
              f"compare {np.median([r['compare_s'] for r in rows]):.2f} s median = "
              f"{np.median([r['compare_s'] / r['detect_s'] for r in rows]) * 100:.1f} % of the two detects")


if __name__ == "__main__":
    main()
