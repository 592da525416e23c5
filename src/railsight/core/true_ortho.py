"""True orthophoto rendering of one tile: best view per ground cell, occlusion by the rails, feathered seams.

For each ground cell (its 3-D point on the surface model) and each key frame
that may see it, the cell's *pixel footprint* on the ground is
``range / (f * sqrt(cos(incidence)))`` (the square root of the ground area
one image pixel covers there).  A view is unusable for a cell when the point
is behind it, outside its image or its validity mask (the calibrated field),
farther than ``max_range``, or hidden by a rail head standing between the
point and the camera.  The best view has the smallest footprint; views whose
footprint is within ``blend_band`` of the best one are blended with weights
falling linearly to zero at the band's edge; since a view's footprint grows
towards its mask edge, the next view takes over there gradually, so seams
between key frames are gradual rather than steps.

The images are the key frames undistorted to a PINHOLE camera, so projection
is ``K (R X + t)``.  Everything works on arrays of one tile; the caller
supplies the images and their feather maps (:func:`mask_feather`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["RailOccluder", "TileResult", "View", "coarse_footprints", "footprints", "hidden_by_rails", "mask_feather", "render_tile"]


@dataclass(frozen=True)
class View:
    """A key frame's pinhole camera in the model frame.

    Attributes
    ----------
    name
        Image name (``images/000123.jpg``).
    K
        ``(3, 3)`` intrinsic matrix of the undistorted image (OpenCV pixel convention).
    R, t
        World → camera rotation and translation (``X_cam = R X + t``; OpenCV axes).
    width, height
        Image size.
    """

    name: str
    K: FloatArray
    R: FloatArray
    t: FloatArray
    width: int
    height: int

    @cached_property
    def center(self) -> FloatArray:
        """Camera centre in the model frame (computed once: every tile asks every view for it)."""
        return -self.R.T @ self.t

    def project(self, x: NDArray, y: NDArray, z: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Pixel ``(u, v)`` and depth of points (float32 arrays of one shape)."""
        R = self.R.astype(np.float32)
        t = self.t.astype(np.float32)
        xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
        yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
        zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
        # Points behind the camera get finite (far off-image) pixels; callers test the depth.
        inv = np.float32(1.0) / np.maximum(zc, np.float32(1e-3))
        u = np.clip(np.float32(self.K[0, 0]) * xc * inv + np.float32(self.K[0, 2]), -1e4, 1e4)
        v = np.clip(np.float32(self.K[1, 1]) * yc * inv + np.float32(self.K[1, 2]), -1e4, 1e4)
        return u, v, zc


@dataclass(frozen=True)
class RailOccluder:
    """A rail head as an occluder over a tile: lateral band ``[low, high]`` and top height per cell."""

    low: NDArray[np.float32]
    high: NDArray[np.float32]
    top: NDArray[np.float32]


def mask_feather(mask: NDArray[np.bool_], feather_px: float) -> NDArray[np.float32]:
    """Per-pixel weight of a view: 0 outside the mask (and the image), rising to 1 at ``feather_px`` inside."""
    m = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)
    m[1:-1, 1:-1] = mask.astype(np.uint8)
    dist = cv2.distanceTransform(m, cv2.DIST_L2, 3)[1:-1, 1:-1]
    if feather_px <= 0:
        return (dist > 0).astype(np.float32)
    w = np.clip(dist / np.float32(feather_px), 0.0, 1.0).astype(np.float32)
    # Keep a floor inside the mask so a cell seen only near an edge is still filled.
    w[(dist > 0) & (w < 1e-3)] = 1e-3
    return w


