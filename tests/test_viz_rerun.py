"""Episode recordings: written in columns, read back with RrdReader, verified by the rerun CLI."""

from __future__ import annotations

import gc
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import rerun as rr
from fakes import file_size_limit, rule_episodes

from crowdlens import rrd
from crowdlens.config import SimConfig
from crowdlens.eval import metrics
from crowdlens.eval.records import Controller, EvalEpisode
from crowdlens.sim.rollout import EpisodeRecord
from crowdlens.viz import blueprints, rerun_log


def synthetic_episode(record: EpisodeRecord, kind: str) -> EvalEpisode:
    """A detector trace over a real rollout: ``ldm`` (switches both ways, starts in fallback),
    ``novelty`` (ESM-NE) or ``rule`` (no detector, never switches)."""
    steps = record.length
    t = np.arange(steps)
    nan = np.full(steps, np.nan)
    ldm, delta, novelty, threshold = nan, nan, nan, float("nan")
    controller = np.zeros(steps, dtype=np.int8)
    if kind == "ldm":
        ldm = 10.0 + 3.0 * np.sin(t / 2.0 + 1.0)
        delta = np.full(steps, 11.0)
        controller = np.where(ldm >= delta, Controller.FALLBACK, Controller.POLICY).astype(np.int8)
    elif kind == "novelty":
        novelty = 0.2 - 0.1 * np.cos(t / 3.0)  # starts under the threshold
        threshold = 0.25
        controller = np.where(novelty >= threshold, Controller.FALLBACK, Controller.POLICY).astype(np.int8)
    return EvalEpisode(
        record=record,
        method={"ldm": "cql-ldm", "novelty": "cql-esm-ne", "rule": "orca"}[kind],
        ldm_value=ldm,
        delta=delta,
        novelty=novelty,
        novelty_threshold=threshold,
        controller=controller,
        policy_action=np.full(steps, -1) if kind == "rule" else t % 81,
        decision_ms=np.array([0.5, 0.7]),
    )


@pytest.fixture(scope="module")
def records() -> list[EpisodeRecord]:
    return rule_episodes(SimConfig(n_humans=3), "orca", [0, 1, 2], quantize=True)


@pytest.fixture(scope="module")
def episodes(records: list[EpisodeRecord]) -> dict[str, EvalEpisode]:
    return {kind: synthetic_episode(r, kind) for kind, r in zip(("ldm", "novelty", "rule"), records, strict=True)}


def write(ep: EvalEpisode, directory: Path, **kwargs) -> Path:
    seed = ep.record.episode_seed
    rid = metrics.episode_recording_id("run0", ep.record.scenario, ep.method, seed)
    return rerun_log.write_episode_recording(
        ep,
        directory / f"{rid}.rrd",
        recording_id=rid,
        properties={"run_id": "run0", "k": 0.5, "encoder": None},
        **kwargs,
    )


