"""The CLI contract: exit 2 and one line on every user error, 1 on an internal failure, --json that
parses, and messages that name only commands that exist."""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import typer
from fakes import TINY_CQL, console, file_size_limit, generate_cfg, synthetic_transitions, train_tiny_models
from safetensors.torch import save_file
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.data.generate import generate_dataset
from crowdlens.train.checkpoint import METADATA_KEY

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("contract")
    dataset = root / "d.mcap"
    generate_dataset(dataset, generate_cfg(episodes=2, seed=0, viz_topics=False))
    (root / "garbage.mcap").write_bytes(b"not an mcap file")
    (root / "bad").mkdir()
    (root / "bad" / "episodes.parquet").write_bytes(b"not parquet")
    (root / "user.txt").write_text("a user's notes\n")
    (root / "user.gif").write_bytes(b"a user's animation")
    (root / "notes").mkdir()
    (root / "notes" / "plan.md").write_text("a user's plan\n")
    (root / "list.json").write_text("[1]")  # JSON, but no object
    save_file({"w": torch.zeros(1)}, str(root / "listmeta.safetensors"), metadata={METADATA_KEY: "[1]"})
    (root / "torn").mkdir()
    (root / "torn" / "reproduce.json").write_text('{"config_hash": "ab')  # a ledger cut short, or a user's file
    os.mkfifo(root / "fifo.mcap")  # a reader that opened it would block forever
    return {"root": root, "dataset": dataset}


