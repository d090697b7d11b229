"""The crowdlens command line: one command per stage. The only module that imports Typer.

Commands parse options, build a config from the dataclass defaults (the CLI restates none:
every option defaults to None and only overrides; help texts read the defaults from the
configs), call one library function, write artifacts and print a short summary. Heavy
libraries (numba, torch, rerun, nflows) are imported inside the commands that need them, so
``crowdlens --help`` stays fast. Results go to stdout; progress and messages to stderr.
"""

import contextlib
import enum
import functools
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn, TypeVar

import typer

from crowdlens import __version__
from crowdlens.config import (
    DEFAULT_OBSERVATION,
    DEFAULT_PRESET,
    GENERATE_BATCH_SIZE,
    GENERATE_WORKERS,
    RUN_DIRECTORIES,
    SWEEP_LOCAL_WORKERS,
    SWEEP_METHODS,
    Backend,
    CalibrateConfig,
    DetectorConfig,
    EvalConfig,
    GenerateConfig,
    PipelineConfig,
    SimulateConfig,
    TrainSettings,
    default,
    override,
    parse_assignments,
    sim_config,
)
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CQLESMNE, CQLLDM

# Plain Click help: Rich's help renderer costs about 0.25 s per `--help`, most of the 0.3 s budget.
# (No ``from __future__ import annotations`` either: Typer would eval every string annotation.)
app = typer.Typer(
    rich_markup_mode=None,
    name="crowdlens",
    help="Risk-sensitive robot crowd navigation: simulate, generate datasets, train, evaluate.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

F = TypeVar("F", bound=Callable[..., Any])


def _default(cls: type[Any], field: str) -> str:
    """`` [default: <value>]`` read from a config class (help texts never restate a default)."""
    value = default(cls, field)
    return f" [default: {value}]"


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
    """Turn a user error into one line on stderr and exit code 2 (no traceback).

    User errors are ``CrowdlensError`` (bad input the library recognised) and file-system
    errors on a path (a missing or unreadable input, an unwritable output: ``OSError`` with a
    file name). Anything else is an internal failure: the traceback, exit code 1.
    """

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except CrowdlensError as exc:
            typer.echo(f"crowdlens: error: {exc}", err=True)
            raise typer.Exit(code=2) from None
        except OSError as exc:
            if exc.filename is None:
                raise
            typer.echo(f"crowdlens: error: {exc.filename}: {exc.strerror or exc}", err=True)
            raise typer.Exit(code=2) from None

    return wrapper  # type: ignore[return-value]


def emit(text: str) -> None:
    """Print a command's result on stdout.

    A stdout that cannot take it (``> file`` on a full disk, a closed terminal) is a user error,
    one line and exit code 2; the command's files are written by then. A reader that has gone
    (``| head``) is left to Click, which ends quietly.
    """
    try:
        typer.echo(text)
    except BrokenPipeError:
        raise
    except OSError as exc:
        # The unwritten text stays in stdout's buffer: point the descriptor at /dev/null so that
        # the interpreter's last flush does not fail again ("Exception ignored", exit code 120).
        with contextlib.suppress(OSError, ValueError, AttributeError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        raise CrowdlensError(f"cannot write the result to standard output: {exc.strerror or exc}") from None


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


# --------------------------------------------------------------------------- shared scenario options

ScenarioOpt = Annotated[
    ScenarioName | None, typer.Option(case_sensitive=False, help="Scenario of paper §V.A" + _default(EvalConfig, "sim.scenario"))
]
HumansOpt = Annotated[int | None, typer.Option(min=1, help="Number of humans" + _default(EvalConfig, "sim.n_humans"))]
PresetOpt = Annotated[
    PresetName | None, typer.Option(case_sensitive=False, help=f"Simulator defaults: paper or crowdnav [default: {DEFAULT_PRESET}].")
]
VisibleOpt = Annotated[
    bool | None,
    typer.Option("--robot-visible/--robot-invisible", help="Do humans see the robot?" + _default(EvalConfig, "sim.robot_visible")),
]
QuantizationOpt = Annotated[
    bool | None,
    typer.Option(
        "--human-quantization/--no-human-quantization",
        help="Humans execute the nearest of the 81 actions (§V.B)" + _default(EvalConfig, "sim.human_action_quantization"),
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]


def _sim(
    preset: PresetName | None, scenario: ScenarioName | None, humans: int | None, robot_visible: bool | None, quantization: bool | None
) -> Any:
    """The preset's simulator with the scenario flags a command was given (None keeps the preset's)."""
    return sim_config(
        preset.value if preset else DEFAULT_PRESET,
        scenario=scenario.value if scenario else None,
        n_humans=humans,
        robot_visible=robot_visible,
        human_action_quantization=quantization,
    )


# --------------------------------------------------------------------------- simulate


@app.command()
@user_errors
def simulate(
    scenario: ScenarioOpt = None,
    humans: HumansOpt = None,
    policy: Annotated[
        PolicyName | None, typer.Option(case_sensitive=False, help="Robot policy" + _default(SimulateConfig, "policy"))
    ] = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="Number of episodes" + _default(SimulateConfig, "episodes"))] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Root seed: episode i uses seed + i" + _default(SimulateConfig, "seed"))] = None,
    preset: PresetOpt = None,
    robot_visible: VisibleOpt = None,
    human_quantization: QuantizationOpt = None,
    json_output: JsonOpt = False,
    batch_size: Annotated[
        int | None, typer.Option(min=1, help="Episodes stepped together" + _default(SimulateConfig, "batch_size"))
    ] = None,
) -> None:
    """Run episodes with a rule-based robot and print success / collision / timeout rates."""
    from crowdlens.experiments.simulate import simulate as run_simulation

    cfg = override(
        SimulateConfig(sim=_sim(preset, scenario, humans, robot_visible, human_quantization)),
        {"policy": policy.value if policy else None, "episodes": episodes, "seed": seed, "batch_size": batch_size},
    )
    with progress_bar(f"simulate {cfg.sim.scenario} × {cfg.sim.n_humans} humans ({cfg.policy})", cfg.episodes) as advance:
        row = run_simulation(cfg, on_episode_end=advance).row(0, named=True)
    keys = ("episodes", "success_rate", "collision_rate", "timeout_rate", "nav_time_s", "min_separation_m")
    stats = {key: row[key] for key in keys}
    if json_output:
        emit(json.dumps(stats))
        return
    emit(
        f"{stats['episodes']} episodes of {cfg.sim.scenario} with {cfg.sim.n_humans} humans, {cfg.policy} robot "
        f"(robot {'visible' if cfg.sim.robot_visible else 'invisible'}):\n"
        f"  success {stats['success_rate']:.3f}  collision {stats['collision_rate']:.3f}  timeout {stats['timeout_rate']:.3f}\n"
        f"  nav time {_fmt(stats['nav_time_s'], 's')} (successes)  min separation {_fmt(stats['min_separation_m'], 'm')}"
    )


def _fmt(value: float | None, unit: str) -> str:
    return "n/a" if value is None else f"{value:.2f} {unit}"


# --------------------------------------------------------------------------- generate, data (datasets)


class ExportFormat(str, enum.Enum):
    minari = "minari"
    d3rlpy = "d3rlpy"


class ObservationKind(str, enum.Enum):
    ego = "ego"
    joint = "joint"


def _mib(n_bytes: int) -> str:
    return f"{n_bytes / 2**20:.1f} MiB"


def _is_interrupt(exc: BaseException | None) -> bool:
    # numba turns a KeyboardInterrupt raised inside a kernel into a SystemError with it as context
    while exc is not None:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _raise_interrupt(signum: int, frame: Any) -> None:
    """The SIGINT and SIGTERM handler: raise KeyboardInterrupt where the main thread is, unless that is in llvmlite.

    An exception raised in one of llvmlite's ctypes callbacks (numba compiling or loading a cached
    kernel) is dropped by ctypes and LLVM then crashes: measured, a SIGTERM 0.5 s into an
    ``evaluate`` ended it with a segfault (exit -11) and left its lock. There the signal is sent
    again 50 ms later, until the main thread is back in Python.
    """
    import os
    import threading

    while frame is not None:
        if "llvmlite" in frame.f_code.co_filename:
            threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()
            return
        frame = frame.f_back
    raise KeyboardInterrupt


@contextmanager
def _on_interrupt(handle: Callable[[], NoReturn]) -> Iterator[None]:
    """Run a block with Ctrl-C and SIGTERM raised as KeyboardInterrupt (:func:`_raise_interrupt`); either ends it with ``handle()``."""
    import signal

    previous = {signum: signal.signal(signum, _raise_interrupt) for signum in (signal.SIGINT, signal.SIGTERM)}
    interrupted = False
    try:
        yield
    except BaseException as exc:
        if not _is_interrupt(exc):
            raise
        interrupted = True
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if interrupted:
        handle()  # outside the except block: the interrupt is not chained to what it raises


def _interrupted_says(what: str) -> contextlib.AbstractContextManager[None]:
    """Ctrl-C or SIGTERM: one line saying ``what`` (what a resumable run kept and how to go on; that a write left
    nothing), exit 130."""

    def stop() -> NoReturn:
        typer.echo(f"crowdlens: interrupted; {what}", err=True)
        raise typer.Exit(130)

    return _on_interrupt(stop)


@app.command()
@user_errors
def generate(
    scenario: ScenarioOpt = None,
    humans: HumansOpt = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="Number of episodes" + _default(GenerateConfig, "episodes"))] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Root seed: episode i uses seed + i" + _default(GenerateConfig, "seed"))] = None,
    expert: Annotated[
        PolicyName | None,
        typer.Option(case_sensitive=False, help="Robot expert, quantized to the 81 actions" + _default(GenerateConfig, "expert")),
    ] = None,
    preset: PresetOpt = None,
    robot_visible: VisibleOpt = None,
    human_quantization: QuantizationOpt = None,
    viz_topics: Annotated[
        bool | None,
        typer.Option("--viz-topics/--no-viz-topics", help="Write the /viz/* viewer topics" + _default(GenerateConfig, "viz_topics")),
    ] = None,
    safety_space: Annotated[
        float | None, typer.Option(min=0.0, help="Extra clearance of the ORCA expert, m" + _default(GenerateConfig, "expert_safety_space"))
    ] = None,
    out: Annotated[str | None, typer.Option(help="Output .mcap [default: datasets/generate-<scenario><N>-<hash>-s<seed>.mcap].")] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help=f"Processes to spread each batch over (1 is usually fastest) [default: {GENERATE_WORKERS}].")
    ] = None,
    batch_size: Annotated[
        int | None, typer.Option(min=1, help=f"Episodes stepped together and written per batch [default: {GENERATE_BATCH_SIZE}].")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace a crowdlens dataset of another configuration at --out (never another file).")
    ] = False,
    json_output: JsonOpt = False,
) -> None:
    """Generate ORCA demonstrations (paper §V.B) into an MCAP dataset, atomically."""
    from crowdlens.data.generate import default_output_path, generate_dataset

    sim = _sim(preset, scenario, humans, robot_visible, human_quantization)
    cfg = override(
        GenerateConfig(sim=sim),
        {
            "expert": expert.value if expert else None,
            "episodes": episodes,
            "seed": seed,
            "viz_topics": viz_topics,
            "expert_safety_space": safety_space,
        },
    )
    path = out if out is not None else default_output_path(cfg)
    label = f"generate {cfg.sim.scenario} × {cfg.sim.n_humans} humans ({cfg.expert})"
    try:
        with _interrupted_says(f"nothing written to {path}"), progress_bar(label, cfg.episodes) as advance:
            report = generate_dataset(
                path,
                cfg,
                workers=GENERATE_WORKERS if workers is None else workers,
                batch_size=GENERATE_BATCH_SIZE if batch_size is None else batch_size,
                on_episode_end=advance,
                overwrite=overwrite,
            )
    except OSError as exc:
        raise CrowdlensError(f"{path}: cannot write ({exc.strerror or exc})") from None
    if json_output:
        emit(json.dumps(report.to_dict()))
        return
    rates = "  ".join(f"{k} {v / report.episodes:.3f}" for k, v in report.outcomes.items())
    emit(
        f"wrote {report.path}: {report.episodes} episodes, {report.transitions} transitions, "
        f"{_mib(report.size_bytes)}\n  {rates}  mean length {report.mean_length:.1f} steps\n"
        f"  simulate {report.simulate_s:.2f} s, write {report.write_s:.2f} s; sha256 {report.file_sha256[:16]}"
    )


