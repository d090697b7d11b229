"""The same seeds give the same dataset, checkpoints and evaluation tables as the recorded golden run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from golden import GOLDEN, compute  # noqa: E402

# Float tolerance: reassociated sums (a batched or reordered kernel) move the last bits only.
RTOL, ATOL = 1e-4, 1e-6
# Trained tensors also depend on the CPU's float kernels (README, "What reproduces bit for bit"):
# checkpoints recorded on another CPU differed on an AMD EPYC after the same short trainings by
# up to 2.4 % (relative; 1.5e-3 absolute, an LDM bias) while every evaluation table still matched
# at RTOL. Same-CPU changes are caught by the tables.
CHECKPOINT_RTOL, CHECKPOINT_ATOL = 5e-2, 5e-3


@pytest.fixture(scope="module")
def values(tmp_path_factory: pytest.TempPathFactory) -> dict:
    return compute(tmp_path_factory.mktemp("golden"))


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN.read_text())


def test_dataset_is_identical(values: dict, golden: dict) -> None:
    assert values["dataset"] == golden["dataset"]


@pytest.mark.parametrize("name", ["sarl", "gcn", "ensemble", "flow", "ldm"])
def test_checkpoints_match_tensor_for_tensor(values: dict, golden: dict, name: str) -> None:
    ours, theirs = values["checkpoints"][name], golden["checkpoints"][name]
    assert ours.keys() == theirs.keys()
    for tensor, stats in theirs.items():
        assert ours[tensor] == pytest.approx(stats, rel=CHECKPOINT_RTOL, abs=CHECKPOINT_ATOL), f"{name}: {tensor}"


@pytest.mark.parametrize("name", ["cql", "cql-ldm", "cql-esm", "cql-esm-ne", "force", "orca", "gcn-cql"])
def test_evaluation_tables_match(values: dict, golden: dict, name: str) -> None:
    ours, theirs = values["evaluations"][name], golden["evaluations"][name]
    for column, expected in theirs["episodes"].items():
        got = ours["episodes"][column]
        if isinstance(expected[0], float):
            assert got == pytest.approx(expected, rel=RTOL, abs=ATOL), column
        else:
            assert got == expected, column
    assert ours["policy_action_sum"] == theirs["policy_action_sum"]
    for key in ("ldm_value_sum", "novelty_sum"):
        assert ours[key] == pytest.approx(theirs[key], rel=RTOL, abs=ATOL), key
