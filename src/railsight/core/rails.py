"""The paper's rail-detection chain on orthophoto pixels, as pure functions.

Section 2.4 of the paper: supervised classification into track / non-track,
grey scale, Canny, morphological dilation, the Hough transform in (ρ, θ), a
slope constraint and the rail-head thickness constraint through the normal
distance of eq. 7, and Hough again for the final lines.  Here each step is a
function on arrays (pixel coordinates, ``x`` right, ``y`` down) so it can be
tested alone and configured from the small parameter classes of
:mod:`railsight.core.track_params`:

* :func:`pixel_features`, :func:`bootstrap_labels`, :func:`rasterize_training`,
  :func:`train_classifier`, :func:`classify` — the scikit-learn pixel
  classifier on colour and texture features; without training polygons its
  labels are bootstrapped from the geometric prior that rails come in
  parallel pairs at gauge distance;
* :func:`edge_image` — Canny and dilation of the classified grey image;
* :func:`hough_lines`, :func:`slope_constraint`, :func:`normal_distance`
  (eq. 7), :func:`thickness_constraint`, :func:`final_lines` — per window;
* :func:`window_segments` — the whole per-window chain, returning rail-head
  centre-line segments.

A rail head seen from above is a bright band of width ``t``: its two edges
are parallel Hough lines ``t`` apart.  The thickness constraint keeps a line
only when enough edge pixels lie at normal distance ``t`` from it (eq. 7) and
turns both edges' pixels into "rail points" on the head's centre line; the
second Hough transform on those points gives the final rail lines.  A single
edge (the side of a cable trough, a sleeper end, a field boundary) has no
partner at ``t`` and is rejected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from railsight.core.track_params import BootstrapParams, HoughParams

FloatArray = NDArray[np.float64]
U8 = NDArray[np.uint8]

#: Names of the classifier's features, in the order of :func:`pixel_features`.
FEATURE_NAMES = ("red", "green", "blue", "grey", "top_hat", "black_hat", "local_std", "gradient")


@dataclass(frozen=True)
class Segment:
    """A rail-head centre-line segment found in a window (pixel coordinates of the image).

    Attributes
    ----------
    p0, p1
        End points ``(x, y)``.
    votes
        Rail points supporting it.
    rho, theta
        The final Hough line in image coordinates (``x cos θ + y sin θ = ρ``).
    """

    p0: tuple[float, float]
    p1: tuple[float, float]
    votes: int
    rho: float
    theta: float

    @property
    def length(self) -> float:
        """Length in pixels."""
        return math.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1])


@dataclass
class ChainStats:
    """What each step of the per-window chain kept, summed over windows (to say where rails were lost).

    Attributes
    ----------
    windows
        Windows with enough edge pixels to hold a rail.
    edge_px
        Canny edge pixels in them.
    hough_lines
        Hough lines found.
    slope_lines
        Lines left after the slope constraint.
    thickness_lines
        Lines left after the thickness constraint of eq. 7.
    final_lines
        Lines of the second Hough transform on the rail points.
    segments
        Supported segments kept (at least ``min_segment_m``).
    """

    windows: int = 0
    edge_px: int = 0
    hough_lines: int = 0
    slope_lines: int = 0
    thickness_lines: int = 0
    final_lines: int = 0
    segments: int = 0

    def add(self, other: ChainStats) -> None:
        """Add another's counts to these."""
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(other, k))


# --------------------------------------------------------------------------- classification
def grey(rgb: U8) -> U8:
    """Grey scale of an RGB image (ITU-R BT.601 weights, as OpenCV)."""
    return np.asarray(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY), dtype=np.uint8)


def _odd(n: float) -> int:
    k = max(3, int(round(n)))
    return k if k % 2 else k + 1


def pixel_features(rgb: U8, gsd_m: float, head_width_m: float) -> NDArray[np.float32]:
    """Colour and texture features per pixel, ``(H, W, F)`` float32 scaled to about 0..1.

    Colour: R, G, B and grey.  Texture at the rail-head scale: the white and
    black top-hat (grey minus its opening / closing by a disc twice the head
    width: thin bright or dark lines), the local standard deviation (rough
    ballast vs smooth steel and concrete) and the gradient magnitude.
    """
    img = np.ascontiguousarray(rgb)
    g = grey(img)
    t_px = head_width_m / gsd_m
    k = np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(2.2 * t_px),) * 2), dtype=np.uint8)
    top = cv2.morphologyEx(g, cv2.MORPH_TOPHAT, k)
    black = cv2.morphologyEx(g, cv2.MORPH_BLACKHAT, k)
    gf = g.astype(np.float32)
    box = _odd(t_px)
    mean = cv2.blur(gf, (box, box))
    sq = cv2.blur(gf * gf, (box, box))
    std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    gx = cv2.Sobel(gf, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gf, cv2.CV_32F, 0, 1, ksize=3)
    grad = np.sqrt(gx * gx + gy * gy) * np.float32(1.0 / 8.0)
    feats = np.empty((*g.shape, len(FEATURE_NAMES)), np.float32)
    feats[..., :3] = img
    feats[..., 3] = gf
    feats[..., 4] = top
    feats[..., 5] = black
    feats[..., 6] = std
    feats[..., 7] = grad
    feats *= np.float32(1.0 / 255.0)
    return feats


def draw_segments(shape: tuple[int, int], segments: list[Segment], width_px: float, value: int = 255) -> U8:
    """Rasterise segments as bands ``width_px`` wide (uint8 mask)."""
    out = np.zeros(shape, np.uint8)
    thick = max(1, int(round(width_px)))
    for s in segments:
        p0 = (int(round(s.p0[0] * 16)), int(round(s.p0[1] * 16)))
        p1 = (int(round(s.p1[0] * 16)), int(round(s.p1[1] * 16)))
        cv2.line(out, p0, p1, value, thick, cv2.LINE_8, shift=4)
    return out