data_app = typer.Typer(rich_markup_mode=None, name="data", help="Inspect, validate and export MCAP datasets.", no_args_is_help=True)
app.add_typer(data_app, name="data")


@data_app.command("info")
@user_errors
def data_info(
    file: Annotated[str, typer.Argument(help="A crowdlens .mcap dataset.")],
    json_output: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Episodes, transitions, outcome rates, mean length, frequent actions, config and provenance."""
    from crowdlens.data.inspect import dataset_summary, format_dataset_info

    info = dataset_summary(file)
    if json_output:
        emit(json.dumps(info, sort_keys=True))
        return
    emit(format_dataset_info(info))


@data_app.command("validate")
@user_errors
def data_validate(file: Annotated[str, typer.Argument(help="A crowdlens .mcap dataset.")], json_output: JsonOpt = False) -> None:
    """Check schema, step continuity and episode closure; exit 2 with the first problem found."""
    import dataclasses

    from crowdlens.data.inspect import validate_dataset

    report = validate_dataset(file)
    if json_output:
        emit(json.dumps({**dataclasses.asdict(report), "ok": True}))
        return
    emit(f"{report.path}: ok ({report.episodes} episodes, {report.transitions} transitions, content hash verified)")


@data_app.command("export")
@user_errors
def data_export(
    file: Annotated[list[str], typer.Argument(help="One or more crowdlens .mcap datasets (or directories of them).")],
    fmt: Annotated[ExportFormat, typer.Option("--format", case_sensitive=False, help="Target format.")],
    out: Annotated[str, typer.Option(help="Output directory (Minari: its MINARI_DATASETS_PATH).")],
    observation: Annotated[
        ObservationKind | None,
        typer.Option(
            case_sensitive=False, help=f"ego: N×13 ego-centric rows; joint: raw world-frame state [default: {DEFAULT_OBSERVATION}]."
        ),
    ] = None,
    dataset_id: Annotated[str | None, typer.Option(help="Minari dataset id [default: crowdlens/<file stem>-v0].")] = None,
    json_output: JsonOpt = False,
) -> None:
    """Hand the transitions to Minari or d3rlpy (needs the crowdlens[minari] / crowdlens[d3rlpy] extra)."""
    from crowdlens.data.export import export

    kind = observation.value if observation else DEFAULT_OBSERVATION
    report = export(fmt.value, file, out, observation=kind, dataset_id=dataset_id)  # type: ignore[arg-type]
    if json_output:
        emit(json.dumps(report.to_dict()))
        return
    what = f" id {report.dataset_id}" if report.dataset_id else ""
    env = f"; recover_environment() gives {report.env_id}" if report.env_id else ""
    emit(
        f"wrote {report.format} dataset {report.path}{what}: {report.episodes} episodes, "
        f"{report.transitions} transitions, observation {report.observation} {report.observation_shape}{env}"
    )


# --------------------------------------------------------------------------- evaluate, sweep, summary


class MethodName(str, enum.Enum):
    cql = "cql"
    cql_ldm = "cql-ldm"
    cql_ldm_filter = "cql-ldm-filter"
    cql_esm = "cql-esm"
    cql_esm_ne = "cql-esm-ne"
    force = "force"
    orca = "orca"


class RecordChoice(str, enum.Enum):
    all = "all"
    failures = "failures"
    none = "none"


OPTION_NAMES = {"k": "--k", "delta": "--delta", "novelty_threshold": "--novelty", "novelty_quantile": "--novelty-quantile"}
"""How the CLI spells the method parameters it sets."""


def _csv(text: str | None, cast: Callable[[str], Any], option: str, *, unset: Sequence[Any] = ()) -> list[Any]:
    """The values of a comma-separated option; ``unset`` when it was not given (an empty text is refused)."""
    if text is None:
        return list(unset)
    try:
        values = [cast(item.strip()) for item in text.split(",") if item.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected a comma-separated list, got {text!r}", param_hint=option) from None
    if not values:
        raise typer.BadParameter("give at least one value", param_hint=option)
    return values


def _eval_config(
    sim: Any, episodes: int | None, seed: int | None, record: RecordChoice | None, steps: bool, latents: bool, ct_samples: int | None
) -> EvalConfig:
    changes = {"episodes": episodes, "seed": seed, "record": record.value if record else None, "ct_samples": ct_samples}
    if steps:
        changes["save_steps"] = True
    if latents:
        changes["save_latents"] = True
    return override(EvalConfig(sim=sim), changes)


def _paths(policy: str | None, ldm: str | None, ensemble: str | None, *, needs: Sequence[str] = ()) -> Any:
    """The checkpoints given; none given while the methods ``needs`` some: the shipped models."""
    from crowdlens.eval.methods import CheckpointPaths

    if policy is None and ldm is None and ensemble is None and needs:
        from crowdlens.shipped import shipped_models

        shipped = shipped_models()
        typer.echo("crowdlens: note: no checkpoint given: using the shipped models (crowdlens models lists them)", err=True)
        return CheckpointPaths(**{role: shipped.path(role) for role in ("policy", "ldm", "ensemble") if role in needs})
    return CheckpointPaths(
        policy=Path(policy) if policy else None, ldm=Path(ldm) if ldm else None, ensemble=Path(ensemble) if ensemble else None
    )


def _note_environments(sim: Any, files: Sequence[tuple[str, Path]]) -> None:
    """One note per way the (kind, path) checkpoints' training environment differs from the one about to run."""
    if not files:  # a rule-based method: no checkpoint, no shipped manifest to read
        return
    from crowdlens.experiments.evaluate import checkpoint_environment_notes
    from crowdlens.shipped import shipped_dataset_environments

    for note in checkpoint_environment_notes(sim, files, shipped_dataset_environments()):
        typer.echo(f"crowdlens: note: {note}", err=True)


def _calibration_path(text: str, method: str) -> Path:
    """A calibration file, ``shipped`` standing for the shipped calibration of ``method``."""
    if text != "shipped":
        return Path(text)
    from crowdlens.shipped import shipped_models

    found = shipped_models().calibration(method)
    if found is None:
        raise typer.BadParameter(
            f"no calibration of {method} ships with crowdlens (crowdlens models lists them)", param_hint="--calibration"
        )
    return found


PolicyOpt = Annotated[str | None, typer.Option(help="Policy checkpoint (cql, cql-ldm, cql-ldm-filter).")]
LdmOpt = Annotated[str | None, typer.Option(help="LDM checkpoint built on --policy (cql-ldm, cql-ldm-filter).")]
EnsembleOpt = Annotated[str | None, typer.Option(help="Ensemble checkpoint (cql-esm, cql-esm-ne).")]
EpisodesOpt = Annotated[int | None, typer.Option(min=1, help="Test episodes per run" + _default(EvalConfig, "episodes"))]
EvalSeedOpt = Annotated[int | None, typer.Option(min=0, help="Root seed of the test episodes" + _default(EvalConfig, "seed"))]
RecordOpt = Annotated[
    RecordChoice | None, typer.Option(case_sensitive=False, help="Episodes that get a Rerun recording" + _default(EvalConfig, "record"))
]
StepsOpt = Annotated[bool, typer.Option("--steps", help="Also write steps.parquet (G, δ, novelty, controller per step).")]
LatentsOpt = Annotated[bool, typer.Option("--latents", help="Also write the latents and trajectories of recorded episodes.")]
CTSamplesOpt = Annotated[
    int | None, typer.Option(min=0, help="States per episode timed at batch 1 for CT (0: no timing)" + _default(EvalConfig, "ct_samples"))
]


CalibrationOpt = Annotated[
    str | None,
    typer.Option(help="A crowdlens calibrate file (or `shipped`): the method's threshold comes from it (the checkpoints must match)."),
]


def _shipped_calibrations() -> list[Path]:
    from crowdlens.shipped import shipped_models

    return [f.path for f in shipped_models().files if f.role == "calibration"]


def _calibrated(path: Path, method: str, paths: Any, thresholds: dict[str, float | None]) -> Any:
    """The spec a calibration file gives ``method``, refusing thresholds given beside it."""
    from crowdlens.experiments.calibrate import apply_calibration, read_calibration

    given = [OPTION_NAMES[name] for name, value in thresholds.items() if value is not None]
    if given:
        raise typer.BadParameter(f"the threshold comes from the calibration file; drop {', '.join(given)}", param_hint="--calibration")
    return apply_calibration(read_calibration(path), method, paths)


@app.command()
@user_errors
def evaluate(
    method: Annotated[MethodName, typer.Option(case_sensitive=False, help="Method to evaluate.")],
    out: Annotated[str, typer.Option(help="Run directory to create, e.g. runs/eval/NAME.")],
    scenario: ScenarioOpt = None,
    humans: HumansOpt = None,
    episodes: EpisodesOpt = None,
    seed: EvalSeedOpt = None,
    policy: PolicyOpt = None,
    ldm: LdmOpt = None,
    ensemble: EnsembleOpt = None,
    k: Annotated[float | None, typer.Option(help="cql-ldm(-filter): δ = m + kσ" + _default(CQLLDM, "k"))] = None,
    delta: Annotated[float | None, typer.Option(help="cql-ldm(-filter): an absolute δ in nats instead of m + kσ.")] = None,
    novelty: Annotated[float | None, typer.Option(help="cql-esm-ne: absolute novelty threshold.")] = None,
    novelty_quantile: Annotated[
        float | None,
        typer.Option(help="cql-esm-ne: threshold as a quantile of the training novelty" + _default(CQLESMNE, "novelty_quantile")),
    ] = None,
    calibration: CalibrationOpt = None,
    record: RecordOpt = None,
    steps: StepsOpt = False,
    latents: LatentsOpt = False,
    ct_samples: CTSamplesOpt = None,
    preset: PresetOpt = None,
    robot_visible: VisibleOpt = None,
    human_quantization: QuantizationOpt = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Evaluate one method: every episode to episodes.parquet and a Rerun recording; print SR/TR/CR/RT/CT."""
    from crowdlens.eval.methods import method_class, method_spec
    from crowdlens.eval.metrics import format_summary, summary_records
    from crowdlens.experiments.evaluate import evaluate as run_evaluation

    thresholds = {"k": k, "delta": delta, "novelty_threshold": novelty, "novelty_quantile": novelty_quantile}
    calibration_file = _calibration_path(calibration, method.value) if calibration is not None else None
    if calibration_file is None:
        spec = method_spec(method.value, thresholds, option_names=OPTION_NAMES)  # bad parameters fail before any note
    paths = _paths(policy, ldm, ensemble, needs=method_class(method.value).needs)
    if calibration_file is not None:
        spec = _calibrated(calibration_file, method.value, paths, thresholds)
    cfg = _eval_config(
        _sim(preset, scenario, humans, robot_visible, human_quantization), episodes, seed, record, steps, latents, ct_samples
    )
    _note_environments(cfg.sim, paths.files())
    with progress_bar(f"evaluate {spec.name} on {cfg.sim.scenario} × {cfg.sim.n_humans}", cfg.episodes) as advance:
        outcome = run_evaluation(spec, cfg, paths, out, on_episode_end=advance, calibration=calibration_file)
    if json_output:
        emit(json.dumps(summary_records(outcome.summary)[0]))
        return
    emit(format_summary(outcome.summary))
    recordings = outcome.out_dir / "recordings"
    # --record none, or --record failures with none: there is nothing to open.
    opened = f"open the recordings: rerun {recordings}" if recordings.is_dir() else "no episode recorded"
    typer.echo(f"wrote {outcome.out_dir}  ({opened})", err=True)


class BackendName(str, enum.Enum):
    local = "local"
    ray = "ray"


BackendOpt = Annotated[
    BackendName | None,
    typer.Option(case_sensitive=False, help="Where the tasks run: local processes or Ray tasks" + _default(Backend, "kind")),
]
AddressOpt = Annotated[
    str | None,
    typer.Option(help="Ray cluster: auto, or ray://host:port [default: a Ray instance started on this machine for the run]."),
]


def _backend(backend: BackendName | None, address: str | None, workers: int | None = None) -> Backend:
    """The ``--backend`` / ``--address`` / ``--workers`` of a command as a :class:`Backend`."""
    if address is not None and backend is not BackendName.ray:
        raise typer.BadParameter("an address needs --backend ray", param_hint="--address")
    return override(Backend(), {"kind": backend.value if backend else None, "address": address, "workers": workers})


@app.command()
@user_errors
def sweep(
    out: Annotated[str, typer.Option(help="Directory of the grid; one subdirectory per cell.")],
    methods: Annotated[str | None, typer.Option(help=f"Comma-separated methods [default: {','.join(SWEEP_METHODS)}].")] = None,
    scenarios: Annotated[str | None, typer.Option(help="Comma-separated scenarios" + _default(EvalConfig, "sim.scenario"))] = None,
    humans: Annotated[str | None, typer.Option(help="Comma-separated crowd sizes" + _default(EvalConfig, "sim.n_humans"))] = None,
    k: Annotated[str | None, typer.Option(help="Comma-separated LDM k values of the cql-ldm cells [default: the method's].")] = None,
    delta: Annotated[str | None, typer.Option(help="Comma-separated absolute LDM thresholds δ (nats) of the cql-ldm cells.")] = None,
    novelty: Annotated[str | None, typer.Option(help="Comma-separated absolute novelty thresholds of the cql-esm-ne cells.")] = None,
    novelty_quantile: Annotated[
        str | None, typer.Option(help="Comma-separated novelty quantiles of the cql-esm-ne cells [default: the method's].")
    ] = None,
    calibration: Annotated[
        list[str] | None, typer.Option(help="A crowdlens calibrate file (or `shipped`): adds its calibrated method's cells (repeatable).")
    ] = None,
    episodes: EpisodesOpt = None,
    seed: EvalSeedOpt = None,
    policy: PolicyOpt = None,
    ldm: LdmOpt = None,
    ensemble: EnsembleOpt = None,
    record: RecordOpt = None,
    steps: StepsOpt = False,
    ct_samples: CTSamplesOpt = None,
    preset: PresetOpt = None,
    robot_visible: VisibleOpt = None,
    human_quantization: QuantizationOpt = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Recompute finished cells made with another configuration or other checkpoints.")
    ] = False,
    workers: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Cells evaluated side by side, one torch thread each [default: "
            f"{SWEEP_LOCAL_WORKERS} locally; with --backend ray every core of the instance, or the cluster's CPUs].",
        ),
    ] = None,
    backend: BackendOpt = None,
    address: AddressOpt = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print the summary as a JSON list of rows.")] = False,
) -> None:
    """Evaluate a grid of cells (resumable: finished cells of the same configuration are skipped), then print the summary."""
    from crowdlens.config import SCENARIOS
    from crowdlens.eval.metrics import format_summary, summary_records
    from crowdlens.experiments.calibrate import apply_calibration, read_calibration
    from crowdlens.experiments.summary import summary_by_run
    from crowdlens.experiments.sweep import grid, method_grid, run_sweep

    scenario_list = _csv(scenarios, str, "--scenarios", unset=[default(EvalConfig, "sim.scenario")])
    bad = [s for s in scenario_list if s not in SCENARIOS]
    if bad:
        raise typer.BadParameter(f"unknown scenario {bad[0]!r}; choose from {', '.join(SCENARIOS)}", param_hint="--scenarios")
    human_list = _csv(humans, int, "--humans", unset=[default(EvalConfig, "sim.n_humans")])
    if any(n < 1 for n in human_list):
        raise typer.BadParameter("crowd sizes must be at least 1", param_hint="--humans")
    params = {
        "k": _csv(k, float, "--k"),
        "delta": _csv(delta, float, "--delta"),
        "novelty_threshold": _csv(novelty, float, "--novelty"),
        "novelty_quantile": _csv(novelty_quantile, float, "--novelty-quantile"),
    }
    specs = method_grid(_csv(methods, str, "--methods", unset=list(SWEEP_METHODS)), params, OPTION_NAMES)
    files = [path for text in calibration or [] for path in (_shipped_calibrations() if text == "shipped" else [Path(text)])]
    found = [(read_calibration(path), path) for path in files]
    needs = {role for spec in [*specs, *(c.method for c, _ in found)] for role in spec.needs}
    paths = _paths(policy, ldm, ensemble, needs=sorted(needs))
    calibrated = {}
    for cal, path in found:
        spec = apply_calibration(cal, cal.method.name, paths)
        specs.append(spec)
        calibrated[spec] = path
    base = _eval_config(_sim(preset, None, None, robot_visible, human_quantization), episodes, seed, record, steps, False, ct_samples)
    cells = grid(base, methods=specs, scenarios=scenario_list, humans=human_list, calibrations=calibrated)
    with (
        _interrupted_says(f"the finished cells in {out} are kept: rerun the same command to continue"),
        progress_bar("sweep", len(cells)) as advance,
    ):
        run_sweep(
            cells,
            paths,
            out,
            overwrite=overwrite,
            backend=_backend(backend, address, workers),
            on_cell=lambda cell, skipped: advance(1),
        )
    table, _ = summary_by_run(out)
    emit(json.dumps(summary_records(table)) if json_output else format_summary(table))


def _model_names(paths: Sequence[str]) -> dict[str, Path]:
    """Name → checkpoint: a file named like its kind (ldm.safetensors) is named after its run directory."""
    named: dict[str, Path] = {}
    for text in paths:
        path = Path(text)
        name = path.parent.name if path.stem in ("ldm", "flow") and path.parent.name else path.stem
        if name in named:
            raise CrowdlensError(f"two checkpoints are named {name!r}; put them in directories of different names")
        named[name] = path
    return named


@app.command()
@user_errors
def detectors(
    policy: Annotated[str, typer.Option(help="The vanilla CQL policy that drives the calibration episodes.")],
    out: Annotated[str, typer.Option(help="Run directory to create.")],
    ldm: Annotated[list[str] | None, typer.Option("--ldm", help="An LDM built on --policy (repeatable).")] = None,
    flow: Annotated[list[str] | None, typer.Option("--flow", help="A flow built on --policy: its energy alone (repeatable).")] = None,
    ensemble: EnsembleOpt = None,
    episodes: Annotated[int | None, typer.Option(min=2, help="Calibration episodes" + _default(DetectorConfig, "episodes"))] = None,
    seed: Annotated[
        int | None, typer.Option(min=0, help="Root seed of the calibration episodes" + _default(DetectorConfig, "seed"))
    ] = None,
    horizons: Annotated[str | None, typer.Option(help="Comma-separated horizons in steps" + _default(DetectorConfig, "horizons"))] = None,
    scenario: ScenarioOpt = None,
    humans: HumansOpt = None,
    preset: PresetOpt = None,
    robot_visible: VisibleOpt = None,
    human_quantization: QuantizationOpt = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print the results as a JSON list of rows.")] = False,
) -> None:
    """Rank every detector's scores against the collisions that follow (AUROC, AP, intervals), before any threshold."""
    from crowdlens.experiments.detectors import DetectorModels, benchmark_detectors, format_results

    changes: dict[str, Any] = {"episodes": episodes, "seed": seed}
    if horizons is not None:
        changes["horizons"] = tuple(_csv(horizons, int, "--horizons"))
    cfg = override(DetectorConfig(sim=_sim(preset, scenario, humans, robot_visible, human_quantization)), changes)
    models = DetectorModels(
        policy=Path(policy), ldms=_model_names(ldm or []), flows=_model_names(flow or []), ensemble=Path(ensemble) if ensemble else None
    )
    _note_environments(cfg.sim, models.files())
    with progress_bar(f"detectors on {cfg.sim.scenario} × {cfg.sim.n_humans}", cfg.episodes) as advance:
        outcome = benchmark_detectors(cfg, models, out, on_episode_end=advance)
    if json_output:
        emit(json.dumps(outcome.results.to_dicts()))
        return
    emit(format_results(outcome.results))
    typer.echo(f"wrote {outcome.out_dir} in {outcome.seconds:.1f} s", err=True)


class CalibratedMethod(str, enum.Enum):
    cql_ldm = "cql-ldm"
    cql_ldm_filter = "cql-ldm-filter"
    cql_esm_ne = "cql-esm-ne"


@app.command()
@user_errors
def calibrate(
    method: Annotated[CalibratedMethod, typer.Option(case_sensitive=False, help="The gated method whose threshold is chosen.")],
    out: Annotated[str, typer.Option(help="Calibration file to write (JSON), e.g. runs/cal/ldm-filter.json.")],
    target_cr: Annotated[float | None, typer.Option(min=0, max=1, help="Highest threshold with collision rate ≤ this.")] = None,
    target_rt: Annotated[float | None, typer.Option(min=0, help="Lowest threshold with mean success time ≤ this (s).")] = None,
    fallback_share: Annotated[
        float | None, typer.Option(min=0, max=1, help="Threshold firing on this share of held-out ORCA demonstration states.")
    ] = None,
    policy: PolicyOpt = None,
    ldm: LdmOpt = None,
    ensemble: EnsembleOpt = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Calibration episodes per measured threshold" + _default(CalibrateConfig, "episodes"))
    ] = None,
    seed: Annotated[
        int | None, typer.Option(min=0, help="Root seed of the calibration episodes" + _default(CalibrateConfig, "seed"))
    ] = None,
    iterations: Annotated[int | None, typer.Option(min=0, help="Bisection steps" + _default(CalibrateConfig, "iterations"))] = None,
    state_episodes: Annotated[
        int | None,
        typer.Option(
            min=1, help="ORCA demonstrations whose states give the in-distribution scores" + _default(CalibrateConfig, "state_episodes")
        ),
    ] = None,
    scenario: ScenarioOpt = None,
    humans: HumansOpt = None,
    preset: PresetOpt = None,
    robot_visible: VisibleOpt = None,
    human_quantization: QuantizationOpt = None,
    json_output: JsonOpt = False,
) -> None:
    """Choose a detector threshold on calibration episodes for a target CR, RT or fallback share; write it with its curve."""
    from crowdlens.eval.calibration import CalibrationTarget
    from crowdlens.eval.methods import method_spec
    from crowdlens.experiments.calibrate import calibrate as run_calibration

    targets = {"cr": target_cr, "rt": target_rt, "fallback_share": fallback_share}
    given = [(kind, value) for kind, value in targets.items() if value is not None]
    if len(given) != 1:
        raise typer.BadParameter("give exactly one of --target-cr, --target-rt, --fallback-share", param_hint="--target-cr")
    target = CalibrationTarget(kind=given[0][0], value=float(given[0][1]))  # type: ignore[arg-type]
    cfg = override(
        CalibrateConfig(sim=_sim(preset, scenario, humans, robot_visible, human_quantization)),
        {"episodes": episodes, "seed": seed, "iterations": iterations, "state_episodes": state_episodes},
    )
    spec = method_spec(method.value)
    steps = 1 if target.kind == "fallback_share" else cfg.iterations + 2
    paths = _paths(policy, ldm, ensemble, needs=spec.needs)
    _note_environments(cfg.sim, paths.files())
    with progress_bar(f"calibrate {spec.name} on {cfg.sim.scenario} × {cfg.sim.n_humans}", steps) as advance:
        result = run_calibration(spec, paths, target, cfg, out, on_point=lambda point: advance(1))
    if json_output:
        emit(json.dumps({"out": out, "parameter": result.parameter, "threshold": result.threshold, "reached": result.reached}))
        return
    emit(f"{'threshold':>12} {'SR':>6} {'CR':>6} {'RT (s)':>7} {'fallback':>8}")
    for point in result.points:
        mark = " <- chosen" if point.threshold == result.threshold else ""
        emit(f"{point.threshold:12.4f} {point.sr:6.3f} {point.cr:6.3f} {point.rt:7.2f} {point.fallback_share:8.3f}{mark}")
    if not result.reached:
        kept = "the safest (lowest)" if target.kind == "cr" else "the fastest (highest)"
        typer.echo(f"crowdlens: note: no measured threshold meets the target; {kept} one is kept ({out})", err=True)
    typer.echo(f"wrote {out}: {result.parameter} = {result.threshold:.4f}", err=True)


@app.command()
@user_errors
def models(json_output: JsonOpt = False) -> None:
    """The models that ship with crowdlens (evaluate and sweep use them when no checkpoint is given)."""
    from crowdlens.shipped import shipped_models

    shipped = shipped_models()
    if json_output:
        rows = [
            {"path": str(f.path), "role": f.role, "method": f.method, "sha256": f.sha256, "bytes": f.bytes, "command": f.command}
            for f in shipped.files
        ]
        emit(json.dumps({"dataset": shipped.dataset, "crowdlens_version": shipped.crowdlens_version, "files": rows}))
        return
    for f in shipped.files:
        emit(f"{f.role:<12} {f.name:<34} {f.bytes / 2**20:6.2f} MiB  sha256 {f.sha256[:12]}  made by: {f.command}")
    data = shipped.dataset
    emit(f"{'dataset':<12} {data['name']:<34} {'':>10}  sha256 {data['sha256'][:12]}  made by: {data['command']}")
    typer.echo(f"in {shipped.files[0].path.parent if shipped.files else '-'} (crowdlens {shipped.crowdlens_version})", err=True)


@app.command()
@user_errors
def summary(
    directories: Annotated[
        list[str], typer.Argument(help="Run, sweep or reproduce directories (several: rows keyed by the path under their common parent).")
    ],
    json_output: Annotated[bool, typer.Option("--json", help="Print a JSON list of rows.")] = False,
) -> None:
    """One table over every evaluation run under the DIRECTORIES, a row per run directory (runs are never merged)."""
    from crowdlens.eval.metrics import format_summary, summary_records
    from crowdlens.experiments.summary import summary_by_run

    table, notes = summary_by_run(directories)
    for note in notes:
        typer.echo(f"crowdlens: note: {note}", err=True)
    emit(json.dumps(summary_records(table)) if json_output else format_summary(table))


@app.command()
@user_errors
def render(
    run_dir: Annotated[str, typer.Argument(help="An evaluation run directory (the --out of evaluate, or a sweep cell).")],
    episode: Annotated[int, typer.Option(help="Episode seed (the episode_seed column of episodes.parquet).")],
    out: Annotated[str, typer.Option(help="Video file: .gif (Pillow) or .mp4 (extra crowdlens[video]).")],
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing video file at --out.")] = False,
    json_output: JsonOpt = False,
) -> None:
    """A video of one recorded episode: robot, humans, goals, the fallback marker."""
    from crowdlens.viz.video import render_episode

    report = render_episode(run_dir, episode, out, overwrite=overwrite)
    if json_output:
        emit(json.dumps(report.to_dict()))
        return
    emit(f"wrote {report.path}: {report.frames} frames at {report.fps:g} fps ({report.seconds:.2f} s)")


# --------------------------------------------------------------------------- train

train_app = typer.Typer(
    rich_markup_mode=None, name="train", help="Train the policy, ensemble, flow and LDM from MCAP datasets.", no_args_is_help=True
)
app.add_typer(train_app, name="train")


class EncoderName(str, enum.Enum):
    sarl = "sarl"
    gcn = "gcn"


DatasetOpt = Annotated[list[str], typer.Option("--dataset", help="MCAP dataset file or directory (repeatable).")]
TrainOutOpt = Annotated[str, typer.Option(help="Run directory for the checkpoint, metrics.parquet and train.rrd.")]
TrainSeedOpt = Annotated[int | None, typer.Option(min=0, help="Training seed" + _default(TrainSettings, "seed"))]
EncoderOpt = Annotated[EncoderName | None, typer.Option(case_sensitive=False, help="State encoder" + _default(TrainSettings, "encoder"))]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override a hyperparameter, e.g. --set n_steps=2000 (repeatable).")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its last checkpoint.")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace the training files of a non-empty --out (other files are kept).")]
ThreadsOpt = Annotated[int | None, typer.Option(min=1, help="torch threads [default: the cores no other crowdlens training holds].")]
TensorBoardOpt = Annotated[
    str | None, typer.Option("--tensorboard", help="Also write the training curves as TensorBoard events under this directory.")
]
SeedsOpt = Annotated[
    str | None,
    typer.Option(help="Comma-separated seeds: one training per seed into OUT/s<seed>/, side by side (resumable; see --backend)."),
]
TrainWorkersOpt = Annotated[
    int | None,
    typer.Option(min=1, help="With --seeds: cores to fill [default: every usable core; with --backend ray the cluster's CPUs]."),
]