def _bad_inputs(root: Path, dataset: Path) -> list[tuple[list[str], str]]:
    """(arguments, a word of the one-line message) of inputs every command must refuse with exit code 2."""
    missing, garbage = str(root / "missing.mcap"), str(root / "garbage.mcap")
    return [
        (["data", "info", missing], "no such file"),
        (["data", "validate", garbage], "not an MCAP file"),
        (["data", "validate", str(root)], "directory"),
        (["data", "export", missing, "--format", "minari", "--out", str(root / "x")], "no such file"),
        (["train", "policy", "--dataset", missing, "--out", str(root / "t")], "no such file"),
        (["train", "policy", "--dataset", str(dataset), "--out", str(root / "t"), "--set", "bogus=1"], "bogus"),
        (["train", "flow", "--policy", str(root / "none.safetensors"), "--dataset", str(dataset), "--out", str(root / "f")], "checkpoint"),
        (["evaluate", "--method", "cql", "--policy", garbage, "--out", str(root / "e")], "not a crowdlens checkpoint"),
        (["evaluate", "--method", "cql", "--policy", str(root / "listmeta.safetensors"), "--out", str(root / "e")], "not a JSON object"),
        (["evaluate", "--method", "cql", "--ensemble", str(root / "e.safetensors"), "--out", str(root / "e")], "needs --policy"),
        (["evaluate", "--method", "cql-ldm", "--ldm", str(root / "l.safetensors"), "--out", str(root / "e")], "needs --policy"),
        (["evaluate", "--method", "force", "--episodes", "1", "--out", "/proc/crowdlens-eval"], "/proc"),  # unwritable output
        (["sweep", "--out", str(root / "s"), "--scenarios", "mars"], "mars"),
        (["sweep", "--out", str(root / "s"), "--scenarios", ""], "at least one value"),  # not the default grid
        (["sweep", "--out", str(root / "s"), "--k", " , "], "at least one value"),
        (["sweep", "--out", str(root / "s"), "--methods", "force", "--humans", "4,4"], "cell force_circle4 more than once"),
        (["sweep", "--out", str(root / "s"), "--methods", "orca,force,orca"], "cell orca_circle4 more than once"),
        (["detectors", "--policy", "p.safetensors", "--out", str(root / "d"), "--horizons", "4,4"], "distinct positive step counts"),
        (["summary", str(root / "nowhere")], "no episodes.parquet"),
        (["summary", str(root / "bad")], "not a readable Parquet file"),
        (["report", str(root / "nowhere"), "--out", str(root / "r")], "not a run directory"),
        (["report", str(root / "notes"), "--out", str(root / "r")], "no reproduce.json"),  # exists, but holds no run
        (["report", str(root), "--out", str(root / "r"), "--discussion", str(root / "missing.md")], "missing.md"),
        (["render", str(root), "--episode", "0", "--out", str(root / "v.gif")], "not an evaluation run directory"),
        (["render", str(root), "--episode", "0", "--out", str(root / "user.gif")], "pass --overwrite"),  # before reading the run
        (["generate", "--episodes", "1", "--out", "/proc/crowdlens.mcap"], "cannot write"),
        (["generate", "--episodes", "1", "--out", str(root / "user.txt")], "not a crowdlens dataset"),
        (["generate", "--episodes", "1", "--out", str(dataset)], "another configuration"),
        (["data", "info", str(root / "fifo.mcap")], "not a regular file"),
        (["train", "policy", "--dataset", str(root / "fifo.mcap"), "--out", str(root / "t")], "not a regular file"),
        (["evaluate", "--method", "force", "--seed", str(2**64 - 1), "--out", str(root / "e")], "largest seed"),
        (["evaluate", "--method", "cql-ldm", "--k", "nan", "--out", str(root / "e")], "finite"),
        (["sweep", "--out", str(root / "s"), "--methods", "cql-ldm", "--k", "-0.5,inf"], "finite"),
        (["sweep", "--out", str(root / "s"), "--methods", "cql-esm-ne", "--novelty", "nan"], "finite"),
        (["evaluate", "--method", "cql-ldm", "--k", "1", "--delta", "2", "--out", str(root / "e")], "--k or --delta, not both"),
        (["sweep", "--out", str(root / "s"), "--methods", "cql-esm-ne", "--novelty", "0.1", "--novelty-quantile", "0.9"], "not both"),
        (["train", "ensemble", "--dataset", str(dataset), "--out", str(root / "t"), "--seed", str(2**63 - 2)], "largest seed"),
        (["train", "policy", "--dataset", str(dataset), "--out", str(root / "notes")], "not empty"),
        (
            ["train", "policy", "--dataset", str(dataset), "--out", str(root / "t"), "--tensorboard", str(root / "user.txt")],
            "another --tensorboard",
        ),
        (["sweep", "--methods", "force", "--out", str(root / "user.txt")], "not a directory"),
        (["reproduce", "--out", str(root / "user.txt")], "not a directory"),
        (["reproduce", "--out", str(root / "torn")], "is not a crowdlens run ledger"),
        (["quickstart", "--out", str(root / "torn")], "is not a crowdlens run ledger"),
        (["report", str(root / "torn"), "--out", str(root / "r")], "reproduce.json is not a crowdlens run ledger"),
        (
            ["evaluate", "--method", "force", "--calibration", str(root / "list.json"), "--out", str(root / "e")],
            "not a crowdlens calibration",
        ),
        (
            ["evaluate", "--method", "force", "--calibration", str(root / "torn" / "reproduce.json"), "--out", str(root / "e")],
            "cannot read",
        ),
        (["train", "policy", "--dataset", str(dataset), "--dataset", str(dataset), "--out", str(root / "t")], "given twice"),
        (["data", "export", str(dataset), str(root / "d.mcap"), "--format", "minari", "--out", str(root / "x")], "given twice"),
        (["train", "flow", "--policy", "p", "--dataset", str(dataset), "--out", str(root / "f"), "--resume", "--overwrite"], "not both"),
        (["train", "flow", "--policy", "p.safetensors", "--dataset", str(dataset), "--out", str(root / "user.txt")], "not a directory"),
        (
            ["train", "ldm", "--policy", "p", "--flow", "f", "--dataset", str(dataset), "--out", str(root / "user.txt" / "x")],
            "cannot write",
        ),
        (["data", "export", str(dataset), "--format", "minari", "--out", str(root / "m"), "--dataset-id", "../../x-v0"], "dataset id"),
        (["simulate", "--episodes", "0"], "--episodes"),
        (["train", "policy", "--dataset", str(dataset), "--out", str(root / "t"), "--seed", "1", "--seeds", "0,1"], "not both"),
        (["train", "policy", "--dataset", str(dataset), "--out", str(root / "t"), "--backend", "ray"], "--seeds list"),
        (["train", "ensemble", "--dataset", str(dataset), "--out", str(root / "t"), "--seeds", "4,4"], "distinct seeds"),
        (["train", "ensemble", "--dataset", str(dataset), "--out", str(root / "t"), "--seeds", "4,6"], "share members"),
        (["train", "policy", "--dataset", missing, "--out", str(root / "t"), "--seeds", "0,1"], "no such file"),
        (["evaluate", "--method", "force", "--scenario", "mars", "--out", str(root / "e")], "'--scenario': 'mars' is not one of 'circle'"),
        (["generte"], "No such command"),
    ]


