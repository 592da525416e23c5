"""``compare.html``: one self-contained page (inline CSS, plots as ``data:`` PNGs) of a campaign comparison."""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping
from typing import Any

import numpy as np

from railsight.core import compare as cc

__all__ = ["change_plot", "compare_html"]

_PANELS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("lateral shift (mm, + left)", (("lateral_left_mm", "left rail"), ("lateral_right_mm", "right rail"), ("lateral_centre_mm", "centre line"))),
    ("vertical shift (mm, + up)", (("vertical_left_mm", "left rail"), ("vertical_right_mm", "right rail"), ("vertical_centre_mm", "centre line"))),
    ("gauge change (mm)", (("gauge_change_mm", "gauge"),)),
    ("cant change (mm)", (("cant_change_mm", "cross-level"),)),
)

_CSS = """body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th{background:#eee}td.l,th.l{text-align:left}img{max-width:100%}.note{color:#a60}"""


def change_plot(chainage_m: np.ndarray, values: Mapping[str, np.ndarray], threshold_mm: float, defects: list[cc.DefectChange],
                width_px: int = 1400) -> bytes:
    """PNG of one track's differences along the chainage: a panel per quantity (those with data), threshold lines, defects shaded."""
    import matplotlib

    matplotlib.use("Agg")  # no display: written by a batch job
    import matplotlib.pyplot as plt

    panels = [(t, [(k, lab) for k, lab in series if np.any(np.isfinite(values[k]))]) for t, series in _PANELS]
    panels = [(t, s) for t, s in panels if s]
    dpi = 100
    fig, axes = plt.subplots(max(1, len(panels)), 1, figsize=(width_px / dpi, 2.2 * max(1, len(panels))), squeeze=False, sharex=True)
    colours = {"new": "tab:red", "grown": "tab:orange", "gone": "tab:green", "reduced": "tab:cyan"}
    for ax, (title, series) in zip(axes[:, 0], panels, strict=False):
        for d in defects:
            if d.change in colours:
                ax.axvspan(d.from_m, d.to_m, color=colours[d.change], alpha=0.12, lw=0)
        for k, lab in series:
            ax.plot(chainage_m, values[k], "-", lw=1.0, label=lab)
        for y in (-threshold_mm, threshold_mm):
            ax.axhline(y, color="tab:red", lw=0.6, ls="--")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(title, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1, 0].set_xlabel("chainage of the old campaign (m)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def _table(head: list[str], rows: list[list[Any]], left: int = 1) -> str:
    def cell(tag: str, i: int, v: Any) -> str:
        text = f"{v:.1f}" if isinstance(v, float) and np.isfinite(v) else ("" if isinstance(v, float) else str(v))
        return f"<{tag}{' class=l' if i < left else ''}>{html.escape(text)}</{tag}>"

    out = ["<table><tr>" + "".join(cell("th", i, h) for i, h in enumerate(head)) + "</tr>"]
    out += ["<tr>" + "".join(cell("td", i, v) for i, v in enumerate(r)) + "</tr>" for r in rows]
    return "\n".join(out) + "</table>"


def compare_html(res: cc.CompareResult, summary: Mapping[str, Any], threshold_mm: float) -> str:
    """The page: what was compared, the matched tracks, per track the plots along the chainage, the change stretches and the defects."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>railsight compare</title><style>{_CSS}</style></head><body>",
             "<h1>railsight compare</h1>",
             _table(["", ""], [["old campaign", summary.get("old", "")], ["new campaign", summary.get("new", "")],
                               ["CRS", summary.get("crs", "")], ["matched length (m)", float(res.overlap_m)],
                               ["threshold (mm)", float(threshold_mm)]], left=2)]
    if not res.vertical:
        parts.append(f"<p class=note>{html.escape(str(summary.get('vertical_note', 'no vertical shift or cant: no geometry layer')))}</p>")
    parts.append("<h2>Tracks</h2>")
    parts.append(_table(["old track", "new track", "from (m)", "to (m)", "overlap (m)", "driven the other way"],
                        [[m.old_track, m.new_track, m.from_m, m.to_m, m.overlap_m, "yes" if m.reversed else "no"] for m in res.matches]))
    if res.unmatched_old or res.unmatched_new:
        parts.append(f"<p class=note>not matched: old tracks {res.unmatched_old or 'none'}, new tracks {res.unmatched_new or 'none'}</p>")
    st = res.stations
    for t in sorted({m.old_track for m in res.matches}):
        sel = st.track_id == t
        order = np.argsort(st.chainage_m[sel])
        png = change_plot(st.chainage_m[sel][order], {k: v[sel][order] for k, v in st.values.items()}, threshold_mm,
                          [d for d in res.defects if d.track_id == t])
        parts.append(f"<h2>Track {t}</h2><img alt='changes along track {t}' src='data:image/png;base64,{base64.b64encode(png).decode()}'>")
    parts.append(f"<h2>Changes over {threshold_mm:g} mm</h2>")
    parts.append(_table(["track", "parameter", "from (m)", "to (m)", "peak (mm)"],
                        [[x.track_id, x.parameter, x.from_m, x.to_m, x.peak_mm] for x in res.stretches], left=2)
                 if res.stretches else "<p>none</p>")
    parts.append("<h2>Defects</h2>")
    parts.append(_table(["track", "parameter", "change", "from (m)", "to (m)", "old max (mm)", "new max (mm)"],
                        [[d.track_id, d.parameter, d.change, d.from_m, d.to_m, d.old_max_mm, d.new_max_mm] for d in res.defects], left=3)
                 if res.defects else "<p>none in either campaign</p>")
    parts.append("</body></html>")
    return "\n".join(parts)
