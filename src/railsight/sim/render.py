"""Vectorised CPU renderer of the synthetic corridor (analytic ray casting).

Per-pixel camera rays are computed ONCE with :func:`railsight.core.lens.pixel_rays`,
only inside the lens's field stop.  Each frame rotates them into a horizontal
frame aligned with the track at the camera (:class:`railsight.sim.alignment.LocalFrame`)
and intersects them analytically with

* the ground: a cross-section of flat ballast top, side slopes, cess and fields
  (a piecewise-linear profile in the lateral offset ``d``), with sleepers as
  slightly raised boxes (top and front faces);
* the rails as SOLID boxes (head top plane and the vertical faces down to the
  sleeper top), so the 0.18 m rail height shows parallax and hides what is behind;
* flat ArUco targets (texture from ``cv2.aruco.generateImageMarker`` sampled
  bilinearly on a mip pyramid chosen from the pixel footprint);
* masts (vertical cylinders); a sky gradient and distance haze.

The nearest hit wins.  Pixels on the silhouette of rails, targets and masts are
re-rendered with ``aa_samples`` sub-pixel rays and averaged (antialiasing), so
edges are located to a small fraction of a pixel.  Textures are procedural,
indexed by track coordinates ``(s, d)``, seeded, and identical between frames, so
the world is rigid for structure from motion.

Field stop
----------
The paper's distortion polynomial folds back beyond a radius (DESIGN.md, "A
trap in the paper's camera").  This renderer NEVER extrapolates it: pixels
whose normalised distorted radius ``hypot((u-cx)/fx, (v-cy)/fy)`` exceeds
:attr:`Renderer.field_stop_radius` (``field_stop_fraction`` × the valid
distorted radius of :func:`railsight.core.lens.valid_field`) are rendered black,
as behind a field stop, with a soft vignette just inside it.
:attr:`Renderer.field_mask` is the boolean image of rendered pixels.

Motion blur averages a few resampled copies of the sharp (mid-exposure) frame
along each pixel's image flow between the start and the end of the exposure
(computed from the hit points and the poses at those times).  Sensor noise is
Gaussian with a signal-dependent (shot-like) variance, seeded per frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.lens import CameraModel, distort_normalized, pixel_rays, valid_field
from railsight.errors import ParameterError
from railsight.sim.alignment import LocalFrame
from railsight.sim.world import World

F32 = np.float32

# Material ids.
SKY, BALLAST, SLEEPER_TOP, SLEEPER_SIDE, CESS, FIELD, SLOPE, RAIL_TOP, RAIL_FACE, MAST, TARGET = range(11)
# Silhouette classes (edges between different classes are antialiased).
_CLASS_OF = np.array([0, 0, 0, 0, 0, 0, 0, 1, 2, 4, 3], dtype=np.uint8)

# BGR base colours (0..255) and texture contrast and scale (texture metres per world metre) per material.
_BASE = np.array(
    [
        [235, 205, 170],  # sky (unused, gradient)
        [128, 132, 138],  # ballast
        [176, 180, 182],  # sleeper top (concrete)
        [120, 124, 126],  # sleeper side (shadowed)
        [92, 118, 132],  # cess (earth)
        [70, 118, 96],  # field (vegetation)
        [118, 122, 128],  # slope (ballast)
        [205, 208, 212],  # rail top (polished)
        [52, 64, 84],  # rail face (rust)
        [150, 150, 146],  # mast
        [255, 255, 255],  # target (texture)
    ],
    dtype=F32,
)
_CONTRAST = np.array([0, 0.55, 0.18, 0.15, 0.45, 0.5, 0.55, 0.05, 0.12, 0.12, 0], dtype=F32)
_SCALE = np.array([1, 1, 1, 1, 0.5, 0.25, 1, 2, 2, 1, 1], dtype=F32)
_HAZE = np.array([222, 214, 200], dtype=F32)
_ZENITH = np.array([205, 150, 95], dtype=F32)


@dataclass(frozen=True)
class RenderSettings:
    """Renderer options.

    Attributes
    ----------
    exposure_s
        Exposure time for motion blur (0 disables blur).
    blur_samples
        Maximum number of resampled copies averaged along the flow.
    read_noise
        Standard deviation of the additive Gaussian noise (DN).
    shot_noise
        Signal-dependent variance per DN (variance = read² + shot × value).
    aa_samples
        Sub-pixel rays per silhouette pixel (0 or 1 disables antialiasing).
    max_range_m
        Ground beyond this range is fully hazed.
    field_stop_fraction
        Field-stop radius as a fraction of the lens's valid distorted radius.
    vignetting
        Relative darkening at the field stop (cos⁴-like fall-off).
    texel_m
        Size of a texel of the ground detail texture.
    seed
        Seed of textures and noise.
    """

    exposure_s: float = 1.0 / 500.0
    blur_samples: int = 5
    read_noise: float = 1.5
    shot_noise: float = 0.03
    aa_samples: int = 8
    max_range_m: float = 320.0
    field_stop_fraction: float = 0.985
    vignetting: float = 0.25
    texel_m: float = 0.004
    seed: int = 0


def _periodic_blur(img: NDArray, sigma: float) -> NDArray:
    pad = int(3 * sigma) + 1
    big = np.pad(img, pad, mode="wrap")
    return cv2.GaussianBlur(big, (0, 0), sigma)[pad:-pad, pad:-pad]


def _detail_texture(seed: int, shape: tuple[int, int] = (1024, 4096)) -> list[NDArray]:
    """Seeded periodic grey texture (ballast-like blobs with fine grain) and its mip pyramid (uint8)."""
    rng = np.random.default_rng([seed, 3])
    h, w = shape
    a = _periodic_blur(rng.standard_normal((h, w)).astype(F32), 2.2)
    a /= a.std()
    b = _periodic_blur(rng.standard_normal((h, w)).astype(F32), 7.0)
    b /= b.std()
    c = rng.standard_normal((h, w)).astype(F32)
    tex = 0.5 + 0.3 * np.tanh(1.6 * a) + 0.12 * b + 0.05 * c
    tex = np.clip(tex * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)
    levels = [tex]
    while min(levels[-1].shape) > 16 and len(levels) < 9:
        t = levels[-1]
        p = 4
        big = np.pad(t, p, mode="wrap")
        levels.append(cv2.pyrDown(big)[p // 2 : -p // 2, p // 2 : -p // 2].copy())
    return levels


def _sample(tex: NDArray, u: NDArray, v: NDArray, wrap: bool) -> NDArray:
    """Bilinear samples of a single-channel float32 texture at texel coordinates (pixel centres at integers)."""
    n = u.shape[0]
    if n == 0:
        return np.zeros(0, F32)
    # BORDER_WRAP wraps any coordinate (no explicit modulo needed).
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    if wrap:
        # Reduce coordinates into the tile first: remap converts maps to 16-bit
        # fixed point and does not wrap coordinates several tiles away.
        u = np.mod(u, F32(tex.shape[1]))
        v = np.mod(v, F32(tex.shape[0]))
    mu = np.concatenate([u.astype(F32), np.zeros(pad, F32)]).reshape(rows, cols)
    mv = np.concatenate([v.astype(F32), np.zeros(pad, F32)]).reshape(rows, cols)
    out = cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=border)
    out = out.reshape(-1)[:n]
    return out.astype(F32) * F32(1.0 / 255.0) if out.dtype == np.uint8 else out


def _sample_mip(levels: Sequence[NDArray], u0: NDArray, v0: NDArray, lev: NDArray, wrap: bool) -> NDArray:
    """Trilinear samples: level ``lev`` (float, 0 = finest) of a pyrDown pyramid; coordinates in level-0 texels."""
    n = u0.shape[0]
    out = np.empty(n, F32)
    top = len(levels) - 1
    lev = np.clip(lev, 0.0, top - 1e-3).astype(F32)
    li = lev.astype(np.int8)
    for level in range(top):
        idx = np.flatnonzero(li == level)
        if idx.size == 0:
            continue
        uu, vv = u0[idx], v0[idx]
        fr = lev[idx] - level
        sc0 = F32(1.0 / 2**level)
        a = _sample(levels[level], uu * sc0, vv * sc0, wrap)
        b = _sample(levels[level + 1], uu * (sc0 * 0.5), vv * (sc0 * 0.5), wrap)
        out[idx] = a + fr * (b - a)
    return out


@dataclass
class _Ctx:
    """Per-frame state shared by the shading passes."""

    frame: LocalFrame
    c: NDArray  # camera centre, local frame
    s0: float
    world_to_cam: NDArray
    cam_world: NDArray
    masts: list[tuple[float, float, float, float, tuple[int, int, int, int]]]
    targets: list[tuple[int, float, float, float, float, float, tuple[int, int, int, int]]]


class Renderer:
    """Render frames of a :class:`~railsight.sim.world.World` through a :class:`~railsight.core.lens.CameraModel`.

    Parameters
    ----------
    world
        The world.
    camera
        Lens and image size (any size; e.g. ``PAPER_HERO5.scaled(0.25)`` for tests).
    settings
        Render options.
    """

    def __init__(self, world: World, camera: CameraModel, settings: RenderSettings | None = None) -> None:
        st = settings or RenderSettings()
        if st.field_stop_fraction <= 0 or st.field_stop_fraction > 1:
            raise ParameterError(f"field_stop_fraction={st.field_stop_fraction} must be in (0, 1]")
        if st.exposure_s < 0 or st.exposure_s > 0.1:
            raise ParameterError(f"exposure_s={st.exposure_s} must be between 0 and 0.1 s")
        self.world = world
        self.camera = camera
        self.settings = st
        w, h = camera.width, camera.height
        vf = valid_field(camera)
        #: Field-stop radius in normalised distorted units; pixels beyond are black.
        self.field_stop_radius = float(min(vf.distorted_radius * st.field_stop_fraction, 50.0))
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rd = np.hypot((uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy)
        inside = rd < self.field_stop_radius
        rays = np.full((h, w, 3), np.nan)
        r_in, ok = pixel_rays(uu[inside], vv[inside], camera)
        rays[inside] = r_in
        inside[inside] = ok
        #: Boolean (H, W) image of the pixels inside the field stop (rendered).
        self.field_mask = inside
        self.pix = np.flatnonzero(inside.ravel()).astype(np.int64)
        self.pu = uu.ravel()[self.pix].astype(F32)
        self.pv = vv.ravel()[self.pix].astype(F32)
        self.rays = np.ascontiguousarray(rays.reshape(-1, 3)[self.pix].T).astype(F32)  # (3, N)
        # Ray derivatives per pixel (for sub-pixel rays and footprints), central differences.
        gu = np.gradient(rays, axis=1)
        gv = np.gradient(rays, axis=0)
        for g, ax in ((gu, 1), (gv, 0)):
            bad = ~np.isfinite(g).all(axis=-1)
            fwd = np.diff(rays, axis=ax, append=np.nan)
            bwd = np.diff(rays, axis=ax, prepend=np.nan)
            alt = np.where(np.isfinite(fwd), fwd, bwd)
            g[bad] = alt[bad]
        self.ray_du = np.ascontiguousarray(np.nan_to_num(gu.reshape(-1, 3)[self.pix]).T).astype(F32)
        self.ray_dv = np.ascontiguousarray(np.nan_to_num(gv.reshape(-1, 3)[self.pix]).T).astype(F32)
        self.pixang = np.sqrt(
            np.linalg.norm(self.ray_du, axis=0) * np.linalg.norm(self.ray_dv, axis=0)
        ).astype(F32)
        index_flat = np.full(h * w, -1, np.int32)
        index_flat[self.pix] = np.arange(len(self.pix), dtype=np.int32)
        self.index_image = index_flat.reshape(h, w)
        # Vignette: cos⁴-like darkening with a soft roll-off just inside the field stop.
        rr = np.clip(rd / self.field_stop_radius, 0.0, 1.0)
        soft = np.clip((1.0 - rr) / 0.012, 0.0, 1.0)
        self.vignette = ((1.0 - st.vignetting * rr**4) * soft * inside).astype(F32)
        self._vignette3 = np.ascontiguousarray(np.repeat(self.vignette[..., None], 3, axis=2))
        self._mask_u8 = inside.astype(np.uint8) * 255
        # Quarter-resolution grid for the motion-blur flow.
        step = 4
        self._fv, self._fu = np.mgrid[step // 2 : h : step, step // 2 : w : step]
        self._fidx = self.index_image[self._fv, self._fu]
        # Textures.
        self.detail = _detail_texture(st.seed)
        self._marker_cache: dict[int, list[NDArray]] = {}
        import cv2.aruco as aruco

        self._dic = aruco.getPredefinedDictionary(getattr(aruco, world.spec.target_dictionary))
        self._modules = self._dic.markerSize + 2
        self._tpm = 16
        self._plate = world.target_plate_size()
        rng = np.random.default_rng([st.seed, 5])
        self._sleeper_shade = (0.85 + 0.3 * rng.random(4096)).astype(F32)
        self._noise = rng.standard_normal((2, h + 32, w + 32, 3)).astype(F32)
        self._buf = np.zeros((h * w, 3), F32)

    # ------------------------------------------------------------------ helpers
    def _marker_levels(self, marker_id: int) -> list[NDArray]:
        if marker_id not in self._marker_cache:
            n = self._modules * self._tpm
            img = cv2.aruco.generateImageMarker(self._dic, marker_id, n, borderBits=1)
            plate = np.full((n + 2 * self._tpm, n + 2 * self._tpm), 255, np.uint8)
            plate[self._tpm : self._tpm + n, self._tpm : self._tpm + n] = img
            lv: list[NDArray] = [plate.astype(F32) / 255.0]
            while min(lv[-1].shape) > 8:
                lv.append(cv2.pyrDown(lv[-1], borderType=cv2.BORDER_REPLICATE))
            self._marker_cache[marker_id] = lv
        return self._marker_cache[marker_id]

    def _project_bbox(self, pts_world: NDArray, ctx: _Ctx, pad: float) -> tuple[int, int, int, int] | None:
        """Pixel bounding box of world points (conservative when some are outside the field)."""
        cam = self.camera
        pc = (pts_world - ctx.cam_world) @ ctx.world_to_cam.T
        front = pc[:, 2] > 0.05
        if not front.any():
            return None
        x = pc[front, 0] / pc[front, 2]
        y = pc[front, 1] / pc[front, 2]
        lim = valid_field(cam).undistorted_radius
        ok = np.hypot(x, y) < lim
        if not ok.any():
            if front.all():
                return None
            return (0, cam.width, 0, cam.height)
        xd, yd = distort_normalized(x[ok], y[ok], cam)
        u = cam.fx * xd + cam.cx
        v = cam.fy * yd + cam.cy
        if not ok.all() or not front.all():
            pad = max(pad, 0.08 * cam.width)
            if not front.all():
                return (0, cam.width, 0, cam.height)
        u0 = int(max(0, math.floor(u.min() - pad)))
        u1 = int(min(cam.width, math.ceil(u.max() + pad + 1)))
        v0 = int(max(0, math.floor(v.min() - pad)))
        v1 = int(min(cam.height, math.ceil(v.max() + pad + 1)))
        if u0 >= u1 or v0 >= v1:
            return None
        return (u0, u1, v0, v1)

    def _context(self, center: NDArray, rotation: NDArray) -> _Ctx:
        world = self.world
        al = world.alignment
        s_guess, _ = al.to_track(np.array([center[0]]), np.array([center[1]]), s_hint=self._s_hint(center))
        s0 = float(s_guess[0])
        lf = LocalFrame(al, s0, behind_m=40.0, ahead_m=self.settings.max_range_m + 60.0)
        L = lf.local_to_world_dir()
        c_loc = L @ (np.asarray(center, dtype=np.float64) - np.array(lf.origin))
        ctx = _Ctx(lf, c_loc, s0, np.asarray(rotation, np.float64), np.asarray(center, np.float64), [], [])
        rng_max = self.settings.max_range_m
        pad = 3.0
        for m in world.masts:
            if not (s0 - 20.0 < m.s < s0 + rng_max):
                continue
            ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
            hs = np.linspace(m.base_h, m.top_h, 12)
            r = world.spec.mast_radius_m
            pts = np.array([[m.e + r * math.cos(a), m.n + r * math.sin(a), hh] for a in ang for hh in hs])
            bb = self._project_bbox(pts, ctx, pad + 2)
            if bb is None:
                continue
            mx, my = lf.to_local(m.e, m.n)
            ctx.masts.append((float(mx), float(my), m.base_h - lf.origin[2], m.top_h - lf.origin[2], bb))
        half = 0.5 * self._plate
        for t in world.targets:
            if not (s0 - 10.0 < t.s < s0 + 120.0):
                continue
            c = np.array(t.center)
            ct, sn = math.cos(t.yaw), math.sin(t.yaw)
            fw = np.array([ct, sn, 0.0])
            lf_ = np.array([-sn, ct, 0.0])
            g = np.linspace(-half, half, 5)
            pts = np.array([c + a * fw + b * lf_ for a in g for b in g])
            bb = self._project_bbox(pts, ctx, pad)
            if bb is None:
                continue
            tx, ty = lf.to_local(c[0], c[1])
            yaw = t.yaw - lf.theta0
            ctx.targets.append((t.id, float(tx), float(ty), float(c[2] - lf.origin[2]), math.cos(yaw), math.sin(yaw), bb))
        return ctx

    def _s_hint(self, center: NDArray) -> float:
        al = self.world.alignment
        d2 = (al.e - center[0]) ** 2 + (al.n - center[1]) ** 2
        return float(al.s[int(np.argmin(d2))])

    # ------------------------------------------------------------------ shading
    def _shade(
        self,
        D: NDArray,
        pixang: NDArray,
        ctx: _Ctx,
        candidates: Callable[[tuple[int, int, int, int]], NDArray],
    ) -> tuple[NDArray, NDArray, NDArray]:
        """Cast rays ``D`` (3, n) in the local frame; return colour (n, 3), range (n,), material (n,)."""
        world = self.world
        sp = world.spec
        n = D.shape[1]
        Dx, Dy, Dz = D[0], D[1], D[2]
        cx, cy, cz = (F32(v) for v in ctx.c)
        g = F32(world.alignment.grade)
        tbest = np.full(n, np.inf, F32)
        mat = np.zeros(n, np.uint8)
        tex_a = np.zeros(n, F32)  # texture coordinates (metres)
        tex_b = np.zeros(n, F32)
        shade = np.ones(n, F32)
        # ---------------------------------------------------------- ground
        z_st = F32(world.sleeper_top_z)
        den = Dz - g * Dx
        neg = den < -1e-5
        k0 = int(np.argmax(neg)) if neg.any() else n
        sl = slice(k0, n)
        gx, gy, gz, dn = Dx[sl], Dy[sl], Dz[sl], den[sl]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (z_st + g * cx - cz) / dn
        tmax = F32(self.settings.max_range_m)
        hit = (dn < -1e-5) & (t1 > 0) & (t1 <= tmax)  # beyond max range: haze (sky colour)
        t1 = np.where(hit, np.minimum(t1, tmax), tmax)
        X = cx + t1 * gx
        Y = cy + t1 * gy
        srel, d, tx, ty, kk = ctx.frame.track_coords(X, Y, iterations=1)
        vt = gx * tx + gy * ty
        vn = gy * tx - gx * ty
        u_s = vt / (1.0 - kk * d)
        b = gz - g * u_s
        sphase = F32(math.fmod(ctx.s0, sp.sleeper_pitch_m))
        pitch = F32(sp.sleeper_pitch_m)
        sw2 = F32(0.5 * sp.sleeper_width_m)
        sl2 = F32(0.5 * sp.sleeper_length_m)
        offs = world.track_offsets

        def in_sleeper(s_r: NDArray, dd: NDArray) -> NDArray:
            q = (s_r + sphase) / pitch
            fr = np.abs(q - np.rint(q)) * pitch <= sw2
            band = np.abs(dd - F32(offs[0])) <= sl2
            for o in offs[1:]:
                band |= np.abs(dd - F32(o)) <= sl2
            return fr & band

        m_sl = hit & in_sleeper(srel, d)
        gm = np.where(m_sl, SLEEPER_TOP, BALLAST).astype(np.uint8)
        tau = np.zeros_like(t1)
        pd, pz = world.profile_d.astype(F32), world.profile_z.astype(F32)
        lo, hi = pd[4], pd[5]
        z_b = F32(world.ballast_z)
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_b = (z_b - z_st) / b
        dh = d + vn * tau_b
        flat = hit & ~m_sl & (dh >= lo) & (dh <= hi)
        tau = np.where(flat, tau_b, tau)
        rest = np.flatnonzero(hit & ~m_sl & ~flat)
        if rest.size:
            tau_r, mat_r = self._walk(d[rest], vn[rest], b[rest], z_st, pd, pz)
            tau[rest] = tau_r
            gm[rest] = mat_r
        s_hit = srel + u_s * tau
        d_hit = d + vn * tau
        if rest.size and not ctx.frame.straight:
            # Off the ballast top the ray may travel far below the sleeper plane; the
            # extrapolation is second order in τ (curvature term), and hits farther than
            # 8 m from the linearisation point are re-mapped exactly.
            tr_ = tau[rest]
            d_hit[rest] -= F32(0.5) * kk[rest] * vt[rest] * u_s[rest] * tr_ * tr_
            far = np.abs(tau_r) * np.hypot(gx[rest], gy[rest]) > 8.0
            if far.any():
                fi = rest[far]
                tt = np.minimum(t1[fi] + tau_r[far], tmax)
                s2, d2, *_ = ctx.frame.track_coords(cx + tt * gx[fi], cy + tt * gy[fi], iterations=1)
                s_hit[fi] = s2
                d_hit[fi] = d2
        side = flat & in_sleeper(s_hit, d_hit)
        gm[side] = SLEEPER_SIDE
        gm[~hit] = SKY
        tg = np.where(hit, t1 + tau, np.inf).astype(F32)
        tbest[sl] = tg
        mat[sl] = gm
        tex_a[sl] = s_hit
        tex_b[sl] = d_hit
        q = np.rint((s_hit + sphase) / pitch).astype(np.int32) & 4095
        shade[sl] = np.where((gm == SLEEPER_TOP) | (gm == SLEEPER_SIDE), self._sleeper_shade[q], F32(1.0))
        # ---------------------------------------------------------- rails
        w2 = F32(0.5 * sp.rail_head_width_m)
        heights = world.has_heights  # cant, twist / level faults, vertical shifts: rail tops off z = 0
        with np.errstate(divide="ignore", invalid="ignore"):
            tau_top = -z_st / b  # negative: rail top is above the sleeper plane
            # Candidates must cover the highest rail top anywhere.
            tau_hi = (F32(world.max_rail_top_dz()) - z_st) / b if heights else tau_top
        ext = np.abs(vn * tau_hi) * F32(0.5)
        mid = d + vn * tau_hi * F32(0.5)
        rails = [(k, side) for k in range(len(offs)) for side in ("left", "right")]
        nominal = [float(world.rail_offset(k, s_, np.zeros(1))[0]) for k, s_ in rails]
        max_def = max([abs(gd.amplitude_mm) / 1000.0 for gd in sp.gauge_defects] + [0.0]) + world.max_lateral_shift()
        cand = np.zeros(d.shape, bool)
        for o in nominal:
            cand |= np.abs(mid - F32(o)) < ext + w2 + F32(0.02 + max_def)
        cand &= hit
        ci = np.flatnonzero(cand)
        if ci.size:
            d1 = d[ci]
            a = vn[ci]
            tt = tau_top[ci]
            kc = kk[ci]
            vtc = vt[ci]
            uc = u_s[ci]
            sc = srel[ci]
            d_top0 = d1 + a * tt - F32(0.5) * kc * vtc * uc * tt * tt
            b_c = b[ci]
            best = np.zeros(ci.size, F32)  # τ of the rail hit (0 = none)
            rm = np.zeros(ci.size, np.uint8)
            rs = np.zeros(ci.size, F32)
            rz = np.zeros(ci.size, F32)
            s_abs = (sc + F32(ctx.s0)).astype(np.float64)
            for (k, side_) in rails:
                dr = world.rail_offset(k, side_, s_abs).astype(F32)
                if heights:
                    # This rail's top at its own height: first where the ray meets the sleeper
                    # plane, then once more where it meets that top (the cant ramps 1-2 mm/m).
                    with np.errstate(divide="ignore", invalid="ignore"):
                        tt = (world.rail_top_dz(k, side_, s_abs).astype(F32) - z_st) / b_c
                        s_top = s_abs + np.nan_to_num(uc * tt).astype(np.float64)
                        tt = (world.rail_top_dz(k, side_, s_top).astype(F32) - z_st) / b_c
                    d_top = d1 + a * tt - F32(0.5) * kc * vtc * uc * tt * tt
                else:
                    d_top = d_top0
                lo_r, hi_r = dr - w2, dr + w2
                top = np.abs(d_top - dr) <= w2
                with np.errstate(divide="ignore", invalid="ignore"):
                    f_lo = (d_top < lo_r) & (d1 >= lo_r)
                    f_hi = (d_top > hi_r) & (d1 <= hi_r)
                    frac_lo = (d1 - lo_r) / (d1 - d_top)
                    frac_hi = (d1 - hi_r) / (d1 - d_top)
                tf = np.where(f_lo, tt * frac_lo, np.where(f_hi, tt * frac_hi, F32(0)))
                th = np.where(top, tt, tf)
                got = (top | f_lo | f_hi) & (th < best)
                best = np.where(got, th, best)
                rm = np.where(got, np.where(top, RAIL_TOP, RAIL_FACE), rm).astype(np.uint8)
                rs = np.where(got, sc + uc * th, rs)
                rz = np.where(got, np.where(top, d1 + a * th, z_st + b_c * th), rz)
            gi = np.flatnonzero(rm > 0)
            if gi.size:
                idx = ci[gi] + k0
                tbest[idx] = t1[ci[gi]] + best[gi]
                mat[idx] = rm[gi]
                tex_a[idx] = rs[gi]
                tex_b[idx] = rz[gi] * F32(4.0)
                shade[idx] = 1.0
        # ---------------------------------------------------------- masts
        r_m = F32(sp.mast_radius_m)
        for mx, my, zb, zt, bb in ctx.masts:
            ii = candidates(bb)
            if ii.size == 0:
                continue
            ex, ey, ez = Dx[ii], Dy[ii], Dz[ii]
            ox, oy = cx - F32(mx), cy - F32(my)
            A = ex * ex + ey * ey
            B = ox * ex + oy * ey
            Cq = ox * ox + oy * oy - r_m * r_m
            disc = B * B - A * Cq
            okk = (disc >= 0) & (A > 1e-9)
            with np.errstate(invalid="ignore", divide="ignore"):
                tm = (-B - np.sqrt(np.maximum(disc, 0))) / A
            zz = cz + tm * ez
            okk &= (tm > 0) & (zz >= zb) & (zz <= zt) & (tm < tbest[ii])
            jj = ii[okk]
            if jj.size:
                tmj = tm[okk]
                px = ox + tmj * ex[okk]
                py = oy + tmj * ey[okk]
                tbest[jj] = tmj
                mat[jj] = MAST
                ang = np.arctan2(py, px)
                tex_a[jj] = ang * r_m * F32(3.0)
                tex_b[jj] = zz[okk]
                # Lambert-ish shading from a sun in the south-west of the local frame.
                shade[jj] = F32(0.55) + F32(0.45) * np.clip(np.cos(ang - F32(2.4)), 0, 1)
        # ---------------------------------------------------------- targets
        half = F32(0.5 * self._plate)
        ntex = self._marker_levels(0)[0].shape[0]
        tcol = np.zeros(n, F32)
        for tid, tx0, ty0, tz0, cyw, syw, bb in ctx.targets:
            ii = candidates(bb)
            if ii.size == 0:
                continue
            ez = Dz[ii]
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (F32(tz0) - cz) / ez
            px = cx + tt * Dx[ii] - F32(tx0)
            py = cy + tt * Dy[ii] - F32(ty0)
            af = px * F32(cyw) + py * F32(syw)
            al_ = -px * F32(syw) + py * F32(cyw)
            okk = (ez < 0) & (np.abs(af) <= half) & (np.abs(al_) <= half) & (tt < tbest[ii])
            jj = ii[okk]
            if jj.size == 0:
                continue
            scale = F32(ntex / (2 * half))
            col = (half - al_[okk]) * scale - F32(0.5)
            row = (half - af[okk]) * scale - F32(0.5)
            tj = tt[okk]
            # Mip level from the pixel footprint across the line of sight (sharp edges, slight
            # aliasing along the foreshortened axis is acceptable for a flat marker).
            fp = tj * pixang[jj] * scale
            lev = np.log2(np.maximum(fp, F32(1.0)))
            levels = self._marker_levels(tid)
            # pyrDown maps level-0 texel 2i to level-1 texel i: coordinates halve.
            tcol[jj] = _sample_mip(levels, col, row, lev, wrap=False)
            tbest[jj] = tj
            mat[jj] = TARGET
            shade[jj] = 1.0
        # ---------------------------------------------------------- colour
        colour = np.empty((n, 3), F32)
        # Work on the ground slice as views (no gathers); sky and targets are overwritten below.
        mm = mat[sl]
        tt_ = tbest[sl]
        k_tex = np.take(_SCALE, mm) * F32(1.0 / self.settings.texel_m)
        finite = np.isfinite(tt_)
        t_safe = np.where(finite, tt_, tmax)
        fp = t_safe * pixang[sl] * k_tex / np.sqrt(np.maximum(np.abs(gz), F32(0.08)))
        # Ground and rail texture coordinates are chainages relative to the camera
        # station; add the station (reduced into one texture period, in float64)
        # so the texture stays fixed to the world as the train moves.
        width = self.detail[0].shape[1]
        station = np.mod(ctx.s0 * k_tex.astype(np.float64), width).astype(F32)
        station[mm == MAST] = 0.0
        det = _sample_mip(
            self.detail, tex_a[sl] * k_tex + station, tex_b[sl] * k_tex, np.log2(np.maximum(fp, F32(1.0))), wrap=True
        )
        con = np.take(_CONTRAST, mm)
        f = (F32(1.0) - con + F32(2.0) * con * det) * shade[sl]
        wgt = np.minimum(t_safe * F32(1.0 / tmax), F32(1.0))
        wgt *= wgt
        f *= F32(1.0) - wgt
        for ch in range(3):
            colour[sl, ch] = np.take(_BASE[:, ch], mm) * f + _HAZE[ch] * wgt
        ti = np.flatnonzero(mat == TARGET)
        if ti.size:
            v = F32(28.0) + F32(215.0) * tcol[ti]
            colour[ti] = v[:, None]
        sky = np.flatnonzero(mat[sl] == SKY) + k0
        sky = np.concatenate([np.arange(k0), sky])
        if sky.size:
            e = np.clip(Dz[sky] * F32(2.5), 0, 1)[:, None]
            colour[sky] = _HAZE + (_ZENITH - _HAZE) * e
        return colour, tbest, mat

    @staticmethod
    def _walk(d: NDArray, a: NDArray, b: NDArray, z1: F32, pd: NDArray, pz: NDArray) -> tuple[NDArray, NDArray]:
        """First crossing of the linearised rays ``d + a τ, z1 + b τ`` with the profile (``τ ≥ 0``)."""
        n = d.shape[0]
        nseg = len(pd) - 1
        slope = np.diff(pz) / np.diff(pd)
        seg = np.clip(np.searchsorted(pd, d) - 1, 0, nseg - 1)
        step = np.where(a >= 0, 1, -1)
        tau = np.zeros(n, F32)
        mats = np.full(n, FIELD, np.uint8)
        seg_mat = np.full(nseg, FIELD, np.uint8)
        seg_mat[[2, 3, 6, 7]] = CESS
        seg_mat[[3, 5]] = SLOPE
        seg_mat[4] = BALLAST
        act = np.arange(n)
        for _ in range(nseg + 1):
            if act.size == 0:
                break
            j = seg[act]
            da, aa, bb = d[act], a[act], b[act]
            m = slope[j].astype(F32)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (pz[j] + m * (da - pd[j]) - z1) / (bb - m * aa)
            dh = da + aa * t
            ok = (t >= 0) & (dh >= pd[j] - 1e-4) & (dh <= pd[j + 1] + 1e-4) & np.isfinite(t)
            done = act[ok]
            tau[done] = t[ok]
            mats[done] = seg_mat[j[ok]]
            act = act[~ok]
            seg[act] = seg[act] + step[act]
            keep = (seg[act] >= 0) & (seg[act] < nseg)
            act = act[keep]
        return tau, mats

    # ------------------------------------------------------------------ public
    def render(self, center: Sequence[float] | NDArray[np.float64], rotation: NDArray, *, frame_index: int = 0,
               pose_fn: Callable[[float], tuple[NDArray, NDArray]] | None = None, time_s: float = 0.0,
               noise: bool = True, blur: bool = True) -> NDArray:
        """Render one frame.

        Parameters
        ----------
        center
            Camera centre (e, n, h).
        rotation
            World→camera rotation (OpenCV axes: x right, y down, z forward).
        frame_index
            Index used to seed the noise of this frame.
        pose_fn, time_s
            Pose as a function of time and the mid-exposure time, for motion
            blur (blur is skipped without them or with ``exposure_s = 0``).
        noise, blur
            Switch sensor noise and motion blur.

        Returns
        -------
        ndarray
            ``(H, W, 3)`` uint8 BGR image; black outside the field stop.
        """
        img, tmap = self._render_sharp(np.asarray(center, np.float64), np.asarray(rotation, np.float64))
        st = self.settings
        if blur and pose_fn is not None and st.exposure_s > 0 and st.blur_samples > 1:
            img = self._blur(img, tmap, time_s, pose_fn)
        img = cv2.multiply(img, self._vignette3)
        if noise and (st.read_noise > 0 or st.shot_noise > 0):
            rng = np.random.default_rng([st.seed, 17, frame_index])
            bank = int(rng.integers(0, 2))
            oy, ox = (int(v) for v in rng.integers(0, 32, size=2))
            h, w = img.shape[:2]
            nz = np.ascontiguousarray(self._noise[bank, oy : oy + h, ox : ox + w])
            # Shot-like noise: variance = read² + shot × signal.
            sig = cv2.sqrt(cv2.addWeighted(img, float(st.shot_noise), img, 0.0, float(st.read_noise**2)))
            img = cv2.add(img, cv2.multiply(sig, nz))
        out = cv2.convertScaleAbs(cv2.max(img, 0.0))
        # Field stop: nothing (not even noise) outside the calibrated field.
        return cv2.bitwise_and(out, out, mask=self._mask_u8)

    def render_truth(self, center: Sequence[float], rotation: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Sharp float image, range image (inf = sky / outside) and material image, without blur or noise."""
        img, tmap = self._render_sharp(np.asarray(center, np.float64), np.asarray(rotation, np.float64))
        return img * self.vignette[..., None], tmap, self._last_mat

    def _render_sharp(self, center: NDArray, rotation: NDArray) -> tuple[NDArray, NDArray]:
        cam = self.camera
        h, w = cam.height, cam.width
        ctx = self._context(center, rotation)
        L = ctx.frame.local_to_world_dir()
        M = (L @ rotation.T).astype(F32)  # camera → local
        D = M @ self.rays
        index_image = self.index_image

        def cand_main(bb: tuple[int, int, int, int]) -> NDArray:
            u0, u1, v0, v1 = bb
            ii = index_image[v0:v1, u0:u1].ravel()
            return ii[ii >= 0]

        colour, tbest, mat = self._shade(D, self.pixang, ctx, cand_main)
        # Antialias silhouettes of rails, targets and masts.
        cls_flat = np.zeros(h * w, np.uint8)
        cls_flat[self.pix] = _CLASS_OF[mat]
        cls_img = cls_flat.reshape(h, w)
        ns = self.settings.aa_samples
        if ns > 1:
            e = np.zeros((h, w), bool)
            dx = cls_img[:, 1:] != cls_img[:, :-1]
            dy = cls_img[1:, :] != cls_img[:-1, :]
            e[:, 1:] |= dx
            e[:, :-1] |= dx
            e[1:, :] |= dy
            e[:-1, :] |= dy
            e &= self.field_mask
            ep = index_image[e]
            if ep.size:
                # n-rooks pattern: distinct x and y offsets.
                k = np.arange(ns)
                perm = np.random.default_rng(1234).permutation(ns)
                ox = ((k + 0.5) / ns - 0.5).astype(F32)
                oy = ((perm + 0.5) / ns - 0.5).astype(F32)
                r = (self.rays[:, ep, None] + self.ray_du[:, ep, None] * ox + self.ray_dv[:, ep, None] * oy).reshape(3, -1)
                r /= np.linalg.norm(r, axis=0, keepdims=True)
                Ds = M @ r
                pu = np.repeat(self.pu[ep], ns)
                pv = np.repeat(self.pv[ep], ns)
                pa = np.repeat(self.pixang[ep], ns) / F32(math.sqrt(ns))
                def cand_sub(bb: tuple[int, int, int, int]) -> NDArray:
                    u0, u1, v0, v1 = bb
                    return np.flatnonzero((pu >= u0 - 1) & (pu < u1 + 1) & (pv >= v0 - 1) & (pv < v1 + 1))

                cs, ts, _ = self._shade(Ds, pa, ctx, cand_sub)
                cs = cs.reshape(-1, ns, 3).mean(axis=1)
                colour[ep] = cs
        mat_flat = np.zeros(h * w, np.uint8)
        mat_flat[self.pix] = mat
        self._last_mat = mat_flat.reshape(h, w)
        buf = self._buf
        buf[:] = 0
        buf[self.pix] = colour
        tmap = np.full(h * w, np.inf, F32)
        tmap[self.pix] = tbest
        return buf.reshape(h, w, 3).copy(), tmap.reshape(h, w)

    def _blur(self, img: NDArray, tmap: NDArray, time_s: float, pose_fn: Callable[[float], tuple[NDArray, NDArray]]) -> NDArray:
        st = self.settings
        cam = self.camera
        idx = self._fidx
        ok = idx >= 0
        if not ok.any():
            return img
        c_mid, r_mid = pose_fn(time_s)
        ii = idx[ok]
        rays = self.rays[:, ii]
        t = np.minimum(tmap[self._fv[ok], self._fu[ok]], F32(1e4)).astype(np.float64)
        Xw = c_mid[None, :] + (r_mid.T @ rays.astype(np.float64)).T * t[:, None]
        uv = []
        for dt in (-0.5 * st.exposure_s, 0.5 * st.exposure_s):
            c, r = pose_fn(time_s + dt)
            pc = (Xw - c) @ r.T
            z = np.maximum(pc[:, 2], 1e-3)
            xd, yd = distort_normalized(pc[:, 0] / z, pc[:, 1] / z, cam)
            uv.append(np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], axis=-1))
        flow = uv[1] - uv[0]
        flow = np.clip(np.nan_to_num(flow), -40, 40)
        fimg = np.zeros(self._fu.shape + (2,), F32)
        fimg[ok] = flow
        mag = float(np.abs(fimg).max())
        if mag < 0.3:
            return img
        ns = int(min(st.blur_samples, max(2, math.ceil(mag) + 1)))
        h, w = cam.height, cam.width
        # Blur only the rows whose flow matters (the near field at the bottom, masts passing by).
        rowmax = np.abs(fimg).max(axis=(1, 2))
        moving = np.flatnonzero(rowmax > 0.3)
        v0 = max(0, int(self._fv[moving[0], 0]) - 8)
        full = cv2.resize(fimg, (w, h), interpolation=cv2.INTER_LINEAR)[v0:]
        if getattr(self, "_grid", None) is None:
            self._grid = np.stack(np.meshgrid(np.arange(w, dtype=F32), np.arange(h, dtype=F32)), axis=-1)
        grid = self._grid[v0:]
        src = cv2.convertScaleAbs(img)
        acc = np.zeros((h - v0, w, 3), np.uint16)
        for a in np.linspace(-0.5, 0.5, ns):
            # OpenCV takes None for "no second map" (the maps are one (h, w, 2) array); its stubs do not.
            m1, m2 = cv2.convertMaps(grid + F32(a) * full, None, cv2.CV_16SC2)  # type: ignore[call-overload]
            acc += np.asarray(cv2.remap(src, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), dtype=np.uint8)
        out = img.copy()
        out[v0:] = acc.astype(F32) * F32(1.0 / ns)
        return out