def footprints(
    view: View, x: NDArray, y: NDArray, z: NDArray, max_range: float
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Pixel footprint (m; inf where unusable by geometry alone) of ground points in ``view``, and their pixels.

    Does not check the mask or occlusion (see :func:`render_tile`).
    """
    u, v, depth = view.project(x, y, z)
    c = view.center.astype(np.float32)
    dx, dy, dz = c[0] - x, c[1] - y, c[2] - z
    rng = np.sqrt(dx * dx + dy * dy + dz * dz)
    cos_inc = np.abs(dz) / np.maximum(rng, np.float32(1e-6))
    f = np.float32(0.5 * (view.K[0, 0] + view.K[1, 1]))
    fp = rng / (f * np.sqrt(np.maximum(cos_inc, np.float32(1e-3))))
    ok = (depth > 0.05) & (u >= -0.5) & (u <= view.width - 0.5) & (v >= -0.5) & (v <= view.height - 0.5) & (rng <= max_range)
    return np.where(ok, fp, np.float32(np.inf)).astype(np.float32), u, v


def coarse_footprints(
    views: Sequence[View], x: NDArray, y: NDArray, z: NDArray, max_range: float, feathers: Sequence[NDArray[np.float32]]
) -> NDArray[np.float32]:
    """``(V, P)`` effective pixel footprints (divided by the feather weight) of points ``(P,)`` in several views.

    inf where unusable (behind, outside the image or the mask, beyond the range).
    """
    R = np.stack([v.R for v in views]).astype(np.float32)  # (V, 3, 3)
    t = np.stack([v.t for v in views]).astype(np.float32)
    C = np.stack([v.center for v in views]).astype(np.float32)
    K = np.stack([v.K for v in views]).astype(np.float32)
    P = np.stack([x, y, z]).astype(np.float32)  # (3, P)
    cam = R @ P + t[:, :, None]  # (V, 3, P)
    depth = cam[:, 2]
    inv = 1.0 / np.maximum(depth, np.float32(1e-3))
    u = K[:, 0, 0, None] * cam[:, 0] * inv + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * cam[:, 1] * inv + K[:, 1, 2, None]
    rel = C[:, :, None] - P[None]
    rng = np.sqrt(np.sum(rel * rel, axis=1))
    cos_inc = np.abs(rel[:, 2]) / np.maximum(rng, np.float32(1e-6))
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    fp = rng / (f[:, None] * np.sqrt(np.maximum(cos_inc, np.float32(1e-3))))
    out = np.full(fp.shape, np.inf, np.float32)
    for k, view in enumerate(views):
        ok = (depth[k] > 0.05) & (rng[k] <= max_range) & (u[k] >= -0.5) & (u[k] <= view.width - 0.5)
        ok &= (v[k] >= -0.5) & (v[k] <= view.height - 0.5)
        fw = feathers[k]
        ui = np.clip(u[k], 0, fw.shape[1] - 1).astype(np.int32)
        vi = np.clip(v[k], 0, fw.shape[0] - 1).astype(np.int32)
        wk = fw[vi, ui]
        ok &= wk > 0
        out[k, ok] = fp[k, ok] / wk[ok]  # the effective footprint, as render_tile weighs views
    return out


def hidden_by_rails(
    view: View, x: NDArray, y: NDArray, z: NDArray, d: NDArray, normal: NDArray, rails: Sequence[RailOccluder]
) -> NDArray[np.bool_]:
    """Cells whose line of sight to ``view``'s camera passes through a rail head.

    In the cross-section at the cell (the rail is straight over the short
    distance where a sight line can meet it), the sight line's lateral offset
    grows linearly with height from the cell's ``d`` to the camera's; it is
    blocked when, below the head's top, it crosses the head's band.

    Parameters
    ----------
    x, y, z, d
        Cell coordinates, height and lateral offset.
    normal
        ``(2, …)`` left unit normal of the axis at each cell.
    """
    c = view.center.astype(np.float32)
    d_cam = d + (c[0] - x) * normal[0] + (c[1] - y) * normal[1]
    hidden = np.zeros(np.shape(x), bool)
    rise = np.maximum(c[2] - z, np.float32(1e-3))
    for r in rails:
        below = z < r.top - np.float32(0.01)
        frac = np.clip((r.top - z) / rise, 0.0, 1.0)
        d_top = d + (d_cam - d) * frac  # the sight line's offset at the head's top height
        lo = np.minimum(d, d_top)
        hi = np.maximum(d, d_top)
        hidden |= below & (hi >= r.low) & (lo <= r.high)
    return hidden


@dataclass
class TileResult:
    """A rendered tile: colour (BGR float32), coverage, best footprint, and views used."""

    bgr: NDArray[np.float32]
    alpha: NDArray[np.bool_]
    footprint: NDArray[np.float32]
    views_used: list[int]


def _remap(src: NDArray, u: NDArray[np.float32], v: NDArray[np.float32], border: int) -> NDArray:
    """``cv2.remap`` of 1-D point lists (OpenCV limits a map's side to 32767, so they go in rows of 1024)."""
    n = len(u)
    rows = max(1, -(-n // 1024))
    pad = rows * 1024 - n
    mu = np.concatenate([u, np.full(pad, -10.0, np.float32)]).reshape(rows, 1024)
    mv = np.concatenate([v, np.full(pad, -10.0, np.float32)]).reshape(rows, 1024)
    out = cv2.remap(src, mu, mv, cv2.INTER_LINEAR, borderMode=border, borderValue=0)
    return out.reshape(rows * 1024, *src.shape[2:])[:n]


def render_tile(
    x: NDArray[np.float32],
    y: NDArray[np.float32],
    z: NDArray[np.float32],
    views: Sequence[View],
    candidates: Sequence[int],
    image: Callable[[int], NDArray[np.uint8]],
    feather: Callable[[int], NDArray[np.float32]],
    max_range: float,
    blend_band: float,
    d: NDArray[np.float32] | None = None,
    normal: NDArray[np.float32] | None = None,
    rails: Sequence[RailOccluder] = (),
    coarse: int = 8,
    valid: NDArray[np.bool_] | None = None,
) -> TileResult:
    """Render one tile of a true orthophoto.

    Parameters
    ----------
    x, y, z
        ``(h, w)`` float32 model coordinates of the tile's cell centres on the surface.
    views
        All key frames.
    candidates
        Indices of the views that may see the tile.
    image, feather
        ``image(i)`` returns view ``i``'s BGR image, ``feather(i)`` its feather weights (:func:`mask_feather`).
    max_range
        Cells farther than this from a camera are not sampled from it (m).
    blend_band
        Relative footprint band of views blended with the best one (0: best only).
    d, normal, rails
        Lateral offsets ``(h, w)``, axis normals ``(2, h, w)`` and the rail heads (per-cell arrays), for
        occlusion (omit: no occlusion test).
    coarse
        Views are preselected on every ``coarse``-th cell; each view is then evaluated only on the
        cells near the coarse cells where it can matter.
    valid
        Cells to render (default all; e.g. the corridor).

    Returns
    -------
    TileResult
    """
    h, w = x.shape
    valid = np.ones((h, w), bool) if valid is None else valid
    # 1. Preselect on a coarse subgrid, per view, the cells where it can matter (mask included).
    xs, ys, zs = x[::coarse, ::coarse], y[::coarse, ::coarse], z[::coarse, ::coarse]
    hc, wc = xs.shape
    used: list[int] = []
    cells: list[NDArray[np.intp]] = []
    if len(candidates):
        stack = coarse_footprints([views[i] for i in candidates], xs.ravel(), ys.ravel(), zs.ravel(), max_range,
                                  [feather(i) for i in candidates]).reshape(len(candidates), hc, wc)
        # Only the two smallest footprints per cell are needed: a partition, not a sort of all the views.
        if len(candidates) > 1:
            two = np.partition(stack, 1, axis=0)
            best, second = two[0], two[1]
        else:
            best = second = stack[0]
        # Every view within the blend band of the best, with a margin; near a rail also the second
        # best (the rail may hide the best one in some cells).
        limit = best * np.float32(1.0 + blend_band)
        if rails and d is not None:
            dc = d[::coarse, ::coarse]
            near = np.zeros(dc.shape, bool)
            for r in rails:
                near |= (dc >= r.low[::coarse, ::coarse] - 0.6) & (dc <= r.high[::coarse, ::coarse] + 0.6)
            limit = np.where(near, np.maximum(limit, second), limit)
        limit = limit * np.float32(1.1)
        for k, i in enumerate(candidates):
            m = np.isfinite(stack[k]) & (stack[k] <= limit)
            if not m.any():
                continue
            # The cells of coarse block (i, j) lie between samples (i, j) .. (i + 1, j + 1): a view
            # serves the block when it serves any of its four corners.
            m[:-1] |= m[1:]
            m[:, :-1] |= m[:, 1:]
            full = np.repeat(np.repeat(m, coarse, axis=0), coarse, axis=1)[:h, :w] & valid
            idx = np.flatnonzero(full)
            if len(idx):
                used.append(i)
                cells.append(idx)
    # 2. Per view, on its cells: footprint, masked and occlusion-tested.
    xf, yf, zf = x.ravel(), y.ravel(), z.ravel()
    occluding = bool(rails) and d is not None and normal is not None
    if occluding:
        # Flattened once (ravel copies a strided array; per view it would copy again).
        df = np.ascontiguousarray(d).ravel()
        nf = np.ascontiguousarray(normal).reshape(2, -1)
        rf = [(np.ascontiguousarray(r.low).ravel(), np.ascontiguousarray(r.high).ravel(), np.ascontiguousarray(r.top).ravel()) for r in rails]
        # Only cells below a head's top and within a metre of it can be hidden by it (a sight line
        # rises at least ~1:3 from the ground to a camera a few metres above): test those alone.
        near_rail = np.zeros(h * w, bool)
        for lo, hi, tp in rf:
            near_rail |= (df >= lo - 1.0) & (df <= hi + 1.0) & (zf < tp - np.float32(0.01))
    best_fp = np.full(h * w, np.inf, np.float32)
    per_view = []
    for i, idx in zip(used, cells, strict=True):
        xk, yk, zk = xf[idx], yf[idx], zf[idx]
        fp, u, v = footprints(views[i], xk, yk, zk, max_range)
        fw = _remap(feather(i), u, v, cv2.BORDER_CONSTANT)
        bad = fw <= 0
        if occluding:
            sub = np.flatnonzero(near_rail[idx])
            if len(sub):
                ids = idx[sub]
                occ = [RailOccluder(lo[ids], hi[ids], tp[ids]) for lo, hi, tp in rf]
                bad[sub] |= hidden_by_rails(views[i], xk[sub], yk[sub], zk[sub], df[ids], nf[:, ids], occ)
        fp[bad] = np.inf
        keep = np.isfinite(fp)
        # Effective footprint: a view counts as coarser towards its mask edge, so that near the
        # edge the next view takes over gradually (the feather) instead of at a step.
        idx, fp, u, v = idx[keep], fp[keep] / fw[keep], u[keep], v[keep]
        best_fp[idx] = np.minimum(best_fp[idx], fp)
        per_view.append((i, idx, fp, u, v))
    # 3. Blend: weights fall from 1 at the best footprint to 0 at (1 + blend_band) times it.
    acc = np.zeros((h * w, 3), np.float32)
    wsum = np.zeros(h * w, np.float32)
    for i, idx, fp, u, v in per_view:
        if not len(idx):
            continue
        b = best_fp[idx]
        if blend_band > 0:
            wt = np.clip(1.0 - (fp / b - 1.0) * np.float32(1.0 / blend_band), 0.0, 1.0)
        else:
            wt = (fp <= b).astype(np.float32)
        sel = wt > 0
        if not sel.any():
            continue
        idx, wt = idx[sel], wt[sel]
        sample = _remap(image(i), u[sel], v[sel], cv2.BORDER_REFLECT)
        acc[idx] += sample.astype(np.float32) * wt[:, None]
        wsum[idx] += wt
    alpha = wsum > 0
    bgr = np.asarray(acc / np.maximum(wsum, np.float32(1e-12))[:, None], dtype=np.float32)  # float32 / float32: no copy
    fp_out = np.where(np.isfinite(best_fp), best_fp, np.float32(np.nan)).astype(np.float32)  # effective, see above
    return TileResult(bgr.reshape(h, w, 3), alpha.reshape(h, w), fp_out.reshape(h, w), used)
