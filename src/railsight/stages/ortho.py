"""The ``ortho`` stage: a true orthophoto and a surface model of the corridor, as Cloud Optimized GeoTIFFs.

Reads ``reconstruction/`` (``sparse/<i>`` COLMAP models in local coordinates,
``georef.json``'s ``crs`` and ``origin``) and ``keyframes/`` (the undistorted
key-frame images, their masks, ``keyframes.csv`` for the order of travel).
Writes ``ortho/``:

``ortho.tif``
    RGBA ``uint8`` COG in the project CRS at ``ortho.gsd_m`` (north-up grid,
    cell edges on multiples of the GSD): band 4 is alpha (0 = no data:
    outside the corridor, or ground no key frame saw — e.g. the few
    centimetres just outside each rail head, hidden from every camera),
    DEFLATE, ``ortho.tile_px`` blocks, internal overviews (alpha-weighted
    means).
``dsm.tif``
    ``float32`` heights (project CRS) of the surface the ortho was projected
    on, on the same grid; nodata -9999 outside the corridor.
``quicklook.png``
    The ortho downsampled (from its overviews) to ``ortho.quicklook_px``.
``ortho.json``
    Grid, settings, the fitted rails, footprint statistics, coverage, timings.

How:

1. The corridor: a smooth axis through the camera centres (the camera rides
   above the track), ``ortho.half_width_m`` either side, from the first key
   frame to ``ortho.ahead_m`` beyond the last.
2. The surface (:mod:`railsight.core.surface`, assembled and its rails fitted
   by :mod:`railsight.core.ortho_render`): the sparse points gridded in
   track coordinates (robust median per cell, gaps filled), plus the two rail
   heads as raised bands at rail-top height.  Their height: the raised sparse
   points over the heads where there are enough of them, else the
   sleeper level (a high percentile of the points between the rails) +
   ``ortho.rail_height_m``; then smoothed over 10 m along the line, stations
   far off the robust grade dropped (each mm of rail-top error moves both
   rails' images sideways by about a mm of gauge).  Their lateral place:
   measured in strips rendered at rail-top height across the nominal place
   (± ``ortho.rail_search_m``), where the head shows at its true offset; the
   edge pair (a rise, then a fall: the polished head is brighter than both its
   sides, including its own dark inner face beside it) of a band
   ``rail_head_width_m`` wide is located to a fraction of
   a sample and smoothed along the line.  This is what keeps a 0.18 m rail
   from moving ≈ 5 cm outward.
3. Tiles of ``ortho.tile_px`` cells, in the order of travel, rendered in
   ``ortho.workers`` threads: every cell's surface point is sampled from the
   key frame that sees it with the finest pixel footprint (not hidden by a
   rail, inside the key frame's mask), blended with the near-best ones and
   feathered at mask edges (:mod:`railsight.core.true_ortho`; the grid, the
   tiles and their fields: :mod:`railsight.core.ortho_render`).  Each tile
   goes straight to the two GeoTIFFs (:mod:`railsight.io.cog`, which also
   builds the overviews block by block), so memory does not grow with the
   corridor's length; decoded key frames are held in an LRU cache of
   ``ortho.max_cached_images``.

Not modelled: objects standing on the ground other than the rail heads
(masts: their foot shows as in a plain ortho; the ground behind them may
show the mast smeared), a second track's rails (only the rails either side
of the camera are fitted), and the breaks of the cross-section (crest,
field edge) are smoothed over about ``ortho.ground_cell_m``.

A GSD finer than half the median best footprint (the images hold no more
detail) gives a warning naming the finest sensible one.

Chunked runs: :func:`mosaic_chunks` mosaics the chunks' ``ortho.tif`` and
``dsm.tif`` (one pixel grid, so integer offsets and no resampling) into the same
four outputs, tile by tile; each pixel comes from the chunk whose core holds it,
else from the nearest neighbour with data (:mod:`railsight.core.mosaic`), and
``ortho.json`` adds the sources, per-chunk pixel counts and a seam check per
pair of neighbours (shift and DSM difference).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import OrthoSettings, Settings
from railsight.core.ortho_render import (
    OrthoGrid,
    RailFitParams,
    RenderedTile,
    SurfaceParams,
    TileParams,
    corridor_grid,
    corridor_surface,
    corridor_tiles,
    finest_gsd,
    render_ortho_tile,
)
from railsight.core.surface import TrackSurface
from railsight.core.true_ortho import View, mask_feather
from railsight.errors import InputError, ParameterError, ProcessingError, ProjectError
from railsight.io.atomic import atomic_dir
from railsight.io.colmap_model import COLMAP_PIXEL_OFFSET
from railsight.io.products.keyframes import read_keyframes
from railsight.pipeline import Progress, Stage, StageResult
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["DSM_NODATA", "STAGE", "mosaic_chunks", "require_reconstruction", "run"]

#: Nodata value of dsm.tif.
DSM_NODATA = -9999.0




def require_reconstruction(project: Project) -> Path:
    """The reconstruction folder, or a :class:`ProjectError` saying how to make it."""
    rdir = project.stage_dir("reconstruction")
    if not (rdir / "georef.json").is_file() or not (rdir / "sparse").is_dir():
        raise ProjectError(
            f"{rdir}: no reconstruction yet (georef.json and sparse/ missing)",
            hint=f"run 'railsight reconstruct {project.root}' first",
        )
    return rdir


# --------------------------------------------------------------------------- inputs


@dataclass
class _Model:
    views: list[View]
    points: NDArray[np.float64]  # (N, 3) local
    origin: NDArray[np.float64]
    crs: str


def _read_model(project: Project) -> _Model:
    import pycolmap

    rdir = require_reconstruction(project)
    try:
        georef = json.loads((rdir / "georef.json").read_text(encoding="utf-8"))
        origin = np.asarray(georef["origin"], dtype=np.float64).reshape(3)
        crs = str(georef["crs"])
    except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{rdir / 'georef.json'}: unreadable ({exc.__class__.__name__})", hint="rerun 'railsight reconstruct --force'") from None
    order = {name: i for i, name in enumerate(read_keyframes(project.stage_dir("keyframes") / "keyframes.csv").image.tolist())}
    views: dict[str, View] = {}
    points: list[NDArray[np.float64]] = []
    models = sorted(p for p in (rdir / "sparse").iterdir() if p.is_dir() and (p / "images.bin").is_file())
    if not models:
        raise ProjectError(f"{rdir / 'sparse'}: holds no model", hint=f"rerun 'railsight reconstruct {project.root} --force'")
    for path in models:
        rec = pycolmap.Reconstruction(str(path))
        for img in rec.images.values():
            if not img.has_pose or img.name in views or img.name not in order:
                continue
            cam = rec.cameras[img.camera_id]
            k = np.asarray(cam.calibration_matrix(), dtype=np.float64).copy()
            k[0, 2] -= COLMAP_PIXEL_OFFSET
            k[1, 2] -= COLMAP_PIXEL_OFFSET
            m = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
            views[img.name] = View(img.name, k, m[:, :3].copy(), m[:, 3].copy(), int(cam.width), int(cam.height))
        points.extend(p.xyz for p in rec.points3D.values())
    if len(views) < 2:
        raise ProcessingError(f"{rdir}: fewer than two registered key frames; nothing to project", hint="check the reconstruction")
    ordered = sorted(views.values(), key=lambda v: order[v.name])
    return _Model(ordered, np.asarray(points, dtype=np.float64).reshape(-1, 3), origin, crs)


class _Images:
    """Key-frame images (decoded on demand, LRU-cached) and their feather weights (one per distinct mask)."""

    def __init__(self, kf_dir: Path, views: list[View], cfg: OrthoSettings) -> None:
        self.kf_dir = kf_dir
        self.views = views
        self.cfg = cfg
        self.image = functools.lru_cache(maxsize=cfg.max_cached_images)(self._load)
        self._feathers: dict[bytes, NDArray[np.float32]] = {}
        self._feather_of: dict[int, NDArray[np.float32]] = {}

    def _load(self, i: int) -> NDArray[np.uint8]:
        v = self.views[i]
        path = self.kf_dir / v.name
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"{path}: missing or unreadable key frame", hint="rerun 'railsight keyframes --force'")
        if img.shape[:2] != (v.height, v.width):
            raise InputError(f"{path}: is {img.shape[1]}x{img.shape[0]} but the model's camera is {v.width}x{v.height}")
        return img

    def feather(self, i: int) -> NDArray[np.float32]:
        """Feather weights of view ``i``'s mask (key frames of one video share one mask: computed once)."""
        got = self._feather_of.get(i)
        if got is not None:
            return got
        v = self.views[i]
        mpath = self.kf_dir / "masks" / (Path(v.name).name + ".png")
        if mpath.is_file():
            data = mpath.read_bytes()
        else:
            # No mask: the picture is where the image is not black.
            data = b"image:" + v.name.encode()
        fw = self._feathers.get(data)
        if fw is None:
            if mpath.is_file():
                mask = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
                if mask is None or mask.shape != (v.height, v.width):
                    raise InputError(f"{mpath}: unreadable or not the size of its key frame", hint="rerun 'railsight keyframes --force'")
                valid = mask > 127
            else:
                valid = np.any(self.image(i) > 0, axis=2)
            fw = mask_feather(valid, self.cfg.feather_px)
            self._feathers[data] = fw
        self._feather_of[i] = fw
        return fw


