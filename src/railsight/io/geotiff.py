"""Georeferenced rasters (orthophotos) read by window, and a small GeoTIFF writer.

Reading (:class:`OrthoReader`) accepts what an orthophoto usually is:

* RGBA uint8 (the project's ``ortho/ortho.tif``: band 4 alpha, 0 = no data),
* RGB with or without a nodata value or an internal mask,
* one gray band,

8- or 16-bit (16-bit is scaled to 8).  Validity comes from the alpha band,
else the dataset mask (which GDAL derives from nodata or a mask band).  The
CRS is checked on opening: a raster without one, or in a geographic CRS
(degrees) or a CRS not in metres, is refused with a one-line message, unless a
projected CRS to reproject to is given (then reading goes through a GDAL warped
VRT, bilinear).

Writing (:func:`write_geotiff`) is for simulated orthos and small products:
tiled, deflate-compressed, written to a temporary name and renamed.  The
project's cloud-optimised writer lives elsewhere (``io/cog.py``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.errors import FormatError, InputError, ParameterError
from railsight.io.atomic import atomic_path

__all__ = ["OrthoReader", "RasterInfo", "write_geotiff"]


@dataclass(frozen=True)
class RasterInfo:
    """What a reader knows about its raster.

    Attributes
    ----------
    path
        The file.
    crs
        CRS as ``EPSG:XXXX`` when it has a code, else WKT.
    width, height
        Size in pixels (of the reprojected grid when reprojecting).
    transform
        Affine pixel → world transform (``rasterio.Affine``), north-up or not.
    gsd_m
        Ground sample distance in metres (mean of the two pixel sides).
    layout
        ``"rgba"``, ``"rgb"`` or ``"gray"``.
    reprojected_from
        The file's own CRS when reading through a reprojection, else None.
    stretch
        16-bit rasters: the ``(low, high)`` levels read as 0 and 255 (the
        0.1st and 99.9th percentiles of the data, from a decimated read:
        a 16-bit export often fills only 12 bits or a narrow part of the
        range); None for 8-bit.
    """

    path: Path
    crs: str
    width: int
    height: int
    transform: Any
    gsd_m: float
    layout: str
    reprojected_from: str | None = None
    stretch: tuple[float, float] | None = None


def _crs_text(crs: Any) -> str:
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.to_wkt()


class OrthoReader:
    """Window reads of a georeferenced orthophoto (use as a context manager).

    Parameters
    ----------
    path
        The raster (GeoTIFF/COG, or anything GDAL opens).
    reproject_to
        A projected CRS (``EPSG:XXXX``) to read the raster in when its own CRS is
        geographic or not in metres; None: refuse such a raster.

    Raises
    ------
    InputError
        Missing or unreadable file, no CRS, a geographic / non-metric CRS
        without ``reproject_to``.
    FormatError
        A band layout or data type that is not an orthophoto.
    """

    def __init__(self, path: str | os.PathLike[str], reproject_to: str | None = None) -> None:
        import rasterio
        from rasterio.errors import RasterioIOError

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such orthophoto", hint="give a GeoTIFF with a projected CRS")
        try:
            self._src = rasterio.open(self.path)
        except RasterioIOError:
            raise InputError(f"{self.path}: not a raster GDAL can read", hint="give a GeoTIFF orthophoto") from None
        self._ds: Any = self._src
        self._vrt: Any = None
        try:
            self.info = self._check_and_open(reproject_to)
        except BaseException:
            self.close()
            raise

    def _check_and_open(self, reproject_to: str | None) -> RasterInfo:
        from pyproj import CRS

        src = self._src
        if src.count not in (1, 3, 4):
            raise FormatError(
                f"{self.path}: {src.count} bands; an orthophoto has 1 (gray), 3 (RGB) or 4 (RGBA)",
                hint="export the ortho as RGB or RGBA",
            )
        if src.dtypes[0] not in ("uint8", "uint16"):
            raise FormatError(f"{self.path}: pixel type {src.dtypes[0]}; expected 8- or 16-bit", hint="export as 8-bit")
        if src.crs is None:
            raise InputError(
                f"{self.path}: the raster has no CRS (not georeferenced)",
                hint="assign its CRS in GIS (e.g. gdal_edit.py -a_srs EPSG:XXXX) and try again",
            )
        own = CRS.from_user_input(src.crs.to_wkt())
        metric = own.is_projected and all(
            abs(ax.unit_conversion_factor - 1.0) < 1e-9 for ax in own.axis_info if ax.direction in ("east", "north")
        )
        reprojected_from = None
        if not metric:
            what = "a geographic CRS (degrees)" if own.is_geographic else "a CRS not in metres"
            if reproject_to is None:
                raise InputError(
                    f"{self.path}: the raster is in {what} ({_crs_text(src.crs)}); rails and gauge need metres",
                    hint="reproject it, or pass --reproject EPSG:XXXX (setting detect.reproject_crs)",
                )
            self._open_vrt(reproject_to)
            reprojected_from = _crs_text(src.crs)
        elif reproject_to is not None and CRS.from_user_input(reproject_to) != own:
            self._open_vrt(reproject_to)
            reprojected_from = _crs_text(src.crs)
        ds = self._ds
        t = ds.transform
        gsd = 0.5 * (math.hypot(t.a, t.d) + math.hypot(t.b, t.e))
        layout = {1: "gray", 3: "rgb", 4: "rgba"}[src.count]
        info = RasterInfo(self.path, _crs_text(ds.crs), int(ds.width), int(ds.height), t, gsd, layout, reprojected_from)
        if src.dtypes[0] == "uint16":
            info = replace(info, stretch=self._stretch_16(info))
        return info

    def _stretch_16(self, info: RasterInfo) -> tuple[float, float]:
        """The 0.1-99.9 % levels of a 16-bit raster's data bands (one decimated read, at most 1024 px a side)."""
        ds = self._ds
        scale = max(1.0, max(info.width, info.height) / 1024.0)
        shape = (max(1, int(round(info.height / scale))), max(1, int(round(info.width / scale))))
        data = ds.read(out_shape=(ds.count, *shape))
        if info.layout == "rgba":
            ok = data[3] > 0
        else:
            ok = ds.read_masks(1, out_shape=shape) > 0
        bands = data[: 1 if info.layout == "gray" else 3]
        vals = bands[:, ok].ravel()
        if vals.size == 0:
            return 0.0, 65535.0
        lo, hi = np.percentile(vals, [0.1, 99.9])
        return float(lo), float(max(hi, lo + 1.0))

    def _open_vrt(self, crs: str) -> None:
        from pyproj import CRS
        from rasterio.crs import CRS as RioCRS
        from rasterio.enums import Resampling
        from rasterio.vrt import WarpedVRT

        target = CRS.from_user_input(crs)
        if not target.is_projected:
            raise ParameterError(f"--reproject {crs}: not a projected CRS", hint="give a metric CRS such as a UTM zone")
        self._vrt = WarpedVRT(self._src, crs=RioCRS.from_user_input(crs), resampling=Resampling.bilinear)
        self._ds = self._vrt

    # ------------------------------------------------------------------ reads
    def read(self, col: int, row: int, width: int, height: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Read a window (clipped to the raster; outside is invalid).

        Parameters
        ----------
        col, row
            Top-left pixel of the window (may lie outside the raster).
        width, height
            Window size in pixels.

        Returns
        -------
        rgb
            ``(height, width, 3)`` uint8 (gray is replicated into three bands).
        valid
            ``(height, width)`` bool: pixels with data.
        """
        return self._read(col, row, width, height, None)

    def read_overview(self, max_side: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_], float]:
        """The whole raster decimated to at most ``max_side`` pixels on its long side.

        Returns ``(rgb, valid, scale)`` where ``scale`` is full-resolution pixels per overview pixel.
        """
        info = self.info
        scale = max(1.0, max(info.width, info.height) / float(max_side))
        w = max(1, int(round(info.width / scale)))
        h = max(1, int(round(info.height / scale)))
        rgb, valid = self._read(0, 0, info.width, info.height, (h, w))
        return rgb, valid, scale

    def _read(
        self, col: int, row: int, width: int, height: int, out_shape: tuple[int, int] | None
    ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        from rasterio.windows import Window

        ds = self._ds
        c0, r0 = max(0, col), max(0, row)
        c1, r1 = min(self.info.width, col + width), min(self.info.height, row + height)
        shape = out_shape if out_shape is not None else (height, width)
        rgb = np.zeros((*shape, 3), np.uint8)
        valid = np.zeros(shape, bool)
        if c1 <= c0 or r1 <= r0:
            return rgb, valid
        if out_shape is not None:
            c0, r0, c1, r1 = 0, 0, self.info.width, self.info.height
        win = Window(c0, r0, c1 - c0, r1 - r0)
        kw: dict[str, Any] = {"window": win}
        if out_shape is not None:
            kw["out_shape"] = (ds.count, *out_shape)
        data = ds.read(**kw)
        layout = self.info.layout
        if self._src.dtypes[0] == "uint16":
            lo, hi = self.info.stretch or (0.0, 65535.0)
            alpha = data[3] if layout == "rgba" else None
            data = np.clip((data.astype(np.float32) - np.float32(lo)) * np.float32(255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)
            if alpha is not None:
                data[3] = np.where(alpha > 0, 255, 0).astype(np.uint8)
        if layout == "rgba":
            ok = data[3] > 0
            bands = data[:3]
        else:
            mkw = dict(kw)
            if out_shape is not None:
                mkw["out_shape"] = (1, *out_shape)
            mask = ds.read_masks(1, **mkw)
            ok = mask > 0
            bands = data if layout == "rgb" else np.repeat(data[:1], 3, axis=0)
        import cv2

        # bands-last, faster than a numpy transpose; uint8 already (16-bit data was scaled above), so no copy
        img = np.asarray(cv2.merge([np.ascontiguousarray(b) for b in bands]), dtype=np.uint8)
        if layout != "rgba" and not ok.all():
            img[~ok] = 0  # nodata pixels carry the nodata value; RGBA's are zero already or ignored by mask
        if out_shape is not None or (c0, r0, c1, r1) == (col, row, col + width, row + height):
            return img, ok
        rgb[r0 - row : r1 - row, c0 - col : c1 - col] = img
        valid[r0 - row : r1 - row, c0 - col : c1 - col] = ok
        return rgb, valid

    def blocks(self, size: int, halo: int) -> Iterator[tuple[int, int, int, int]]:
        """Core windows ``(col, row, width, height)`` tiling the raster, ``size`` pixels square.

        The caller reads each with ``halo`` pixels around it (the reads
        extend past the raster edge as invalid pixels).
        """
        del halo  # the halo is the caller's concern; kept in the signature for clarity
        for r in range(0, self.info.height, size):
            for c in range(0, self.info.width, size):
                yield c, r, min(size, self.info.width - c), min(size, self.info.height - r)

    def block_has_data(self, col: int, row: int, width: int, height: int) -> bool:
        """Whether any pixel of a window has data (checked on a cheap decimated mask read)."""
        from rasterio.windows import Window

        ds = self._ds
        win = Window(col, row, width, height)
        shape = (1, max(1, height // 16), max(1, width // 16))
        if self.info.layout == "rgba":
            return bool(np.any(ds.read(4, window=win, out_shape=shape[1:]) > 0))
        return bool(np.any(ds.read_masks(1, window=win, out_shape=shape[1:]) > 0))

    # ------------------------------------------------------------------ life
    def close(self) -> None:
        """Close the dataset (and the reprojection)."""
        if self._vrt is not None:
            self._vrt.close()
            self._vrt = None
        self._src.close()

    def __enter__(self) -> OrthoReader:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def write_geotiff(
    path: str | os.PathLike[str],
    image: NDArray[Any],
    transform: Any,
    crs: str | None,
    *,
    nodata: float | None = None,
    tile: int = 512,
) -> Path:
    """Write a (bands-last) image as a tiled, deflate-compressed GeoTIFF, atomically.

    Parameters
    ----------
    path
        Target ``.tif``.
    image
        ``(H, W)`` or ``(H, W, B)`` array (uint8 for orthophotos; RGBA's band 4 is
        written as an alpha band).
    transform
        Affine pixel → world transform.
    crs
        CRS of the coordinates (``EPSG:XXXX`` or WKT); None writes a raster
        without a CRS (for testing readers).
    nodata
        Nodata value to declare, if any.
    tile
        Tile side in pixels.
    """
    import rasterio

    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    h, w, bands = arr.shape
    profile = _profile(w, h, bands, arr.dtype.name, transform, crs, tile)
    if nodata is not None:
        profile["nodata"] = nodata
    target = Path(path)
    with atomic_path(target) as tmp:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.write(np.moveaxis(arr, -1, 0))
            _set_colours(dst, bands)
    return target


def _profile(width: int, height: int, bands: int, dtype: str, transform: Any, crs: str | None, tile: int) -> dict[str, Any]:
    """Creation options of a tiled, DEFLATE-compressed GeoTIFF (RGBA: band 4 is alpha)."""
    profile: dict[str, Any] = {
        "driver": "GTiff", "width": int(width), "height": int(height), "count": bands, "dtype": dtype,
        "transform": transform, "compress": "deflate", "predictor": 2, "tiled": True,
        "blockxsize": tile, "blockysize": tile, "interleave": "pixel",
    }
    if crs is not None:
        profile["crs"] = crs
    if bands == 4:
        profile["photometric"] = "RGB"
        profile["alpha"] = "YES"
    return profile


def _set_colours(dst: Any, bands: int) -> None:
    from rasterio.enums import ColorInterp

    if bands == 4:
        dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
    elif bands == 3:
        dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]


def write_geotiff_strips(
    path: str | os.PathLike[str],
    width: int,
    height: int,
    bands: int,
    transform: Any,
    crs: str | None,
    strips: Iterator[tuple[int, NDArray[Any]]],
    *,
    tile: int = 512,
    dtype: str = "uint8",
    nodata: float | None = None,
) -> Path:
    """Write a GeoTIFF from ``(row0, (rows, width, bands))`` strips, atomically.

    Memory is one strip; all-zero tiles are left sparse (GDAL ``SPARSE_OK``),
    so a corridor ortho at an oblique bearing stays small on disk.  ``dtype``
    (``uint8`` or ``uint16``) is the strips' type; 4 bands are RGBA (band 4
    alpha); ``nodata`` declares a nodata value (RGB without alpha).
    """
    import rasterio
    from rasterio.windows import Window

    if dtype not in ("uint8", "uint16"):
        raise ParameterError(f"GeoTIFF dtype={dtype!r} must be uint8 or uint16")
    profile = _profile(width, height, bands, dtype, transform, crs, tile) | {"sparse_ok": True}
    if nodata is not None:
        profile["nodata"] = nodata
    target = Path(path)
    with atomic_path(target) as tmp:
        with rasterio.open(tmp, "w", **profile) as dst:
            _set_colours(dst, bands)
            for row0, strip in strips:
                if not strip.any():
                    continue
                dst.write(np.moveaxis(strip.astype(dtype, copy=False), -1, 0), window=Window(0, row0, int(width), strip.shape[0]))
    return target
