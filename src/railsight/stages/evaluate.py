"""The ``evaluate`` stage: accuracy of the reconstruction and the rails against the survey and the truth.

Reads whatever of these exists (a project that ran only the first stages
still evaluates, with nulls):

* ``reconstruction/checkpoints.csv`` (``id, dE, dN, dh``: model minus survey);
* ``detect/rails.gpkg`` (layers ``rails`` and ``gauge``);
* ``ingest/frames.csv`` or ``keyframes/keyframes.csv`` (the camera path: the
  corridor where rails are expected);
* ``inputs.survey`` (rail points, kinds ``rail_left`` / ``rail_right``, on the
  running edges) and ``inputs.gcps`` (for the check points against truth);
* the truth of a simulated campaign (``evaluate.truth``, else the campaign's
  ``truth/``): ``gcps.csv``, ``edges.geojson``, ``rails.geojson``, ``poses.csv``.

Writes ``evaluate/``:

``metrics.json``
    ``checkpoint_rmse_m``, ``rail_rmse_m``, ``gauge_rmse_mm``,
    ``completeness``, ``correctness``, ``false_detection_m`` (each null when
    it cannot be computed), measured against the truth when the campaign
    has one and else against the survey (``reference`` says which); then
    the full breakdowns ``survey`` and ``truth`` (check points dE, dN, dh,
    planimetric, 3-D; rails: matched points, RMSE, mean offset; gauge:
    pairs, RMSE, mean; completeness) and ``not_computed`` (why a figure is
    null).
``checkpoints.png``, ``rails.png``, ``gauge.png``
    Residual plots, where there is something to plot.

The rail RMSE is the horizontal error of the surveyed (or true) rail
points against the detected rails; with ``evaluate.rail_line: head_centre``
(detect's rails follow the rail-head centre) a running-edge survey point is
expected half a head width inside the line, and the true head centre lines
are the truth compared.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.config import EvaluateSettings, Settings
from railsight.core import metrics as mt
from railsight.errors import FormatError, InputError
from railsight.io.atomic import atomic_dir
from railsight.io.geojson import read_lines_geojson
from railsight.io.gpkg import Layer
from railsight.io.layers import read_layer
from railsight.io.products.frames import FRAMES_CSV, read_frames
from railsight.io.products.keyframes import KEYFRAMES_CSV, read_keyframes
from railsight.io.survey import SurveyPoints, read_survey_csv
from railsight.pipeline import Progress, Stage, StageResult
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["HEADLINE_KEYS", "STAGE", "run", "truth_dir"]

#: The keys DESIGN.md promises in metrics.json (null when not computable).
HEADLINE_KEYS = ("checkpoint_rmse_m", "rail_rmse_m", "gauge_rmse_mm", "completeness")

CHECKPOINTS = "reconstruction/checkpoints.csv"
RAILS = "detect/rails.gpkg"


def _r(x: float | None, nd: int = 5) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def truth_dir(project: Project, settings: Settings) -> Path | None:
    """The truth folder: ``evaluate.truth``, else the campaign's ``truth/``, else None."""
    if settings.evaluate.truth:
        return project.resolve(settings.evaluate.truth)
    if settings.inputs.campaign:
        t = project.resolve(settings.inputs.campaign) / "truth"
        if t.is_dir():
            return t
    return None


# --------------------------------------------------------------------------- reading


