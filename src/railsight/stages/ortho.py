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
2. The surface (:mod:`railsight.core.surface`): the sparse points gridded in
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
   feathered at mask edges (:mod:`railsight.core.true_ortho`).  Each tile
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import OrthoSettings, Settings
from railsight.core.surface import (
    RailBand,
    TrackAxis,
    TrackSurface,
    grid_ground,
    locate_rail_edge,
    rail_top_heights,
    track_axis,
)
from railsight.core.true_ortho import RailOccluder, View, footprints, mask_feather, render_tile
from railsight.errors import InputError, ParameterError, ProcessingError, ProjectError
from railsight.io.atomic import atomic_dir
from railsight.io.colmap_model import read_keyframes_csv
from railsight.io.rasters import DSM_NODATA, write_quicklook
from railsight.pipeline import Progress, Stage, StageResult, merge_hook
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["STAGE", "require_reconstruction", "run", "with_gsd"]

#: COLMAP pixel coordinates = OpenCV pixel coordinates + this (see the reconstruct stage).
COLMAP_PIXEL_OFFSET = 0.5


#: The rail tops are smoothed along the line over this length (m): a track's grade changes over hundreds of
#: metres, one 2 m station's estimate scatters by a centimetre, and each mm of height error costs about a mm
#: of gauge in the ortho (both rails' images move sideways).
RAIL_TOP_SMOOTH_M = 10.0
#: Sleeper level = this percentile of the sparse points between the rails (then + ``ortho.rail_height_m``).
#: The points mix sleeper tops and the ballast 3 cm below.  Measured on the 7 matrix campaigns of 32 m that reach ortho
#: (seed 14 after the sparse points 1-2 m up no longer count), against the truth rail tops moved by the
#: model's own height error at the cameras (what the ortho must match): the 85th percentile's mean
#: error per campaign is -6..+12 mm, the 60th's -19..-4 mm, the 95th's +4..+24 mm.
SLEEPER_PERCENTILE = 85.0


def with_gsd(settings: Settings, gsd_m: float) -> Settings:
    """``settings`` with ``ortho.gsd_m`` replaced (the file is not touched).

    Raises
    ------
    ParameterError
        If ``gsd_m`` is not a positive number.
    """
    if not (isinstance(gsd_m, (int, float)) and math.isfinite(gsd_m) and gsd_m > 0):
        raise ParameterError(f"--gsd {gsd_m}: the ground sampling distance must be a positive number of metres", hint="e.g. --gsd 0.01")
    section = OrthoSettings.model_validate({**settings.ortho.model_dump(), "gsd_m": float(gsd_m)})
    return settings.model_copy(update={"ortho": section})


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
    rows = read_keyframes_csv(project.stage_dir("keyframes") / "keyframes.csv")
    order = {r["image"]: i for i, r in enumerate(rows)}
    views: dict[str, View] = {}
    points = []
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


# --------------------------------------------------------------------------- surface model


def _candidates(views: list[View], centre: NDArray, radius: float) -> list[int]:
    """Views whose camera is within ``radius`` (horizontally) of ``centre`` and which look towards it."""
    out = []
    for i, v in enumerate(views):
        c = v.center
        rel = np.array([centre[0] - c[0], centre[1] - c[1]])
        if np.hypot(*rel) <= radius and (v.R[2, 0] * rel[0] + v.R[2, 1] * rel[1]) > -radius * 0.25:
            out.append(i)
    return out


