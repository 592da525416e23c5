"""Shared pieces of the ``railsight`` command line: options, progress, the report table, the stage-command helper.

Modelled on rasterio's ``rio/options.py``: an argument or option that several
commands take is defined once here, so its name and help cannot drift apart
between commands, and every stage command runs through :func:`run_stage_command`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table

from railsight.errors import RailsightError

if TYPE_CHECKING:
    from railsight.pipeline import StageReport
    from railsight.project import Project

#: Messages, warnings and progress go to stderr; results to stdout.
console = Console(stderr=True)
out = Console()

FORCE_HELP = "Rerun even if up to date."


def force_option(help_text: str = FORCE_HELP) -> Any:
    """The ``--force`` option (flag ``--force/--no-force``), with a command's own help where it has one."""
    # No explicit name: typer derives --force/--no-force from the parameter, as it always has.
    return typer.Option(help=help_text)


def overwrite_option(help_text: str) -> Any:
    """The ``--overwrite`` option; each command says what it replaces."""
    return typer.Option(help=help_text)


#: The project folder of every stage command.
ProjectArg = Annotated[Path, typer.Argument(help="Project folder (made by 'railsight init').")]
#: ``--force`` of a stage command.
ForceOption = Annotated[bool, force_option()]

SchedulerOption = Annotated[
    str,
    typer.Option(
        "--scheduler",
        help="Where the chunks of a long corridor are mapped: serial (in this process), local (a Dask cluster on this machine), or a Dask scheduler's address tcp://HOST:8786.",
    ),
]
WorkersOption = Annotated[
    int | None, typer.Option("--workers", help="Worker processes of --scheduler local (default: one per chunks.threads CPU cores).")
]


class RichStageProgress:
    """Shows a stage's progress as a rich progress bar."""

    def __init__(self, progress: Progress, label: str) -> None:
        self._progress = progress
        self._label = label
        self._task: TaskID | None = None

    def start(self, total: float | None, description: str) -> None:
        """Begin a task of ``total`` units."""
        text = f"{self._label}: {description}"
        if self._task is None:
            self._task = self._progress.add_task(text, total=total)
        else:
            self._progress.reset(self._task, total=total, description=text)

    def advance(self, amount: float = 1.0) -> None:
        """Report progress."""
        if self._task is not None:
            self._progress.advance(self._task, amount)


def progress_bar() -> Progress:
    """The progress display of every long-running command (on stderr, kept when done)."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def print_error(exc: RailsightError) -> None:
    """Print a user error as one line (message and hint), without a traceback."""
    console.print(f"[bold red]error:[/bold red] {exc}", highlight=False, soft_wrap=True)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a :class:`RailsightError` into its one line and its exit code."""
    try:
        yield
    except RailsightError as exc:
        print_error(exc)
        raise typer.Exit(exc.exit_code) from None


def print_reports(reports: Sequence[StageReport]) -> None:
    """Print the table of how each stage fared (``railsight run``'s, and every stage command's)."""
    table = Table(title="railsight run")
    table.add_column("stage")
    table.add_column("outcome")
    table.add_column("seconds", justify="right")
    table.add_column("warnings", justify="right")
    table.add_column("notes")
    for rep in reports:
        notes = rep.reason if rep.outcome != "ran" else "; ".join(rep.warnings)
        style = {"ran": "green", "skipped": "dim", "not applicable": "yellow"}.get(rep.outcome, "")
        table.add_row(rep.name, f"[{style}]{rep.outcome}[/{style}]" if style else rep.outcome, f"{rep.seconds:.1f}",
                      str(len(rep.warnings)), notes, end_section=False)
    ran = [r for r in reports if r.outcome == "ran"]
    table.add_section()
    table.add_row("total", f"{len(ran)} ran", f"{sum(r.seconds for r in reports):.1f}", str(sum(len(r.warnings) for r in reports)), "")
    out.print(table)


def run_stage_command(
    name: str,
    project_dir: Path,
    force: bool,
    overrides: Mapping[str, object] | None = None,
    check: Callable[[Project], object] | None = None,
    context: AbstractContextManager[object] | None = None,
) -> tuple[Project, StageReport]:
    """What every stage command does: open the project, apply the overrides, run the stage, print its table.

    Parameters
    ----------
    name
        The stage, as :func:`railsight.pipeline.stage_by_name` knows it.
    project_dir
        The project folder.
    force
        Rerun even if the stage is up to date.
    overrides
        Dotted settings replaced for this run only (see :meth:`railsight.config.Settings.with_overrides`);
        ``railsight.yaml`` is not changed.
    check
        Called with the project after the overrides are validated and before the stage runs, to refuse
        early (with its own message) when an input the stage needs is missing.
    context
        Entered around the run (e.g. the scheduler of ``chunks``).

    Returns
    -------
    tuple
        The project and the stage's report.

    Raises
    ------
    typer.Exit
        With the error's exit code, after printing a :class:`RailsightError` as one line.
    """
    from railsight.pipeline import run_stage, stage_by_name
    from railsight.project import open_project

    with user_errors():
        project = open_project(project_dir)
        settings = project.settings()
        if overrides:
            settings = settings.with_overrides(overrides)
        if check is not None:
            check(project)
        stage = stage_by_name(name)
        with context if context is not None else nullcontext(), progress_bar() as bar:
            report = run_stage(stage, project, settings, RichStageProgress(bar, name), force=force)
    print_reports([report])
    return project, report
