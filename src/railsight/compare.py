"""``railsight compare OLD NEW -o OUT``: the change between two campaigns of the same line.

Reads each campaign's ``detect/rails.gpkg`` (a project folder, a ``detect --ortho`` output folder, or the
file itself), checks that both are in one CRS, matches and differences them
(:func:`railsight.core.compare.compare_campaigns`) and writes ``change.gpkg``, ``compare.json`` and
``compare.html`` into a temporary folder renamed onto ``OUT`` when all are written.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from railsight.core import compare as cc
from railsight.errors import InputError, ParameterError, ProcessingError
from railsight.io.atomic import atomic_dir, write_json_atomic, write_text_atomic
from railsight.io.change_gpkg import read_campaign, write_change_gpkg
from railsight.io.compare_html import compare_html

__all__ = ["CompareRun", "compare_projects", "rails_file"]


@dataclass(frozen=True)
class CompareRun:
    """What ``compare`` wrote: the folder and the summary (``compare.json``'s contents)."""

    out_dir: Path
    summary: dict[str, Any]
    result: cc.CompareResult


def rails_file(path: Path, which: str) -> Path:
    """The ``rails.gpkg`` of a campaign given as a project, a detect output folder or the file.

    Raises
    ------
    InputError
        Nothing of the sort at ``path``.
    """
    for cand in (path / "detect" / "rails.gpkg", path / "rails.gpkg"):
        if cand.is_file():
            return cand
    if path.is_file() and path.suffix.lower() == ".gpkg":
        return path
    raise InputError(f"{which} {path}: no detect/rails.gpkg (nor rails.gpkg) there",
                     hint="give a project folder whose detect stage has run, a 'detect --ortho' output folder, or a rails.gpkg")


def _finite(v: np.ndarray) -> np.ndarray:
    return v[np.isfinite(v)]


def _summary(old: Path, new: Path, crs: str, res: cc.CompareResult, p: cc.CompareParams, vertical_note: str | None) -> dict[str, Any]:
    st = res.stations
    fields: dict[str, Any] = {}
    for k in cc.CHANGE_FIELDS:
        v = st.values[k]
        ok = np.isfinite(v)
        if not ok.any():
            fields[k] = None
            continue
        i = int(np.flatnonzero(ok)[np.argmax(np.abs(v[ok]))])
        fields[k] = {"max_abs_mm": round(float(abs(v[i])), 2), "at_track": int(st.track_id[i]), "at_chainage_m": round(float(st.chainage_m[i]), 3),
                     "rms_mm": round(float(np.sqrt(np.mean(_finite(v) ** 2))), 2), "stations": int(ok.sum())}
    counts: dict[str, int] = {}
    for d in res.defects:
        counts[d.change] = counts.get(d.change, 0) + 1
    return {
        "old": str(old), "new": str(new), "crs": crs, "params": asdict(p),
        "vertical": res.vertical, "vertical_note": vertical_note,
        "tracks": [{"old_track": m.old_track, "new_track": m.new_track, "from_m": round(m.from_m, 3), "to_m": round(m.to_m, 3),
                    "overlap_m": round(m.overlap_m, 3), "reversed": m.reversed} for m in res.matches],
        "unmatched_old_tracks": res.unmatched_old, "unmatched_new_tracks": res.unmatched_new,
        "overlap_m": round(res.overlap_m, 3), "stations": len(st), "fields": fields,
        "changes": [{"track_id": x.track_id, "parameter": x.parameter, "from_m": round(x.from_m, 3), "to_m": round(x.to_m, 3),
                     "peak_mm": round(x.peak_mm, 2)} for x in res.stretches],
        "defects": counts,
        "files": ["change.gpkg", "compare.json", "compare.html"],
    }


def compare_projects(old: Path, new: Path, out_dir: Path, overwrite: bool = False, params: cc.CompareParams | None = None) -> CompareRun:
    """Compare two campaigns and write ``change.gpkg``, ``compare.json`` and ``compare.html`` into ``out_dir``.

    Raises
    ------
    ParameterError
        ``out_dir`` exists and is not empty, without ``overwrite``.
    InputError
        A campaign without a rails.gpkg, an unreadable one, or the two in different CRSs.
    ProcessingError
        The two campaigns do not overlap (no track of one runs along one of the other).
    """
    p = params or cc.CompareParams()
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not overwrite:
        raise ParameterError(f"{out_dir}: exists and is not empty", hint="use --overwrite, or name another folder")
    old_file, new_file = rails_file(old, "OLD"), rails_file(new, "NEW")
    old_c, old_crs = read_campaign(old_file)
    new_c, new_crs = read_campaign(new_file)
    if old_crs is None or new_crs is None:
        which = old_file if old_crs is None else new_file
        raise InputError(f"{which}: has no CRS", hint="rerun detect on a georeferenced orthophoto")
    if old_crs != new_crs:
        raise InputError(f"{old_file} is in {old_crs}, {new_file} in {new_crs}: the campaigns must be in one CRS",
                         hint="reproject one campaign's orthophoto into the other's CRS and rerun detect on it")
    for f, c in ((old_file, old_c), (new_file, new_c)):
        if not c.centerlines:
            raise ProcessingError(f"{f}: no track in it (its 'centerlines' layer is empty)", hint="check that campaign's detect results")
    res = cc.compare_campaigns(old_c, new_c, p)
    if not res.matches:
        raise ProcessingError(f"{old_file} and {new_file} do not overlap: no track of one runs within {p.match_distance_m:g} m of the other's "
                              f"over {p.min_overlap_m:g} m", hint="compare two campaigns of the same line")
    note = None
    if not res.vertical:
        why = [f"no 'geometry' layer in {f}" if c.geometry is None else f"no rail-top heights in {f}'s geometry layer (no surface model)"
               for f, c in ((old_file, old_c), (new_file, new_c)) if not cc.has_heights(c)]
        note = f"vertical shift and cant not computed: {'; '.join(why)} (lateral shift and gauge only)"
    summary = _summary(old_file, new_file, old_crs, res, p, note)
    with atomic_dir(out_dir) as tmp:
        write_change_gpkg(tmp / "change.gpkg", res, old_crs)
        write_json_atomic(tmp / "compare.json", summary)
        write_text_atomic(tmp / "compare.html", compare_html(res, summary, p.threshold_mm))
    return CompareRun(out_dir, summary, res)