def test_every_user_error_exits_2_with_one_line(monkeypatch, capsys, files):
    before = sorted(p.relative_to(files["root"]) for p in files["root"].rglob("*"))
    for args, needle in _bad_inputs(files["root"], files["dataset"]):
        code, lines, out = console(monkeypatch, capsys, *args)
        assert code == 2 and len(lines) == 1 and lines[0].startswith("crowdlens: error: ") and needle in lines[0], (args, lines)
        assert out == "", args
    # nothing created, deleted or rewritten: the user's files are as they were
    assert sorted(p.relative_to(files["root"]) for p in files["root"].rglob("*")) == before
    assert (files["root"] / "user.txt").read_text() == "a user's notes\n"
    assert (files["root"] / "user.gif").read_bytes() == b"a user's animation"
    assert (files["root"] / "notes" / "plan.md").read_text() == "a user's plan\n"


@pytest.mark.parametrize("index", [0, -1])
def test_the_real_cli_prints_one_line_and_exits_2(files, index):
    # the launcher in a fresh interpreter: a user error and a usage error
    args, needle = _bad_inputs(files["root"], files["dataset"])[index]
    proc = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, cwd=ROOT, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("crowdlens: error: ") and needle in lines[0], proc.stderr
    assert proc.stdout == ""


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
@pytest.mark.parametrize("args", [["models"], ["simulate", "--episodes", "2", "--humans", "2", "--json"]])
def test_a_stdout_that_cannot_take_the_result_gives_one_line(args):
    # `crowdlens ... > file` on a full disk: every write to /dev/full fails with ENOSPC
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], stdout=full, stderr=subprocess.PIPE, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == ["crowdlens: error: cannot write the result to standard output: No space left on device"]


def test_a_reader_that_has_gone_ends_the_command_quietly():
    # `crowdlens ... | head`: the pipe's reader is gone before the result is written (EPIPE)
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run(
            [sys.executable, str(ROOT / "cli.py"), "models"], stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120
        )
    finally:
        os.close(write_end)
    assert proc.returncode == 1 and "error" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict[str, Path]:
    """A tiny policy with its LDM, and a second policy (so that an LDM's parent can differ)."""
    from crowdlens.train.cql import train_policy

    root = tmp_path_factory.mktemp("tiny")
    data = synthetic_transitions(8, n_humans=3, max_steps=20, seed=1)
    models = train_tiny_models(root, data)
    quiet = {"dataset_hashes": {"d": "0" * 64}, "progress": False, "threads": 1}
    other = train_policy(data, TINY_CQL, encoder="sarl", seed=9, out_dir=root / "other", **quiet).checkpoint
    return {"policy": models.policy, "ldm": models.ldm, "other": other}


