"""``crowdlens calibrate``: a gated method's threshold chosen on calibration episodes, written to a file.

The rules are in ``crowdlens.eval.calibration``. This shell loads the method's checkpoints,
scores held-out in-distribution states (ORCA demonstrations on calibration seeds, the
dataset's expert) with the method's detector, measures the method at each threshold the rule
asks for on ``episodes`` calibration episodes, and writes ``calibration.json``: the chosen
threshold, every measured point (the calibration curve), the target, the config, the
checkpoints' hashes and the crowdlens version. ``evaluate`` and ``sweep`` read the file
(``--calibration``), check that its checkpoints are the ones given, and name it in their
manifests.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import CalibrateConfig, GenerateConfig, config_hash, from_dict, to_dict
from crowdlens.data.generate import simulate
from crowdlens.errors import CrowdlensError
from crowdlens.eval.calibration import CalibrationPoint, CalibrationTarget, bisect, choose, quantile_threshold
from crowdlens.eval.methods import CheckpointPaths, MethodSpec, Models, load_models, method_from_dict
from crowdlens.eval.records import EvalEpisode
from crowdlens.eval.runner import run_method
from crowdlens.experiments.evaluate import check_seed_overlap
from crowdlens.locks import owned_path
from crowdlens.provenance import atomic_write_bytes, build_manifest, file_sha256
from crowdlens.seeding import episode_seeds
from crowdlens.sim.observe import JointObservation
from crowdlens.sim.policies import make_policy
from crowdlens.train.resources import torch_threads

CALIBRATION_KIND = "calibration"

THRESHOLD_PARAMETER: dict[str, str] = {"cql-ldm": "delta", "cql-ldm-filter": "delta", "cql-esm-ne": "novelty_threshold"}
"""The spec field each calibratable method's threshold lives in."""

STATE_CHUNK = 4096
"""States scored per network call."""


@dataclass(frozen=True, slots=True)
class Calibration:
    """A calibration file's content.

    Attributes:
        method: the method with the chosen threshold set.
        parameter: the spec field of the threshold (``delta``, ``novelty_threshold``).
        threshold: the chosen value.
        reached: whether a measured point meets the target (else the measured end nearest to it
            was taken: the lowest threshold for a CR target, the highest for an RT target).
        target: what was asked.
        points: every measured point, sorted by threshold.
        checkpoints: role → sha256 of the checkpoints it was made with.
        seeds: the episode seeds ``(first, stop)`` it used, its episodes and its
            in-distribution states both: test episodes must lie outside them.
    """

    method: MethodSpec
    parameter: str
    threshold: float
    reached: bool
    target: CalibrationTarget
    points: list[CalibrationPoint]
    checkpoints: dict[str, str]
    seeds: tuple[int, int]


def point_of(threshold: float, episodes: Sequence[EvalEpisode]) -> CalibrationPoint:
    """SR, CR, RT (mean time of the successes, s; NaN without one) and the fallback share of a run."""
    outcomes = [ep.record.outcome for ep in episodes]
    times = [ep.record.nav_time for ep in episodes if ep.record.outcome == "success"]
    steps = sum(ep.record.length for ep in episodes)
    return CalibrationPoint(
        threshold=threshold,
        sr=outcomes.count("success") / len(outcomes),
        cr=outcomes.count("collision") / len(outcomes),
        rt=float(np.mean(times)) if times else math.nan,
        fallback_share=sum(ep.fallback_steps for ep in episodes) / max(steps, 1),
    )


def in_distribution_scores(method: MethodSpec, models: Models, cfg: CalibrateConfig) -> NDArray[np.float64]:
    """The detector's score (G(h, π(h)) or the ensemble novelty) on the states of held-out ORCA demonstrations."""
    from crowdlens.eval.controllers import LDMGate, LearnedController  # torch: not for the CLI's calibration-file reads

    records = simulate(GenerateConfig(sim=cfg.sim), episode_seeds(cfg.seed, cfg.state_episodes))
    robot = np.concatenate([r.robot[:-1] for r in records])
    humans = np.concatenate([r.humans[:-1] for r in records])
    if THRESHOLD_PARAMETER[method.name] == "delta":
        assert models.policy is not None and models.ldm is not None
        # δ = +∞: the gate never fires, the trace holds G of the policy's proposal.
        never = LDMGate(network=models.ldm.net, delta=math.inf)
        scorer = LearnedController(policies=[models.policy.net], fallback=make_policy("force", cfg.sim), gate=never)
        key = "ldm_value"
    else:
        assert models.ensemble is not None
        scorer = LearnedController(policies=list(models.ensemble.members))
        key = "novelty"
    scores = []
    for first in range(0, robot.shape[0], STATE_CHUNK):
        part = slice(first, first + STATE_CHUNK)
        obs = JointObservation(robot=robot[part], humans=humans[part], human_mask=np.ones(humans[part].shape[:2], dtype=bool))
        scores.append(scorer(obs).trace[key])
    return np.concatenate(scores)


def with_threshold(method: MethodSpec, parameter: str, value: float) -> MethodSpec:
    """``method`` with its threshold field set to ``value``."""
    return method_from_dict({**method.to_dict(), parameter: value})


