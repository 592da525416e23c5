"""The report's figures: matplotlib (Agg) drawings returned as PNG bytes.

Each function takes plain arrays and returns the PNG of one figure, so the
report page can embed it as a ``data:`` URI and stays a single file.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display: the report is written by a batch job
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

__all__ = [
    "STATUS_COLOURS",
    "gauge_plot",
    "keyframe_spacing_plot",
    "ortho_overview",
    "stage_times_plot",
    "trajectory_plot",
]

STATUS_COLOURS = {"ok": "tab:green", "alert": "tab:orange", "intervention": "tab:red"}


def _png(fig: Any, dpi: int) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def _size(width_px: int, aspect: float) -> tuple[tuple[float, float], int]:
    dpi = 100
    return (width_px / dpi, max(2.0, width_px * aspect / dpi)), dpi


def stage_times_plot(names: Sequence[str], seconds: Sequence[float], width_px: int = 1000) -> bytes:
    """Horizontal bars of each stage's time, labelled with its share."""
    size, dpi = _size(width_px, 0.06 * max(len(names), 3))
    fig, ax = plt.subplots(figsize=size)
    total = float(sum(seconds)) or 1.0
    y = np.arange(len(names))
    ax.barh(y, seconds, color="tab:blue")
    for yi, s in zip(y, seconds, strict=True):
        ax.text(s, float(yi), f"  {s:.1f} s ({100 * s / total:.0f} %)", va="center", fontsize=8)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    ax.set_xlim(0, max(seconds or [1.0]) * 1.35)
    fig.tight_layout()
    return _png(fig, dpi)


def trajectory_plot(
    path: NDArray[np.float64],
    speed_mps: NDArray[np.float64] | None,
    keyframes: NDArray[np.float64] | None,
    control: Mapping[str, NDArray[np.float64]],
    width_px: int = 1000,
) -> bytes:
    """The camera path in plan (coloured by speed), key frames and surveyed control."""
    size, dpi = _size(width_px, 0.5)
    fig, ax = plt.subplots(figsize=size)
    e0, n0 = float(np.nanmin(path[:, 0])), float(np.nanmin(path[:, 1]))
    if speed_mps is not None and np.isfinite(speed_mps).any():
        sc = ax.scatter(path[:, 0] - e0, path[:, 1] - n0, c=speed_mps * 3.6, s=10, cmap="viridis", zorder=3)
        fig.colorbar(sc, ax=ax, label="speed (km/h)", shrink=0.8)
    else:
        ax.plot(path[:, 0] - e0, path[:, 1] - n0, "-", lw=1, label="camera path")
    if keyframes is not None and len(keyframes):
        ax.plot(keyframes[:, 0] - e0, keyframes[:, 1] - n0, "o", mfc="none", mec="k", mew=0.5, ms=3, label="key frames")
    markers = {"gcp": ("^", "tab:red"), "check": ("s", "tab:purple")}
    for kind, xy in control.items():
        if len(xy):
            m, c = markers.get(kind, ("o", "gray"))
            ax.plot(xy[:, 0] - e0, xy[:, 1] - n0, m, color=c, ms=6, ls="none", label=kind)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"E - {e0:.0f} (m)")
    ax.set_ylabel(f"N - {n0:.0f} (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _png(fig, dpi)


def keyframe_spacing_plot(spacing_m: NDArray[np.float64], overlap: NDArray[np.float64], unit: str, width_px: int = 1000) -> bytes:
    """Distance (or frames) between consecutive key frames and their measured overlap."""
    size, dpi = _size(width_px, 0.32)
    fig, ax = plt.subplots(figsize=size)
    x = np.arange(1, len(spacing_m) + 1)
    ax.bar(x, spacing_m, color="tab:blue", label=f"spacing ({unit})")
    ax.set_xlabel("key frame")
    ax.set_ylabel(f"spacing to the previous ({unit})")
    if np.isfinite(overlap).any():
        ax2 = ax.twinx()
        ax2.plot(x, overlap * 100, "o-", color="tab:orange", ms=3, lw=1, label="overlap")
        ax2.set_ylabel("overlap (%)")
        ax2.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig, dpi)


