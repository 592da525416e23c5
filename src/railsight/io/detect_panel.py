"""``detect --debug``: one PNG panel of every step of the rail chain on one window of the ortho.

The paper's figure of its chain (classification, grey, Canny, dilation,
Hough, eq. 7, final rails) for a user tuning ``detect`` on their own data.
The chain is rerun here on one window around the track (or a chosen point,
``detect.debug_centre``) with the core's public functions, the same calls
the stage makes per block, and every intermediate image kept; each tile is
titled with what the chain kept there in this window and, after "ortho:",
the count ``detect.json`` records for that step over the whole ortho (grey
and colour axis summed).  When the stage ran the chain a second time on the
heads' colour axis (``details.head_axis_rgb`` in ``detect.json``, railsight
method), a second row shows that run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import DetectSettings
from railsight.core import rails as rc
from railsight.core import track as tc
from railsight.core.track_params import TrackParams
from railsight.errors import InputError
from railsight.io.geotiff import OrthoReader

__all__ = ["TILE_PX", "TITLE_PX", "debug_panel", "panel_steps"]

TILE_PX = 360
"""Side of a tile's image (pixels)."""
TITLE_PX = 40
"""Height of a tile's two-line title bar (pixels)."""
_COLUMNS = 6

_STATUS_COLOURS = {"ok": (40, 200, 40), "alert": (255, 150, 0), "intervention": (230, 0, 230)}


class _Model(Protocol):
    """What the panel needs of the stage's trained model (``stages.detect.TrackModel``)."""

    classifier: Any
    head_axis: NDArray[np.float64] | None
    threshold: int


class _Detection(Protocol):
    """What the panel needs of the stage's result (``stages.detect.DetectionResult``)."""

    gsd_m: float
    tracks: list[tc.Track]
    unpaired: list[tc.RailPiece]
    status: list[NDArray[np.str_]]
    warnings: list[str]
    info: dict[str, Any]
    classifier: Any


def panel_steps(res: _Detection, st: DetectSettings) -> list[str]:
    """The panel's tiles, in order: ``"ortho"``, ``"labels"``, ... (one per step; the colour axis's prefixed ``"axis "``).

    Parameters
    ----------
    res
        The detection (:class:`railsight.stages.detect.DetectionResult`).
    st
        The ``detect`` settings it ran with.

    Returns
    -------
    list of str
        Tile names, row by row.
    """
    chain = ["grey", "canny", "dilation", "hough", "eq7", "segments"]
    out = ["ortho", "labels", "classification", "track", "rails", "steps", *chain]
    if _uses_axis(res, st):
        out += ["axis " + c for c in chain]
    return out


def _uses_axis(res: _Detection, st: DetectSettings) -> bool:
    """Whether the stage also ran the chain on the heads' colour axis (what ``detect.json`` records)."""
    model = res.classifier
    return st.method != "paper" and model is not None and model.head_axis is not None and "head_axis_rgb" in res.info


