"""True-ortho core on synthetic scenes: a textured plane, a raised rail head, occlusion, seams.

The images are ray-traced here from a tiny scene (ground plane z = 0 with a
texture; optionally a box x ∈ [a, b], 0 ≤ z ≤ h infinite along y, whose top
has its own texture and whose faces are dark) through pinhole cameras looking
forward along +y from 2.5 m, as the locomotive camera does.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from railsight.core.true_ortho import RailOccluder, View, coarse_footprints, footprints, hidden_by_rails, mask_feather, render_tile

W, H, F = 640, 360, 400.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])


def ground_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth, non-repeating grey pattern (period ≫ a cell) in 0..255."""
    x, y = np.nan_to_num(x), np.nan_to_num(y)
    return 128 + 50 * np.sin(7.1 * x + 1.3) * np.cos(5.3 * y) + 40 * np.sin(2.3 * x - 3.7 * y)


def top_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    y = np.nan_to_num(y)
    return 230 + 10 * np.sin(40 * y)


def camera(y0: float, x0: float = 0.0, height: float = 2.5, pitch_deg: float = 15.0) -> View:
    """A camera at (x0, y0, height) looking along +y, pitched down."""
    p = math.radians(pitch_deg)
    # Camera axes in world coordinates: x right (+x), y down, z forward (+y world, tilted down).
    fwd = np.array([0.0, math.cos(p), -math.sin(p)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    r = np.stack([right, down, fwd])
    c = np.array([x0, y0, height])
    return View(f"cam{y0:g}", K, r, -r @ c, W, H)


def render(view: View, box: tuple[float, float, float] | None = None) -> np.ndarray:
    """Ray-trace the scene into a BGR image (ground texture; the box's top bright, its faces dark)."""
    with np.errstate(all="ignore"):  # rays that miss a surface have t = inf
        return _render(view, box)


def _render(view: View, box: tuple[float, float, float] | None) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    d = view.R.T @ rays
    c = view.center
    img = np.zeros(u.size)
    t_ground = np.where(d[2] < -1e-9, -c[2] / np.where(d[2] < -1e-9, d[2], -1), np.inf)
    best = t_ground.copy()
    colour = np.where(np.isfinite(t_ground), ground_texture(c[0] + t_ground * d[0], c[1] + t_ground * d[1]), 0)
    if box is not None:
        a, b, h = box
        t_top = np.where(d[2] < -1e-9, (h - c[2]) / np.where(d[2] < -1e-9, d[2], -1), np.inf)
        xt = c[0] + t_top * d[0]
        hit = np.isfinite(t_top) & (xt >= a) & (xt <= b) & (t_top < best)
        colour = np.where(hit, top_texture(xt, c[1] + t_top * d[1]), colour)
        best = np.where(hit, t_top, best)
        for face in (a, b):
            with np.errstate(divide="ignore", invalid="ignore"):
                tf = (face - c[0]) / d[0]
            zf = c[2] + tf * d[2]
            hitf = (tf > 0) & (zf >= 0) & (zf <= h) & (tf < best)
            colour = np.where(hitf, 40.0, colour)
            best = np.where(hitf, tf, best)
    img = np.clip(colour, 0, 255).reshape(H, W).astype(np.uint8)
    return cv2.merge([img, img, img])


def _render_ortho(views, images, xs, ys, z, rails=(), d=None, blend=0.15):  # type: ignore[no-untyped-def]
    X, Y = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
    Z = np.broadcast_to(np.asarray(z, np.float32), X.shape).copy() if np.ndim(z) == 0 else z.astype(np.float32)
    feather = mask_feather(np.ones((H, W), bool), 10)
    normal = np.stack([np.ones_like(X), np.zeros_like(X)])  # the "track" runs along +y: left normal is -x; d = x here
    res = render_tile(X, Y, Z, views, list(range(len(views))), lambda i: images[i], lambda i: feather, 15.0, blend,
                      d if d is not None else X, normal, rails)
    return X, Y, res


def test_plane_texture_comes_back_in_place() -> None:
    views = [camera(y) for y in (0.0, 1.0, 2.0)]
    images = [render(v) for v in views]
    xs = np.arange(-1.5, 1.5, 0.01)
    ys = np.arange(5.0, 8.0, 0.01)
    X, Y, res = _render_ortho(views, images, xs, ys, 0.0)
    assert res.alpha.mean() > 0.99  # no holes where the frames saw the ground
    got = res.bgr[..., 0]
    want = ground_texture(X.astype(float), Y.astype(float))
    err = np.abs(got - want)[res.alpha]
    assert np.median(err) < 2.0 and np.percentile(err, 99) < 12.0
    # Registered to well under a cell: the best integer shift of the texture is zero.
    scores = {}
    for dx in (-2, 0, 2):
        scores[dx] = np.mean(np.abs(got - ground_texture(X + dx * 0.01, Y.astype(float))))
    assert min(scores, key=scores.get) == 0


def test_best_view_is_the_nearest_one_that_sees_the_cell() -> None:
    views = [camera(y) for y in (0.0, 1.0, 2.0)]
    fp = [footprints(v, np.float32([0.0]), np.float32([6.0]), np.float32([0.0]), 15.0)[0][0] for v in views]
    assert fp[2] < fp[1] < fp[0]
    # A cell behind a camera is unusable; one beyond the range too.
    assert not np.isfinite(footprints(views[2], np.float32([0.0]), np.float32([1.0]), np.float32([0.0]), 15.0)[0][0])
    assert not np.isfinite(footprints(views[0], np.float32([0.0]), np.float32([30.0]), np.float32([0.0]), 15.0)[0][0])
    many = coarse_footprints(views, np.float32([0.0, 0.5]), np.float32([6.0, 7.0]), np.float32([0.0, 0.0]), 15.0,
                             [mask_feather(np.ones((H, W), bool), 10)] * 3)
    single = np.array([[footprints(v, np.float32([x]), np.float32([y]), np.float32([0.0]), 15.0)[0][0]
                        for x, y in ((0.0, 6.0), (0.5, 7.0))] for v in views])
    assert np.allclose(many, single, rtol=1e-5)  # the feather is 1 away from the image edges


def test_mask_is_never_sampled() -> None:
    views = [camera(0.0)]
    images = [render(views[0])]
    mask = np.ones((H, W), bool)
    mask[:, W // 2 :] = False  # the right half of the frame is outside the calibrated field
    feather = mask_feather(mask, 10)
    xs, ys = np.arange(-1.0, 1.0, 0.02), np.arange(5.0, 6.0, 0.02)
    X, Y = np.meshgrid(xs.astype(np.float32), ys.astype(np.float32))
    res = render_tile(X, Y, np.zeros_like(X), views, [0], lambda i: images[0], lambda i: feather, 15.0, 0.15)
    assert not res.alpha[X > 0.05].any() and res.alpha[X < -0.05].all()


def test_raised_rail_head_lands_where_its_top_is() -> None:
    """A 72 mm head 0.18 m high at x = 0.72 .. 0.792: with the head in the surface it maps in place,
    on a flat surface it moves outward by about h x / H (the issue's 5 cm)."""
    a, b, h = 0.7175, 0.7895, 0.18
    views = [camera(y) for y in np.arange(0.0, 3.0, 0.5)]
    images = [render(v, (a, b, h)) for v in views]
    xs = np.arange(0.55, 1.0, 0.002)
    ys = np.arange(6.0, 7.0, 0.01)
    X, Y = np.meshgrid(xs, ys)
    z = np.where((X >= a) & (X <= b), h, 0.0)
    rails = [RailOccluder(np.full(X.shape, a, np.float32), np.full(X.shape, b, np.float32), np.full(X.shape, h, np.float32))]

    def edge(res, lo: float, hi: float, rising: bool) -> float:  # type: ignore[no-untyped-def]
        """Steepest rise (or fall) of the median profile across the head within [lo, hi]."""
        prof = np.median(np.where(res.alpha, res.bgr[..., 0], np.nan), axis=0)
        g = np.gradient(prof)
        win = (xs >= lo) & (xs <= hi) & np.isfinite(g)
        k = np.flatnonzero(win)[int(np.argmax(g[win] if rising else -g[win]))]
        return float(xs[k])

    _, _, raised = _render_ortho(views, images, xs, ys, z, rails)
    inner, outer = edge(raised, a - 0.05, a + 0.03, True), edge(raised, b - 0.03, b + 0.004, False)
    assert abs(inner - a) <= 0.004 and abs(outer - b) <= 0.004
    # The strip just outside the head is hidden from every camera (all ride inside the rails): not filled.
    assert not raised.alpha[:, (xs > b + 0.01) & (xs < b + 0.04)].any()
    _, _, flat = _render_ortho(views, images, xs, ys, 0.0)
    inner_flat = edge(flat, a - 0.02, a + 0.1, True)
    shift = inner_flat - a
    assert 0.04 < shift < 0.07  # h * x / (H - h) ≈ 0.18 * 0.72 / 2.32 = 0.056


def test_hidden_by_rails_geometry() -> None:
    view = camera(0.0)
    rail = [RailOccluder(np.float32([0.72]), np.float32([0.79]), np.float32([0.18]))]
    normal = np.float32([[1.0], [0.0]])

    def hidden(x: float, z: float = 0.0) -> bool:
        xs = np.float32([x])
        return bool(hidden_by_rails(view, xs, np.float32([5.0]), np.float32([z]), xs, normal, rail)[0])

    assert not hidden(0.60)  # inside the track, in front of the rail as the camera sees it
    assert hidden(0.80) and hidden(0.83)  # just outside: behind the head
    assert not hidden(1.2)  # far enough out, the sight line clears the head
    assert not hidden(0.75, 0.18)  # the head's top itself


def test_seams_are_blended() -> None:
    """Two views with a brightness difference: across the seam the ortho changes gradually, not in one step."""
    views = [camera(0.0), camera(1.5)]
    images = [render(views[0]), cv2.add(render(views[1]), np.full((H, W, 3), 30, np.uint8))]
    xs, ys = np.arange(-0.5, 0.5, 0.01), np.arange(4.0, 10.0, 0.01)
    X, Y, res = _render_ortho(views, images, xs, ys, 0.0)
    diff = (res.bgr[..., 0] - ground_texture(X.astype(float), Y.astype(float))).mean(axis=1)  # 0: view 0, 30: view 1
    assert diff[0] < 5 and diff[-1] > 25  # the nearest rows only the first camera sees; the rest the second sees better
    steps = np.abs(np.diff(diff))
    assert steps.max() < 10  # no hard seam: the 30 DN jump is spread
    assert ((diff > 5) & (diff < 25)).sum() >= 3  # a blend zone of several cells


def test_mask_feather_falls_off_at_edges() -> None:
    mask = np.zeros((50, 50), bool)
    mask[10:40, 10:40] = True
    f = mask_feather(mask, 5)
    assert f[25, 25] == 1.0 and f[0, 0] == 0.0
    assert 0 < f[10, 25] < f[12, 25] < f[20, 25]


@pytest.mark.parametrize("blend", [0.0, 0.15])
def test_no_view_no_pixel(blend: float) -> None:
    X, Y = np.meshgrid(np.arange(0, 1, 0.1, dtype=np.float32), np.arange(0, 1, 0.1, dtype=np.float32))
    res = render_tile(X, Y, np.zeros_like(X), [], [], lambda i: None, lambda i: None, 15.0, blend)  # type: ignore[arg-type, return-value]
    assert not res.alpha.any()
