"""The ortho stage's merge: ``ortho/`` of a project mapped in chunks, the mosaic of the chunks' orthos.

:func:`mosaic_chunks` mosaics the chunks' ``ortho.tif`` and ``dsm.tif`` (one
pixel grid, so integer offsets and no resampling) into the ortho stage's four
outputs, tile by tile; each pixel comes from the chunk whose core holds it,
else from the nearest neighbour with data (:mod:`railsight.core.mosaic`), and
``ortho.json`` adds the sources, per-chunk pixel counts and a seam check per
pair of neighbours (shift and DSM difference).
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.config import Settings
from railsight.core.mosaic import (
    CoreIndex,
    Grid,
    Overlap,
    add_neighbour_overlaps,
    align_grids,
    no_seam,
    seam_of_windows,
    seam_out_of_tolerance,
    select_sources,
    take_sources,
    tiles_over_cores,
    windows_hit,
)
from railsight.errors import InputError, ParameterError, ProcessingError
from railsight.io.atomic import atomic_dir
from railsight.io.products.chunks import ChunkedRun
from railsight.io.rasters import DSM_NODATA, write_quicklook
from railsight.pipeline import Progress, StageResult
from railsight.project import Project

__all__ = ["SEAM_WINDOW_PX", "merge", "mosaic_chunks"]


def merge(project: Project, settings: Settings, progress: Progress, run: ChunkedRun) -> StageResult:
    """``ortho/`` of a project mapped in chunks: the mosaic of the chunks' orthos (:func:`mosaic_chunks`).

    Parameters
    ----------
    project, settings
        The project mapped in chunks and its settings (``ortho``).
    progress
        Unused.
    run
        The chunks and their cores (:func:`railsight.io.products.chunks.read_chunked_run`).

    Returns
    -------
    StageResult
        ``ortho/``, the mosaic's warnings and summary.
    """
    cores = run.cores
    mapped = [r for r in run.chunks if cores[r.index] is not None]  # chunks with positions
    out_dir = project.stage_dir("ortho")
    _written, warnings, summary = mosaic_chunks(
        [r.root / "ortho" / "ortho.tif" for r in mapped], [cores[r.index] for r in mapped], out_dir, settings
    )
    return StageResult(outputs=[out_dir], warnings=warnings, summary=summary)


@dataclass
class _Chunk:
    index: int
    ortho: Path
    dsm: Path | None
    col: int = 0  # offset in the mosaic grid
    row: int = 0
    width: int = 0
    height: int = 0
    dsm_nodata: float = DSM_NODATA
    ortho_px: int = 0
    dsm_px: int = 0


def _chunk_inputs(chunk_orthos: Sequence[Path], warnings: list[str]) -> tuple[list[_Chunk], str, Grid]:
    """The chunks whose ortho exists, checked to share one CRS, band layout and pixel grid."""
    from railsight.io.rasters import RasterMeta, raster_meta

    chunks: list[_Chunk] = []
    metas: list[RasterMeta] = []
    for i, path in enumerate(chunk_orthos):
        path = Path(path)
        if not path.is_file():
            warnings.append(f"{path}: missing (the chunk failed?); its core is filled from its neighbours where they have data")
            continue
        meta = raster_meta(path)
        if meta.count != 4 or meta.dtype != "uint8":
            raise InputError(f"{path}: {meta.count} band(s) of {meta.dtype}; a chunk ortho is RGBA uint8", hint="rerun the chunk's ortho stage")
        dsm = path.with_name("dsm.tif")
        dsm_path: Path | None = dsm
        nodata = DSM_NODATA
        if not dsm.is_file():
            warnings.append(f"{dsm}: missing; the mosaic's DSM takes this chunk's core from its neighbours")
            dsm_path = None
        else:
            dmeta = raster_meta(dsm)
            if dmeta.count != 1 or (dmeta.width, dmeta.height) != (meta.width, meta.height) or dmeta.transform != meta.transform:
                raise InputError(f"{dsm}: not one band on the grid of {path}", hint="rerun the chunk's ortho stage")
            nodata = DSM_NODATA if dmeta.nodata is None else dmeta.nodata
        if metas and meta.crs_wkt != metas[0].crs_wkt:
            from pyproj import CRS

            if meta.crs_wkt is None or metas[0].crs_wkt is None or CRS.from_wkt(meta.crs_wkt) != CRS.from_wkt(metas[0].crs_wkt):
                raise ProcessingError(
                    f"{path}: CRS {meta.crs}, but {metas[0].path} is in {metas[0].crs}; chunks must share the project CRS",
                    hint="rerun the chunks with one project.crs",
                )
        metas.append(meta)
        chunks.append(_Chunk(i, path, dsm_path, dsm_nodata=nodata, width=meta.width, height=meta.height))
    if not chunks:
        raise ProcessingError("no chunk has an ortho.tif; nothing to mosaic", hint="check the chunks' logs: every chunk's ortho failed")
    if metas[0].crs is None:
        raise InputError(f"{metas[0].path}: has no CRS", hint="rerun the chunk's ortho stage")
    grid, offsets = align_grids([str(m.path) for m in metas], [m.transform for m in metas], [(m.width, m.height) for m in metas])
    for c, (col, row) in zip(chunks, offsets, strict=True):
        c.col, c.row = col, row
    return chunks, metas[0].crs, grid


def _checked_inputs(
    chunk_orthos: Sequence[Path], cores: Sequence[Any], settings: Settings, warnings: list[str],
) -> tuple[list[_Chunk], str, Grid]:
    """The settings checked, and the chunks that have an ortho (:func:`_chunk_inputs`); a warning for a GSD other than ``ortho.gsd_m``."""
    cfg = settings.ortho
    if len(chunk_orthos) != len(cores):
        raise ValueError(f"{len(chunk_orthos)} chunk orthos but {len(cores)} cores")
    if cfg.tile_px % 16:
        raise ParameterError(f"ortho.tile_px {cfg.tile_px}: must be a multiple of 16 (a GeoTIFF block)", hint="e.g. 512")
    chunks, crs, grid = _chunk_inputs(chunk_orthos, warnings)
    if abs(grid.gsd - cfg.gsd_m) > 1e-6 * cfg.gsd_m:
        warnings.append(f"the chunk orthos have a GSD of {grid.gsd:g} m, not ortho.gsd_m {cfg.gsd_m:g} m; the mosaic keeps theirs")
    return chunks, crs, grid


#: Longest side of the window a seam is measured on (px): a few metres of track are plenty.
SEAM_WINDOW_PX = 768


def _seam(a: _Chunk, b: _Chunk, overlap: Overlap, grid: Grid, reader: Any) -> dict[str, Any]:
    """The seam check of two neighbouring chunks (:func:`railsight.core.mosaic.seam_of_windows`) around the middle of their common area."""
    out: dict[str, Any] = {"chunks": [a.index, b.index], "window": None}
    if overlap.n == 0:
        return out | no_seam().as_dict()
    col, row, w, h = overlap.window(SEAM_WINDOW_PX)
    out["window"] = [int(col), int(row), int(w), int(h)]
    ra = reader.read(a.ortho, col - a.col, row - a.row, w, h)
    rb = reader.read(b.ortho, col - b.col, row - b.row, w, h)
    da = db = None
    if a.dsm is not None and b.dsm is not None:
        da = reader.read(a.dsm, col - a.col, row - a.row, w, h, fill=a.dsm_nodata)[0]
        db = reader.read(b.dsm, col - b.col, row - b.row, w, h, fill=b.dsm_nodata)[0]
    return out | seam_of_windows(ra, rb, grid.gsd, da, db, a.dsm_nodata, b.dsm_nodata).as_dict()


def _seams(
    chunks: list[_Chunk], overlaps: dict[tuple[int, int], Overlap], grid: Grid, reader: Any, tolerance_m: float, warnings: list[str],
) -> list[dict[str, Any]]:
    """The seam check of every pair of neighbouring chunks; a warning for each that cannot be measured or is beyond tolerance."""
    seams = []
    for a, b in itertools.pairwise(chunks):
        if b.index != a.index + 1:
            continue  # a chunk between them is missing: they are no neighbours
        s = _seam(a, b, overlaps.get((a.index, b.index), Overlap()), grid, reader)
        seams.append(s)
        if s["shift_mm"] is None:
            warnings.append(f"seam {a.ortho} | {b.ortho}: too little common ground to measure ({s['overlap_px']} px)")
        elif seam_out_of_tolerance(s["shift_mm"], s["dz_median_mm"], tolerance_m):
            warnings.append(
                f"seam {a.ortho} | {b.ortho}: the chunks disagree by {s['shift_mm']:.0f} mm horizontally and "
                f"{s['dz_median_mm'] if s['dz_median_mm'] is not None else float('nan'):.0f} mm in height "
                f"(ortho.seam_tolerance_m {tolerance_m:g}); check their georeferencing (GCPs)"
            )
    return seams


@dataclass
class _Tally:
    """What the tiles of the mosaic add up to."""

    core_filled: NDArray[np.int64]  # per core: ortho pixels taken from another chunk
    overlaps: dict[tuple[int, int], Overlap] = field(default_factory=dict)
    tiles: int = 0
    ortho_px: int = 0
    dsm_px: int = 0
    filled_px: int = 0


def _mosaic_tile(
    chunks: list[_Chunk], rects: NDArray[np.int64], cores: CoreIndex, grid: Grid, window: tuple[int, int, int, int], reader: Any, tally: _Tally,
) -> tuple[NDArray[np.uint8], NDArray[np.float32]] | None:
    """One tile of the mosaic's ortho and DSM, counted into ``tally``; None when it has no data."""
    col, row, w, h = window
    cands = [chunks[k] for k in np.nonzero(windows_hit(rects, col, row, w, h))[0]]
    owner = cores.owner(grid, col, row, w, h) if cands else None
    if owner is None:
        return None
    transform = grid.window_transform(col, row)
    rgba = [reader.read(c.ortho, col - c.col, row - c.row, w, h) for c in cands]
    valid = [r[3] > 0 for r in rgba]
    src = select_sources(owner, [c.index for c in cands], valid, cores.cores, transform)
    add_neighbour_overlaps(tally.overlaps, [c.index for c in cands], valid, col, row)
    with_dsm = [c for c in cands if c.dsm is not None]
    dsms = [reader.read(c.dsm, col - c.col, row - c.row, w, h, fill=c.dsm_nodata)[0] for c in with_dsm]
    dvalid = [(d != c.dsm_nodata) & np.isfinite(d) for c, d in zip(with_dsm, dsms, strict=True)]
    dsrc = select_sources(owner, [c.index for c in with_dsm], dvalid, cores.cores, transform)
    n_o, n_d = int((src >= 0).sum()), int((dsrc >= 0).sum())
    if n_o == 0 and n_d == 0:
        return None  # left sparse: no data
    out, counts = take_sources(src, [c.index for c in cands], rgba, np.zeros((4, h, w), np.uint8))
    dsm, dcounts = take_sources(dsrc, [c.index for c in with_dsm], dsms, np.full((h, w), DSM_NODATA, np.float32))
    for c, n in zip(cands, counts, strict=True):
        c.ortho_px += n
    for c, n in zip(with_dsm, dcounts, strict=True):
        c.dsm_px += n
    tally.ortho_px += n_o
    tally.dsm_px += n_d
    filled = (src >= 0) & (src != owner)
    if filled.any():
        tally.core_filled += np.bincount(owner[filled], minlength=len(cores.cores))
        tally.filled_px += int(np.count_nonzero(filled))
    tally.tiles += 1
    return out, dsm