def _fit_rails(
    axis: TrackAxis, s_pts: NDArray, d_pts: NDArray, z_pts: NDArray, ground: Any, model: _Model, images: _Images,
    cfg: OrthoSettings, s_range: tuple[float, float], progress: Progress,
) -> tuple[tuple[RailBand, ...], dict[str, Any]]:
    """Rail heads: top heights from the points, running edges measured in rail-top strips."""
    half = 0.5 * cfg.gauge_m
    head = cfg.rail_head_width_m
    step_s = cfg.rail_window_m
    stations = np.arange(s_range[0] + 0.5 * step_s, s_range[1], step_s)
    if len(stations) < 2:
        stations = np.array([s_range[0], s_range[1]])
    top = rail_top_heights(s_pts, d_pts, z_pts, stations, ground, half, head, cfg.rail_height_m, cfg.rail_window_m,
                           level_percentile=SLEEPER_PERCENTILE, smooth_m=RAIL_TOP_SMOOTH_M)
    samp = 0.004  # across the track: a fraction of the head width
    along = max(cfg.gsd_m * 2, 0.02)
    sides = (("left", 1.0), ("right", -1.0))
    # Offsets sampled across each rail: the nominal running edge +- the search, plus the head outward.
    dds = [np.arange(half - cfg.rail_search_m, half + cfg.rail_search_m + head + 1e-9, samp)]
    dds.append(-dds[0][::-1])
    dd = np.concatenate(dds)
    split = len(dds[0])
    edges = np.full((2, len(stations)), np.nan)
    scores = np.zeros((2, len(stations)))
    report: dict[str, Any] = {"stations": stations.round(3).tolist(), "top_local_m": top.round(4).tolist()}
    progress.start(float(len(stations)), "rail heads")
    for k, st in enumerate(stations):
        # One strip across both rails at rail-top height: the heads show at their true offsets there.
        ss = np.arange(st - 0.5 * cfg.rail_window_m, st + 0.5 * cfg.rail_window_m, along)
        S, D = np.meshgrid(ss, dd, indexing="ij")
        x, y = axis.to_world(S, D)
        z = np.full(S.shape, top[k], np.float32)
        cand = _candidates(model.views, np.array([float(np.mean(x)), float(np.mean(y))]), cfg.max_range_m + cfg.rail_window_m)
        res = render_tile(x.astype(np.float32), y.astype(np.float32), z, model.views, cand, images.image, images.feather,
                          cfg.max_range_m, 0.0, coarse=4)
        progress.advance(1)
        if not res.alpha.any():
            continue
        grey = cv2.cvtColor(np.clip(res.bgr, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float64)
        for j, (cols, (_, sign)) in enumerate(zip((slice(0, split), slice(split, None)), sides, strict=True)):
            ok = res.alpha[:, cols].all(axis=1)  # along-track positions seen across the whole rail strip
            if ok.sum() < 5:
                continue
            profile = np.median(grey[ok][:, cols], axis=0)
            edges[j, k], scores[j, k] = locate_rail_edge(profile, samp, float(dd[cols][0]), head, +1 if sign > 0 else -1)
    bands: list[RailBand] = []
    for j, (side, sign) in enumerate(sides):
        e, sc = edges[j], scores[j]
        # Robust smoothing along the line: outliers (a target, a shadow) against the running median.
        good = np.isfinite(e) & (sc > 0)
        if good.sum() >= 3:
            from scipy.ndimage import median_filter

            filled = np.interp(stations, stations[good], e[good])
            med = median_filter(filled, size=min(5, len(filled)), mode="nearest")
            good &= np.abs(e - med) <= 0.02
        inner = np.interp(stations, stations[good], e[good]) if good.any() else np.full(len(stations), sign * half)
        bands.append(RailBand(stations, inner, inner + sign * head, top))
        report[side] = {"running_edge_m": np.round(inner, 4).tolist(), "measured": int(good.sum()), "score": np.round(sc, 2).tolist()}
    return tuple(bands), report


def _surface(model: _Model, images: _Images, cfg: OrthoSettings, progress: Progress) -> tuple[TrackSurface, tuple[float, float], dict[str, Any]]:
    centres = np.array([v.center for v in model.views])
    try:
        axis = track_axis(centres, ahead_m=cfg.ahead_m + 1.0, behind_m=2.0)
    except ValueError:
        raise ProcessingError("the key frames' cameras do not move; no corridor to map", hint="check the reconstruction") from None
    s_cam, _ = axis.to_track(centres[:, 0], centres[:, 1])
    s_range = (float(np.min(s_cam)), float(np.max(s_cam)) + cfg.ahead_m)
    width = cfg.half_width_m + 0.5
    if len(model.points):
        sp, dp = axis.to_track(model.points[:, 0], model.points[:, 1])
        zp = model.points[:, 2]
        keep = (np.abs(dp) <= width + 1.0) & (sp >= s_range[0] - 2) & (sp <= s_range[1] + 2)
        sp, dp, zp = sp[keep], dp[keep], zp[keep]
    else:
        sp = dp = zp = np.zeros(0)
    if len(sp) < 10:
        raise ProcessingError(
            f"only {len(sp)} sparse point(s) inside the corridor; no surface to project on",
            hint="check the reconstruction, or widen ortho.half_width_m",
        )
    ground = grid_ground(sp, dp, zp, (s_range[0] - 1, s_range[1] + 1), width, cfg.ground_cell_m, cfg.ground_max_above_m)
    rails: tuple[RailBand, ...] = ()
    report: dict[str, Any] = {"points": int(len(sp))}
    if cfg.rails:
        rails, report["rails"] = _fit_rails(axis, sp, dp, zp, ground, model, images, cfg, s_range, progress)
    return TrackSurface(axis, ground, rails), s_range, report


# --------------------------------------------------------------------------- grid and tiles


@dataclass(frozen=True)
class _Grid:
    x0: float  # absolute easting of the left edge
    y0: float  # absolute northing of the top edge
    gsd: float
    width: int
    height: int


def _grid(surface: TrackSurface, s_range: tuple[float, float], origin: NDArray, cfg: OrthoSettings) -> tuple[_Grid, Any]:
    import shapely

    ss = np.arange(s_range[0], s_range[1] + 0.5, 0.5)
    xl, yl = surface.axis.to_world(ss, np.full_like(ss, cfg.half_width_m))
    xr, yr = surface.axis.to_world(ss, np.full_like(ss, -cfg.half_width_m))
    ring = np.concatenate([np.stack([xl, yl], 1), np.stack([xr, yr], 1)[::-1]])
    poly = shapely.make_valid(shapely.Polygon(ring + origin[:2]))
    minx, miny, maxx, maxy = poly.bounds
    g = cfg.gsd_m
    x0, y1 = math.floor(minx / g) * g, math.ceil(maxy / g) * g
    w = int(math.ceil((maxx - x0) / g))
    h = int(math.ceil((y1 - miny) / g))
    return _Grid(x0, y1, g, w, h), poly


def _finest_gsd(surface: TrackSurface, s_range: tuple[float, float], views: list[View], cfg: OrthoSettings) -> float:
    """Half the median best pixel footprint over the corridor (finer GSDs add no detail).

    Sampled across the corridor at (at most) 100 stations along it, each against the key frames near it.
    """
    ss = np.linspace(s_range[0], s_range[1], int(min(100, max(2, (s_range[1] - s_range[0]) // 1.0))))
    dd = np.linspace(-cfg.half_width_m, cfg.half_width_m, 9)
    best = []
    for st in ss:
        S, D = np.full(len(dd), st), dd
        x, y = surface.axis.to_world(S, D)
        z = surface.heights(S, D)
        b = np.full(len(dd), np.inf, np.float32)
        for i in _candidates(views, np.array([float(np.mean(x)), float(np.mean(y))]), cfg.max_range_m + cfg.half_width_m):
            fp, _, _ = footprints(views[i], x.astype(np.float32), y.astype(np.float32), z, cfg.max_range_m)
            b = np.minimum(b, fp)
        best.append(b)
    allb = np.concatenate(best)
    seen = np.isfinite(allb)
    return float(0.5 * np.median(allb[seen])) if seen.any() else math.nan


@dataclass
class _TileFields:
    """Per-cell fields of a tile: model coordinates, track coordinates, axis normal, surface, rails."""

    x: NDArray[np.float32]
    y: NDArray[np.float32]
    s: NDArray[np.float64]
    d: NDArray[np.float32]
    normal: NDArray[np.float32]
    z: NDArray[np.float32]
    rails: list[RailOccluder]


def _tile_fields(
    surface: TrackSurface, grid: _Grid, origin: NDArray, col: int, row: int, w: int, h: int, coarse: int = 16
) -> _TileFields:
    """A tile's per-cell fields.

    The smooth ones (track coordinates, normal, ground height, the rail bands' edges and tops, all
    smooth functions of position) are computed on every ``coarse``-th cell and interpolated
    bilinearly; only the surface's steps at the rail heads are decided per cell.
    """
    g = grid.gsd
    cx = ((grid.x0 - origin[0]) + (col + np.arange(w) + 0.5) * g).astype(np.float32)
    cy = ((grid.y0 - origin[1]) - (row + np.arange(h) + 0.5) * g).astype(np.float32)
    X, Y = np.meshgrid(cx, cy)
    ci = np.unique(np.concatenate([np.arange(0, h, coarse), [h - 1]]))
    cj = np.unique(np.concatenate([np.arange(0, w, coarse), [w - 1]]))
    Sc, Dc = surface.axis.to_track(cx[cj][None, :].repeat(len(ci), 0).astype(np.float64), cy[ci][:, None].repeat(len(cj), 1).astype(np.float64))
    _, _, Nc = surface.axis.frame_at(Sc.ravel())
    s_ref = float(Sc.mean())
    channels = [Sc - s_ref, Dc, Nc[:, 0].reshape(Sc.shape), Nc[:, 1].reshape(Sc.shape), surface.ground.height(Sc, Dc)]
    for band in surface.rails:
        channels.extend(band.at(Sc))
    # Fractional coarse-grid coordinates of every cell.
    fi = np.interp(np.arange(h), ci, np.arange(len(ci))).astype(np.float32)
    fj = np.interp(np.arange(w), cj, np.arange(len(cj))).astype(np.float32)
    FJ, FI = np.meshgrid(fj, fi)
    ups = []
    for k in range(0, len(channels), 4):
        # Chainage relative to the tile's mean keeps float32 interpolation exact to micrometres.
        src = np.ascontiguousarray(np.stack(channels[k : k + 4], axis=-1).astype(np.float32))
        up = cv2.remap(src, FJ, FI, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ups.extend([up] if up.ndim == 2 else [up[..., i] for i in range(up.shape[-1])])
    S = ups[0].astype(np.float64) + s_ref
    D = ups[1]
    Z = ups[4]
    rails = []
    for r in range(len(surface.rails)):
        low, high, top = ups[5 + 3 * r : 8 + 3 * r]
        Z = np.where((D >= low) & (D <= high), top, Z)
        rails.append(RailOccluder(low, high, top))
    return _TileFields(X, Y, S, D, np.stack([ups[2], ups[3]]), Z.astype(np.float32), rails)


def _tiles(grid: _Grid, poly: Any, surface: TrackSurface, origin: NDArray, tile: int) -> list[tuple[int, int, int, int]]:
    """Tiles (col, row, w, h) that meet the corridor, in the order of travel."""
    import shapely

    out = []
    for row in range(0, grid.height, tile):
        for col in range(0, grid.width, tile):
            w, h = min(tile, grid.width - col), min(tile, grid.height - row)
            x0 = grid.x0 + col * grid.gsd
            y1 = grid.y0 - row * grid.gsd
            if poly.intersects(shapely.box(x0, y1 - h * grid.gsd, x0 + w * grid.gsd, y1)):
                out.append((col, row, w, h))
    centres = np.array([[grid.x0 + (c + w / 2) * grid.gsd - origin[0], grid.y0 - (r + h / 2) * grid.gsd - origin[1]] for c, r, w, h in out])
    if len(out):
        s, _ = surface.axis.to_track(centres[:, 0], centres[:, 1])
        out = [out[i] for i in np.argsort(s, kind="stable")]
    return out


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
    from railsight.io.cog import CogWriter, RasterSpec

    started = time.time()
    cfg = settings.ortho
    if not (math.isfinite(cfg.gsd_m) and cfg.gsd_m > 0):
        raise ParameterError(f"ortho.gsd_m {cfg.gsd_m}: must be a positive number of metres", hint="e.g. 0.01")
    if cfg.tile_px % 16:
        raise ParameterError(f"ortho.tile_px {cfg.tile_px}: must be a multiple of 16 (a GeoTIFF block)", hint="e.g. 512")
    model = _read_model(project)
    images = _Images(project.stage_dir("keyframes"), model.views, cfg)
    warnings: list[str] = []
    surface, s_range, surf_report = _surface(model, images, cfg, progress)
    t_surface = time.time() - started
    finest = _finest_gsd(surface, s_range, model.views, cfg)
    if math.isfinite(finest) and cfg.gsd_m < finest:
        sensible = math.ceil(finest * 1000) / 1000
        warnings.append(
            f"ortho.gsd_m {cfg.gsd_m:g} m is finer than the key frames support (median best pixel footprint "
            f"{2 * finest:.4f} m); the finest sensible GSD is about {sensible:g} m"
        )
    grid, poly = _grid(surface, s_range, model.origin, cfg)
    from affine import Affine

    transform = Affine(grid.gsd, 0.0, grid.x0, 0.0, -grid.gsd, grid.y0)
    tiles = _tiles(grid, poly, surface, model.origin, cfg.tile_px)
    out_dir = project.stage_dir(STAGE.folder)
    o_spec = RasterSpec(grid.width, grid.height, transform, model.crs, 4, "uint8", None, ["red", "green", "blue", "alpha"], cfg.tile_px)
    d_spec = RasterSpec(grid.width, grid.height, transform, model.crs, 1, "float32", DSM_NODATA, ["gray"], cfg.tile_px)
    radius = cfg.max_range_m + cfg.tile_px * grid.gsd
    covered = 0
    inside = 0
    fp_sum = 0.0
    t0 = time.time()
    clock = {"fields_s": 0.0, "render_s": 0.0, "write_s": 0.0}

    def render_one(tile: tuple[int, int, int, int]) -> tuple[Any, ...] | None:
        col, row, w, h = tile
        ta = time.time()
        f = _tile_fields(surface, grid, model.origin, col, row, w, h)
        corridor = (np.abs(f.d) <= cfg.half_width_m) & (f.s >= s_range[0]) & (f.s <= s_range[1])
        if not corridor.any():
            return None
        centre = np.array([float(f.x[h // 2, w // 2]), float(f.y[h // 2, w // 2])])
        cand = _candidates(model.views, centre, radius)
        tb = time.time()
        res = render_tile(f.x, f.y, f.z, model.views, cand, images.image, images.feather, cfg.max_range_m,
                          cfg.blend_band, f.d, f.normal, f.rails, valid=corridor)
        tc = time.time()
        alpha = res.alpha & corridor
        rgba = np.zeros((4, h, w), np.uint8)
        rgba[:3] = np.moveaxis(np.clip(np.rint(res.bgr[..., ::-1]), 0, 255).astype(np.uint8), 2, 0)
        rgba[:3, ~alpha] = 0
        rgba[3] = alpha.astype(np.uint8) * 255
        dsm = np.where(corridor, f.z + np.float32(model.origin[2]), np.float32(DSM_NODATA))
        fp = float(np.nansum(np.where(alpha, res.footprint, 0.0)))
        return col, row, rgba, dsm, int(alpha.sum()), int(corridor.sum()), fp, tb - ta, tc - tb

    workers = cfg.workers or (os.cpu_count() or 1)
    with atomic_dir(out_dir) as tmp:
        progress.start(float(len(tiles)), "tiles")
        with CogWriter(tmp / "ortho.tif", o_spec) as ortho_w, CogWriter(tmp / "dsm.tif", d_spec) as dsm_w, \
                ThreadPoolExecutor(max_workers=workers) as pool:
            # Tiles render in worker threads (NumPy, OpenCV and GDAL release the GIL), in the order of
            # travel, at most workers + 1 ahead of the writing, which stays in this thread.
            queue: deque[Future[tuple[Any, ...] | None]] = deque()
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
                col, row, rgba, dsm, n_alpha, n_in, fp, t_fields, t_render = done
                tw = time.time()
                ortho_w.write(col, row, rgba)
                dsm_w.write(col, row, dsm)
                clock["write_s"] += time.time() - tw
                clock["fields_s"] += t_fields
                clock["render_s"] += t_render
                covered += n_alpha
                inside += n_in
                fp_sum += fp
            tf = time.time()
        clock["finish_cogs_s"] = time.time() - tf
        write_quicklook(tmp / "ortho.tif", tmp / "quicklook.png", cfg.quicklook_px)
        t_tiles = time.time() - t0
        seconds = time.time() - started
        length = s_range[1] - s_range[0]
        coverage = covered / inside if inside else 0.0
        summary = {
            "gsd_m": cfg.gsd_m,
            "width_px": grid.width,
            "height_px": grid.height,
            "corridor_length_m": round(length, 3),
            "coverage": round(coverage, 4),
            "tiles": len(tiles),
            "finest_sensible_gsd_m": None if not math.isfinite(finest) else round(finest, 5),
            "mean_footprint_m": round(fp_sum / covered, 5) if covered else None,
            "seconds": round(seconds, 3),
            "metres_per_second": round(length / seconds, 3) if seconds > 0 else None,
        }
        report = {
            **summary,
            "crs": model.crs,
            "origin": model.origin.tolist(),
            "transform": list(transform)[:6],
            "dsm_nodata": DSM_NODATA,
            "settings": cfg.model_dump(mode="json"),
            "surface": surf_report,
            "timings": {"surface_s": round(t_surface, 3), "tiles_s": round(t_tiles, 3), **{k: round(v, 3) for k, v in clock.items()}},
            "keyframes": len(model.views),
        }
        (tmp / "ortho.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    if coverage < 0.5:
        warnings.append(f"only {coverage:.0%} of the corridor was seen by a key frame; check ortho.half_width_m and ortho.max_range_m")
    return StageResult(outputs=[out_dir], warnings=warnings, summary=summary)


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
