"""Cloud Optimized GeoTIFFs written tile by tile (rasterio / GDAL).

A raster is written block by block into a tiled GeoTIFF under a temporary
name (``SPARSE_OK``: blocks never written hold nodata and take no space),
each block also averaged into the overview levels as it comes (see
:class:`CogWriter`); then GDAL's ``COG`` driver copies base and overviews to
a second temporary name, which is renamed onto the target.  Peak memory is therefore one block of the caller's
plus GDAL's block cache (bounded by :data:`GDAL_CACHE_MB`), whatever the
raster's size.

The contract of the orthophoto (read by ``detect``): RGBA ``uint8``, band 4
alpha (0 = no data), DEFLATE, internal overviews, the project CRS as WKT.  The
DSM: one ``float32`` band with ``nodata`` set.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.io.atomic import atomic_path

__all__ = ["GDAL_CACHE_MB", "CogWriter", "RasterSpec", "write_cog"]

#: GDAL block cache while writing (MB): keeps peak memory independent of the raster size.
GDAL_CACHE_MB = 64


@dataclass(frozen=True)
class RasterSpec:
    """Grid, bands and encoding of a raster to write.

    Attributes
    ----------
    width, height
        Size in pixels.
    transform
        Affine ``(a, b, c, d, e, f)`` as rasterio's ``Affine`` (pixel corner to CRS).
    crs
        Anything rasterio's ``CRS.from_user_input`` takes (``EPSG:32636``, WKT).
    count
        Number of bands.
    dtype
        ``uint8``, ``float32`` ...
    nodata
        Nodata value (None: none, e.g. for RGBA whose alpha says it).
    colorinterp
        Colour interpretation per band: ``red``, ``green``, ``blue``, ``alpha``, ``gray``.
    block
        Tile side in pixels (a multiple of 16).
    """

    width: int
    height: int
    transform: Any
    crs: str
    count: int
    dtype: str
    nodata: float | None
    colorinterp: Sequence[str]
    block: int = 512


def _overview_factors(width: int, height: int, block: int) -> list[int]:
    """Factors 2, 4, 8 ... until the smallest overview fits in one block, at most ``block`` itself.

    Capping at the block size keeps every block's overview piece whole
    pixels (blocks start at multiples of ``block``).
    """
    factors = []
    f = 2
    while max(width, height) / (f // 2) > block and f <= block:
        factors.append(f)
        f *= 2
    return factors


def _halve(data: NDArray[np.float32], weight: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """2×2 weighted average of ``(h, w, count)`` weight-premultiplied data and of its ``(h, w)`` weights.

    Odd edges are padded with weight 0.  Returns the halved premultiplied
    data and the halved (mean) weights.
    """
    import cv2

    h, w = weight.shape
    ph, pw = h % 2, w % 2
    if ph or pw:
        # OpenCV keeps float32, so np.asarray only narrows the stubs' MatLike (no copy).
        data = np.asarray(cv2.copyMakeBorder(data, 0, ph, 0, pw, cv2.BORDER_CONSTANT, value=0), dtype=np.float32)
        weight = np.asarray(cv2.copyMakeBorder(weight, 0, ph, 0, pw, cv2.BORDER_CONSTANT, value=0), dtype=np.float32)
        h, w = h + ph, w + pw
    size = (w // 2, h // 2)
    out = np.asarray(cv2.resize(data, size, interpolation=cv2.INTER_AREA), dtype=np.float32)
    if out.ndim == 2:
        out = out[..., None]
    return out, np.asarray(cv2.resize(weight, size, interpolation=cv2.INTER_AREA), dtype=np.float32)


_VRT_TYPES = {"uint8": "Byte", "float32": "Float32", "uint16": "UInt16", "int16": "Int16", "float64": "Float64"}


class CogWriter:
    """Write a Cloud Optimized GeoTIFF block by block; it appears at ``path`` only on success.

    Use as a context manager: ``write`` pieces inside the block; on a clean
    exit the COG is assembled and renamed onto ``path``; on an exception
    nothing is left behind and ``path`` is untouched.

    Each written piece is also averaged down into the overview levels right
    away (weighted by alpha, or by the nodata mask), so building the
    overviews costs in proportion to the area written, not to the raster's
    bounding box (a diagonal corridor's box is mostly empty).  The levels
    are staged as sparse GeoTIFFs, tied to the base by a VRT with explicit
    ``Overview`` elements, and GDAL's COG driver copies that with
    ``OVERVIEWS=FORCE_USE_EXISTING``.  Pieces must start at multiples of
    ``spec.block`` (or be the raster's last row/column of blocks).

    Parameters
    ----------
    path
        Target file (``.tif``).
    spec
        Grid, bands and encoding.
    """

    def __init__(self, path: str | os.PathLike[str], spec: RasterSpec) -> None:
        self.path = Path(path)
        self.spec = spec
        self.factors = _overview_factors(spec.width, spec.height, spec.block)
        self._alpha = [c.lower() for c in spec.colorinterp][-1:] == ["alpha"]
        self._dsts: list[Any] = []
        self._files: list[Path] = []
        self._work: tempfile.TemporaryDirectory[str] | None = None
        self._env: Any = None

    def _profile(self, factor: int) -> dict[str, Any]:
        from rasterio.crs import CRS

        spec = self.spec
        # Staging is read once by the COG copy: fast ZSTD, no predictor (the final file has one).
        profile = {
            "driver": "GTiff", "width": -(-spec.width // factor), "height": -(-spec.height // factor),
            "count": spec.count, "dtype": spec.dtype, "crs": CRS.from_user_input(spec.crs),
            "transform": spec.transform @ spec.transform.scale(factor, factor), "nodata": spec.nodata, "tiled": True,
            "blockxsize": spec.block, "blockysize": spec.block, "compress": "zstd", "zstd_level": 1, "predictor": 1,
            "sparse_ok": True, "bigtiff": "if_safer", "interleave": "pixel",
        }
        if self._alpha and spec.count == 4:
            profile.update(photometric="rgb", alpha="yes")
        return profile

    def __enter__(self) -> CogWriter:
        import rasterio
        from rasterio.enums import ColorInterp

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._env = rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB)
        self._env.__enter__()
        self._work = tempfile.TemporaryDirectory(prefix=f".{self.path.stem}.", dir=self.path.parent)
        for factor in [1, *self.factors]:
            f = Path(self._work.name) / f"level{factor}.tif"
            dst = rasterio.open(f, "w", **self._profile(factor))
            dst.colorinterp = [getattr(ColorInterp, c.lower()) for c in self.spec.colorinterp]
            self._dsts.append(dst)
            self._files.append(f)
        return self

    def write(self, col: int, row: int, data: NDArray[np.generic]) -> None:
        """Write ``data`` (``(count, h, w)``, or ``(h, w)`` for one band) with its top-left pixel at ``(col, row)``."""
        from rasterio.windows import Window

        arr = np.asarray(data, dtype=self.spec.dtype)
        if arr.ndim == 2:
            arr = arr[None]
        _, h, w = arr.shape
        self._dsts[0].write(arr, window=Window(col, row, w, h))
        if not self.factors:
            return
        if col % self.factors[-1] or row % self.factors[-1]:
            raise ValueError(f"block at ({col}, {row}) does not start at a multiple of {self.factors[-1]}")
        if self._alpha:
            weight = arr[-1].astype(np.float32) * np.float32(1 / 255)
            bands = arr[:-1]
        elif self.spec.nodata is not None:
            weight = (arr[0] != self.spec.nodata).astype(np.float32)
            bands = arr
        else:
            weight = np.ones((h, w), np.float32)
            bands = arr
        # (h, w, count) premultiplied by the weight: each level is then a plain area average.
        level = np.ascontiguousarray(np.moveaxis(bands, 0, -1), dtype=np.float32)
        if self.spec.nodata is not None and not self._alpha:
            level[weight == 0] = 0.0
        level *= weight[..., None]
        kind = np.dtype(self.spec.dtype).kind
        for k, factor in enumerate(self.factors, start=1):
            level, weight = _halve(level, weight)
            safe = np.where(weight > 0, weight, np.float32(1.0))
            mean = np.moveaxis(level / safe[..., None], -1, 0)
            if self._alpha:
                out = np.concatenate([mean, weight[None] * np.float32(255)])
            elif self.spec.nodata is not None:
                out = np.where(weight[None] > 0, mean, np.float32(self.spec.nodata))
            else:
                out = mean
            if kind in "ui":
                info = np.iinfo(self.spec.dtype)
                out = np.clip(np.rint(out), info.min, info.max)
            _, oh, ow = out.shape
            self._dsts[k].write(out.astype(self.spec.dtype), window=Window(col // factor, row // factor, ow, oh))

    def _vrt(self) -> Path:
        """A VRT of the base level with the staged levels as its overviews."""
        from xml.sax.saxutils import escape

        spec = self.spec
        t = spec.transform
        from rasterio.crs import CRS

        wkt = CRS.from_user_input(spec.crs).to_wkt()
        bands = []
        for b in range(1, spec.count + 1):
            ovr = "".join(
                f"<Overview><SourceFilename relativeToVRT=\"0\">{escape(str(f))}</SourceFilename><SourceBand>{b}</SourceBand></Overview>"
                for f in self._files[1:]
            )
            nodata = f"<NoDataValue>{spec.nodata!r}</NoDataValue>" if spec.nodata is not None else ""
            bands.append(
                f'<VRTRasterBand dataType="{_VRT_TYPES[spec.dtype]}" band="{b}">{nodata}'
                f"<ColorInterp>{spec.colorinterp[b - 1].capitalize()}</ColorInterp>"
                f"<SimpleSource><SourceFilename relativeToVRT=\"0\">{escape(str(self._files[0]))}</SourceFilename>"
                f"<SourceBand>{b}</SourceBand></SimpleSource>{ovr}</VRTRasterBand>"
            )
        xml = (
            f'<VRTDataset rasterXSize="{spec.width}" rasterYSize="{spec.height}"><SRS>{escape(wkt)}</SRS>'
            f"<GeoTransform>{t.c!r}, {t.a!r}, {t.b!r}, {t.f!r}, {t.d!r}, {t.e!r}</GeoTransform>{''.join(bands)}</VRTDataset>"
        )
        assert self._work is not None  # made by __enter__
        path = Path(self._work.name) / "levels.vrt"
        path.write_text(xml, encoding="utf-8")
        return path

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        import rasterio.shutil

        try:
            for dst in self._dsts:
                dst.close()
            if exc_type is None:
                spec = self.spec
                with atomic_path(self.path) as tmp:
                    opts = {"COMPRESS": "DEFLATE", "LEVEL": "1", "PREDICTOR": "YES", "BLOCKSIZE": str(spec.block), "BIGTIFF": "IF_SAFER",
                            "SPARSE_OK": "TRUE", "NUM_THREADS": "ALL_CPUS", "OVERVIEWS": "FORCE_USE_EXISTING" if self.factors else "NONE"}
                    rasterio.shutil.copy(self._vrt() if self.factors else self._files[0], tmp, driver="COG", **opts)
        finally:
            assert self._work is not None
            self._work.cleanup()
            self._env.__exit__(None, None, None)


def write_cog(
    path: str | os.PathLike[str],
    spec: RasterSpec,
    blocks: Iterable[tuple[tuple[int, int], NDArray[np.generic]]],
) -> Path:
    """Write a Cloud Optimized GeoTIFF from blocks, atomically (see :class:`CogWriter`).

    Parameters
    ----------
    path
        Target file (``.tif``); replaced only when everything succeeded.
    spec
        Grid, bands and encoding.
    blocks
        ``((col_off, row_off), array (count, h, w))`` pieces, each written
        once, in any order; parts never written are nodata (alpha 0).
    """
    with CogWriter(path, spec) as writer:
        for (col, row), data in blocks:
            writer.write(col, row, data)
    return Path(path)