def test_evaluate_refusals_leave_nothing_behind(monkeypatch, capsys, tiny, tmp_path):
    policy, ldm, other = str(tiny["policy"]), str(tiny["ldm"]), str(tiny["other"])
    cases = [
        (["--method", "cql", "--policy", str(tmp_path / "missing.safetensors")], "no checkpoint"),
        (["--method", "cql-ldm", "--policy", other, "--ldm", ldm], "was built on"),
        (["--method", "cql", "--policy", policy, "--k", "-0.5"], "--k"),
        (["--method", "cql", "--policy", policy, "--seed", "0"], "overlap"),
        (["--method", "sarl"], "method"),
        (["--method", "cql-ldm", "--policy", policy], "--ldm"),
    ]
    for args, needle in cases:
        out = tmp_path / "eval-run"
        code, lines, _ = console(monkeypatch, capsys, "evaluate", *args, "--episodes", "3", "--out", str(out))
        assert code == 2 and len(lines) == 1 and needle in lines[0], (args, lines)
        assert not out.exists() and not list(tmp_path.glob(".eval-run*")), args


def test_a_sweep_refuses_test_seeds_a_model_was_trained_on_before_any_cell(tiny, tmp_path):
    out = tmp_path / "grid"
    # force needs no model, so before the check ran ahead of the cells its cell could finish first
    args = ["sweep", "--methods", "force,cql", "--humans", "3", "--episodes", "2", "--seed", "0", "--record", "none"]
    refused = runner.invoke(app, [*args, "--policy", str(tiny["policy"]), "--out", str(out)])
    assert refused.exit_code == 2 and "overlap the training episodes" in refused.stderr, refused.output
    assert not out.exists()  # no cell, no sweep.json
    run_dir = runner.invoke(app, [*args, "--policy", str(tiny["policy"].parent), "--out", str(out)])  # a run directory
    assert run_dir.exit_code == 2 and "overlap the training episodes" in run_dir.stderr and not out.exists()


def test_a_checkpoint_header_is_read_without_torch_or_not_at_all(tiny, tmp_path):
    from crowdlens.train.header import read_description

    script = (
        "import sys; from crowdlens.train.header import read_description as read; "
        "print(read(sys.argv[1], 'policy')[1]['kind'], 'torch' in sys.modules)"
    )
    proc = subprocess.run([sys.executable, "-c", script, str(tiny["policy"])], capture_output=True, text=True, check=True, timeout=60)
    assert proc.stdout.split() == ["policy", "False"]
    (tmp_path / "x.safetensors").write_bytes(b"not a safetensors file")
    assert read_description(tmp_path / "x.safetensors", "policy") is None
    assert read_description(tmp_path, "policy") is None  # a directory without policy.safetensors


def test_a_sweep_refuses_cells_made_with_other_checkpoints(tiny, tmp_path):
    out = tmp_path / "grid"
    base = ["sweep", "--methods", "cql", "--humans", "3", "--episodes", "2", "--record", "none", "--out", str(out)]
    first, second = str(tiny["policy"]), str(tiny["other"])
    assert runner.invoke(app, [*base, "--policy", first]).exit_code == 0
    assert runner.invoke(app, [*base, "--policy", first]).exit_code == 0  # same checkpoint: reused
    refused = runner.invoke(app, [*base, "--policy", second])
    assert refused.exit_code == 2 and "other checkpoints" in refused.stderr
    assert runner.invoke(app, [*base, "--policy", second, "--overwrite"]).exit_code == 0


