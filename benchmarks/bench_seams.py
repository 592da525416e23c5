"""Speed and fidelity of merging chunk detections across seams (:func:`railsight.core.seams.merge_detections`).

Usage::

    python benchmarks/bench_seams.py [--lengths 2 5 10] [--chunk-m 200] [--overlap-m 20] [--shift-cm 2] [--seed 0]

A synthetic corridor per length (km): a double-track line of alternating
R = 500 m curves and straights, cut into ``--chunk-m`` chunks whose data
reach ``--overlap-m / 2`` beyond each cut.  Each chunk's copy of the rails
(head centres every 0.25 m, gauge every 1 m) is shifted by a random
offset (σ = ``--shift-cm`` per axis: independent georeferencing), has its own
track ids, and every other chunk runs against travel.  Prints, per length:
the merge's wall time and km of corridor per second; rail lines per (track,
side) (1 is perfect); the largest lateral error of a merged rail against the
truth and against the nearest chunk copy; how well the per-seam overlap
offsets recover the injected ones (RMS of the difference, mm); and the
gauge chainage steps (min / max, m).  Timings are noisy on a shared machine:
each figure is the median of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from railsight.core import seams as sm  # noqa: E402
from railsight.core.chunking import core_polygon  # noqa: E402

HALF = (1.435 + 0.072) / 2
TRACKS = (0.0, 4.5)  # lateral offsets of the two tracks from the camera path (m)


def _heading(s: np.ndarray) -> np.ndarray:
    """Alternating 300 m curves (R = 500 m, left then right) and 200 m straights."""
    period = 1000.0
    u = np.mod(s, period)
    k = np.where(u < 300, 1 / 500, np.where((u >= 500) & (u < 800), -1 / 500, 0.0))
    ds = np.diff(s, prepend=s[0])
    return 0.4 + np.cumsum(k * ds)


def corridor(length_m: float, step: float = 0.25) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense chainage, positions and left normals of the camera path."""
    s = np.arange(0.0, length_m + 1e-9, step)
    h = _heading(s)
    xy = np.zeros((len(s), 2))
    xy[1:] = np.cumsum(np.stack([np.cos(h[:-1]), np.sin(h[:-1])], axis=1) * step, axis=0)
    return s, xy + [600_000.0, 5_000_000.0], np.stack([-np.sin(h), np.cos(h)], axis=1)


def make(length_m: float, chunk_m: float, overlap_m: float, shift_m: float, seed: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    s, xy, nrm = corridor(length_m)
    path = xy[::4]  # camera positions every metre
    cuts = np.arange(chunk_m, length_m - 0.5 * chunk_m, chunk_m)
    bounds = np.concatenate([[-50.0], cuts, [length_m + 50.0]])
    cores = [core_polygon(path, bounds[i], bounds[i + 1], 30.0) for i in range(len(bounds) - 1)]
    shifts = rng.normal(0.0, shift_m, (len(cores), 2))
    chunks = []
    for c in range(len(cores)):
        a, b = max(0.0, bounds[c] - overlap_m / 2), min(length_m, bounds[c + 1] + overlap_m / 2)
        sel = (s >= a) & (s <= b)
        rev = c % 2 == 1
        vec = sm.TrackVectors()
        tabs = []
        for k, lat in enumerate(TRACKS):
            tid = (k + c) % 2 + 10 * c  # the chunk's own ids
            for side, sign in (("left", 1.0), ("right", -1.0)):
                line = xy[sel] + (lat + sign * HALF) * nrm[sel] + shifts[c]
                vec.rails.append(sm.RailLine(line[::-1] if rev else line, tid, {"left": "right", "right": "left"}[side] if rev else side))
            centre = xy[sel] + lat * nrm[sel] + shifts[c]
            vec.centerlines.append(sm.CentreLine(centre[::-1] if rev else centre, tid))
            g = centre[::4]
            n = len(g)
            gmm = 1435.0 + rng.normal(0, 0.5, n)
            tabs.append(sm.GaugeTable(g, np.full(n, tid, np.int64), np.arange(n, dtype=float), gmm, gmm - 1435.0, np.full(n, "ok", dtype=object)))
        vec.gauge = sm.GaugeTable(
            *(np.concatenate([getattr(t, f) for t in tabs]) for f in ("xy", "track_id", "chainage_m", "gauge_mm", "deviation_mm", "status"))
        )
        chunks.append(vec)
    return path, cores, chunks, shifts, cuts, (s, xy, nrm)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[2.0, 5.0, 10.0], help="corridor lengths (km)")
    ap.add_argument("--chunk-m", type=float, default=200.0)
    ap.add_argument("--overlap-m", type=float, default=20.0)
    ap.add_argument("--shift-cm", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"{'km':>5} {'chunks':>6} {'merge s':>8} {'km/s':>6} {'lines/rail':>10} {'err truth mm':>12} "
          f"{'err copy mm':>11} {'seam offs rms mm':>16} {'gauge steps m':>14}")
    for km in args.lengths:
        path, cores, chunks, shifts, cuts, (s, xy, nrm) = make(km * 1000.0, args.chunk_m, args.overlap_m, args.shift_cm / 100.0, args.seed)
        times = []
        res = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            res = sm.merge_detections(chunks, cores, path, gauge_step_m=1.0)
            times.append(time.perf_counter() - t0)
        assert res is not None
        med = statistics.median(times)
        pc = sm.PathChainage(path)
        per = {}
        for r in res.vectors.rails:
            per[(r.track_id, r.side)] = per.get((r.track_id, r.side), 0) + 1
        err_truth = 0.0
        err_copy = 0.0
        for r in res.vectors.rails:
            lat0 = TRACKS[0] if abs(np.median(pc.lateral(r.coords))) < 2.5 else TRACKS[1]
            want = lat0 + (HALF if r.side == "left" else -HALF)
            ch = pc.chainage(r.coords)
            idx = np.clip(np.searchsorted(cuts, ch), 0, len(shifts) - 1)  # the chunk owning each vertex
            n = nrm[np.clip(np.round(ch / 0.25).astype(int), 0, len(nrm) - 1)]
            own = want + np.sum(n * shifts[idx], axis=1)
            lat = pc.lateral(r.coords)
            err_truth = max(err_truth, float(np.abs(lat - want).max()))
            far = np.min(np.abs(ch[:, None] - cuts[None, :]), axis=1) > 2.5  # outside the splice tapers
            err_copy = max(err_copy, float(np.abs(lat - own)[far].max()))
        diffs = []
        for seam in res.seams:
            c = seam.chunks
            n = nrm[int(round(seam.chainage_m / 0.25))]
            want = 1000.0 * float(n @ (shifts[c[1]] - shifts[c[0]]))
            diffs += [x.overlap_median_mm - want for t in seam.matched for x in t.sides if x.overlap_median_mm is not None]
        rms = math.sqrt(statistics.fmean(d * d for d in diffs)) if diffs else float("nan")
        steps = np.concatenate([np.diff(res.vectors.gauge.chainage_m[res.vectors.gauge.track_id == t]) for t in range(len(res.members))])
        print(f"{km:5.1f} {len(cores):6d} {med:8.2f} {km / med:6.2f} {max(per.values()):>5d} ({len(per)} rails) "
              f"{1000 * err_truth:12.1f} {1000 * err_copy:11.2f} {rms:16.2f} {steps.min():6.2f}-{steps.max():.2f}")


if __name__ == "__main__":
    main()
