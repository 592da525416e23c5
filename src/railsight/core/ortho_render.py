"""The true ortho over a corridor: its surface, grid and tiles, and one tile rendered (the ``ortho`` stage's mathematics).

* :func:`corridor_surface` — the track axis from the cameras' path, the
  ground grid from the sparse points, and (optionally) the rail heads fitted
  in rendered strips (:func:`fit_rail_bands`);
* :func:`corridor_grid`, :func:`corridor_tiles` — the north-up grid over the
  corridor and its tiles in the order of travel;
* :func:`finest_gsd` — the finest GSD the key frames support;
* :func:`tile_fields`, :func:`render_ortho_tile` — one tile's per-cell
  fields and its RGBA and DSM (:func:`railsight.core.true_ortho.render_tile`).

Everything works on arrays in the model's local frame (absolute coordinates
are ``origin`` plus local ones); the caller supplies the key-frame images and
their feather maps as callables.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.surface import (
    RailBand,
    TrackAxis,
    TrackSurface,
    grid_ground,
    locate_rail_edge,
    rail_top_heights,
    track_axis,
)
from railsight.core.true_ortho import RailOccluder, View, footprints, render_tile
from railsight.errors import ProcessingError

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

ImageOf = Callable[[int], NDArray[np.uint8]]
FeatherOf = Callable[[int], NDArray[np.float32]]


class Steps(Protocol):
    """Where a long computation reports its steps (a stage's progress bar)."""

    def start(self, total: float | None, description: str) -> None: ...

    def advance(self, amount: float = 1.0) -> None: ...


@dataclass(frozen=True)
class RailFitParams:
    """Fitting the rail heads (:func:`fit_rail_bands`); lengths in metres.

    Attributes
    ----------
    gauge_m, rail_head_width_m
        Nominal gauge and head width.
    rail_window_m
        Length of the strip rendered per station (and the stations' spacing).
    rail_height_m
        Rail top above sleeper level.
    rail_search_m
        How far from nominal the running edge is searched.
    gsd_m
        The ortho's GSD (the strips are sampled at least twice as coarse along the track).
    max_range_m
        Farthest a key frame is used.
    workers
        Threads rendering the strips (each station's strip is independent of the others).
    """

    gauge_m: float
    rail_head_width_m: float
    rail_window_m: float
    rail_height_m: float
    rail_search_m: float
    gsd_m: float
    max_range_m: float
    workers: int = 1


@dataclass(frozen=True)
class SurfaceParams:
    """The corridor's surface model (:func:`corridor_surface`); lengths in metres.

    Attributes
    ----------
    ahead_m
        How far beyond the last camera the corridor reaches.
    half_width_m
        Half the corridor's width.
    ground_cell_m, ground_max_above_m
        The ground grid's cell and the highest a point may stand above its cell's ground.
    rails
        Whether the rail heads are part of the surface (None: not).
    """

    ahead_m: float
    half_width_m: float
    ground_cell_m: float
    ground_max_above_m: float
    rails: RailFitParams | None


@dataclass(frozen=True)
class TileParams:
    """Rendering one tile (:func:`render_ortho_tile`).

    Attributes
    ----------
    half_width_m
        Half the corridor's width.
    max_range_m
        Farthest a key frame is used.
    blend_band
        Views whose footprint is within this of the best one are blended.
    radius_m
        Cameras within this of the tile's centre are candidates.
    dsm_nodata
        The DSM's value outside the corridor.
    """

    half_width_m: float
    max_range_m: float
    blend_band: float
    radius_m: float
    dsm_nodata: float


def views_near(views: list[View], centre: NDArray, radius: float) -> list[int]:
    """Views whose camera is within ``radius`` (horizontally) of ``centre`` and which look towards it."""
    if not views:
        return []
    c = np.array([v.center[:2] for v in views])
    fwd = np.array([v.R[2, :2] for v in views])
    rel = np.asarray(centre, dtype=np.float64)[:2] - c
    ok = (np.hypot(rel[:, 0], rel[:, 1]) <= radius) & ((fwd[:, 0] * rel[:, 0] + fwd[:, 1] * rel[:, 1]) > -radius * 0.25)
    return np.flatnonzero(ok).tolist()


def fit_rail_bands(
    axis: TrackAxis, s_pts: NDArray, d_pts: NDArray, z_pts: NDArray, ground: Any, views: list[View], image: ImageOf,
    feather: FeatherOf, cfg: RailFitParams, s_range: tuple[float, float], progress: Steps,
) -> tuple[tuple[RailBand, ...], dict[str, Any]]:
    """Rail heads: top heights from the points, running edges measured in rail-top strips.

    Returns
    -------
    bands
        The left and right rails' bands.
    report
        The stations, top heights and per side the running edges, how many measured, and their scores.
    """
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

    def measure(k: int) -> list[tuple[float, float]]:
        """Station ``k``'s running edges and scores per side (NaN, 0 where unseen)."""
        st = stations[k]
        # One strip across both rails at rail-top height: the heads show at their true offsets there.
        ss = np.arange(st - 0.5 * cfg.rail_window_m, st + 0.5 * cfg.rail_window_m, along)
        S, D = np.meshgrid(ss, dd, indexing="ij")
        x, y = axis.to_world(S, D)
        z = np.full(S.shape, top[k], np.float32)
        cand = views_near(views, np.array([float(np.mean(x)), float(np.mean(y))]), cfg.max_range_m + cfg.rail_window_m)
        res = render_tile(x.astype(np.float32), y.astype(np.float32), z, views, cand, image, feather,
                          cfg.max_range_m, 0.0, coarse=4)
        got = [(math.nan, 0.0), (math.nan, 0.0)]
        if not res.alpha.any():
            return got
        grey = cv2.cvtColor(np.clip(res.bgr, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float64)
        for j, (cols, (_, sign)) in enumerate(zip((slice(0, split), slice(split, None)), sides, strict=True)):
            ok = res.alpha[:, cols].all(axis=1)  # along-track positions seen across the whole rail strip
            if ok.sum() < 5:
                continue
            profile = np.median(grey[ok][:, cols], axis=0)
            got[j] = locate_rail_edge(profile, samp, float(dd[cols][0]), head, +1 if sign > 0 else -1)
        return got

    progress.start(float(len(stations)), "rail heads")
    # The strips render in threads (NumPy and OpenCV release the GIL).  Last station first: the tiles,
    # rendered next in the order of travel, then find the first key frames still decoded in the cache.
    order = list(range(len(stations)))[::-1]
    with ThreadPoolExecutor(max_workers=max(1, cfg.workers)) as pool:
        for k, got in zip(order, pool.map(measure, order), strict=True):
            for j, (edge, score) in enumerate(got):
                edges[j, k], scores[j, k] = edge, score
            progress.advance(1)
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


def corridor_surface(
    views: list[View], points: NDArray[np.float64], image: ImageOf, feather: FeatherOf, cfg: SurfaceParams, progress: Steps,
) -> tuple[TrackSurface, tuple[float, float], dict[str, Any]]:
    """The surface the ortho is projected on: track axis, ground and (with ``cfg.rails``) the rail heads.

    Parameters
    ----------
    views
        The key frames, in travel order.
    points
        ``(N, 3)`` sparse points (local frame).
    image, feather
        View index to its image and to its feather weights.
    cfg
        The corridor's extent and the ground grid.
    progress
        Steps of the rail fit.

    Returns
    -------
    surface
        The track surface.
    s_range
        The corridor's chainage range on the track axis.
    report
        The points used and (with rails) the rail fit's report.

    Raises
    ------
    ProcessingError
        The cameras do not move, or fewer than 10 sparse points lie in the corridor.
    """
    centres = np.array([v.center for v in views])
    try:
        axis = track_axis(centres, ahead_m=cfg.ahead_m + 1.0, behind_m=2.0)
    except ValueError:
        raise ProcessingError("the key frames' cameras do not move; no corridor to map", hint="check the reconstruction") from None
    s_cam, _ = axis.to_track(centres[:, 0], centres[:, 1])
    s_range = (float(np.min(s_cam)), float(np.max(s_cam)) + cfg.ahead_m)
    width = cfg.half_width_m + 0.5
    if len(points):
        sp, dp = axis.to_track(points[:, 0], points[:, 1])
        zp = points[:, 2]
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
    report: dict[str, Any] = {"points": len(sp)}
    if cfg.rails is not None:
        rails, report["rails"] = fit_rail_bands(axis, sp, dp, zp, ground, views, image, feather, cfg.rails, s_range, progress)
    return TrackSurface(axis, ground, rails), s_range, report


# --------------------------------------------------------------------------- grid and tiles


@dataclass(frozen=True)
class OrthoGrid:
    """The ortho's north-up grid (absolute coordinates)."""

    x0: float  # absolute easting of the left edge
    y0: float  # absolute northing of the top edge
    gsd: float
    width: int
    height: int


def corridor_grid(
    surface: TrackSurface, s_range: tuple[float, float], origin: NDArray, half_width_m: float, gsd_m: float
) -> tuple[OrthoGrid, Any]:
    """The grid (on multiples of ``gsd_m``) over the corridor, and the corridor as a shapely polygon (absolute)."""
    import shapely

    ss = np.arange(s_range[0], s_range[1] + 0.5, 0.5)
    xl, yl = surface.axis.to_world(ss, np.full_like(ss, half_width_m))
    xr, yr = surface.axis.to_world(ss, np.full_like(ss, -half_width_m))
    ring = np.concatenate([np.stack([xl, yl], 1), np.stack([xr, yr], 1)[::-1]])
    poly = shapely.make_valid(shapely.Polygon(ring + origin[:2]))
    minx, miny, maxx, maxy = poly.bounds
    g = gsd_m
    x0, y1 = math.floor(minx / g) * g, math.ceil(maxy / g) * g
    w = math.ceil((maxx - x0) / g)
    h = math.ceil((y1 - miny) / g)
    return OrthoGrid(x0, y1, g, w, h), poly


def finest_gsd(
    surface: TrackSurface, s_range: tuple[float, float], views: list[View], half_width_m: float, max_range_m: float
) -> float:
    """Half the median best pixel footprint over the corridor (finer GSDs add no detail).

    Sampled across the corridor at (at most) 100 stations along it, each against the key frames near it.
    """
    ss = np.linspace(s_range[0], s_range[1], int(min(100, max(2, (s_range[1] - s_range[0]) // 1.0))))
    dd = np.linspace(-half_width_m, half_width_m, 9)
    S, D = np.meshgrid(ss, dd, indexing="ij")
    x, y = surface.axis.to_world(S, D)
    z = surface.heights(S, D)
    xf, yf = x.astype(np.float32), y.astype(np.float32)
    # Which views serve which station (as per station before), then each view once over all its stations.
    serves = np.zeros((len(views), len(ss)), bool)
    for k in range(len(ss)):
        serves[views_near(views, np.array([float(np.mean(x[k])), float(np.mean(y[k]))]), max_range_m + half_width_m), k] = True
    best = np.full(S.shape, np.inf, np.float32)
    for i in np.flatnonzero(serves.any(axis=1)):
        rows = np.flatnonzero(serves[i])
        fp, _, _ = footprints(views[i], xf[rows], yf[rows], z[rows], max_range_m)
        best[rows] = np.minimum(best[rows], fp)
    allb = best.ravel()
    seen = np.isfinite(allb)
    return float(0.5 * np.median(allb[seen])) if seen.any() else math.nan


@dataclass
class TileFields:
    """Per-cell fields of a tile: model coordinates, track coordinates, axis normal, surface, rails."""

    x: NDArray[np.float32]
    y: NDArray[np.float32]
    s: NDArray[np.float64]
    d: NDArray[np.float32]
    normal: NDArray[np.float32]
    z: NDArray[np.float32]
    rails: list[RailOccluder]


def tile_fields(
    surface: TrackSurface, grid: OrthoGrid, origin: NDArray, col: int, row: int, w: int, h: int, coarse: int = 16
) -> TileFields:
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
    channels: list[NDArray[Any]] = [Sc - s_ref, Dc, Nc[:, 0].reshape(Sc.shape), Nc[:, 1].reshape(Sc.shape), surface.ground.height(Sc, Dc)]
    for band in surface.rails:
        channels.extend(band.at(Sc))
    # Fractional coarse-grid coordinates of every cell.
    fi = np.interp(np.arange(h), ci, np.arange(len(ci))).astype(np.float32)
    fj = np.interp(np.arange(w), cj, np.arange(len(cj))).astype(np.float32)
    FJ, FI = np.meshgrid(fj, fi)
    ups: list[NDArray[Any]] = []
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
    return TileFields(X, Y, S, D, np.stack([ups[2], ups[3]]), Z.astype(np.float32), rails)


def corridor_tiles(grid: OrthoGrid, poly: Any, surface: TrackSurface, origin: NDArray, tile: int) -> list[tuple[int, int, int, int]]:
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


# --------------------------------------------------------------------------- one tile


@dataclass
class RenderedTile:
    """One tile of the ortho and the DSM, and what it adds to the coverage figures.

    Attributes
    ----------
    col, row
        The tile's top-left cell in the grid.
    rgba
        ``(4, h, w)`` uint8: red, green, blue, alpha (255 where a key frame saw the corridor).
    dsm
        ``(h, w)`` float32 absolute heights (``dsm_nodata`` outside the corridor).
    seen, inside
        Cells seen by a key frame, cells inside the corridor.
    footprint_sum
        Sum of the seen cells' pixel footprints (m).
    fields_s, render_s
        Seconds spent on the fields and on rendering.
    """

    col: int
    row: int
    rgba: NDArray[np.uint8]
    dsm: NDArray[np.float32]
    seen: int
    inside: int
    footprint_sum: float
    fields_s: float
    render_s: float


def render_ortho_tile(
    surface: TrackSurface, grid: OrthoGrid, origin: NDArray, s_range: tuple[float, float], views: list[View],
    image: ImageOf, feather: FeatherOf, cfg: TileParams, tile: tuple[int, int, int, int],
) -> RenderedTile | None:
    """Render tile ``(col, row, w, h)`` of the grid; None when no cell of it is inside the corridor."""
    import time

    col, row, w, h = tile
    ta = time.time()
    f = tile_fields(surface, grid, origin, col, row, w, h)
    corridor = (np.abs(f.d) <= cfg.half_width_m) & (f.s >= s_range[0]) & (f.s <= s_range[1])
    if not corridor.any():
        return None
    centre = np.array([float(f.x[h // 2, w // 2]), float(f.y[h // 2, w // 2])])
    cand = views_near(views, centre, cfg.radius_m)
    tb = time.time()
    res = render_tile(f.x, f.y, f.z, views, cand, image, feather, cfg.max_range_m,
                      cfg.blend_band, f.d, f.normal, f.rails, valid=corridor)
    tc = time.time()
    alpha = res.alpha & corridor
    rgba = np.zeros((4, h, w), np.uint8)
    rgba[:3] = np.moveaxis(np.clip(np.rint(res.bgr[..., ::-1]), 0, 255).astype(np.uint8), 2, 0)
    rgba[:3, ~alpha] = 0
    rgba[3] = alpha.astype(np.uint8) * 255
    dsm = np.where(corridor, f.z + np.float32(origin[2]), np.float32(cfg.dsm_nodata))
    fp = float(np.nansum(np.where(alpha, res.footprint, 0.0)))
    return RenderedTile(col, row, rgba, dsm, int(alpha.sum()), int(corridor.sum()), fp, tb - ta, tc - tb)