def gauge_pairs(segments: list[Segment], gauge_px: float, tolerance_px: float, max_angle_deg: float = 1.5) -> list[int]:
    """Indices of segments that have a parallel partner at head-centre distance ``gauge_px`` (± tolerance).

    The geometric prior of a track: its two rails are parallel, one gauge
    plus one head width apart (centre to centre).
    """
    keep: set[int] = set()
    for i, a in enumerate(segments):
        ma = 0.5 * np.add(a.p0, a.p1)
        for j in range(i + 1, len(segments)):
            b = segments[j]
            dth = abs(((a.theta - b.theta) + math.pi / 2) % math.pi - math.pi / 2)
            if math.degrees(dth) > max_angle_deg:
                continue
            mb = 0.5 * np.add(b.p0, b.p1)
            # Normal distance of b's midpoint from a's line (eq. 7 with a's normal).
            dist = abs(normal_distance(a.rho, a.theta, np.array([mb[0]]), np.array([mb[1]]))[0])
            along = abs(float(np.dot(mb - ma, (-math.sin(a.theta), math.cos(a.theta)))))
            if abs(dist - gauge_px) <= tolerance_px and along <= 0.5 * (a.length + b.length):
                keep.update((i, j))
    return sorted(keep)


def _lateral(a: Segment, b: Segment) -> float | None:
    """Signed normal distance of ``b``'s midpoint from ``a``'s line when they are parallel and side by side, else None."""
    if math.degrees(float(_angle_diff(a.theta, b.theta))) > 1.5:
        return None
    ma, mb = 0.5 * np.add(a.p0, a.p1), 0.5 * np.add(b.p0, b.p1)
    if abs(float(np.dot(mb - ma, (-math.sin(a.theta), math.cos(a.theta))))) > 0.5 * (a.length + b.length):
        return None
    return float(normal_distance(a.rho, a.theta, np.array([mb[0]]), np.array([mb[1]]))[0])


def not_beside(new: list[Segment], old: list[Segment], near_px: float) -> list[Segment]:
    """The segments of ``new`` that no segment of ``old`` lies beside (parallel, overlapping, within ``near_px``)."""
    return [a for a in new if not any((d := _lateral(b, a)) is not None and abs(d) <= near_px for b in old)]


def _distinct(segs: list[Segment], near_px: float) -> int:
    """Segments counted once per rail: those side by side within ``near_px`` of one another are one."""
    groups = list(range(len(segs)))
    for i in range(len(segs)):
        for j in range(i):
            d = _lateral(segs[j], segs[i])
            if d is not None and abs(d) <= near_px:
                groups[i] = groups[j]
                break
    return len(set(groups))


def _flanked(inner: list[Segment], outer: list[Segment], near_px: float) -> int:
    """How many of ``inner`` have a segment of ``outer`` beside them on both sides within ``near_px``.

    A polished head between the darker strips of the rail foot shows as a
    bright line flanked by two dark ones: the flanked line is the head.
    """
    n = 0
    for a in inner:
        ds = [d for b in outer if (d := _lateral(a, b)) is not None and 0.5 <= abs(d) <= near_px]
        n += int(any(d > 0 for d in ds) and any(d < 0 for d in ds))
    return n


def bootstrap_labels(
    rgb: U8, valid: NDArray[np.bool_], gsd_m: float, settings: BootstrapParams
) -> tuple[NDArray[np.int8], int, int]:
    """Training labels from the geometric prior: rails come in parallel pairs at gauge distance.

    The chain runs on the plain grey image (no classifier yet), once on its
    thin bright lines (white top-hat at the head scale) and once on its thin
    dark lines (black top-hat): a polished head is brighter than the ballast,
    a rusty one is often darker, and neither the sleepers nor any no-data
    band beside the heads are assumed.  The polarity whose heads pair at
    gauge distance more often wins (``settings.head_polarity`` can fix it);
    its paired heads are labelled track (1), their edges (±1.5 px) unknown
    (-1) and all else non-track (0).  When hardly any heads pair on the grey
    (auto polarity), the colour channels a* and b* of CIE Lab are tried the
    same way: a rusty head between its dark shadow and lighter ballast is no
    thin line in grey, but one in colour.

    Returns
    -------
    labels
        ``(H, W)`` int8.
    pairs
        Number of paired rail segments found (0: no track seen).
    polarity
        +1: the heads are bright lines, -1: dark lines, 0: none found, or found on a colour channel.
    """
    t_px = settings.hough.rail_head_width_m / gsd_m
    g = grey(rgb)
    g = np.where(valid, g, np.uint8(int(np.median(g[valid])) if valid.any() else 0))
    k = np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(2.2 * t_px),) * 2), dtype=np.uint8)
    inner = valid_interior(valid)
    gauge_px = (settings.gauge_mm / 1000.0 + settings.hough.rail_head_width_m) / gsd_m
    want = {"auto": (1, -1), "bright": (1,), "dark": (-1,)}[settings.head_polarity]
    found = _bootstrap_lines(g, valid, inner, k, gsd_m, gauge_px, settings, want)
    score = {p: len(ix) for p, (_, ix) in found.items()}
    # Fewer than 4 paired segments that are lines (two windows' worth of both rails): hardly any heads in
    # grey.  The top-hat also answers beside a step (the rim of a rail's shadow on the ballast), and two
    # rails' shadows pair at gauge as well as their heads do (matrix scene 7: rust heads between their
    # shadows and lighter ballast, whose grey pairs were all shadow rims).
    lines = {p: sum(_is_line(g, valid, segs[i], t_px, p) for i in ix) for p, (segs, ix) in found.items()}
    if settings.head_polarity == "auto" and max(lines.values(), default=0) < 4:
        # A head may differ from what lies beside it in colour more than in brightness (a rusty head
        # between its shadow and the ballast): Lab's two colour channels, both polarities, then.  Tried
        # only as a fallback: on the real viaduct view colour labels won (below) and brought 28 m of false
        # rails.  Counts of pairs do not compare across channels (colour pairs feet and fastenings as
        # well), so the labels whose heads stand out more from what lies beside them (Fisher's criterion
        # in RGB) win.
        lab = np.asarray(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2LAB), dtype=np.uint8)
        for ch in (1, 2):
            c = np.where(valid, lab[..., ch], np.uint8(int(np.median(lab[..., ch][valid])) if valid.any() else 128))
            for segs_q, idx_q in _bootstrap_lines(c, valid, inner, k, gsd_m, gauge_px, settings, (1, -1)).values():
                if len(idx_q) > max(score.values(), default=0):
                    found[0], score[0] = (segs_q, idx_q), len(idx_q)
        if 0 in found:
            colour = _bootstrap_finish({0: found[0]}, valid, t_px)
            found.pop(0)
            plain = _bootstrap_finish(found, valid, t_px)
            if _separation_score(rgb, colour[0], gsd_m, settings) > _separation_score(rgb, plain[0], gsd_m, settings):
                return colour[0], colour[1], _grey_polarity(g, colour[0], t_px)
            return plain
    return _bootstrap_finish(found, valid, t_px)