def test_an_internal_failure_exits_1_with_a_traceback():
    # A command that fails as a bug would: not a CrowdlensError, not a file-system error on a path.
    code = (
        "import sys\n"
        "from crowdlens import cli\n"
        "@cli.app.command('explode')\n"
        "def explode() -> None:\n"
        "    raise RuntimeError('a bug')\n"
        "sys.argv = ['crowdlens', 'explode']\n"
        "cli.main()\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 1 and "RuntimeError: a bug" in proc.stderr


def test_json_outputs_parse(files, tmp_path):
    dataset = str(files["dataset"])
    validated = json.loads(runner.invoke(app, ["data", "validate", dataset, "--json"]).stdout)
    assert validated["ok"] and validated["episodes"] == 2
    run = tmp_path / "run"
    args = ["sweep", "--out", str(run / "eval"), "--methods", "force", "--humans", "2", "--episodes", "2", "--json", "--preset", "crowdnav"]
    swept = runner.invoke(app, [*args, "--robot-visible", "--human-quantization"])
    assert swept.exit_code == 0, swept.output
    (row,) = json.loads(swept.stdout)
    assert (row["method"], row["humans"], row["episodes"]) == ("force", 2, 2) and "success_rate_lo" in row
    reported = runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "report"), "--json"])
    assert reported.exit_code == 0, reported.output
    assert Path(json.loads(reported.stdout)["report"]).is_file()


def test_scenario_flags_are_on_every_command_that_builds_an_environment():
    group = typer.main.get_command(app)
    for command in ("simulate", "generate", "evaluate", "sweep"):
        flags = {opt for param in group.commands[command].params for opt in (*param.opts, *param.secondary_opts)}  # type: ignore[attr-defined]
        assert {"--preset", "--robot-visible", "--robot-invisible", "--human-quantization", "--no-human-quantization"} <= flags, command


def _commands() -> set[str]:
    """Every command path of the app: ``evaluate``, ``data info``, ``train policy``, …"""
    names = {c.name or c.callback.__name__ for c in app.registered_commands}  # type: ignore[union-attr]
    for group in app.registered_groups:
        names |= {f"{group.name} {c.name}" for c in group.typer_instance.registered_commands}
        names.add(str(group.name))
    return names


def test_messages_name_only_commands_that_exist():
    # Commands named in the package's strings: `crowdlens X` in backticks (messages, docs) or
    # "crowdlens X --…" (printed command lines).
    pattern = re.compile(r"`crowdlens ([a-z][a-z-]*(?: [a-z][a-z-]*)?)|crowdlens ([a-z][a-z-]*(?: [a-z][a-z-]*)?) --")
    commands = _commands()
    named = []
    for path in (ROOT / "crowdlens").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                for match in pattern.finditer(node.value):
                    words = (match.group(1) or match.group(2)).split()
                    name = " ".join(words[:2]) if words[0] in ("data", "train") else words[0]
                    named.append((name, path.name))
    assert named  # the pattern finds them
    unknown = [(name, where) for name, where in named if name not in commands]
    assert not unknown, unknown


def test_a_sweep_reuses_only_cells_of_the_same_configuration(tmp_path):
    out = tmp_path / "grid"
    base = ["sweep", "--out", str(out), "--methods", "force", "--humans", "2", "--record", "none", "--json"]
    assert runner.invoke(app, [*base, "--episodes", "2"]).exit_code == 0
    episodes = out / "force_circle2" / "episodes.parquet"
    stamp = episodes.stat().st_mtime_ns
    assert runner.invoke(app, [*base, "--episodes", "2"]).exit_code == 0
    assert episodes.stat().st_mtime_ns == stamp  # same configuration: skipped
    for changed in (["--episodes", "3"], ["--episodes", "2", "--seed", "200000"], ["--episodes", "2", "--robot-invisible"]):
        refused = runner.invoke(app, [*base, *changed])
        assert refused.exit_code == 2 and "another configuration" in refused.stderr and "--overwrite" in refused.stderr, changed
        assert episodes.stat().st_mtime_ns == stamp  # nothing touched
    redone = runner.invoke(app, [*base, "--episodes", "3", "--overwrite"])
    assert redone.exit_code == 0
    assert json.loads(redone.stdout)[0]["episodes"] == 3
    (out / "force_circle2" / "manifest.json").write_text("[1]")  # JSON, but not a manifest
    refused = runner.invoke(app, [*base, "--episodes", "3"])
    assert refused.exit_code == 2 and "no readable manifest.json" in refused.stderr


