"""Mosaicking chunk rasters that share one pixel grid: the output grid, who owns each pixel, the seam check.

A corridor processed in chunks gives one ortho (and DSM) per chunk, each on
its own extent of a common grid (cell edges on multiples of the GSD), so the
chunks line up pixel for pixel and the mosaic needs only integer offsets:
:func:`align_grids` checks that (same GSD, north-up, same grid phase) and
returns the union grid and each chunk's offset in it.

Every chunk owns a *core* polygon (neighbouring cores share their cut line;
together they cover the corridor).  A mosaic pixel takes the value of the chunk
whose core holds the pixel centre (:func:`owner_raster`) where that chunk has
data, else of another chunk that has data there, the one whose core is nearest
first, else no data (:func:`select_sources`).  Pixels outside every core are no
data (:class:`CoreIndex`, :func:`take_sources`).

:func:`seam_check` measures how well two neighbours agree where both have data:
their relative shift (phase correlation, refined to a small fraction of a pixel
by ECC on the common valid area) and the median difference of their DSMs,
on a window around the middle of their common area (:class:`Overlap`,
:func:`seam_of_windows`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.errors import ProcessingError

__all__ = [
    "CoreIndex",
    "Grid",
    "Overlap",
    "SeamCheck",
    "add_neighbour_overlaps",
    "align_grids",
    "no_seam",
    "owner_raster",
    "seam_check",
    "seam_of_windows",
    "seam_out_of_tolerance",
    "select_sources",
    "take_sources",
    "tiles_over_cores",
    "windows_hit",
]

#: Grid positions may differ from whole pixels by this much (floating-point noise of the snapping).
PHASE_TOLERANCE_PX = 1e-3
#: Relative tolerance on the GSD of two chunks.
GSD_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Grid:
    """A north-up pixel grid.

    Attributes
    ----------
    x0
        Easting of the left edge.
    y0
        Northing of the top edge.
    gsd
        Cell side (m).
    width, height
        Size in pixels.
    """

    x0: float
    y0: float
    gsd: float
    width: int
    height: int

    @property
    def transform(self) -> Any:
        """The affine pixel → world transform (``rasterio.Affine``)."""
        from affine import Affine

        return Affine(self.gsd, 0.0, self.x0, 0.0, -self.gsd, self.y0)

    def window_transform(self, col: int, row: int) -> Any:
        """The transform of a window whose top-left pixel is ``(col, row)``."""
        from affine import Affine

        return Affine(self.gsd, 0.0, self.x0 + col * self.gsd, 0.0, -self.gsd, self.y0 - row * self.gsd)

    def window_bounds(self, col: int, row: int, width: int, height: int) -> tuple[float, float, float, float]:
        """``(minx, miny, maxx, maxy)`` of a window."""
        g = self.gsd
        return (self.x0 + col * g, self.y0 - (row + height) * g, self.x0 + (col + width) * g, self.y0 - row * g)


def align_grids(names: Sequence[str], transforms: Sequence[Any], sizes: Sequence[tuple[int, int]]) -> tuple[Grid, list[tuple[int, int]]]:
    """The union grid of rasters on one pixel grid, and each raster's ``(col, row)`` offset in it.

    Parameters
    ----------
    names
        Names of the rasters (their files), for messages.
    transforms
        Their affine transforms.
    sizes
        Their ``(width, height)``.

    Raises
    ------
    ProcessingError
        A raster that is rotated or not north-up, whose GSD differs from the
        first one's, or whose grid is offset from the first one's by a fraction
        of a pixel: the mosaic would need resampling.
    """
    if not transforms:
        raise ProcessingError("no chunk rasters to mosaic", hint="check that the chunks' ortho stage ran")
    ref = transforms[0]
    g = float(ref.a)
    for name, t in zip(names, transforms, strict=True):
        if t.b != 0 or t.d != 0 or not t.e < 0 or not t.a > 0:
            raise ProcessingError(f"{name}: the grid is rotated or not north-up", hint="chunk orthos must come from railsight's ortho stage")
        if abs(t.a - g) > GSD_TOLERANCE * g or abs(-t.e - g) > GSD_TOLERANCE * g:
            raise ProcessingError(
                f"{name}: GSD {t.a:g} x {-t.e:g} m, but {names[0]} has {g:g} m; chunks must share one grid",
                hint="rerun the chunks' ortho stage with one ortho.gsd_m",
            )
    offsets: list[tuple[int, int]] = []
    for name, t in zip(names, transforms, strict=True):
        fc = (t.c - ref.c) / g
        fr = (ref.f - t.f) / g
        for what, f in (("east", fc), ("north", fr)):
            frac = f - round(f)
            if abs(frac) > PHASE_TOLERANCE_PX:
                raise ProcessingError(
                    f"{name}: its grid is offset {what} by {frac:+.3f} px from {names[0]}'s; chunks must share one grid",
                    hint="chunk orthos must have cell edges on multiples of the GSD (as the ortho stage writes them)",
                )
        offsets.append((round(fc), round(fr)))
    cmin = min(c for c, _ in offsets)
    rmin = min(r for _, r in offsets)
    cmax = max(c + w for (c, _), (w, _) in zip(offsets, sizes, strict=True))
    rmax = max(r + h for (_, r), (_, h) in zip(offsets, sizes, strict=True))
    # Take the edges from the rasters themselves (no arithmetic on them: exactly their snapped values).
    x0 = float(transforms[[c for c, _ in offsets].index(cmin)].c)
    y0 = float(transforms[[r for _, r in offsets].index(rmin)].f)
    grid = Grid(x0, y0, g, int(cmax - cmin), int(rmax - rmin))
    return grid, [(c - cmin, r - rmin) for c, r in offsets]


def tiles_over_cores(grid: Grid, cores: Sequence[Any], tile: int) -> list[tuple[int, int, int, int]]:
    """Tiles ``(col, row, width, height)`` of ``grid`` that meet a core, in the order of the cores.

    Tiles start at multiples of ``tile``; each is listed once, with the first
    core it meets (so the list runs along the line: few chunks are needed at a time).
    """
    import shapely

    seen: set[tuple[int, int]] = set()
    out: list[tuple[int, int, int, int]] = []
    g = grid.gsd
    for core in cores:
        if core is None or core.is_empty:
            continue
        minx, miny, maxx, maxy = core.bounds
        c0 = max(0, int(math.floor((minx - grid.x0) / g / tile)))
        c1 = min(-(-grid.width // tile), int(math.floor((maxx - grid.x0) / g / tile)) + 1)
        r0 = max(0, int(math.floor((grid.y0 - maxy) / g / tile)))
        r1 = min(-(-grid.height // tile), int(math.floor((grid.y0 - miny) / g / tile)) + 1)
        if c1 <= c0 or r1 <= r0:
            continue
        tc, tr = (ix.ravel() for ix in np.meshgrid(np.arange(c0, c1), np.arange(r0, r1)))
        boxes = shapely.box(grid.x0 + tc * tile * g, grid.y0 - (tr + 1) * tile * g, grid.x0 + (tc + 1) * tile * g, grid.y0 - tr * tile * g)
        hit = shapely.intersects(core, boxes)
        for c, r in zip(tc[hit].tolist(), tr[hit].tolist(), strict=True):
            if (c, r) in seen:
                continue
            seen.add((c, r))
            col, row = c * tile, r * tile
            out.append((col, row, min(tile, grid.width - col), min(tile, grid.height - row)))
    return out


def owner_raster(cores: Sequence[Any], indices: Sequence[int], transform: Any, shape: tuple[int, int]) -> NDArray[np.int32]:
    """Per pixel of a window, the index of the core that holds its centre (-1: none).

    Parameters
    ----------
    cores
        All core polygons (indexed by chunk).
    indices
        The cores to consider (those that meet the window).
    transform
        The window's affine transform.
    shape
        ``(height, width)`` of the window.
    """
    from rasterio.features import rasterize

    shapes = [(cores[i], int(i)) for i in indices if cores[i] is not None and not cores[i].is_empty]
    if not shapes:
        return np.full(shape, -1, np.int32)
    return rasterize(shapes, out_shape=shape, transform=transform, fill=-1, all_touched=False, dtype="int32")


def select_sources(
    owner: NDArray[np.int32], ids: Sequence[int], valid: Sequence[NDArray[np.bool_]], cores: Sequence[Any], transform: Any,
) -> NDArray[np.int32]:
    """Per pixel, the chunk whose value the mosaic takes (-1: no data).

    The owner where it has data; else, of the other chunks with data there, the
    one whose core is nearest the pixel centre; else none.  Pixels without an
    owner (outside every core) take none.

    Parameters
    ----------
    owner
        ``(h, w)`` owning core per pixel (:func:`owner_raster`).
    ids
        Chunk indices of the candidate rasters.
    valid
        Per candidate, ``(h, w)`` where it has data.
    cores
        All core polygons (for the distances).
    transform
        The window's affine transform (pixel centres for the distances).
    """
    import shapely

    out = np.full(owner.shape, -1, np.int32)
    if not ids:
        return out
    inside = owner >= 0
    stack = np.stack([np.asarray(v, bool) for v in valid])
    id_arr = np.asarray(ids, np.int32)
    is_owner = id_arr[:, None, None] == owner[None]
    own_ok = (stack & is_owner).any(axis=0) & inside
    out[own_ok] = owner[own_ok]
    others = stack & ~is_owner & (inside & ~own_ok)[None]
    n_other = others.sum(axis=0)
    single = n_other == 1
    if single.any():
        out[single] = id_arr[np.argmax(others[:, single], axis=0)]
    multi = np.nonzero(n_other > 1)
    if len(multi[0]):
        rows, cols = multi
        xs, ys = transform @ (cols + 0.5, rows + 0.5)
        pts = shapely.points(np.asarray(xs), np.asarray(ys))
        dist = np.full((len(ids), len(rows)), np.inf)
        for k, i in enumerate(ids):
            cand = others[k, rows, cols]
            if cand.any() and cores[i] is not None:
                dist[k, cand] = shapely.distance(cores[i], pts[cand])
        out[rows, cols] = id_arr[np.argmin(dist, axis=0)]
    return out


@dataclass(frozen=True)
class SeamCheck:
    """How two neighbouring chunks agree where both have data.

    Attributes
    ----------
    overlap_px
        Pixels where both orthos have data (in the measured window).
    shift_e_mm, shift_n_mm
        Where the second chunk's picture lies relative to the first's (east, north; mm).
    shift_mm
        Length of that shift.
    response
        Phase-correlation peak (0..1: how clearly one shift explains the overlap).
    ecc
        Correlation coefficient after the sub-pixel refinement (None: it did not converge; the shift is then phase correlation's).
    dsm_px
        Pixels where both DSMs have data.
    dz_median_mm
        Median height difference second minus first there (mm).
    """

    overlap_px: int
    shift_e_mm: float | None
    shift_n_mm: float | None
    shift_mm: float | None
    response: float | None
    ecc: float | None
    dsm_px: int
    dz_median_mm: float | None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, rounded to 0.1 mm."""
        def r(v: float | None, nd: int = 1) -> float | None:
            return None if v is None else round(float(v), nd)

        return {
            "overlap_px": self.overlap_px, "shift_e_mm": r(self.shift_e_mm), "shift_n_mm": r(self.shift_n_mm),
            "shift_mm": r(self.shift_mm), "response": r(self.response, 3), "ecc": r(self.ecc, 4), "dsm_px": self.dsm_px,
            "dz_median_mm": r(self.dz_median_mm),
        }


#: Fewest common pixels for a shift measurement.
MIN_SEAM_PX = 2000


def seam_check(
    grey_a: NDArray[Any], grey_b: NDArray[Any], valid: NDArray[np.bool_], gsd_m: float,
    dsm_a: NDArray[np.float32] | None = None, dsm_b: NDArray[np.float32] | None = None, dsm_valid: NDArray[np.bool_] | None = None,
) -> SeamCheck:
    """Measure the shift and height difference between two chunks over the same window.

    Parameters
    ----------
    grey_a, grey_b
        ``(h, w)`` grey values of the first and second chunk on the same grid window.
    valid
        ``(h, w)`` where both have data.
    gsd_m
        Cell side (m), to express the shift in mm.
    dsm_a, dsm_b, dsm_valid
        The two DSMs on the same window and where both have data (optional).

    Notes
    -----
    Phase correlation (``cv2.phaseCorrelate``) of the two pictures, each minus
    its mean over the common area and tapered to zero at that area's edge (so the
    common edge, identical in both, does not pull the peak to zero shift), gives
    the shift to a few tenths of a pixel; ECC (``cv2.findTransformECC``,
    translation only, restricted to the common area) refines it.
    """
    valid = np.asarray(valid, bool)
    n = int(valid.sum())
    dz = None
    n_dz = 0
    if dsm_a is not None and dsm_b is not None and dsm_valid is not None:
        dv = np.asarray(dsm_valid, bool)
        n_dz = int(dv.sum())
        if n_dz:
            dz = float(np.median(dsm_b[dv].astype(np.float64) - dsm_a[dv].astype(np.float64))) * 1000.0
    if n < MIN_SEAM_PX:
        return SeamCheck(n, None, None, None, None, None, n_dz, dz)
    a = np.asarray(grey_a, np.float32)
    b = np.asarray(grey_b, np.float32)
    m8 = valid.astype(np.uint8)
    # Taper: eroded, then blurred, so the weights reach zero inside the common area.
    taper = cv2.GaussianBlur(cv2.erode(m8, np.ones((9, 9), np.uint8)).astype(np.float32), (0, 0), 4.0)
    if not taper.any():
        return SeamCheck(n, None, None, None, None, None, n_dz, dz)
    # float32 throughout: half the memory of the FFTs, and ample for a shift of a fraction of a pixel.
    wa = (a - np.float32(a[valid].mean())) * taper
    wb = (b - np.float32(b[valid].mean())) * taper
    (sx, sy), response = cv2.phaseCorrelate(wa, wb)
    ecc: float | None = None
    warp = np.array([[1, 0, sx], [0, 1, sy]], np.float32)
    try:
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-5)
        cc, found = cv2.findTransformECC(a, b, warp, cv2.MOTION_TRANSLATION, criteria, m8, 3)
        warp = np.asarray(found, dtype=np.float32)  # OpenCV returns the float32 warp it was given
        # Only a refinement: a jump of more than a pixel from phase correlation's answer is not trusted.
        if math.hypot(float(warp[0, 2]) - sx, float(warp[1, 2]) - sy) <= 1.0:
            sx, sy, ecc = float(warp[0, 2]), float(warp[1, 2]), float(cc)
    except cv2.error:
        pass  # no convergence: keep phase correlation's shift
    # Rows grow southward: a shift of +dy pixels is -dy * gsd northward.
    e_mm = float(sx) * gsd_m * 1000.0
    n_mm = -float(sy) * gsd_m * 1000.0
    return SeamCheck(n, e_mm, n_mm, math.hypot(e_mm, n_mm), float(response), ecc, n_dz, dz)