def _is_line(g: U8, valid: NDArray[np.bool_], sg: Segment, t_px: float, polarity: int) -> bool:
    """Whether segment ``sg`` lies on a line of ``polarity`` in ``g``, not on an edge.

    Along the segment the median grey of its centre line is compared with
    that of the ground two and a half head widths to either side: a head
    differs from both sides the same way, beyond the scatter along the
    segment, where an edge (the rim of a rail's shadow on the ballast)
    differs from one side only.  A side mostly without data tells nothing.
    """
    h, w = g.shape
    n = max(2, int(sg.length))
    tt = np.linspace(0.0, 1.0, n)
    x = sg.p0[0] + tt * (sg.p1[0] - sg.p0[0])
    y = sg.p0[1] + tt * (sg.p1[1] - sg.p0[1])
    ln = max(sg.length, 1e-9)
    nx, ny = -(sg.p1[1] - sg.p0[1]) / ln, (sg.p1[0] - sg.p0[0]) / ln
    vals: list[NDArray[np.uint8]] = []
    # Beside: two and a half head widths out, past a rail foot (150 mm wide, as rusty as a rusty head).
    for off in (0.0, -2.5 * t_px, 2.5 * t_px):
        xi = np.clip(np.round(x + off * nx).astype(int), 0, w - 1)
        yi = np.clip(np.round(y + off * ny).astype(int), 0, h - 1)
        ok = valid[yi, xi]
        vals.append(g[yi, xi][ok] if ok.mean() >= 0.5 else g[:0, 0])
    head, sides = vals[0].astype(np.float64), [v.astype(np.float64) for v in vals[1:] if v.size >= 2]
    if head.size < 2 or not sides:
        return True
    # Differing from a side: the medians apart by more than twice their standard error.
    return all(
        polarity * (float(np.median(head)) - float(np.median(v)))
        > 2.0 * 1.2533 * math.sqrt(float(head.var()) / head.size + float(v.var()) / v.size)
        for v in sides
    )


def _separation_score(rgb: U8, labels: NDArray[np.int8], gsd_m: float, settings: BootstrapParams) -> float:
    """Fisher's criterion of labelled heads against what lies beside them, along :func:`head_axis` (0: none)."""
    hs, bs = head_samples(rgb, labels, gsd_m, settings.hough.rail_head_width_m, 4000, np.random.default_rng(0))
    axis = head_axis(hs, bs)
    if axis is None:
        return 0.0
    a, b = hs @ axis, bs @ axis
    return float((a.mean() - b.mean()) ** 2 / (a.var() + b.var() + 1e-9))


def _grey_polarity(g: U8, labels: NDArray[np.int8], t_px: float) -> int:
    """Whether the labelled heads are brighter (+1) or darker (-1) in grey than what lies within two head widths
    beside them; 0 when the difference is under half the spread there (a head between its shadow and lighter ballast)."""
    head = labels == 1
    if not head.any():
        return 0
    r = max(1, int(math.ceil(2.0 * t_px)))
    ring = cv2.dilate(head.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)).astype(bool)
    ring &= labels == 0
    if not ring.any():
        return 0
    d = float(g[head].mean()) - float(g[ring].mean())
    return int(np.sign(d)) if abs(d) >= 0.5 * float(g[ring].std()) else 0


def _bootstrap_lines(
    g: U8, valid: NDArray[np.bool_], inner: NDArray[np.bool_], k: NDArray[np.uint8], gsd_m: float, gauge_px: float,
    settings: BootstrapParams, polarities: tuple[int, ...],
) -> dict[int, tuple[list[Segment], list[int]]]:
    """The bootstrap's chain on one channel: per polarity, the segments of thin lines and the indices of those paired at gauge."""
    found: dict[int, tuple[list[Segment], list[int]]] = {}
    for pol in polarities:
        # Thin lines of this polarity only: rails stand out, sleepers and fields (wider) do not.
        hat = np.asarray(cv2.morphologyEx(g, cv2.MORPH_TOPHAT if pol > 0 else cv2.MORPH_BLACKHAT, k), dtype=np.uint8)
        hat = np.asarray(cv2.normalize(hat, None, 0, 255, cv2.NORM_MINMAX), dtype=np.uint8) if hat.max() > 0 else hat
        edges, dil = edge_image(hat, 60, 150, settings.hough.dilate_px, settings.hough.dilate_iterations)
        edges &= inner
        dil &= inner
        # Overlapping windows here (a one-off on a few blocks): a pair cut by a window border is still seen whole.
        # The hat image is bright on the heads whatever their polarity in the ortho.
        segs = all_window_segments(
            dil, edges, gradient(hat), gsd_m, settings.hough, settings.window_m, max(0.5, settings.window_overlap), polarity=1
        )
        segs = [sg for sg in segs if sg.length >= 0.5 * settings.window_m / gsd_m]
        idx = gauge_pairs(segs, gauge_px, max(2.0, settings.pair_tolerance_mm / 1000.0 / gsd_m))
        found[pol] = (segs, idx)
    return found


def _bootstrap_finish(
    found: dict[int, tuple[list[Segment], list[int]]], valid: NDArray[np.bool_], t_px: float
) -> tuple[NDArray[np.int8], int, int]:
    """The labels of the winning polarity's paired heads (see :func:`bootstrap_labels`)."""
    # The polarity with more paired rails wins, each rail counted once (a bright
    # head's two darker foot strips are not two rails); on a tie, the one whose
    # lines are flanked by the other's (the head between the foot's strips).
    near = 2.5 * t_px
    score = {p: len(ix) for p, (_, ix) in found.items()}
    pol = max(score, key=lambda p: (score[p], p)) if score else 0
    if len(score) == 2 and min(score.values()) > 0:
        a = [found[1][0][i] for i in found[1][1]]
        b = [found[-1][0][i] for i in found[-1][1]]
        fa, fb = _flanked(a, b, near), _flanked(b, a, near)
        if max(fa, fb) >= 0.25 * len(a if fa >= fb else b):
            pol = 1 if fa >= fb else -1
    segs, idx = found.get(pol, ([], []))
    labels = np.where(valid, 0, -1).astype(np.int8)
    if not idx:
        return labels, 0, 0
    paired = [segs[i] for i in idx]
    # Only the head's edges are unsure: what lies right beside a head (the rail
    # foot, a rusty side, a sleeper) is labelled non-track, so that the class
    # image shows the head t wide whatever surrounds it, as eq. 7 needs.
    unsure = draw_segments(valid.shape, paired, t_px + 3.0)
    head = draw_segments(valid.shape, paired, max(1.0, t_px - 2.0))
    labels[unsure > 0] = -1
    labels[(head > 0) & valid] = 1
    return labels, len(idx), pol