def _read_checkpoints(path: Path) -> tuple[list[str], NDArray[np.float64]]:
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in ("id", "dE", "dN", "dh") if c not in (reader.fieldnames or [])]
            if missing:
                raise FormatError(f"{path}: missing column(s) {', '.join(missing)}", hint="rerun 'railsight reconstruct'")
            ids, rows = [], []
            for row in reader:
                if (row.get("inside") or "yes").strip().lower() == "no":
                    continue  # ahead of the last key frame: not part of the mapped corridor (see reconstruct)
                try:
                    rows.append([float(row["dE"]), float(row["dN"]), float(row["dh"])])
                except (TypeError, ValueError):
                    raise FormatError(f"{path} line {reader.line_num}: dE, dN, dh must be numbers", hint="rerun 'railsight reconstruct'") from None
                ids.append(row["id"])
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    return ids, np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def _read_path(project: Project) -> NDArray[np.float64] | None:
    """The camera path (e, n) from frames.csv, else keyframes.csv."""
    for rel, read in ((FRAMES_CSV, read_frames), (KEYFRAMES_CSV, read_keyframes)):
        path = project.root / rel
        if not path.is_file():
            continue
        table = read(path)
        ok = np.isfinite(table.e) & np.isfinite(table.n)
        if ok.sum() >= 2:
            return np.column_stack([table.e[ok], table.n[ok]])
    return None


def _read_truth_path(truth: Path) -> NDArray[np.float64] | None:
    p = truth / "poses.csv"
    if not p.is_file():
        return None
    with p.open(newline="", encoding="utf-8") as fh:
        pts = [(float(r["e"]), float(r["n"])) for r in csv.DictReader(fh)]
    return np.asarray(pts) if len(pts) >= 2 else None


@dataclass
class _Detected:
    rails: list[NDArray[np.float64]]
    track: list[int]
    side: list[str]
    gauge_xy: NDArray[np.float64]
    gauge_mm: NDArray[np.float64]
    gauge_chainage: NDArray[np.float64]
    gauge_track: NDArray[np.int64]

    def partners(self) -> list[int | None]:
        out: list[int | None] = []
        for i, (t, s) in enumerate(zip(self.track, self.side, strict=True)):
            other = [j for j, (t2, s2) in enumerate(zip(self.track, self.side, strict=True)) if j != i and t2 == t and s2 != s]
            out.append(other[0] if other else None)
        return out


def _read_detected(path: Path, crs: str) -> _Detected:
    from railsight.io.layers import layer_names

    names = layer_names(path)
    if not names:
        raise InputError(f"{path}: not a readable GeoPackage", hint="rerun 'railsight detect'")
    # No rails layer: detect found no track (an empty layer is not written).
    rails = read_layer(path, "rails", crs) if "rails" in names else Layer("rails", [], {})
    lines = [np.asarray(g.coords, dtype=np.float64) for g in rails.geometries]
    n = len(lines)
    track = [int(v) for v in np.asarray(rails.attributes.get("track_id", np.zeros(n, int))).tolist()]
    side = [str(v) for v in np.asarray(rails.attributes.get("side", np.full(n, ""))).tolist()]
    if "gauge" in names:
        g = read_layer(path, "gauge", crs)
        xy = np.array([[p.x, p.y] for p in g.geometries], dtype=np.float64).reshape(-1, 2)
        mm = np.asarray(g.attributes.get("gauge_mm", np.full(len(xy), np.nan)), dtype=np.float64)
        ch = np.asarray(g.attributes.get("chainage_m", np.arange(len(xy), dtype=float)), dtype=np.float64)
        tr = np.asarray(g.attributes.get("track_id", np.zeros(len(xy), int)), dtype=np.int64)
    else:
        xy, mm, ch, tr = np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    return _Detected(lines, track, side, xy, mm, ch, tr)


def _truth_lines(path: Path) -> dict[tuple[int, str], NDArray[np.float64]]:
    return {(int(p.get("track_id", 0)), str(p.get("side", ""))): c for c, p in read_lines_geojson(path)}


# --------------------------------------------------------------------------- measuring


@dataclass
class _Plots:
    """What the plots show (filled while measuring)."""

    checkpoints: dict[str, tuple[list[str], NDArray[np.float64]]] = field(default_factory=dict)
    rails: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)
    gauge: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)


