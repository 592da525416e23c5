"""The ``railsight`` command line: thin commands that parse, call a stage, and summarise.

User errors (``RailsightError``) are printed as one line without a traceback
and exit with the error's code; see :mod:`railsight.errors`.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from railsight import __version__
from railsight.cli_options import (
    ForceOption,
    ProjectArg,
    RichStageProgress,
    SchedulerOption,
    WorkersOption,
    console,
    force_option,
    out,
    overwrite_option,
    print_error,
    print_reports,
    progress_bar,
    run_stage_command,
)
from railsight.errors import ParameterError, RailsightError

if TYPE_CHECKING:
    from railsight.project import Project
    from railsight.study import StudyRun

app = typer.Typer(
    name="railsight",
    help="Map railway track from a locomotive camera and GNSS: calibrate, ingest, key frames, "
    "reconstruct, orthophoto, rails and gauge.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _print_version(value: bool) -> None:
    if value:
        out.print(f"railsight {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log what each stage does.")] = False,
    version: Annotated[
        bool, typer.Option("--version", help="Print the version and exit.", is_eager=True, callback=_print_version)
    ] = False,
) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the campaign into (must not exist, or use --overwrite).")],
    preset: Annotated[str, typer.Option(help="Scenario: demo, paper-10kph, paper-30kph, test-small, test-curve, two-track, geometry.")] = "demo",
    speed_kph: Annotated[float | None, typer.Option("--speed-kph", help="Train speed in km/h (paper: 10, 20, 30, 40).")] = None,
    length_m: Annotated[float | None, typer.Option("--length-m", help="Length of the simulated corridor in metres.")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed; the same seed gives the same campaign.")] = None,
    radius_m: Annotated[float | None, typer.Option("--radius-m", help="Radius of the circular curve in metres (>= 100; 0 = straight).")] = None,
    crs: Annotated[str | None, typer.Option(help="Projected CRS of the world and the survey files, e.g. EPSG:32636.")] = None,
    gnss_noise: Annotated[str | None, typer.Option("--gnss-noise", help="GNSS noise model: rtk (about 2 cm), float (about 10 cm) or standalone (about 2 m, drifting).")] = None,
    gnss_rate_hz: Annotated[float | None, typer.Option("--gnss-rate-hz", help="GNSS fix rate, 1 to 10 Hz.")] = None,
    second_track: Annotated[bool | None, typer.Option("--second-track/--single-track", help="Add a second track 4.5 m beside the first.")] = None,
    gauge_defect: Annotated[bool | None, typer.Option("--gauge-defect/--no-gauge-defect", help="Add a +20 mm gauge widening over 8 m.")] = None,
    gcp_spacing_m: Annotated[float | None, typer.Option("--gcp-spacing-m", help="Distance between ground control targets along the line.")] = None,
    cant_mm: Annotated[float | None, typer.Option("--cant-mm", help="Design cant on the curve in mm (outer rail high, ramped along the transitions; 0 to 200).")] = None,
    track_shift: Annotated[list[str] | None, typer.Option("--track-shift", help="Shift the track over a stretch: FROM_M:TO_M:LATERAL_MM[:VERTICAL_MM] (chainages in m, + left / + up, 2 m ramps inside the stretch); repeatable.")] = None,
    randomize: Annotated[int | None, typer.Option("--randomize", help="Draw the set-up (lens, mounting, lever arm, speed profile, GNSS, clock, targets) from this seed, on the preset's corridor; truth/campaign.json says what was drawn.")] = None,
    overwrite: Annotated[bool, overwrite_option("Replace OUT_DIR if it exists.")] = False,
) -> None:
    """Write a synthetic field campaign (video, GNSS, chessboards, GCPs, survey) with its exact truth."""
    from railsight.sim.presets import campaign_spec, draw_campaign, parse_track_shift

    shifts = tuple(parse_track_shift(x) for x in track_shift) if track_shift else None
    spec = campaign_spec(
        preset,
        speed_kph=speed_kph,
        length_m=length_m,
        seed=seed,
        radius_m=radius_m,
        crs=crs,
        gnss_noise=gnss_noise,
        gnss_rate_hz=gnss_rate_hz,
        second_track=second_track,
        gauge_defect=gauge_defect,
        gcp_spacing_m=gcp_spacing_m,
        cant_mm=cant_mm,
        track_shifts=shifts,
    )
    if randomize is not None:
        spec = draw_campaign(randomize, base=spec)
    from railsight.sim.campaign import simulate_campaign

    with progress_bar() as bar:
        summary = simulate_campaign(out_dir, spec, RichStageProgress(bar, "simulate"), overwrite=overwrite)
    out.print(f"campaign written to [bold]{out_dir}[/bold]: {summary}")


@app.command()
def init(
    project: Annotated[Path, typer.Argument(help="Project folder to create.")],
    campaign: Annotated[Path | None, typer.Option(help="Campaign folder laid out as DESIGN.md describes.")] = None,
    video: Annotated[list[Path] | None, typer.Option(help="Video file(s), if no --campaign.")] = None,
    gnss: Annotated[list[Path] | None, typer.Option(help="GNSS log(s): NMEA, GPX, CSV or the GoPro MP4 itself.")] = None,
    camera: Annotated[Path | None, typer.Option(help="camera.json from an earlier calibration.")] = None,
    gcps: Annotated[Path | None, typer.Option(help="Ground control CSV (id,e,n,h,kind).")] = None,
    survey: Annotated[Path | None, typer.Option(help="Total-station survey CSV (id,e,n,h,kind).")] = None,
    crs: Annotated[str | None, typer.Option(help="EPSG:XXXX of the survey and outputs, or 'auto' (UTM zone of the data).")] = None,
    overwrite: Annotated[bool, overwrite_option("Replace an existing project's settings.")] = False,
) -> None:
    """Create a project folder with railsight.yaml holding every setting."""
    from railsight.config import settings_for_inputs, validate_crs
    from railsight.errors import InputError
    from railsight.io.campaign import read_campaign
    from railsight.project import create_project

    if campaign is None and not video:
        raise ParameterError("give --campaign DIR or --video FILE", hint="see 'railsight init --help'")
    for path in [*(video or []), *(gnss or []), *(p for p in (camera, gcps, survey) if p is not None)]:
        if not path.is_file():
            raise InputError(f"{path}: no such file")
    if crs is not None:
        crs = validate_crs(crs)
    found = read_campaign(campaign) if campaign is not None else None
    settings = settings_for_inputs(
        campaign=found, video=video, gnss=gnss, camera=camera, gcps=gcps, survey=survey, crs=crs
    )
    created = create_project(project, settings, overwrite=overwrite)
    out.print(f"project created: [bold]{created.config_path}[/bold]")
    out.print(f"next: railsight run {project}")


@app.command()
def calibrate(
    images: Annotated[list[Path] | None, typer.Argument(help="Chessboard photos, or a project folder.")] = None,
    pattern: Annotated[str | None, typer.Option(help="Inner corners as COLSxROWS, e.g. 9x6.")] = None,
    square_mm: Annotated[float | None, typer.Option("--square-mm", help="Side of one square in mm.")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Where to write camera.json.")] = None,
    model: Annotated[str, typer.Option(help="Lens model: opencv (k1 k2 k3 p1 p2) or fisheye.")] = "opencv",
    overwrite: Annotated[bool, overwrite_option("Replace an existing camera.json.")] = False,
    force: Annotated[bool, force_option("In a project: rerun even if up to date.")] = False,
) -> None:
    """Calibrate the camera from chessboard photos (Zhang's method, OpenCV)."""
    if images and len(images) == 1 and images[0].is_dir() and (images[0] / "railsight.yaml").is_file():
        run_stage_command("calibrate", images[0], force)
        return
    from railsight.stages.calibrate import calibrate_files, parse_pattern

    if not images:
        raise ParameterError("give chessboard photos (or a project folder)", hint="see 'railsight calibrate --help'")
    if pattern is None or square_mm is None or output is None:
        raise ParameterError("--pattern, --square-mm and -o are needed with photos", hint="e.g. --pattern 9x6 --square-mm 30 -o camera.json")
    if output.exists() and not overwrite:
        raise ParameterError(f"{output}: exists already", hint="use --overwrite to replace it")
    cols, rows = parse_pattern(pattern)
    result = calibrate_files(images, cols, rows, square_mm, output, model=model)
    out.print(result.describe() if hasattr(result, "describe") else f"camera written to {output}")


@app.command()
def ingest(
    project: ProjectArg,
    force: ForceOption = False,
    clock_offset_s: Annotated[
        float | None,
        typer.Option("--clock-offset-s", help="GNSS UTC (POSIX seconds) at video time 0; overrides ingest.clock_offset_s."),
    ] = None,
) -> None:
    """Decode the video(s), read the GNSS log(s), synchronise, and write per-frame camera positions."""
    overrides = {} if clock_offset_s is None else {"ingest.clock_offset_s": clock_offset_s}
    run_stage_command("ingest", project, force, overrides)


@app.command()
def keyframes(
    project: ProjectArg,
    overlap: Annotated[
        float | None,
        typer.Option("--overlap", help="Overlap wanted between consecutive key frames, in (0.5, 0.99); overrides keyframes.overlap for this run (the file is not changed)."),
    ] = None,
    force: ForceOption = False,
) -> None:
    """Select the fewest key frames that overlap by the target (feature-matched homography), undistorted, with masks."""
    overrides = {} if overlap is None else {"keyframes.overlap": overlap}
    run_stage_command("keyframes", project, force, overrides)


@app.command()
def reconstruct(project: ProjectArg, force: ForceOption = False) -> None:
    """Build the 3D model of the key frames (pycolmap SfM), tie it to GNSS and the ground control."""
    run_stage_command("reconstruct", project, force)


@app.command()
def ortho(
    project: ProjectArg,
    gsd: Annotated[
        float | None,
        typer.Option("--gsd", help="Ground sampling distance in metres (default ortho.gsd_m, 0.01); overrides it for this run (the file is not changed)."),
    ] = None,
    force: ForceOption = False,
) -> None:
    """Render the corridor's true orthophoto and surface model as COGs (ortho/ortho.tif, ortho/dsm.tif)."""
    from railsight.stages.ortho import require_reconstruction

    overrides = {} if gsd is None else {"ortho.gsd_m": gsd}
    run_stage_command("ortho", project, force, overrides, check=require_reconstruction)


@app.command()
def detect(
    project: Annotated[Path | None, typer.Argument(help="Project folder (uses its ortho/ortho.tif); omit with --ortho.")] = None,
    ortho: Annotated[Path | None, typer.Option("--ortho", help="Any georeferenced orthophoto (GeoTIFF) instead of a project's.")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="With --ortho: folder for rails.gpkg, quicklook.png, detect.json.")] = None,
    method: Annotated[str | None, typer.Option(help="railsight (default) or paper (the plain chain); overrides detect.method.")] = None,
    training: Annotated[Path | None, typer.Option(help="Training polygons (GeoPackage/GeoJSON, 'class' = track / non-track).")] = None,
    reproject: Annotated[str | None, typer.Option(help="Read an ortho in degrees reprojected to this projected CRS (EPSG:XXXX).")] = None,
    line_speed_kph: Annotated[float | None, typer.Option("--line-speed-kph", help="With --ortho: line speed for the gauge tolerance class (default 100).")] = None,
    overwrite: Annotated[bool, overwrite_option("With --ortho: write into a non-empty output folder.")] = False,
    force: Annotated[bool, force_option("In a project: rerun even if up to date.")] = False,
    debug: Annotated[bool, typer.Option(help="Also write debug.png: every step of the chain on one window of the ortho (detect.debug).")] = False,
) -> None:
    """Find rails, centre lines and gauge (with tolerance classes) in an orthophoto: rails.gpkg and a quick-look PNG."""
    from railsight.config import Settings, validate_crs

    if reproject is not None:
        reproject = validate_crs(reproject)
    overrides: dict[str, object] = {}
    if method is not None:
        if method not in ("railsight", "paper"):
            raise ParameterError(f"--method {method!r}: must be railsight or paper")
        overrides["detect.method"] = method
    if reproject is not None:
        overrides["detect.reproject_crs"] = reproject
    if debug:
        overrides["detect.debug"] = True
    if ortho is not None:
        if project is not None:
            raise ParameterError("give a PROJECT or --ortho, not both", hint="see 'railsight detect --help'")
        if output is None:
            raise ParameterError("--ortho needs -o OUT_DIR", hint="e.g. railsight detect --ortho ortho.tif -o rails/")
        from railsight.stages.detect import detect_file

        if line_speed_kph is not None:
            overrides["project.line_speed_kph"] = line_speed_kph
        settings = Settings().with_overrides(overrides)
        with progress_bar() as bar:
            result = detect_file(ortho, output, settings, overwrite=overwrite, training=training, progress=RichStageProgress(bar, "detect"))
        for w in result.warnings:
            console.print(f"[yellow]warning:[/yellow] {w}", highlight=False)
        out.print(f"rails written to [bold]{output}[/bold]: {result.summary}")
        return
    if project is None:
        raise ParameterError("give a PROJECT folder or --ortho ORTHO.tif -o OUT_DIR", hint="see 'railsight detect --help'")
    if training is not None:
        overrides["detect.training"] = str(training.resolve())
    given = project
    run_stage_command("detect", project, force, overrides, check=lambda proj: _require_ortho(proj, given))