def rasterize_training(
    polygons: list[Any], classes: list[int], transform: Any, shape: tuple[int, int]
) -> NDArray[np.int8]:
    """Labels from training polygons: 1 track, 0 non-track, -1 outside every polygon.

    Parameters
    ----------
    polygons
        Shapely polygons in the raster's CRS.
    classes
        1 (track) or 0 (non-track) per polygon.
    transform
        Affine transform of the raster window.
    shape
        ``(H, W)`` of the window.
    """
    from rasterio.features import rasterize

    if not polygons:
        return np.full(shape, -1, np.int8)
    # Non-track first, so that track polygons drawn over them win.
    order = sorted(range(len(polygons)), key=lambda i: classes[i])
    shapes = [(polygons[i], int(classes[i])) for i in order]
    return rasterize(shapes, out_shape=shape, transform=transform, fill=-1, dtype="int16").astype(np.int8)


def sample_labels(
    features: NDArray[np.float32], labels: NDArray[np.int8], max_samples: int, rng: np.random.Generator
) -> tuple[NDArray[np.float32], NDArray[np.int8]]:
    """A balanced random sample (at most a quarter track pixels... three quarters non-track) of labelled pixels."""
    pos = np.flatnonzero(labels.ravel() == 1)
    neg = np.flatnonzero(labels.ravel() == 0)
    n_pos = min(pos.size, max_samples // 4)
    n_neg = min(neg.size, max_samples - n_pos)
    take = np.concatenate([rng.choice(pos, n_pos, replace=False), rng.choice(neg, n_neg, replace=False)])
    flat = features.reshape(-1, features.shape[-1])
    return flat[take], labels.ravel()[take]


def train_classifier(x: NDArray[np.float32], y: NDArray[np.int8], kind: str = "logistic", seed: int = 0) -> Any:
    """Fit a scikit-learn track / non-track pixel classifier.

    Parameters
    ----------
    x, y
        Feature rows and labels (1 track, 0 non-track).
    kind
        ``"logistic"`` (logistic regression on standardised features) or
        ``"forest"`` (random forest).
    """
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if kind == "forest":
        model = RandomForestClassifier(n_estimators=24, max_depth=12, min_samples_leaf=5, n_jobs=1, random_state=seed)
    else:
        model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=300, C=1.0))
    model.fit(x, y)
    return model