# --------------------------------------------------------------------------- the stage


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Render ``ortho/ortho.tif``, ``ortho/dsm.tif`` and a quick look; see the module docstring.

    Raises
    ------
    ProjectError
        No reconstruction yet.
    ParameterError
        ``ortho.gsd_m`` not positive.
    ProcessingError
        Nothing to project (no motion, no points in the corridor).
    """
    from railsight.stages.chunks import chunk_plan

    if chunk_plan(project, settings) is not None:
        return _mosaic_project_chunks(project, settings)
    started = time.time()
    cfg = settings.ortho
    _check_settings(cfg)
    model = _read_model(project)
    images = _Images(project.stage_dir("keyframes"), model.views, cfg)
    surface, s_range, surf_report = corridor_surface(model.views, model.points, images.image, images.feather, _surface_params(cfg), progress)
    t_surface = time.time() - started
    finest = finest_gsd(surface, s_range, model.views, cfg.half_width_m, cfg.max_range_m)
    warnings = _gsd_warnings(cfg.gsd_m, finest)
    grid, poly = corridor_grid(surface, s_range, model.origin, cfg.half_width_m, cfg.gsd_m)
    tiles = corridor_tiles(grid, poly, surface, model.origin, cfg.tile_px)
    out_dir = project.stage_dir(STAGE.folder)
    t0 = time.time()
    with atomic_dir(out_dir) as tmp:
        totals = _write_tiles(tmp, grid, model, images, surface, s_range, tiles, cfg, progress)
        _quicklook(tmp / "ortho.tif", tmp / "quicklook.png", cfg.quicklook_px)
        t_tiles = time.time() - t0
        summary = _summary(grid, s_range, tiles, finest, totals, time.time() - started, cfg)
        timings = {"surface_s": round(t_surface, 3), "tiles_s": round(t_tiles, 3), **{k: round(v, 3) for k, v in totals.clock.items()}}
        _write_report(tmp / "ortho.json", summary, model, grid, cfg, surf_report, timings)
    if totals.coverage < 0.5:
        warnings.append(f"only {totals.coverage:.0%} of the corridor was seen by a key frame; check ortho.half_width_m and ortho.max_range_m")
    return StageResult(outputs=[out_dir], warnings=warnings, summary=summary)


def _check_settings(cfg: OrthoSettings) -> None:
    """Refuse a GSD that is not a positive number and tiles that are no whole number of GeoTIFF blocks."""
    if not (math.isfinite(cfg.gsd_m) and cfg.gsd_m > 0):
        raise ParameterError(f"ortho.gsd_m {cfg.gsd_m}: must be a positive number of metres", hint="e.g. 0.01")
    if cfg.tile_px % 16:
        raise ParameterError(f"ortho.tile_px {cfg.tile_px}: must be a multiple of 16 (a GeoTIFF block)", hint="e.g. 512")


def _surface_params(cfg: OrthoSettings) -> SurfaceParams:
    """The core's surface parameters from the ``ortho`` settings."""
    rails = RailFitParams(
        gauge_m=cfg.gauge_m, rail_head_width_m=cfg.rail_head_width_m, rail_window_m=cfg.rail_window_m,
        rail_height_m=cfg.rail_height_m, rail_search_m=cfg.rail_search_m, gsd_m=cfg.gsd_m, max_range_m=cfg.max_range_m,
    )
    return SurfaceParams(
        ahead_m=cfg.ahead_m, half_width_m=cfg.half_width_m, ground_cell_m=cfg.ground_cell_m,
        ground_max_above_m=cfg.ground_max_above_m, rails=rails if cfg.rails else None,
    )


