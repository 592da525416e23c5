"""Key-frame selection: the fewest frames such that consecutive key frames overlap by a target.

The next key frame after key ``k`` is the farthest frame ``j`` whose overlap
with ``k`` is still at least the target (or, by default, the frame after it
when that one is nearer to the target: at 30 km/h one frame can change the
overlap by several per cent).  Overlap falls (roughly
monotonically) with the distance travelled, so instead of matching every frame
against ``k`` (the plain loop), :func:`select_keyframes` predicts the next key
frame (from the speed, or the previous spacing), brackets the crossing by
stepping out from the prediction with growing steps, and bisects the bracket.
With a good prediction that is 3–6 overlap measurements per key frame, and the
frames asked for only move forward by at most one bracket, so the caller can
decode sequentially and forget frames below :attr:`FrameAccess.release`.

Frames that cannot be matched with the key frame (black, blank or frozen
picture, a cut) count as "below target" while bisecting; when even the frame
right after the key cannot be matched, the selection steps over the stretch,
restarts at the first frame that has features again, and reports the stretch.

Pure: the frames come through a callback; no I/O here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from railsight.errors import ParameterError

log = logging.getLogger(__name__)

__all__ = ["Gap", "KeyFrame", "Measurement", "Selection", "predict_step", "select_keyframes"]


@dataclass(frozen=True)
class Measurement:
    """What the frame-access callback says about a candidate.

    Attributes
    ----------
    overlap
        Overlap with the key frame (0..1), None when they could not be matched.
    inliers
        Homography inliers.
    usable
        False when the candidate itself has too few features to be matched with
        anything (black, blank): the selection then looks past it.
    """

    overlap: float | None
    inliers: int = 0
    usable: bool = True


@dataclass(frozen=True)
class KeyFrame:
    """A selected frame, its overlap with the previous key frame (None for the first / after a gap)."""

    frame: int
    overlap: float | None
    inliers: int


@dataclass(frozen=True)
class Gap:
    """A stretch ``start..end`` (frames, inclusive) where consecutive key frames could not overlap by the target."""

    start: int
    end: int
    reason: str


@dataclass
class Selection:
    """Result of :func:`select_keyframes`."""

    keyframes: list[KeyFrame] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)
    measurements: int = 0


#: ``measure(key, candidate)`` → Measurement, or None when ``candidate`` is past the end of the video.
MeasureFn = Callable[[int, int], "Measurement | None"]
#: ``usable(frame)`` → whether the frame has features at all (None: past the end).
UsableFn = Callable[[int], "bool | None"]
#: ``predict(key, previous_key)`` → predicted distance to the next key frame, in frames (≥ 1).
PredictFn = Callable[[int, "int | None"], int]


def select_keyframes(
    measure: MeasureFn,
    target: float,
    predict: PredictFn,
    usable: UsableFn,
    first: int = 0,
    max_step: int = 900,
    release: Callable[[int], None] | None = None,
    on_key: Callable[[KeyFrame], None] | None = None,
    closest: bool = True,
    monotone_tol: float = 0.02,
) -> Selection:
    """Select key frames by bracket-and-bisect around a predicted spacing.

    Parameters
    ----------
    measure
        ``measure(key, cand)``: overlap of frame ``cand`` with key frame ``key``
        (``cand > key``), or None when ``cand`` is past the last frame.
    target
        Overlap wanted between consecutive key frames, in (0, 1).
    predict
        ``predict(key, previous_key)``: predicted spacing in frames.
    usable
        ``usable(frame)``: whether a frame has enough features to be matched
        (None past the end); used to step over black or blank stretches.
    first
        The first frame (always a key frame, if usable).
    max_step
        The longest spacing allowed (frames); a train standing still gets a key
        frame this often.
    release
        Called with ``f`` when no frame below ``f`` will be asked for again
        (never past a key frame before ``on_key`` has seen it).
    on_key
        Called with each key frame as soon as it is chosen.
    closest
        Take whichever of the last frame at or above the target and the first
        frame below it is nearer to the target (so the achieved overlap is
        within half a frame's step of it); False: never below the target.
    monotone_tol
        A farther frame whose overlap exceeds a nearer one's by more than
        this is taken as mismatched (below target).

    Returns
    -------
    Selection
        The key frames in order and the gaps (stretches that could not be bridged).
    """
    if not 0.0 < target < 1.0:
        raise ParameterError(f"overlap target {target} must lie between 0 and 1")
    sel = Selection()
    rel = release or (lambda f: None)

    def add(kf: KeyFrame) -> None:
        sel.keyframes.append(kf)
        if on_key is not None:
            on_key(kf)

    def meas(k: int, c: int) -> Measurement | None:
        sel.measurements += 1
        return measure(k, c)

    def ok(m: Measurement | None, nearer: Measurement | None = None) -> bool:
        # Overlap only falls with distance: a farther frame that overlaps more
        # than a nearer one was matched wrongly (e.g. only the far field matched,
        # or a periodic pattern such as the sleepers aliased).
        if m is None or m.overlap is None or m.overlap < target:
            return False
        return nearer is None or nearer.overlap is None or m.overlap <= nearer.overlap + monotone_tol

    # First key frame: the first usable frame.
    start = _next_usable(usable, first, 1, rel)
    if start is None:
        return sel
    if start > first:
        sel.gaps.append(Gap(first, start, "no features (black or blank picture)"))
    key, prev = start, None
    add(KeyFrame(key, None, 0))
    last_frame: int | None = None  # known last frame of the video
    while True:
        step = max(1, min(int(predict(key, prev)), max_step))
        results: dict[int, Measurement | None] = {}

        def probe(c: int, key: int = key, results: dict[int, Measurement | None] = results) -> Measurement | None:
            if c not in results:
                results[c] = meas(key, c)
            return results[c]

        lo, lo_m = key, None  # largest frame known ok
        hi: int | None = None  # smallest frame known not ok (or past the end)
        c = key + step
        m = probe(c)
        if ok(m):
            lo, lo_m = c, m
            rel(lo)
            grow = max(1, step // 4)
            while hi is None:
                c = min(lo + grow, key + max_step)
                if c == lo:
                    hi = lo + 1  # the cap: take lo
                    break
                m = probe(c)
                if ok(m, lo_m):
                    lo, lo_m = c, m
                    rel(lo)
                    grow *= 2
                else:
                    hi = c
        else:
            hi = c
            shrink = max(1, step // 4)
            while True:
                c = max(key, hi - shrink)
                if c == key:
                    break
                m = probe(c)
                if ok(m):
                    lo, lo_m = c, m
                    rel(lo)
                    break
                hi = c
                shrink *= 2
        while hi - lo > 1:
            mid = (lo + hi) // 2
            m = probe(mid)
            if ok(m, lo_m):
                lo, lo_m = mid, m
                rel(lo)
            else:
                hi = mid
        if results.get(hi, 0) is None:  # hi is past the end
            last_frame = hi - 1 if last_frame is None else min(last_frame, hi - 1)
        hi_m = results.get(hi)
        if (
            closest and lo > key and lo_m is not None and lo_m.overlap is not None
            and hi_m is not None and hi_m.overlap is not None
            and abs(hi_m.overlap - target) < abs(lo_m.overlap - target)
        ):
            # The first frame below the target is nearer to it than the last one above.
            lo, lo_m = hi, hi_m
            rel(lo)
        if lo > key:
            assert lo_m is not None and lo_m.overlap is not None
            if last_frame is not None and lo >= last_frame:
                # Every frame to the end overlaps the key frame by the target: done.
                return sel
            prev, key = key, lo
            add(KeyFrame(key, lo_m.overlap, lo_m.inliers))
            continue
        # Even key + 1 is below target (or unmatched).
        nxt = key + 1
        m = results.get(nxt) if nxt in results else probe(nxt)
        if m is None:  # key was the last frame
            return sel
        if m.overlap is not None:
            # Faster than the frame rate allows: take the next frame anyway.
            if m.overlap < target - 0.10:
                sel.gaps.append(Gap(key, nxt, f"consecutive frames overlap only {m.overlap:.0%}"))
            prev, key = key, nxt
            rel(key)
            add(KeyFrame(key, m.overlap, m.inliers))
            continue
        # No match with the next frame: step over the stretch without usable matches.
        restart = _next_usable(usable, nxt, step, rel) if not m.usable else nxt
        if restart is None:
            sel.gaps.append(Gap(key, nxt, "no matches to the end of the video"))
            return sel
        m2 = probe(restart) if restart not in results else results[restart]
        if m2 is None:
            return sel
        if m2.overlap is not None and m2.overlap >= target - 0.10:
            add(KeyFrame(restart, m2.overlap, m2.inliers))
        else:
            reason = "no matches (black, blank or frozen picture, or a cut)"
            sel.gaps.append(Gap(key, restart, reason))
            add(KeyFrame(restart, m2.overlap, m2.inliers))
        prev, key = None, restart
        rel(key)


def _next_usable(usable: UsableFn, start: int, stride: int, rel: Callable[[int], None]) -> int | None:
    """The first frame ≥ ``start`` with features: stride forward, then bisect back."""
    u = usable(start)
    if u is None:
        return None
    if u:
        return start
    stride = max(1, stride)
    lo = start  # known unusable
    while True:
        c = lo + stride
        u = usable(c)
        if u is None:
            # Past the end: look frame by frame in the last stride.
            for f in range(lo + 1, c):
                uf = usable(f)
                if uf is None:
                    return None
                if uf:
                    return f
            return None
        if u:
            hi = c
            break
        lo = c
        rel(lo)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if usable(mid):
            hi = mid
        else:
            lo = mid
    return hi


def predict_step(
    key: int,
    prev: int | None,
    initial_step: int,
    fps: float,
    speed_mps: Mapping[int, float] | None = None,
    first_frame: int = 0,
) -> int:
    """Frames from key frame ``key`` to the predicted next one.

    Parameters
    ----------
    key, prev
        The current and the previous key frame (None: ``key`` is the first).
    initial_step
        The prediction after the first key frame.
    fps
        Frame rate of the video.
    speed_mps
        Speed by global frame number (frames.csv's), if known: the next key
        frame is then the same distance ahead as the last spacing, at the
        speed now; else the last spacing in frames.
    first_frame
        Global number of the video's frame 0 (``key`` and ``prev`` count from it).

    Returns
    -------
    int
        At least 1.
    """
    if prev is None:
        return initial_step
    gap = key - prev
    if speed_mps:
        # The same distance as the last spacing, at the speed now.
        dist = sum(speed_mps.get(first_frame + f, math.nan) for f in range(prev, key)) / max(fps, 1e-6)
        v = speed_mps.get(first_frame + key, math.nan)
        if math.isfinite(dist) and math.isfinite(v) and v > 0.05 and dist > 0:
            return max(1, int(round(dist / (v / fps))))
    return max(1, gap)
