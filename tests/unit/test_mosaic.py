"""Mosaicking chunk orthos and DSMs: owner per pixel, fallback to neighbours, grid checks, seam check, COG output.

Synthetic chunks along a curved path (no simulator): each chunk's ortho carries
its id in red, a world texture in green and a gradient in blue, over the
corridor it saw (±4 m, its core plus 6 m beyond each cut), on its own snapped
extent with no-data margins.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import rasterio
import shapely
from affine import Affine
from rasterio.features import rasterize

from railsight.config import Settings, settings_from_mapping
from railsight.core.chunking import core_polygon
from railsight.core.mosaic import align_grids, select_sources
from railsight.errors import ProcessingError
from railsight.io.cog import CogWriter, RasterSpec
from railsight.io.rasters import DSM_NODATA
from railsight.stages.merge.ortho import mosaic_chunks

GSD = 0.1
CUTS = (50.0, 100.0)
LENGTH = 150.0
OVERLAP = 6.0  # each chunk's data reaches this far beyond its cuts
E0, N0 = 500_000.0, 3_300_000.0


RADIUS = 250.0
A0 = math.radians(-45.0)
CENTRE = (E0 - RADIUS * math.sin(A0), N0 + RADIUS * math.cos(A0))


def _path() -> np.ndarray:
    """A 150 m arc of radius 250 m, heading south-east at first and bending left, a point every metre."""
    ang = A0 + np.arange(0.0, LENGTH + 0.5, 1.0) / RADIUS
    return np.stack([CENTRE[0] + RADIUS * np.sin(ang), CENTRE[1] - RADIUS * np.cos(ang)], 1)


def _chainage(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Chainage along the arc of the foot of each point."""
    return (np.arctan2(x - CENTRE[0], CENTRE[1] - y) - A0) * RADIUS


def _cores(path: np.ndarray) -> list[Any]:
    edges = [0.0, *CUTS, LENGTH]
    return [core_polygon(path, a, b, 30.0) for a, b in zip(edges, edges[1:], strict=False)]


def _red(i: int) -> int:
    return 40 + 60 * i


