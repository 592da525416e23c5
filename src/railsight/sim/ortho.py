"""A synthetic true orthophoto of the simulated corridor, and the truth it shows.

The picture is rendered straight from the world model (:mod:`railsight.sim.world`)
seen from vertically above, on a north-up grid at a given ground sample
distance, for a window of chainage: fields, cess, ballast slopes and crest,
concrete sleepers, rail heads (the 72 mm top of the 60E1 box, gauge defects
included), catenary masts and, when the world has one, a covered cable trough
(a parallel distractor).  A true ortho has no relief displacement, so the rail
head's inner face is exactly the running edge of the truth.

Edges are antialiased analytically (box-filter coverage of each band across
a pixel), so the running edge can be located to a fraction of a pixel; the
ground detail texture is the camera renderer's, fixed to track coordinates.
Optional Gaussian blur and sensor noise make it harder.  Pixels outside the
corridor window have alpha 0 (no data), as in a real corridor ortho.

The ortho is rendered in strips and written strip by strip, so a kilometre of
corridor at 1 cm needs memory for one strip only.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.errors import ParameterError
from railsight.sim.appearance import OrthoAppearance, check_appearance, paint_block
from railsight.sim.render import _detail_texture, _sample_mip
from railsight.sim.world import World

FloatArray = NDArray[np.float64]
F32 = np.float32

# RGB base colours and texture contrast (the camera renderer's BGR materials, reversed).
_FIELD = (96.0, 118.0, 70.0, 0.5)
_CESS = (132.0, 118.0, 92.0, 0.45)
_SLOPE = (128.0, 122.0, 118.0, 0.55)
_BALLAST = (138.0, 132.0, 128.0, 0.55)
_SLEEPER = (182.0, 180.0, 176.0, 0.18)
_RAIL = (212.0, 208.0, 205.0, 0.05)
_MAST = (146.0, 150.0, 150.0, 0.12)
_TROUGH = (176.0, 174.0, 168.0, 0.15)
_TEXEL_M = 0.004


@dataclass(frozen=True)
class OrthoSpec:
    """What to render.

    Attributes
    ----------
    s_from_m, s_to_m
        Chainage window of the main track shown (metres).
    gsd_m
        Ground sample distance (metres per pixel).
    margin_m
        Width of the corridor shown beyond the outermost rail (or trough).
    noise_dn
        Standard deviation of additive Gaussian noise (digital numbers).
    blur_px
        Gaussian blur sigma (pixels), as a mosaic of slightly soft frames gives.
    seed
        Seed of the noise.
    strip_rows
        Rows rendered at a time (memory).
    appearance
        The look (:mod:`railsight.sim.appearance`): rails, sleepers, ballast,
        ground, shadows, mosaic artefacts, no-data bands and the file's
        layout.  None: the one default look (unchanged since issue 7).
    """

    s_from_m: float
    s_to_m: float
    gsd_m: float = 0.01
    margin_m: float = 2.5
    noise_dn: float = 2.0
    blur_px: float = 0.0
    seed: int = 0
    strip_rows: int = 512
    appearance: OrthoAppearance | None = None


@dataclass
class OrthoTruth:
    """The truth an ortho shows (horizontal coordinates, the ortho's CRS).

    Attributes
    ----------
    chainage_m
        Chainages of the samples (main-track alignment).
    rails
        ``{(track, side): (N, 2)}`` rail-head centre lines.
    edges
        ``{(track, side): (N, 2)}`` running edges.
    centerlines
        ``{track: (N, 2)}`` track centre lines.
    gauge_mm
        ``{track: (N,)}`` gauge (running-edge distance) at ``chainage_m``.
    transform, width, height
        The raster grid.
    """

    chainage_m: FloatArray
    rails: dict[tuple[int, str], FloatArray]
    edges: dict[tuple[int, str], FloatArray]
    centerlines: dict[int, FloatArray]
    gauge_mm: dict[int, FloatArray]
    transform: Any = None
    width: int = 0
    height: int = 0
    extras: dict[str, Any] = field(default_factory=dict)


def _check(world: World, spec: OrthoSpec) -> None:
    al = world.alignment
    if not (0.001 <= spec.gsd_m <= 0.5):
        raise ParameterError(f"ortho gsd_m={spec.gsd_m} must be between 0.001 and 0.5 m")
    if not (al.s_min + 20 <= spec.s_from_m < spec.s_to_m <= al.s_max - 20):
        raise ParameterError(
            f"ortho chainage window {spec.s_from_m}..{spec.s_to_m} must be increasing and inside the alignment"
        )
    if spec.noise_dn < 0 or spec.blur_px < 0 or spec.margin_m < 0:
        raise ParameterError("ortho noise_dn, blur_px and margin_m must be >= 0")
    if spec.appearance is not None:
        check_appearance(spec.appearance)


def _lateral_extent(world: World, spec: OrthoSpec) -> tuple[float, float]:
    offs = list(world.track_offsets)
    lo = min(offs) - world.rail_offset_nominal - 0.05 - world.max_lateral_shift()
    hi = max(offs) + world.rail_offset_nominal + 0.05 + world.max_lateral_shift()
    if world.spec.cable_trough_d_m is not None:
        half = 0.5 * world.spec.cable_trough_width_m
        lo = min(lo, world.spec.cable_trough_d_m - half)
        hi = max(hi, world.spec.cable_trough_d_m + half)
    return lo - spec.margin_m, hi + spec.margin_m


def ortho_grid(world: World, spec: OrthoSpec) -> tuple[Any, int, int]:
    """The north-up raster grid covering the corridor window: ``(transform, width, height)``."""
    from rasterio.transform import from_origin

    _check(world, spec)
    lo, hi = _lateral_extent(world, spec)
    s = np.linspace(spec.s_from_m, spec.s_to_m, max(2, int((spec.s_to_m - spec.s_from_m) / 0.5) + 1))
    pts = np.concatenate([world.alignment.offset_points(s, lo), world.alignment.offset_points(s, hi)])
    g = spec.gsd_m
    x0 = math.floor(pts[:, 0].min() / g) * g
    y1 = math.ceil(pts[:, 1].max() / g) * g
    w = int(math.ceil((pts[:, 0].max() - x0) / g))
    h = int(math.ceil((y1 - pts[:, 1].min()) / g))
    return from_origin(x0, y1, g, g), w, h


@functools.lru_cache(maxsize=4)
def _texture(seed: int) -> list[NDArray[np.uint8]]:
    """The camera renderer's ground texture of a seed (cached: it takes a second to build)."""
    return _detail_texture(seed)


class _Painter:
    """Renders strips of the ortho of one world window."""

    def __init__(self, world: World, spec: OrthoSpec) -> None:
        self.world = world
        self.spec = spec
        self.transform, self.width, self.height = ortho_grid(world, spec)
        al = world.alignment
        span = spec.s_to_m - spec.s_from_m
        self.frame = al.local_frame(spec.s_from_m - 10.0, behind_m=10.0, ahead_m=span + 30.0)
        self.lo, self.hi = _lateral_extent(world, spec)
        self.detail = _texture(world.rng_seed)
        rng = np.random.default_rng([world.rng_seed, 11])
        self.sleeper_shade = (0.85 + 0.3 * rng.random(4096)).astype(F32)
        self.masts = [m for m in world.masts if spec.s_from_m - 1 <= m.s <= spec.s_to_m + 1]
        import shapely

        s = np.linspace(spec.s_from_m, spec.s_to_m, max(2, int(span / 0.5) + 1))
        ring = np.concatenate([al.offset_points(s, self.lo)[:, :2], al.offset_points(s[::-1], self.hi)[:, :2]])
        self.corridor = shapely.Polygon(ring).buffer(2 * spec.gsd_m)

    def columns(self, row0: int, rows: int) -> tuple[int, int]:
        """Column range of a strip that can hold corridor pixels."""
        import shapely

        t = self.transform
        y1 = t.f - row0 * t.a
        y0 = y1 - rows * t.a
        cut = self.corridor.intersection(shapely.box(t.c, y0, t.c + self.width * t.a, y1))
        if cut.is_empty:
            return 0, 0
        xmin, _, xmax, _ = cut.bounds
        return max(0, int((xmin - t.c) / t.a) - 1), min(self.width, int(math.ceil((xmax - t.c) / t.a)) + 1)

    def strip(self, row0: int, rows: int) -> NDArray[np.uint8]:
        """RGBA rows ``row0 .. row0 + rows`` (uint8)."""
        out = np.zeros((rows, self.width, 4), np.uint8)
        got = self.strip_values(row0, rows)
        if got is None:
            return out
        c0, c1, rgb, valid = got
        block = out[:, c0:c1]
        block[..., :3] = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        block[..., 3] = np.where(valid, 255, 0).astype(np.uint8)
        block[~valid, :3] = 0
        return out

    def strip_values(
        self, row0: int, rows: int
    ) -> tuple[int, int, NDArray[np.float32], NDArray[np.bool_]] | None:
        """Rows ``row0 .. row0 + rows`` before quantisation: ``(c0, c1, rgb float32 0-255, valid)`` of
        the columns ``c0 .. c1`` that can hold corridor pixels, or None when there are none."""
        sp = self.spec
        pad = int(math.ceil(3 * sp.blur_px)) if sp.blur_px > 0 else 0
        c0, c1 = self.columns(row0 - pad, rows + 2 * pad)
        if c1 <= c0:
            return None
        r0 = row0 - pad
        nr = rows + 2 * pad
        if sp.appearance is None:
            rgb, valid = self._paint(r0, nr, c0, c1)
        else:
            rgb, valid = paint_block(self, r0, nr, c0, c1)
        if pad:
            import cv2

            rgb = np.asarray(cv2.GaussianBlur(rgb, (0, 0), sp.blur_px), dtype=F32)[pad:-pad]  # float32 kept: no copy
            valid = valid[pad:-pad]
        elif sp.blur_px > 0:
            import cv2

            rgb = np.asarray(cv2.GaussianBlur(rgb, (0, 0), sp.blur_px), dtype=F32)
        if sp.noise_dn > 0:
            rng = np.random.default_rng([sp.seed, 5, row0])
            rgb = rgb + rng.normal(0.0, sp.noise_dn, rgb.shape).astype(F32)
        if sp.appearance is not None and sp.appearance.jpeg_quality is not None:
            import cv2

            # JPEG's 8x8 blocks, as a JPEG-compressed mosaic (or its JPEG source frames) has them.
            bgr = np.ascontiguousarray(np.clip(rgb + 0.5, 0, 255).astype(np.uint8)[..., ::-1])
            _, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(sp.appearance.jpeg_quality)])
            rgb = np.ascontiguousarray(np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), dtype=np.uint8)[..., ::-1]).astype(F32)
        return c0, c1, rgb, valid

    def _paint(self, r0: int, nr: int, c0: int, c1: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        world, sp, t = self.world, self.spec, self.transform
        g = sp.gsd_m
        cols = np.arange(c0, c1)
        rows = np.arange(r0, r0 + nr)
        e = t.c + (cols + 0.5) * t.a
        n = t.f + (rows + 0.5) * t.e
        ee, nn = np.meshgrid(e, n)
        x, y = self.frame.to_local(ee.ravel(), nn.ravel())
        s_rel, d, *_ = self.frame.track_coords(x, y, iterations=2)
        s = (s_rel + self.frame.s0).reshape(ee.shape)
        d = d.reshape(ee.shape)
        valid = (s >= sp.s_from_m) & (s <= sp.s_to_m) & (d >= self.lo) & (d <= self.hi)
        th = world.alignment.heading(s)
        aa = (g * (np.abs(np.cos(th)) + np.abs(np.sin(th)))).astype(F32)  # box-filter ramp width across a band edge
        lev = F32(math.log2(max(g / _TEXEL_M, 1.0)))
        tex = _sample_mip(
            self.detail, (np.mod(s, 4096 * _TEXEL_M) / _TEXEL_M).astype(F32).ravel(),
            (d / _TEXEL_M).astype(F32).ravel(), np.full(s.size, lev, F32), wrap=True,
        ).reshape(s.shape)

        def shade(mat: tuple[float, float, float, float], factor: NDArray[np.float32] | float = 1.0) -> NDArray[np.float32]:
            f = (F32(1.0 - mat[3]) + F32(2.0 * mat[3]) * tex) * factor
            return np.stack([F32(mat[i]) * f for i in range(3)], axis=-1)

        def cov(inside: NDArray[np.float64]) -> NDArray[np.float32]:
            return np.clip(0.5 + inside / aa, 0.0, 1.0).astype(F32)[..., None]

        def blend(img: NDArray[np.float32], top: NDArray[np.float32], c: NDArray[np.float32]) -> NDArray[np.float32]:
            return img + (top - img) * c

        # Ground: the cross-section's materials by lateral offset.
        pd = world.profile_d
        img = shade(_FIELD)
        img = np.where(((d >= pd[2]) & (d <= pd[7]))[..., None], shade(_CESS), img)
        img = np.where(((d >= pd[3]) & (d <= pd[6]))[..., None], shade(_SLOPE), img)
        img = np.where(((d >= pd[4]) & (d <= pd[5]))[..., None], shade(_BALLAST), img)
        wsp = world.spec
        if wsp.cable_trough_d_m is not None:
            inside = 0.5 * wsp.cable_trough_width_m - np.abs(d - wsp.cable_trough_d_m)
            joint = 0.006 - np.abs(s - np.rint(s))  # lid joints every metre
            lid = shade(_TROUGH) * (1.0 - 0.55 * cov(joint))
            img = blend(img, lid, cov(inside))
        # Sleepers (sleeper k centred at k x pitch), then rail heads over them.
        k = world.sleeper_index(s)
        q = s - k * wsp.sleeper_pitch_m
        shade_k = self.sleeper_shade[np.mod(k, self.sleeper_shade.size)]
        sleeper = shade(_SLEEPER, shade_k)
        for c in world.track_offsets:
            inside = np.minimum(0.5 * wsp.sleeper_width_m - np.abs(q), 0.5 * wsp.sleeper_length_m - np.abs(d - c))
            img = blend(img, sleeper, cov(inside))
        rail = shade(_RAIL)
        for track in range(len(world.track_offsets)):
            for side in ("left", "right"):
                off = world.rail_offset(track, side, s)
                img = blend(img, rail, cov(0.5 * wsp.rail_head_width_m - np.abs(d - off)))
        if self.masts:
            mast = shade(_MAST)
            for m in self.masts:
                r = np.hypot(ee - m.e, nn - m.n)
                if float(r.min()) < wsp.mast_radius_m + 2 * g:
                    img = blend(img, mast, cov(wsp.mast_radius_m - r))
        return img.astype(F32), valid

    def strips(self) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        # At most ~16 M pixels a strip (memory, and OpenCV's remap limits in the texture sampler).
        rows = max(16, min(int(self.spec.strip_rows), 16_000_000 // max(1, self.width)))
        for r in range(0, self.height, rows):
            yield r, self.strip(r, min(rows, self.height - r))


def ortho_truth(world: World, spec: OrthoSpec, step_m: float = 0.1) -> OrthoTruth:
    """The rails, running edges, centre lines and gauge inside the window of ``spec``."""
    al = world.alignment
    s = np.arange(spec.s_from_m, spec.s_to_m + 1e-9, step_m)
    tracks = range(len(world.track_offsets))
    rails = {(k, side): al.offset_points(s, world.rail_offset(k, side, s))[:, :2] for k in tracks for side in ("left", "right")}
    edges = {
        (k, side): al.offset_points(s, world.running_edge_offset(k, side, s))[:, :2]
        for k in tracks
        for side in ("left", "right")
    }
    centre = {k: al.offset_points(s, world.centre_offset(k, s))[:, :2] for k in tracks}
    gauge = {
        k: 1000.0 * (world.running_edge_offset(k, "left", s) - world.running_edge_offset(k, "right", s)) for k in tracks
    }
    transform, w, h = ortho_grid(world, spec)
    return OrthoTruth(s, rails, edges, centre, gauge, transform, w, h)


def render_ortho(world: World, spec: OrthoSpec) -> tuple[NDArray[np.uint8], Any]:
    """Render the whole ortho in memory: ``(rgba (H, W, 4) uint8, transform)`` (small windows only)."""
    painter = _Painter(world, spec)
    img = np.zeros((painter.height, painter.width, 4), np.uint8)
    for r, strip in painter.strips():
        img[r : r + strip.shape[0]] = strip
    return img, painter.transform


def write_ortho(
    path: str | os.PathLike[str], world: World, spec: OrthoSpec, crs: str, *, truth_dir: str | os.PathLike[str] | None = None
) -> OrthoTruth:
    """Render the ortho strip by strip into an RGBA GeoTIFF in ``crs`` and return its truth.

    Parameters
    ----------
    path
        Target ``.tif``.
    world, spec
        What to render.
    crs
        The world's CRS (``EPSG:XXXX``).
    truth_dir
        If given, also write ``rails.geojson``, ``edges.geojson`` and
        ``gauge.csv`` (track_id, chainage_m, gauge_mm) there.
    """
    from railsight.io.geotiff import write_geotiff_strips

    painter = _Painter(world, spec)
    write_geotiff_strips(path, painter.width, painter.height, 4, painter.transform, crs, painter.strips())
    truth = ortho_truth(world, spec)
    if truth_dir is not None:
        from railsight.io.atomic import write_text_atomic
        from railsight.io.geojson import write_lines_geojson
        from railsight.io.table import csv_text

        out = Path(truth_dir)
        out.mkdir(parents=True, exist_ok=True)
        keys = sorted(truth.rails)
        props = [{"track_id": k, "side": side} for k, side in keys]
        write_lines_geojson(out / "rails.geojson", [truth.rails[k] for k in keys], props, crs)
        write_lines_geojson(out / "edges.geojson", [truth.edges[k] for k in keys], props, crs)
        rows = [[k, f"{c:.3f}", f"{g:.2f}"] for k in sorted(truth.gauge_mm) for c, g in zip(truth.chainage_m, truth.gauge_mm[k], strict=True)]
        write_text_atomic(out / "gauge.csv", csv_text(["track_id", "chainage_m", "gauge_mm"], rows))
    return truth


@dataclass
class DetectionScore:
    """How well detected rails and gauge match an ortho's truth.

    Attributes
    ----------
    rail_rmse_m
        RMS distance of the detected rail centre lines (sampled every 5 cm)
        from the nearest true rail-head centre line, over the samples within
        0.2 m of one (farther ones are false detections, counted below) whose
        nearest true point is not a rail's end (samples beyond the truth's
        ends are no lateral error).
    gauge_rmse_mm
        RMS of detected minus true gauge at the gauge points (true gauge at
        the chainage of the nearest true centre line point).
    completeness
        Share of the true rails' length (sampled every 10 cm) within 5 cm of a detected rail.
    longest_false_m
        Longest stretch of a detected rail farther than 0.1 m from every true rail.
    gauge_points
        Number of gauge points scored.
    false_m
        Total length of detected rail farther than 0.1 m from every true rail.
    gsd_m
        The ortho's ground sample distance (for :attr:`rail_rmse_gsd`).
    """

    rail_rmse_m: float
    gauge_rmse_mm: float
    completeness: float
    longest_false_m: float
    gauge_points: int
    false_m: float = 0.0
    gsd_m: float = float("nan")

    @property
    def rail_rmse_gsd(self) -> float:
        """Rail centre-line RMSE in pixels (GSD units)."""
        return self.rail_rmse_m / self.gsd_m

    @property
    def found_percent(self) -> float:
        """Share of the true rail length found, in percent."""
        return 100.0 * self.completeness


def score_detection(
    truth: OrthoTruth, rails: list[FloatArray], gauge_xy: FloatArray, gauge_mm: FloatArray
) -> DetectionScore:
    """Score detected rails (head centre lines) and gauge points against the truth of an ortho."""
    import shapely

    true_lines = shapely.MultiLineString([shapely.LineString(v) for v in truth.rails.values()])
    singles = [shapely.LineString(v) for v in truth.rails.values()]
    det = [np.asarray(r, float) for r in rails if len(r) >= 2]
    err: list[float] = []
    longest = 0.0
    false_total = 0.0
    for r in det:
        line = shapely.LineString(r)
        k = max(2, int(line.length / 0.05) + 1)
        pts = shapely.line_interpolate_point(line, np.linspace(0.0, line.length, k))
        dist = shapely.distance(true_lines, pts)
        # A sample whose nearest true point is a rail's end lies beyond the truth (the ortho runs on past it):
        # its distance is along the rail, not lateral, so it is no centre-line error.
        each = np.stack([shapely.distance(t, pts) for t in singles])
        nearest = np.argmin(each, axis=0)
        along = np.array([singles[j].project(q) for j, q in zip(nearest, pts, strict=True)])
        length = np.array([singles[j].length for j in nearest])
        beyond = (along <= 1e-9) | (along >= length - 1e-9)
        err += list(dist[(dist <= 0.2) & ~beyond])
        far = dist > 0.1
        if far.any():
            idx = np.flatnonzero(far)
            for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
                longest = max(longest, (run.size - 1) * line.length / (k - 1))
                false_total += (run.size - 1) * line.length / (k - 1)
    rmse = float(np.sqrt(np.mean(np.square(err)))) if err else float("nan")
    found = shapely.MultiLineString([shapely.LineString(r) for r in det]) if det else None
    samples = []
    for v in truth.rails.values():
        line = shapely.LineString(v)
        k = max(2, int(line.length / 0.1) + 1)
        samples.append(shapely.line_interpolate_point(line, np.linspace(0.0, line.length, k)))
    tp = np.concatenate(samples)
    complete = float(np.mean(shapely.distance(found, tp) <= 0.05)) if found is not None else 0.0
    gerr = []
    gxy = np.asarray(gauge_xy, float).reshape(-1, 2)
    if len(gxy):
        centres = {k: shapely.LineString(v) for k, v in truth.centerlines.items()}
        pts = shapely.points(gxy)
        keys = sorted(centres)
        dist = np.stack([shapely.distance(centres[k], pts) for k in keys])
        nearest = np.argmin(dist, axis=0)
        for i, p in enumerate(pts):
            k = keys[int(nearest[i])]
            if dist[nearest[i], i] > 0.1:
                continue
            s = truth.chainage_m[0] + centres[k].project(p)
            gerr.append(float(gauge_mm[i]) - float(np.interp(s, truth.chainage_m, truth.gauge_mm[k])))
    grmse = float(np.sqrt(np.mean(np.square(gerr)))) if gerr else float("nan")
    gsd = abs(float(truth.transform.a)) if truth.transform is not None else float("nan")
    return DetectionScore(rmse, grmse, complete, longest, len(gerr), false_total, gsd)