def _gsd_warnings(gsd_m: float, finest: float) -> list[str]:
    """A warning when ``gsd_m`` is finer than the key frames support (``finest``: :func:`finest_gsd`)."""
    if not (math.isfinite(finest) and gsd_m < finest):
        return []
    sensible = math.ceil(finest * 1000) / 1000
    return [(
        f"ortho.gsd_m {gsd_m:g} m is finer than the key frames support (median best pixel footprint "
        f"{2 * finest:.4f} m); the finest sensible GSD is about {sensible:g} m"
    )]


def _transform(grid: OrthoGrid) -> Any:
    """The grid's affine transform (north up)."""
    from affine import Affine

    return Affine(grid.gsd, 0.0, grid.x0, 0.0, -grid.gsd, grid.y0)


@dataclass
class _Totals:
    """What the tiles add up to: cells seen and inside the corridor, footprints, and the time per step."""

    covered: int = 0
    inside: int = 0
    footprint_sum: float = 0.0
    clock: dict[str, float] = field(default_factory=lambda: {"fields_s": 0.0, "render_s": 0.0, "write_s": 0.0})

    @property
    def coverage(self) -> float:
        return self.covered / self.inside if self.inside else 0.0


def _write_tiles(
    tmp: Path, grid: OrthoGrid, model: _Model, images: _Images, surface: TrackSurface, s_range: tuple[float, float],
    tiles: list[tuple[int, int, int, int]], cfg: OrthoSettings, progress: Progress,
) -> _Totals:
    """Render the tiles and write ``ortho.tif`` and ``dsm.tif`` (COGs) into ``tmp``."""
    from railsight.io.cog import CogWriter, RasterSpec

    transform = _transform(grid)
    o_spec = RasterSpec(grid.width, grid.height, transform, model.crs, 4, "uint8", None, ["red", "green", "blue", "alpha"], cfg.tile_px)
    d_spec = RasterSpec(grid.width, grid.height, transform, model.crs, 1, "float32", DSM_NODATA, ["gray"], cfg.tile_px)
    params = TileParams(cfg.half_width_m, cfg.max_range_m, cfg.blend_band, cfg.max_range_m + cfg.tile_px * grid.gsd, DSM_NODATA)
    totals = _Totals()

    def render_one(tile: tuple[int, int, int, int]) -> RenderedTile | None:
        return render_ortho_tile(surface, grid, model.origin, s_range, model.views, images.image, images.feather, params, tile)

    workers = cfg.workers or (os.cpu_count() or 1)
    progress.start(float(len(tiles)), "tiles")
    with CogWriter(tmp / "ortho.tif", o_spec) as ortho_w, CogWriter(tmp / "dsm.tif", d_spec) as dsm_w, \
            ThreadPoolExecutor(max_workers=workers) as pool:
        # Tiles render in worker threads (NumPy, OpenCV and GDAL release the GIL), in the order of
        # travel, at most workers + 1 ahead of the writing, which stays in this thread.
        queue: deque[Future[RenderedTile | None]] = deque()
        todo = iter(tiles)
        for tile in todo:
            queue.append(pool.submit(render_one, tile))
            if len(queue) > workers:
                break
        while queue:
            done = queue.popleft().result()
            nxt = next(todo, None)
            if nxt is not None:
                queue.append(pool.submit(render_one, nxt))
            progress.advance(1)
            if done is None:
                continue
            tw = time.time()
            ortho_w.write(done.col, done.row, done.rgba)
            dsm_w.write(done.col, done.row, done.dsm)
            totals.clock["write_s"] += time.time() - tw
            totals.clock["fields_s"] += done.fields_s
            totals.clock["render_s"] += done.render_s
            totals.covered += done.seen
            totals.inside += done.inside
            totals.footprint_sum += done.footprint_sum
        tf = time.time()
    totals.clock["finish_cogs_s"] = time.time() - tf
    return totals