def _train_seeds(
    kind: Literal["policy", "ensemble"],
    hyperparameters: Any,
    sets: Sequence[str] | None,
    datasets: Sequence[str],
    settings: TrainSettings,
    seeds_text: str,
    *,
    out: str,
    overwrite: bool,
    backend: Backend,
    json_output: bool,
) -> None:
    """``--seeds``: one training per seed on the task runner, with progress over the trainings."""
    from crowdlens.experiments.training import train_seeds

    seeds = _csv(seeds_text, int, "--seeds")
    field = "seed" if kind == "policy" else "ensemble_seed"  # an ensemble's seed is its first member's
    for seed in seeds:
        override(settings, {field: seed})  # checked as --seed is (range, ensemble size)
    cfg = override(hyperparameters, parse_assignments(type(hyperparameters), sets or []))
    with (
        _interrupted_says(f"the finished trainings in {out} are kept: rerun the same command to continue"),
        progress_bar(f"train {kind} × {len(seeds)} seeds", len(seeds)) as advance,
    ):
        checkpoints = train_seeds(
            kind,
            [Path(d) for d in datasets],
            cfg,
            settings,
            seeds,
            out,
            backend=backend,
            overwrite=overwrite,
            on_event=lambda event: advance(1) if event.kind in ("finished", "skipped") else None,
        )
    rows = [{"seed": seed, "checkpoint": str(path)} for seed, path in zip(seeds, checkpoints, strict=True)]
    if json_output:
        emit(json.dumps(rows))
        return
    for row in rows:
        emit(f"s{row['seed']}  {row['checkpoint']}")


