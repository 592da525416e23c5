"""Window reads of many GeoTIFFs at once, with only a few of them open at a time.

For mosaicking: a corridor cut into chunks has one ortho (and DSM) per chunk,
and a tile of the mosaic needs windows of two or three of them.  :func:`raster_meta`
reads a raster's grid without keeping it open; :class:`WindowReader` opens files
on demand and keeps at most ``max_open`` of them (least recently used closed
first), so neither file handles nor GDAL's per-dataset state grow with the number
of chunks.  Reads are clipped to the raster: what lies outside is ``fill``.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.errors import InputError

__all__ = ["DSM_NODATA", "RasterMeta", "WindowReader", "raster_meta", "write_quicklook"]

#: Nodata value of an ortho's dsm.tif (the ortho stage's and the chunks' mosaic).
DSM_NODATA = -9999.0


@dataclass(frozen=True)
class RasterMeta:
    """Grid and bands of a raster file.

    Attributes
    ----------
    path
        The file.
    crs
        CRS as ``EPSG:XXXX`` when it has a code, else WKT; None when the file has none.
    crs_wkt
        The CRS as WKT (for exact comparison); None when the file has none.
    width, height
        Size in pixels.
    transform
        Affine pixel → world transform (``rasterio.Affine``).
    count
        Number of bands.
    dtype
        Pixel type of band 1.
    nodata
        Nodata value of band 1 (None: none).
    """

    path: Path
    crs: str | None
    crs_wkt: str | None
    width: int
    height: int
    transform: Any
    count: int
    dtype: str
    nodata: float | None


def raster_meta(path: str | os.PathLike[str]) -> RasterMeta:
    """Read a raster's grid and bands (the file is closed again).

    Raises
    ------
    InputError
        Missing or not a raster GDAL can read.
    """
    import rasterio
    from rasterio.errors import RasterioIOError

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such raster", hint="rerun the stage that writes it")
    try:
        with rasterio.open(p) as src:
            crs = None
            wkt = None
            if src.crs is not None:
                epsg = src.crs.to_epsg()
                wkt = src.crs.to_wkt()
                crs = f"EPSG:{epsg}" if epsg else wkt
            return RasterMeta(p, crs, wkt, int(src.width), int(src.height), src.transform, int(src.count), str(src.dtypes[0]),
                              None if src.nodata is None else float(src.nodata))
    except RasterioIOError:
        raise InputError(f"{p}: not a raster GDAL can read", hint="rerun the stage that writes it") from None


class WindowReader:
    """Clipped window reads of several rasters, at most ``max_open`` open at once (use as a context manager).

    Parameters
    ----------
    max_open
        Most datasets held open; the least recently used is closed first.
    """

    def __init__(self, max_open: int = 8) -> None:
        self.max_open = max(1, int(max_open))
        self._open: OrderedDict[Path, Any] = OrderedDict()

    def _dataset(self, path: Path) -> Any:
        import rasterio
        from rasterio.errors import RasterioIOError

        ds = self._open.get(path)
        if ds is not None:
            self._open.move_to_end(path)
            return ds
        try:
            ds = rasterio.open(path)
        except RasterioIOError:
            raise InputError(f"{path}: not a raster GDAL can read", hint="rerun the stage that writes it") from None
        self._open[path] = ds
        while len(self._open) > self.max_open:
            _, old = self._open.popitem(last=False)
            old.close()
        return ds

    def read(
        self, path: str | os.PathLike[str], col: int, row: int, width: int, height: int, fill: float = 0,
        out_shape: tuple[int, int] | None = None,
    ) -> NDArray[Any]:
        """Read all bands of a window, clipped to the raster (outside: ``fill``).

        Parameters
        ----------
        path
            The raster.
        col, row
            Top-left pixel of the window in the raster's own grid (may lie outside it).
        width, height
            Window size in pixels.
        fill
            Value of the pixels outside the raster.
        out_shape
            ``(h, w)`` to read the window decimated (through the overviews, nearest
            neighbour); the window must then lie inside the raster.

        Returns
        -------
        ``(count, height, width)`` (or ``(count, *out_shape)``) array of the raster's type.
        """
        from rasterio.windows import Window

        ds = self._dataset(Path(path))
        if out_shape is not None:
            return ds.read(window=Window(col, row, width, height), out_shape=(ds.count, *out_shape))
        out = np.full((ds.count, height, width), fill, dtype=ds.dtypes[0])
        c0, r0 = max(0, col), max(0, row)
        c1, r1 = min(ds.width, col + width), min(ds.height, row + height)
        if c1 > c0 and r1 > r0:
            out[:, r0 - row : r1 - row, c0 - col : c1 - col] = ds.read(window=Window(c0, r0, c1 - c0, r1 - r0))
        return out

    def close(self) -> None:
        """Close every open dataset."""
        while self._open:
            _, ds = self._open.popitem()
            ds.close()

    def __enter__(self) -> WindowReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_quicklook(ortho: Path, out: Path, size: int) -> None:
    """Write a downsampled PNG of an RGBA ortho, read through its overviews (memory stays small).

    Parameters
    ----------
    ortho
        An RGBA GeoTIFF (``ortho.tif``).
    out
        The PNG to write (nothing is written if OpenCV cannot encode it).
    size
        Longest side of the PNG (px); an ortho smaller than that keeps its size.
    """
    import cv2
    import rasterio

    with rasterio.open(ortho) as src:
        f = max(1.0, max(src.width, src.height) / size)
        w, h = max(1, int(round(src.width / f))), max(1, int(round(src.height / f)))
        data = src.read(out_shape=(4, h, w), resampling=rasterio.enums.Resampling.average)
    bgra = np.moveaxis(data[[2, 1, 0, 3]], 0, 2)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgra))
    if ok:
        out.write_bytes(buf.tobytes())