def test_train_overwrite_replaces_only_training_files(files, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.md").write_text("keep me\n")
    args = ["train", "policy", "--dataset", str(files["dataset"]), "--out", str(out), "--threads", "1"]
    args += ["--set", "n_steps=4", "--set", "log_every=2", "--set", "checkpoint_every=2", "--set", "batch_size=8"]
    assert runner.invoke(app, args).exit_code == 2  # not empty
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0
    first = (out / "policy.safetensors").read_bytes()
    stale = out / "policy.safetensors"
    assert runner.invoke(app, [*args, "--overwrite", "--seed", "1"]).exit_code == 0
    assert stale.read_bytes() != first and (out / "notes.md").read_text() == "keep me\n"
    # A wrong --dataset is refused before --overwrite removes anything
    kept = stale.read_bytes()
    missing = [*args, "--overwrite"]
    missing[missing.index(str(files["dataset"]))] = str(tmp_path / "missing.mcap")
    assert runner.invoke(app, missing).exit_code == 2
    assert stale.read_bytes() == kept
    # An ensemble that refuses its --policy (another encoder) once training has begun keeps the
    # earlier training's files; one that trains replaces them and removes the policy's.
    gcn = tmp_path / "gcn"
    gcn_args = ["train", "policy", "--dataset", str(files["dataset"]), "--encoder", "gcn", "--out", str(gcn), "--threads", "1"]
    assert runner.invoke(app, [*gcn_args, *args[args.index("--set") :]]).exit_code == 0
    ensemble = ["train", "ensemble", "--members", "2", *args[2:], "--overwrite"]
    refused = runner.invoke(app, [*ensemble, "--policy", str(gcn / "policy.safetensors")])
    assert refused.exit_code == 2 and "other encoder" in refused.stderr, refused.stderr
    assert stale.read_bytes() == kept and (out / "metrics.parquet").is_file()
    assert runner.invoke(app, ensemble).exit_code == 0
    assert (out / "ensemble.safetensors").is_file() and not stale.exists() and (out / "notes.md").is_file()


def test_a_training_holds_its_out_directory_and_takes_over_a_dead_owners_lock(monkeypatch, capsys, files, tmp_path):
    from crowdlens.locks import LOCK_NAME, owned_directory

    out = tmp_path / "run"
    out.mkdir()  # made by the owner below, it would go with its lock (it stays empty)
    args = ["train", "policy", "--dataset", str(files["dataset"]), "--out", str(out), "--threads", "1"]
    args += ["--set", "n_steps=2", "--set", "log_every=1", "--set", "checkpoint_every=1", "--set", "batch_size=8"]
    with owned_directory(out):  # another live run (this process) holds the directory
        code, lines, _ = console(monkeypatch, capsys, *args)
        assert code == 2 and len(lines) == 1 and "in use by another crowdlens run" in lines[0], lines
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]  # nothing written beside the owner's lock
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout)
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead, "host": os.uname().nodename}))  # a crashed training's lock
    assert runner.invoke(app, args).exit_code == 0  # the stale lock alone does not make --out "not empty"
    assert (out / "policy.safetensors").is_file() and not (out / LOCK_NAME).exists()
    with owned_directory(tmp_path / "unused"):
        pass
    assert not (tmp_path / "unused").exists()  # a directory the lock made and nothing filled goes with it


