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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.config import DetectSettings, Settings
from railsight.core import rails as rc
from railsight.core import seams as sm
from railsight.core import track as tc
from railsight.core.track_params import (
    BootstrapParams,
    ChainParams,
    GaugeParams,
    HoughParams,
    PairParams,
    ProfileParams,
    TrackParams,
)
from railsight.core.track_vectors import track_vectors
from railsight.errors import InputError, ParameterError, ProjectError
from railsight.io.atomic import atomic_dir, write_bytes_atomic, write_json_atomic
from railsight.io.detect_panel import debug_panel
from railsight.io.geotiff import OrthoReader
from railsight.io.gpkg import read_polygons
from railsight.io.rails_gpkg import quicklook, write_rails_gpkg
from railsight.pipeline import NullProgress, Progress, Stage, StageResult, merge_hook
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["STAGE", "DetectionResult", "detect_file", "detect_rails", "run", "track_params", "vectors_of", "write_outputs"]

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


def track_params(st: DetectSettings) -> TrackParams:
    """The core's parameters of the chain and the track measures, from the ``detect`` settings (the one place they are built)."""
    hough = HoughParams(
        rail_head_width_m=st.rail_head_width_m, hough_votes=st.hough_votes, hough_theta_deg=st.hough_theta_deg,
        hough_max_lines=st.hough_max_lines, slope_tolerance_deg=st.slope_tolerance_deg, dilate_px=st.dilate_px,
        dilate_iterations=st.dilate_iterations, thickness_tolerance_px=st.thickness_tolerance_px,
        partner_ratio=st.partner_ratio, min_segment_m=st.min_segment_m, max_gap_m=st.max_gap_m,
    )
    return TrackParams(
        hough=hough,
        bootstrap=BootstrapParams(
            hough=hough, gauge_mm=st.gauge_mm, head_polarity=st.head_polarity, window_m=st.window_m,
            window_overlap=st.window_overlap, pair_tolerance_mm=st.pair_tolerance_mm,
        ),
        chain=ChainParams(
            link_gap_m=st.link_gap_m, slope_tolerance_deg=st.slope_tolerance_deg, station_step_m=st.station_step_m,
            min_segment_m=st.min_segment_m,
        ),
        profile=ProfileParams(
            rail_head_width_m=st.rail_head_width_m, station_step_m=st.station_step_m, head_polarity=st.head_polarity,
            min_contrast=st.min_contrast, extend_m=st.extend_m, max_gap_m=st.max_gap_m, smooth_m=st.smooth_m,
        ),
        pair=PairParams(
            gauge_mm=st.gauge_mm, rail_head_width_m=st.rail_head_width_m, pair_tolerance_mm=st.pair_tolerance_mm,
            station_step_m=st.station_step_m, min_track_m=st.min_track_m,
        ),
        gauge=GaugeParams(gauge_step_m=st.gauge_step_m, station_step_m=st.station_step_m),
    )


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
    reader: OrthoReader, blocks: list[tuple[int, int, int, int]], st: DetectSettings, params: TrackParams, factor: int,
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
        rgb, valid = rc.downsample_ortho(blk.rgb, blk.valid, factor)
        scanned += 1
        if training is not None:
            from rasterio.transform import Affine

            labels = rc.rasterize_training(training[0], training[1], blk.transform @ Affine.scale(factor), valid.shape)
            labels[~valid] = -1
            found = int((labels == 1).sum())
        else:
            labels, found, pol = rc.bootstrap_labels(rgb, valid, gsd, params.bootstrap)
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
    out: list[tc.RailPiece] = []
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return out
    for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
        if run.size >= 2:
            out.append(tc.RailPiece(piece.centre[run], piece.left[run], piece.right[run]))
    return out


def _bright(profile: ProfileParams) -> ProfileParams:
    """The parameters for measuring on the heads' colour axis, on which a head is brighter than its surroundings."""
    return profile if profile.head_polarity == "bright" else replace(profile, head_polarity="bright")


def _hat_greys(rgb: NDArray[np.uint8], gsd: float, profile: ProfileParams) -> list[tuple[NDArray[np.float32], ProfileParams]]:
    """The grey's white and black top-hats at the head's scale (as many as ``profile.head_polarity`` allows), each
    with the parameters measuring a bright head on it."""
    t_px = profile.rail_head_width_m / gsd
    g = np.asarray(cv2.GaussianBlur(rc.grey(rgb), (0, 0), 0.6), dtype=np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(round(1.1 * t_px)) + 1,) * 2)
    ops = {"auto": (cv2.MORPH_TOPHAT, cv2.MORPH_BLACKHAT), "bright": (cv2.MORPH_TOPHAT,), "dark": (cv2.MORPH_BLACKHAT,)}
    return [(np.asarray(cv2.morphologyEx(g, op, k), dtype=np.float32), _bright(profile)) for op in ops[profile.head_polarity]]