@dataclass
class _WorkerState:
    renderer: Renderer
    pose_fn: Callable[[float], tuple[NDArray, NDArray]] | None


#: The pool worker's renderer and pose function, set once per process by _worker_init.
_WORKER: list[_WorkerState] = []


def _worker_init(world: World, camera: CameraModel, settings: RenderSettings | None,
                 pose_fn: Callable[[float], tuple[NDArray, NDArray]] | None) -> None:
    cv2.setNumThreads(1)  # one process per core; avoid oversubscription
    _WORKER[:] = [_WorkerState(Renderer(world, camera, settings), pose_fn)]


def _worker_render(job: tuple[int, NDArray, NDArray, float]) -> NDArray:
    i, c, rot, t = job
    state = _WORKER[0]
    return state.renderer.render(c, rot, frame_index=i, pose_fn=state.pose_fn, time_s=t)


def render_sequence(
    world: World,
    poses: Iterable[tuple[NDArray, NDArray]],
    camera: CameraModel,
    settings: RenderSettings | None = None,
    *,
    times: Sequence[float] | None = None,
    pose_fn: Callable[[float], tuple[NDArray, NDArray]] | None = None,
    workers: int = 1,
) -> Iterator[NDArray]:
    """Yield rendered uint8 BGR frames for a sequence of poses, in order.

    Parameters
    ----------
    world
        The world.
    poses
        Iterable of ``(center (3,), rotation world→camera (3, 3))``.
    camera
        Lens and image size.
    settings
        Render options.
    times, pose_fn
        Mid-exposure time of each frame and the pose as a function of time
        (e.g. :meth:`railsight.sim.motion.Motion.pose_at`), for motion blur.
    workers
        Number of rendering processes (1 renders in this process; 2 suits a
        2-core machine).  Frames are identical whatever the number.
    """
    if workers < 1:
        raise ParameterError(f"workers={workers} must be ≥ 1")
    jobs = (
        (i, np.asarray(c, np.float64), np.asarray(rot, np.float64), float(times[i]) if times is not None else 0.0)
        for i, (c, rot) in enumerate(poses)
    )
    if workers == 1:
        r = Renderer(world, camera, settings)
        for i, c, rot, t in jobs:
            yield r.render(c, rot, frame_index=i, pose_fn=pose_fn, time_s=t)
        return
    import multiprocessing as mp

    # "spawn": forking after OpenCV has started its thread pool can deadlock the children.
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init, initargs=(world, camera, settings, pose_fn)) as pool:
        yield from pool.imap(_worker_render, jobs, chunksize=1)
