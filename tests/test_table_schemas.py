"""The README documents every evaluation table's columns and dtypes exactly as metrics.py declares them."""

from __future__ import annotations

import re
from pathlib import Path

import polars as pl
import pytest

from crowdlens.eval import metrics

README = Path(__file__).resolve().parents[1] / "README.md"


def documented() -> dict[str, list[tuple[str, str]]]:
    """Table name → (column, dtype) rows of the README's "Table schemas" section, in order."""
    text = README.read_text().split("### Table schemas", 1)[1].split("\n## ", 1)[0]
    tables: dict[str, list[tuple[str, str]]] = {}
    current = None
    for line in text.splitlines():
        intro = re.match(r"^(?:The run keys|`(\w+)\.parquet`)", line)
        if intro:
            current = intro.group(1) or "run keys"
            tables[current] = []
        row = re.match(r"^\| `(\w+)` \| (\w+) \|", line)
        if row and current is not None:
            tables[current].append((row.group(1), row.group(2)))
    return tables


def declared(schema: pl.Schema) -> list[tuple[str, str]]:
    return [(name, type(dtype).__name__) for name, dtype in schema.items()]


@pytest.mark.parametrize(
    ("table", "schema", "with_keys"),
    [
        ("episodes", metrics.EPISODES_SCHEMA, True),
        ("steps", metrics.STEPS_SCHEMA, True),
        ("summary", metrics.SUMMARY_SCHEMA, True),
        ("trajectories", metrics.TRAJECTORIES_SCHEMA, False),
    ],
)
def test_readme_documents_the_declared_schema(table: str, schema: pl.Schema, with_keys: bool):
    tables = documented()
    rows = (tables["run keys"] if with_keys else []) + tables[table]
    assert rows == declared(schema)


def test_run_keys_lead_every_keyed_table_and_closed_sets_are_enums():
    keys = list(metrics.RUN_KEYS_SCHEMA)
    for schema in (metrics.EPISODES_SCHEMA, metrics.STEPS_SCHEMA, metrics.SUMMARY_SCHEMA):
        assert list(schema)[: len(keys)] == keys
    assert isinstance(metrics.RUN_KEYS_SCHEMA["method"], pl.Enum)
    assert isinstance(metrics.RUN_KEYS_SCHEMA["scenario"], pl.Enum)
    assert isinstance(metrics.EPISODES_SCHEMA["outcome"], pl.Enum)


def test_columns_with_a_unit_say_it():
    # Every float column is a unit-suffixed quantity or a dimensionless one listed here.
    dimensionless = {"k", "novelty", "novelty_threshold", "success_rate", "timeout_rate", "collision_rate"}
    dimensionless |= {"fallback_share", "switches", "discomfort_freq"}
    suffixes = ("_s", "_m", "_ms", "_nats", "_ms_mean", "_ms_p95")
    for schema in (metrics.EPISODES_SCHEMA, metrics.STEPS_SCHEMA, metrics.SUMMARY_SCHEMA, metrics.TRAJECTORIES_SCHEMA):
        for name, dtype in schema.items():
            base = name.removesuffix("_lo").removesuffix("_hi")  # interval bounds share their metric's unit
            if dtype.is_float() and base not in dimensionless:
                assert base.endswith(suffixes), name


def test_readme_lists_every_enums_values_in_order():
    # "Enums: `method` (`cql`, …), `scenario` (…)": a value added to an Enum must reach the README
    text = " ".join(README.read_text().split("### Table schemas", 1)[1].split("The run keys", 1)[0].split())
    listed = {name: re.findall(r"`([\w-]+)`", values) for name, values in re.findall(r"`(\w+)` \(((?:`[\w-]+`(?:, )?)+)\)", text)}
    enums = {
        name: dtype.categories.to_list()
        for schema in (metrics.EPISODES_SCHEMA, metrics.STEPS_SCHEMA)
        for name, dtype in schema.items()
        if isinstance(dtype, pl.Enum)
    }
    assert listed == enums
