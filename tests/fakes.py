"""Small fakes and shortcuts for tests: a dataset built without the simulator, tiny configs and models."""

from __future__ import annotations

import contextlib
import functools
import resource
import signal
import subprocess
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from crowdlens import cli
from crowdlens.config import CQLConfig, FlowConfig, GenerateConfig, LDMConfig, SimConfig, override
from crowdlens.data.transitions import TransitionArrays
from crowdlens.seeding import named_rng
from crowdlens.sim.actions import action_velocities, quantize_velocities
from crowdlens.sim.policies import make_policy
from crowdlens.sim.rollout import EpisodeRecord, policy_controller, run_episodes
from crowdlens.train.cql import train_ensemble, train_policy
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm

TINY_CQL = CQLConfig(
    n_steps=20, batch_size=16, log_every=10, checkpoint_every=20, target_update_interval=10, head_dims=(16,),
    sarl_mlp1_dims=(16, 8), sarl_mlp2_dims=(8, 4), sarl_attention_dims=(8,),
)  # fmt: skip
TINY_FLOW = FlowConfig(num_layers=1, hidden_features=8, context_dim=2, batch_size=32, max_steps=10, eval_every=10)
TINY_LDM = LDMConfig(hidden_dims=(8,), batch_size=16, warm_start_steps=10, n_steps=10, log_every=10, checkpoint_every=20)


def generate_cfg(
    *, scenario: str | None = None, n_humans: int | None = None, human_action_quantization: bool | None = None, **fields: Any
) -> GenerateConfig:
    """A GenerateConfig with simulator and generation fields overridden (None keeps a default)."""
    sim = {"sim.scenario": scenario, "sim.n_humans": n_humans, "sim.human_action_quantization": human_action_quantization}
    return override(GenerateConfig(), {**sim, **fields})