def _seed_list_options(
    seeds: str | None,
    seed: int | None,
    resume: bool,
    tensorboard: str | None,
    backend: BackendName | None,
    address: str | None,
    workers: int | None,
) -> Backend:
    """Check the options of a seed list against the others; where its trainings run."""
    if seeds is None:
        if backend is not None or workers is not None or address is not None:
            raise typer.BadParameter("--backend, --address and --workers schedule a --seeds list", param_hint="--backend")
        return Backend()
    if seed is not None:
        raise typer.BadParameter("give --seed or --seeds, not both", param_hint="--seeds")
    if resume:
        raise typer.BadParameter("a --seeds run always resumes: rerun it without --resume", param_hint="--resume")
    if tensorboard is not None:
        raise typer.BadParameter("--tensorboard writes one run's curves; it is not available with --seeds", param_hint="--tensorboard")
    return _backend(backend, address, workers)


def _train(
    hyperparameters: Any,
    sets: Sequence[str] | None,
    datasets: Sequence[str],
    run: Callable[[Any, Any, dict[str, Any]], Any],
    *,
    out: str,
    resume: bool,
    overwrite: bool,
    tensorboard: str | None = None,
    json_output: bool = False,
) -> None:
    """The shape the four train commands share: --set onto the config, claim --out, load the data, train, print.

    ``run`` imports its trainer (and torch, seconds) itself, so a wrong dataset path or a bad
    --set fails in a fraction of a second: each dataset's info is read before that import.
    """
    from crowdlens.data.loader import expand_paths, load_dataset, read_info
    from crowdlens.locks import LOCK_NAME, owned_directory

    cfg = override(hyperparameters, parse_assignments(type(hyperparameters), sets or []))
    for path in expand_paths(list(datasets)):
        read_info(path)
    from crowdlens.train.loop import claim_out_dir, remove_replaced_outputs

    claim_out_dir(out, resume=resume, overwrite=overwrite, ignore={LOCK_NAME})
    if tensorboard is not None and Path(tensorboard).exists() and not Path(tensorboard).is_dir():
        raise CrowdlensError(f"{tensorboard} exists and is not a directory; choose another --tensorboard")
    data = load_dataset(list(datasets))
    extras: dict[str, Any] = {"dataset_hashes": data.inputs, "dataset_environments": data.environments}
    if tensorboard is not None:
        from crowdlens.train.sinks import TensorBoardSink

        extras["sinks"] = [TensorBoardSink(tensorboard)]
    resumable = f"the last resumable state in {out} is kept: rerun the same command with --resume to continue"
    with owned_directory(out), _interrupted_says(resumable):
        # Again under the lock: a training that finished into --out since the first check is not replaced.
        claim_out_dir(out, resume=resume, overwrite=overwrite, ignore={LOCK_NAME})
        result = run(cfg, data.transitions, extras)
    if overwrite:
        remove_replaced_outputs(result)
    summary = result.summary()
    if json_output:
        emit(json.dumps(summary, default=str))
        return
    width = max(len(key) for key in summary)
    for key, value in summary.items():
        emit(f"{key:<{width}}  {value:.6g}" if isinstance(value, float) else f"{key:<{width}}  {value}")