def debug_panel(
    reader: OrthoReader, res: _Detection, st: DetectSettings, params: TrackParams,
    centre: NDArray[np.float64] | None = None, tile_px: int = TILE_PX,
) -> bytes:
    """PNG bytes of one panel of every step of the chain on a window of the ortho (``--debug``).

    Parameters
    ----------
    reader
        The ortho detection ran on.
    res
        The detection (:class:`railsight.stages.detect.DetectionResult`).
    st
        The ``detect`` settings it ran with.
    params
        The core's parameters built from them (:func:`railsight.stages.detect.track_params`).
    centre
        World ``(x, y)`` of the window's centre; default ``st.debug_centre``,
        else the middle of the first track found, else of the first rail,
        else of the ortho's data.
    tile_px
        Side of each tile's image.

    Returns
    -------
    bytes
        The PNG: rows of :data:`_COLUMNS` tiles, in the order of :func:`panel_steps`.

    Raises
    ------
    InputError
        ``detect.debug_centre`` (or ``centre``) is not on the ortho's data.
    """
    info = reader.info
    factor = int(res.info.get("chain_factor") or (1 if st.method == "paper" else max(1, round(st.chain_gsd_m / info.gsd_m))))
    chosen = centre if centre is not None else st.debug_centre
    where = _debug_centre(reader, res) if chosen is None else np.asarray(chosen, float)
    win = _debug_window(reader, res, st, params, where, factor)
    if chosen is not None and not win.valid.any():
        t = info.transform
        xs = [t.c, t.c + t.a * info.width + t.b * info.height]
        ys = [t.f, t.f + t.d * info.width + t.e * info.height]
        raise InputError(
            f"detect.debug_centre ({where[0]:.2f}, {where[1]:.2f}): no ortho data in the {st.window_m:g} m window there "
            f"(the ortho spans x {min(xs):.2f}..{max(xs):.2f}, y {min(ys):.2f}..{max(ys):.2f})",
            hint="give a point on the track in the ortho's CRS, or leave detect.debug_centre unset",
        )
    tiles = _tiles(reader, res, st, win, factor, tile_px)
    rows = [tiles[i : i + _COLUMNS] for i in range(0, len(tiles), _COLUMNS)]
    blank = np.full_like(tiles[0], 255)
    panel = np.vstack([np.hstack(r + [blank] * (_COLUMNS - len(r))) for r in rows])
    ok, data = cv2.imencode(".png", cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV always encodes PNG
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


# --------------------------------------------------------------------------- the window's chain
@dataclass
class _Run:
    """The chain after the classification on one grey scale (plain grey or the heads' colour axis)."""

    grey: NDArray[np.uint8]
    edges: NDArray[np.bool_]
    dilated: NDArray[np.bool_]
    trace: list[dict[str, Any]]
    segments: list[rc.Segment]
    stats: rc.ChainStats


@dataclass
class _DebugWindow:
    """One window of the chain's images (chain resolution) for the debug panel."""

    origin: tuple[int, int]  # full-resolution (col, row) of the window's top-left pixel
    rgb_full: NDArray[np.uint8]
    rgb: NDArray[np.uint8]
    valid: NDArray[np.bool_]
    labels: NDArray[np.int8]
    prob: NDArray[np.uint8] | None
    track: NDArray[np.bool_] | None
    runs: list[_Run]


def _debug_centre(reader: OrthoReader, res: _Detection) -> NDArray[np.float64]:
    """Where to look: the middle of the first track, else of the first unpaired rail, else of the ortho's data."""
    if res.tracks:
        c = res.tracks[0].centerline
        return np.asarray(c[len(c) // 2], float)
    if res.unpaired:
        c = res.unpaired[0].centre
        return np.asarray(c[len(c) // 2], float)
    _, valid, scale = reader.read_overview(512)
    ys, xs = np.nonzero(valid)
    if xs.size == 0:
        xs, ys = np.array([valid.shape[1] / 2]), np.array([valid.shape[0] / 2])
    i = int(np.argmin(np.hypot(xs - xs.mean(), ys - ys.mean())))
    t = reader.info.transform
    col, row = (xs[i] + 0.5) * scale, (ys[i] + 0.5) * scale
    return np.array([t.a * col + t.b * row + t.c, t.d * col + t.e * row + t.f])


def _classified(rgb: NDArray[np.uint8], valid: NDArray[np.bool_], model: _Model, gsd: float, st: DetectSettings) -> NDArray[np.uint8]:
    """Track probability (0..255), as the stage classifies a block."""
    return rc.classify(model.classifier, rc.pixel_features(rgb, gsd, st.rail_head_width_m), valid)


def _run_chain(
    rgb: NDArray[np.uint8], valid: NDArray[np.bool_], track: NDArray[np.bool_], gsd: float, st: DetectSettings,
    params: TrackParams, axis: NDArray[np.float64] | None,
) -> _Run:
    """Grey, Canny, dilation and the per-window chain on one grey scale, as the stage runs them, with the trace kept."""
    g = rc.track_grey(rgb, valid, track, gsd, st.rail_head_width_m, axis)
    edges, dil = rc.edge_image(g, st.canny_low, st.canny_high, st.dilate_px, st.dilate_iterations)
    inner = rc.valid_interior(valid) & rc.near_track(track, gsd, st.rail_head_width_m)
    edges, dil = edges & inner, dil & inner
    trace: list[dict[str, Any]] = []
    stats = rc.ChainStats()
    # The stage skips a window with too few dilated edges to hold a line; so does the panel (then nothing is traced).
    segs: list[rc.Segment] = []
    if int(np.count_nonzero(dil)) >= int(params.hough.hough_votes * max(dil.shape)):
        segs = rc.window_segments(
            dil, edges, rc.gradient(g), gsd, params.hough, oriented=st.method != "paper", stats=stats, trace=trace
        )
    return _Run(g, edges, dil, trace, segs, stats)


def _debug_window(
    reader: OrthoReader, res: _Detection, st: DetectSettings, params: TrackParams, centre: NDArray[np.float64], factor: int,
) -> _DebugWindow:
    """The chain run on one Hough window around ``centre`` (world), every step's image kept."""
    info = reader.info
    gsd = info.gsd_m * factor
    inv = ~info.transform
    col = inv.a * centre[0] + inv.b * centre[1] + inv.c
    row = inv.d * centre[0] + inv.e * centre[1] + inv.f
    side = max(16, int(round(st.window_m / gsd))) * factor
    c0, r0 = int(round(col - side / 2)), int(round(row - side / 2))
    rgb_full, valid_full = reader.read(c0, r0, side, side)
    gap = int(round(st.fill_gap_m / info.gsd_m)) if info.gsd_m > 0 else 0
    rgb_full, valid_full = rc.fill_small_gaps(rgb_full, valid_full, gap)
    rgb, valid = rc.downsample_ortho(rgb_full, valid_full, factor)
    labels, _, _ = rc.bootstrap_labels(rgb, valid, gsd, params.bootstrap) if valid.any() else (np.full(valid.shape, -1, np.int8), 0, 0)
    model: _Model | None = res.classifier
    runs: list[_Run] = []
    prob = track = None
    if model is not None and valid.any():
        prob = _classified(rgb, valid, model, gsd, st)
        track = prob > model.threshold
        runs.append(_run_chain(rgb, valid, track, gsd, st, params, None))
        if _uses_axis(res, st):
            runs.append(_run_chain(rgb, valid, track, gsd, st, params, model.head_axis))
    return _DebugWindow((c0, r0), rgb_full, rgb, valid, labels, prob, track, runs)


# --------------------------------------------------------------------------- the tiles
def _count(v: float) -> str:
    """A count short enough for a title: 950, 12.3k, 4.56M."""
    v = float(v)
    if abs(v) >= 1e6:
        return f"{v / 1e6:.3g}M"
    if abs(v) >= 1e4:
        return f"{v / 1e3:.3g}k"
    return f"{v:g}"


def _tiles(
    reader: OrthoReader, res: _Detection, st: DetectSettings, win: _DebugWindow, factor: int, tile_px: int,
) -> list[NDArray[np.uint8]]:
    """Every tile of the panel, in the order of :func:`panel_steps`."""
    info = reader.info
    gsd = info.gsd_m * factor
    steps: dict[str, Any] = res.info.get("steps", {})
    h, w = win.valid.shape
    scale = tile_px / max(h, w)
    hf, wf = win.rgb_full.shape[:2]
    scale_full = tile_px / max(hf, wf)
    inv = ~info.transform
    none = "no classifier trained: nothing to show" if res.classifier is None else "no data here"

    def tile(img: NDArray[Any] | None, title: str, sub: str) -> NDArray[np.uint8]:
        if img is None:
            return _framed(_note(tile_px, none), title, sub, tile_px)
        return _framed(_upscaled(img, w, h, scale), title, sub, tile_px)

    lab = np.full((h, w, 3), 128, np.uint8)
    lab[win.labels == 0] = (30, 30, 30)
    lab[win.labels == 1] = (60, 220, 60)
    polygons = res.info.get("training") == "polygons"
    out = [
        _framed(_upscaled(win.rgb_full, wf, hf, scale_full), "1 ortho",
                f"{info.gsd_m * 100:.2f} cm; window {st.window_m:g} m, chain {gsd * 100:.1f} cm", tile_px),
        tile(lab, "2 bootstrap labels" + (" (polygons used)" if polygons else ""),
             f"head green, other dark; pairs ortho: {_count(steps.get('bootstrap_pairs', 0))}"),
    ]
    share_w = float(win.track[win.valid].mean()) if win.track is not None and win.valid.any() else 0.0
    thr = res.classifier.threshold if res.classifier is not None else 0
    out.append(tile(win.prob, "3 classification P(track)", f"threshold {thr / 255:.2f}"))
    out.append(tile(None if win.track is None else win.track.astype(np.uint8) * 255, "4 track class",
                    f"share {100 * share_w:.2f} %; ortho: {100 * float(steps.get('track_share', 0.0)):.2f} %"))
    out.append(_framed(_final_rails(win, res, inv, scale_full, tile_px), "11 final rails, gauge (mm)",
                       f"pieces {steps.get('pieces', 0)} pairs {steps.get('pairs', 0)} tracks {steps.get('tracks', 0)} "
                       f"({steps.get('track_length_m', 0.0):g} m)", tile_px))
    out.append(_framed(_steps_text(res, st, tile_px), "detect.json: what each step kept", "over the whole ortho", tile_px))
    names = ["grey"] + (["colour axis"] if _uses_axis(res, st) else [])
    for k, name in enumerate(names):
        run = win.runs[k] if k < len(win.runs) else None
        out += _chain_tiles(run, name, steps, st, w, h, scale, tile_px, none)
    return out


def _chain_tiles(
    run: _Run | None, name: str, steps: dict[str, Any], st: DetectSettings, w: int, h: int, scale: float,
    tile_px: int, none: str,
) -> list[NDArray[np.uint8]]:
    """The tiles of one run of the chain: grey, Canny, dilation, Hough after the slope constraint, eq. 7, final segments."""
    n = 5  # the steps after the classification (tiles 1-4), the same numbers on the colour axis's row
    titles = [
        f"{n} {name}: Canny input", f"{n + 1} {name}: Canny ({st.canny_low}/{st.canny_high})",
        f"{n + 2} {name}: dilation ({st.dilate_px} px x{st.dilate_iterations})", f"{n + 3} {name}: Hough, slope kept",
        f"{n + 4} {name}: eq. 7 thickness kept", f"{n + 5} {name}: final Hough on rail points",
    ]
    if run is None:
        return [_framed(_note(tile_px, none), t, "", tile_px) for t in titles]
    s = run.stats
    hough = _upscaled(run.dilated.astype(np.uint8) * 110, w, h, scale)
    eq7 = _upscaled(run.edges.astype(np.uint8) * 90, w, h, scale)
    # The final Hough runs on the rail points eq. 7 kept: its tile shows them (grey) under the segments (red).
    points = np.zeros((h, w), np.uint8)
    n_slope = n_thick = n_pts = 0
    for rec in run.trace:
        _draw_hough_lines(hough, rec["lines"], (255, 60, 60), scale, tile_px)
        _draw_hough_lines(eq7, rec["thick"], (60, 160, 255), scale, tile_px)
        n_slope += len(rec["lines"])
        n_thick += len(rec["thick"])
        n_pts += len(rec["points"])
        for x, y in rec["points"]:
            cv2.circle(eq7, (int((x + 0.5) * scale), int((y + 0.5) * scale)), max(1, int(scale / 2)), (255, 230, 0), -1)
            points[int(y), int(x)] = 150
    segs = _upscaled(points, w, h, scale)
    for sg in run.segments:
        p0 = (int(round((sg.p0[0] + 0.5) * scale * 16)), int(round((sg.p0[1] + 0.5) * scale * 16)))
        p1 = (int(round((sg.p1[0] + 0.5) * scale * 16)), int(round((sg.p1[1] + 0.5) * scale * 16)))
        cv2.line(segs, p0, p1, (255, 40, 40), 2, cv2.LINE_AA, shift=4)
    c = _count
    subs = [
        f"stretched near the track class; windows ortho: {c(steps.get('windows', 0))}",
        f"{c(int(run.edges.sum()))} px; ortho: {c(steps.get('canny_edge_px', 0))} px",
        f"{c(int(run.dilated.sum()))} px (the Hough's input)",
        f"Hough {s.hough_lines} slope {n_slope}; ortho: {c(steps.get('hough_lines', 0))} / {c(steps.get('slope_lines', 0))}",
        f"{n_thick} lines, {n_pts} rail pts; ortho: {c(steps.get('thickness_lines', 0))}",
        f"{s.final_lines} lines {len(run.segments)} segs; ortho: {c(steps.get('final_lines', 0))} / {c(steps.get('segments', 0))}",
    ]
    imgs = [
        _upscaled(run.grey, w, h, scale), _upscaled(run.edges.astype(np.uint8) * 255, w, h, scale),
        _upscaled(run.dilated.astype(np.uint8) * 255, w, h, scale), hough, eq7, segs,
    ]
    kept = [run.grey.any(), run.edges.any(), run.dilated.any(), n_slope > 0, n_thick > 0, len(run.segments) > 0]
    for im, k in zip(imgs, kept, strict=True):
        if not k:  # say so: a black tile could be a drawing fault
            _say(im, "nothing kept: the rails were lost at this step or before")
    return [_framed(im, t, sub, tile_px) for im, t, sub in zip(imgs, titles, subs, strict=True)]


def _say(img: NDArray[np.uint8], text: str) -> None:
    """Write ``text`` across the middle of a tile's image."""
    for i, ln in enumerate(_wrap(text, 40)):
        org = (8, img.shape[0] // 2 + 16 * i)
        cv2.putText(img, ln, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, ln, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 200, 60), 1, cv2.LINE_AA)


def _final_rails(win: _DebugWindow, res: _Detection, inv: Any, scale: float, tile_px: int) -> NDArray[np.uint8]:
    """The full-resolution window with the rails found (left red, right blue, unpaired yellow) and the gauge points by status."""
    hf, wf = win.rgb_full.shape[:2]
    out = _upscaled(win.rgb_full, wf, hf, scale)
    for trk in res.tracks:
        for rail, colour in ((trk.left, (235, 40, 40)), (trk.right, (40, 90, 235))):
            _draw_world_line(out, rail.centre, colour, inv, win.origin, 1, scale)
    for piece in res.unpaired:
        _draw_world_line(out, piece.centre, (250, 220, 0), inv, win.origin, 1, scale)
    c0, r0 = win.origin
    for trk, status in zip(res.tracks, res.status, strict=False):
        if len(trk.points) == 0:
            continue
        cols = (inv.a * trk.points[:, 0] + inv.b * trk.points[:, 1] + inv.c - c0) * scale
        rows = (inv.d * trk.points[:, 0] + inv.e * trk.points[:, 1] + inv.f - r0) * scale
        for x, y, g, s in zip(cols, rows, trk.gauge_mm, status, strict=False):
            if not (0 <= x < out.shape[1] and 0 <= y < out.shape[0]):
                continue
            colour = _STATUS_COLOURS.get(str(s), (255, 255, 255))
            cv2.circle(out, (int(x), int(y)), 4, colour, -1)
            cv2.putText(out, f"{g:.0f}", (int(x) + 6, int(y) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, f"{g:.0f}", (int(x) + 6, int(y) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return out


def _steps_text(res: _Detection, st: DetectSettings, tile_px: int) -> NDArray[np.uint8]:
    """``detect.json``'s step counts and the first warning, as text."""
    steps: dict[str, Any] = res.info.get("steps", {})
    lines = [f"method {st.method}; training {res.info.get('training', '-')}"]
    if st.method == "paper":  # its Hough threshold scales with the block, the panel's with the window
        lines.append("(detect: one Hough per block; here: this window)")
    if "head_axis_rgb" in res.info:
        used = "" if _uses_axis(res, st) else " (unused: paper)"
        lines.append("colour axis " + " ".join(f"{v:+.2f}" for v in res.info["head_axis_rgb"]) + used)
    lines += [f"{k}: {v:g}" if isinstance(v, (int, float)) else f"{k}: {v}" for k, v in steps.items()]
    for wtext in res.warnings[:1]:
        lines.append("")
        lines += _wrap(wtext, 52)
    img = np.full((tile_px, tile_px, 3), 250, np.uint8)
    y = 16
    for ln in lines:
        if y > tile_px - 4:
            break
        cv2.putText(img, ln, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        y += 15
    return img


def _wrap(text: str, width: int) -> list[str]:
    """``text`` in lines of at most ``width`` characters, broken at spaces."""
    out: list[str] = []
    line = ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            out.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    return out + ([line] if line else [])


def _note(tile_px: int, text: str) -> NDArray[np.uint8]:
    """A grey tile saying why it is empty."""
    img = np.full((tile_px, tile_px, 3), 200, np.uint8)
    for i, ln in enumerate(_wrap(text, 40)):
        cv2.putText(img, ln, (8, tile_px // 2 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    return img


# --------------------------------------------------------------------------- drawing
def _upscaled(img: NDArray[Any], w: int, h: int, scale: float) -> NDArray[np.uint8]:
    """A window image (grey or RGB) as RGB, enlarged by ``scale`` (nearest neighbour)."""
    im = img if img.ndim == 3 else cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2RGB)
    return np.asarray(cv2.resize(im, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_NEAREST), dtype=np.uint8)


def _framed(img: NDArray[np.uint8], title: str, sub: str, tile_px: int) -> NDArray[np.uint8]:
    """A panel tile: the image under a two-line title bar (the step; its counts), on white."""
    out = np.full((tile_px + TITLE_PX, tile_px, 3), 255, np.uint8)
    ih, iw = min(img.shape[0], tile_px), min(img.shape[1], tile_px)
    out[TITLE_PX : TITLE_PX + ih, :iw] = img[:ih, :iw]
    cv2.putText(out, title, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(out, sub, (4, 33), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (70, 70, 160), 1, cv2.LINE_AA)
    return out


def _draw_hough_lines(base: NDArray[np.uint8], lines: NDArray[np.float64], colour: tuple[int, int, int], scale: float, tile_px: int) -> None:
    """Draw ``(ρ, θ)`` lines (window pixels) across a tile enlarged by ``scale``."""
    for rho, th in np.asarray(lines, float).reshape(-1, 2):
        a, b = math.cos(th), math.sin(th)
        x0, y0 = rho * a * scale, rho * b * scale
        L = 2 * tile_px
        p0 = (int(round((x0 - L * b) * 16)), int(round((y0 + L * a) * 16)))
        p1 = (int(round((x0 + L * b) * 16)), int(round((y0 - L * a) * 16)))
        cv2.line(base, p0, p1, colour, 1, cv2.LINE_AA, shift=4)


def _draw_world_line(
    base: NDArray[np.uint8], xy: NDArray[np.float64], colour: tuple[int, int, int], inv: Any, origin: tuple[int, int],
    factor: int, scale: float,
) -> None:
    """Draw a world polyline on a window tile (window top-left ``origin`` at full resolution, chain ``factor``, ``scale``)."""
    c0, r0 = origin
    cols = (inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c - c0) / factor - 0.5
    rows = (inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f - r0) / factor - 0.5
    pts = (np.stack([(cols + 0.5) * scale, (rows + 0.5) * scale], axis=1) * 16).round().astype(np.int32)
    cv2.polylines(base, [pts], False, colour, 1, cv2.LINE_AA, shift=4)
