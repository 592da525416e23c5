"""The ``detect`` stage: rails, centre lines and gauge from the orthophoto (paper section 2.4, and beyond).

Reads ``ortho/ortho.tif`` (or, with ``railsight detect --ortho ANY.tif -o
OUT_DIR``, any georeferenced orthophoto, a drone's included) and writes into
``detect/``:

``rails.gpkg`` (CRS of the ortho)
    ``rails``: LineString per rail head centre line, ``track_id``, ``side``
    (left/right in the direction of increasing chainage), ``length_m``;
    ``centerlines``: LineString per track, ``track_id``, ``length_m``;
    ``gauge``: Point every ``gauge_step_m`` on the centre line, ``track_id``,
    ``chainage_m``, ``gauge_mm`` (running-edge distance), ``deviation_mm``,
    ``status`` (ok / alert / intervention for ``project.line_speed_kph``);
    ``defects``: LineString per stretch out of tolerance, ``track_id``,
    ``from_m``, ``to_m``, ``max_deviation_mm``, ``status``.
``quicklook.png``
    The ortho, decimated, with the rails (left red, right blue), centre lines
    (yellow) and defects (magenta) drawn.
``detect.json``
    Settings used, counts, gauge statistics, timings and warnings.

Corridor-scale runs detect chunk by chunk; the stage's merge hook
(:mod:`railsight.stages.merge.detect`) then joins the chunks' ``rails.gpkg``
into one with the same layers, rails spliced across the seams.

How: the ortho is processed in blocks (``block_px`` square, plus a halo of
one Hough window), so memory is bounded whatever its size.  The pixel
classifier is trained once — on the user's training polygons, or on labels
bootstrapped from the first blocks where rails pair at gauge distance — and
applied to every block.  Per block the paper's chain (:mod:`railsight.core.rails`)
gives rail-head segments; the railsight method (default) runs it on the
ortho resampled to ``chain_gsd_m`` in short overlapping windows, chains the
window segments into polylines and measures the heads on full-resolution
cross profiles (:mod:`railsight.core.track`); ``method: paper`` keeps the
plain chain: one Hough per block at full resolution, straight lines.  Pieces
are chained across blocks, paired into tracks by gauge, and gauge is
classed against the tolerance table.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import DetectSettings, Settings
from railsight.core import rails as rc
from railsight.core import seams as sm
from railsight.core import track as tc
from railsight.errors import InputError, ParameterError, ProjectError
from railsight.io.atomic import atomic_dir, write_bytes_atomic, write_json_atomic
from railsight.io.geotiff import OrthoReader
from railsight.io.gpkg import read_polygons, write_gpkg
from railsight.io.rails_gpkg import quicklook, rails_layers
from railsight.pipeline import NullProgress, Progress, Stage, StageResult, merge_hook
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["STAGE", "DetectionResult", "detect_file", "detect_rails", "run", "vectors_of", "write_outputs"]

_TRACK_CLASSES = {"track", "rail", "rails", "1", "true", "yes"}
_OTHER_CLASSES = {"non-track", "nontrack", "non_track", "other", "background", "0", "false", "no"}


@dataclass
class DetectionResult:
    """What detection found (world coordinates of the ortho's CRS)."""

    crs: str
    gsd_m: float
    tracks: list[tc.Track]
    unpaired: list[tc.RailPiece]
    deviation_mm: list[NDArray[np.float64]]
    status: list[NDArray[np.str_]]
    defects: list[list[tc.Defect]]
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    classifier: Any = None  # the TrackModel trained (for the debug panel); None when none was trained


# --------------------------------------------------------------------------- training data
def _training_polygons(path: Path, crs: str) -> tuple[list[Any], list[int]]:
    """Training polygons in the ortho's CRS with classes 1 (track) / 0 (non-track)."""
    import shapely
    from pyproj import CRS, Transformer

    geoms, values, src_crs = read_polygons(path, "class")
    classes = []
    for v in values:
        key = str(v).strip().lower()
        if key in _TRACK_CLASSES:
            classes.append(1)
        elif key in _OTHER_CLASSES:
            classes.append(0)
        else:
            raise InputError(f"{path}: class {v!r} is neither track nor non-track", hint="use class = track / non-track (or 1 / 0)")
    if not any(c == 1 for c in classes) or not any(c == 0 for c in classes):
        raise InputError(f"{path}: training needs polygons of both classes, track and non-track")
    if src_crs is not None and CRS.from_user_input(src_crs) != CRS.from_user_input(crs):
        tr = Transformer.from_crs(CRS.from_user_input(src_crs), CRS.from_user_input(crs), always_xy=True)
        geoms = [shapely.transform(g, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1]))) for g in geoms]
    return geoms, classes


# --------------------------------------------------------------------------- blocks
@dataclass
class _Block:
    col: int
    row: int
    width: int
    height: int
    halo: int
    rgb: NDArray[np.uint8]
    valid: NDArray[np.bool_]
    transform: Any  # full-resolution transform of the read window (halo included)


def _gap_px(st: DetectSettings, gsd_m: float) -> int:
    return int(round(st.fill_gap_m / gsd_m)) if gsd_m > 0 else 0