def _settings(encoder: EncoderName | None = None, seed: int | None = None, threads: int | None = None, **more: Any) -> TrainSettings:
    return override(TrainSettings(), {"encoder": encoder.value if encoder else None, "seed": seed, "threads": threads, **more})


@train_app.command("policy")
@user_errors
def train_policy_command(
    dataset: DatasetOpt,
    out: TrainOutOpt,
    encoder: EncoderOpt = None,
    seed: TrainSeedOpt = None,
    set_: SetOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    threads: ThreadsOpt = None,
    tensorboard: TensorBoardOpt = None,
    seeds: SeedsOpt = None,
    backend: BackendOpt = None,
    address: AddressOpt = None,
    workers: TrainWorkersOpt = None,
    json_output: JsonOpt = False,
) -> None:
    """Discrete CQL (paper eq. 6) on the SARL or GCN encoder → policy.safetensors (with --seeds: OUT/s<seed>/policy.safetensors)."""
    from crowdlens.config import CQLConfig

    chosen = _seed_list_options(seeds, seed, resume, tensorboard, backend, address, workers)
    s = _settings(encoder, seed, threads)
    if seeds is not None:
        _train_seeds("policy", CQLConfig(), set_, dataset, s, seeds, out=out, overwrite=overwrite, backend=chosen, json_output=json_output)
        return

    def run(cfg: Any, data: Any, kw: dict[str, Any]) -> Any:
        from crowdlens.train.cql import train_policy

        return train_policy(data, cfg, encoder=s.encoder, seed=s.seed, out_dir=out, resume=resume, threads=s.threads, **kw)

    _train(
        CQLConfig(),
        set_,
        dataset,
        run,
        out=out,
        resume=resume,
        overwrite=overwrite,
        tensorboard=tensorboard,
        json_output=json_output,
    )