def _summary(
    grid: OrthoGrid, s_range: tuple[float, float], tiles: list[tuple[int, int, int, int]], finest: float, totals: _Totals,
    seconds: float, cfg: OrthoSettings,
) -> dict[str, Any]:
    """The stage's summary (also the head of ``ortho.json``)."""
    length = s_range[1] - s_range[0]
    return {
        "gsd_m": cfg.gsd_m,
        "width_px": grid.width,
        "height_px": grid.height,
        "corridor_length_m": round(length, 3),
        "coverage": round(totals.coverage, 4),
        "tiles": len(tiles),
        "finest_sensible_gsd_m": None if not math.isfinite(finest) else round(finest, 5),
        "mean_footprint_m": round(totals.footprint_sum / totals.covered, 5) if totals.covered else None,
        "seconds": round(seconds, 3),
        "metres_per_second": round(length / seconds, 3) if seconds > 0 else None,
    }


def _write_report(
    path: Path, summary: dict[str, Any], model: _Model, grid: OrthoGrid, cfg: OrthoSettings, surface: dict[str, Any],
    timings: dict[str, float],
) -> None:
    """Write ``ortho.json``: the summary, the georeferencing, the settings, the surface's report and the timings."""
    report = {
        **summary,
        "crs": model.crs,
        "origin": model.origin.tolist(),
        "transform": list(_transform(grid))[:6],
        "dsm_nodata": DSM_NODATA,
        "settings": cfg.model_dump(mode="json"),
        "surface": surface,
        "timings": timings,
        "keyframes": len(model.views),
    }
    path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")


