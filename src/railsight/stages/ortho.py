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

Chunked runs: the stage's merge hook (:mod:`railsight.stages.merge.ortho`)
mosaics the chunks' ``ortho.tif`` and ``dsm.tif`` into the same four outputs.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections import deque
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
from railsight.io.rasters import DSM_NODATA, write_quicklook
from railsight.pipeline import Progress, Stage, StageResult, merge_hook
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["STAGE", "require_reconstruction", "run"]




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
        return np.asarray(img, dtype=np.uint8)  # IMREAD_COLOR gives uint8: no copy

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
        write_quicklook(tmp / "ortho.tif", tmp / "quicklook.png", cfg.quicklook_px)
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
        workers=_workers(cfg),
    )
    return SurfaceParams(
        ahead_m=cfg.ahead_m, half_width_m=cfg.half_width_m, ground_cell_m=cfg.ground_cell_m,
        ground_max_above_m=cfg.ground_max_above_m, rails=rails if cfg.rails else None,
    )


def _workers(cfg: OrthoSettings) -> int:
    """Threads for the rail strips and the tiles: ``ortho.workers``, 0 meaning one per CPU core."""
    return cfg.workers or (os.cpu_count() or 1)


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

    workers = _workers(cfg)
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


def _inputs(project: Project, settings: Settings) -> list[Path]:
    return []


def _reconstructed(project: Project) -> bool:
    """A reconstruction already in place is used (whether or not the pipeline made it)."""
    return (project.stage_dir("reconstruction") / "georef.json").is_file()


STAGE = Stage(
    name="ortho",
    folder="ortho",
    section="ortho",
    # chunks: in a project mapped in chunks, the chunks' orthos are mosaicked.
    after=("reconstruct", "keyframes", "chunks"),
    inputs=_inputs,
    run=run,
    # No georeferenced model (no GNSS), no orthophoto.
    needs=("reconstruct",),
    present=_reconstructed,
    needs_reason="no reconstruction ({reason})",
    merge=merge_hook("railsight.stages.merge.ortho"),
)
