"""Speed and peak memory of mosaicking chunk orthos (``railsight.stages.merge.ortho.mosaic_chunks``), on two corridor lengths.

Usage::

    python benchmarks/bench_mosaic.py [--lengths 500 2000] [--gsd 0.02] [--chunk-m 200] [--overlap-m 20] [--runs 1] [--work DIR]

For each length a synthetic chunked corridor is written once (cached in
``--work``): a gently winding path heading north-east, cut every ``--chunk-m``;
each chunk's ortho (RGBA: a world texture, so neighbours agree) and DSM cover
the track ±4 m from ``--overlap-m``/2 before its first cut to as far after its
last, as COGs written block by block.  Cores are the path ±30 m between the cuts
(:func:`railsight.core.chunking.core_polygon`).  Each mosaic run is a fresh
subprocess so that its peak resident memory (``getrusage`` max RSS) is its own.

Printed per length: seconds, seconds per km of corridor, megapixels of
output data per second, peak RSS; then the ratios long/short of the seconds per km
(should be near 1: time proportional to length) and of the peak RSS (should be
near 1: memory does not grow with the corridor or the number of chunks).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HALF_WIDTH_M = 4.0
CORE_HALF_WIDTH_M = 30.0
E0, N0 = 500_000.0, 3_300_000.0


def _path(length: float):  # type: ignore[no-untyped-def]
    import numpy as np

    s = np.arange(0.0, length + 0.5, 1.0)
    # North-east with a slow sway of +-15 m: the chunks' boxes are mostly empty, as a real line's are.
    u = np.stack([s / math.sqrt(2), s / math.sqrt(2)], 1)
    sway = 15.0 * np.sin(s / 180.0)
    return np.stack([E0 + u[:, 0] + sway / math.sqrt(2), N0 + u[:, 1] - sway / math.sqrt(2)], 1)


def _cuts(length: float, chunk_m: float) -> list[float]:
    n = max(1, round(length / chunk_m))
    return [length * i / n for i in range(n + 1)]


def _texture(cols, rows):  # type: ignore[no-untyped-def]
    """A deterministic texture of world pixel indices (integer hash), so chunks agree pixel for pixel."""
    import numpy as np

    h = (cols.astype(np.uint64) * np.uint64(73856093)) ^ (rows.astype(np.uint64) * np.uint64(19349663))
    h = (h ^ (h >> np.uint64(13))) * np.uint64(0x5BD1E995)
    return (64 + (h >> np.uint64(24)) % np.uint64(128)).astype(np.uint8)


def _prepare(work: Path, length: float, gsd: float, chunk_m: float, overlap_m: float) -> Path:
    """Write the chunk COGs of one corridor (block by block) unless cached."""
    import numpy as np
    import shapely
    from affine import Affine
    from rasterio.features import rasterize

    from railsight.core.chunking import core_polygon
    from railsight.io.cog import CogWriter, RasterSpec
    from railsight.io.rasters import DSM_NODATA

    root = work / f"corridor_{length:g}_{gsd:g}_{chunk_m:g}_{overlap_m:g}"
    if (root / "done.json").is_file():
        return root
    print(f"writing the chunks of {length:g} m ...", flush=True)
    path = _path(length)
    cuts = _cuts(length, chunk_m)
    block = 512
    for i, (a, b) in enumerate(zip(cuts, cuts[1:], strict=False)):
        seen = core_polygon(path, a - overlap_m / 2, b + overlap_m / 2, HALF_WIDTH_M, extend_m=3.0)
        dsm_area = seen.buffer(0.3)
        minx, miny, maxx, maxy = dsm_area.bounds
        c0, r0 = math.floor(minx / gsd), math.floor(-maxy / gsd)  # world pixel index of the top-left cell
        w = math.ceil(maxx / gsd) - c0
        h = math.ceil(-miny / gsd) - r0
        t = Affine(gsd, 0, c0 * gsd, 0, -gsd, -r0 * gsd)
        d = root / f"c{i:04d}" / "ortho"
        d.mkdir(parents=True, exist_ok=True)
        o_spec = RasterSpec(w, h, t, "EPSG:32636", 4, "uint8", None, ["red", "green", "blue", "alpha"], block)
        d_spec = RasterSpec(w, h, t, "EPSG:32636", 1, "float32", DSM_NODATA, ["gray"], block)
        with CogWriter(d / "ortho.tif", o_spec) as ow, CogWriter(d / "dsm.tif", d_spec) as dw:
            for row in range(0, h, block):
                for col in range(0, w, block):
                    bw, bh = min(block, w - col), min(block, h - row)
                    x0, y1 = t.c + col * gsd, t.f - row * gsd
                    box = shapely.box(x0, y1 - bh * gsd, x0 + bw * gsd, y1)
                    if not dsm_area.intersects(box):
                        continue
                    bt = Affine(gsd, 0, x0, 0, -gsd, y1)
                    alpha = rasterize([(seen, 1)], out_shape=(bh, bw), transform=bt, fill=0, dtype="uint8").astype(bool)
                    dv = rasterize([(dsm_area, 1)], out_shape=(bh, bw), transform=bt, fill=0, dtype="uint8").astype(bool)
                    cols, rows = np.meshgrid(np.arange(bw) + c0 + col, np.arange(bh) + r0 + row)
                    tex = _texture(cols, rows)
                    rgba = np.stack([tex, tex // 2 + 40, np.full_like(tex, 30 + 20 * (i % 8)), np.full_like(tex, 255)])
                    rgba[:, ~alpha] = 0
                    z = (100.0 + 1e-4 * (cols - round(E0 / gsd))).astype(np.float32)  # a world gradient: neighbours agree
                    ow.write(col, row, rgba)
                    dw.write(col, row, np.where(dv, z, np.float32(DSM_NODATA)).astype(np.float32))
    (root / "done.json").write_text(json.dumps({"length_m": length, "cuts": cuts}))
    return root


def _child(root: str, length: float, gsd: float, chunk_m: float) -> None:
    from railsight.config import settings_from_mapping
    from railsight.core.chunking import core_polygon
    from railsight.stages.merge.ortho import mosaic_chunks

    cuts = _cuts(length, chunk_m)
    path = _path(length)
    cores = [core_polygon(path, a, b, CORE_HALF_WIDTH_M) for a, b in zip(cuts, cuts[1:], strict=False)]
    orthos = [Path(root) / f"c{i:04d}" / "ortho" / "ortho.tif" for i in range(len(cores))]
    settings = settings_from_mapping({"ortho": {"gsd_m": gsd}})
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t = time.perf_counter()
    _, warnings, summary = mosaic_chunks(orthos, cores, Path(root) / "mosaic", settings)
    seconds = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
    report = json.loads((Path(root) / "mosaic" / "ortho.json").read_text())
    print(json.dumps({"seconds": seconds, "cpu_s": cpu, "rss_mb": r1.ru_maxrss / 1024.0, "ortho_px": summary["ortho_px"],
                      "chunks": summary["chunks"], "tiles": summary["tiles"], "timings": report["timings"],
                      "seam_max_shift_mm": summary["seam_max_shift_mm"], "seam_max_dz_mm": summary["seam_max_dz_mm"],
                      "warnings": warnings}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", type=float, nargs=2, default=[500.0, 2000.0])
    ap.add_argument("--gsd", type=float, default=0.02)
    ap.add_argument("--chunk-m", type=float, default=200.0)
    ap.add_argument("--overlap-m", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--work", type=Path, default=Path("/tmp/railsight-bench-mosaic"))
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child[0], float(args.child[1]), float(args.child[2]), float(args.child[3]))
        return
    rows = []
    for length in args.lengths:
        root = _prepare(args.work, length, args.gsd, args.chunk_m, args.overlap_m)
        runs = []
        for _ in range(args.runs):
            out = subprocess.run([sys.executable, __file__, "--child", str(root), str(length), str(args.gsd), str(args.chunk_m)],
                                 check=True, capture_output=True, text=True).stdout
            runs.append(json.loads(out.strip().splitlines()[-1]))
        sec = statistics.median(r["seconds"] for r in runs)
        cpu = statistics.median(r["cpu_s"] for r in runs)
        rss = max(r["rss_mb"] for r in runs)
        px = runs[0]["ortho_px"]
        rows.append((length, sec, cpu, rss))
        print(f"{length:7.0f} m  {runs[0]['chunks']:3d} chunks  {runs[0]['tiles']:5d} tiles  {sec:7.2f} s ({cpu:7.2f} s CPU)  "
              f"{sec / (length / 1000):6.2f} s/km  {px / sec / 1e6:6.2f} Mpx/s  peak RSS {rss:6.0f} MB  "
              f"timings {runs[0]['timings']}  worst seam {runs[0]['seam_max_shift_mm']} mm / dz {runs[0]['seam_max_dz_mm']} mm  "
              f"warnings {runs[0]['warnings']}", flush=True)
    (l0, s0, c0, m0), (l1, s1, c1, m1) = rows[0], rows[-1]
    print(f"ratio {l1:g} m / {l0:g} m: seconds per km {(s1 / l1) / (s0 / l0):.2f} (CPU {(c1 / l1) / (c0 / l0):.2f}), "
          f"peak RSS {m1 / m0:.2f}")


if __name__ == "__main__":
    main()
