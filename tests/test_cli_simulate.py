"""`crowdlens simulate` and the CLI's error handling."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from crowdlens.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_simulate_json_has_the_documented_keys():
    result = runner.invoke(app, ["simulate", "--episodes", "20", "--humans", "3", "--json"])
    assert result.exit_code == 0, result.output
    stats = json.loads(result.stdout)
    assert set(stats) == {"episodes", "success_rate", "collision_rate", "timeout_rate", "nav_time_s", "min_separation_m"}
    assert stats["episodes"] == 20
    assert stats["success_rate"] + stats["collision_rate"] + stats["timeout_rate"] == pytest.approx(1.0)


def test_simulate_table_and_preset():
    result = runner.invoke(app, ["simulate", "--episodes", "10", "--preset", "crowdnav", "--policy", "force", "--scenario", "street"])
    assert result.exit_code == 0, result.output
    assert "5 humans" in result.stdout and "invisible" in result.stdout


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--humans", "0"],
        ["simulate", "--episodes", "0"],
        ["simulate", "--scenario", "mall"],
        ["simulate", "--policy", "sarl"],
        ["simulate", "--preset", "gym"],
    ],
)
def test_bad_input_exits_2_with_one_line(args):
    proc = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("crowdlens: error:"), proc.stderr
    assert "Traceback" not in proc.stderr


def test_help_does_not_import_heavy_libraries():
    code = (
        "import sys; from crowdlens.cli import app; from typer.testing import CliRunner;"
        "r = CliRunner().invoke(app, ['--help']); assert r.exit_code == 0;"
        "heavy = [m for m in ('torch', 'rerun', 'nflows', 'numba', 'polars', 'mcap') if m in sys.modules];"
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