@dataclass
class Overlap:
    """Where two neighbouring chunks both have ortho data, gathered tile by tile: pixel count, box, centre.

    Attributes
    ----------
    n
        Pixels where both have data.
    col0, row0, col1, row1
        The box of those pixels in the mosaic grid (inclusive).
    sum_col, sum_row
        Sums of their columns and rows (for the centre).
    """

    n: int = 0
    col0: int = 1 << 62
    row0: int = 1 << 62
    col1: int = -1
    row1: int = -1
    sum_col: float = 0.0
    sum_row: float = 0.0

    def add(self, both: NDArray[np.bool_], col: int, row: int) -> None:
        """Add a tile's common pixels ``both``; the tile's top-left pixel is ``(col, row)``."""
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


def add_neighbour_overlaps(
    overlaps: dict[tuple[int, int], Overlap], ids: Sequence[int], valid: Sequence[NDArray[np.bool_]], col: int, row: int,
) -> None:
    """Add a tile's common pixels of each pair of neighbouring chunks (indices ``i``, ``i + 1``) to ``overlaps``.

    Parameters
    ----------
    overlaps
        Per pair ``(i, i + 1)``, its :class:`Overlap` so far (updated).
    ids
        Chunk indices of the tile's candidate rasters, ascending.
    valid
        Per candidate, ``(h, w)`` where it has data.
    col, row
        The tile's top-left pixel in the mosaic grid.
    """
    for k in range(len(ids) - 1):
        for m in range(k + 1, len(ids)):
            pair = (ids[k], ids[m])
            if pair[1] == pair[0] + 1:
                overlaps.setdefault(pair, Overlap()).add(valid[k] & valid[m], col, row)