def _write_mosaic(
    folder: Path, chunks: list[_Chunk], cores: Sequence[Any], grid: Grid, crs: str, tile: int, reader: Any,
) -> tuple[_Tally, dict[str, float]]:
    """Write ``ortho.tif`` and ``dsm.tif`` into ``folder`` tile by tile; what they add up to, and the seconds taken.

    Memory stays flat: only the windows of the chunks whose rasters meet the
    tile being written are read, at most a few files are open at once, and the
    two COGs are written block by block (:class:`railsight.io.cog.CogWriter`).
    """
    from railsight.io.cog import CogWriter, RasterSpec

    tiles = tiles_over_cores(grid, cores, tile)
    index = CoreIndex(cores)
    o_spec = RasterSpec(grid.width, grid.height, grid.transform, crs, 4, "uint8", None, ["red", "green", "blue", "alpha"], tile)
    d_spec = RasterSpec(grid.width, grid.height, grid.transform, crs, 1, "float32", DSM_NODATA, ["gray"], tile)
    rects = np.array([[c.col, c.row, c.col + c.width, c.row + c.height] for c in chunks], np.int64)
    tally = _Tally(np.zeros(len(cores), np.int64))
    t0 = time.time()
    with CogWriter(folder / "ortho.tif", o_spec) as ortho_w, CogWriter(folder / "dsm.tif", d_spec) as dsm_w:
        for window in tiles:
            piece = _mosaic_tile(chunks, rects, index, grid, window, reader, tally)
            if piece is not None:
                ortho_w.write(window[0], window[1], piece[0])
                dsm_w.write(window[0], window[1], piece[1])
        t_tiles = time.time() - t0
        tf = time.time()
    return tally, {"tiles_s": t_tiles, "finish_cogs_s": time.time() - tf}