def test_recording_holds_every_step_and_the_switches(tmp_path, episodes):
    ep = episodes["ldm"]
    assert ep.controller[0] == Controller.FALLBACK and ep.switches.size >= 2
    path = write(ep, tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # atomic: no temporary left
    back = rerun_log.read_episode_recording(path)
    assert back.application_id == "crowdlens"
    assert back.recording_id == f"run0-circle-cql-ldm-s{ep.record.episode_seed}"
    assert back.name == f"cql-ldm circle s{ep.record.episode_seed}: {ep.record.outcome}"
    assert back.properties == {
        "method": "cql-ldm",
        "scenario": "circle",
        "seed": ep.record.episode_seed,
        "humans": 3,
        "outcome": ep.record.outcome,
        "nav_time_s": ep.record.nav_time,
        "switches": int(ep.switches.size),
        "run_id": "run0",
        "k": 0.5,
    }

    expected = metrics.steps_frame([ep], metrics.RunKeys(run_id="run0", method="cql-ldm", encoder="sarl", scenario="circle", humans=3))
    steps = back.steps
    assert steps["step"].to_list() == expected["step"].to_list()
    np.testing.assert_allclose(steps["ldm_value_nats"].to_numpy(), ep.ldm_value)
    np.testing.assert_allclose(steps["delta_nats"].to_numpy(), ep.delta)
    assert steps["novelty"].null_count() == steps.height
    for column in ("controller", "action", "policy_action", "switch", "event"):
        assert steps[column].cast(pl.String).to_list() == expected[column].cast(pl.String).to_list(), column
    np.testing.assert_allclose(steps["d_min_m"].to_numpy(), expected["d_min_m"].to_numpy(), rtol=1e-6)

    events = back.events
    switch_steps = expected.filter("switch")["step"].to_list()
    assert events["step"].to_list() == [0, *switch_steps, ep.record.length]
    assert events["sim_time"].to_list() == pytest.approx([s * ep.record.dt for s in events["step"]])
    assert "starts with social force" in events["text"][0]
    first_switch = events.row(1, named=True)
    g, d = ep.ldm_value[first_switch["step"]], ep.delta[first_switch["step"]]
    target = "social force" if ep.controller[first_switch["step"]] == Controller.FALLBACK else "policy"
    relation = "≥" if g >= d else "<"
    assert first_switch["text"] == f"t={first_switch['sim_time']:.2f} s: LDM G={g:.2f} {relation} δ={d:.2f} → {target}"
    assert events["text"][-1].startswith(f"t={ep.record.nav_time:.2f} s: {ep.record.outcome} after {ep.record.length} steps")


def test_recording_scene_and_markers(tmp_path, episodes):
    ep = episodes["ldm"]
    store = rr.chunk.RrdReader(write(ep, tmp_path)).stream().collect()
    static = pl.from_arrow(store.reader(index=None, contents="/world/**").to_arrow_table())
    assert static["/world/scene:Transform3D:scale"][0].to_list() == [[1.0, -1.0, 1.0]]
    goals = np.array(static["/world/scene/goals:Points2D:positions"][0].to_list())
    np.testing.assert_allclose(goals[0], ep.record.robot[0, 5:7], rtol=1e-6)
    np.testing.assert_allclose(goals[1:], ep.record.human_goals, rtol=1e-6)

    scene = pl.from_arrow(store.reader(index="step", contents="/world/scene/agents").to_arrow_table()).sort("step")
    assert scene.height == ep.record.length + 1  # states 0…T
    k = ep.record.length // 2
    positions = np.array(scene["/world/scene/agents:Points2D:positions"][k].to_list())
    expected = np.concatenate([ep.record.robot[k : k + 1, 0:2], ep.record.humans[k, :, 0:2]])
    np.testing.assert_allclose(positions, expected, rtol=1e-6, atol=1e-6)
    assert scene["/world/scene/agents:Points2D:labels"][k].to_list() == ["robot", "h1", "h2", "h3"]
    strips = scene["/world/scene/agents:LineStrips2D:strips"][k].to_list()
    assert sum(len(s) for s in strips) == k + len(strips)  # k segments, shared endpoints at switches

    markers = pl.from_arrow(store.reader(index="step", contents="/metrics/ldm/switch").to_arrow_table())
    assert markers.filter(pl.col("/metrics/ldm/switch:Scalars:scalars").is_not_null())["step"].sort().to_list() == (ep.switches.tolist())


def test_recording_of_novelty_and_rule_based_episodes(tmp_path, episodes):
    novelty = rerun_log.read_episode_recording(write(episodes["novelty"], tmp_path))
    np.testing.assert_allclose(novelty.steps["novelty"].to_numpy(), episodes["novelty"].novelty)
    assert novelty.steps["ldm_value_nats"].null_count() == novelty.steps.height
    assert novelty.events.height == episodes["novelty"].switches.size + 1
    assert "novelty" in novelty.events["text"][0]

    rule = rerun_log.read_episode_recording(write(episodes["rule"], tmp_path))
    assert rule.steps.height == episodes["rule"].record.length
    assert not rule.steps["switch"].any()
    assert set(rule.steps["controller"]) == {"policy"}
    assert rule.events.height == 1  # only the outcome line


def test_failed_write_leaves_no_file(tmp_path, episodes, capfd):
    ep = episodes["ldm"]
    broken = EvalEpisode(**{**{f: getattr(ep, f) for f in EvalEpisode.__slots__}, "controller": ep.controller + 5})
    with pytest.raises(IndexError):
        rerun_log.write_episode_recording(broken, tmp_path / "x.rrd", recording_id="x")
    assert list(tmp_path.iterdir()) == []
    # ... and says nothing more: the half-logged recording is discarded, not dropped with its bytes
    # unread (Rerun then warns "Dropping data in BinaryStreamStorage", as an interrupted evaluate did)
    gc.collect()
    rrd.release_recordings()
    assert "Dropping data" not in capfd.readouterr().err
    # A write that fails (a full disk, here a file-size limit) is an OSError naming the file, at once:
    # Rerun's own file sink blocked for good in its last flush.
    for path, write_file in (
        (tmp_path / "y.rrd", lambda path: rerun_log.write_episode_recording(ep, path, recording_id="y")),
        (tmp_path / blueprints.BLUEPRINT_FILE, lambda path: blueprints.save_blueprint(path.parent)),
    ):
        with file_size_limit(4_000), pytest.raises(OSError, match="File too large") as failed:
            write_file(path)
        assert failed.value.filename == str(path) and list(tmp_path.iterdir()) == []


def test_blueprints(tmp_path, episodes):
    rbl = blueprints.save_blueprint(tmp_path)
    assert rbl.name == "crowdlens.rbl"
    [entry] = rr.chunk.RrdReader(rbl).blueprints()
    assert entry.application_id == "crowdlens"
    embedded = write(episodes["rule"], tmp_path, blueprint=blueprints.episode_blueprint())
    reader = rr.chunk.RrdReader(embedded)
    assert len(reader.blueprints()) == 1 and len(reader.recordings()) == 1
    assert rerun_log.read_episode_recording(embedded).steps.height == episodes["rule"].record.length


def _rerun_cli() -> str | None:
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else shutil.which("rerun")


def test_rerun_rrd_verify(tmp_path, episodes):
    cli = _rerun_cli()
    if cli is None:
        pytest.skip("the rerun CLI is not installed")
    paths = [str(write(ep, tmp_path)) for ep in episodes.values()]
    done = subprocess.run([cli, "rrd", "verify", *paths], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f"{len(paths)} files verified without error" in done.stdout + done.stderr