class CoreIndex:
    """The chunks' core polygons, indexed to find the owner of each pixel of a window quickly.

    Parameters
    ----------
    cores
        The core polygons (shapely, project CRS), by chunk index; None for a chunk without one.
        They are prepared in place (many ``contains`` tests).
    """

    def __init__(self, cores: Sequence[Any]) -> None:
        import shapely

        self.cores = cores
        self.tree = shapely.STRtree([c if c is not None else shapely.Point() for c in cores])
        for c in cores:
            if c is not None:
                shapely.prepare(c)

    def owner(self, grid: Grid, col: int, row: int, width: int, height: int) -> NDArray[np.int32] | None:
        """Per pixel of a window of ``grid``, the core that holds its centre (-1: none); None when no pixel has one."""
        import shapely

        box = shapely.box(*grid.window_bounds(col, row, width, height))
        near = sorted(int(i) for i in self.tree.query(box, predicate="intersects"))
        inside = [i for i in near if self.cores[i].contains(box)]
        if inside:
            return np.full((height, width), inside[0], np.int32)  # the window lies in one core: no rasterizing
        owner = owner_raster(self.cores, near, grid.window_transform(col, row), (height, width))
        return owner if (owner >= 0).any() else None


def windows_hit(rects: NDArray[np.int64], col: int, row: int, width: int, height: int) -> NDArray[np.bool_]:
    """Which of the rectangles ``(n, 4)`` ``[col0, row0, col1, row1)`` meet the window."""
    return (rects[:, 0] < col + width) & (rects[:, 2] > col) & (rects[:, 1] < row + height) & (rects[:, 3] > row)