def _read_block(reader: OrthoReader, core: tuple[int, int, int, int], halo: int, fill_gap_px: int = 0) -> _Block:
    c, r, w, h = core
    rgb, valid = reader.read(c - halo, r - halo, w + 2 * halo, h + 2 * halo)
    rgb, valid = rc.fill_small_gaps(rgb, valid, fill_gap_px)
    t = reader.info.transform
    from rasterio.transform import Affine

    return _Block(c, r, w, h, halo, rgb, valid, t @ Affine.translation(c - halo, r - halo))


def _downsample(rgb: NDArray[np.uint8], valid: NDArray[np.bool_], factor: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    if factor == 1:
        return rgb, valid
    h, w = valid.shape
    size = (max(1, w // factor), max(1, h // factor))
    small = cv2.resize(rgb[: size[1] * factor, : size[0] * factor], size, interpolation=cv2.INTER_AREA)
    ok = cv2.resize(valid[: size[1] * factor, : size[0] * factor].astype(np.uint8) * 255, size, interpolation=cv2.INTER_AREA)
    return small, ok == 255


@dataclass
class _BlockStats:
    """What the chain kept in one block (summed over blocks into ``detect.json``)."""

    valid_px: int = 0
    track_px: int = 0
    chain: rc.ChainStats = field(default_factory=rc.ChainStats)
    lines: int = 0
    pieces: int = 0

    def add(self, other: _BlockStats) -> None:
        self.valid_px += other.valid_px
        self.track_px += other.track_px
        self.chain.add(other.chain)
        self.lines += other.lines
        self.pieces += other.pieces


@dataclass(frozen=True)
class TrackModel:
    """What training learnt about this ortho's rails.

    Attributes
    ----------
    classifier
        The fitted scikit-learn track / non-track pixel classifier.
    head_axis
        The colour direction along which the heads differ most from what lies
        beside them (:func:`railsight.core.rails.head_axis`), the grey scale
        the chain's Canny runs on; None: the plain grey scale.
    threshold
        Pixels whose track probability (0..255) exceeds this are track:
        ``detect.track_probability``, or lower where the classifier gives most
        of the labelled heads less (a weak classifier still outlines them).
    """

    classifier: Any
    head_axis: NDArray[np.float64] | None = None
    threshold: int = 127


def _classified(
    rgb: NDArray[np.uint8], valid: NDArray[np.bool_], model: TrackModel, gsd: float, st: DetectSettings
) -> NDArray[np.uint8]:
    """Track probability (0..255) of one (chain-resolution) block."""
    from threadpoolctl import threadpool_limits

    feats = rc.pixel_features(rgb, gsd, st.rail_head_width_m)
    with threadpool_limits(1):  # small matrices: threads only contend
        return rc.classify(model.classifier, feats, valid)


def _chain_inputs(
    rgb: NDArray[np.uint8], valid: NDArray[np.bool_], model: TrackModel, gsd: float, st: DetectSettings,
    stats: _BlockStats | None = None,
) -> list[tuple[NDArray[np.bool_], NDArray[np.bool_], tuple[NDArray[np.float32], NDArray[np.float32]]]]:
    """Classification, grey scale, Canny and dilation of one (chain-resolution) block, per grey scale.

    The railsight method runs the chain on the plain grey and on the heads'
    colour axis (:class:`TrackModel`): a head the one hides (a dull grey head
    on brown ballast, a rusty one between its shadow and light ballast) the
    other shows.  The paper method keeps the plain grey.
    """
    im = _chain_images(rgb, valid, model, gsd, st)
    if stats is not None:
        stats.valid_px += int(valid.sum())
        stats.track_px += int(np.count_nonzero(im["track"][valid]))
    out = [(im["edges"], im["dilated"], rc.gradient(im["grey"]))]
    if model.head_axis is not None and st.method != "paper":
        ax = _chain_images(rgb, valid, model, gsd, st, axis=model.head_axis, prob=im["prob"])
        out.append((ax["edges"], ax["dilated"], rc.gradient(ax["grey"])))
    return out


def _chain_images(
    rgb: NDArray[np.uint8], valid: NDArray[np.bool_], model: TrackModel, gsd: float, st: DetectSettings,
    axis: NDArray[np.float64] | None = None, prob: NDArray[np.uint8] | None = None,
) -> dict[str, Any]:
    """The chain's images of one block up to the dilation: probability, track class, grey, Canny, dilation.

    ``axis``: the grey scale along this colour direction instead of the plain
    one; ``prob``: the classification when already computed.
    """
    prob = _classified(rgb, valid, model, gsd, st) if prob is None else prob
    track = prob > model.threshold
    g = rc.track_grey(rgb, valid, track, gsd, st.rail_head_width_m, axis)
    edges, dil = rc.edge_image(g, st.canny_low, st.canny_high, st.dilate_px, st.dilate_iterations)
    inner = rc.valid_interior(valid) & rc.near_track(track, gsd, st.rail_head_width_m)
    return {"prob": prob, "track": track, "grey": g, "edges": edges & inner, "dilated": dil & inner}


def _train(
    reader: OrthoReader, blocks: list[tuple[int, int, int, int]], st: DetectSettings, factor: int,
    training: tuple[list[Any], list[int]] | None, progress: Progress, halo: int = 0,
    cache: dict[tuple[int, int, int, int], _Block] | None = None,
) -> tuple[TrackModel | None, dict[str, Any]]:
    """Fit the pixel classifier on polygons or bootstrapped labels from the first blocks.

    The blocks read (with ``halo``) are kept in ``cache`` for the detection pass.
    """
    from threadpoolctl import threadpool_limits

    gsd = reader.info.gsd_m * factor
    rng = np.random.default_rng(0)
    xs, ys = [], []
    used = 0
    scanned = 0
    pairs = 0
    progress.start(None, "training the pixel classifier")
    positives = 0
    polarities: list[int] = []
    heads: list[NDArray[np.float64]] = []
    besides: list[NDArray[np.float64]] = []
    for core in blocks:
        if training is None and (
            used >= st.bootstrap_blocks or scanned >= 4 * st.bootstrap_blocks + 8 or positives >= st.training_samples // 4
        ):
            break
        blk = _read_block(reader, core, halo, _gap_px(st, reader.info.gsd_m))
        if not blk.valid.any():
            continue
        if cache is not None:
            cache[core] = blk
        rgb, valid = _downsample(blk.rgb, blk.valid, factor)
        scanned += 1
        if training is not None:
            from rasterio.transform import Affine

            labels = rc.rasterize_training(training[0], training[1], blk.transform @ Affine.scale(factor), valid.shape)
            labels[~valid] = -1
            found = int((labels == 1).sum())
        else:
            labels, found, pol = rc.bootstrap_labels(rgb, valid, gsd, st)
            pairs += found
            if found and pol:  # heads found on a colour channel have no grey polarity
                polarities.append(pol)
        if not (labels == 1).any() or not (labels == 0).any():
            continue
        feats = rc.pixel_features(rgb, gsd, st.rail_head_width_m)
        x, y = rc.sample_labels(feats, labels, st.training_samples, rng)
        hs, bs = rc.head_samples(rgb, labels, gsd, st.rail_head_width_m, st.training_samples // 8, rng)
        heads.append(hs)
        besides.append(bs)
        positives += int(np.sum(labels == 1))
        xs.append(x)
        ys.append(y)
        used += 1
        progress.advance()
    info: dict[str, Any] = {"training": "polygons" if training is not None else "bootstrap", "training_blocks": used, "bootstrap_pairs": pairs}
    if polarities:
        info["head_polarity"] = "bright" if sum(polarities) >= 0 else "dark"
    if not xs:
        return None, info
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    if len(y) > st.training_samples:
        take = rng.choice(len(y), st.training_samples, replace=False)
        x, y = x[take], y[take]
    if len(np.unique(y)) < 2:
        return None, info
    with threadpool_limits(1):
        clf = rc.train_classifier(x, y, st.classifier)
    axis = rc.head_axis(np.concatenate(heads), np.concatenate(besides))
    # Three quarters of the labelled heads are track, whatever the classifier's calibration.
    p_heads = rc.classify(clf, x[y == 1].reshape(-1, 1, x.shape[1]), np.ones((int(np.sum(y == 1)), 1), bool))
    threshold = min(int(255 * st.track_probability), int(np.percentile(p_heads, 25.0)) - 1) if p_heads.size else 127
    model = TrackModel(clf, axis, max(1, threshold))
    info["track_threshold"] = round(model.threshold / 255.0, 3)
    if axis is not None:
        info["head_axis_rgb"] = [round(float(v), 4) for v in axis]
    info["training_pixels"] = int(len(y))
    info["training_track_share"] = float(np.mean(y == 1))
    return model, info


def _to_world(transform: Any, xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pixel ``(x, y)`` (centre of pixel (0, 0) at 0, 0) to world coordinates."""
    a, b, c, d, e, f = transform.a, transform.b, transform.c, transform.d, transform.e, transform.f
    x = xy[:, 0] + 0.5
    y = xy[:, 1] + 0.5
    return np.stack([a * x + b * y + c, d * x + e * y + f], axis=1)


def _clip_to_core(piece: tc.RailPiece, blk: _Block) -> list[tc.RailPiece]:
    h = blk.halo
    x, y = piece.centre[:, 0], piece.centre[:, 1]
    inside = (x >= h - 0.5) & (x < h + blk.width - 0.5) & (y >= h - 0.5) & (y < h + blk.height - 0.5)
    out = []
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return out
    for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
        if run.size >= 2:
            out.append(tc.RailPiece(piece.centre[run], piece.left[run], piece.right[run]))
    return out


def _bright(st: DetectSettings) -> DetectSettings:
    """The settings for measuring on the heads' colour axis, on which a head is brighter than its surroundings."""
    return st if st.head_polarity == "bright" else st.model_copy(update={"head_polarity": "bright"})


def _block_pieces(
    blk: _Block, model: TrackModel, gsd_full: float, factor: int, st: DetectSettings, stats: _BlockStats | None = None,
) -> list[tc.RailPiece]:
    """Rail pieces (world coordinates) whose stations lie in the block's core."""
    rgb, valid = _downsample(blk.rgb, blk.valid, factor)
    if not valid.any():
        return []
    gsd = gsd_full * factor
    stats = stats if stats is not None else _BlockStats()
    segs: list[rc.Segment] = []
    for k, (edges, dil, grad) in enumerate(_chain_inputs(rgb, valid, model, gsd, st, stats)):
        if st.method == "paper":
            side = max(valid.shape) * gsd
            found = rc.all_window_segments(dil, edges, grad, gsd, st, side, 0.0, oriented=False, stats=stats.chain)
        else:
            found = rc.all_window_segments(dil, edges, grad, gsd, st, st.window_m, st.window_overlap, stats=stats.chain)
        # The colour axis adds the rails the plain grey missed, not a second copy of those it found.
        segs += found if k == 0 else rc.not_beside(found, segs, st.rail_head_width_m / gsd)
    # Chain-resolution pixels to full-resolution pixels.
    segs = [
        rc.Segment(
            ((s.p0[0] + 0.5) * factor - 0.5, (s.p0[1] + 0.5) * factor - 0.5),
            ((s.p1[0] + 0.5) * factor - 0.5, (s.p1[1] + 0.5) * factor - 0.5),
            s.votes, s.rho * factor, s.theta,
        )
        for s in segs
    ]
    pieces: list[tc.RailPiece] = []
    if st.method == "paper" or not st.subpixel:
        if st.method == "paper":
            pieces = [tc.straight_piece(s, gsd_full, st) for s in segs]
            stats.lines += len(segs)
        else:
            for line in tc.chain_segments(segs, gsd_full, st):
                stats.lines += 1
                pieces.append(tc.straight_piece(rc.Segment(tuple(line[0]), tuple(line[-1]), 0, 0.0, 0.0), gsd_full, st))
    else:
        # The heads are measured on the plain grey and, when training found one, along the heads' colour
        # axis (where they are brighter than what lies beside them by construction); the image on which a
        # rail measures at more stations is the one its head shows on.
        greys = [(cv2.GaussianBlur(rc.grey(blk.rgb).astype(np.float32), (0, 0), 0.6), st)]
        if model.head_axis is not None:
            greys.append((cv2.GaussianBlur(rc.project_grey(blk.rgb, model.head_axis), (0, 0), 0.6), _bright(st)))
        for line in tc.chain_segments(segs, gsd_full, st):
            stats.lines += 1
            found = [p for g, s in greys if (p := tc.refine_rail(g, blk.valid, line, gsd_full, s)) is not None]
            if found:
                # The plain grey's measure unless the colour axis measures the rail markedly longer.
                pieces.append(max(found, key=lambda p: len(p.centre) * (1.0 if p is found[0] else 0.8)))
    stats.pieces += len(pieces)
    out = []
    for p in pieces:
        for q in _clip_to_core(p, blk):
            world = tc.RailPiece(_to_world(blk.transform, q.centre), _to_world(blk.transform, q.left), _to_world(blk.transform, q.right))
            out.append(tc.orient_edges(world))
    return out


def _worker_count(st: DetectSettings, blocks: int) -> int:
    import os

    if st.workers == 1 or blocks < 3:
        return 1
    n = st.workers if st.workers > 0 else min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    return max(1, min(n, blocks))


def _parallel_pieces(
    reader: OrthoReader, cores: list[tuple[int, int, int, int]], halo: int, model: TrackModel, factor: int,
    st: DetectSettings, workers: int, progress: Progress, stats: _BlockStats,
) -> list[tc.RailPiece]:
    """Blocks in worker threads, each with its own reader (GDAL datasets are not shared between threads).

    Threads, not processes: OpenCV, NumPy and GDAL release the GIL in their
    heavy loops, memory stays one block per worker, and nothing is forked
    (forking a process that holds OpenCV and GDAL threads can deadlock).
    """
    import threading
    from concurrent.futures import ThreadPoolExecutor

    local = threading.local()
    reproject = st.reproject_crs if reader.info.reprojected_from else None
    opened: list[OrthoReader] = []
    lock = threading.Lock()

    def work(core: tuple[int, int, int, int]) -> tuple[list[tc.RailPiece], _BlockStats]:
        rd = getattr(local, "reader", None)
        if rd is None:
            rd = local.reader = OrthoReader(reader.path, reproject_to=reproject)
            with lock:
                opened.append(rd)
        blk = _read_block(rd, core, halo, _gap_px(st, rd.info.gsd_m))
        own = _BlockStats()
        return _block_pieces(blk, model, rd.info.gsd_m, factor, st, own), own

    pieces: list[tc.RailPiece] = []
    try:
        with ThreadPoolExecutor(workers) as pool:
            for result, own in pool.map(work, cores):
                pieces += result
                stats.add(own)
                progress.advance()
    finally:
        for rd in opened:
            rd.close()
    return pieces


# --------------------------------------------------------------------------- where rails were lost
def _step_counts(
    train: dict[str, Any], bs: _BlockStats, pieces: int, pairs: int, tracks: list[tc.Track], gsd_m: float
) -> dict[str, Any]:
    """What each step kept, in the chain's order (recorded in ``detect.json``)."""
    c = bs.chain
    return {
        "bootstrap_pairs": int(train.get("bootstrap_pairs", 0)),
        "track_share": round(bs.track_px / bs.valid_px, 5) if bs.valid_px else 0.0,
        "windows": c.windows,
        "canny_edge_px": c.edge_px,
        "hough_lines": c.hough_lines,
        "slope_lines": c.slope_lines,
        "thickness_lines": c.thickness_lines,
        "final_lines": c.final_lines,
        "segments": c.segments,
        "rail_lines": bs.lines,
        "pieces_measured": bs.pieces,
        "pieces": pieces,
        "pairs": pairs,
        "tracks": len(tracks),
        "track_length_m": round(float(sum(float(t.chainage_m[-1] - t.chainage_m[0]) for t in tracks)), 3),
    }


def _lost_step(steps: dict[str, Any], st: DetectSettings, gsd_m: float, factor: int) -> str | None:
    """The first step that kept (nearly) nothing, and the setting to try there; None when rails reached the end."""
    if steps["tracks"] and steps["track_length_m"] >= st.min_track_m * 5:
        return None
    if steps["track_share"] < 1e-4:
        return "classification: no pixel classed track; give --training polygons, or set detect.head_polarity"
    if steps["canny_edge_px"] == 0:
        return "Canny: no edges on the classified image; lower detect.canny_low / detect.canny_high"
    if steps["slope_lines"] == 0:
        return "Hough: no lines along the track; lower detect.hough_votes or widen detect.slope_tolerance_deg"
    if steps["thickness_lines"] == 0:
        t = st.rail_head_width_m / (gsd_m * factor)
        return (
            f"eq. 7 thickness: no line has a partner edge one head width ({t:.1f} px) away; check "
            "detect.rail_head_width_m, raise detect.thickness_tolerance_px or lower detect.partner_ratio"
        )
    if steps["segments"] == 0:
        return "final Hough: rail points too sparse for a segment; lower detect.min_segment_m or raise detect.max_gap_m"
    if steps["pieces_measured"] == 0:
        return (
            "sub-pixel profiles: no head of the expected width and contrast on the cross profiles; check "
            "detect.rail_head_width_m, lower detect.min_contrast, set detect.head_polarity, or detect.subpixel: false"
        )
    if steps["pairs"] == 0:
        return (
            "pairing: no two rails at gauge distance (head centres one detect.gauge_mm plus one "
            "detect.rail_head_width_m apart); check both, or raise detect.pair_tolerance_mm"
        )
    return f"tracks: the paired stretches are shorter than detect.min_track_m ({st.min_track_m:g} m)"


# --------------------------------------------------------------------------- detection
def detect_rails(
    reader: OrthoReader,
    settings: DetectSettings,
    line_speed_kph: float,
    training: Path | None = None,
    progress: Progress | None = None,
) -> DetectionResult:
    """Detect rails, tracks, gauge and defects in an open orthophoto.

    Parameters
    ----------
    reader
        The orthophoto.
    settings
        The ``detect`` section.
    line_speed_kph
        Line speed, selecting the tolerance row.
    training
        Training polygons (GeoPackage/GeoJSON with a ``class`` field), or None to bootstrap.
    progress
        Progress sink.

    Raises
    ------
    InputError
        An ortho too coarse for rail heads, or bad training polygons.
    """
    progress = progress or NullProgress()
    st = settings
    info = reader.info
    if info.gsd_m > st.max_gsd_m:
        raise InputError(
            f"{info.path}: ground sample distance {info.gsd_m * 100:.1f} cm is too coarse for rail heads "
            f"(detect.max_gsd_m = {st.max_gsd_m * 100:.1f} cm)",
            hint="use an ortho of 3 cm or finer",
        )
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    factor = 1 if st.method == "paper" else max(1, int(round(st.chain_gsd_m / info.gsd_m)))
    halo = 0 if st.method == "paper" else int(math.ceil((0.5 * st.window_m + 0.5) / info.gsd_m / factor)) * factor
    block = max(256, (st.block_px // factor) * factor)
    cores = list(reader.blocks(block, halo))
    polys = _training_polygons(training, info.crs) if training is not None else None
    cache: dict[tuple[int, int, int, int], _Block] = {}
    model, train_info = _train(reader, cores, st, factor, polys, progress, halo, cache)
    timings["train_s"] = time.perf_counter() - t0
    warnings: list[str] = []
    pieces: list[tc.RailPiece] = []
    bstats = _BlockStats()
    if model is None:
        what = (
            "the training polygons hold no labelled pixels: draw them over the ortho's data"
            if polys is not None
            else "bootstrap: no rail heads paired at gauge distance on the grey ortho; check detect.gauge_mm and "
            "detect.rail_head_width_m, set detect.head_polarity, or give --training polygons"
        )
        warnings.append(f"{info.path.name}: no track found ({what})")
    else:
        progress.start(len(cores), "finding rails")
        t1 = time.perf_counter()
        if st.head_polarity == "auto" and "head_polarity" in train_info:
            # The bootstrap's polarity (found on many rails, the foot's strips told apart) holds for every rail.
            st = st.model_copy(update={"head_polarity": train_info["head_polarity"]})
        workers = _worker_count(st, len(cores))
        if workers > 1:
            pieces = _parallel_pieces(reader, cores, halo, model, factor, st, workers, progress, bstats)
        else:
            for core in cores:
                blk = cache.pop(core, None) or _read_block(reader, core, halo, _gap_px(st, reader.info.gsd_m))
                pieces += _block_pieces(blk, model, info.gsd_m, factor, st, bstats)
                progress.advance()
        cache.clear()
        timings["blocks_s"] = time.perf_counter() - t1
        train_info["workers"] = workers
    t2 = time.perf_counter()
    if st.method != "paper":
        pieces = tc.link_pieces(pieces, st)
    pairs = tc.pair_rails(pieces, st)
    lost_pairs = len(pairs)
    tracks: list[tc.Track] = []
    used: set[int] = set()
    for i, j in pairs:
        trk = tc.track_geometry(pieces[i], pieces[j], st)
        if trk is not None and trk.chainage_m[-1] - trk.chainage_m[0] >= st.min_track_m - st.gauge_step_m:
            tracks.append(trk)
            used.update((i, j))
    unpaired = [p for k, p in enumerate(pieces) if k not in used]
    row = tc.tolerance_row(st.tolerances, line_speed_kph)
    devs, stats, defects = [], [], []
    for trk in tracks:
        dev = trk.gauge_mm - st.gauge_mm
        status = tc.gauge_status(dev, row)
        devs.append(dev)
        stats.append(status)
        defects.append(tc.defect_stretches(trk, dev, status, st.gauge_step_m))
    timings["tracks_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    steps = _step_counts(train_info, bstats, len(pieces), lost_pairs, tracks, info.gsd_m)
    if model is not None:
        lost = _lost_step(steps, st, info.gsd_m, factor)
        if not tracks:
            warnings.append(f"{info.path.name}: no track found ({lost})" if lost else f"{info.path.name}: no track found")
        elif lost and steps["track_length_m"] < st.min_track_m * 5:
            warnings.append(f"{info.path.name}: little track found ({steps['track_length_m']:.1f} m; {lost})")
    n_def = sum(len(d) for d in defects)
    if n_def:
        warnings.append(f"{n_def} gauge defect stretch(es) out of tolerance for {line_speed_kph:g} km/h")
    log.info(
        "%s: %d track(s), %d unpaired rail piece(s), %d defect stretch(es) in %.1f s",
        info.path.name, len(tracks), len(unpaired), n_def, timings["total_s"],
    )
    extra = dict(train_info)
    extra.update({"blocks": len(cores), "chain_factor": factor, "tolerance_row": row, "rail_pieces": len(pieces), "steps": steps})
    return DetectionResult(info.crs, info.gsd_m, tracks, unpaired, devs, stats, defects, warnings, timings, extra, model)


# --------------------------------------------------------------------------- outputs
def vectors_of(res: DetectionResult) -> sm.TrackVectors:
    """The detection as plain vector records (what ``rails.gpkg`` holds), track ids 0.. in result order."""
    out = sm.TrackVectors()
    tabs = []
    for k, trk in enumerate(res.tracks):
        out.rails += [sm.RailLine(trk.left.centre, k, "left"), sm.RailLine(trk.right.centre, k, "right")]
        out.centerlines.append(sm.CentreLine(trk.centerline, k))
        n = len(trk.chainage_m)
        tabs.append(sm.GaugeTable(
            np.asarray(trk.points, float).reshape(-1, 2), np.full(n, k, np.int64), np.asarray(trk.chainage_m, float),
            np.asarray(trk.gauge_mm, float), np.asarray(res.deviation_mm[k], float), np.asarray(res.status[k]).astype(object),
        ))
        out.defects += [sm.DefectLine(d.line, k, d.from_m, d.to_m, d.max_deviation_mm, d.status) for d in res.defects[k]]
    if tabs:
        out.gauge = sm.GaugeTable(*(np.concatenate([getattr(t, f) for t in tabs]) for f in ("xy", "track_id", "chainage_m", "gauge_mm", "deviation_mm", "status")))
    return out


# --------------------------------------------------------------------------- the debug panel


def _debug_centre(reader: OrthoReader, res: DetectionResult) -> NDArray[np.float64]:
    """Where to look: the middle of the first track, else of the first unpaired rail, else of the ortho's data."""
    if res.tracks:
        c = res.tracks[0].centerline
        return np.asarray(c[len(c) // 2], float)
    if res.unpaired:
        c = res.unpaired[0].centre
        return np.asarray(c[len(c) // 2], float)
    rgb, valid, scale = reader.read_overview(512)
    ys, xs = np.nonzero(valid)
    if xs.size == 0:
        xs, ys = np.array([valid.shape[1] / 2]), np.array([valid.shape[0] / 2])
    i = int(np.argmin(np.hypot(xs - xs.mean(), ys - ys.mean())))
    t = reader.info.transform
    col, row = (xs[i] + 0.5) * scale, (ys[i] + 0.5) * scale
    return np.array([t.a * col + t.b * row + t.c, t.d * col + t.e * row + t.f])


def debug_panel(
    reader: OrthoReader, res: DetectionResult, st: DetectSettings, centre: NDArray[np.float64] | None = None, tile_px: int = 360,
) -> bytes:
    """PNG bytes of one panel of every step of the chain on a window of the ortho (``--debug``).

    The window is ``st.window_m`` square (one Hough window) around ``centre``
    (world coordinates; default: the middle of the first track found, else
    of the first rail, else of the data).  Tiles: the ortho, the
    bootstrapped training labels, the classification (track probability),
    the grey image Canny runs on, Canny, the dilation, the Hough lines after
    the slope constraint, the lines passing eq. 7 with their rail points,
    and the final rails (detected pieces over the ortho).  Each is drawn at
    the resolution the chain works at.
    """
    info = reader.info
    factor = 1 if st.method == "paper" else max(1, int(round(st.chain_gsd_m / info.gsd_m)))
    gsd = info.gsd_m * factor
    centre = _debug_centre(reader, res) if centre is None else np.asarray(centre, float)
    inv = ~info.transform
    col = inv.a * centre[0] + inv.b * centre[1] + inv.c
    row = inv.d * centre[0] + inv.e * centre[1] + inv.f
    side = max(16, int(round(st.window_m / gsd))) * factor
    c0, r0 = int(round(col - side / 2)), int(round(row - side / 2))
    rgb_full, valid_full = reader.read(c0, r0, side, side)
    rgb_full, valid_full = rc.fill_small_gaps(rgb_full, valid_full, _gap_px(st, info.gsd_m))
    rgb, valid = _downsample(rgb_full, valid_full, factor)
    labels, _, _ = rc.bootstrap_labels(rgb, valid, gsd, st)
    trace: list[dict[str, Any]] = []
    if res.classifier is not None:
        im = _chain_images(rgb, valid, res.classifier, gsd, st)
        prob, blur, edges, dil = im["prob"], im["grey"], im["edges"], im["dilated"]
        rc.window_segments(dil, edges, rc.gradient(blur), gsd, st, oriented=st.method != "paper", trace=trace)
    else:
        prob = blur = np.zeros(valid.shape, np.uint8)
        edges = dil = np.zeros(valid.shape, bool)
    h, w = valid.shape
    scale = tile_px / max(h, w)

    def tile(img: NDArray[Any], title: str) -> NDArray[np.uint8]:
        im = img if img.ndim == 3 else cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2RGB)
        im = cv2.resize(im, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_NEAREST)
        out = np.full((tile_px + 22, tile_px, 3), 255, np.uint8)
        out[22 : 22 + im.shape[0], : im.shape[1]] = im
        cv2.putText(out, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        return out

    def draw_lines(base: NDArray[np.uint8], lines: NDArray[np.float64], colour: tuple[int, int, int]) -> None:
        for rho, th in np.asarray(lines, float).reshape(-1, 2):
            a, b = math.cos(th), math.sin(th)
            x0, y0 = rho * a * scale, rho * b * scale
            L = 2 * tile_px
            p0 = (int(round((x0 - L * b) * 16)), int(round((y0 + L * a) * 16)))
            p1 = (int(round((x0 + L * b) * 16)), int(round((y0 - L * a) * 16)))
            cv2.line(base, p0, p1, colour, 1, cv2.LINE_AA, shift=4)

    def big(img: NDArray[Any]) -> NDArray[np.uint8]:
        im = img if img.ndim == 3 else cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2RGB)
        return cv2.resize(im, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_NEAREST)

    lab = np.full((h, w, 3), 128, np.uint8)
    lab[labels == 0] = (30, 30, 30)
    lab[labels == 1] = (60, 220, 60)
    hough = big(dil.astype(np.uint8) * 110)
    eq7 = big(edges.astype(np.uint8) * 90)
    for rec in trace:
        draw_lines(hough, rec["lines"], (255, 60, 60))
        draw_lines(eq7, rec["thick"], (60, 160, 255))
        for x, y in rec["points"]:
            cv2.circle(eq7, (int((x + 0.5) * scale), int((y + 0.5) * scale)), max(1, int(scale / 2)), (255, 230, 0), -1)
    final = big(rgb)
    t = info.transform
    for k, trk in enumerate(res.tracks):
        for rail, colour in ((trk.left, (235, 40, 40)), (trk.right, (40, 90, 235))):
            xy = rail.centre
            cols = (inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c - c0) / factor - 0.5
            rows = (inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f - r0) / factor - 0.5
            pts = (np.stack([(cols + 0.5) * scale, (rows + 0.5) * scale], axis=1) * 16).round().astype(np.int32)
            cv2.polylines(final, [pts], False, colour, 1, cv2.LINE_AA, shift=4)
    for piece in res.unpaired:
        xy = piece.centre
        cols = (inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c - c0) / factor - 0.5
        rows = (inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f - r0) / factor - 0.5
        pts = (np.stack([(cols + 0.5) * scale, (rows + 0.5) * scale], axis=1) * 16).round().astype(np.int32)
        cv2.polylines(final, [pts], False, (250, 220, 0), 1, cv2.LINE_AA, shift=4)
    del t

    def framed(img: NDArray[np.uint8], title: str) -> NDArray[np.uint8]:
        out = np.full((tile_px + 22, tile_px, 3), 255, np.uint8)
        out[22 : 22 + img.shape[0], : img.shape[1]] = img
        cv2.putText(out, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        return out

    tiles = [
        tile(rgb, f"1 ortho ({gsd * 100:.1f} cm, {st.window_m:g} m)"),
        tile(lab, "2 training labels (bootstrap)" if res.info.get("training") != "polygons" else "2 bootstrap labels (polygons used)"),
        tile(prob, "3 classification: P(track)"),
        tile(blur, "4 grey (Canny input)"),
        tile(edges.astype(np.uint8) * 255, f"5 Canny ({st.canny_low}/{st.canny_high})"),
        tile(dil.astype(np.uint8) * 255, f"6 dilation ({st.dilate_px} px x{st.dilate_iterations})"),
        framed(hough, "7 Hough after slope constraint"),
        framed(eq7, "8 eq. 7: lines kept, rail points"),
        framed(final, "9 final rails (left red, right blue, unpaired yellow)"),
    ]
    rows_img = [np.hstack([*tiles[i : i + 3]]) for i in range(0, 9, 3)]
    panel = np.vstack(rows_img)
    ok, data = cv2.imencode(".png", cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV always encodes PNG
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def _summary(res: DetectionResult, settings: DetectSettings, line_speed_kph: float, source: Path) -> dict[str, Any]:
    gauges = np.concatenate(res.deviation_mm) if res.deviation_mm else np.zeros(0)
    return {
        "ortho": str(source),
        "crs": res.crs,
        "gsd_m": res.gsd_m,
        "method": settings.method,
        "line_speed_kph": line_speed_kph,
        "tracks": len(res.tracks),
        "track_length_m": round(float(sum(float(t.chainage_m[-1] - t.chainage_m[0]) for t in res.tracks)), 3),
        "unpaired_rails": len(res.unpaired),
        "gauge_points": int(gauges.size),
        "gauge_deviation_mean_mm": round(float(gauges.mean()), 2) if gauges.size else None,
        "gauge_deviation_max_abs_mm": round(float(np.abs(gauges).max()), 2) if gauges.size else None,
        "defects": sum(len(d) for d in res.defects),
        "timings_s": {k: round(v, 3) for k, v in res.timings.items()},
        "warnings": res.warnings,
        "details": res.info,
        "settings": settings.model_dump(mode="json"),
    }


def write_outputs(
    out_dir: Path, reader: OrthoReader, res: DetectionResult, settings: DetectSettings, line_speed_kph: float,
    debug: bool = False,
) -> list[Path]:
    """Write rails.gpkg, quicklook.png and detect.json (and with ``debug`` debug.png) into ``out_dir`` (each atomically)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    vec = vectors_of(res)
    gpkg = write_gpkg(out_dir / "rails.gpkg", rails_layers(vec), res.crs)
    png = write_bytes_atomic(out_dir / "quicklook.png", quicklook(reader, vec))
    js = write_json_atomic(out_dir / "detect.json", _summary(res, settings, line_speed_kph, reader.path))
    out = [gpkg, png, js]
    if debug:
        out.append(write_bytes_atomic(out_dir / "debug.png", debug_panel(reader, res, settings)))
    return out


def detect_file(
    ortho: Path,
    out_dir: Path,
    settings: Settings | None = None,
    *,
    overwrite: bool = False,
    reproject: str | None = None,
    training: Path | None = None,
    progress: Progress | None = None,
    debug: bool = False,
) -> StageResult:
    """``railsight detect --ortho ANY.tif -o OUT_DIR``: detection on any georeferenced orthophoto.

    With ``debug``, also ``debug.png``: every step of the chain on one
    window of the ortho (:func:`debug_panel`).

    Raises
    ------
    ParameterError
        ``out_dir`` exists and is not empty (without ``overwrite``).
    InputError
        A bad ortho (no CRS, degrees without ``reproject``, too coarse).
    """
    settings = settings or Settings()
    st = settings.detect
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:
        raise ParameterError(f"{out_dir}: exists and is not empty", hint="use --overwrite, or name another folder")
    if training is None and st.training is not None:
        training = Path(st.training)
    debug = debug or st.debug
    with OrthoReader(ortho, reproject_to=reproject or st.reproject_crs) as reader:
        res = detect_rails(reader, st, settings.project.line_speed_kph, training, progress)
        if out_dir.is_dir() and overwrite:
            outputs = write_outputs(out_dir, reader, res, st, settings.project.line_speed_kph, debug)
        else:
            with atomic_dir(out_dir) as tmp:
                written = write_outputs(tmp, reader, res, st, settings.project.line_speed_kph, debug)
            outputs = [out_dir / p.name for p in written]
    return StageResult(outputs, list(res.warnings), _brief(res))


def _brief(res: DetectionResult) -> dict[str, Any]:
    return {
        "tracks": len(res.tracks),
        "track_length_m": round(float(sum(float(t.chainage_m[-1] - t.chainage_m[0]) for t in res.tracks)), 2),
        "defects": sum(len(d) for d in res.defects),
        "seconds": round(res.timings.get("total_s", 0.0), 2),
    }


# --------------------------------------------------------------------------- the stage
def _ortho_path(project: Project) -> Path:
    return project.stage_dir("ortho") / "ortho.tif"


def _training_path(project: Project, settings: Settings) -> Path | None:
    return project.resolve(settings.detect.training) if settings.detect.training else None


def _inputs(project: Project, settings: Settings) -> list[Path]:
    # ortho/ortho.tif is fingerprinted through STAGE.after; the training polygons are external.
    path = _training_path(project, settings)
    return [path] if path is not None else []


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Detect rails and gauge on the project's orthophoto into ``detect/``.

    In a project mapped in chunks the pipeline joins the chunks' rails
    across the seams instead (:mod:`railsight.stages.merge.detect`).
    """
    ortho = _ortho_path(project)
    if not ortho.is_file():
        raise ProjectError(f"{ortho}: no orthophoto", hint=f"run 'railsight run {project.root} --until ortho' first")
    st = settings.detect
    out_dir = project.stage_dir(STAGE.folder)
    speed = settings.project.line_speed_kph
    with OrthoReader(ortho, reproject_to=st.reproject_crs) as reader:
        res = detect_rails(reader, st, speed, _training_path(project, settings), progress)
        outputs = write_outputs(out_dir, reader, res, st, speed, st.debug)
    return StageResult(outputs, list(res.warnings), _brief(res))


def _has_ortho(project: Project) -> bool:
    """An ortho already in place is used (whether or not the pipeline made it)."""
    return _ortho_path(project).is_file()


STAGE = Stage(
    name="detect",
    folder="detect",
    section="detect",
    # chunks: in a project mapped in chunks, the chunks' rails are joined.
    after=("ortho", "chunks"),
    reads=("ortho/ortho.tif", "chunks/summary.json", "chunks/cores.gpkg"),
    inputs=_inputs,
    run=run,
    # No orthophoto (no georeferenced model), nothing to detect in.
    needs=("ortho",),
    present=_has_ortho,
    needs_reason="no orthophoto ({reason})",
    merge=merge_hook("railsight.stages.merge.detect"),
)