@train_app.command("ensemble")
@user_errors
def train_ensemble_command(
    dataset: DatasetOpt,
    out: TrainOutOpt,
    members: Annotated[int | None, typer.Option(min=2, help="Ensemble size" + _default(TrainSettings, "ensemble_members"))] = None,
    encoder: EncoderOpt = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Member k uses seed + k" + _default(TrainSettings, "ensemble_seed"))] = None,
    policy: Annotated[
        str | None,
        typer.Option(
            help="A trained policy (same dataset, encoder and --set options) to take as member 0; the other members train with seed + k."
        ),
    ] = None,
    set_: SetOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    threads: ThreadsOpt = None,
    tensorboard: TensorBoardOpt = None,
    seeds: Annotated[
        str | None,
        typer.Option(help="Comma-separated first-member seeds: one ensemble per seed into OUT/s<seed>/, side by side (resumable)."),
    ] = None,
    backend: BackendOpt = None,
    address: AddressOpt = None,
    workers: TrainWorkersOpt = None,
    json_output: JsonOpt = False,
) -> None:
    """Several CQL policies from different seeds (the paper's ESM baseline) → ensemble.safetensors (--seeds: OUT/s<seed>/)."""
    from crowdlens.config import CQLConfig

    chosen = _seed_list_options(seeds, seed, resume, tensorboard, backend, address, workers)
    if seeds is not None and policy is not None:
        raise typer.BadParameter("one policy cannot be member 0 of several ensembles; drop --policy or --seeds", param_hint="--policy")
    s = _settings(encoder, None, threads, ensemble_seed=seed, ensemble_members=members)
    if seeds is not None:
        _train_seeds(
            "ensemble", CQLConfig(), set_, dataset, s, seeds, out=out, overwrite=overwrite, backend=chosen, json_output=json_output
        )
        return

    def run(cfg: Any, data: Any, kw: dict[str, Any]) -> Any:
        from crowdlens.train.cql import train_ensemble

        return train_ensemble(
            data,
            cfg,
            encoder=s.encoder,
            seed=s.ensemble_seed,
            members=s.ensemble_members,
            first_member=policy,
            out_dir=out,
            resume=resume,
            threads=s.threads,
            **kw,
        )

    _train(
        CQLConfig(),
        set_,
        dataset,
        run,
        out=out,
        resume=resume,
        overwrite=overwrite,
        tensorboard=tensorboard,
        json_output=json_output,
    )