def take_sources(
    source: NDArray[np.int32], ids: Sequence[int], layers: Sequence[NDArray[Any]], background: NDArray[Any],
) -> tuple[NDArray[Any], list[int]]:
    """The mosaic window: each pixel from the layer of the chunk :func:`select_sources` chose, else ``background``.

    Parameters
    ----------
    source
        ``(h, w)`` chunk index per pixel (-1: no data).
    ids
        Chunk index of each layer.
    layers
        ``(h, w)`` or ``(bands, h, w)`` rasters of the chunks on the window.
    background
        The window without data, same shape as the layers (filled in place).

    Returns
    -------
    window
        The mosaic's window (a layer itself when it gives every pixel).
    counts
        Per layer, the pixels taken from it.
    """
    out = background
    counts: list[int] = []
    for i, layer in zip(ids, layers, strict=True):
        sel = source == i
        n = int(np.count_nonzero(sel))
        if n == sel.size and layer.shape == out.shape and layer.dtype == out.dtype:
            out = layer  # the whole window from one chunk: no copy
        elif n:
            np.copyto(out, layer, where=sel if layer.ndim == sel.ndim else sel[None])
        counts.append(n)
    return out, counts


def seam_of_windows(
    rgba_a: NDArray[np.uint8], rgba_b: NDArray[np.uint8], gsd_m: float,
    dsm_a: NDArray[np.float32] | None = None, dsm_b: NDArray[np.float32] | None = None,
    nodata_a: float = 0.0, nodata_b: float = 0.0,
) -> SeamCheck:
    """The seam check (:func:`seam_check`) of two chunks' RGBA windows (and DSM windows) on the same grid window.

    Parameters
    ----------
    rgba_a, rgba_b
        ``(4, h, w)`` orthos of the first and second chunk (alpha 0: no data).
    gsd_m
        Cell side (m).
    dsm_a, dsm_b
        ``(h, w)`` DSMs of the two chunks, or None (no height check).
    nodata_a, nodata_b
        Their no-data values.
    """
    valid = (rgba_a[3] > 0) & (rgba_b[3] > 0)
    grey_a = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(rgba_a[:3], 0, 2)), cv2.COLOR_RGB2GRAY)
    grey_b = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(rgba_b[:3], 0, 2)), cv2.COLOR_RGB2GRAY)
    dsm_valid = None
    if dsm_a is not None and dsm_b is not None:
        dsm_valid = (dsm_a != nodata_a) & (dsm_b != nodata_b) & np.isfinite(dsm_a) & np.isfinite(dsm_b)
    return seam_check(grey_a, grey_b, valid, gsd_m, dsm_a, dsm_b, dsm_valid)


def no_seam() -> SeamCheck:
    """The seam check of two chunks without common ground."""
    return seam_check(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1), bool), 1.0)


def seam_out_of_tolerance(shift_mm: float, dz_median_mm: float | None, tolerance_m: float) -> bool:
    """Whether a seam's shift or median height difference (mm) exceeds ``tolerance_m``."""
    tol_mm = tolerance_m * 1000.0
    return shift_mm > tol_mm or (dz_median_mm is not None and abs(dz_median_mm) > tol_mm)
