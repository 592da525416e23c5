"""Speed × overlap study (the paper's Fig. 5) and the run-everything helper behind ``demo``.

``railsight study OUT_DIR --speeds 10,20,30,40 --overlaps 0.85,0.90,0.95``
simulates one campaign per speed, runs the pipeline on it once per overlap,
evaluates each run and draws the position error against speed, one line per
overlap, with the time each run took.  Layout::

    OUT_DIR/
      campaigns/v20/            simulated campaign per speed (+ .done marker)
      runs/v20_o0.90/project/   one project per combination
      runs/v20_o0.90/result.json  what the run gave (written last: the run is finished)
      runs/v20_o0.90/.running     present while the run is under way
      study.csv, study.json, fig5.png

Resumable: a combination with ``result.json`` is not redone; one with a
``.running`` marker and no result (interrupted) is redone from scratch, and
so is a campaign without its ``.done`` marker.  The runs on one campaign
share its chessboards, so only the first calibrates: the others take its
``camera.json`` (``inputs.camera``), and their times leave calibration out.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from railsight.errors import ParameterError
from railsight.io.atomic import write_json_atomic, write_text_atomic
from railsight.io.table import csv_text
from railsight.pipeline import Progress, Stage, StageReport, StageResult, registered_stages, run_pipeline, run_stage
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["StudyRun", "TAIL_STAGES", "parse_list", "run_everything", "run_study"]

#: Stages run after the registered ones when the pipeline does not list them yet.
TAIL_STAGES = ("evaluate", "report")
RESULT = "result.json"
RUNNING = ".running"
DONE = ".done"


def tail_stages(exclude: set[str] | None = None) -> list[Stage]:
    """The stages of :data:`TAIL_STAGES` not in ``exclude`` (default: the registered stages)."""
    import importlib

    names = {s.name for s in registered_stages()} if exclude is None else exclude
    return [importlib.import_module(f"railsight.stages.{n}").STAGE for n in TAIL_STAGES if n not in names]


def run_everything(
    project: Project,
    force: bool = False,
    progress_for: Callable[[Stage], Progress] | None = None,
    until_stage: str | None = None,
) -> list[StageReport]:
    """Run the registered stages, then evaluate and report (skipping what is current).

    ``until_stage`` stops after that registered stage; evaluate and report
    still run, on whatever exists.
    """
    reports = run_pipeline(project, until_stage=until_stage, force=force, progress_for=progress_for)
    settings = project.settings()
    done = {r.name for r in reports}
    for stage in tail_stages(exclude=done):
        progress = progress_for(stage) if progress_for else None
        reports.append(run_stage(stage, project, settings, progress, force=force))
    return reports


def parse_list(text: str, what: str, low: float, high: float) -> list[float]:
    """Numbers from ``"10,20,30"``, each within ``[low, high]``, in the given order, without repeats.

    Raises
    ------
    ParameterError
        Naming the option and the bad item.
    """
    out: list[float] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            v = float(item)
        except ValueError:
            raise ParameterError(f"{what}: {item!r} is not a number", hint=f"give a comma-separated list, e.g. {what} 10,20") from None
        if not (math.isfinite(v) and low <= v <= high):
            raise ParameterError(f"{what}: {item} must lie between {low:g} and {high:g}")
        if v not in out:
            out.append(v)
    if not out:
        raise ParameterError(f"{what}: give at least one value")
    return out


@dataclass(frozen=True)
class StudyRun:
    """One speed × overlap combination's result."""

    speed_kph: float
    overlap: float
    outcome: str  # "ran", "resumed" (done before) or "failed"
    result: dict[str, Any]


def _tag(speed: float, overlap: float | None = None) -> str:
    s = f"v{speed:g}"
    return s if overlap is None else f"{s}_o{overlap:.2f}"