@train_app.command("flow")
@user_errors
def train_flow_command(
    policy: Annotated[str, typer.Option(help="Policy checkpoint whose frozen latent the flow models.")],
    dataset: DatasetOpt,
    out: TrainOutOpt,
    seed: TrainSeedOpt = None,
    set_: SetOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    threads: ThreadsOpt = None,
    tensorboard: TensorBoardOpt = None,
    json_output: JsonOpt = False,
) -> None:
    """Conditional neural spline flow of the latent given the action → flow.safetensors (E, m, σ)."""
    from crowdlens.config import FlowConfig

    s = _settings(None, seed, threads)

    def run(cfg: Any, data: Any, kw: dict[str, Any]) -> Any:
        from crowdlens.train.flow import train_flow

        return train_flow(policy, data, cfg, seed=s.seed, out_dir=out, resume=resume, threads=s.threads, **kw)

    _train(
        FlowConfig(),
        set_,
        dataset,
        run,
        out=out,
        resume=resume,
        overwrite=overwrite,
        tensorboard=tensorboard,
        json_output=json_output,
    )


@train_app.command("ldm")
@user_errors
def train_ldm_command(
    policy: Annotated[str, typer.Option(help="Policy checkpoint (the flow's parent).")],
    flow: Annotated[str, typer.Option(help="Flow checkpoint built on --policy.")],
    dataset: DatasetOpt,
    out: TrainOutOpt,
    seed: TrainSeedOpt = None,
    set_: SetOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    threads: ThreadsOpt = None,
    tensorboard: TensorBoardOpt = None,
    json_output: JsonOpt = False,
) -> None:
    """Lyapunov density model G(h, ·) with the CQL-style loss → ldm.safetensors (δ = m + kσ)."""
    from crowdlens.config import LDMConfig

    s = _settings(None, seed, threads)

    def run(cfg: Any, data: Any, kw: dict[str, Any]) -> Any:
        from crowdlens.train.ldm import train_ldm

        return train_ldm(policy, flow, data, cfg, seed=s.seed, out_dir=out, resume=resume, threads=s.threads, **kw)

    _train(
        LDMConfig(),
        set_,
        dataset,
        run,
        out=out,
        resume=resume,
        overwrite=overwrite,
        tensorboard=tensorboard,
        json_output=json_output,
    )