def _report(
    chunk_orthos: Sequence[Path], chunks: list[_Chunk], crs: str, grid: Grid, tally: _Tally, seams: list[dict[str, Any]], seconds: float,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The mosaic's summary and its ``ortho.json`` (the summary, sources and seams; timings and warnings added by the caller)."""
    by_index = {c.index: c for c in chunks}
    shifts = [s["shift_mm"] for s in seams if s["shift_mm"] is not None]
    dzs = [abs(s["dz_median_mm"]) for s in seams if s["dz_median_mm"] is not None]
    summary = {
        "gsd_m": grid.gsd,
        "width_px": grid.width,
        "height_px": grid.height,
        "chunks": len(chunk_orthos),
        "chunks_missing": len(chunk_orthos) - len(chunks),
        "tiles": tally.tiles,
        "ortho_px": tally.ortho_px,
        "filled_from_neighbours_px": tally.filled_px,
        "seam_max_shift_mm": round(max(shifts), 1) if shifts else None,
        "seam_max_dz_mm": round(max(dzs), 1) if dzs else None,
        "seconds": round(seconds, 3),
    }
    report = {
        **summary,
        "crs": crs,
        "transform": list(grid.transform)[:6],
        "dsm_nodata": DSM_NODATA,
        "dsm_px": tally.dsm_px,
        "sources": [
            {"chunk": i, "ortho": str(p), "present": i in by_index, "core_filled_from_neighbours_px": int(tally.core_filled[i]),
             **({"offset_px": [by_index[i].col, by_index[i].row], "size_px": [by_index[i].width, by_index[i].height],
                 "ortho_px": by_index[i].ortho_px, "dsm_px": by_index[i].dsm_px, "dsm": str(by_index[i].dsm) if by_index[i].dsm else None}
                if i in by_index else {})}
            for i, p in enumerate(chunk_orthos)
        ],
        "seams": seams,
    }
    return summary, report


def mosaic_chunks(
    chunk_orthos: Sequence[Path], cores: Sequence[Any], out_dir: Path, settings: Settings,
) -> tuple[list[Path], list[str], dict[str, Any]]:
    """Mosaic the chunks' orthos and DSMs into one ``ortho.tif`` + ``dsm.tif`` in ``out_dir``, tile by tile.

    Each mosaic pixel takes the value of the chunk whose core holds its centre
    where that chunk has data, else of the neighbour (nearest core first) that
    has, else no data (:func:`railsight.core.mosaic.select_sources`); pixels
    outside every core are no data.  The chunks must share one pixel grid
    (same CRS and GSD, cell edges in phase): no resampling.  For each pair of
    neighbouring chunks the seam check measures their shift and DSM height
    difference where both have data.  Memory stays flat (:func:`_write_mosaic`).

    Parameters
    ----------
    chunk_orthos
        Each chunk's ``ortho.tif`` (its ``dsm.tif`` beside it), in travel order;
        a missing file (the chunk failed) is skipped with a warning.
    cores
        The chunks' core polygons (shapely, project CRS), same order.
    out_dir
        Folder to write (replaced atomically): ``ortho.tif``, ``dsm.tif``,
        ``quicklook.png``, ``ortho.json``.
    settings
        ``ortho.tile_px`` (blocks), ``ortho.quicklook_px``, ``ortho.seam_tolerance_m``.

    Returns
    -------
    written
        The four files written.
    warnings
        Missing chunks, seams beyond tolerance, a GSD other than ``ortho.gsd_m``.
    summary
        Grid, pixel counts, worst seam, seconds.

    Raises
    ------
    ProcessingError
        No chunk has an ortho; chunks on different CRSs or grids (GSD, phase).
    InputError
        A chunk raster that is unreadable or not an ortho / DSM.
    """
    import rasterio

    from railsight.io.cog import GDAL_CACHE_MB
    from railsight.io.rasters import WindowReader

    started = time.time()
    cfg = settings.ortho
    warnings: list[str] = []
    chunks, crs, grid = _checked_inputs(chunk_orthos, cores, settings, warnings)
    # One bounded GDAL block cache for the reads too (its default is a share of the machine's memory).
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), atomic_dir(out_dir) as tmp, WindowReader(max_open=8) as reader:
        tally, timings = _write_mosaic(tmp, chunks, cores, grid, crs, cfg.tile_px, reader)
        ts = time.time()
        seams = _seams(chunks, tally.overlaps, grid, reader, cfg.seam_tolerance_m, warnings)
        timings["seams_s"] = time.time() - ts
        write_quicklook(tmp / "ortho.tif", tmp / "quicklook.png", cfg.quicklook_px)
        summary, report = _report(chunk_orthos, chunks, crs, grid, tally, seams, time.time() - started)
        report |= {"timings": {k: round(v, 3) for k, v in timings.items()}, "warnings": warnings}
        (tmp / "ortho.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    names = ["ortho.tif", "dsm.tif", "quicklook.png", "ortho.json"]
    return [Path(out_dir) / n for n in names if (Path(out_dir) / n).is_file()], warnings, summary