def _campaign(out_dir: Path, speed: float, sim: dict[str, Any], progress: Progress | None) -> tuple[Path, float]:
    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec

    folder = out_dir / "campaigns" / _tag(speed)
    marker = folder / DONE
    if marker.is_file():
        return folder, float(json.loads(marker.read_text()).get("seconds", 0.0))
    spec = campaign_spec(sim["preset"], speed_kph=speed, length_m=sim.get("length_m"), seed=sim.get("seed"))
    t0 = time.time()
    simulate_campaign(folder, spec, progress, overwrite=True)
    seconds = time.time() - t0
    spec_json = {"preset": spec.preset, "speed_kph": spec.speed_kph, "length_m": spec.length_m, "seed": spec.seed}
    write_json_atomic(marker, {"seconds": round(seconds, 3), "spec": spec_json})
    return folder, seconds


def _calibrated_camera(out: Path, speed: float) -> Path | None:
    """camera.json of a finished run on the same campaign: the chessboards are the same, so is the lens."""
    for result in sorted((out / "runs").glob(f"{_tag(speed)}_o*/{RESULT}")):
        camera = result.parent / "project" / "calibration" / "camera.json"
        if camera.is_file():
            return camera
    return None


def _one_run(
    run_dir: Path, campaign: Path, overlap: float, until: str | None, progress_for: Callable[[Stage], Progress] | None,
    camera: Path | None = None,
) -> dict[str, Any]:
    from railsight.config import settings_for_inputs
    from railsight.io.campaign import read_campaign
    from railsight.project import create_project

    if run_dir.exists():
        shutil.rmtree(run_dir)  # a half-done run: start again from nothing
    run_dir.mkdir(parents=True)
    (run_dir / RUNNING).write_text(time.strftime("%Y-%m-%dT%H:%M:%SZ\n", time.gmtime()))
    settings = settings_for_inputs(campaign=read_campaign(campaign), camera=camera).with_overrides({"keyframes.overlap": overlap})
    project = create_project(run_dir / "project", settings)
    t0 = time.time()
    reports = run_everything(project, progress_for=progress_for, until_stage=until)
    seconds = time.time() - t0
    metrics_file = project.stage_dir("evaluate") / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else {}
    manifest = project.manifest()
    kf = manifest.get("keyframes")
    truth = metrics.get("truth") or {}
    survey = metrics.get("survey") or {}
    return {
        "stages": {r.name: {"outcome": r.outcome, "seconds": round(r.seconds, 3)} for r in reports},
        "pipeline_seconds": round(seconds, 3),
        "keyframes": (kf.summary.get("keyframes") if kf and kf.summary else None),
        "checkpoint_rmse_m": metrics.get("checkpoint_rmse_m"),
        "checkpoint_rmse_truth_m": ((truth.get("checkpoints") or {}).get("rmse_3d_m")),
        "checkpoint_rmse_survey_m": ((survey.get("checkpoints") or {}).get("rmse_3d_m")),
        "checkpoint_planimetric_truth_m": ((truth.get("checkpoints") or {}).get("rmse_planimetric_m")),
        "rail_rmse_m": metrics.get("rail_rmse_m"),
        "gauge_rmse_mm": metrics.get("gauge_rmse_mm"),
        "completeness": metrics.get("completeness"),
        "report": str(project.stage_dir("report") / "index.html"),
    }