def _quicklook(ortho: Path, out: Path, size: int) -> None:
    """A downsampled PNG of the ortho, read through its overviews (memory stays small)."""
    import rasterio

    with rasterio.open(ortho) as src:
        f = max(1.0, max(src.width, src.height) / size)
        w, h = max(1, int(round(src.width / f))), max(1, int(round(src.height / f)))
        data = src.read(out_shape=(4, h, w), resampling=rasterio.enums.Resampling.average)
    bgra = np.moveaxis(data[[2, 1, 0, 3]], 0, 2)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgra))
    if ok:
        out.write_bytes(buf.tobytes())


def _inputs(project: Project, settings: Settings) -> list[Path]:
    return []


def _mosaic_project_chunks(project: Project, settings: Settings) -> StageResult:
    """``ortho/`` of a project mapped in chunks: the mosaic of the chunks' orthos."""
    from railsight.stages.chunks import chunk_results, read_cores

    cores, _ = read_cores(project, settings.project.crs)
    mapped = [r for r in chunk_results(project) if cores[r.index] is not None]  # chunks with positions
    _written, warnings, summary = mosaic_chunks(
        [r.root / "ortho" / "ortho.tif" for r in mapped], [cores[r.index] for r in mapped], project.stage_dir(STAGE.folder), settings
    )
    return StageResult(outputs=[project.stage_dir(STAGE.folder)], warnings=warnings, summary=summary)


def _applies(project: Project, settings: Settings) -> str | None:
    """No georeferenced model (no GNSS), no orthophoto; a reconstruction already in place is used."""
    from railsight.stages.chunks import chunk_plan
    from railsight.stages.reconstruct import STAGE as RECONSTRUCT

    if chunk_plan(project, settings) is not None:
        return None  # the chunks' orthos are mosaicked
    if (project.stage_dir("reconstruction") / "georef.json").is_file():
        return None
    reason = RECONSTRUCT.applies(project, settings)
    return f"no reconstruction ({reason})" if reason else None


STAGE = Stage(
    name="ortho",
    folder="ortho",
    section="ortho",
    # chunks: in a project mapped in chunks, the chunks' orthos are mosaicked.
    after=("reconstruct", "keyframes", "chunks"),
    inputs=_inputs,
    run=run,
    applies=_applies,
)


# --------------------------------------------------------------------------- chunked runs: the mosaic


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