@dataclass
class World:
    """A texture and a gradient on a world grid at the GSD, sampled by every chunk."""

    x0: float
    y0: float
    texture: np.ndarray

    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Green (texture, bicubic), blue (gradient) and height at world points."""
        fx = ((x - self.x0) / GSD - 0.5).astype(np.float32)
        fy = ((self.y0 - y) / GSD - 0.5).astype(np.float32)
        green = cv2.remap(self.texture, fx, fy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        blue = 30 + 200 * (x - self.x0) / 120.0
        height = 100.0 + 0.02 * (x - self.x0) + 0.01 * (y - self.y0)
        return green, blue, height


def _world(path: np.ndarray) -> World:
    x0 = math.floor((path[:, 0].min() - 60) / GSD) * GSD
    y0 = math.ceil((path[:, 1].max() + 60) / GSD) * GSD
    w = int((path[:, 0].max() + 60 - x0) / GSD)
    h = int((y0 - path[:, 1].min() + 60) / GSD)
    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 1.5)
    return World(x0, y0, (128 + 30 * tex / tex.std()).astype(np.float32))


@dataclass
class ChunkSpec:
    """How to distort one chunk (for the tests of refusals and of the seam check)."""

    shift_px: tuple[float, float] = (0.0, 0.0)  # its picture moved east, south (px)
    dz_m: float = 0.0
    gsd: float = GSD
    phase_px: float = 0.0
    crs: str = "EPSG:32636"
    holes: list[tuple[float, float]] = field(default_factory=list)  # (chainage, radius) no-data discs on the track


def _write_chunks(root: Path, specs: list[ChunkSpec] | None = None) -> tuple[list[Path], list[Any], np.ndarray, World]:
    path = _path()
    world = _world(path)
    cores = _cores(path)
    edges = [0.0, *CUTS, LENGTH]
    specs = specs or [ChunkSpec() for _ in cores]
    line = shapely.LineString(path)
    orthos = []
    for i, (a, b) in enumerate(zip(edges, edges[1:], strict=False)):
        sp = specs[i]
        g = sp.gsd
        seen = core_polygon(path, a - OVERLAP, b + OVERLAP, 4.0, extend_m=3.0)
        for s_hole, radius in sp.holes:
            seen = seen.difference(line.interpolate(s_hole).buffer(radius))
        dsm_area = seen.buffer(0.5)
        minx, miny, maxx, maxy = dsm_area.bounds
        # Its own extent: snapped to the grid, with a no-data margin of a few cells.
        x0 = math.floor(minx / g) * g - 3 * g + sp.phase_px * g
        y1 = math.ceil(maxy / g) * g + 5 * g
        w = int(math.ceil((maxx - x0) / g)) + 4
        h = int(math.ceil((y1 - miny) / g)) + 2
        t = Affine(g, 0, x0, 0, -g, y1)
        alpha = rasterize([(seen, 1)], out_shape=(h, w), transform=t, fill=0, dtype="uint8").astype(bool)
        dvalid = rasterize([(dsm_area, 1)], out_shape=(h, w), transform=t, fill=0, dtype="uint8").astype(bool)
        cols, rows = np.meshgrid(np.arange(w), np.arange(h))
        x, y = t @ (cols + 0.5, rows + 0.5)
        green, blue, _ = world.sample(x - sp.shift_px[0] * g, y + sp.shift_px[1] * g)
        _, _, z = world.sample(x, y)  # the picture moves, the DSM only by dz_m
        rgba = np.zeros((4, h, w), np.uint8)
        rgba[0] = _red(i)
        rgba[1] = np.clip(np.rint(green), 1, 255)
        rgba[2] = np.clip(np.rint(blue), 1, 255)
        rgba[3] = 255
        rgba[:, ~alpha] = 0
        dsm = np.where(dvalid, z + sp.dz_m, DSM_NODATA).astype(np.float32)
        d = root / f"c{i:04d}" / "ortho"
        d.mkdir(parents=True)
        spec = RasterSpec(w, h, t, sp.crs, 4, "uint8", None, ["red", "green", "blue", "alpha"], 128)
        with CogWriter(d / "ortho.tif", spec) as cw:
            cw.write(0, 0, rgba)
        with CogWriter(d / "dsm.tif", RasterSpec(w, h, t, sp.crs, 1, "float32", DSM_NODATA, ["gray"], 128)) as cw:
            cw.write(0, 0, dsm)
        orthos.append(d / "ortho.tif")
    return orthos, cores, path, world


def _settings() -> Settings:
    return settings_from_mapping({"ortho": {"gsd_m": GSD, "tile_px": 128, "quicklook_px": 400}})


def _read(path: Path) -> tuple[np.ndarray, Any]:
    with rasterio.open(path) as src:
        return src.read(), src.transform


def _expected(out_t: Any, shape: tuple[int, int], orthos: list[Path], cores: list[Any]) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Per output pixel: the chunk the rule picks (-1: none), whether its centre is clear of core edges, chunk data resampled (by offset)."""
    h, w = shape
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    x, y = out_t @ (cols + 0.5, rows + 0.5)
    owner = np.full(shape, -1)
    for i, core in enumerate(cores):
        owner[shapely.contains_xy(core, x, y)] = i
    clear = np.ones(shape, bool)
    for core in cores:
        clear &= ~shapely.contains_xy(core.boundary.buffer(1e-4), x, y)
    data: dict[int, np.ndarray] = {}
    for i, p in enumerate(orthos):
        if not p.is_file():
            continue
        arr, t = _read(p)
        dc = round((t.c - out_t.c) / GSD)
        dr = round((out_t.f - t.f) / GSD)
        full = np.zeros((4, h, w), np.uint8)
        full[:, dr : dr + arr.shape[1], dc : dc + arr.shape[2]] = arr
        data[i] = full
    pick = np.full(shape, -1)
    for i in data:
        pick[(owner == i) & (data[i][3] > 0)] = i
    free = (pick < 0) & (owner >= 0)
    n_other = np.zeros(shape, int)
    for i in data:
        other = free & (owner != i) & (data[i][3] > 0)
        n_other += other
        pick[other] = i
    assert not (n_other > 1).any()  # the layout has no pixel two non-owners could fill (tested on its own below)
    return pick, clear, data