def ortho_overview(
    image: NDArray[np.uint8] | None,
    extent: tuple[float, float, float, float] | None,
    rails: Sequence[tuple[NDArray[np.float64], str]],
    defects: Sequence[NDArray[np.float64]],
    width_px: int = 1400,
) -> bytes:
    """The orthophoto (RGBA, decimated) with the detected rails and defect stretches drawn on it.

    Parameters
    ----------
    image
        ``(H, W, 3|4)`` uint8 or None (rails only).
    extent
        ``(left, right, bottom, top)`` of the image in CRS units.
    rails
        ``(coords, side)`` per rail.
    defects
        Coordinates of each out-of-tolerance stretch.
    """
    # The view: the orthophoto's extent when there is one (rails may run beyond it), else the rails'.
    if extent is not None:
        xs, ys = [np.array(extent[:2])], [np.array(extent[2:])]
    else:
        xs, ys = [c[:, 0] for c, _ in rails], [c[:, 1] for c, _ in rails]
    e0 = float(min(np.min(x) for x in xs)) if xs else 0.0
    n0 = float(min(np.min(y) for y in ys)) if ys else 0.0
    w = float(max(np.max(x) for x in xs) - e0) if xs else 1.0
    h = float(max(np.max(y) for y in ys) - n0) if ys else 1.0
    size, dpi = _size(width_px, min(1.2, max(0.25, h / max(w, 1e-6))))
    fig, ax = plt.subplots(figsize=size)
    if image is not None and extent is not None:
        ax.imshow(image, extent=(extent[0] - e0, extent[1] - e0, extent[2] - n0, extent[3] - n0), interpolation="bilinear")
    colours = {"left": "tab:cyan", "right": "magenta"}
    seen: set[str] = set()
    for coords, side in rails:
        label = f"rail ({side})" if side not in seen else None
        seen.add(side)
        ax.plot(coords[:, 0] - e0, coords[:, 1] - n0, "-", color=colours.get(side, "yellow"), lw=1.2, label=label)
    for k, coords in enumerate(defects):
        ax.plot(coords[:, 0] - e0, coords[:, 1] - n0, "-", color="red", lw=5, alpha=0.6, label="defect" if k == 0 else None)
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_aspect("equal")
    ax.set_xlabel(f"E - {e0:.0f} (m)")
    ax.set_ylabel(f"N - {n0:.0f} (m)")
    if rails or defects:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _png(fig, dpi)


def gauge_plot(
    tracks: Mapping[int, tuple[NDArray[np.float64], NDArray[np.float64], Sequence[str]]],
    nominal_mm: float,
    bands: Sequence[tuple[float, float, str, str | None]],
    width_px: int = 1400,
) -> bytes:
    """Gauge along chainage per track, points coloured by status, with the tolerance bands.

    Parameters
    ----------
    tracks
        ``track_id -> (chainage_m, gauge_mm, status)``.
    nominal_mm
        Nominal gauge (the zero of the deviations).
    bands
        ``(low_mm, high_mm, colour, label)`` deviation bands drawn behind the points (label None: not in the legend).
    """
    size, dpi = _size(width_px, 0.3 * max(1, len(tracks)))
    fig, axes = plt.subplots(max(1, len(tracks)), 1, figsize=size, squeeze=False, sharex=True)
    for ax, (track, (ch, g, status)) in zip(axes[:, 0], sorted(tracks.items()), strict=False):
        for low, high, colour, label in bands:
            ax.axhspan(nominal_mm + low, nominal_mm + high, color=colour, alpha=0.12, lw=0, label=label)
        ax.axhline(nominal_mm, color="k", lw=0.6)
        order = np.argsort(ch)
        ax.plot(ch[order], g[order], "-", color="0.6", lw=0.8)
        st = np.asarray(status)
        for name, colour in STATUS_COLOURS.items():
            m = st == name
            if m.any():
                ax.plot(ch[m], g[m], ".", color=colour, ms=4, ls="none", label=f"{name} ({int(m.sum())})")
        ax.set_ylabel(f"track {track}: gauge (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
        lo, hi = np.nanmin(g), np.nanmax(g)
        ax.set_ylim(min(lo, nominal_mm - 15) - 3, max(hi, nominal_mm + 15) + 3)
    axes[-1, 0].set_xlabel("chainage (m)")
    fig.tight_layout()
    return _png(fig, dpi)
