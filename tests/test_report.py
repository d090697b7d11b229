"""The reproduction report on a small hand-made run directory: tables, prose, figures, missing cells."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from crowdlens.errors import CrowdlensError
from crowdlens.eval.metrics import EPISODES_SCHEMA, write_parquet_atomic
from crowdlens.protocol import paper
from crowdlens.protocol.cells import Cell, paper_cells, table3_cells
from crowdlens.report import fig3, table3, tables, tradeoff
from crowdlens.report.build import build_report
from crowdlens.report.load import Metrics
from crowdlens.report.markdown import NOT_RUN

CELLS = {c.name: c for c in paper_cells()}
FIRST_SEED = 100
COLLIDED = (101, 104)
"""Att-CQL collides in these; Att-CQL-LDM collides in 101 and succeeds in 104, so Table III shows 104."""


def episodes_frame(cell: Cell, outcomes: list[str], nav_time: float, *, threshold: float | None = None) -> pl.DataFrame:
    rows = []
    for i, outcome in enumerate(outcomes):
        rows.append(
            {
                "run_id": cell.name,
                "method": cell.method.name,
                "encoder": cell.encoder,
                "scenario": cell.scenario,
                "humans": cell.humans,
                "k": cell.k,
                "delta_nats": None if cell.k is None else 10.0 + cell.k,
                "novelty_threshold": threshold,
                "episode_seed": FIRST_SEED + i,
                "outcome": outcome,
                "nav_time_s": nav_time if outcome == "success" else 6.0,
                "path_length_m": 8.0,
                "min_separation_m": 0.3,
                "discomfort_steps": 0,
                "fallback_steps": 5 if cell.method.name == "cql-ldm" else 0,
                "switches": 2,
                "decision_ms_mean": 1.5,
                "decision_ms_p95": 2.0,
                "steps": 20,
                "recording": None,
                "recording_id": f"{cell.name}-{i}",
            }
        )
    return pl.DataFrame(rows, schema=EPISODES_SCHEMA, orient="row")


def outcomes(successes: int, timeouts: int = 0, collisions: tuple[int, ...] = ()) -> list[str]:
    """10 episodes (seeds 100..109): collisions at the given seeds, then timeouts, the rest successes."""
    out = ["success"] * 10
    for seed in collisions:
        out[seed - FIRST_SEED] = "collision"
    free = [i for i, o in enumerate(out) if o == "success"]
    for i in free[:timeouts]:
        out[i] = "timeout"
    assert out.count("success") == successes
    return out


def write_cell(run: Path, name: str, frame: pl.DataFrame) -> Path:
    directory = run / "eval" / name
    directory.mkdir(parents=True)
    write_parquet_atomic(frame, directory / "episodes.parquet", {})
    manifest = {"config_hash": f"hash-{name[:6]}", "config": {"method": name}, "inputs": {}, "timings": {"rollout_s": 1.0}}
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return directory


def trajectories(seeds: list[int], *, fallback_steps: range = range(0)) -> pl.DataFrame:
    frames = []
    for seed in seeds:
        steps, agents = 21, 5
        t = np.repeat(np.arange(steps), agents)
        agent = np.tile(np.arange(agents), steps)
        angle = agent * 2 * np.pi / agents
        frac = t / (steps - 1)
        frames.append(
            pl.DataFrame(
                {
                    "episode_seed": np.full(t.size, seed, dtype=np.int64),
                    "step": t.astype(np.int32),
                    "agent": agent.astype(np.int16),
                    "x_m": (4 * np.cos(angle) * (1 - 2 * frac)).astype(np.float32),
                    "y_m": (4 * np.sin(angle) * (1 - 2 * frac) + 0.1 * agent).astype(np.float32),
                    "radius_m": np.full(t.size, 0.3, dtype=np.float32),
                    "fallback": (agent >= 0) & np.isin(t, list(fallback_steps)),
                }
            )
        )
    return pl.concat(frames)


def latents(seeds: list[int], rng: np.random.Generator, offset: float) -> pl.DataFrame:
    frames = []
    for seed in seeds:
        h = (offset + np.cumsum(rng.normal(0, 0.3, (20, 8)), axis=0)).astype(np.float32)
        frames.append(
            pl.DataFrame(
                {
                    "episode_seed": np.full(20, seed, dtype=np.int64),
                    "step": np.arange(20, dtype=np.int32),
                    "latent": pl.Series(h).cast(pl.Array(pl.Float32, 8)),
                }
            )
        )
    return pl.concat(frames)


REPRODUCE = {
    "config": {"seed": 0, "episodes": 10},
    "crowdlens_version": "0.1.0",
    "stages": [
        {"name": "generate", "seconds": 12.5, "command": "crowdlens generate --episodes 500"},
        {"name": "train-sarl", "seconds": 3600.0, "command": "crowdlens train cql --encoder sarl"},
    ],
    "dataset": {"path": "datasets/circle4.mcap", "sha256": "d" * 64, "episodes": 500},
    "models": {"sarl": {"path": "models/sarl/policy.ckpt", "sha256": "a" * 64, "wall_time_s": 3600.0}},
    "novelty_thresholds": {"0.5": 0.02, "0.9": 0.031},
    "commands": ["crowdlens generate --episodes 500", "crowdlens train cql --encoder sarl"],
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(7)
    cql, ldm = table3_cells()
    # Table I: Att-CQL SR 0.7, TR 0.1, CR 0.2; Att-CQL-LDM (the paper's setting) CR 0.1 (a 50 %
    # reduction); Force all successes. Att-CQL-ESM is not run. Table III: the default detector.
    cql_dir = write_cell(run, cql.name, episodes_frame(cql, outcomes(7, 1, COLLIDED), 13.0))
    paper_ldm = CELLS["sarl-cql-ldm_circle4_paper_k-0.5"]
    write_cell(run, paper_ldm.name, episodes_frame(paper_ldm, outcomes(9, 0, (101,)), 15.0))
    ldm_dir = write_cell(run, ldm.name, episodes_frame(ldm, outcomes(9, 0, (101,)), 15.0))
    write_cell(run, "force_circle4", episodes_frame(CELLS["force_circle4"], outcomes(10), 18.0))
    # Fig. 3: 6-human static, LDM 0.40 s quicker than Force (the paper: 0.55 s).
    static6 = CELLS["sarl-cql-ldm_static6_default_cal"]
    write_cell(run, static6.name, episodes_frame(static6, outcomes(8, 2), 20.0))
    write_cell(run, "force_static6", episodes_frame(CELLS["force_static6"], outcomes(8, 2), 20.4))
    # Fig. 4 sweeps at 4 humans: below CR 2 % the LDM reaches 16.5 s, the ensemble only 17.5 s.
    for name, frame in (("k-1.5", (outcomes(10), 16.5)), ("k+0.0", (outcomes(8, 0, COLLIDED), 14.0))):
        sweep = CELLS[f"sarl-cql-ldm_circle4_paper_{name}"]
        write_cell(run, sweep.name, episodes_frame(sweep, *frame))
    write_cell(
        run, "sarl-cql-esm-ne_circle4_q0.90", episodes_frame(CELLS["sarl-cql-esm-ne_circle4_q0.90"], outcomes(10), 17.5, threshold=0.031)
    )
    write_cell(
        run,
        "sarl-cql-esm-ne_circle4_q0.50",
        episodes_frame(CELLS["sarl-cql-esm-ne_circle4_q0.50"], outcomes(9, 0, (101,)), 13.5, threshold=0.02),
    )
    # Fig. 5: one 6-human LDM point only.
    six = CELLS["sarl-cql-ldm_circle6_paper_k-1.0"]
    write_cell(run, six.name, episodes_frame(six, outcomes(9, 1), 19.0))
    # Table III material, and a staging directory of an interrupted evaluation that must be ignored.
    trajectories([101, 104]).write_parquet(cql_dir / "trajectories.parquet")
    trajectories([101, 104], fallback_steps=range(5, 9)).write_parquet(ldm_dir / "trajectories.parquet")
    latents([101, 104], rng, 0.0).write_parquet(cql_dir / "latents.parquet")
    latents([101, 104], rng, 0.5).write_parquet(ldm_dir / "latents.parquet")
    (run / "models").mkdir(parents=True)
    train = rng.normal(0, 1, (60, 8)).astype(np.float32)
    pl.DataFrame({"latent": pl.Series(train).cast(pl.Array(pl.Float32, 8))}).write_parquet(run / "models" / "train_latents.parquet")
    staging = run / "eval" / ".force_circle8.x.part"
    staging.mkdir()
    episodes_frame(CELLS["force_circle8"], outcomes(10), 1.0).write_parquet(staging / "episodes.parquet")
    (run / "reproduce.json").write_text(json.dumps(REPRODUCE))
    return run


@pytest.fixture(scope="module")
def built(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reports") / "full"
    readme = build_report(run_dir, out, cells=paper_cells(), discussion="The causes are *these*.")
    assert readme == out / "README.md"
    return out


def section(text: str, anchor: str) -> str:
    start = text.index(f'<a id="{anchor}"></a>')
    end = text.find('<a id="', start + 1)
    return text[start : end if end >= 0 else None]


def row_of(text: str, label: str) -> str:
    return next(line for line in text.splitlines() if line.startswith(f"| {label} |"))


def test_every_table_and_figure_is_written(built: Path):
    text = (built / "README.md").read_text()
    for png in (fig3.FIG3_PNG, tradeoff.FIG4_PNG, tradeoff.FIG5_PNG, table3.TABLE3_TRAJ_PNG, table3.TABLE3_TSNE_PNG):
        assert (built / png).stat().st_size > 1000, png
        assert f"]({png})" in text
        assert (built / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for anchor in (
        "summary",
        "table-i",
        "table-ii",
        "fig-3",
        "fig-4",
        "fig-5",
        "table-iii",
        "ablation",
        "discussion",
        "provenance",
        "cells",
    ):
        assert f'<a id="{anchor}"></a>' in text
    assert not list(built.parent.glob(".full.*"))  # the staging directory is gone


def test_table_i_numbers_and_prose(built: Path):
    text = section((built / "README.md").read_text(), "table-i")
    att = row_of(text, "Att-CQL")
    # Wilson 95 % intervals over 10 episodes; the paper's value marked within or outside them.
    assert "0.700 [0.397, 0.892] / 0.78 (-0.080, within)" in att  # SR
    assert "0.100 [0.018, 0.404] / 0.02 (+0.080, within)" in att  # TR
    assert "0.200 [0.057, 0.510] / 0.18 (+0.020, within)" in att  # CR
    assert "13.00 [13.00, 13.00] / 13.40 (-0.40, outside)" in att  # RT: every success took 13 s, a zero-width bootstrap
    assert "1.50 / 1.3 (+0.20) |" in att  # CT has no interval
    assert "The paper's value lies within our 95 % interval in" in text
    assert "| 10 |" in att
    assert "| 25.0 % |" in row_of(text, "Att-CQL-LDM")  # fallback share: 5 of 20 decisions per episode
    assert row_of(text, "Att-CQL-ESM").endswith(f"| {NOT_RUN} |")
    assert "— / 0.85" in row_of(text, "Att-CQL-ESM")
    assert "ours 0.200 → 0.100 (50.0 % fewer collisions); paper 0.18 → 0.05 (72.2 % fewer collisions)" in text
    assert "-22.2 percentage points" in text
    assert "ours 15.00 s vs 18.00 s, Att-CQL-LDM is faster by 3.00 s (as in the paper)" in text
    numbers = json.loads((built / "numbers.json").read_text())
    assert numbers["table1_cr_reduction"]["ours"] == pytest.approx(0.5)
    assert numbers["table1_cr_reduction"]["paper"] == pytest.approx(0.13 / 0.18)


def test_missing_cells_and_tables(built: Path):
    text = (built / "README.md").read_text()
    table2 = section(text, "table-ii")
    for row in paper.TABLE_II:
        assert row_of(table2, row.label).endswith(f"| {NOT_RUN} |")
    assert "not computable" in table2
    fig3 = section(text, "fig-3")
    assert row_of(fig3, "street | 8 | Force").endswith(f"| {NOT_RUN} |")
    assert "ours LDM 0.40 s quicker (paper: 0.55 s quicker; difference -0.15 s)" in fig3
    cells = section(text, "cells")
    assert f"11 of {len(paper_cells())} cells run." in cells
    assert '"method": "force_static6"' in cells and "rollout_s" not in cells  # per-cell configs, no timings
    assert ".force_circle8" not in text  # an evaluation's staging directory is not a result


def test_tradeoff_best_rt_below_two_percent(built: Path):
    text = (built / "README.md").read_text()
    fig4 = section(text, "fig-4")
    assert "Best RT at CR < 2 %: LDM 16.50 s at CR 0.000 (k=-1.5); ensemble 17.50 s at CR 0.000 (q0.90 / 0.031)" in fig4
    assert "agrees with the paper" in fig4
    assert "q0.75" in fig4 and NOT_RUN in row_of(fig4, "ESM-NE (quantile / threshold) | q0.75")
    numbers = json.loads((built / "numbers.json").read_text())["tradeoff_best_rt_below_cr"]
    assert numbers["4"]["ldm"]["rt"] == pytest.approx(16.5)
    assert numbers["4"]["esm"]["rt"] == pytest.approx(17.5)
    assert numbers["4"]["verdict"] == "ldm"
    assert numbers["6"]["ldm"]["rt"] == pytest.approx(19.0) and numbers["6"]["esm"] is None
    # the paper's claims compare the two detectors: no verdict while one of the sweeps has no cell run
    assert numbers["6"]["verdict"] == "not run" and numbers["8"]["verdict"] == "not run"
    fig5 = section(text, "fig-5")
    assert "Force-based at 6 humans: ours —; paper CR 0.02, RT 19.93 s." in fig5
    # the summary tells a sweep that was not run from one none of whose points is below 2 %
    summary = section(text, "summary")
    assert "6 humans — best RT at CR < 2 %: LDM 19.00 s at CR 0.000 (k=-1.0), ensemble not run." in summary
    assert "8 humans — best RT at CR < 2 %: LDM not run, ensemble not run." in summary
    assert (
        "Best RT at CR < 2 %: LDM 19.00 s at CR 0.000 (k=-1.0); ensemble not run — a detector's sweep was not run: "
        "the claim cannot be tested." in fig5
    )
    assert "Lowest CR reached: LDM not run; ensemble not run." in fig5
    assert "- default LDM filter vs ESM-NE at equal CR: not computable (default LDM filter not run)." in fig4
    assert "- Default LDM filter vs Force: not computable (Default LDM filter not run)." in fig4
    assert "default LDM gate vs ESM-NE at equal CR: not computable (default LDM gate and ESM-NE not run)." in fig5


def test_table_iii_picks_the_collision_the_ldm_avoids(built: Path):
    text = section((built / "README.md").read_text(), "table-iii")
    assert "Episode seed **104**" in text
    assert "ends in **success**" in text
    assert json.loads((built / "numbers.json").read_text())["table3"]["seed"] == 104


def test_provenance_and_discussion(built: Path):
    text = (built / "README.md").read_text()
    prov = section(text, "provenance")
    assert "crowdlens generate --episodes 500\ncrowdlens train cql --encoder sarl" in prov
    assert "3612.5 s (1:00:12)" in prov  # total of the stages
    assert "a" * 64 in prov and "d" * 64 in prov
    assert "<details>" in prov and '"episodes": 10' in prov
    assert "The causes are *these*." in section(text, "discussion")


def test_report_is_reproducible_and_replaces_a_previous_report(run_dir: Path, built: Path, tmp_path: Path):
    again = tmp_path / "again"
    build_report(run_dir, again, cells=paper_cells(), discussion="The causes are *these*.")
    for path in sorted(built.iterdir()):
        assert (again / path.name).read_bytes() == path.read_bytes(), path.name
    build_report(run_dir, again, cells=paper_cells())  # replaces the previous report
    assert "Not written yet" in (again / "README.md").read_text()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "data.txt").write_text("keep me")
    with pytest.raises(CrowdlensError):
        build_report(run_dir, foreign)
    assert (foreign / "data.txt").read_text() == "keep me"


def test_without_a_layout_the_found_cells_are_used(run_dir: Path, tmp_path: Path):
    text = build_report(run_dir, tmp_path / "found").read_text()
    assert "0.700 [0.397, 0.892] / 0.78 (-0.080, within)" in row_of(section(text, "table-i"), "Att-CQL")
    assert row_of(section(text, "table-i"), "Att-CQL-ESM").endswith(f"| {NOT_RUN} |")
    assert "q0.90 / 0.031" in section(text, "fig-4")  # quantile recovered from reproduce.json
    assert "Episode seed **104**" in text


def test_an_empty_run_directory_still_gives_a_report(tmp_path: Path):
    run = tmp_path / "empty"
    run.mkdir()
    out = tmp_path / "report"
    text = build_report(run, out, cells=paper_cells()).read_text()
    assert not list(out.glob("*.png"))
    assert text.count(NOT_RUN) >= len(paper.TABLE_I) + len(paper.TABLE_II) + 27
    assert "No Fig. 3 cell was run" in text
    assert "figure not drawn" in section(text, "fig-4") and "figure not drawn" in section(text, "fig-5")
    assert "not run: no collided episode" in section(text, "table-iii")
    assert "No readable reproduce.json (missing)" in text
    assert f"0 of {len(paper_cells())} cells run." in text


@pytest.mark.parametrize("ledger", ['{"config_hash": "ab', "[1, 2]"])
def test_a_ledger_that_is_no_json_object_is_reported_as_unreadable(tmp_path: Path, ledger: str):
    from crowdlens.experiments.pipeline import run_cells

    cell = CELLS["sarl-cql_circle6"]
    write_cell(tmp_path, cell.name, episodes_frame(cell, outcomes(10), 10.0))
    (tmp_path / "reproduce.json").write_text(ledger)  # cut short, or not a ledger at all
    assert run_cells(tmp_path) is None
    text = build_report(tmp_path, tmp_path / "report").read_text()
    assert "No readable reproduce.json (not a crowdlens run ledger)" in text


def test_training_seeds_are_averaged_with_their_spread(tmp_path: Path):
    from crowdlens.report.load import load_run, results_by_cell
    from crowdlens.report.provenance import cells_section, environment_section

    cell = CELLS["sarl-cql_circle6"]
    # Seed 0: SR 0.6, CR 0.4; seed 1: SR 1.0, CR 0.0; seed 2: SR 0.8, CR 0.2 → means 0.8 / 0.2, std 0.2.
    for seed, successes, collided in ((0, 6, (100, 101, 102, 103)), (1, 10, ()), (2, 8, (100, 101))):
        write_cell(tmp_path, f"{cell.name}_s{seed}", episodes_frame(cell, outcomes(successes, 0, collided), 10.0 + seed))
    data = load_run(tmp_path)
    m = results_by_cell(data.summary, data.per_seed)[cell.name]
    assert m.seeds == 3 and m.episodes == 30
    assert m.sr == pytest.approx(0.8) and m.cr == pytest.approx(0.2) and m.rt == pytest.approx(11.0)
    assert m.std("sr") == pytest.approx(0.2) and m.std("cr") == pytest.approx(0.2) and m.std("rt") == pytest.approx(1.0)
    assert m.sr_ci is not None and m.sr_ci[0] < 0.8 < m.sr_ci[1]  # the interval pools all 30 episodes
    row = row_of(cells_section([cell], {cell.name: m}, data.manifests), f"`{cell.name}`")
    assert "| 30 | 3 |" in row and row.count("`hash-") == 3
    env = {"git_commit": "c" * 40, "git_dirty": False, "cpu": "Test CPU", "cpu_count": 2, "torch_threads": 2, "training_threads": 1}
    text = environment_section({**env, "versions": {"torch": "2.13.0+cpu"}})
    assert f"`{'c' * 40}` (clean)" in text and "Test CPU (2 cores)" in text and "`2.13.0+cpu`" in text
    assert "not recorded" in environment_section(None)


def test_pick_table3_seed_is_deterministic():
    cql = {3: "collision", 1: "collision", 2: "success", 5: "collision"}
    assert table3.pick_table3_seed(cql, {1: "collision", 3: "success", 5: "success"}, {1, 2, 3, 5}).seed == 3
    assert table3.pick_table3_seed(cql, {1: "collision"}, {1, 3}).seed == 1  # no LDM success: the smallest
    assert table3.pick_table3_seed(cql, {}, {2}) is None


def test_best_rt_below():
    def point(cr: float, rt: float | None, label: str) -> tradeoff.SweepPoint:
        m = Metrics(episodes=100, sr=1 - cr, tr=0.0, cr=cr, rt=rt, ct=1.0, fallback=0.1)
        return tradeoff.SweepPoint("ldm", label, 0.0, label, m)

    points = [point(0.03, 12.0, "a"), point(0.01, 15.0, "b"), point(0.0, 14.0, "c"), point(0.0, None, "d")]
    assert tradeoff.best_rt_below(points, 0.02).label == "c"
    assert tradeoff.best_rt_below(points[:1], 0.02) is None
    assert tradeoff.lowest_cr(points).label == "c"
    # a verdict once both sweeps ran; "not run" (not "none") for a sweep with no cell run
    not_run = tradeoff.SweepPoint("esm", "q0.90", 0.9, "esm_q0.90", None)
    below = tradeoff.SweepPoint(
        "esm", "q0.50", 0.5, "esm_q0.50", Metrics(episodes=100, sr=1.0, tr=0.0, cr=0.0, rt=13.0, ct=1.0, fallback=0.1)
    )
    sweeps = {"humans": 4, "ldm": tuple(points), "force": None, "cql": None}
    assert tradeoff.tradeoff_verdict(tradeoff.Tradeoff(esm=(not_run,), **sweeps), 0.02) == "not run"
    assert tradeoff.tradeoff_verdict(tradeoff.Tradeoff(esm=(not_run, below), **sweeps), 0.02) == "esm"
    assert tradeoff.best_rt_below_text([not_run], 0.02) == "not run"
    assert tradeoff.best_rt_below_text(points[:1], 0.02) == "none"
    assert tradeoff.compare_best(None, None) == "neither" and tradeoff.compare_best(points[2], None) == "ldm only"
    assert tradeoff.compare_best(points[2], below) == "esm"
    assert tables.cr_reduction(0.18, 0.05) == pytest.approx(0.7222, abs=1e-4)
    assert tables.cr_reduction(0.0, 0.0) is None