def run_study(
    out_dir: str | Path,
    speeds: Sequence[float],
    overlaps: Sequence[float],
    preset: str = "demo",
    length_m: float | None = 40.0,
    seed: int | None = None,
    until_stage: str | None = None,
    progress_for: Callable[[Stage], Progress] | None = None,
    on_run: Callable[[StudyRun], None] | None = None,
) -> list[StudyRun]:
    """Simulate and run every speed × overlap combination not yet done, then write the tables and Fig. 5.

    Parameters
    ----------
    out_dir
        The study folder (created; an existing one is resumed).
    speeds, overlaps
        Train speeds (km/h) and key-frame overlaps (0.5..0.99).
    preset, length_m, seed
        The simulated campaign (see ``railsight simulate``).
    until_stage
        Last registered stage to run (evaluate and report always run).
    progress_for
        Progress display per stage (``simulate`` gets a stage named so).
    on_run
        Called after each combination (for the CLI's table).
    """
    from railsight.sim.presets import campaign_spec

    out = Path(out_dir)
    campaign_spec(preset, length_m=length_m, seed=seed)  # check the parameters before any work
    if until_stage is not None:
        from railsight.pipeline import stage_by_name

        stage_by_name(until_stage)
    out.mkdir(parents=True, exist_ok=True)
    sim = {"preset": preset, "length_m": length_m, "seed": seed}
    runs: list[StudyRun] = []
    # Only its name is used (for the progress bar): it never runs.
    sim_stage = Stage("simulate", "campaigns", None, (), lambda p, s: [], lambda p, s, g: StageResult([]))
    for speed in speeds:
        campaign: Path | None = None
        sim_seconds = 0.0
        for overlap in overlaps:
            run_dir = out / "runs" / _tag(speed, overlap)
            result_file = run_dir / RESULT
            if result_file.is_file():
                run = StudyRun(speed, overlap, "resumed", json.loads(result_file.read_text()))
            else:
                if campaign is None:
                    campaign, sim_seconds = _campaign(out, speed, sim, progress_for(sim_stage) if progress_for else None)
                try:
                    result = _one_run(run_dir, campaign, overlap, until_stage, progress_for, _calibrated_camera(out, speed))
                except Exception as exc:  # one failed combination must not stop the study
                    log.warning("study run %s failed: %s", _tag(speed, overlap), exc)
                    result = {"error": f"{exc.__class__.__name__}: {exc}"}
                    run = StudyRun(speed, overlap, "failed", result)
                else:
                    result["simulate_seconds"] = round(sim_seconds, 3)
                    write_json_atomic(result_file, {"speed_kph": speed, "overlap": overlap, **result})
                    (run_dir / RUNNING).unlink(missing_ok=True)
                    run = StudyRun(speed, overlap, "ran", json.loads(result_file.read_text()))
            runs.append(run)
            if on_run:
                on_run(run)
    _write_tables(out, runs)
    draw_fig5(out / "fig5.png", runs)
    return runs


COLUMNS = ("speed_kph", "overlap", "outcome", "keyframes", "checkpoint_rmse_truth_m", "checkpoint_rmse_survey_m",
           "rail_rmse_m", "gauge_rmse_mm", "completeness", "pipeline_seconds", "simulate_seconds")


def _write_tables(out: Path, runs: list[StudyRun]) -> None:
    def cell(v: Any) -> str:
        return "" if v is None else str(v)

    rows = [[cell(r.speed_kph), cell(r.overlap), r.outcome, *(cell(r.result.get(c)) for c in COLUMNS[3:])] for r in runs]
    write_text_atomic(out / "study.csv", csv_text(COLUMNS, rows))
    write_json_atomic(out / "study.json", [{"speed_kph": r.speed_kph, "overlap": r.overlap, "outcome": r.outcome, **r.result} for r in runs])


def draw_fig5(target: Path, runs: list[StudyRun]) -> Path:
    """The paper's Fig. 5 from our runs: check point RMSE against speed, one line per overlap, and each run's time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from railsight.io.atomic import atomic_path

    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(11, 4))
    overlaps = sorted({r.overlap for r in runs})
    any_error = False
    for o in overlaps:
        sel = sorted((r for r in runs if r.overlap == o and "error" not in r.result), key=lambda r: r.speed_kph)
        v = [r.speed_kph for r in sel]
        err = [r.result.get("checkpoint_rmse_truth_m") or r.result.get("checkpoint_rmse_survey_m") for r in sel]
        pts = [(x, y) for x, y in zip(v, err, strict=True) if y is not None]
        if pts:
            any_error = True
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"overlap {o:.0%}")
        secs = [r.result.get("pipeline_seconds") for r in sel]
        ax_t.plot(v, secs, "o-", label=f"overlap {o:.0%}")
    ax.set_xlabel("train speed (km/h)")
    ax.set_ylabel("check point RMSE (m)")
    ax.set_title("position error against speed and overlap")
    if any_error:
        ax.legend(fontsize=8)
        ax.set_ylim(bottom=0)
    else:
        ax.text(0.5, 0.5, "no check point RMSE:\nreconstruct did not run", ha="center", va="center", transform=ax.transAxes)
    ax.grid(alpha=0.3)
    ax_t.set_xlabel("train speed (km/h)")
    ax_t.set_ylabel("pipeline time (s)")
    ax_t.set_title("time of each run")
    ax_t.legend(fontsize=8)
    ax_t.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(target) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return target