def _require_ortho(project: Project, given: Path) -> None:
    """Refuse ``detect`` in a project without an orthophoto, saying how to get one (for the folder as ``given``)."""
    from railsight.errors import ProjectError

    ortho_file = project.stage_dir("ortho") / "ortho.tif"
    if not ortho_file.is_file():
        raise ProjectError(
            f"{ortho_file}: no orthophoto in the project",
            hint=f"run 'railsight run {given} --until ortho', or use 'railsight detect --ortho FILE -o DIR'",
        )


@app.command()
def chunks(
    project: ProjectArg,
    scheduler: SchedulerOption = "local",
    workers: WorkersOption = None,
    force: ForceOption = False,
) -> None:
    """Cut a long corridor into overlapping chunks and map each (key frames to rails), on a Dask cluster or serially."""
    from railsight.scheduling import Scheduler, use_scheduler

    run_stage_command("chunks", project, force, context=use_scheduler(Scheduler.parse(scheduler, workers)))


@app.command()
def run(
    project: ProjectArg,
    from_stage: Annotated[str | None, typer.Option("--from", help="First stage to run.")] = None,
    until_stage: Annotated[str | None, typer.Option("--until", help="Last stage to run.")] = None,
    force: Annotated[bool, force_option("Rerun the selected stages even if up to date.")] = False,
    scheduler: SchedulerOption = "local",
    workers: WorkersOption = None,
) -> None:
    """Run the pipeline's stages in order, skipping those whose inputs and settings are unchanged."""
    from railsight.pipeline import run_pipeline
    from railsight.project import open_project
    from railsight.scheduling import Scheduler, use_scheduler

    choice = Scheduler.parse(scheduler, workers)
    proj = open_project(project)
    with use_scheduler(choice), progress_bar() as bar:
        reports = run_pipeline(
            proj, from_stage, until_stage, force, progress_for=lambda st: RichStageProgress(bar, st.name)
        )
    print_reports(reports)