def test_a_command_whose_output_is_renamed_into_place_holds_it_and_takes_over_a_dead_owners_lock(
    monkeypatch, capsys, files, tiny, tmp_path
):
    from crowdlens.locks import owned_path, path_lock

    commands = {
        "data.mcap": ["generate", "--episodes", "1", "--no-viz-topics"],
        "cal.json": ["calibrate", "--method", "cql-ldm", "--policy", str(tiny["policy"]), "--ldm", str(tiny["ldm"]), "--target-cr", "0.1"],
        "video.gif": ["render", str(files["root"]), "--episode", "0"],
        "eval-run": ["evaluate", "--method", "force", "--episodes", "1"],  # a directory renamed into place
        "detector-run": ["detectors", "--policy", str(tiny["policy"]), "--ldm", str(tiny["ldm"])],
    }
    for name, args in commands.items():
        out = tmp_path / "new" / name
        with owned_path(out):  # another live run (this process) holds the file
            code, lines, _ = console(monkeypatch, capsys, *args, "--out", str(out))
            assert code == 2 and len(lines) == 1 and "in use by another crowdlens run" in lines[0], (name, lines)
            assert [p.name for p in out.parent.iterdir()] == [path_lock(out).name]  # nothing written beside the owner's lock
        assert not (tmp_path / "new").exists()  # the directory the lock made and nothing filled goes with it
    from crowdlens.errors import CrowdlensError
    from crowdlens.report.build import build_report

    with owned_path(tmp_path / "report"), pytest.raises(CrowdlensError, match="in use by another crowdlens run"):
        build_report(files["root"], tmp_path / "report")  # refused before it reads the run
    out = tmp_path / "d.mcap"
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout)
    path_lock(out).write_text(json.dumps({"pid": dead, "host": os.uname().nodename}))  # a killed generate's lock
    assert runner.invoke(app, [*commands["data.mcap"], "--out", str(out)]).exit_code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.mcap"]  # the stale lock is gone with the run
    # A lock written before its pid's process started (this one's pid, say, after a reboot) is stale too.
    path_lock(out).write_text(json.dumps({"pid": os.getpid(), "host": os.uname().nodename, "started_unix_s": 1e9}))
    assert runner.invoke(app, [*commands["data.mcap"], "--out", str(out)]).exit_code == 0
    assert not path_lock(out).exists()
    path_lock(out).write_text(json.dumps({"pid": os.getppid(), "host": os.uname().nodename, "started_unix_s": time.time()}))
    code, lines, _ = console(monkeypatch, capsys, *commands["data.mcap"], "--out", str(out))  # a live owner's lock is kept
    assert code == 2 and f"pid {os.getppid()}" in lines[0] and path_lock(out).exists()


def test_a_failed_write_gives_one_line_leaves_nothing_and_never_hangs(monkeypatch, capsys, files, tmp_path):
    # A full disk fails a write the way a file-size limit does. Rerun's own file sink hung for good on it
    # (evaluate blocked in the recording's last flush), Polars, safetensors and torch raised their own errors.
    train = ["train", "policy", "--dataset", str(files["dataset"]), "--threads", "1", "--set", "n_steps=4", "--set", "batch_size=8"]
    cases = {  # the command, and the start of the file it names: the one that failed, under the --out given
        "rec": (["evaluate", "--method", "force", "--episodes", "2"], "rec/recordings/"),
        "tables": (["evaluate", "--method", "force", "--episodes", "600", "--record", "none"], "tables/episodes.parquet"),
        "model": ([*train, "--set", "log_every=1", "--set", "checkpoint_every=2"], "model/"),  # resume state or checkpoint
    }
    # A hang ends the run with every thread's stack (faulthandler_timeout in pyproject.toml), not at CI's timeout.
    for name, (args, failed) in cases.items():
        out = tmp_path / name
        with file_size_limit(10_000):
            code, lines, _ = console(monkeypatch, capsys, *args, "--out", str(out))
        errors = [line for line in lines if line.startswith("crowdlens: error:")]  # a training's progress line may stay
        assert code == 2 and len(errors) == 1 and "File too large" in errors[0], (name, lines)
        assert errors[0].startswith(f"crowdlens: error: {tmp_path / failed}"), (name, errors)
        if name != "model":  # a training's resume state stays, to resume from
            assert not out.exists() and not list(tmp_path.glob(f".{name}*")), name


