"""The README's command table says what the CLI does: its options exist, and a value shown beside an option is the
default that option's --help shows (both read from the configs; the README restates them, so this keeps them equal)."""

from __future__ import annotations

import functools
import itertools
import re
import shlex
from pathlib import Path
from typing import Any

import typer

from crowdlens.cli import app

README = Path(__file__).resolve().parents[1] / "README.md"


def _command_rows() -> list[tuple[list[str], str]]:
    """(command path, usage cell) of each row of the README's command table, one per command of a ``a\\|b`` row."""
    rows = []
    for line in README.read_text().splitlines():
        if not line.startswith("| `crowdlens "):
            continue
        usage = line[3:].split("` |", 1)[0]
        words = []
        for word in usage.split()[1:]:
            if word.startswith(("-", "[")) or word.isupper() or word.endswith("..."):
                break
            words.append(word.split("\\|"))
        rows += [(list(path), usage) for path in itertools.product(*words)]
    return rows


@functools.cache
def _group():
    return typer.main.get_command(app)


def _command(path: list[str]):
    command = _group()
    for name in path:
        command = command.commands[name]
    return command


def _shown_default(param) -> str | None:
    found = re.search(r"\[default: ([^\]]+)\]", param.help or "")
    return found.group(1).rstrip(".") if found else None


def test_every_command_and_option_of_the_readme_exists():
    rows = _command_rows()
    assert len(rows) >= 19
    for path, usage in rows:
        names = {name for param in _command(path).params for name in (*param.opts, *param.secondary_opts)}
        assert set(re.findall(r"--[\w-]+", usage)) <= names, (path, set(re.findall(r"--[\w-]+", usage)) - names)


def test_a_value_the_readme_shows_beside_an_option_is_its_default():
    checked = 0
    for path, usage in _command_rows():
        params = {opt: param for param in _command(path).params for opt in param.opts}
        # "[--episodes 500]": a literal value; "[--out DIR]", "[--k K1,K2]", "[--set field=value]": a placeholder;
        # "[--expert orca\|force]": choices
        for option, value in re.findall(r"\[(--[\w-]+) ([^\]\s\\|]+)\]", usage):
            if option not in params or re.fullmatch(r"[A-Z][A-Z0-9_,:.…]*", value) or "=" in value:
                continue
            shown = _shown_default(params[option]) or ""
            assert shown == value or shown.startswith(f"{value} "), (path, option, value, shown)  # "1 locally; with …"
            checked += 1
    assert checked >= 20


def test_the_python_example_runs_and_matches_evaluate(tmp_path, capsys):
    # The README's "In Python" block as a user would paste it, then the same episodes through `crowdlens evaluate`.
    import polars as pl

    from crowdlens.shipped import shipped_dir

    block = README.read_text().split("### In Python", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    namespace: dict[str, Any] = {}
    exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - the project's own README
    records = namespace["records"]
    outcomes = [record.outcome for record in records]
    assert capsys.readouterr().out.startswith(str(outcomes))
    models = shipped_dir()
    args = ["evaluate", "--method", "cql-ldm", "--k", "-0.5", "--humans", "6", "--episodes", "10", "--seed", "100000"]
    args += ["--policy", str(models / "policy.safetensors"), "--ldm", str(models / "ldm.safetensors"), "--record", "none"]
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    episodes = pl.read_parquet(tmp_path / "run" / "episodes.parquet")
    assert episodes["outcome"].cast(pl.String).to_list() == outcomes
    assert episodes["steps"].to_list() == [record.length for record in records]


def test_every_crowdlens_command_in_the_docs_names_options_that_exist():
    # The command lines of the READMEs' shell blocks and inline code, and of the committed report's provenance
    # (the command table's usage cells are checked above)
    root = README.parent
    lines = []
    for doc in ("README.md", "datasets/README.md", "benchmarks/README.md", "reports/paper/README.md"):
        text = (root / doc).read_text()
        blocks = [block.replace("\\\n", " ") for block in re.findall(r"```bash\n(.*?)```", text, re.S)]
        lines += [line.split("#")[0][line.index("crowdlens ") :] for block in blocks for line in block.splitlines() if "crowdlens " in line]
        lines += [
            inline for row in text.splitlines() if not row.startswith("| `crowdlens ") for inline in re.findall(r"`(crowdlens [^`]+)`", row)
        ]
    checked, group = 0, _group()
    for line in lines:
        words = shlex.split(line)
        command, path = group, []
        while words[1 + len(path) :] and words[1 + len(path)] in getattr(command, "commands", {}):
            name = words[1 + len(path)]
            command, path = command.commands[name], [*path, name]
        if not path:
            continue
        names = {name for param in command.params for name in (*param.opts, *param.secondary_opts)} | {"--help"}
        used = {word.split("=")[0] for word in words if word.startswith("--")}
        assert used <= names, (line, used - names)
        checked += 1
    assert checked >= 50