def test_mosaic_takes_owner_then_neighbour_then_nothing(tmp_path: Path) -> None:
    # Chunk 1 lacks data in a disc just past the first cut (chunk 0 saw it) and in its middle (no one did).
    specs = [ChunkSpec(), ChunkSpec(holes=[(CUTS[0] + 2.0, 1.0), (75.0, 1.5)]), ChunkSpec()]
    orthos, cores, path, world = _write_chunks(tmp_path / "chunks", specs)
    out = tmp_path / "ortho"
    written, warnings, summary = mosaic_chunks(orthos, cores, out, _settings())
    assert sorted(p.name for p in written) == ["dsm.tif", "ortho.json", "ortho.tif", "quicklook.png"]
    assert warnings == []
    got, out_t = _read(out / "ortho.tif")
    shape = got.shape[1:]
    # The grid: snapped to the GSD and the union of the chunks' extents.
    assert out_t.a == GSD and out_t.e == -GSD
    assert abs(out_t.c / GSD - round(out_t.c / GSD)) < 1e-6 and abs(out_t.f / GSD - round(out_t.f / GSD)) < 1e-6
    bounds = [rasterio.open(p).bounds for p in orthos]
    assert math.isclose(out_t.c, min(b.left for b in bounds)) and math.isclose(out_t.f, max(b.top for b in bounds))
    assert math.isclose(out_t.c + shape[1] * GSD, max(b.right for b in bounds))
    assert math.isclose(out_t.f - shape[0] * GSD, min(b.bottom for b in bounds))

    pick, clear, data = _expected(out_t, shape, orthos, cores)
    src = np.full(shape, -1)
    for i in range(3):
        src[(got[3] > 0) & (got[0] == _red(i))] = i
    assert ((got[3] > 0) == (src >= 0)).all()  # every pixel with data is one chunk's
    bad = (src != pick) & clear
    assert not bad.any(), f"{bad.sum()} pixels from the wrong chunk"
    # Values are the chosen chunk's own, pixel for pixel (integer offsets, no resampling).
    for i, d in data.items():
        sel = (pick == i) & clear
        assert np.array_equal(got[:, sel], d[:, sel])
    # The rule did all three things here: owner, neighbour (the disc past the cut), nothing (the middle disc).
    line = shapely.LineString(path)
    cols, rows = np.meshgrid(np.arange(shape[1]), np.arange(shape[0]))
    x, y = out_t @ (cols + 0.5, rows + 0.5)
    near_cut_hole = shapely.contains_xy(line.interpolate(CUTS[0] + 2.0).buffer(0.9), x, y)
    mid_hole = shapely.contains_xy(line.interpolate(75.0).buffer(1.4), x, y)
    assert (src[near_cut_hole] == 0).all() and near_cut_hole.sum() > 0.8 * math.pi * 0.9**2 / GSD**2
    assert (got[3][mid_hole] == 0).all() and mid_hole.sum() > 0.8 * math.pi * 1.4**2 / GSD**2
    assert ((src == 1) & shapely.contains_xy(cores[1], x, y)).sum() > 0.9 * ((data[1][3] > 0) & (pick == 1)).sum()
    # Nothing outside the cores, whatever the chunks hold there.
    outside = ~np.any([shapely.contains_xy(c, x, y) for c in cores], axis=0) & clear
    assert not got[3][outside].any()

    # The DSM follows the same rule on its own (wider) validity.
    with rasterio.open(out / "dsm.tif") as d:
        dsm = d.read(1)
        assert d.nodata == DSM_NODATA and d.transform == out_t
    _, _, z = world.sample(x, y)
    has = dsm != DSM_NODATA
    assert np.abs(dsm[has] - z[has]).max() < 1e-3
    assert has[src >= 0].all()  # the DSM reaches wider than the ortho's data
    report = json.loads((out / "ortho.json").read_text())
    assert [s["ortho_px"] for s in report["sources"]] == [int((src == i).sum()) for i in range(3)]
    assert summary["ortho_px"] == int((src >= 0).sum()) and summary["filled_from_neighbours_px"] > 0.8 * math.pi * 0.9**2 / GSD**2
    assert len(report["seams"]) == 2 and all(abs(s["shift_mm"]) < 0.1 * GSD * 1000 for s in report["seams"])
    assert all(abs(s["dz_median_mm"]) < 1.0 for s in report["seams"])