def _along(path: NDArray[np.float64] | None, xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance along the camera path of each point (for plotting)."""
    import shapely

    if path is None or not len(xy):
        return np.arange(len(xy), dtype=np.float64)
    return np.asarray(shapely.line_locate_point(shapely.linestrings(path), shapely.points(xy)), dtype=np.float64)


def _rail_stats(match: mt.RailMatch, total: int) -> dict[str, Any]:
    err = match.error_m[match.matched]
    return {
        "points": total,
        "matched": int(match.matched.sum()),
        "rmse_m": _r(mt.rms(err)),
        "mean_error_m": _r(float(err.mean())) if len(err) else None,
        "max_abs_error_m": _r(float(np.abs(err).max())) if len(err) else None,
        "matched_fraction": _r(float(match.matched.mean()), 4) if total else None,
    }


def _survey_rails(
    survey: SurveyPoints, det: _Detected, corridor: Any, cfg: EvaluateSettings, path: NDArray[np.float64] | None, plots: _Plots
) -> tuple[dict[str, Any], dict[str, Any]]:
    import shapely

    rail_pts = survey.of_kind("rail_left", "rail_right")
    if corridor is not None and len(rail_pts):
        rail_pts = rail_pts.select(shapely.contains_xy(corridor, rail_pts.e, rail_pts.n))
    expected = 0.5 * cfg.rail_head_width_m if cfg.rail_line == "head_centre" else 0.0
    xy = np.column_stack([rail_pts.e, rail_pts.n])
    match = mt.match_points_to_rails(xy, det.rails, det.partners(), cfg.match_distance_m, expected)
    rails = _rail_stats(match, len(rail_pts))
    plots.rails["survey"] = (_along(path, xy[match.matched]), match.error_m[match.matched])
    # Gauge: pairs of surveyed points on both rails against the detected gauge points.
    left, right = rail_pts.of_kind("rail_left"), rail_pts.of_kind("rail_right")
    pairs = mt.gauge_from_rail_points(left.xyz(), left.id.tolist(), right.xyz(), cfg.nominal_gauge_mm / 1000.0)
    gauge: dict[str, Any] = {"pairs": len(pairs), "compared": 0, "rmse_mm": None, "mean_mm": None, "max_abs_mm": None}
    if pairs and len(det.gauge_xy):
        mid = np.array([[p.e, p.n] for p in pairs])
        surveyed = np.array([p.gauge_m * 1000.0 for p in pairs])
        detected, _ = mt.nearest_values(mid, det.gauge_xy, det.gauge_mm, cfg.gauge_match_m)
        ok = np.isfinite(detected)
        diff = detected[ok] - surveyed[ok]
        gauge.update(
            compared=int(ok.sum()),
            rmse_mm=_r(mt.rms(diff), 2),
            mean_mm=_r(float(diff.mean()), 2) if len(diff) else None,
            max_abs_mm=_r(float(np.abs(diff).max()), 2) if len(diff) else None,
        )
        plots.gauge["survey"] = (_along(path, mid[ok]), diff)
    return rails, gauge


def _truth_rails(
    truth: Path, det: _Detected, corridor: Any, cfg: EvaluateSettings, path: NDArray[np.float64] | None, plots: _Plots
) -> dict[str, Any]:
    lines = _truth_lines(truth / ("rails.geojson" if cfg.rail_line == "head_centre" else "edges.geojson"))
    clipped = mt.clip_lines(list(lines.values()), corridor) if corridor is not None else [mt.as_line(c) for c in lines.values()]
    samples = [
        mt.sample_polyline(np.column_stack([np.asarray(c.coords)[:, :2], np.zeros(len(c.coords))]), cfg.truth_step_m)
        for c in clipped
        if c.length > cfg.truth_step_m
    ]
    xy = np.concatenate(samples)[:, :2] if samples else np.zeros((0, 2))
    match = mt.match_points_to_rails(xy, det.rails, det.partners(), cfg.match_distance_m, 0.0)
    out = _rail_stats(match, len(xy))
    plots.rails["truth"] = (_along(path, xy[match.matched]), match.error_m[match.matched])
    covered, total = mt.coverage(clipped, det.rails, cfg.buffer_m)
    det_ok, det_total = mt.coverage(det.rails, list(lines.values()), cfg.buffer_m)
    out["completeness"] = _r(covered / total, 4) if total > 0 else None
    out["expected_length_m"] = _r(total, 2)
    out["detected_length_m"] = _r(det_total, 2)
    out["correctness"] = _r(det_ok / det_total, 4) if det_total > 0 else None
    out["false_detection_m"] = _r(det_total - det_ok, 3)
    # Gauge: the detected gauge points against the exact running-edge distance.
    edges = _truth_lines(truth / "edges.geojson")
    gauge: dict[str, Any] = {"compared": 0, "rmse_mm": None, "mean_mm": None, "max_abs_mm": None}
    tracks = sorted({t for t, _ in edges})
    if len(det.gauge_xy) and tracks:
        per_track = np.stack(
            [mt.truth_gauge_at(det.gauge_xy, edges[(t, "left")], edges[(t, "right")]) for t in tracks if (t, "left") in edges and (t, "right") in edges],
            axis=1,
        )
        truth_mm = per_track.min(axis=1) * 1000.0
        ok = np.isfinite(det.gauge_mm) & (np.abs(truth_mm - cfg.nominal_gauge_mm) < 100.0)
        if corridor is not None:
            import shapely

            ok &= shapely.contains_xy(corridor, det.gauge_xy[:, 0], det.gauge_xy[:, 1])
        diff = det.gauge_mm[ok] - truth_mm[ok]
        gauge.update(
            compared=int(ok.sum()),
            rmse_mm=_r(mt.rms(diff), 2),
            mean_mm=_r(float(diff.mean()), 2) if len(diff) else None,
            max_abs_mm=_r(float(np.abs(diff).max()), 2) if len(diff) else None,
        )
        plots.gauge["truth"] = (_along(path, det.gauge_xy[ok]), diff)
    out["gauge"] = gauge
    return out


def _checkpoint_blocks(
    project: Project, truth: Path | None, gcps: SurveyPoints | None, plots: _Plots, not_computed: dict[str, str]
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """The check points' statistics against the survey and (model minus truth) against the truth."""
    survey_cp: dict[str, Any] | None = None
    truth_cp: dict[str, Any] | None = None
    cp_file = project.root / CHECKPOINTS
    if not cp_file.is_file():
        not_computed["checkpoints"] = f"{CHECKPOINTS} absent (reconstruct not run)"
        return survey_cp, truth_cp
    ids, d = _read_checkpoints(cp_file)
    stats = mt.point_stats(d)
    survey_cp = stats.as_dict() if stats else None
    if stats is None:
        not_computed["checkpoints"] = f"{CHECKPOINTS} lists no check point (none seen twice)"
    plots.checkpoints["survey"] = (ids, d)
    if truth is not None and (truth / "gcps.csv").is_file() and gcps is not None and ids:
        # model - truth = (model - survey) + (survey - truth)
        tru = read_survey_csv(truth / "gcps.csv")
        t_index = {pid: i for i, pid in enumerate(tru.id.tolist())}
        s_index = {pid: i for i, pid in enumerate(gcps.id.tolist())}
        keep = [k for k, pid in enumerate(ids) if pid in t_index and pid in s_index]
        dt = np.array([d[k] + gcps.xyz()[s_index[ids[k]]] - tru.xyz()[t_index[ids[k]]] for k in keep]).reshape(-1, 3)
        tstats = mt.point_stats(dt)
        truth_cp = tstats.as_dict() if tstats else None
        plots.checkpoints["truth"] = ([ids[k] for k in keep], dt)
    return survey_cp, truth_cp


def _read_rails(project: Project, crs: str, not_computed: dict[str, str]) -> _Detected | None:
    """Detect's rails and gauge points, or None when detect has not run."""
    rails_file = project.root / RAILS
    det = _read_detected(rails_file, crs) if rails_file.is_file() else None
    if det is None:
        not_computed["rails"] = f"{RAILS} absent (detect not run)"
    elif not det.rails:
        not_computed["rails"] = f"{RAILS} holds no rail"
    return det


def _headline(
    truth_cp: dict[str, Any] | None, survey_cp: dict[str, Any] | None,
    truth_block: dict[str, Any] | None, survey_block: dict[str, Any] | None,
) -> dict[str, tuple[Any, str | None]]:
    """Each headline figure and where it comes from: the exact truth where there is one, else the survey."""

    def pick(truth_value: Any, survey_value: Any) -> tuple[Any, str | None]:
        if truth_value is not None:
            return truth_value, "truth"
        return survey_value, ("survey" if survey_value is not None else None)

    tr = (truth_block or {}).get("rails") or {}
    sb = survey_block or {}
    return {
        "checkpoint_rmse_m": pick((truth_cp or {}).get("rmse_3d_m"), (survey_cp or {}).get("rmse_3d_m")),
        "rail_rmse_m": pick(tr.get("rmse_m"), (sb.get("rails") or {}).get("rmse_m")),
        "gauge_rmse_mm": pick((tr.get("gauge") or {}).get("rmse_mm"), (sb.get("gauge") or {}).get("rmse_mm")),
        "completeness": pick(tr.get("completeness"), sb.get("completeness")),
        "correctness": pick(tr.get("correctness"), None),
        "false_detection_m": pick(tr.get("false_detection_m"), None),
    }


def evaluate_project(project: Project, settings: Settings) -> tuple[dict[str, Any], _Plots]:
    """Compute ``metrics.json``'s content from whatever the project holds (no writing).

    Raises
    ------
    InputError, FormatError
        A file that exists is unreadable or malformed.
    """
    cfg = settings.evaluate
    plots = _Plots()
    not_computed: dict[str, str] = {}
    truth = truth_dir(project, settings)
    if truth is not None and not truth.is_dir():
        raise InputError(f"evaluate.truth: {truth} is not a folder", hint="give a simulated campaign's truth/ folder, or null")
    survey = None
    if settings.inputs.survey:
        survey = read_survey_csv(project.resolve(settings.inputs.survey), default_kind="check")
    else:
        not_computed["survey"] = "no survey (inputs.survey is null)"
    gcps = read_survey_csv(project.resolve(settings.inputs.gcps)) if settings.inputs.gcps else None

    survey_cp, truth_cp = _checkpoint_blocks(project, truth, gcps, plots, not_computed)
    det = _read_rails(project, settings.project.crs, not_computed)
    path = _read_path(project)
    tpath = _read_truth_path(truth) if truth is not None else None
    # One distance axis for every plot: the project's camera path, else the true one.
    plot_path = path if path is not None else tpath

    survey_rails = survey_gauge = None
    survey_completeness = None
    if det is not None and survey is not None and len(survey.of_kind("rail_left", "rail_right")):
        corridor = mt.corridor(plot_path, cfg.corridor_half_width_m) if plot_path is not None else None
        survey_rails, survey_gauge = _survey_rails(survey, det, corridor, cfg, plot_path, plots)
        survey_completeness = survey_rails["matched_fraction"]
    elif det is not None and survey is not None:
        not_computed["survey_rails"] = "the survey has no rail points (kinds rail_left / rail_right)"
    truth_block: dict[str, Any] | None = None
    if truth is not None:
        truth_block = {"folder": str(truth), "checkpoints": truth_cp, "rails": None}
        if det is not None:
            tcorr = mt.corridor(tpath, cfg.corridor_half_width_m) if tpath is not None else None
            truth_block["rails"] = _truth_rails(truth, det, tcorr, cfg, plot_path, plots)
    survey_block = {
        "checkpoints": survey_cp,
        "rails": survey_rails,
        "gauge": survey_gauge,
        "completeness": survey_completeness,
    } if survey is not None or survey_cp is not None else None

    headline = _headline(truth_cp, survey_cp, truth_block, survey_block)
    metrics: dict[str, Any] = {k: v for k, (v, _) in headline.items()}
    metrics["reference"] = {k: src for k, (_, src) in headline.items()}
    metrics["survey"] = survey_block
    metrics["truth"] = truth_block
    metrics["not_computed"] = not_computed
    metrics["settings"] = cfg.model_dump(mode="json")
    return metrics, plots


# --------------------------------------------------------------------------- plots


def _write_plots(tmp: Path, plots: _Plots, cfg: EvaluateSettings) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    if any(len(ids) for ids, _ in plots.checkpoints.values()):
        fig, axes = plt.subplots(1, len(plots.checkpoints), figsize=(6 * len(plots.checkpoints), 3.6), squeeze=False)
        for ax, (ref, (ids, d)) in zip(axes[0], plots.checkpoints.items(), strict=True):
            x = np.arange(len(ids))
            for k, (name, colour) in enumerate((("dE", "tab:blue"), ("dN", "tab:orange"), ("dh", "tab:green"))):
                ax.bar(x + (k - 1) * 0.27, d[:, k] * 100, 0.27, label=name, color=colour)
            ax.set_xticks(x, ids, rotation=90 if len(ids) > 12 else 0)
            ax.axhline(0, color="k", lw=0.6)
            ax.set_ylabel("residual (cm)")
            ax.set_title(f"check points: model minus {ref}")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(tmp / "checkpoints.png", dpi=110)
        plt.close(fig)
        written.append("checkpoints.png")
    for name, data, unit, scale, label in (
        ("rails.png", plots.rails, "mm", 1000.0, "rail lateral error"),
        ("gauge.png", plots.gauge, "mm", 1.0, "gauge: detected minus reference"),
    ):
        if not any(len(v[0]) for v in data.values()):
            continue
        fig, ax = plt.subplots(figsize=(10, 3.6))
        for ref, (s, err) in data.items():
            style: dict[str, Any] = {"ms": 5, "color": "tab:blue"} if ref == "survey" else {"ms": 1.5, "color": "tab:orange"}
            ax.plot(s, err * scale, ".", ls="none", label=f"vs {ref} (RMSE {mt.rms(err * scale) or 0:.1f} {unit})", **style)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("distance along the camera path (m)")
        ax.set_ylabel(f"{label} ({unit})")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(tmp / name, dpi=110)
        plt.close(fig)
        written.append(name)
    return written


# --------------------------------------------------------------------------- stage


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Evaluate the project's results; see the module docstring."""
    progress.start(2, "metrics")
    metrics, plots = evaluate_project(project, settings)
    progress.advance()
    out_dir = _write_outputs(project.stage_dir("evaluate"), metrics, plots, settings.evaluate)
    progress.advance()
    # No survey is a choice, not a shortfall: no warning for it.
    warnings = [f"not computed: {why}" for key, why in metrics["not_computed"].items() if key != "survey"]
    summary = {k: metrics[k] for k in (*HEADLINE_KEYS, "correctness", "false_detection_m")}
    return StageResult(outputs=[out_dir], warnings=warnings, summary=summary)


def _write_outputs(out_dir: Path, metrics: dict[str, Any], plots: _Plots, cfg: EvaluateSettings) -> Path:
    """Write the plots and ``metrics.json`` (which lists the plots) into ``out_dir`` at once."""
    with atomic_dir(out_dir) as tmp:
        metrics["plots"] = _write_plots(tmp, plots, cfg)
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return out_dir


def _inputs(project: Project, settings: Settings) -> list[Path]:
    # The earlier stages' outputs are listed here rather than through
    # ``after``: evaluate runs on whatever exists (nulls for the rest), and a
    # stage with ``after`` is refused while those have not run.
    paths = [project.root / rel for rel in (CHECKPOINTS, RAILS, FRAMES_CSV, KEYFRAMES_CSV)]
    for p in (settings.inputs.survey, settings.inputs.gcps):
        if p:
            paths.append(project.resolve(p))
    truth = truth_dir(project, settings)
    if truth is not None:
        paths += [truth / name for name in ("gcps.csv", "rails.geojson", "edges.geojson", "poses.csv")]
    return paths


STAGE = Stage(
    name="evaluate",
    folder="evaluate",
    section="evaluate",
    after=(),
    inputs=_inputs,
    run=run,
)
