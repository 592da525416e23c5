"""Cutting a campaign into chunks (core/chunking.py): lengths, overlaps, outages, cores that tile the corridor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from railsight.core.chunking import campaign_path, core_polygons, plan_chunks


def _straight(length_m: float, spacing_m: float = 0.3, bearing_deg: float = 33.0) -> tuple[np.ndarray, np.ndarray]:
    s = np.arange(0.0, length_m + 1e-9, spacing_m)
    b = math.radians(bearing_deg)
    return 500000.0 + s * math.sin(b), 3000000.0 + s * math.cos(b)


def _curve(length_m: float, radius_m: float = 300.0, spacing_m: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    s = np.arange(0.0, length_m + 1e-9, spacing_m)
    a = s / radius_m
    return 500000.0 + radius_m * np.sin(a), 3000000.0 + radius_m * (1.0 - np.cos(a))


def _plan(e: np.ndarray, n: np.ndarray, length: float, overlap: float, video: np.ndarray | None = None, ok: np.ndarray | None = None):
    path, chainage = campaign_path(e, n)
    frame = np.arange(len(e))
    video = np.zeros(len(e), dtype=np.int64) if video is None else video
    ok = np.ones(len(e), dtype=bool) if ok is None else ok
    return path, chainage, plan_chunks(frame, video, chainage, ok, length, overlap)


def test_a_kilometre_is_cut_into_equal_overlapping_chunks() -> None:
    e, n = _straight(1000.0)
    _, chainage, chunks = _plan(e, n, 200.0, 20.0)
    assert len(chunks) == math.ceil((1000 - 20) / (200 - 20))  # the fewest that fit
    assert all(c.kind == "track" for c in chunks)
    assert chunks[0].first_frame == 0 and chunks[-1].last_frame == len(e) - 1
    for c in chunks:
        assert c.end_m - c.start_m <= 200.0 + 1e-6
    for a, b in zip(chunks, chunks[1:]):
        overlap = a.end_m - b.start_m
        assert overlap == pytest.approx(20.0, abs=0.61)  # within two frame spacings
        assert b.first_frame < a.last_frame  # frames overlap as well
        # The cut lies in the middle of the overlap, and both chunks share it.
        assert a.cut_after_m == b.cut_before_m
        assert a.cut_after_m == pytest.approx(0.5 * (a.end_m + b.start_m))
    assert chunks[0].cut_before_m is None and chunks[-1].cut_after_m is None


def test_a_corridor_shorter_than_a_chunk_is_one_chunk() -> None:
    e, n = _straight(150.0)
    _, _, chunks = _plan(e, n, 200.0, 20.0)
    assert len(chunks) == 1
    assert (chunks[0].first_frame, chunks[0].last_frame) == (0, len(e) - 1)


def test_an_outage_becomes_a_chunk_that_is_not_mapped() -> None:
    e, n = _straight(300.0)
    ok = np.ones(len(e), dtype=bool)
    gap = slice(400, 500)  # 30 m without a fix
    ok[gap] = False
    e = e.copy()
    e[gap] = np.nan
    _, _, chunks = _plan(e, n, 100.0, 10.0, ok=ok)
    kinds = [c.kind for c in chunks]
    assert kinds.count("no_gnss") == 1
    gap_chunk = chunks[kinds.index("no_gnss")]
    assert (gap_chunk.first_frame, gap_chunk.last_frame) == (400, 499)
    for c in chunks:
        if c.kind == "track":
            assert not (c.first_frame <= 450 <= c.last_frame)  # no mapped chunk spans the outage
    # The chunks either side of the outage share a cut in the middle of it.
    before, after = chunks[kinds.index("no_gnss") - 1], chunks[kinds.index("no_gnss") + 1]
    assert before.cut_after_m == after.cut_before_m
    assert before.end_m < before.cut_after_m < after.start_m


def test_a_chunk_never_spans_two_videos() -> None:
    e, n = _straight(120.0)
    video = np.zeros(len(e), dtype=np.int64)
    video[250:] = 1
    _, _, chunks = _plan(e, n, 500.0, 20.0, video=video)
    assert [(c.video, c.first_frame, c.last_frame) for c in chunks] == [(0, 0, 249), (1, 250, len(e) - 1)]


def test_bad_lengths_are_refused() -> None:
    e, n = _straight(50.0)
    with pytest.raises(ValueError, match="overlap"):
        _plan(e, n, 20.0, 20.0)
    with pytest.raises(ValueError, match="two frames"):
        campaign_path(np.array([1.0, np.nan]), np.array([2.0, 3.0]))


@pytest.mark.parametrize("shape", ["straight", "curve"])
def test_cores_tile_the_corridor(shape: str) -> None:
    e, n = _straight(600.0) if shape == "straight" else _curve(600.0)
    path, _, chunks = _plan(e, n, 200.0, 20.0)
    cores = core_polygons(path, chunks, half_width_m=30.0, extend_m=50.0)
    assert all(c is not None and c.is_valid for c in cores)
    for i, a in enumerate(cores):
        for b in cores[i + 1 :]:
            assert a.intersection(b).area < 1e-6  # no overlap
    for a, b in zip(cores, cores[1:]):
        assert a.intersection(b).length == pytest.approx(60.0, rel=1e-6)  # they share the cut line
    union = shapely.union_all(cores)
    assert isinstance(union, shapely.Polygon) and len(union.interiors) == 0  # no gap
    # Every point of the corridor belongs to exactly one core; each track
    # point to the chunk whose cuts bracket its chainage.
    rng = np.random.default_rng(1)
    s = rng.uniform(0, path.length_m, 400)
    off = rng.uniform(-29, 29, 400)
    p = path.point_at(s)
    d = np.array([path.direction_at(v) for v in s])
    pts = p + off[:, None] * np.stack([-d[:, 1], d[:, 0]], axis=1)
    for (x, y), sv in zip(pts, s):
        owners = [i for i, c in enumerate(cores) if c.covers(shapely.Point(x, y))]
        assert len(owners) >= 1
        inside = [i for i in owners if cores[i].contains(shapely.Point(x, y))]
        assert len(inside) <= 1
        ch = chunks[owners[0]]
        lo = ch.cut_before_m if ch.cut_before_m is not None else -math.inf
        hi = ch.cut_after_m if ch.cut_after_m is not None else math.inf
        assert lo - 0.01 <= sv <= hi + 0.01


@settings(max_examples=40, deadline=None)
@given(
    length=st.floats(30.0, 400.0),
    overlap_fraction=st.floats(0.05, 0.5),
    corridor=st.floats(10.0, 1500.0),
)
def test_every_frame_is_in_a_chunk_and_chunks_respect_the_length(length: float, overlap_fraction: float, corridor: float) -> None:
    e, n = _straight(corridor, spacing_m=0.5)
    overlap = length * overlap_fraction
    _, chainage, chunks = _plan(e, n, length, overlap)
    covered = np.zeros(len(e), dtype=bool)
    for c in chunks:
        covered[c.first_frame : c.last_frame + 1] = True
        assert c.end_m - c.start_m <= length + 1e-6
    assert covered.all()
    for a, b in zip(chunks, chunks[1:]):
        assert a.end_m - b.start_m >= overlap - 1.0  # at least the overlap, to a frame spacing either end