def test_missing_chunk_is_filled_from_neighbours(tmp_path: Path) -> None:
    orthos, cores, path, _ = _write_chunks(tmp_path / "chunks")
    (orthos[1].parent / "ortho.tif").unlink()
    out = tmp_path / "ortho"
    _, warnings, summary = mosaic_chunks(orthos, cores, out, _settings())
    assert len(warnings) == 1 and str(orthos[1]) in warnings[0] and "missing" in warnings[0]
    assert summary["chunks_missing"] == 1
    got, out_t = _read(out / "ortho.tif")
    pick, clear, _ = _expected(out_t, got.shape[1:], orthos, cores)
    src = np.where(got[3] > 0, (got[0].astype(int) - 40) // 60, -1)
    assert not ((src != pick) & clear).any()
    # Core 1 holds chunk 0's data up to 6 m past the first cut and chunk 2's from 6 m before the second, nothing between.
    cols, rows = np.meshgrid(np.arange(got.shape[2]), np.arange(got.shape[1]))
    x, y = out_t @ (cols + 0.5, rows + 0.5)
    s = _chainage(x, y)
    in1 = shapely.contains_xy(cores[1], x, y) & (got[3] > 0)
    assert (src[in1 & (s < CUTS[0] + OVERLAP - 0.2)] == 0).all() and (src[in1 & (s > CUTS[1] - OVERLAP + 0.2)] == 2).all()
    assert not got[3][shapely.contains_xy(cores[1], x, y) & (s > CUTS[0] + OVERLAP + 0.2) & (s < CUTS[1] - OVERLAP - 0.2)].any()
    sources = json.loads((out / "ortho.json").read_text())["sources"]
    assert [x["present"] for x in sources] == [True, False, True]
    assert sources[1]["core_filled_from_neighbours_px"] == summary["filled_from_neighbours_px"] == int(in1.sum())
    assert sources[0]["core_filled_from_neighbours_px"] == 0 == sources[2]["core_filled_from_neighbours_px"]


def test_seam_check_measures_shift_and_height(tmp_path: Path) -> None:
    # Chunk 1 drawn 2.3 px east and 1.1 px south of the truth, 30 mm high.
    specs = [ChunkSpec(), ChunkSpec(shift_px=(2.3, 1.1), dz_m=0.03), ChunkSpec()]
    orthos, cores, _, _ = _write_chunks(tmp_path / "chunks", specs)
    out = tmp_path / "ortho"
    _, warnings, summary = mosaic_chunks(orthos, cores, out, _settings())
    seams = json.loads((out / "ortho.json").read_text())["seams"]
    px = GSD * 1000
    first, second = seams
    assert first["chunks"] == [0, 1] and second["chunks"] == [1, 2]
    assert abs(first["shift_e_mm"] - 2.3 * px) < 0.2 * px and abs(first["shift_n_mm"] + 1.1 * px) < 0.2 * px
    assert abs(second["shift_e_mm"] + 2.3 * px) < 0.2 * px and abs(second["shift_n_mm"] - 1.1 * px) < 0.2 * px
    assert abs(first["dz_median_mm"] - 30.0) < 1.0 and abs(second["dz_median_mm"] + 30.0) < 1.0
    assert first["overlap_px"] > 0.8 * (2 * OVERLAP) * 8.0 / GSD**2
    # 2.55 px = 128 mm > ortho.seam_tolerance_m 0.05: both seams are reported.
    assert len(warnings) == 2 and all("seam" in w and "seam_tolerance_m" in w for w in warnings)
    assert summary["seam_max_shift_mm"] == pytest.approx(math.hypot(2.3, 1.1) * px, abs=0.2 * px)


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        (ChunkSpec(gsd=2 * GSD), "GSD"),
        (ChunkSpec(phase_px=0.5), "offset east by"),
        (ChunkSpec(crs="EPSG:32637"), "CRS"),
    ],
)
def test_mismatched_grids_refused(tmp_path: Path, spec: ChunkSpec, words: str) -> None:
    orthos, cores, _, _ = _write_chunks(tmp_path / "chunks", [ChunkSpec(), ChunkSpec(), spec])
    out = tmp_path / "ortho"
    out.mkdir()
    (out / "ortho.tif").write_bytes(b"previous")
    with pytest.raises(ProcessingError) as info:
        mosaic_chunks(orthos, cores, out, _settings())
    msg = str(info.value)
    assert words in msg and str(orthos[2]) in msg and "\n" not in msg
    assert (out / "ortho.tif").read_bytes() == b"previous" and sorted(p.name for p in out.iterdir()) == ["ortho.tif"]