@app.command()
def demo(
    out_dir: Annotated[Path, typer.Argument(help="Folder for the demo campaign and project.")] = Path("demo"),
    overwrite: Annotated[bool, overwrite_option("Replace an existing demo folder.")] = False,
) -> None:
    """Simulate the demo corridor, run every stage, evaluate, report, and print where the report is."""
    from railsight.config import settings_for_inputs
    from railsight.io.campaign import read_campaign
    from railsight.pipeline import stage_by_name
    from railsight.project import create_project
    from railsight.sim.campaign import simulate_campaign
    from railsight.sim.presets import campaign_spec
    from railsight.study import run_everything, tail_stages

    campaign_dir = out_dir / "campaign"
    project_dir = out_dir / "project"
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise ParameterError(f"{out_dir}: exists already", hint="use --overwrite, or name another folder")
    with progress_bar() as bar:
        simulate_campaign(campaign_dir, campaign_spec("demo"), RichStageProgress(bar, "simulate"), overwrite=True)
        project = create_project(project_dir, settings_for_inputs(campaign=read_campaign(campaign_dir)), overwrite=True)
        reports = run_everything(project, force=True, progress_for=lambda st: RichStageProgress(bar, st.name))
    print_reports(reports)
    out.print(f"campaign: [bold]{campaign_dir.resolve()}[/bold]")
    out.print(f"project:  [bold]{project_dir.resolve()}[/bold]")
    folders = {st.name: st.folder for st in tail_stages()}
    for rep in reports:
        if rep.outcome == "ran":
            folder = folders.get(rep.name) or stage_by_name(rep.name).folder
            out.print(f"  {rep.name:<12} {project.stage_dir(folder)}")
    metrics = project.stage_dir("evaluate") / "metrics.json"
    if metrics.is_file():
        import json

        m = json.loads(metrics.read_text(encoding="utf-8"))
        shown = ", ".join(f"{k} {m.get(k)}" for k in ("checkpoint_rmse_m", "rail_rmse_m", "gauge_rmse_mm", "completeness"))
        out.print(f"accuracy: {shown}")
    out.print(f"report:   [bold]{project.stage_dir('report') / 'index.html'}[/bold]", soft_wrap=True)


