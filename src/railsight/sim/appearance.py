"""Seeded appearance of a simulated orthophoto: what the rails, sleepers, ballast and ground look like.

The default ortho (:mod:`railsight.sim.ortho` with ``OrthoSpec.appearance=None``)
has one look.  Real drone orthomosaics of track do not: rail heads are
polished-bright, dull or rust-dark (darker than the ballast), the rail foot
shows or not, sleepers are concrete monoblock, twin-block or timber, lighter
or darker than the ballast, and some are missing; the ballast is grey, brown
or dirty, fine or coarse; beside it lies soil, grass, shrubs or snow; the sun
casts shadows of the rails, masts and trains; and the mosaic adds blur,
noise, JPEG artefacts, vignetting and seams between its source frames.

:class:`OrthoAppearance` holds one such look (frozen; every random table the
painter needs is derived from its ``seed``), :func:`draw_appearance` draws one
from a generator, and :func:`paint_block` paints a block of ortho pixels with
it.  Geometry (head width, sleeper pitch, tracks, curvature) stays in the
world (:class:`railsight.sim.world.WorldSpec`), so the truth of
:func:`railsight.sim.ortho.ortho_truth` is exact whatever is drawn.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from railsight.errors import ParameterError

if TYPE_CHECKING:
    from railsight.sim.alignment import LocalFrame
    from railsight.sim.world import Mast, World

F32 = np.float32
RGB = tuple[float, float, float]


class OrthoWindow(Protocol):
    """What :func:`paint_block` reads of the window it paints (a :class:`railsight.sim.ortho.OrthoSpec`)."""

    @property
    def s_from_m(self) -> float: ...
    @property
    def s_to_m(self) -> float: ...
    @property
    def gsd_m(self) -> float: ...
    @property
    def blur_px(self) -> float: ...
    @property
    def appearance(self) -> OrthoAppearance | None: ...


class OrthoPainter(Protocol):
    """What :func:`paint_block` reads of the ortho's painter (``railsight.sim.ortho._Painter``).

    A protocol, so that this module needs no import of :mod:`railsight.sim.ortho`, which imports it.
    """

    @property
    def world(self) -> World: ...
    @property
    def spec(self) -> OrthoWindow: ...
    @property
    def transform(self) -> Any: ...  # rasterio's Affine (untyped)
    @property
    def frame(self) -> LocalFrame: ...
    @property
    def lo(self) -> float: ...
    @property
    def hi(self) -> float: ...
    @property
    def detail(self) -> Sequence[NDArray[np.uint8]]: ...
    @property
    def masts(self) -> Sequence[Mast]: ...

#: The categorical draws and their options (the scene matrix covers each at least once).
OPTIONS: dict[str, tuple[str, ...]] = {
    "rail": ("polished", "dull", "rust"),
    "foot": ("visible", "hidden"),
    "sleeper": ("monoblock", "twinblock", "timber"),
    "sleeper_tone": ("lighter", "darker"),
    "missing": ("none", "some"),
    "ballast": ("grey", "brown", "dirty"),
    "grain": ("fine", "coarse"),
    "weeds": ("none", "weeds"),
    "buried": ("none", "buried"),
    "beside": ("soil", "grass", "shrubs", "snow"),
    "shadow": ("none", "rails", "masts", "train"),
    "blur": ("sharp", "soft"),
    "noise": ("low", "high"),
    "jpeg": ("none", "jpeg"),
    "vignetting": ("none", "vignetted"),
    "seams": ("none", "seams"),
    "nodata_bands": ("none", "bands"),
    "layout": ("rgb", "rgb-nodata", "rgba"),
    "dtype": ("uint8", "uint16"),
}


@dataclass(frozen=True)
class OrthoAppearance:
    """One look of a simulated ortho (colours are RGB digital numbers, 0-255 scale).

    Attributes
    ----------
    rail
        ``"polished"``, ``"dull"`` or ``"rust"``: the look of the rail heads.
    head_rgb
        Colour of the rail head top (of its polished band for ``"polished"``).
    head_side_rgb
        Colour of the head outside its polished band (polished) and of the foot.
    band_frac, band_shift
        Polished band width as a share of the head width, and its shift
        towards the gauge side as a share of the head width.
    foot_visible, foot_width_m
        Whether the rail foot (and the dark web under the head's edge) shows
        beside the head, and the foot width (150 mm 60E1, 140 mm UIC 54).
    sleeper
        ``"monoblock"``, ``"twinblock"`` or ``"timber"``.
    sleeper_rgb
        Sleeper colour.
    missing_share
        Share of sleepers missing (0: none).
    ballast_rgb, ballast_texel_m, ballast_contrast, ballast_dirt
        Ballast colour, grain size, texture contrast and dark dirt patches (0-1).
    weed_share
        Cover of weeds growing in the ballast (0: none).
    buried_share
        Share of the sleepers' surface covered by ballast (0: clean sleepers).
    beside
        ``"soil"``, ``"grass"``, ``"shrubs"`` or ``"snow"``: the ground beside the track.
    beside_rgb, shrub_rgb, shrub_share
        Its colour, the colour of shrubs and their cover (0 without shrubs).
    sun_azimuth_deg, sun_elevation_deg, shadow_strength
        Sun (None: overcast, no shadows), and the share of light a shadow removes.
    mast_shadows, train
        Whether masts cast shadows (the world's masts near the window) and a
        train standing beside the window casts one over the track.
    train_end
        Train shadow along-track end as a share of the window (the train
        stands before it: ``train_from_start``).
    train_from_start
        True: the train covers the window's start up to ``train_end``; False: from there on.
    jpeg_quality
        JPEG quality of the artefacts (None: none).
    vignetting, seam_gain, frame_spacing_m
        Vignetting strength of the mosaic's source frames, the per-frame gain
        jitter that makes seams between them, and the spacing of their centres.
    nodata_band_m
        Width of a no-data band each side of every rail head (0: none), as a
        true ortho leaves where the head hides the ground from the camera.
    layout
        ``"rgb"`` (no mask), ``"rgb-nodata"`` (nodata = 0) or ``"rgba"`` (alpha band).
    dtype
        ``"uint8"`` or ``"uint16"``.
    seed
        Seed of the painter's random tables (sleeper shades, missing sleepers, frames).
    draws
        The categorical draws, ``(key, option)`` pairs of ``OPTIONS`` (a tuple, so a spec stays hashable).
    """

    rail: str = "dull"
    head_rgb: RGB = (150.0, 148.0, 145.0)
    head_side_rgb: RGB = (110.0, 80.0, 60.0)
    band_frac: float = 1.0
    band_shift: float = 0.0
    foot_visible: bool = True
    foot_width_m: float = 0.15
    sleeper: str = "monoblock"
    sleeper_rgb: RGB = (180.0, 178.0, 172.0)
    missing_share: float = 0.0
    ballast_rgb: RGB = (138.0, 132.0, 128.0)
    ballast_texel_m: float = 0.004
    ballast_contrast: float = 0.55
    ballast_dirt: float = 0.0
    weed_share: float = 0.0
    buried_share: float = 0.0
    beside: str = "grass"
    beside_rgb: RGB = (90.0, 115.0, 65.0)
    shrub_rgb: RGB = (50.0, 72.0, 38.0)
    shrub_share: float = 0.0
    sun_azimuth_deg: float | None = None
    sun_elevation_deg: float = 45.0
    shadow_strength: float = 0.5
    mast_shadows: bool = False
    train: bool = False
    train_end: float = 0.5
    train_from_start: bool = True
    jpeg_quality: int | None = None
    vignetting: float = 0.0
    seam_gain: float = 0.0
    frame_spacing_m: float = 6.0
    nodata_band_m: float = 0.0
    layout: str = "rgba"
    dtype: str = "uint8"
    seed: int = 0
    draws: tuple[tuple[str, str], ...] = ()


def check_appearance(app: OrthoAppearance) -> None:
    """Refuse an appearance that cannot be painted (one-line message)."""
    for key, value in (("rail", app.rail), ("sleeper", app.sleeper), ("beside", app.beside), ("layout", app.layout), ("dtype", app.dtype)):
        if value not in OPTIONS[key]:
            raise ParameterError(f"ortho appearance {key}={value!r} must be one of {', '.join(OPTIONS[key])}")
    if not (0 <= app.missing_share < 0.5 and 0 <= app.nodata_band_m <= 0.2 and 0 < app.band_frac <= 1):
        raise ParameterError("ortho appearance missing_share must be in [0, 0.5), nodata_band_m in [0, 0.2] m, band_frac in (0, 1]")
    if app.jpeg_quality is not None and not (5 <= app.jpeg_quality <= 100):
        raise ParameterError(f"ortho appearance jpeg_quality={app.jpeg_quality} must be in 5..100")
    if not (5.0 <= app.sun_elevation_deg <= 90.0):
        raise ParameterError(f"ortho appearance sun_elevation_deg={app.sun_elevation_deg} must be in 5..90")


def _lum(rgb: RGB) -> float:
    return 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]


def _scaled(rgb: RGB, lum: float) -> RGB:
    """``rgb`` with its hue kept and its luminance set to ``lum``."""
    f = lum / max(_lum(rgb), 1e-6)
    return (rgb[0] * f, rgb[1] * f, rgb[2] * f)


def _jitter(rng: np.random.Generator, rgb: RGB, sd: float) -> RGB:
    r = np.asarray(rgb) * (1.0 + rng.normal(0.0, sd, 3))
    return (float(r[0]), float(r[1]), float(r[2]))


def draw_appearance(rng: np.random.Generator, pick: Mapping[str, str] | None = None) -> OrthoAppearance:
    """Draw a look at random (a pure function of the generator's state and ``pick``).

    Parameters
    ----------
    rng
        The generator.
    pick
        Categorical draws to impose (``OPTIONS`` keys to options), e.g. to
        stratify a matrix of scenes; the others are drawn.

    Returns
    -------
    OrthoAppearance
        The look; ``draws`` lists every categorical draw.
    """
    pick = dict(pick or {})
    for key, value in pick.items():
        if key in OPTIONS and value not in OPTIONS[key]:
            raise ParameterError(f"appearance draw {key}={value!r} must be one of {', '.join(OPTIONS[key])}")
    d = {k: pick.get(k) or str(rng.choice(opts)) for k, opts in OPTIONS.items()}
    u = rng.uniform

    # Ballast first: heads and sleepers are drawn relative to it.
    if d["ballast"] == "grey":
        ballast = _jitter(rng, (u(105, 150),) * 3, 0.03)
    elif d["ballast"] == "brown":
        ballast = _jitter(rng, _scaled((1.0, 0.88, 0.72), u(100, 140)), 0.03)
    else:  # dirty: dark, brownish grey with darker patches
        ballast = _jitter(rng, _scaled((1.0, 0.95, 0.86), u(75, 105)), 0.03)
    bl = _lum(ballast)
    texel = u(0.0025, 0.0035) if d["grain"] == "fine" else u(0.005, 0.0065)  # stones ~9 texels: 22-32 mm or 45-60 mm
    contrast = u(0.25, 0.4) if d["grain"] == "fine" else u(0.4, 0.6)

    rust = _scaled(_jitter(rng, (1.0, 0.68, 0.48), 0.05), u(70, 100))
    if d["rail"] == "polished":
        head = _jitter(rng, (u(190, 235),) * 3, 0.02)
        band, shift = u(0.35, 0.8), u(0.0, 0.15)
    elif d["rail"] == "dull":
        head = _jitter(rng, _scaled((1.0, 0.97, 0.93), max(bl * u(1.1, 1.45), u(110, 150))), 0.02)
        band, shift = 1.0, 0.0
    else:  # rust-dark: darker than the ballast beside it
        head = _scaled(_jitter(rng, (1.0, 0.7, 0.5), 0.05), bl * u(0.45, 0.75))
        band, shift = 1.0, 0.0
    side = rust if d["rail"] != "rust" else _scaled(rust, _lum(head) * u(0.8, 1.0))

    tone = u(1.2, 1.6) if d["sleeper_tone"] == "lighter" else u(0.5, 0.8)
    if d["sleeper"] == "timber":
        hue: RGB = (1.0, 0.8, 0.6)
    else:
        hue = (1.0, 0.99, 0.96)
    sleeper = _jitter(rng, _scaled(hue, min(235.0, bl * tone)), 0.02)

    if d["beside"] == "soil":
        beside = _jitter(rng, _scaled((1.0, 0.85, 0.66), u(110, 175)), 0.04)
    elif d["beside"] in ("grass", "shrubs"):
        beside = _jitter(rng, _scaled((0.8, 1.0, 0.55), u(85, 125)), 0.05)
    else:
        beside = _jitter(rng, (u(225, 248), u(228, 250), 250.0), 0.01)
    shrub = _jitter(rng, _scaled((0.7, 1.0, 0.55), u(45, 70)), 0.05)

    sun = None if d["shadow"] == "none" else float(u(0.0, 360.0))
    elev = float(u(20.0, 60.0))
    if d["shadow"] == "train":
        elev = float(u(18.0, 35.0))  # a long shadow, so it reaches over the track from beside the window
    return OrthoAppearance(
        rail=d["rail"], head_rgb=head, head_side_rgb=side, band_frac=float(band), band_shift=float(shift),
        foot_visible=d["foot"] == "visible", foot_width_m=float(rng.choice([0.14, 0.15])),
        sleeper=d["sleeper"], sleeper_rgb=sleeper, missing_share=float(u(0.04, 0.15)) if d["missing"] == "some" else 0.0,
        ballast_rgb=ballast, ballast_texel_m=float(texel), ballast_contrast=float(contrast),
        ballast_dirt=float(u(0.3, 0.6)) if d["ballast"] == "dirty" else float(u(0.0, 0.15)),
        weed_share=float(u(0.08, 0.3)) if d["weeds"] == "weeds" else 0.0,
        buried_share=float(u(0.15, 0.45)) if d["buried"] == "buried" else 0.0,
        beside=d["beside"], beside_rgb=beside, shrub_rgb=shrub,
        shrub_share=float(u(0.25, 0.5)) if d["beside"] == "shrubs" else 0.0,
        sun_azimuth_deg=sun, sun_elevation_deg=elev, shadow_strength=float(u(0.35, 0.65)),
        mast_shadows=d["shadow"] == "masts", train=d["shadow"] == "train",
        train_end=float(u(0.3, 0.7)), train_from_start=bool(rng.random() < 0.5),
        jpeg_quality=int(u(30, 80)) if d["jpeg"] == "jpeg" else None,
        vignetting=float(u(0.15, 0.4)) if d["vignetting"] == "vignetted" else 0.0,
        seam_gain=float(u(0.04, 0.09)) if d["seams"] == "seams" else 0.0,
        frame_spacing_m=float(u(4.0, 9.0)),
        nodata_band_m=float(u(0.01, 0.06)) if d["nodata_bands"] == "bands" else 0.0,
        layout=d["layout"], dtype=d["dtype"], seed=int(rng.integers(0, 2**31 - 1)), draws=tuple(d.items()),
    )


@functools.lru_cache(maxsize=4)
def stone_texture(seed: int, shape: tuple[int, int] = (512, 2048)) -> list[NDArray[np.uint8]]:
    """Seeded periodic ballast texture and its mip pyramid (uint8): packed stones ~9 texels across
    (Voronoi cells of random points, scipy's periodic k-d tree), each its own shade and lit facet,
    with dark gaps between them."""
    import cv2
    from scipy.spatial import cKDTree

    rng = np.random.default_rng([seed, 41])
    h, w = shape
    n = h * w // 70
    pts = rng.uniform(0.0, 1.0, (n, 2)) * (h, w)
    shade = rng.uniform(0.55, 1.0, n)
    tilt = rng.normal(0.0, 0.05, (n, 2))
    yy, xx = np.mgrid[0:h, 0:w]
    grid = np.column_stack([yy.ravel() + 0.5, xx.ravel() + 0.5])
    dist, idx = cKDTree(pts, boxsize=(h, w)).query(grid, k=2)
    gap = 0.5 * (dist[:, 1] - dist[:, 0])  # texels to the cell's outline (exact on the bisector)
    sid = idx[:, 0]
    rel = grid - pts[sid]
    rel -= np.rint(rel / (h, w)) * (h, w)  # periodic offset from the stone's centre
    facet = np.clip(np.sum(tilt[sid] * rel, axis=1), -0.2, 0.2)
    tex = (shade[sid] + facet) * (0.35 + 0.65 * np.clip(gap / 1.5, 0.0, 1.0)) + 0.04 * rng.standard_normal(h * w)
    tex = tex.reshape(h, w).astype(np.float32)
    tex = cv2.GaussianBlur(np.pad(tex, 4, mode="wrap"), (0, 0), 0.6)[4:-4, 4:-4]
    tex = np.clip(255.0 * (0.5 + (tex - tex.mean()) / (4.0 * tex.std())), 0, 255).astype(np.uint8)
    levels = [tex]
    while min(levels[-1].shape) > 16 and len(levels) < 9:
        big = np.pad(levels[-1], 4, mode="wrap")
        levels.append(cv2.pyrDown(big)[2:-2, 2:-2].copy())
    return levels


def missing_sleepers(app: OrthoAppearance, k: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Whether sleeper ``k`` (the world's sleeper index) is missing."""
    if app.missing_share <= 0:
        return np.zeros(np.shape(k), bool)
    table = np.random.default_rng([app.seed, 21]).random(4096) < app.missing_share
    return table[np.mod(k, table.size)]


def shadow_vector(app: OrthoAppearance, height_m: float) -> tuple[float, float]:
    """Ground displacement ``(de, dn)`` of the shadow of a point ``height_m`` above the ground (0, 0 without sun)."""
    if app.sun_azimuth_deg is None:
        return 0.0, 0.0
    az = math.radians(app.sun_azimuth_deg)
    length = height_m / math.tan(math.radians(app.sun_elevation_deg))
    return -length * math.sin(az), -length * math.cos(az)


def _frames(app: OrthoAppearance, s_from: float, s_to: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Centres ``(s, d)`` of the mosaic's source frames over the window, their radius and RGB gains."""
    rng = np.random.default_rng([app.seed, 31])
    s = [s_from - rng.uniform(0.0, app.frame_spacing_m)]
    while s[-1] < s_to + app.frame_spacing_m:
        s.append(s[-1] + app.frame_spacing_m * rng.uniform(0.7, 1.3))
    n = len(s)
    centres = np.column_stack([s, rng.normal(0.0, 1.5, n)])
    radius = rng.uniform(8.0, 16.0, n)
    # Mostly exposure jumps between frames, with a little white-balance drift.
    gains = 1.0 + app.seam_gain * (0.25 * rng.standard_normal((n, 3)) + rng.standard_normal((n, 1)))
    return centres, radius, gains


def paint_block(p: OrthoPainter, r0: int, nr: int, c0: int, c1: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Paint rows ``r0 .. r0 + nr``, columns ``c0 .. c1`` of the ortho with ``p.spec.appearance``.

    Returns float32 RGB (0-255 scale) and the validity mask (window, and no-data bands).
    """
    from railsight.sim.render import _sample_mip

    world, sp, t = p.world, p.spec, p.transform
    app = sp.appearance
    assert app is not None  # the painter calls this only for a spec with an appearance
    wsp = world.spec
    g = sp.gsd_m
    cols = np.arange(c0, c1)
    rows = np.arange(r0, r0 + nr)
    ee, nn = np.meshgrid(t.c + (cols + 0.5) * t.a, t.f + (rows + 0.5) * t.e)
    x, y = p.frame.to_local(ee.ravel(), nn.ravel())
    s_rel, d, *_ = p.frame.track_coords(x, y, iterations=2)
    s_all = (s_rel + p.frame.s0).reshape(ee.shape)
    d_all = d.reshape(ee.shape)
    valid_all = (s_all >= sp.s_from_m) & (s_all <= sp.s_to_m) & (d_all >= p.lo) & (d_all <= p.hi)
    # Paint only the window and a rim the blur reaches into (speed: an oblique window fills a fraction of its block).
    rim = (3.0 * sp.blur_px + 2.0) * g
    sel = (s_all >= sp.s_from_m - rim) & (s_all <= sp.s_to_m + rim) & (d_all >= p.lo - rim) & (d_all <= p.hi + rim)
    s, d, ee, nn, valid = s_all[sel], d_all[sel], ee[sel], nn[sel], valid_all[sel]
    full = np.zeros((*sel.shape, 3), F32)
    if not sel.any():
        return full, valid_all
    th = world.alignment.heading(s).astype(F32)
    aa = (g * (np.abs(np.cos(th)) + np.abs(np.sin(th)))).astype(F32)  # box-filter ramp width across a band edge
    # Track coordinates in float32 from here (bandwidth): 1e-5 m at 120 m of chainage, far below a pixel.
    s, d = s.astype(F32), d.astype(F32)

    def tex(
        texel: float, dv: float = 0.0, su: float = 1.0, idx: NDArray[np.intp] | None = None, levels: list[Any] | None = None
    ) -> NDArray[np.float32]:
        """Texture (0-1, mean 0.5) fixed to track coordinates, ``texel`` metres per texel (``su`` stretches
        along s), at all pixels or at ``idx``; the ground texture or ``levels``."""
        ss, dd = (s, d) if idx is None else (s[idx], d[idx])
        lev = F32(math.log2(max(g / texel, 1.0)))
        return _sample_mip(
            levels or p.detail, (np.mod(ss, 4096 * texel * su) / (texel * su)).astype(F32),
            ((dd + dv) / texel).astype(F32), np.full(ss.size, lev, F32), wrap=True,
        )

    def cov(inside: NDArray[Any], idx: NDArray[np.intp] | None = None) -> NDArray[np.float32]:
        a = aa if idx is None else aa[idx]
        return np.clip(0.5 + inside / a, 0.0, 1.0).astype(F32)[..., None]

    def colour(rgb: RGB, f: NDArray[np.float32] | float = 1.0) -> NDArray[np.float32]:
        return np.stack([F32(rgb[i]) * f for i in range(3)], axis=-1).astype(F32)

    def blend(img: NDArray[np.float32], top: NDArray[np.float32], c: NDArray[np.float32]) -> NDArray[np.float32]:
        return img + (top - img) * c

    # One stone texture for all looks (built once a process), shifted per look.
    fine = tex(0.004, 1.7)
    patch = tex(0.06, 40.0)  # low-frequency patches: dirt, shrubs, wet soil
    # Ground: the cross-section's materials by lateral offset, each computed only where it shows (speed).
    pd = world.profile_d
    crest = (d >= pd[4]) & (d <= pd[5])
    bed = (d >= pd[3]) & (d <= pd[6])  # crest and slopes
    cess = (d >= pd[2]) & (d <= pd[7]) & ~bed
    snow = app.beside == "snow"
    ib = np.flatnonzero(~crest)
    fb, pb = fine[ib], patch[ib]
    if snow:
        b = colour(app.beside_rgb, F32(0.93) + F32(0.1) * fb)
    else:
        b = colour(app.beside_rgb, F32(0.8) + F32(0.4) * fb * (F32(0.5) + pb))
    if app.shrub_share > 0:
        cover = np.clip((pb - (1.0 - app.shrub_share) * 0.75) / 0.04, 0.0, 1.0).astype(F32)[..., None]
        b = blend(b, colour(app.shrub_rgb, F32(0.6) + F32(0.8) * fb), cover)
    ig = np.flatnonzero(bed | (cess & (not snow)))
    # One stone texture for all looks (built once a process), shifted per look.
    grain = tex(app.ballast_texel_m, dv=0.37 * (app.seed % 997), idx=ig, levels=stone_texture(0))
    bal = colour(app.ballast_rgb, F32(1.0 - app.ballast_contrast) + F32(2.0 * app.ballast_contrast) * grain)
    if app.ballast_dirt > 0:
        bal = bal * (F32(1.0) - F32(app.ballast_dirt) * np.clip(patch[ig] - 0.45, 0.0, 1.0)[..., None] * F32(2.0))
    beside = np.zeros((s.size, 3), F32)
    ballast = np.zeros((s.size, 3), F32)
    beside[ib] = b
    ballast[ig] = bal
    img = beside
    if not snow:
        img[cess] = 0.85 * beside[cess] + 0.15 * ballast[cess]  # stray ballast in the cess
    slope = bed & ~crest
    img[slope] = (0.3 * beside[slope] + 0.7 * ballast[slope]) if not snow else 0.5 * (beside[slope] + ballast[slope])
    img[crest] = ballast[crest]
    if wsp.cable_trough_d_m is not None:
        inside = 0.5 * wsp.cable_trough_width_m - np.abs(d - wsp.cable_trough_d_m)
        joint = 0.006 - np.abs(s - np.rint(s))  # lid joints every metre
        lid = colour(_scaled(app.sleeper_rgb, max(120.0, float(np.mean(app.sleeper_rgb)))), F32(0.85) + F32(0.3) * fine)
        img = blend(img, lid * (1.0 - 0.55 * cov(joint)), cov(inside))

    # Sleepers (sleeper k centred at k x pitch), unless missing; painted on the pixels near one only (speed).
    k = world.sleeper_index(s)
    q = s - k * wsp.sleeper_pitch_m
    rng = np.random.default_rng([app.seed, 11])
    shade_k = (0.85 + 0.3 * rng.random(4096)).astype(F32)[np.mod(k, 4096)]
    present = ~missing_sleepers(app, k)
    half_w = 0.5 * min(wsp.sleeper_width_m, 0.9 * wsp.sleeper_pitch_m)
    half_l = 0.5 * (2.3 if app.sleeper == "twinblock" else wsp.sleeper_length_m)
    steel = _scaled(app.head_side_rgb, 55.0)
    for c in world.track_offsets:
        i = np.flatnonzero(present & (np.abs(q) < half_w + 2 * g) & (np.abs(d - c) < half_l + 2 * g))
        if i.size == 0:
            continue
        qi, di, fi = q[i], d[i] - c, fine[i]
        if app.sleeper == "timber":
            wood = tex(0.002, 3.3, su=12.0, idx=i)  # grain along the sleeper's length
            top = colour(app.sleeper_rgb, shade_k[i] * (F32(0.7) + F32(0.6) * wood))
        else:
            top = colour(app.sleeper_rgb, shade_k[i] * (F32(0.88) + F32(0.24) * fi))
        along = half_w - np.abs(qi)
        sub = img[i]
        if app.buried_share > 0:
            # Ballast thrown over parts of the sleeper: the sleeper shows only where it is not covered.
            heap = tex(0.03, 91.0, idx=i)
            seen = np.clip((F32(0.75 - 0.5 * app.buried_share) - heap) / F32(0.03), 0.0, 1.0).astype(F32)[..., None]
        else:
            seen = np.ones((i.size, 1), F32)
        if app.sleeper == "twinblock":
            # Two 0.7 m blocks under the rails joined by a dark steel tie bar.
            bar = np.minimum(0.02 - np.abs(qi), world.rail_offset_nominal - np.abs(di))
            sub = blend(sub, colour(steel), cov(bar, i) * seen)
            for sign in (-1.0, 1.0):
                sub = blend(sub, top, cov(np.minimum(along, 0.35 - np.abs(di - sign * world.rail_offset_nominal)), i) * seen)
        else:
            sub = blend(sub, top, cov(np.minimum(along, half_l - np.abs(di)), i) * seen)
        # Fastenings: a steel clip each side of each rail (concrete), a base plate under it (timber).
        for sign in (-1.0, 1.0):
            r = di - sign * world.rail_offset_nominal
            if app.sleeper == "timber":
                plate = np.minimum(0.08 - np.abs(qi), 0.17 - np.abs(r))
                sub = blend(sub, colour(steel, F32(0.8) + F32(0.4) * fi), cov(plate, i))
            else:
                for clip_side in (-1.0, 1.0):
                    clip = np.minimum(0.03 - np.abs(qi), 0.035 - np.abs(r - clip_side * (0.5 * app.foot_width_m + 0.02)))
                    sub = blend(sub, colour(steel, F32(0.8) + F32(0.5) * fi), cov(clip, i))
        img[i] = sub

    if app.weed_share > 0:
        # Weeds in the ballast bed (over sleeper edges too), under the rails.
        i = np.flatnonzero(bed)
        clump = tex(0.012, 123.0, idx=i)
        grow = np.clip((clump - F32(1.0 - 0.6 * app.weed_share - 0.2)) / F32(0.04), 0.0, 1.0).astype(F32)[..., None]
        img[i] = blend(img[i], colour(app.shrub_rgb, F32(0.7) + F32(0.9) * fine[i]), grow)

    # Rails: foot (and the dark web under the head's edges), the head's shadow, then the head.
    hw = 0.5 * wsp.rail_head_width_m
    de, dn = shadow_vector(app, wsp.rail_height_m + wsp.pad_m + wsp.sleeper_proud_m)
    lit = F32(1.0 - app.shadow_strength)
    tint = np.array([0.92, 0.97, 1.1], F32)  # shadows are lit by the blue sky
    lat_all = -de * np.sin(th) + dn * np.cos(th)  # the head's shadow shift towards +d (left)
    reach = max(0.5 * app.foot_width_m, hw + float(np.abs(lat_all).max(initial=0.0)), hw + app.nodata_band_m) + 2 * g
    offsets = [(tr, side, world.rail_offset(tr, side, s)) for tr in range(len(world.track_offsets)) for side in ("left", "right")]
    for _, _, off in offsets:
        i = np.flatnonzero(np.abs(d - off) < reach)
        if i.size == 0:
            continue
        dd, fi, sub = d[i] - off[i], fine[i], img[i]
        if app.foot_visible:
            sub = blend(sub, colour(app.head_side_rgb, F32(0.8) + F32(0.4) * fi), cov(0.5 * app.foot_width_m - np.abs(dd), i))
            sub = blend(sub, colour(app.head_side_rgb, 0.45), cov(hw + 0.006 - np.abs(dd), i))
        if de or dn:
            lat = lat_all[i]
            far = np.where(lat >= 0, dd - hw, -dd - hw)  # distance beyond the head's edge on the shadow side
            sub = blend(sub, sub * (lit * tint), cov(np.minimum(far, np.abs(lat) - far), i))
        img[i] = sub
    for _, side, off in offsets:
        i = np.flatnonzero(np.abs(d - off) < hw + 2 * g)
        if i.size == 0:
            continue
        dd, fi, sub = d[i] - off[i], fine[i], img[i]
        gauge_side = -1.0 if side == "left" else 1.0  # the running edge is towards the track centre
        body = colour(app.head_side_rgb if app.band_frac < 1 else app.head_rgb, F32(0.92) + F32(0.16) * fi)
        sub = blend(sub, body, cov(hw - np.abs(dd), i))
        if app.band_frac < 1:
            centre = gauge_side * app.band_shift * wsp.rail_head_width_m
            sub = blend(sub, colour(app.head_rgb, F32(0.96) + F32(0.08) * fi), cov(app.band_frac * hw - np.abs(dd - centre), i))
        img[i] = sub
    if p.masts:
        mast = colour((146.0, 150.0, 150.0), F32(0.9) + F32(0.2) * fine)
        for m in p.masts:
            r = np.hypot(ee - m.e, nn - m.n)
            if float(r.min()) < wsp.mast_radius_m + 2 * g:
                img = blend(img, mast, cov(wsp.mast_radius_m - r))

    # Shadows of masts and of a train beside the window (over everything on the ground).
    shadow = np.zeros(s.shape, F32)
    if app.mast_shadows and app.sun_azimuth_deg is not None:
        for m in world.masts:
            ve, vn = shadow_vector(app, m.top_h - m.base_h)
            if abs(m.s - 0.5 * (sp.s_from_m + sp.s_to_m)) > math.hypot(ve, vn) + sp.s_to_m - sp.s_from_m:
                continue
            px, py = ee - m.e, nn - m.n
            tt = np.clip((px * ve + py * vn) / (ve * ve + vn * vn), 0.0, 1.0)
            dist = np.hypot(px - tt * ve, py - tt * vn)
            shadow = np.maximum(shadow, cov(wsp.mast_radius_m - dist)[..., 0])
    if app.train and app.sun_azimuth_deg is not None:
        shadow = np.maximum(shadow, _train_shadow(app, p, s, d, th, aa))
    if shadow.any():
        img = blend(img, img * (lit * tint), shadow[..., None])

    # The mosaic: source frames with vignetting, and gain jumps (seams) between them.
    if app.vignetting > 0 or app.seam_gain > 0:
        centres, radius, gains = _frames(app, sp.s_from_m, sp.s_to_m)
        s32 = (s - sp.s_from_m).astype(F32)
        d32 = d.astype(F32)
        best = np.full(s.shape, np.inf, F32)
        j = np.zeros(s.shape, np.intp)
        for frame_i, (cs, cd) in enumerate(centres):  # the nearest frame centre (a Voronoi mosaic), in float32 (speed)
            r2 = np.square(s32 - F32(cs - sp.s_from_m)) + np.square(d32 - F32(cd))
            closer = r2 < best
            best[closer] = r2[closer]
            j[closer] = frame_i
        r = np.sqrt(best) / radius[j].astype(F32)
        img = img * (F32(1.0) - F32(app.vignetting) * np.square(r).astype(F32))[..., None] * gains[j].astype(F32)

    # No-data bands beside every head, where a true ortho's camera could not see the ground.
    if app.nodata_band_m > 0:
        for _, _, off in offsets:
            a = np.abs(d - off)
            valid &= ~((a > hw) & (a < hw + app.nodata_band_m))
    full[sel] = img
    valid_all[sel] = valid
    return full, valid_all


def _train_shadow(
    app: OrthoAppearance, p: OrthoPainter, s: NDArray[np.float32], d: NDArray[np.float32], th: NDArray[np.float32], aa: NDArray[np.float32]
) -> NDArray[np.float32]:
    """Shadow cover (0-1) of a 3 m wide, 4 m high train standing just beside the window, on the side the sun lights."""
    sp = p.spec
    ve, vn = shadow_vector(app, 4.0)
    th0 = float(np.mean(th))
    lat = -ve * math.sin(th0) + vn * math.cos(th0)  # the shadow's displacement across (+d) and along the track
    lon = ve * math.cos(th0) + vn * math.sin(th0)
    # The train stands on the side the shadow comes from, its near side 0.5 m outside the window.
    d0, d1 = (p.lo - 3.5, p.lo - 0.5) if lat >= 0 else (p.hi + 0.5, p.hi + 3.5)
    cut = sp.s_from_m + app.train_end * (sp.s_to_m - sp.s_from_m)
    s0, s1 = (sp.s_from_m - 100.0, cut) if app.train_from_start else (cut, sp.s_to_m + 100.0)
    # A point is in shadow when moving it back along the shadow vector by some t in [0, 1] lands on the train.
    lo_t = np.zeros(s.shape)
    hi_t = np.ones(s.shape)
    for x, a, b, v in ((s, s0, s1, lon), (d, d0, d1, lat)):
        if abs(v) < 1e-9:
            inside = (x >= a) & (x <= b)
            hi_t = np.where(inside, hi_t, -1.0)
            continue
        t1, t2 = (x - b) / v, (x - a) / v
        lo_t = np.maximum(lo_t, np.minimum(t1, t2))
        hi_t = np.minimum(hi_t, np.maximum(t1, t2))
    depth = (hi_t - lo_t) * math.hypot(lat, lon)  # metres of the shadow ray inside the train: a soft edge
    return np.clip(0.5 + depth / (2.0 * aa), 0.0, 1.0).astype(F32)