def _linear_weights(model: Any) -> tuple[NDArray[np.float32], np.float32] | None:
    """``(w, b)`` with ``logit = x @ w + b`` for a StandardScaler + LogisticRegression pipeline, else None."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    if not isinstance(model, Pipeline) or len(model.steps) != 2:
        return None
    scaler, lr = model.steps[0][1], model.steps[1][1]
    if not isinstance(scaler, StandardScaler) or not isinstance(lr, LogisticRegression) or lr.coef_.shape[0] != 1:
        return None
    scale = np.where(scaler.scale_ > 0, scaler.scale_, 1.0)
    w = lr.coef_[0] / scale
    b = float(lr.intercept_[0]) - float(np.sum(w * scaler.mean_))
    return w.astype(np.float32), np.float32(b)


def classify(model: Any, features: NDArray[np.float32], valid: NDArray[np.bool_], chunk: int = 1 << 18) -> U8:
    """Track probability per pixel as a grey image (0..255; invalid pixels 0).

    A standardised logistic regression is evaluated directly (scaler folded
    into the weights, float32): the same probabilities as ``predict_proba``
    at a fraction of the cost on millions of pixels.
    """
    linear = _linear_weights(model)
    if linear is not None:
        w, b = linear
        z = features.reshape(-1, features.shape[-1]) @ w + b
        p = np.float32(255.0) / (np.float32(1.0) + np.exp(-np.clip(z, -30, 30)))
        return np.where(valid, (p.reshape(valid.shape) + 0.5).astype(np.uint8), 0).astype(np.uint8)
    flat = features.reshape(-1, features.shape[-1])
    ok = np.flatnonzero(valid.ravel())
    out = np.zeros(flat.shape[0], np.uint8)
    for i in range(0, ok.size, chunk):
        idx = ok[i : i + chunk]
        p = model.predict_proba(flat[idx])[:, 1]
        out[idx] = np.clip(p * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out.reshape(valid.shape)


def near_track(track: NDArray[np.bool_], gsd_m: float, head_width_m: float) -> NDArray[np.bool_]:
    """Pixels within one head width of a pixel classed track: where a head's edges can lie.

    The class boundary need not follow the head's edges (a classifier's
    probability is smooth at the scale of its texture features), so the
    edges are taken from the ortho's grey near the class, not from the class.
    """
    r = max(1, int(math.ceil(head_width_m / gsd_m)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(track.astype(np.uint8), k).astype(bool)


def head_samples(
    rgb: U8, labels: NDArray[np.int8], gsd_m: float, head_width_m: float, max_each: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Colours of labelled head pixels and of the non-track pixels right beside them (within three head widths).

    What a head must be told apart from is what surrounds it (its foot, its
    shadow, the sleepers, the ballast), not the far field; these samples
    give :func:`head_axis` its two classes.

    Returns
    -------
    head, beside
        ``(N, 3)`` and ``(M, 3)`` float colours, at most ``max_each`` each.
    """
    pos = labels == 1
    if not pos.any():
        return np.zeros((0, 3)), np.zeros((0, 3))
    r = max(1, int(math.ceil(3.0 * head_width_m / gsd_m)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    ring = cv2.dilate(pos.astype(np.uint8), k).astype(bool) & (labels == 0)
    if not ring.any():
        ring = labels == 0
    out = []
    for sel in (pos, ring):
        px = rgb[sel].astype(np.float64)
        if len(px) > max_each:
            px = px[rng.choice(len(px), max_each, replace=False)]
        out.append(px)
    return out[0], out[1]


def head_axis(head: NDArray[np.float64], beside: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The colour direction along which rail heads differ most from what lies beside them (Fisher's discriminant).

    ``w = (S_head + S_beside + εI)⁻¹ (μ_head − μ_beside)``, unit length, signed
    so that the head projects brighter.  On a polished head it is about the
    brightness; on a rusty head between its dark shadow and light ballast,
    or a dull grey head on brown ballast, it is a colour contrast that plain
    grey (a fixed mix of R, G, B) does not show.  None when there are too few
    samples or no contrast at all.
    """
    if len(head) < 20 or len(beside) < 20:
        return None
    d = head.mean(axis=0) - beside.mean(axis=0)
    cov = np.cov(head, rowvar=False) + np.cov(beside, rowvar=False)
    cov += np.eye(3) * max(1e-6, 1e-3 * float(np.trace(cov)) / 3.0)
    w = np.linalg.solve(cov, d)
    n = float(np.linalg.norm(w))
    if not np.isfinite(n) or n == 0.0:
        return None
    return w / n


def project_grey(rgb: U8, axis: NDArray[np.float64] | None) -> NDArray[np.float32]:
    """The image along a colour axis (:func:`head_axis`), float32; the plain grey scale without one."""
    if axis is None:
        return grey(rgb).astype(np.float32)
    return np.asarray(cv2.transform(np.ascontiguousarray(rgb, np.float32), np.asarray(axis, np.float32).reshape(1, 3)), dtype=np.float32)


def track_grey(
    rgb: U8, valid: NDArray[np.bool_], track: NDArray[np.bool_], gsd_m: float, head_width_m: float,
    axis: NDArray[np.float64] | None = None,
) -> U8:
    """The grey scale the chain's Canny runs on: the ortho's grey, stretched over what lies near the track class.

    The paper converts the classified image to grey; here the grey levels
    near the pixels classed track (:func:`near_track`) are stretched from
    their 1st to 99th percentile to 0..255, so that Canny's thresholds mean
    the same on a polished head 100 levels above the ballast and on a rusty
    one 15 levels below it.  A pixel of Gaussian smoothing is Canny's own
    first step.  With ``axis`` the grey is the ortho along that colour
    direction (:func:`project_grey`): the heads' own contrast with their
    surroundings, whatever their colour.
    """
    g = project_grey(rgb, axis)
    near = near_track(track, gsd_m, head_width_m) & valid
    if not near.any():
        return np.zeros(g.shape, np.uint8)
    vals = g[near]
    lo, hi = np.percentile(vals[:: max(1, vals.size // 20000)], [1.0, 99.0])  # a sample is as good, and cheaper
    # The floor keeps flat noise from being stretched into edges (8 levels; the axis is a unit vector in RGB).
    scale = 255.0 / max(float(hi - lo), 8.0)
    out = np.clip((g - np.float32(lo)) * np.float32(scale), 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(out, (0, 0), 0.7)


# --------------------------------------------------------------------------- edges and lines
def fill_small_gaps(rgb: U8, valid: NDArray[np.bool_], max_gap_px: int) -> tuple[U8, NDArray[np.bool_]]:
    """Fill no-data gaps narrower than ``max_gap_px`` with the median colour of the valid pixels.

    A true orthophoto has a thin hole beside each rail head, where the rail
    hides the ground from every camera; without filling, the head's edge
    there borders no-data and is discarded as a data edge.  A flat fill keeps
    the head's edge a sharp step where it is (an inpainting would smear the
    head into the gap and move the edge outward).

    Parameters
    ----------
    rgb
        ``(H, W, 3)`` colours.
    valid
        ``(H, W)`` validity.
    max_gap_px
        Widest gap to fill (pixels); 0 fills nothing.

    Returns
    -------
    rgb, valid
        Copies with the gaps filled and marked valid.
    """
    if max_gap_px <= 0 or valid.all() or not valid.any():
        return rgb, valid
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * (max_gap_px // 2) + 1,) * 2)
    closed = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
    gaps = closed & ~valid
    if not gaps.any():
        return rgb, valid
    out = rgb.copy()
    out[gaps] = np.median(rgb[valid], axis=0).astype(np.uint8)
    return out, valid | gaps


def valid_interior(valid: NDArray[np.bool_], px: int = 5) -> NDArray[np.bool_]:
    """Valid pixels at least ``px // 2`` from no-data (edges of the data are not rail edges)."""
    k = np.ones((px, px), np.uint8)
    return cv2.erode(valid.astype(np.uint8), k).astype(bool)


def gradient(grey_img: U8) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Sobel gradient ``(gx, gy)`` of a grey image (the direction Canny's edges have)."""
    g = grey_img.astype(np.float32)
    return np.asarray(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), dtype=np.float32), np.asarray(cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3), dtype=np.float32)


def edge_image(grey_img: U8, low: int, high: int, dilate_px: int, iterations: int) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Canny edges and their morphological dilation (both bool)."""
    edges = cv2.Canny(grey_img, low, high, L2gradient=True)
    if iterations > 0:
        dil = cv2.dilate(edges, np.ones((dilate_px, dilate_px), np.uint8), iterations=iterations)
    else:
        dil = edges
    return edges > 0, dil > 0


def hough_lines(
    mask: NDArray[np.bool_], theta_deg: float, threshold: int, max_lines: int, around: float | None = None,
    tolerance_deg: float = 90.0,
) -> FloatArray:
    """Standard Hough transform (OpenCV) of a binary image: ``(N, 2)`` ``(ρ, θ)``, strongest first.

    ``x cos θ + y sin θ = ρ`` with θ in [0, π) (OpenCV's convention).  With
    ``around``, only θ within ``tolerance_deg`` of it are accumulated (the
    slope constraint applied inside the transform: far fewer cells to fill).
    """
    img = mask.astype(np.uint8)
    step = math.radians(theta_deg)
    thr = max(1, int(threshold))
    if around is None or tolerance_deg >= 90.0:
        ranges = [(0.0, math.pi)]
    else:
        tol = math.radians(tolerance_deg) + step
        lo, hi = around - tol, around + tol
        ranges = [(max(0.0, lo), min(math.pi, hi))]
        if lo < 0:
            ranges.append((lo + math.pi, math.pi))
        if hi > math.pi:
            ranges.append((0.0, hi - math.pi))
    found = []
    for lo, hi in ranges:
        if hi - lo < step:
            continue
        res = cv2.HoughLinesWithAccumulator(img, 1.0, step, thr, min_theta=lo, max_theta=hi)
        if res is not None:
            found.append(res.reshape(-1, 3).astype(np.float64))
    if not found:
        return np.zeros((0, 2))
    lines = np.concatenate(found)
    lines = lines[np.argsort(-lines[:, 2], kind="stable")]
    return lines[:max_lines, :2]


def _angle_diff(a: FloatArray | float, b: float) -> FloatArray:
    """Unsigned difference of line directions (mod π)."""
    return np.abs((np.asarray(a) - b + math.pi / 2) % math.pi - math.pi / 2)


def dominant_direction(lines: FloatArray, tolerance_deg: float) -> float | None:
    """The θ shared (within tolerance) by the most lines, rank-weighted (strongest first)."""
    if len(lines) == 0:
        return None
    th = lines[:, 1]
    weights = 1.0 / (1.0 + np.arange(len(th)))
    tol = math.radians(tolerance_deg)
    score = [float(np.sum(weights[_angle_diff(th, t) <= tol])) for t in th]
    return float(th[int(np.argmax(score))])


def slope_constraint(lines: FloatArray, direction: float, tolerance_deg: float) -> NDArray[np.bool_]:
    """The paper's slope constraint: lines within ``tolerance_deg`` of the track direction ``direction`` (θ)."""
    if len(lines) == 0:
        return np.zeros(0, bool)
    return _angle_diff(lines[:, 1], direction) <= math.radians(tolerance_deg)


def normal_distance(rho: float, theta: float, x: FloatArray, y: FloatArray) -> FloatArray:
    """Eq. 7: signed normal distance ``D = (a x + b y + c) / sqrt(a² + b²)`` of points from a line.

    The Hough line ``x cos θ + y sin θ = ρ`` is ``a x + b y + c = 0`` with
    ``a = cos θ``, ``b = sin θ``, ``c = -ρ``.
    """
    a, b, c = math.cos(theta), math.sin(theta), -rho
    return (a * x + b * y + c) / math.hypot(a, b)


def thickness_constraint(
    rho: float,
    theta: float,
    ex: FloatArray,
    ey: FloatArray,
    gcos: FloatArray,
    t_px: float,
    tolerance_px: float,
    min_ratio: float,
    min_support: int = 1,
    polarity: int = 0,
) -> tuple[int, NDArray[np.bool_], NDArray[np.bool_]]:
    """Eq. 7 thickness test of one line against the edge pixels ``(ex, ey)``.

    A rail head is a band ``t`` wide, brighter or darker than what lies
    beside it: an edge on the line whose grey gradient points across the
    line (towards the head when it is bright, away from it when it is dark;
    the head on side ``σ`` of the normal), and a partner edge at normal
    distance ``D = σ t`` whose gradient points the opposite way.  ``polarity``
    +1 accepts bright heads only, -1 dark heads only, 0 either.  ``gcos`` is the cosine between each edge pixel's gradient and
    the line's normal ``(cos θ, sin θ)``; pixels whose gradient is not across the
    line (``|gcos| < 0.8``: texture, corners) do not count.

    Returns
    -------
    side
        ``σ`` = +1 / -1: the head lies at ``D = +t/2`` / ``-t/2``; 0: no partner
        at distance ``t`` — not a rail edge (a single edge, however thick).
    on_line, on_partner
        Masks of the edge pixels on the line and on its partner.
    """
    d = normal_distance(rho, theta, ex, ey)
    across = np.abs(gcos) >= 0.8
    near = (np.abs(d) <= tolerance_px) & across
    best: tuple[int, NDArray[np.bool_], NDArray[np.bool_]] = (0, near, np.zeros_like(near))
    if not near.any():
        return best
    # Position along the line, in 2 px bins: a partner must sit beside the edge, not elsewhere on the line.
    along = np.floor((-math.sin(theta) * ex + math.cos(theta) * ey) / 2.0).astype(np.int64)
    along -= along.min() - 1
    nbins = int(along.max()) + 2

    def beside(sel: NDArray[np.bool_]) -> NDArray[np.bool_]:
        have = np.zeros(nbins + 1, bool)
        have[along[sel]] = True
        have[1:-1] = have[1:-1] | have[:-2] | have[2:]
        return have[along]

    best_score = 0
    # A bright head's edges have gradients pointing into the head; a dark head's point out of it.
    signs = (1, -1) if polarity == 0 else (int(np.sign(polarity)),)
    for side, pol in ((s, p) for s in (1, -1) for p in signs):
        on_line = near & (pol * side * gcos > 0)
        partner = (np.abs(d - side * t_px) <= tolerance_px) & across & (pol * side * gcos < 0)
        n_all = int(on_line.sum())
        if n_all < min_support or not partner.any():
            continue
        on_line &= beside(partner)
        partner &= beside(on_line)
        n0, n1 = int(on_line.sum()), int(partner.sum())
        if n0 < min_support or n0 < min_ratio * n_all:
            continue
        score = min(n0, n1)
        if score > best_score:
            best, best_score = (side, on_line, partner), score
    return best


def rail_points(
    lines: FloatArray,
    ex: FloatArray,
    ey: FloatArray,
    gcos_of: Any,
    shape: tuple[int, int],
    t_px: float,
    tolerance_px: float,
    min_ratio: float,
    min_support: int = 1,
    polarity: int = 0,
    passed: list[tuple[float, float]] | None = None,
) -> U8:
    """The image of rail points: both edges of each line passing the thickness constraint, moved onto the head centre.

    ``gcos_of(theta)`` gives the gradient-normal cosines of the edge pixels for a line direction.
    """
    out = np.zeros(shape, np.uint8)
    h, w = shape
    done: list[tuple[float, float]] = []
    for rho, theta in lines:
        # Lines a pixel apart select the same edge pixels: test one of them.
        if any(abs(rho - r) <= 1.0 and abs(theta - t) <= math.radians(0.5) for r, t in done):
            continue
        done.append((rho, theta))
        side, on_line, on_partner = thickness_constraint(
            rho, theta, ex, ey, gcos_of(theta), t_px, tolerance_px, min_ratio, min_support, polarity
        )
        if side == 0:
            continue
        if passed is not None:
            passed.append((float(rho), float(theta)))
        a, b = math.cos(theta), math.sin(theta)
        # Move each pixel along the normal to D = side * t / 2 (the head's centre line).
        for sel in (on_line, on_partner):
            xs, ys = ex[sel], ey[sel]
            shift = side * 0.5 * t_px - normal_distance(rho, theta, xs, ys)
            px = np.rint(xs + shift * a).astype(np.intp)
            py = np.rint(ys + shift * b).astype(np.intp)
            ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
            out[py[ok], px[ok]] = 1
    return out


def final_lines(
    points: U8, theta_deg: float, threshold: int, max_lines: int, min_separation_px: float,
    around: float | None = None, tolerance_deg: float = 90.0,
) -> FloatArray:
    """Hough again on the rail points, with duplicates (nearly the same ρ and θ) suppressed."""
    lines = hough_lines(points > 0, theta_deg, threshold, max_lines, around, tolerance_deg)
    kept: list[tuple[float, float]] = []
    for rho, th in lines:
        dup = False
        for r2, t2 in kept:
            dth = float(_angle_diff(th, t2))
            r_cmp = r2 if abs(th - t2) < math.pi / 2 else -r2  # θ wraps at π with ρ changing sign
            if dth < math.radians(3.0) and abs(rho - r_cmp) < min_separation_px:
                dup = True
                break
        if not dup:
            kept.append((float(rho), float(th)))
    return np.array(kept).reshape(-1, 2)


def line_extents(
    rho: float, theta: float, px: FloatArray, py: FloatArray, tolerance_px: float, max_gap_px: float, min_length_px: float
) -> list[tuple[tuple[float, float], tuple[float, float], int]]:
    """Pieces of a line supported by points: ``[(p0, p1, count)]``, split at gaps longer than ``max_gap_px``."""
    d = normal_distance(rho, theta, px, py)
    near = np.abs(d) <= tolerance_px
    if not near.any():
        return []
    a, b = math.cos(theta), math.sin(theta)
    along = np.sort(-b * px[near] + a * py[near])
    breaks = np.flatnonzero(np.diff(along) > max_gap_px)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [along.size - 1]])
    out = []
    for s, e in zip(starts, ends, strict=True):
        u0, u1 = float(along[s]), float(along[e])
        if u1 - u0 < min_length_px:
            continue
        # Foot points on the line: ρ (a, b) + u (-b, a).
        p0 = (rho * a - u0 * b, rho * b + u0 * a)
        p1 = (rho * a - u1 * b, rho * b + u1 * a)
        out.append((p0, p1, int(e - s + 1)))
    return out


def orientation_peaks(
    gx: FloatArray, gy: FloatArray, count: int = 2, separation_deg: float = 10.0
) -> list[float]:
    """The strongest edge-normal directions θ (radians, [0, π)) of a set of edge pixels.

    A histogram of gradient directions (mod π) weighted by gradient magnitude,
    smoothed over ±1°, and its ``count`` highest peaks at least
    ``separation_deg`` apart.  Rails and sleeper ends share the track's normal
    direction; random texture spreads evenly.
    """
    if gx.size == 0:
        return []
    ang = np.mod(np.arctan2(gy, gx), math.pi)
    hist, _ = np.histogram(ang, bins=180, range=(0.0, math.pi), weights=np.hypot(gx, gy))
    hist = np.convolve(np.concatenate([hist[-2:], hist, hist[:2]]), np.ones(5) / 5.0, mode="valid")
    out: list[float] = []
    order = np.argsort(hist)[::-1]
    for i in order:
        th = (i + 0.5) * math.pi / 180.0
        if all(math.degrees(float(_angle_diff(th, o))) >= separation_deg for o in out):
            out.append(th)
        if len(out) >= count:
            break
    return out


def window_segments(
    dilated: NDArray[np.bool_],
    edges: NDArray[np.bool_],
    gradient: tuple[NDArray[np.float32], NDArray[np.float32]],
    gsd_m: float,
    settings: HoughParams,
    offset: tuple[int, int] = (0, 0),
    directions: list[float] | None = None,
    oriented: bool = True,
    polarity: int = 0,
    stats: ChainStats | None = None,
    trace: list[dict[str, Any]] | None = None,
) -> list[Segment]:
    """The paper's chain after Canny and dilation, in one window.

    Hough on the dilated edges, the slope constraint (lines within
    ``slope_tolerance_deg`` of the window's dominant track direction), the
    thickness constraint of eq. 7 on the raw edge pixels, Hough again on the
    rail points, and the supported extent of each final line.

    Parameters
    ----------
    dilated, edges
        The window's dilated and raw Canny edges.
    gradient
        ``(gx, gy)`` of the grey image Canny ran on (window).
    gsd_m
        Metres per pixel.
    settings
        Thresholds.
    offset
        The window's top-left ``(x, y)`` in the image the segments are returned in.
    directions
        Candidate track normal directions θ; None: the strongest Hough line's
        (plain chain) or the two strongest edge orientations (``oriented``).
    oriented
        Apply the slope constraint to edge pixels before the Hough transform too
        (only edges whose gradient is across the candidate direction vote), so
        that dense texture (ballast at 1 cm) cannot outvote a rail; False: the
        paper's plain chain.
    polarity
        Heads brighter (+1) or darker (-1) than their surroundings in the
        image the edges come from, or either (0); see :func:`thickness_constraint`.
    stats
        Counts of what each step kept, added to (see :class:`ChainStats`).
    trace
        When given, one record per candidate direction is appended: the
        window ``offset``, the Hough ``lines`` after the slope constraint, the
        ``thick`` lines passing eq. 7 and the rail ``points`` (``(x, y)``,
        window pixels) — for the debug panel.
    """
    h, w = dilated.shape
    side = max(h, w)
    threshold = int(settings.hough_votes * side)
    ey, ex = np.nonzero(edges)
    gx = gradient[0][ey, ex].astype(np.float64)
    gy = gradient[1][ey, ex].astype(np.float64)
    gn = np.hypot(gx, gy) + 1e-9
    ux, uy = gx / gn, gy / gn
    t_px = settings.rail_head_width_m / gsd_m
    tol = math.radians(settings.slope_tolerance_deg)
    kernel = np.ones((settings.dilate_px, settings.dilate_px), np.uint8)

    def gcos_of(theta: float) -> FloatArray:
        return ux * math.cos(theta) + uy * math.sin(theta)

    n_hough = 0
    candidates: list[tuple[float, FloatArray]] = []
    if oriented:
        dirs = directions if directions is not None else orientation_peaks(gx, gy)
        for th in dirs:
            sel = np.abs(gcos_of(th)) >= math.cos(tol)
            img = np.zeros((h, w), np.uint8)
            img[ey[sel], ex[sel]] = 1
            if settings.dilate_iterations > 0:
                img = np.asarray(cv2.dilate(img, kernel, iterations=settings.dilate_iterations), dtype=np.uint8)
            lines = hough_lines(
                img > 0, settings.hough_theta_deg, threshold, settings.hough_max_lines, th, 2 * settings.slope_tolerance_deg
            )
            n_hough += len(lines)
            if len(lines):
                # The histogram peak is coarse: the strongest line gives the track direction.
                dom = float(lines[0, 1])
                candidates.append((dom, lines[slope_constraint(lines, dom, settings.slope_tolerance_deg)]))
    else:
        lines = hough_lines(dilated, settings.hough_theta_deg, threshold, settings.hough_max_lines)
        n_hough = len(lines)
        if len(lines):
            dom = directions[0] if directions else float(lines[0, 1])
            candidates = [(dom, lines[slope_constraint(lines, dom, settings.slope_tolerance_deg)])]
    if stats is not None:
        stats.windows += 1
        stats.edge_px += int(ex.size)
        stats.hough_lines += n_hough
        stats.slope_lines += sum(len(c[1]) for c in candidates)
    fx = ex.astype(np.float64)
    fy = ey.astype(np.float64)
    ox, oy = offset
    out: list[Segment] = []
    for dom, lines in candidates:
        passed: list[tuple[float, float]] = []
        pts = rail_points(
            lines, fx, fy, gcos_of, (h, w), t_px, settings.thickness_tolerance_px, settings.partner_ratio,
            min_support=max(3, int(0.25 * settings.min_segment_m / gsd_m)), polarity=polarity, passed=passed,
        )
        if stats is not None:
            stats.thickness_lines += len(passed)
        if trace is not None:
            qy0, qx0 = np.nonzero(pts)
            trace.append({
                "offset": offset, "lines": lines.copy(), "thick": np.array(passed).reshape(-1, 2),
                "points": np.stack([qx0, qy0], axis=1),
            })
        if not pts.any():
            continue
        finals = final_lines(
            pts, settings.hough_theta_deg, max(1, threshold // 2), settings.hough_max_lines, 0.75 * t_px,
            around=dom if oriented else None, tolerance_deg=settings.slope_tolerance_deg,
        )
        if len(finals) == 0:
            continue
        finals = finals[slope_constraint(finals, dom, settings.slope_tolerance_deg)]
        if stats is not None:
            stats.final_lines += len(finals)
        qy_px, qx_px = np.nonzero(pts)
        qx = qx_px.astype(np.float64)
        qy = qy_px.astype(np.float64)
        kept: list[Segment] = []
        for rho, theta in finals:
            for p0, p1, n in line_extents(
                rho, theta, qx, qy, 1.5, settings.max_gap_m / gsd_m, settings.min_segment_m / gsd_m
            ):
                mid = (0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1]))
                # A weaker line through the same head (a slightly different angle) is a duplicate.
                if any(
                    float(_angle_diff(theta, k.theta)) < math.radians(3.0)
                    and abs(float(normal_distance(k.rho, k.theta, np.array([mid[0]]), np.array([mid[1]]))[0])) < t_px
                    for k in kept
                ):
                    continue
                kept.append(Segment(p0, p1, n, rho, theta))
        if stats is not None:
            stats.segments += len(kept)
        for k in kept:
            rho_img = k.rho + ox * math.cos(k.theta) + oy * math.sin(k.theta)
            out.append(Segment((k.p0[0] + ox, k.p0[1] + oy), (k.p1[0] + ox, k.p1[1] + oy), k.votes, rho_img, k.theta))
    return out


