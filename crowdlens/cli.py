"""The crowdlens command line: one command per stage. The only module that imports Typer.

Commands parse options, build a config from the dataclass defaults (the CLI restates none),
call one library function, write artifacts and print a short summary. Heavy libraries
(numba, torch, rerun, nflows) are imported inside the commands that need them, so
``crowdlens --help`` stays fast. Results go to stdout; progress and messages to stderr.
"""

from __future__ import annotations

import enum
import functools
import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Annotated, Any, TypeVar

import typer

from crowdlens import __version__
from crowdlens.provenance import CrowdlensError

app = typer.Typer(
    name="crowdlens",
    help="Risk-sensitive robot crowd navigation: simulate, generate datasets, train, evaluate.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

F = TypeVar("F", bound=Callable[..., Any])


class ScenarioName(str, enum.Enum):
    circle = "circle"
    street = "street"
    static = "static"


class PresetName(str, enum.Enum):
    paper = "paper"
    crowdnav = "crowdnav"


class PolicyName(str, enum.Enum):
    orca = "orca"
    force = "force"


def user_errors(func: F) -> F:
    """Turn a ``CrowdlensError`` into one line on stderr and exit code 1 (no traceback)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except CrowdlensError as exc:
            typer.echo(f"crowdlens: error: {exc}", err=True)
            raise typer.Exit(code=1) from None

    return wrapper  # type: ignore[return-value]


@contextmanager
def progress_bar(description: str, total: int, *, enabled: bool = True) -> Iterator[Callable[[int], None]]:
    """A rich progress bar on stderr; yields ``advance(n)``."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    console = Console(stderr=True)
    # Off when stderr is not a terminal: logs and pipes get no bar debris.
    with Progress(*columns, console=console, transient=True, disable=not (enabled and console.is_terminal)) as progress:
        task = progress.add_task(description, total=total)
        yield lambda n: progress.advance(task, n)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"crowdlens {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version_callback, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Risk-sensitive robot crowd navigation: simulate, generate datasets, train, evaluate."""


# --------------------------------------------------------------------------- simulate


@app.command()
@user_errors
def simulate(
    scenario: Annotated[ScenarioName, typer.Option(case_sensitive=False, help="Scenario of paper §V.A.")] = ScenarioName.circle,
    humans: Annotated[int | None, typer.Option(min=1, help="Number of humans [default: the preset's].")] = None,
    policy: Annotated[PolicyName, typer.Option(case_sensitive=False, help="Robot policy.")] = PolicyName.orca,
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 200,
    seed: Annotated[int, typer.Option(min=0, help="Root seed: episode i uses seed + i.")] = 0,
    preset: Annotated[PresetName, typer.Option(case_sensitive=False, help="Simulator defaults: paper or crowdnav.")] = PresetName.paper,
    robot_visible: Annotated[
        bool | None, typer.Option("--robot-visible/--robot-invisible", help="Do humans see the robot? [default: the preset's]")
    ] = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
    batch_size: Annotated[int, typer.Option(min=1, help="Episodes stepped together.")] = 1024,
) -> None:
    """Run episodes with a rule-based robot and print success / collision / timeout rates."""
    from crowdlens.config import sim_config_from_preset
    from crowdlens.seeding import episode_seeds
    from crowdlens.sim.summary import run_policy_episodes, summarize

    cfg = sim_config_from_preset(preset.value, scenario=scenario.value, n_humans=humans, robot_visible=robot_visible)
    with progress_bar(f"simulate {cfg.scenario} × {cfg.n_humans} humans ({policy.value})", episodes) as advance:
        records = run_policy_episodes(cfg, policy.value, episode_seeds(seed, episodes), batch_size=batch_size, on_episode_end=advance)
    stats = summarize(records)
    if json_output:
        typer.echo(json.dumps(stats))
        return
    typer.echo(
        f"{stats['episodes']} episodes of {cfg.scenario} with {cfg.n_humans} humans, {policy.value} robot "
        f"(robot {'visible' if cfg.robot_visible else 'invisible'}):\n"
        f"  success {stats['success_rate']:.3f}  collision {stats['collision_rate']:.3f}  timeout {stats['timeout_rate']:.3f}\n"
        f"  nav time {_fmt(stats['nav_time'], 's')} (successes)  min separation {_fmt(stats['min_separation'], 'm')}"
    )


def _fmt(value: float | None, unit: str) -> str:
    return "n/a" if value is None else f"{value:.2f} {unit}"


def main() -> None:
    """Console entry point: usage errors print one line and exit 2, user errors exit 1."""
    try:
        code = app(standalone_mode=False)
    except typer.Abort:
        typer.echo("crowdlens: aborted", err=True)
        sys.exit(1)
    except Exception as exc:  # Click's usage errors carry exit_code and format_message
        if hasattr(exc, "exit_code") and hasattr(exc, "format_message"):
            message = " ".join(exc.format_message().split())
            typer.echo(f"crowdlens: error: {message}", err=True)
            sys.exit(exc.exit_code)
        raise
    sys.exit(code if isinstance(code, int) else 0)