@app.command()
def evaluate(project: ProjectArg, force: ForceOption = False) -> None:
    """Accuracy: check points, rails and gauge against the survey (and a simulated campaign's truth) into evaluate/metrics.json."""
    import json

    proj, _ = run_stage_command("evaluate", project, force)
    m = json.loads((proj.stage_dir("evaluate") / "metrics.json").read_text(encoding="utf-8"))
    ref = m.get("reference", {})
    for key in ("checkpoint_rmse_m", "rail_rmse_m", "gauge_rmse_mm", "completeness", "correctness", "false_detection_m"):
        out.print(f"{key:<20} {m.get(key)!s:<10} {('against the ' + ref[key]) if ref.get(key) else ''}")


@app.command()
def report(project: ProjectArg, force: ForceOption = False) -> None:
    """Write report/index.html: one self-contained page (no network needed) of inputs, stages, results and accuracy."""
    proj, _ = run_stage_command("report", project, force)
    out.print(f"report: [bold]{proj.stage_dir('report') / 'index.html'}[/bold]", soft_wrap=True)


@app.command()
def study(
    out_dir: Annotated[Path, typer.Argument(help="Study folder (an existing one is resumed: finished runs are not redone).")],
    speeds: Annotated[str, typer.Option(help="Train speeds in km/h, comma-separated.")] = "10,20,30,40",
    overlaps: Annotated[str, typer.Option(help="Key-frame overlaps, comma-separated (0.5..0.99).")] = "0.85,0.90,0.95",
    preset: Annotated[str, typer.Option(help="Simulated scenario (see 'railsight simulate --help').")] = "demo",
    length_m: Annotated[float, typer.Option("--length-m", help="Corridor length per run in metres (short keeps the study practical).")] = 40.0,
    seed: Annotated[int | None, typer.Option(help="Random seed of the simulated campaigns.")] = None,
    until_stage: Annotated[str | None, typer.Option("--until", help="Last pipeline stage to run (evaluate and report always run).")] = None,
) -> None:
    """Simulate and run the pipeline for every speed × overlap, and draw the paper's Fig. 5 from the runs."""
    from railsight.study import parse_list, run_study

    v = parse_list(speeds, "--speeds", 1.0, 160.0)
    o = parse_list(overlaps, "--overlaps", 0.51, 0.98)
    table = Table(title=f"railsight study {out_dir}")
    for col in ("speed km/h", "overlap", "outcome", "key frames", "check point RMSE m", "rail RMSE m", "seconds"):
        table.add_column(col, justify="right" if col not in ("outcome",) else "left")

    def row(run: StudyRun) -> None:
        r = run.result
        table.add_row(f"{run.speed_kph:g}", f"{run.overlap:.2f}", run.outcome if "error" not in r else f"failed: {r['error'][:60]}",
                      str(r.get("keyframes")), str(r.get("checkpoint_rmse_truth_m") or r.get("checkpoint_rmse_survey_m")),
                      str(r.get("rail_rmse_m")), str(r.get("pipeline_seconds")))

    with progress_bar() as bar:
        runs = run_study(out_dir, v, o, preset=preset, length_m=length_m, seed=seed, until_stage=until_stage,
                         progress_for=lambda st: RichStageProgress(bar, st.name), on_run=row)
    out.print(table)
    out.print(f"figure: [bold]{out_dir / 'fig5.png'}[/bold]  table: {out_dir / 'study.csv'}", soft_wrap=True)
    if any(r.outcome == "failed" for r in runs):
        raise typer.Exit(1)