def _block_pieces(
    blk: _Block, model: TrackModel, gsd_full: float, factor: int, st: DetectSettings, params: TrackParams,
    stats: _BlockStats | None = None,
) -> list[tc.RailPiece]:
    """Rail pieces (world coordinates) whose stations lie in the block's core."""
    rgb, valid = rc.downsample_ortho(blk.rgb, blk.valid, factor)
    if not valid.any():
        return []
    gsd = gsd_full * factor
    stats = stats if stats is not None else _BlockStats()
    segs: list[rc.Segment] = []
    for k, (edges, dil, grad) in enumerate(_chain_inputs(rgb, valid, model, gsd, st, stats)):
        if st.method == "paper":
            side = max(valid.shape) * gsd
            found = rc.all_window_segments(dil, edges, grad, gsd, params.hough, side, 0.0, oriented=False, stats=stats.chain)
        else:
            found = rc.all_window_segments(dil, edges, grad, gsd, params.hough, st.window_m, st.window_overlap, stats=stats.chain)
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
            pieces = [tc.straight_piece(s, gsd_full, params.profile) for s in segs]
            stats.lines += len(segs)
        else:
            for line in tc.chain_segments(segs, gsd_full, params.chain):
                stats.lines += 1
                pieces.append(tc.straight_piece(rc.Segment(tuple(line[0]), tuple(line[-1]), 0, 0.0, 0.0), gsd_full, params.profile))
    else:
        # The heads are measured on the plain grey and, when training found one, along the heads' colour
        # axis (where they are brighter than what lies beside them by construction); the image on which a
        # rail measures at more stations is the one its head shows on.
        greys = [(np.asarray(cv2.GaussianBlur(rc.grey(blk.rgb).astype(np.float32), (0, 0), 0.6), dtype=np.float32), params.profile)]
        if model.head_axis is not None:
            greys.append((np.asarray(cv2.GaussianBlur(rc.project_grey(blk.rgb, model.head_axis), (0, 0), 0.6), dtype=np.float32), _bright(params.profile)))
        hats: list[tuple[NDArray[np.float32], ProfileParams]] | None = None
        for line in tc.chain_segments(segs, gsd_full, params.chain):
            stats.lines += 1
            measured = [p for g, s in greys if (p := tc.refine_rail(g, blk.valid, line, gsd_full, s)) is not None]
            stations = float(np.sum(np.hypot(*np.diff(line, axis=0).T))) * gsd_full / st.station_step_m
            if max((len(p.centre) for p in measured), default=0) < 0.5 * stations:
                # Neither shows a head of the expected width above what lies beside it at half the
                # stations or more: a head between the dark lines of its web or shadow with brighter
                # ground beyond (matrix scene 8), where the profiles' background falls on the ground.
                # The top-hat at the head's scale keeps the head and flattens what is wider, so the head
                # stands on what flanks it.
                hats = _hat_greys(blk.rgb, gsd_full, params.profile) if hats is None else hats
                measured += [p for g, s in hats if (p := tc.refine_rail(g, blk.valid, line, gsd_full, s)) is not None]
            if measured:
                # The plain grey's measure unless the colour axis measures the rail markedly longer.
                pieces.append(max(measured, key=lambda p: len(p.centre) * (1.0 if p is measured[0] else 0.8)))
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
    st: DetectSettings, params: TrackParams, workers: int, progress: Progress, stats: _BlockStats,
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
        return _block_pieces(blk, model, rd.info.gsd_m, factor, st, params, own), own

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
    _check_gsd(info, st)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    params = track_params(st)
    layout = _layout(st, info.gsd_m)
    cores = list(reader.blocks(layout.block, layout.halo))
    polys = _training_polygons(training, info.crs) if training is not None else None
    cache: dict[tuple[int, int, int, int], _Block] = {}
    model, train_info = _train(reader, cores, st, params, layout.factor, polys, progress, layout.halo, cache)
    timings["train_s"] = time.perf_counter() - t0
    warnings: list[str] = []
    pieces: list[tc.RailPiece] = []
    bstats = _BlockStats()
    if model is None:
        warnings.append(f"{info.path.name}: no track found ({_untrained(polys is not None)})")
    else:
        t1 = time.perf_counter()
        pieces = _find_pieces(reader, cores, cache, layout, model, st, params, train_info, progress, bstats)
        timings["blocks_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    row = tc.tolerance_row(st.tolerances, line_speed_kph)
    found = tc.assemble_tracks(pieces, params, row, link=st.method != "paper")
    timings["tracks_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    steps = _step_counts(train_info, bstats, len(found.pieces), found.pairs, found.tracks, info.gsd_m)
    if model is not None:
        warnings += _lost_warnings(info.path.name, steps, st, info.gsd_m, layout.factor, found.tracks)
    n_def = sum(len(d) for d in found.defects)
    if n_def:
        warnings.append(f"{n_def} gauge defect stretch(es) out of tolerance for {line_speed_kph:g} km/h")
    log.info(
        "%s: %d track(s), %d unpaired rail piece(s), %d defect stretch(es) in %.1f s",
        info.path.name, len(found.tracks), len(found.unpaired), n_def, timings["total_s"],
    )
    extra = dict(train_info)
    extra.update({"blocks": len(cores), "chain_factor": layout.factor, "tolerance_row": row, "rail_pieces": len(found.pieces), "steps": steps})
    return DetectionResult(
        info.crs, info.gsd_m, found.tracks, found.unpaired, found.deviation_mm, found.status, found.defects, warnings, timings, extra,
        model,
    )


@dataclass(frozen=True)
class _Layout:
    """How the ortho is cut: the chain's resolution factor, the block side and its halo (full-resolution pixels)."""

    factor: int
    block: int
    halo: int


def _layout(st: DetectSettings, gsd_m: float) -> _Layout:
    """The paper's chain runs at full resolution on whole blocks; railsight's at ``chain_gsd_m`` with a halo of one window."""
    factor = 1 if st.method == "paper" else max(1, int(round(st.chain_gsd_m / gsd_m)))
    halo = 0 if st.method == "paper" else int(math.ceil((0.5 * st.window_m + 0.5) / gsd_m / factor)) * factor
    return _Layout(factor, max(256, (st.block_px // factor) * factor), halo)


def _check_gsd(info: Any, st: DetectSettings) -> None:
    """Refuse an ortho too coarse for rail heads."""
    if info.gsd_m > st.max_gsd_m:
        raise InputError(
            f"{info.path}: ground sample distance {info.gsd_m * 100:.1f} cm is too coarse for rail heads "
            f"(detect.max_gsd_m = {st.max_gsd_m * 100:.1f} cm)",
            hint="use an ortho of 3 cm or finer",
        )


def _untrained(polygons: bool) -> str:
    """Why no classifier was trained: the polygons held no pixel, or the bootstrap paired no heads."""
    if polygons:
        return "the training polygons hold no labelled pixels: draw them over the ortho's data"
    return (
        "bootstrap: no rail heads paired at gauge distance on the grey ortho; check detect.gauge_mm and "
        "detect.rail_head_width_m, set detect.head_polarity, or give --training polygons"
    )


def _find_pieces(
    reader: OrthoReader, cores: list[tuple[int, int, int, int]], cache: dict[tuple[int, int, int, int], _Block],
    layout: _Layout, model: TrackModel, st: DetectSettings, params: TrackParams, train_info: dict[str, Any],
    progress: Progress, bstats: _BlockStats,
) -> list[tc.RailPiece]:
    """The rail pieces of every block (world coordinates), in worker threads when there are enough blocks.

    The blocks training read come from ``cache`` (emptied); ``train_info`` records the workers.
    """
    progress.start(len(cores), "finding rails")
    if st.head_polarity == "auto" and "head_polarity" in train_info:
        # The bootstrap's polarity (found on many rails, the foot's strips told apart) holds for every rail.
        params = params.with_head_polarity(train_info["head_polarity"])
    workers = _worker_count(st, len(cores))
    pieces: list[tc.RailPiece] = []
    if workers > 1:
        pieces = _parallel_pieces(reader, cores, layout.halo, model, layout.factor, st, params, workers, progress, bstats)
    else:
        for core in cores:
            blk = cache.pop(core, None) or _read_block(reader, core, layout.halo, _gap_px(st, reader.info.gsd_m))
            pieces += _block_pieces(blk, model, reader.info.gsd_m, layout.factor, st, params, bstats)
            progress.advance()
    cache.clear()
    train_info["workers"] = workers
    return pieces


def _lost_warnings(
    name: str, steps: dict[str, Any], st: DetectSettings, gsd_m: float, factor: int, tracks: list[tc.Track]
) -> list[str]:
    """No track, or little: where the rails were lost, and what to try (see :func:`_lost_step`)."""
    lost = _lost_step(steps, st, gsd_m, factor)
    if not tracks:
        return [f"{name}: no track found ({lost})" if lost else f"{name}: no track found"]
    if lost and steps["track_length_m"] < st.min_track_m * 5:
        return [f"{name}: little track found ({steps['track_length_m']:.1f} m; {lost})"]
    return []


# --------------------------------------------------------------------------- outputs
def vectors_of(res: DetectionResult) -> sm.TrackVectors:
    """The detection as plain vector records (what ``rails.gpkg`` holds), track ids 0.. in result order."""
    return track_vectors(res.tracks, res.deviation_mm, res.status, res.defects)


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
    gpkg = write_rails_gpkg(out_dir / "rails.gpkg", vec, res.crs)
    png = write_bytes_atomic(out_dir / "quicklook.png", quicklook(reader, vec))
    js = write_json_atomic(out_dir / "detect.json", _summary(res, settings, line_speed_kph, reader.path))
    out = [gpkg, png, js]
    if debug:
        out.append(write_bytes_atomic(out_dir / "debug.png", debug_panel(reader, res, settings, track_params(settings))))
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
    window of the ortho (:func:`railsight.io.detect_panel.debug_panel`).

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