def _chunk_inputs(chunk_orthos: Sequence[Path], warnings: list[str]) -> tuple[list[_Chunk], str, Any]:
    """The chunks whose ortho exists, checked to share one CRS, band layout and pixel grid."""
    from railsight.core.mosaic import align_grids
    from railsight.io.rasters import raster_meta

    chunks: list[_Chunk] = []
    metas = []
    for i, path in enumerate(chunk_orthos):
        path = Path(path)
        if not path.is_file():
            warnings.append(f"{path}: missing (the chunk failed?); its core is filled from its neighbours where they have data")
            continue
        meta = raster_meta(path)
        if meta.count != 4 or meta.dtype != "uint8":
            raise InputError(f"{path}: {meta.count} band(s) of {meta.dtype}; a chunk ortho is RGBA uint8", hint="rerun the chunk's ortho stage")
        dsm_path: Path | None = path.with_name("dsm.tif")
        nodata = DSM_NODATA
        if not dsm_path.is_file():
            warnings.append(f"{dsm_path}: missing; the mosaic's DSM takes this chunk's core from its neighbours")
            dsm_path = None
        else:
            dmeta = raster_meta(dsm_path)
            if dmeta.count != 1 or (dmeta.width, dmeta.height) != (meta.width, meta.height) or dmeta.transform != meta.transform:
                raise InputError(f"{dsm_path}: not one band on the grid of {path}", hint="rerun the chunk's ortho stage")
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