@app.command()
def compare(
    old: Annotated[Path, typer.Argument(help="The earlier campaign: a project folder, a 'detect --ortho' output folder or its rails.gpkg.")],
    new: Annotated[Path, typer.Argument(help="The later campaign, likewise (same line, same CRS).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder for change.gpkg, compare.json and compare.html.")],
    overwrite: Annotated[bool, overwrite_option("Replace a non-empty output folder.")] = False,
    step_m: Annotated[float, typer.Option("--step-m", help="Station spacing along the old centre lines (m).")] = 1.0,
    threshold_mm: Annotated[float, typer.Option("--threshold-mm", help="List stretches whose shift or change exceeds this (mm).")] = 10.0,
) -> None:
    """Change between two campaigns of the same line: per metre each rail's and centre line's shift, gauge and cant change, and the defects new, grown or gone."""
    from railsight.compare import compare_projects
    from railsight.core.compare import CompareParams

    run = compare_projects(old, new, output, overwrite=overwrite, params=CompareParams(step_m=step_m, threshold_mm=threshold_mm))
    s = run.summary
    if s["vertical_note"]:
        console.print(f"[yellow]note:[/yellow] {s['vertical_note']}", highlight=False, soft_wrap=True)  # a path is never cut mid-word
    lateral = s["fields"]["lateral_centre_mm"]
    out.print(f"{len(s['tracks'])} track(s) matched over {s['overlap_m']:.0f} m, {s['stations']} stations; "
              f"largest centre-line shift {lateral['max_abs_mm'] if lateral else 'n/a'} mm; {len(s['changes'])} stretch(es) over {threshold_mm:g} mm; "
              f"defects {s['defects'] or 'none'}")
    out.print(f"written to [bold]{output}[/bold]: change.gpkg, compare.json, compare.html", soft_wrap=True)


def main() -> None:
    """Entry point: run the app, turning user errors into one line and an exit code."""
    # Standalone mode lets the CLI library report usage errors itself (exit 2).
    try:
        app()
    except RailsightError as exc:
        print_error(exc)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