def all_window_segments(
    dilated: NDArray[np.bool_],
    edges: NDArray[np.bool_],
    gradient: tuple[NDArray[np.float32], NDArray[np.float32]],
    gsd_m: float,
    settings: HoughParams,
    window_m: float,
    overlap: float,
    oriented: bool = True,
    polarity: int = 0,
    stats: ChainStats | None = None,
    trace: list[dict[str, Any]] | None = None,
) -> list[Segment]:
    """:func:`window_segments` over a grid of windows of side ``window_m`` overlapping by ``overlap``."""
    h, w = dilated.shape
    side = max(16, int(round(window_m / gsd_m)))
    step = max(8, int(round(side * (1.0 - overlap))))
    out: list[Segment] = []
    rows = range(0, max(1, h - side + step), step) if h > side else [0]
    cols = range(0, max(1, w - side + step), step) if w > side else [0]
    min_edges = int(settings.hough_votes * side)
    for r in rows:
        for c in cols:
            dil = dilated[r : r + side, c : c + side]
            if int(np.count_nonzero(dil)) < min_edges:
                continue
            grad = (gradient[0][r : r + side, c : c + side], gradient[1][r : r + side, c : c + side])
            out += window_segments(
                dil, edges[r : r + side, c : c + side], grad, gsd_m, settings, offset=(c, r), oriented=oriented,
                polarity=polarity, stats=stats, trace=trace,
            )
    return out


def downsample_ortho(rgb: NDArray[np.uint8], valid: NDArray[np.bool_], factor: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """The ortho at the chain's resolution: area average, valid where all of a cell is.

    Parameters
    ----------
    rgb, valid
        ``(H, W, 3)`` colours and ``(H, W)`` valid mask.
    factor
        Integer reduction (1: unchanged).

    Returns
    -------
    tuple
        The reduced colours and mask.
    """
    if factor == 1:
        return rgb, valid
    h, w = valid.shape
    size = (max(1, w // factor), max(1, h // factor))
    small = np.asarray(cv2.resize(rgb[: size[1] * factor, : size[0] * factor], size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    ok = cv2.resize(valid[: size[1] * factor, : size[0] * factor].astype(np.uint8) * 255, size, interpolation=cv2.INTER_AREA)
    return small, ok == 255