@dataclass
class _Overlap:
    """Where two neighbouring chunks both have ortho data, gathered tile by tile: pixel count, box, centre."""

    n: int = 0
    col0: int = 1 << 62
    row0: int = 1 << 62
    col1: int = -1
    row1: int = -1
    sum_col: float = 0.0
    sum_row: float = 0.0

    def add(self, both: NDArray[np.bool_], col: int, row: int) -> None:
        rows, cols = np.nonzero(both)
        if not len(rows):
            return
        self.n += len(rows)
        self.col0, self.col1 = min(self.col0, col + int(cols.min())), max(self.col1, col + int(cols.max()))
        self.row0, self.row1 = min(self.row0, row + int(rows.min())), max(self.row1, row + int(rows.max()))
        self.sum_col += float(cols.sum()) + col * len(cols)
        self.sum_row += float(rows.sum()) + row * len(rows)

    def window(self, side: int) -> tuple[int, int, int, int]:
        """``(col, row, w, h)``: the box of the common area, cut to ``side`` around its centre."""
        cc, cr = int(self.sum_col / self.n), int(self.sum_row / self.n)
        c0, c1 = max(self.col0, cc - side // 2), min(self.col1 + 1, cc + side // 2)
        r0, r1 = max(self.row0, cr - side // 2), min(self.row1 + 1, cr + side // 2)
        return c0, r0, c1 - c0, r1 - r0


#: Longest side of the window a seam is measured on (px): a few metres of track are plenty.
SEAM_WINDOW_PX = 768


def _seam(a: _Chunk, b: _Chunk, overlap: _Overlap, grid: Any, reader: Any) -> dict[str, Any]:
    """The seam check of two neighbouring chunks (:func:`railsight.core.mosaic.seam_check`) around the middle of their common area."""
    from railsight.core.mosaic import seam_check

    out: dict[str, Any] = {"chunks": [a.index, b.index], "window": None}
    if overlap.n == 0:
        return out | seam_check(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1), bool), grid.gsd).as_dict()
    col, row, w, h = overlap.window(SEAM_WINDOW_PX)
    out["window"] = [int(col), int(row), int(w), int(h)]
    ra = reader.read(a.ortho, col - a.col, row - a.row, w, h)
    rb = reader.read(b.ortho, col - b.col, row - b.row, w, h)
    valid = (ra[3] > 0) & (rb[3] > 0)
    grey_a = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(ra[:3], 0, 2)), cv2.COLOR_RGB2GRAY)
    grey_b = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(rb[:3], 0, 2)), cv2.COLOR_RGB2GRAY)
    da = db = dv = None
    if a.dsm is not None and b.dsm is not None:
        da = reader.read(a.dsm, col - a.col, row - a.row, w, h, fill=a.dsm_nodata)[0]
        db = reader.read(b.dsm, col - b.col, row - b.row, w, h, fill=b.dsm_nodata)[0]
        dv = (da != a.dsm_nodata) & (db != b.dsm_nodata) & np.isfinite(da) & np.isfinite(db)
    return out | seam_check(grey_a, grey_b, valid, grid.gsd, da, db, dv).as_dict()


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
    difference where both have data.

    Memory stays flat: only the windows of the chunks whose rasters meet the
    tile being written are read, at most a few files are open at once, and the
    two COGs are written block by block (:class:`railsight.io.cog.CogWriter`).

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
    from railsight.core.mosaic import owner_raster, select_sources, tiles_over_cores
    from railsight.io.cog import CogWriter, RasterSpec
    from railsight.io.rasters import WindowReader

    started = time.time()
    cfg = settings.ortho
    if len(chunk_orthos) != len(cores):
        raise ValueError(f"{len(chunk_orthos)} chunk orthos but {len(cores)} cores")
    if cfg.tile_px % 16:
        raise ParameterError(f"ortho.tile_px {cfg.tile_px}: must be a multiple of 16 (a GeoTIFF block)", hint="e.g. 512")
    warnings: list[str] = []
    chunks, crs, grid = _chunk_inputs(chunk_orthos, warnings)
    if abs(grid.gsd - cfg.gsd_m) > 1e-6 * cfg.gsd_m:
        warnings.append(f"the chunk orthos have a GSD of {grid.gsd:g} m, not ortho.gsd_m {cfg.gsd_m:g} m; the mosaic keeps theirs")
    by_index = {c.index: c for c in chunks}
    tile = cfg.tile_px
    tiles = tiles_over_cores(grid, cores, tile)
    import shapely

    tree = shapely.STRtree([c if c is not None else shapely.Point() for c in cores])
    for c in cores:
        if c is not None:
            shapely.prepare(c)  # many contains(tile) tests
    o_spec = RasterSpec(grid.width, grid.height, grid.transform, crs, 4, "uint8", None, ["red", "green", "blue", "alpha"], tile)
    d_spec = RasterSpec(grid.width, grid.height, grid.transform, crs, 1, "float32", DSM_NODATA, ["gray"], tile)
    rects = np.array([[c.col, c.row, c.col + c.width, c.row + c.height] for c in chunks], np.int64)
    ortho_px = dsm_px = filled_px = 0
    overlaps: dict[tuple[int, int], _Overlap] = {}
    core_filled = np.zeros(len(cores), np.int64)  # per core: ortho pixels taken from another chunk
    written = 0
    t0 = time.time()
    import rasterio

    from railsight.io.cog import GDAL_CACHE_MB

    # One bounded GDAL block cache for the reads too (its default is a share of the machine's memory).
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), atomic_dir(out_dir) as tmp, WindowReader(max_open=8) as reader:
        with CogWriter(tmp / "ortho.tif", o_spec) as ortho_w, CogWriter(tmp / "dsm.tif", d_spec) as dsm_w:
            for col, row, w, h in tiles:
                hit = (rects[:, 0] < col + w) & (rects[:, 2] > col) & (rects[:, 1] < row + h) & (rects[:, 3] > row)
                cands = [chunks[k] for k in np.nonzero(hit)[0]]
                if not cands:
                    continue
                transform = grid.window_transform(col, row)
                box = shapely.box(*grid.window_bounds(col, row, w, h))
                near = sorted(int(i) for i in tree.query(box, predicate="intersects"))
                inside = [i for i in near if cores[i].contains(box)]
                if inside:
                    owner = np.full((h, w), inside[0], np.int32)  # the tile lies in one core: no rasterizing
                else:
                    owner = owner_raster(cores, near, transform, (h, w))
                    if not (owner >= 0).any():
                        continue
                rgba = [reader.read(c.ortho, col - c.col, row - c.row, w, h) for c in cands]
                valid = [r[3] > 0 for r in rgba]
                src = select_sources(owner, [c.index for c in cands], valid, cores, transform)
                for k in range(len(cands) - 1):
                    for m in range(k + 1, len(cands)):
                        pair = (cands[k].index, cands[m].index)
                        if pair[1] == pair[0] + 1:
                            overlaps.setdefault(pair, _Overlap()).add(valid[k] & valid[m], col, row)
                with_dsm = [c for c in cands if c.dsm is not None]
                dsms = [reader.read(c.dsm, col - c.col, row - c.row, w, h, fill=c.dsm_nodata)[0] for c in with_dsm]  # type: ignore[arg-type]
                dvalid = [(d != c.dsm_nodata) & np.isfinite(d) for c, d in zip(with_dsm, dsms, strict=True)]
                dsrc = select_sources(owner, [c.index for c in with_dsm], dvalid, cores, transform)
                n_o = int((src >= 0).sum())
                n_d = int((dsrc >= 0).sum())
                if n_o == 0 and n_d == 0:
                    continue  # left sparse: no data
                out = np.zeros((4, h, w), np.uint8)
                dsm = np.full((h, w), DSM_NODATA, np.float32)
                for c, r in zip(cands, rgba, strict=True):
                    sel = src == c.index
                    n = int(np.count_nonzero(sel))
                    if n == h * w:
                        out = r
                    elif n:
                        np.copyto(out, r, where=sel[None])
                    c.ortho_px += n
                for c, d in zip(with_dsm, dsms, strict=True):
                    sel = dsrc == c.index
                    n = int(np.count_nonzero(sel))
                    if n:
                        np.copyto(dsm, d, where=sel)
                    c.dsm_px += n
                ortho_px += n_o
                dsm_px += n_d
                filled = (src >= 0) & (src != owner)
                if filled.any():
                    core_filled += np.bincount(owner[filled], minlength=len(cores))
                    filled_px += int(np.count_nonzero(filled))
                ortho_w.write(col, row, out)
                dsm_w.write(col, row, dsm)
                written += 1
            t_tiles = time.time() - t0
            tf = time.time()
        t_finish = time.time() - tf
        ts = time.time()
        seams = []
        tol_mm = cfg.seam_tolerance_m * 1000.0
        for a, b in zip(chunks, chunks[1:], strict=False):
            if b.index != a.index + 1:
                continue  # a chunk between them is missing: they are no neighbours
            s = _seam(a, b, overlaps.get((a.index, b.index), _Overlap()), grid, reader)
            seams.append(s)
            if s["shift_mm"] is None:
                warnings.append(f"seam {a.ortho} | {b.ortho}: too little common ground to measure ({s['overlap_px']} px)")
                continue
            if s["shift_mm"] > tol_mm or (s["dz_median_mm"] is not None and abs(s["dz_median_mm"]) > tol_mm):
                warnings.append(
                    f"seam {a.ortho} | {b.ortho}: the chunks disagree by {s['shift_mm']:.0f} mm horizontally and "
                    f"{s['dz_median_mm'] if s['dz_median_mm'] is not None else float('nan'):.0f} mm in height "
                    f"(ortho.seam_tolerance_m {cfg.seam_tolerance_m:g}); check their georeferencing (GCPs)"
                )
        t_seams = time.time() - ts
        _quicklook(tmp / "ortho.tif", tmp / "quicklook.png", cfg.quicklook_px)
        seconds = time.time() - started
        shifts = [s["shift_mm"] for s in seams if s["shift_mm"] is not None]
        dzs = [abs(s["dz_median_mm"]) for s in seams if s["dz_median_mm"] is not None]
        summary = {
            "gsd_m": grid.gsd,
            "width_px": grid.width,
            "height_px": grid.height,
            "chunks": len(chunk_orthos),
            "chunks_missing": len(chunk_orthos) - len(chunks),
            "tiles": written,
            "ortho_px": ortho_px,
            "filled_from_neighbours_px": filled_px,
            "seam_max_shift_mm": round(max(shifts), 1) if shifts else None,
            "seam_max_dz_mm": round(max(dzs), 1) if dzs else None,
            "seconds": round(seconds, 3),
        }
        report = {
            **summary,
            "crs": crs,
            "transform": list(grid.transform)[:6],
            "dsm_nodata": DSM_NODATA,
            "dsm_px": dsm_px,
            "sources": [
                {"chunk": i, "ortho": str(p), "present": i in by_index, "core_filled_from_neighbours_px": int(core_filled[i]),
                 **({"offset_px": [by_index[i].col, by_index[i].row], "size_px": [by_index[i].width, by_index[i].height],
                     "ortho_px": by_index[i].ortho_px, "dsm_px": by_index[i].dsm_px, "dsm": str(by_index[i].dsm) if by_index[i].dsm else None}
                    if i in by_index else {})}
                for i, p in enumerate(chunk_orthos)
            ],
            "seams": seams,
            "timings": {"tiles_s": round(t_tiles, 3), "finish_cogs_s": round(t_finish, 3), "seams_s": round(t_seams, 3)},
            "warnings": warnings,
        }
        (tmp / "ortho.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    names = ["ortho.tif", "dsm.tif", "quicklook.png", "ortho.json"]
    return [Path(out_dir) / n for n in names if (Path(out_dir) / n).is_file()], warnings, summary