def test_the_losing_one_of_two_concurrent_evaluations_says_so_and_keeps_the_winner(tmp_path):
    from crowdlens.config import EvalConfig
    from crowdlens.errors import CrowdlensError
    from crowdlens.eval.methods import CheckpointPaths, method_spec
    from crowdlens.experiments.evaluate import evaluate

    out = tmp_path / "cell"

    def the_other_run_finishes_first(_finished: int) -> None:
        if not out.exists():
            out.mkdir()
            (out / "episodes.parquet").write_bytes(b"the winner's table")

    with pytest.raises(CrowdlensError, match="written by another run"):
        evaluate(
            method_spec("force"), EvalConfig(episodes=2, record="none"), CheckpointPaths(), out, on_episode_end=the_other_run_finishes_first
        )
    assert (out / "episodes.parquet").read_bytes() == b"the winner's table"
    assert [p.name for p in tmp_path.iterdir()] == ["cell"]  # no staging left behind


def test_sigterm_unwinds_every_command_like_ctrl_c(tmp_path):
    # timeout, a batch scheduler's time limit and docker stop send SIGTERM; evaluate used to die at once on it,
    # leaving its staging directory and its lock behind.
    from crowdlens.locks import path_lock

    # A cold numba cache: the signal lands while the kernels compile, where an exception raised in one of llvmlite's
    # callbacks was dropped (the run went on to the end) or crashed the process (exit -11).
    out, env = tmp_path / "e", {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    cmd = [sys.executable, str(ROOT / "cli.py"), "evaluate", "--method", "force", "--episodes", "3000", "--out", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT, env=env)
    deadline = time.monotonic() + 60
    while not path_lock(out).exists() and time.monotonic() < deadline:  # the run has started its work
        time.sleep(0.02)
    time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert [p.name for p in tmp_path.iterdir()] == ["numba"]  # no run directory, staging or lock


def test_sigterm_in_generate_exits_130_and_writes_nothing(tmp_path):
    # generate turned an interrupt into a user error (exit 2); a scheduler's retry logic reads 130 as "interrupted"
    from crowdlens.locks import path_lock

    out = tmp_path / "d.mcap"
    cmd = [sys.executable, str(ROOT / "cli.py"), "generate", "--episodes", "40000", "--out", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT)
    deadline = time.monotonic() + 60
    while not path_lock(out).exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.splitlines() == [f"crowdlens: interrupted; nothing written to {out}"], err
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_in_train_says_how_to_resume_and_the_resumed_run_equals_an_uninterrupted_one(files, tmp_path):
    import time

    import torch

    from crowdlens.train.checkpoint import read_checkpoint
    from crowdlens.train.loop import RESUME_DIR

    # 140 steps (about 2 s) remain after the first resume state: time enough to interrupt a running training
    sets = ["--set", "n_steps=160", "--set", "log_every=10", "--set", "checkpoint_every=20", "--set", "batch_size=8"]
    train = ["train", "policy", "--dataset", str(files["dataset"]), "--threads", "1", *sets]
    cut = tmp_path / "cut"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "cli.py"), *train, "--out", str(cut)],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
    )
    deadline = time.monotonic() + 120
    while not (cut / RESUME_DIR / "state.safetensors").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    lines = [line for line in err.splitlines() if line.startswith("crowdlens:")]  # besides the progress bar's last state
    assert proc.returncode == 130 and len(lines) == 1 and "--resume" in lines[0] and "Traceback" not in err, err
    assert not (cut / "policy.safetensors").exists() and (cut / RESUME_DIR / "state.safetensors").is_file()
    # the resumed and the uninterrupted runs in this process (the interrupted one was another)
    resumed = runner.invoke(app, [*train, "--out", str(cut), "--resume"])
    assert resumed.exit_code == 0, resumed.output
    whole = runner.invoke(app, [*train, "--out", str(tmp_path / "whole")])
    assert whole.exit_code == 0, whole.output
    a, b = read_checkpoint(cut / "policy.safetensors").tensors, read_checkpoint(tmp_path / "whole" / "policy.safetensors").tensors
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not (cut / RESUME_DIR).exists()
