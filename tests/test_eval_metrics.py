"""Metric tables: schemas, the Table I summary arithmetic, Parquet round trips and run scans."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from fakes import outcome_rates, rule_episodes

from crowdlens.config import SimConfig
from crowdlens.errors import CrowdlensError
from crowdlens.eval import metrics
from crowdlens.eval.intervals import bootstrap_mean_interval, wilson_interval
from crowdlens.eval.records import Controller, EvalEpisode
from crowdlens.sim.rollout import EpisodeRecord


def ldm_episode(record: EpisodeRecord, *, method: str = "cql-ldm", start_in_fallback: bool = False) -> EvalEpisode:
    """An LDM episode over a real rollout: G rises above δ for a stretch in the middle."""
    steps = record.length
    ldm = np.linspace(8.0, 12.0, steps) + np.where(np.arange(steps) > 2 * steps // 3, -4.0, 0.0)
    delta = np.full(steps, 10.0)
    controller = np.where(ldm >= delta, Controller.FALLBACK, Controller.POLICY).astype(np.int8)
    if start_in_fallback:
        controller[0] = Controller.FALLBACK
    return EvalEpisode(
        record=record,
        method=method,
        ldm_value=ldm,
        delta=delta,
        novelty=np.full(steps, np.nan),
        novelty_threshold=float("nan"),
        controller=controller,
        policy_action=np.arange(steps) % 81,
        decision_ms=np.array([1.0, 2.0, 3.0, 4.0]),
    )


@pytest.fixture(scope="module")
def records() -> list[EpisodeRecord]:
    return rule_episodes(SimConfig(n_humans=3), "orca", [2, 0, 1], quantize=True)


@pytest.fixture(scope="module")
def episodes(records: list[EpisodeRecord]) -> list[EvalEpisode]:
    return [ldm_episode(r) for r in records]


def hand_table() -> pl.DataFrame:
    """Two runs: run A with 4 episodes (one of each outcome + one more success), run B with one collision."""
    base = {
        "method": "cql-ldm",
        "encoder": "att",
        "scenario": "circle",
        "humans": 4,
        "k": -0.5,
        "delta_nats": 9.5,
        "novelty_threshold": None,
        "path_length_m": 8.0,
        "switches": 2,
        "recording": None,
        "recording_id": "x",
    }
    rows = [
        # run, seed, outcome, nav_time, min_sep, discomfort, fallback, ms_mean, ms_p95, steps
        ("A", 0, "success", 10.0, 0.5, 2, 4, 1.0, 2.0, 40),
        ("A", 1, "success", 12.0, 0.25, 0, 0, 2.0, 3.0, 48),
        ("A", 2, "collision", 5.0, -0.1, 1, 10, 3.0, 4.0, 20),
        ("A", 3, "timeout", 30.0, 0.75, 3, 6, 4.0, 5.0, 120),
        ("B", 0, "collision", 4.0, -0.2, 0, 0, 1.5, 1.5, 16),
    ]
    names = (
        "run_id",
        "episode_seed",
        "outcome",
        "nav_time_s",
        "min_separation_m",
        "discomfort_steps",
        "fallback_steps",
        "decision_ms_mean",
        "decision_ms_p95",
        "steps",
    )
    return pl.DataFrame([{**base, **dict(zip(names, row, strict=True))} for row in rows], schema=metrics.EPISODES_SCHEMA)


def test_summary_arithmetic_on_a_hand_made_table():
    summary = metrics.summarize(hand_table())
    assert summary.schema == metrics.SUMMARY_SCHEMA
    assert summary["run_id"].to_list() == ["A", "B"]
    a, b = summary.to_dicts()
    assert a["episodes"] == 4
    assert (a["success_rate"], a["timeout_rate"], a["collision_rate"]) == (0.5, 0.25, 0.25)
    assert a["nav_time_s"] == pytest.approx(11.0)  # RT: successes only
    assert (a["success_rate_lo"], a["success_rate_hi"]) == pytest.approx(wilson_interval(2, 4))
    assert (a["collision_rate_lo"], a["collision_rate_hi"]) == pytest.approx(wilson_interval(1, 4))
    assert (a["nav_time_s_lo"], a["nav_time_s_hi"]) == pytest.approx(bootstrap_mean_interval([10.0, 12.0]))
    assert (b["nav_time_s_lo"], b["nav_time_s_hi"]) == (None, None)
    assert a["decision_ms"] == pytest.approx(2.5)
    assert a["decision_ms_p95"] == pytest.approx(3.5)
    assert a["fallback_share"] == pytest.approx(20 / 228)
    assert a["discomfort_freq"] == pytest.approx(6 / 228)
    assert a["min_separation_m"] == pytest.approx(0.35)
    assert a["switches"] == pytest.approx(2.0)
    assert (b["episodes"], b["collision_rate"], b["nav_time_s"]) == (1, 1.0, None)


def test_summary_sorts_and_groups_configurations():
    table = hand_table()
    other = table.with_columns(
        method=pl.lit("cql", metrics.METHOD), k=pl.lit(None, pl.Float32), delta_nats=pl.lit(None, pl.Float32), run_id=pl.lit("C")
    )
    shuffled = pl.concat([table, other]).sample(fraction=1.0, shuffle=True, seed=0)
    summary = metrics.summarize(shuffled)
    assert summary.select("method", "run_id").rows() == [("cql", "C"), ("cql-ldm", "A"), ("cql-ldm", "B")]
    assert summary["episodes"].to_list() == [5, 4, 1]
    assert summary["k"].to_list() == [None, -0.5, -0.5]
    assert metrics.summarize(shuffled.lazy()).equals(summary)


def test_episodes_frame_matches_the_records(episodes: list[EvalEpisode], records: list[EpisodeRecord]):
    paths = [f"episodes/{r.episode_seed}.rrd" for r in records]
    keys = metrics.RunKeys(run_id="eval-abc-s0", method="cql-ldm", encoder="sarl", scenario="circle", humans=3, k=0.5, delta_nats=10.0)
    df = metrics.episodes_frame(episodes, keys, recording_paths=paths)
    assert df.schema == metrics.EPISODES_SCHEMA
    assert df["episode_seed"].to_list() == [0, 1, 2]
    by_seed = {ep.record.episode_seed: ep for ep in episodes}
    for row in df.iter_rows(named=True):
        ep = by_seed[row["episode_seed"]]
        assert row["outcome"] == ep.record.outcome
        assert row["steps"] == ep.record.length
        assert row["nav_time_s"] == pytest.approx(ep.record.nav_time)
        assert row["path_length_m"] == pytest.approx(ep.record.path_length, rel=1e-6)
        assert row["fallback_steps"] == ep.fallback_steps
        assert row["switches"] == ep.switches.size
        assert row["decision_ms_mean"] == pytest.approx(2.5)
        assert row["decision_ms_p95"] == pytest.approx(np.percentile([1.0, 2.0, 3.0, 4.0], 95))
        assert row["recording"] == f"episodes/{ep.record.episode_seed}.rrd"
        assert row["recording_id"] == f"eval-abc-s0-circle-cql-ldm-s{ep.record.episode_seed}"
        assert row["novelty_threshold"] is None
        assert (row["method"], row["scenario"], row["humans"], row["k"], row["delta_nats"]) == ("cql-ldm", "circle", 3, 0.5, 10.0)
    summary = metrics.summarize(df).row(0, named=True)
    expected = outcome_rates(records)
    assert summary["success_rate"] == pytest.approx(expected["success_rate"])
    assert summary["collision_rate"] == pytest.approx(expected["collision_rate"])
    with pytest.raises(ValueError, match="recording paths"):
        metrics.episodes_frame(episodes, keys, recording_paths=paths[:1])


def test_steps_frame_has_every_step_and_the_switches(episodes: list[EvalEpisode]):
    keys = metrics.RunKeys(run_id="r", method="cql-ldm", encoder="sarl", scenario="circle", humans=3, k=-0.5, delta_nats=10.0)
    df = metrics.steps_frame(episodes, keys)
    assert df.schema == metrics.STEPS_SCHEMA
    assert df.select("method", "scenario", "humans", "k", "delta_nats").unique().rows() == [("cql-ldm", "circle", 3, -0.5, 10.0)]
    assert df.height == sum(ep.record.length for ep in episodes)
    for ep in episodes:
        rows = df.filter(pl.col("episode_seed") == ep.record.episode_seed)
        assert rows["step"].to_list() == list(range(ep.record.length))
        assert np.flatnonzero(rows["switch"].to_numpy()).tolist() == ep.switches.tolist()
        assert ep.switches.size >= 1
        np.testing.assert_allclose(rows["ldm_value_nats"].to_numpy(), ep.ldm_value, rtol=1e-6)
        assert rows["novelty"].null_count() == rows.height  # NaN → null
        assert (rows["controller"] == "fallback").sum() == ep.fallback_steps
        assert rows["action"].to_list() == ep.record.actions.tolist()
        assert rows["event"][-1] == {"success": "goal"}.get(ep.record.outcome, ep.record.outcome)
        assert rows["time_s"][-1] == pytest.approx((ep.record.length - 1) * ep.record.dt)
    assert metrics.steps_frame([], keys).schema == metrics.STEPS_SCHEMA


def test_parquet_round_trip_keeps_schema_and_provenance(tmp_path, episodes: list[EvalEpisode]):
    keys = metrics.RunKeys(run_id="r", method="cql-esm-ne", encoder="sarl", scenario="circle", humans=3, novelty_threshold=0.2)
    df = metrics.episodes_frame(episodes, keys)
    manifest = {"kind": "eval", "config_hash": "abc123", "seed": 0}
    path = metrics.write_parquet_atomic(df, tmp_path / "run" / "episodes.parquet", {metrics.MANIFEST_KEY: json.dumps(manifest)})
    back = pl.read_parquet(path)
    assert back.schema == metrics.EPISODES_SCHEMA  # Enum and small ints included
    assert back.equals(df)
    meta = metrics.read_parquet_metadata(path)
    assert meta[metrics.SCHEMA_VERSION_KEY] == metrics.METRICS_SCHEMA_VERSION
    assert metrics.read_manifest(path) == manifest
    assert [p.name for p in path.parent.iterdir()] == ["episodes.parquet"]  # no temporary left

    steps = metrics.steps_frame(episodes, keys)
    steps_path = metrics.write_parquet_atomic(steps, tmp_path / "run" / "steps.parquet", {})
    assert pl.read_parquet(steps_path).schema == metrics.STEPS_SCHEMA
    assert metrics.read_manifest(steps_path) is None
    for raw in ("[1]", '{"kind": "ev'):  # a hand-made file's list; a value cut short
        odd = metrics.write_parquet_atomic(steps, tmp_path / "run" / "odd.parquet", {metrics.MANIFEST_KEY: raw})
        with pytest.raises(CrowdlensError, match="not a JSON object"):
            metrics.read_manifest(odd)


def test_scan_runs_and_their_summary(tmp_path):
    table = hand_table()
    metrics.write_parquet_atomic(table.filter(pl.col("run_id") == "A"), tmp_path / "A" / "episodes.parquet", {})
    # A file without path_length_m and with an unknown column still scans.
    old = table.filter(pl.col("run_id") == "B").drop("path_length_m").with_columns(extra=pl.lit(1))
    metrics.write_parquet_atomic(old, tmp_path / "nested" / "B" / "episodes.parquet", {})
    scanned = metrics.scan_runs(tmp_path).collect()
    assert scanned.height == 5
    assert "extra" not in scanned.columns
    assert scanned.filter(pl.col("run_id") == "B")["path_length_m"].null_count() == 1
    assert set(scanned["source_file"].str.split("/").list.get(-2)) == {"A", "B"}
    summary = metrics.summarize(metrics.scan_runs(tmp_path))
    assert summary.drop("run_id").equals(metrics.summarize(table).drop("run_id"))
    assert metrics.summarize(metrics.scan_runs(tmp_path / "A" / "episodes.parquet")).height == 1
    with pytest.raises(CrowdlensError, match="no episodes.parquet"):
        metrics.scan_runs(tmp_path / "empty")
    # A table of an older schema (other column names) is refused, not read as nulls.
    table.write_parquet(tmp_path / "old" / "episodes.parquet", metadata={metrics.SCHEMA_VERSION_KEY: "1"}, mkdir=True)
    with pytest.raises(CrowdlensError, match="table schema 1, this crowdlens reads schema 2"):
        metrics.scan_runs(tmp_path / "old")


def test_printed_summary_is_parseable_and_json_ready():
    summary = metrics.summarize(hand_table())
    text = metrics.format_summary(summary)
    lines = text.splitlines()
    header = lines[0].split()
    assert header[:2] == ["run_id", "scenario"]  # several runs → run_id column
    assert {"SR", "SR95%", "TR", "TR95%", "CR", "CR95%", "RT[s]", "RT95%[s]", "CT[ms]", "fallback"} <= set(header)
    assert all(len(line.split()) == len(header) for line in lines)
    row_b = dict(zip(header, lines[2].split(), strict=True))
    assert (row_b["run_id"], row_b["CR"], row_b["RT[s]"], row_b["novelty_thr"]) == ("B", "1.000", "-", "-")
    assert (row_b["CR95%"], row_b["RT95%[s]"]) == ("[0.207,1.000]", "-")
    one_run = metrics.format_summary(summary.filter(pl.col("run_id") == "A"))
    assert one_run.splitlines()[0].split()[0] == "scenario"
    records = metrics.summary_records(summary)
    assert json.loads(json.dumps(records, allow_nan=False))[1]["nav_time_s"] is None
    assert records[0]["success_rate"] == 0.5