# --------------------------------------------------------------------------- quickstart, reproduce, report


@contextmanager
def _task_display(total_label: str) -> Iterator[Callable[[Any], None]]:
    """One progress display over a whole pipeline: a bar of tasks with the running ones named."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    running: list[str] = []
    with Progress(*columns, console=console, transient=False, disable=not console.is_terminal) as progress:
        bar = progress.add_task(total_label, total=None)

        def on_event(event: Any) -> None:
            name = event.task.name
            if event.kind == "started":
                running.append(name)
            elif name in running:
                running.remove(name)
            description = f"{total_label}: {', '.join(running) or name}"
            progress.update(bar, total=event.total, completed=event.finished, description=description)
            if not console.is_terminal:
                note = {"skipped": " — already done", "started": "", "finished": f" — {event.seconds:.1f} s"}[event.kind]
                typer.echo(f"[{event.finished}/{event.total}] {event.kind} {name}{note}", err=True)

        yield on_event
        progress.update(bar, completed=progress.tasks[0].total or 0)


def _closing_lines(root: Any, readme: Any, json_output: bool) -> None:
    if json_output:
        paths = {
            "run": str(root),
            "report": str(readme),
            "episodes": f"{root}/eval/*/episodes.parquet",
            "summaries": f"{root}/eval/*/summary.parquet",
            "recordings": f"{root}/eval/*/recordings",
            "reproduce": f"{root}/reproduce.json",
        }
        emit(json.dumps(paths))
        return
    emit(f"report      {readme}")
    emit(f"tables      {root}/eval/*/episodes.parquet, summary.parquet")
    emit(f"recordings  rerun {root}/eval/<cell>[_s<training seed>]/recordings")
    emit(f"query       python -c \"import polars as pl; print(pl.read_parquet('{root}/eval/*/summary.parquet'))\"")
    emit(f"summary     crowdlens summary {root}/eval")


@app.command()
@user_errors
def quickstart(
    out: Annotated[str | None, typer.Option(help=f"Run directory [default: {RUN_DIRECTORIES['quickstart']}].")] = None,
    tiny: Annotated[bool, typer.Option("--tiny", help="A seconds-long smoke run (tests).", hidden=True)] = False,
    json_output: Annotated[bool, typer.Option("--json", help="Print the final paths as one JSON object.")] = False,
) -> None:
    """The main job: small dataset, brief training, evaluate cql / cql-ldm / force, write a report (3–6 min on 2 cores)."""
    from crowdlens.config import quickstart_config
    from crowdlens.experiments.pipeline import Pipeline

    cfg = quickstart_config(tiny=tiny)
    root = RUN_DIRECTORIES[cfg.protocol] if out is None else out
    pipeline = Pipeline(cfg, root)
    with (
        _interrupted_says(f"the finished stages in {root} are kept: rerun the same command to continue"),
        _task_display("quickstart") as on_event,
    ):
        readme = pipeline.run(on_event=on_event)
    _closing_lines(pipeline.root, readme, json_output)


@app.command()
@user_errors
def reproduce(
    out: Annotated[str | None, typer.Option(help=f"Run directory (resumable) [default: {RUN_DIRECTORIES['paper']}].")] = None,
    episodes: EpisodesOpt = None,
    record: Annotated[
        RecordChoice | None,
        typer.Option(case_sensitive=False, help="Episodes that get a Rerun recording" + _default(PipelineConfig, "eval.record")),
    ] = None,
    training_seeds: Annotated[
        int | None,
        typer.Option(min=1, help="Seeds every learned model is trained with" + _default(PipelineConfig, "training_seeds")),
    ] = None,
    backend: BackendOpt = None,
    address: AddressOpt = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print the final paths as one JSON object.")] = False,
) -> None:
    """The paper's protocol (§V): dataset, SARL/GCN policies, ensemble, flows, LDMs, every table and figure."""
    from crowdlens.experiments.pipeline import Pipeline

    overrides = {"eval.episodes": episodes, "eval.record": record.value if record else None, "training_seeds": training_seeds}
    cfg = override(PipelineConfig(), overrides)
    root = RUN_DIRECTORIES[cfg.protocol] if out is None else out
    pipeline = Pipeline(cfg, root)
    chosen = _backend(backend, address)
    with (
        _interrupted_says(f"the finished stages in {root} are kept: rerun the same command to continue"),
        _task_display("reproduce") as on_event,
    ):
        readme = pipeline.run(on_event=on_event, backend=chosen)
    _closing_lines(pipeline.root, readme, json_output)


@app.command()
@user_errors
def report(
    directory: Annotated[str, typer.Argument(help="A reproduce or quickstart run directory.")],
    out: Annotated[str, typer.Option(help="Report directory, e.g. reports/NAME.")],
    discussion: Annotated[str | None, typer.Option(help="Markdown file whose text becomes the Discussion section.")] = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print the report's paths as one JSON object.")] = False,
) -> None:
    """A Markdown report with our numbers beside the paper's, the figures as PNG, commands and provenance."""
    from crowdlens.experiments.pipeline import run_cells
    from crowdlens.report.build import build_report
    from crowdlens.report.load import check_run_dir

    root = Path(directory)
    text = None
    if discussion is not None:
        try:
            text = Path(discussion).read_text()
        except OSError as exc:
            raise CrowdlensError(f"cannot read {discussion}: {exc.strerror or exc}") from None
    check_run_dir(root)
    readme = build_report(root, out, cells=run_cells(root), discussion=text)
    if json_output:
        emit(json.dumps({"report": str(readme), "directory": str(readme.parent), "numbers": str(readme.parent / "numbers.json")}))
        return
    emit(str(readme))


def main() -> None:
    """Console entry point: usage errors and user errors print one line and exit 2.

    SIGTERM (``timeout``, a batch scheduler's time limit, ``docker stop``) is raised as a
    KeyboardInterrupt, as Ctrl-C is, so every command unwinds: its temporary files and locks go,
    and it exits 130 (the long commands say first what they kept).
    """
    with _on_interrupt(lambda: sys.exit(130)):  # also an interrupt numba re-raised as a SystemError
        try:
            code = app(standalone_mode=False)
        except typer.Abort:
            typer.echo("crowdlens: aborted", err=True)
            sys.exit(1)
        except Exception as exc:  # Click's usage errors carry exit_code and format_message
            if hasattr(exc, "exit_code") and hasattr(exc, "format_message"):
                # Typer validates choices with pydantic, whose message for them starts "Value error, ".
                message = " ".join(exc.format_message().split()).replace(": Value error, ", ": ")
                typer.echo(f"crowdlens: error: {message}", err=True)
                sys.exit(exc.exit_code)
            raise
    sys.exit(code if isinstance(code, int) else 0)