def calibrate(
    method: MethodSpec,
    paths: CheckpointPaths,
    target: CalibrationTarget,
    cfg: CalibrateConfig,
    out: str | Path,
    *,
    on_point: Callable[[CalibrationPoint], None] | None = None,
) -> Calibration:
    """Choose the threshold of ``method`` for ``target`` and write the calibration file ``out`` atomically.

    Raises:
        CrowdlensError: a method without a threshold, unfit checkpoints, calibration seeds that
            overlap the training data, an ``out`` that exists, or another run writing it.
    """
    parameter = THRESHOLD_PARAMETER.get(method.name)
    if parameter is None:
        raise CrowdlensError(f"method {method.name} has no threshold to calibrate; choose one of {', '.join(THRESHOLD_PARAMETER)}")
    out = Path(out)
    with owned_path(out):  # held from the check to the rename: no other calibration replaces the file in between
        if os.path.lexists(out):
            raise CrowdlensError(f"{out} already exists; choose another --out or remove it")
        models = load_models(method, paths)
        first, stop = calibration_seeds(cfg)
        check_seed_overlap(first, stop - first, models.checkpoints)
        seeds = episode_seeds(cfg.seed, cfg.episodes)

        def measure(threshold: float) -> CalibrationPoint:
            spec = with_threshold(method, parameter, threshold)
            controller = spec.controller(models, cfg.sim)
            episodes = run_method(cfg.sim, spec.name, controller, seeds, batch_size=cfg.batch_size, ct_samples=0).episodes
            point = point_of(threshold, episodes)
            if on_point is not None:
                on_point(point)
            return point

        with torch_threads(cfg.threads):
            scores = in_distribution_scores(method, models, cfg)
            if target.kind == "fallback_share":
                chosen_value = quantile_threshold(scores, target.value)
                points = [measure(chosen_value)]
                chosen: CalibrationPoint | None = points[0]
            else:
                # Bisect on the quantile u of the in-distribution scores, from u = 0 (fires on every
                # ordinary state) to u = 1 (on none): the scores' range has long sparse tails, and
                # equal steps in u put the measurements where the decisions are.
                def measure_quantile(u: float) -> CalibrationPoint:
                    return measure(float(np.quantile(scores, u)))

                points = bisect(measure_quantile, 0.0, 1.0, target, iterations=cfg.iterations)
                chosen = choose(points, target)
        reached = chosen is not None
        if chosen is None:  # out of reach: the end nearest the target (CR: the safest setting; RT: the fastest)
            chosen = min(points, key=lambda p: p.threshold) if target.kind == "cr" else max(points, key=lambda p: p.threshold)
        spec = with_threshold(method, parameter, chosen.threshold)
        # load_models hashed every checkpoint it read: reuse those hashes rather than reading the files again.
        checkpoints: dict[str, str] = {role: getattr(models, role).checkpoint.sha256 for role in spec.needs}
        result = Calibration(
            method=spec,
            parameter=parameter,
            threshold=chosen.threshold,
            reached=reached,
            target=target,
            points=sorted(points, key=lambda p: p.threshold),
            checkpoints=checkpoints,
            seeds=(first, stop),
        )
        write_calibration(result, cfg, scores, out)
        return result


def calibration_seeds(cfg: CalibrateConfig) -> tuple[int, int]:
    """The episode seeds ``(first, stop)`` a calibration uses: its episodes and its state episodes start at one seed."""
    return cfg.seed, cfg.seed + max(cfg.episodes, cfg.state_episodes)


def write_calibration(result: Calibration, cfg: CalibrateConfig, scores: NDArray[np.float64], out: Path) -> None:
    """``calibration.json``: the choice, the curve and the provenance (atomic)."""
    identity = {"method": result.method.to_dict(), "target": to_dict(result.target), "calibrate": to_dict(cfg)}
    manifest = build_manifest(
        kind=CALIBRATION_KIND,
        config=identity,
        config_hash=config_hash(identity),
        seed=cfg.seed,
        inputs={f"{role}.safetensors": sha for role, sha in result.checkpoints.items()},
        extra={
            "parameter": result.parameter,
            "threshold": result.threshold,
            "reached": result.reached,
            "checkpoints": result.checkpoints,
            "points": [to_dict(p) for p in result.points],
            "in_distribution_scores": {
                "states": int(scores.size),
                "quantiles": {f"{q:.2f}": float(np.quantile(scores, q)) for q in (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)},
            },
        },
    )
    atomic_write_bytes(out, (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=True) + "\n").encode())


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration file.

    Raises:
        CrowdlensError: not a readable crowdlens calibration file.
    """
    path = Path(path)
    try:
        data: dict[str, Any] = json.loads(path.read_text())
        if not isinstance(data, dict) or data.get("kind") != CALIBRATION_KIND:
            raise CrowdlensError(f"{path} is not a crowdlens calibration file (run crowdlens calibrate)")
        config = data["config"]
        made_with = from_dict(CalibrateConfig, config["calibrate"])
        return Calibration(
            method=method_from_dict(config["method"]),
            parameter=str(data["parameter"]),
            threshold=float(data["threshold"]),
            reached=bool(data["reached"]),
            target=from_dict(CalibrationTarget, config["target"]),
            points=[from_dict(CalibrationPoint, p) for p in data["points"]],
            checkpoints={str(k): str(v) for k, v in data["checkpoints"].items()},
            seeds=calibration_seeds(made_with),
        )
    except CrowdlensError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CrowdlensError(f"cannot read the calibration file {path}: {exc}") from None


def apply_calibration(calibration: Calibration, method_name: str, paths: CheckpointPaths) -> MethodSpec:
    """The calibrated spec, after checking that it is for ``method_name`` and the given checkpoints.

    Raises:
        CrowdlensError: another method, or checkpoints other than those it was made with.
    """
    if calibration.method.name != method_name:
        raise CrowdlensError(f"the calibration is for {calibration.method.name}, not {method_name}")
    for role, sha in calibration.checkpoints.items():
        given = getattr(paths, role)
        if given is None or file_sha256(given) != sha:
            raise CrowdlensError(f"the calibration was made with another --{role} checkpoint; calibrate again for {given}")
    return calibration.method
