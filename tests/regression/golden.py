"""Golden values of a tiny end-to-end run: dataset, five trainings, seven evaluations.

``tests/regression/test_golden.py`` recomputes them and compares with
``golden/tiny_pipeline.json``: the dataset's content hash exactly, every checkpoint tensor (sum,
absolute sum, first and last value) and every episode's metrics within float tolerance. They
were first recorded before the issue-9 refactor, so the refactor is shown to change no result.
Re-record only when a change of behaviour is intended, with a line in CHANGELOG.md::

    python tests/regression/golden.py --update
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import polars as pl
import torch

from crowdlens.config import CQLConfig, EvalConfig, FlowConfig, GenerateConfig, LDMConfig
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import load_dataset
from crowdlens.eval.methods import CQL, CQLESM, CQLESMNE, CQLLDM, CheckpointPaths, Force, MethodSpec, Orca
from crowdlens.experiments.evaluate import evaluate
from crowdlens.train.checkpoint import read_checkpoint
from crowdlens.train.cql import train_ensemble, train_policy
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm

GOLDEN = Path(__file__).parent / "golden" / "tiny_pipeline.json"
CQL_CFG = dataclasses.replace(CQLConfig(), n_steps=40, log_every=10, checkpoint_every=20, target_update_interval=10, batch_size=32)
FLOW_CFG = dataclasses.replace(FlowConfig(), max_steps=20, eval_every=10, batch_size=64)
LDM_CFG = dataclasses.replace(LDMConfig(), n_steps=40, warm_start_steps=10, log_every=10, checkpoint_every=20, batch_size=32)
EPISODE_COLUMNS = {
    # episodes.parquet column → its key in golden/tiny_pipeline.json. The values were recorded
    # before issue 13 put units in the column names; the JSON keeps the old names.
    "episode_seed": "episode_seed",
    "outcome": "outcome",
    "nav_time_s": "nav_time",
    "path_length_m": "path_length",
    "min_separation_m": "min_separation",
    "discomfort_steps": "discomfort_steps",
    "fallback_steps": "fallback_steps",
    "switches": "switches",
    "steps": "steps",
}


def tensor_stats(path: Path) -> dict[str, list[float]]:
    """Per tensor: sum, sum of |x|, first and last value (float64)."""
    out = {}
    for name, tensor in sorted(read_checkpoint(path).tensors.items()):
        x = tensor.detach().double().flatten()
        out[name] = [float(x.sum()), float(x.abs().sum()), float(x[0]), float(x[-1])]
    return out


def compute(root: Path) -> dict[str, Any]:
    """Generate, train and evaluate the tiny setting under ``root`` (one torch thread); the values."""
    torch.set_num_threads(1)
    gen = dataclasses.replace(GenerateConfig(), episodes=12, viz_topics=False)
    report = generate_dataset(root / "d.mcap", gen)
    data = load_dataset([root / "d.mcap"])
    kw: dict[str, Any] = {"dataset_hashes": data.inputs, "progress": False, "threads": 1}
    sarl = train_policy(data.transitions, CQL_CFG, encoder="sarl", seed=0, out_dir=root / "sarl", **kw)
    gcn = train_policy(data.transitions, CQL_CFG, encoder="gcn", seed=0, out_dir=root / "gcn", **kw)
    ens = train_ensemble(data.transitions, CQL_CFG, encoder="sarl", seed=100, members=2, out_dir=root / "ens", **kw)
    flow = train_flow(sarl.checkpoint, data.transitions, FLOW_CFG, seed=0, out_dir=root / "flow", **kw)
    ldm = train_ldm(sarl.checkpoint, flow.checkpoint, data.transitions, LDM_CFG, seed=0, out_dir=root / "ldm", **kw)
    golden: dict[str, Any] = {
        "dataset": {"content_sha256": report.content_sha256, "transitions": report.transitions, "episodes": report.episodes},
        "checkpoints": {
            name: tensor_stats(result.checkpoint)
            for name, result in [("sarl", sarl), ("gcn", gcn), ("ensemble", ens), ("flow", flow), ("ldm", ldm)]
        },
        "evaluations": {},
    }
    cells: list[tuple[str, MethodSpec, CheckpointPaths]] = [
        ("cql", CQL(), CheckpointPaths(policy=sarl.checkpoint)),
        ("cql-ldm", CQLLDM(k=-0.5), CheckpointPaths(policy=sarl.checkpoint, ldm=ldm.checkpoint)),
        ("cql-esm", CQLESM(), CheckpointPaths(ensemble=ens.checkpoint)),
        ("cql-esm-ne", CQLESMNE(novelty_threshold=0.02), CheckpointPaths(ensemble=ens.checkpoint)),
        ("force", Force(), CheckpointPaths()),
        ("orca", Orca(), CheckpointPaths()),
        ("gcn-cql", CQL(), CheckpointPaths(policy=gcn.checkpoint)),
    ]
    cfg = EvalConfig(sim=gen.sim, episodes=8, seed=100_000, record="none", save_steps=True, ct_samples=1)
    for name, method, paths in cells:
        out = root / "eval" / name
        evaluate(method, cfg, paths, out)
        episodes = (
            pl.read_parquet(out / "episodes.parquet")
            .select(list(EPISODE_COLUMNS))
            .rename(EPISODE_COLUMNS)
            .with_columns(pl.col("outcome").cast(pl.String))
        )
        steps = pl.read_parquet(out / "steps.parquet")
        golden["evaluations"][name] = {
            "episodes": episodes.to_dict(as_series=False),
            "ldm_value_sum": steps["ldm_value_nats"].sum(),
            "novelty_sum": steps["novelty"].sum(),
            "policy_action_sum": int(steps["policy_action"].sum()),
        }
    return golden


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--update", action="store_true", help=f"rewrite {GOLDEN.name}")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        values = compute(Path(tmp))
    text = json.dumps(values, indent=1, sort_keys=True) + "\n"
    if args.update:
        GOLDEN.write_text(text)
        print(f"wrote {GOLDEN}", file=sys.stderr)  # noqa: T201
    else:
        sys.stdout.write(text)


if __name__ == "__main__":
    main()