def test_output_is_a_valid_cog(tmp_path: Path) -> None:
    orthos, cores, _, _ = _write_chunks(tmp_path / "chunks")
    out = tmp_path / "ortho"
    mosaic_chunks(orthos, cores, out, _settings())
    for name, count in (("ortho.tif", 4), ("dsm.tif", 1)):
        with rasterio.open(out / name) as src:
            assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
            assert src.count == count and src.crs.to_epsg() == 32636
            assert src.block_shapes[0] == (128, 128) and src.profile["tiled"]
            assert src.overviews(1)[:3] == [2, 4, 8]
    with rasterio.open(out / "ortho.tif") as src:
        assert [c.name for c in src.colorinterp] == ["red", "green", "blue", "alpha"]
    img = cv2.imread(str(out / "quicklook.png"), cv2.IMREAD_UNCHANGED)
    assert img is not None and max(img.shape[:2]) == 400 and img[..., 3].any()


def test_all_chunks_missing_refused(tmp_path: Path) -> None:
    path = _path()
    cores = _cores(path)
    with pytest.raises(ProcessingError, match="no chunk has an ortho.tif"):
        mosaic_chunks([tmp_path / f"c{i}" / "ortho.tif" for i in range(3)], cores, tmp_path / "ortho", _settings())
    assert not (tmp_path / "ortho").exists()


def test_select_sources_prefers_the_nearest_core() -> None:
    # A 10 x 20 window owned by core 0, which has no data; chunks 1 (west) and 2 (east) both have data everywhere.
    t = Affine(1.0, 0, 0.0, 0, -1.0, 10.0)
    cores = [shapely.box(0, 0, 20, 10), shapely.box(-30, 0, 0, 10), shapely.box(20, 0, 50, 10)]
    owner = np.zeros((10, 20), np.int32)
    owner[:, :2] = -1  # outside every core: nothing, even where chunks have data
    ones = np.ones((10, 20), bool)
    src = select_sources(owner, [0, 1, 2], [np.zeros_like(ones), ones, ones], cores, t)
    assert (src[:, :2] == -1).all()
    assert (src[:, 2:10] == 1).all() and (src[:, 10:] == 2).all()
    # The owner wins where it has data.
    own = np.zeros_like(ones)
    own[:, 5] = True
    src = select_sources(owner, [0, 1, 2], [own, ones, ones], cores, t)
    assert (src[:, 5] == 0).all()


def test_align_grids_offsets() -> None:
    a = Affine(0.01, 0, 1000.00, 0, -0.01, 2000.00)
    b = Affine(0.01, 0, 1000.00 + 37 * 0.01, 0, -0.01, 2000.00 + 5 * 0.01)
    grid, offsets = align_grids(["a", "b"], [a, b], [(100, 50), (100, 50)])
    assert offsets == [(0, 5), (37, 0)] and (grid.width, grid.height) == (137, 55)
    assert grid.x0 == a.c and grid.y0 == b.f


def test_missing_dsm_keeps_the_ortho(tmp_path: Path) -> None:
    orthos, cores, _, _ = _write_chunks(tmp_path / "chunks")
    (orthos[1].parent / "dsm.tif").unlink()
    out = tmp_path / "ortho"
    _, warnings, _ = mosaic_chunks(orthos, cores, out, _settings())
    assert len(warnings) == 1 and str(orthos[1].parent / "dsm.tif") in warnings[0]
    got, out_t = _read(out / "ortho.tif")
    with rasterio.open(out / "dsm.tif") as d:
        dsm = d.read(1)
    cols, rows = np.meshgrid(np.arange(got.shape[2]), np.arange(got.shape[1]))
    x, y = out_t @ (cols + 0.5, rows + 0.5)
    s = _chainage(x, y)
    mid = shapely.contains_xy(cores[1], x, y) & (s > CUTS[0] + OVERLAP + 1) & (s < CUTS[1] - OVERLAP - 1)
    assert (got[0][mid & (got[3] > 0)] == _red(1)).all() and (got[3][mid] > 0).sum() > 1000  # the ortho is chunk 1's
    assert (dsm[mid] == DSM_NODATA).all()  # its DSM is gone: nothing there but what the neighbours reach
    assert (dsm[shapely.contains_xy(cores[1], x, y) & (got[3] > 0) & (s < CUTS[0] + OVERLAP - 1)] != DSM_NODATA).all()