def outcome_rates(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """success / collision / timeout rates and the mean navigation time of successes (s), computed by hand."""
    outcomes = [r.outcome for r in records]
    times = [r.nav_time for r in records if r.outcome == "success"]
    rates = {f"{o}_rate": outcomes.count(o) / len(records) for o in ("success", "collision", "timeout")}
    return {**rates, "nav_time": float(np.mean(times)) if times else float("nan")}


def rule_episodes(cfg: SimConfig, policy: str, seeds: Sequence[int], *, quantize: bool = False) -> list[EpisodeRecord]:
    """Episodes of a rule-based robot (``orca`` or ``force``), optionally executing quantized actions."""
    return run_episodes(cfg, policy_controller(make_policy(policy, cfg), quantize=quantize), seeds)


STREAM_SYNTHETIC = "synthetic_data"


def synthetic_transitions(
    n_episodes: int,
    *,
    n_humans: int = 4,
    seed: int = 0,
    dt: float = 0.25,
    max_steps: int = 100,
    radius: float = 4.0,
) -> TransitionArrays:
    """A circle-crossing-like dataset for tests and benchmarks (no simulator, no ORCA).

    The robot starts on a circle of ``radius`` and heads for the opposite point with the
    quantized goal direction plus noise (so the data covers a few actions per state); humans
    cross the circle at constant noisy velocity without reacting. Episodes end at the goal
    (reward 1, terminal), in a collision (−0.25, terminal) or after ``max_steps`` (timeout).
    The data is only shaped like CrowdNav's: use the simulator's rollouts for experiments.
    """
    rng = named_rng(seed, STREAM_SYNTHETIC)
    e = n_episodes
    angle = rng.uniform(0, 2 * np.pi, size=e)
    r_pos = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    r_goal = -r_pos
    h_angle = rng.uniform(0, 2 * np.pi, size=(e, n_humans))
    h_pos = np.stack([radius * np.cos(h_angle), radius * np.sin(h_angle)], -1) + rng.normal(0, 0.3, (e, n_humans, 2))
    h_speed = rng.uniform(0.5, 1.5, size=(e, n_humans, 1))
    h_target = radius * np.stack([np.cos(h_angle + np.pi), np.sin(h_angle + np.pi)], -1)
    h_target = h_target + rng.normal(0, 1.5, h_target.shape)
    h_dir = h_target - h_pos
    h_vel = h_dir / np.linalg.norm(h_dir, axis=-1, keepdims=True) * h_speed
    r_speed = rng.uniform(0.5, 1.0, size=(e, 1))
    r_vel = np.zeros((e, 2))
    alive = np.ones(e, dtype=bool)
    rows: dict[str, list[NDArray[np.generic]]] = {
        k: [] for k in ("robot", "humans", "action", "reward", "next_robot", "next_humans", "terminal", "timeout", "episode", "step")
    }

    def robot_state(pos: NDArray[np.float64], vel: NDArray[np.float64], goal: NDArray[np.float64]) -> NDArray[np.float64]:
        n = pos.shape[0]
        return np.concatenate([pos, vel, np.full((n, 1), 0.3), goal, np.ones((n, 1)), np.zeros((n, 1))], axis=-1)

    for t in range(max_steps):
        alive_idx = np.flatnonzero(alive)
        if alive_idx.size == 0:
            break
        pos, vel = r_pos[alive_idx], r_vel[alive_idx]
        to_goal = r_goal[alive_idx] - pos
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        hp, hv = h_pos[alive_idx], h_vel[alive_idx]
        desired = to_goal / np.maximum(dist, 1e-9) * np.minimum(r_speed[alive_idx], dist / dt)
        # A crude expert: repulsion from humans closer than 2 m, then action noise.
        away = pos[:, None, :] - hp  # (E, H, 2)
        d_h = np.linalg.norm(away, axis=-1, keepdims=True)
        desired = desired + (away / np.maximum(d_h, 1e-6) ** 2 * (d_h < 2.0)).sum(axis=1)
        desired = desired + rng.normal(0, 0.2, desired.shape)
        action = quantize_velocities(desired, 1.0)
        new_vel = action_velocities(action, 1.0)
        new_pos = pos + new_vel * dt
        new_hv = hv + rng.normal(0, 0.05, hv.shape)
        new_hp = hp + new_hv * dt
        reached = np.linalg.norm(r_goal[alive_idx] - new_pos, axis=-1) < 0.3
        collided = (np.linalg.norm(new_hp - new_pos[:, None, :], axis=-1) < 0.6).any(axis=-1) & ~reached
        timeout = ~(reached | collided) & (t == max_steps - 1)
        robot_now = robot_state(pos, vel, r_goal[alive_idx])
        humans_now = np.concatenate([hp, hv, np.full(hp.shape[:-1] + (1,), 0.3)], axis=-1)
        rows["robot"].append(robot_now)
        rows["humans"].append(humans_now)
        rows["action"].append(action)
        rows["reward"].append(np.where(reached, 1.0, np.where(collided, -0.25, 0.0)))
        rows["next_robot"].append(robot_state(new_pos, new_vel, r_goal[alive_idx]))
        rows["next_humans"].append(np.concatenate([new_hp, new_hv, np.full(hp.shape[:-1] + (1,), 0.3)], axis=-1))
        rows["terminal"].append(reached | collided)
        rows["timeout"].append(timeout)
        rows["episode"].append(alive_idx.astype(np.int64))
        rows["step"].append(np.full(alive_idx.size, t, dtype=np.int64))
        r_pos[alive_idx], r_vel[alive_idx] = new_pos, new_vel
        h_pos[alive_idx], h_vel[alive_idx] = new_hp, new_hv
        alive[alive_idx[reached | collided]] = False

    cat = {k: np.concatenate(v, axis=0) for k, v in rows.items()}
    order = np.lexsort((cat["step"], cat["episode"]))
    cat = {k: v[order] for k, v in cat.items()}
    m = order.size
    mask = np.ones((m, n_humans), dtype=bool)
    return TransitionArrays(
        robot=cat["robot"].astype(np.float32),
        humans=cat["humans"].astype(np.float32),
        human_mask=mask,
        action=cat["action"].astype(np.int64),
        reward=cat["reward"].astype(np.float32),
        next_robot=cat["next_robot"].astype(np.float32),
        next_humans=cat["next_humans"].astype(np.float32),
        next_human_mask=mask.copy(),
        terminal=cat["terminal"].astype(bool),
        timeout=cat["timeout"].astype(bool),
        episode=cat["episode"].astype(np.int64),
        step=cat["step"].astype(np.int64),
        dt=dt,
    )


@dataclass(frozen=True)
class TinyModels:
    """Checkpoints of a tiny SARL policy, its flow and LDM, and a 2-member ensemble (None if not trained)."""

    policy: Path
    flow: Path
    ldm: Path
    ensemble: Path | None


def train_tiny_models(root: Path, data: TransitionArrays, *, ensemble_seed: int | None = None) -> TinyModels:
    """The tiny configs trained in a few seconds on one thread: a shape-correct model of every kind, not a good one."""
    kw: dict[str, Any] = {"dataset_hashes": {"d": "0" * 64}, "progress": False, "threads": 1}
    policy = train_policy(data, TINY_CQL, encoder="sarl", seed=0, out_dir=root / "policy", **kw).checkpoint
    flow = train_flow(policy, data, TINY_FLOW, seed=0, out_dir=root / "flow", **kw).checkpoint
    ldm = train_ldm(policy, flow, data, TINY_LDM, seed=0, out_dir=root / "ldm", **kw).checkpoint
    ensemble = None
    if ensemble_seed is not None:
        ensemble = train_ensemble(data, TINY_CQL, encoder="sarl", seed=ensemble_seed, members=2, out_dir=root / "ensemble", **kw)
    return TinyModels(policy, flow, ldm, None if ensemble is None else ensemble.checkpoint)


def console(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, list[str], str]:
    """``crowdlens ARGS`` through the console entry point in this process: exit code, non-blank stderr lines, stdout.

    Unlike Typer's CliRunner this goes through ``cli.main``, which turns usage and user errors into one line.
    """
    monkeypatch.setattr(sys, "argv", ["crowdlens", *args])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:
        cli.main()
    code = exited.value.code
    captured = capsys.readouterr()
    return code if isinstance(code, int) else 0, [line for line in captured.err.splitlines() if line.strip()], captured.out


@contextlib.contextmanager
def file_size_limit(limit_bytes: int) -> Iterator[None]:
    """In this process, make every write past ``limit_bytes`` of a file fail (EFBIG), as a full disk's do (ENOSPC).

    A real failed write, without a small file system to mount: ``RLIMIT_FSIZE``, with the
    SIGXFSZ that would end the process ignored. Both are restored after the block.
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


def cores_probe(out: Path) -> functools.partial[subprocess.CompletedProcess[bytes]]:
    """A picklable task job (local or Ray) whose output lists the cores it may use (a child inherits its thread's affinity)."""
    script = f'sleep 0.5; grep Cpus_allowed_list /proc/self/status | cut -f2 > "{out}.tmp" && mv "{out}.tmp" "{out}"'
    return functools.partial(subprocess.run, ["sh", "-c", script], check=True)


def probed_cores(text: str) -> set[int]:
    """The cores of a ``Cpus_allowed_list`` (``0-2,5``)."""
    cores: set[int] = set()
    for part in text.strip().split(","):
        first, _, last = part.partition("-")
        cores.update(range(int(first), int(last or first) + 1))
    return cores
