"""Cloud Optimized GeoTIFF writing: layout, georeferencing, overviews from the blocks, atomicity."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from railsight.io.cog import CogWriter, RasterSpec, write_cog


def _spec(count: int = 4, dtype: str = "uint8", nodata: float | None = None, w: int = 1300, h: int = 1100) -> RasterSpec:
    interp = ["red", "green", "blue", "alpha"] if count == 4 else ["gray"]
    return RasterSpec(w, h, from_origin(330000.0, 3330100.0, 0.01, 0.01), "EPSG:32636", count, dtype, nodata, interp, 256)


def test_rgba_cog_round_trip_and_overviews(tmp_path) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    blocks = {}
    for row in range(0, 1100, 256):
        for col in range(0, 1300, 256):
            if (row, col) == (256, 512):
                continue  # never written: no data
            h, w = min(256, 1100 - row), min(256, 1300 - col)
            a = rng.integers(0, 256, (4, h, w), dtype=np.uint8)
            a[3] = np.where(a[3] > 60, 255, 0)
            a[:3, a[3] == 0] = 0
            blocks[(col, row)] = a
    path = write_cog(tmp_path / "o.tif", _spec(), blocks.items())
    with rasterio.open(path) as src:
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.crs.to_epsg() == 32636 and src.transform.a == 0.01
        assert [c.name for c in src.colorinterp] == ["red", "green", "blue", "alpha"]
        assert src.overviews(1) == [2, 4, 8]
        full = src.read()
        for (col, row), a in blocks.items():
            assert np.array_equal(full[:, row : row + a.shape[1], col : col + a.shape[2]], a)
        assert not full[3, 256:512, 512:768].any()
        ov = src.read(out_shape=(4, 550, 650))  # the factor-2 overview
    # Alpha-weighted 2x2 means: only covered cells contribute to the colour.
    a = full[:, :256, :256].astype(float)
    wgt = a[3] / 255
    num = (a[0] * wgt).reshape(128, 2, 128, 2).sum(axis=(1, 3))
    den = wgt.reshape(128, 2, 128, 2).sum(axis=(1, 3))
    want = np.where(den > 0, num / np.maximum(den, 1e-9), 0)
    assert np.abs(ov[0, :128, :128] - want).max() <= 1.0
    assert np.abs(ov[3, :128, :128] - den / 4 * 255).max() <= 1.0


def test_dsm_cog_with_nodata(tmp_path) -> None:  # type: ignore[no-untyped-def]
    z = np.full((256, 256), 20.5, np.float32)
    z[:, :128] = -9999.0
    path = write_cog(tmp_path / "d.tif", _spec(1, "float32", -9999.0, 512, 512), [((0, 0), z)])
    with rasterio.open(path) as src:
        assert src.nodata == -9999.0 and src.dtypes == ("float32",)
        assert src.overviews(1) == [2]
        ov = src.read(1, out_shape=(256, 256))
        assert np.all(ov[:128, :64] == -9999.0) and np.allclose(ov[:128, 64:128], 20.5)
        assert np.all(src.read(1)[300:, 300:] == -9999.0)  # never written


def test_failure_leaves_no_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    target = tmp_path / "o.tif"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with CogWriter(target, _spec()) as w:
            w.write(0, 0, np.zeros((4, 256, 256), np.uint8))
            raise RuntimeError("interrupted")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.tif"]
