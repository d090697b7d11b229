"""Table III: one collision of vanilla Att-CQL, with and without the LDM — trajectories and latent t-SNE."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from numpy.typing import NDArray

from crowdlens.protocol.cells import Cell, table3_cells
from crowdlens.report.load import find_cell, first_seed_dir, read_optional
from crowdlens.viz import plots
from crowdlens.viz.embedding import tsne_map

TABLE3_TRAJ_PNG = "table3_trajectories.png"

TABLE3_TSNE_PNG = "table3_latents.png"


@dataclass(frozen=True, slots=True)
class Table3Choice:
    seed: int
    ldm_outcome: str | None
    candidates: int
    """Collided Att-CQL episodes with data in both cells."""


def pick_table3_seed(cql_outcomes: Mapping[int, str], ldm_outcomes: Mapping[int, str], available: set[int]) -> Table3Choice | None:
    """The smallest seed where Att-CQL collides, preferring one where Att-CQL-LDM succeeds.

    Args:
        cql_outcomes: episode seed → outcome of vanilla Att-CQL.
        ldm_outcomes: episode seed → outcome of Att-CQL-LDM (may be partial).
        available: seeds with recorded material (trajectories or latents) in both cells.
    """
    candidates = sorted(s for s, outcome in cql_outcomes.items() if outcome == "collision" and s in available)
    if not candidates:
        return None
    seed = min(candidates, key=lambda s: (ldm_outcomes.get(s) != "success", s))
    return Table3Choice(seed=seed, ldm_outcome=ldm_outcomes.get(seed), candidates=len(candidates))


def _latent_array(series: pl.Series) -> NDArray[np.float64]:
    if isinstance(series.dtype, pl.Array):
        return np.asarray(series.to_numpy(), dtype=np.float64).reshape(series.len(), -1)
    values = series.to_list()
    return np.asarray(values, dtype=np.float64).reshape(len(values), -1)


def episode_latents(latents: pl.DataFrame | None, seed: int) -> NDArray[np.float64] | None:
    """(T, D) latents of one episode in step order, or None."""
    if latents is None:
        return None
    rows = latents.filter(pl.col("episode_seed") == seed).sort("step")
    return _latent_array(rows["latent"]) if rows.height else None


def episode_paths(trajectories: pl.DataFrame | None, seed: int) -> tuple[plots.AgentPath, NDArray[np.bool_], list[plots.AgentPath]] | None:
    """Robot path, its fallback flags and the humans' paths of one episode, or None.

    Goals: ``goal_x`` / ``goal_y`` columns when present; otherwise each human's last position
    (the robot's goal is set by the caller).
    """
    if trajectories is None:
        return None
    rows = trajectories.filter(pl.col("episode_seed") == seed).sort("agent", "step")
    if rows.height == 0:
        return None
    has_goal = "goal_x" in rows.columns and "goal_y" in rows.columns
    robot: plots.AgentPath | None = None
    fallback = np.zeros(0, dtype=bool)
    humans = []
    for (agent,), group in rows.group_by("agent", maintain_order=True):
        xy = group.select("x_m", "y_m").to_numpy().astype(np.float64)
        goal = group.select("goal_x", "goal_y").row(0) if has_goal else None
        path = plots.AgentPath(xy=xy, radius=float(group["radius_m"][0]), goal=None if goal is None else np.asarray(goal, dtype=np.float64))
        if agent == 0:
            robot = path
            fallback = group["fallback"].to_numpy().astype(bool)
        else:
            humans.append(path if has_goal else plots.AgentPath(xy=xy, radius=path.radius, goal=xy[-1].copy()))
    if robot is None:
        return None
    return robot, fallback, humans


def _outcomes(episodes: pl.DataFrame | None) -> dict[int, str]:
    if episodes is None:
        return {}
    return {int(s): str(o) for s, o in episodes.select("episode_seed", pl.col("outcome").cast(pl.String)).iter_rows()}


def _dt_of(episodes: pl.DataFrame | None, seed: int) -> float | None:
    if episodes is None:
        return None
    row = episodes.filter(pl.col("episode_seed") == seed).select("nav_time_s", "steps")
    if row.height == 0:
        return None
    nav_time, steps = row.row(0)
    return float(nav_time) / int(steps) if steps and nav_time else None


def _seeds(frame: pl.DataFrame | None) -> set[int]:
    return set() if frame is None or "episode_seed" not in frame.columns else {int(s) for s in frame["episode_seed"].unique()}


def table3_section(run: Path, cells: Sequence[Cell], staging: Path, tsne_seed: int) -> tuple[str, dict[str, Any]]:
    """Pick the episode, draw its trajectories and the t-SNE of its latents; the Markdown and numbers."""
    # The paper's Table III: one 4-human circle episode in which vanilla Att-CQL collides, with and
    # without LDM; ours shows the default detector (the paper's LDM at its k is the force policy).
    found = [find_cell(cells, c.key) for c in table3_cells()]
    if found[0] is None or found[1] is None:
        return "_The layout has no Att-CQL / Att-CQL-LDM 4-human circle cells: not drawn._", {}
    cql_cell, ldm_cell = found[0], found[1]
    frames, sources = {}, []
    for cell in (cql_cell, ldm_cell):
        base = first_seed_dir(run / "eval", cell.name)
        sources.append(f"`eval/{base.name}`")
        frames[cell.name] = {name: read_optional(base / f"{name}.parquet") for name in ("episodes", "trajectories", "latents")}
    cql, ldm = frames[cql_cell.name], frames[ldm_cell.name]
    if cql["episodes"] is None:
        return f"_`{cql_cell.name}` not run: no collided episode to show._", {}
    available = (_seeds(cql["trajectories"]) | _seeds(cql["latents"])) & (_seeds(ldm["trajectories"]) | _seeds(ldm["latents"]))
    choice = pick_table3_seed(_outcomes(cql["episodes"]), _outcomes(ldm["episodes"]), available)
    if choice is None:
        return (
            f"_No episode in which Att-CQL collides has recorded trajectories or latents in both `{cql_cell.name}` and "
            f"`{ldm_cell.name}`: not drawn._",
            {},
        )
    seed = choice.seed
    dt = _dt_of(cql["episodes"], seed) or _dt_of(ldm["episodes"], seed)
    parts = [
        f"Episode seed **{seed}**: the smallest of {choice.candidates} seed(s) in which Att-CQL collides and both cells "
        f"recorded the episode, preferring one where Att-CQL-LDM succeeds (here it ends in **{choice.ldm_outcome or 'unknown'}**); "
        f"from {' and '.join(sources)}."
    ]
    # Trajectories: the robot's goal is where a successful run ended (no goal column is stored).
    paths = {name: episode_paths(frames[name]["trajectories"], seed) for name in (cql_cell.name, ldm_cell.name)}
    outcomes = {cql_cell.name: "collision", ldm_cell.name: choice.ldm_outcome}
    goal = None
    for name, p in paths.items():
        if p is not None and outcomes[name] == "success":
            goal = p[0].goal if p[0].goal is not None else p[0].xy[-1].copy()
    panels = []
    titles = {cql_cell.name: "Att-CQL (without LDM)", ldm_cell.name: "Att-CQL-LDM (with LDM)"}
    for name, p in paths.items():
        if p is None:
            continue
        robot, fallback, humans = p
        robot = plots.AgentPath(xy=robot.xy, radius=robot.radius, goal=robot.goal if robot.goal is not None else goal)
        panels.append(
            plots.TrajectoryPanel(
                title=f"{titles[name]}: {outcomes[name] or '?'}", robot=robot, fallback=fallback, humans=tuple(humans), dt=dt
            )
        )
    if panels:
        plots.save_png(plots.trajectories_figure(panels), staging / TABLE3_TRAJ_PNG)
        parts.append(
            f"![Table III trajectories]({TABLE3_TRAJ_PNG})\n\nRobot black, humans in colours, one circle per step "
            f"({'labels: time in s' if dt else 'labels: step'}); grey robot circles: the force-based fallback is in control. "
            "Stars: goals (humans: their last position; robot: where the successful run ended)."
        )
    else:
        parts.append("_No trajectories recorded for this episode: trajectory panel not drawn._")
    # Latents: one t-SNE over the training sample and both episodes.
    train = read_optional(run / "models" / "train_latents.parquet")
    train_x = _latent_array(train["latent"]) if train is not None and train.height and "latent" in train.columns else None
    episodes = {name: episode_latents(frames[name]["latents"], seed) for name in (cql_cell.name, ldm_cell.name)}
    blocks = [(name, x) for name, x in episodes.items() if x is not None and len(x)]
    numbers: dict[str, Any] = {"seed": seed, "ldm_outcome": choice.ldm_outcome, "candidates": choice.candidates}
    dims = {x.shape[1] for _, x in blocks} | ({train_x.shape[1]} if train_x is not None else set())
    if not blocks:
        parts.append("_No latents recorded for this episode: latent panel not drawn._")
    elif len(dims) > 1:
        parts.append(f"_Latent dimensions differ ({sorted(dims)}): latent panel not drawn._")
    else:
        stacked = [train_x] if train_x is not None else []
        stacked += [x for _, x in blocks]
        embedding = tsne_map(np.concatenate(stacked), seed=tsne_seed)
        offset = 0 if train_x is None else len(train_x)
        train_xy = None if train_x is None else embedding[:offset]
        latent_paths = []
        for name, x in blocks:
            xy = embedding[offset : offset + len(x)]
            offset += len(x)
            p = paths.get(name)
            fallback_steps = None if p is None else p[1][: len(x)]
            with_ldm = name == ldm_cell.name
            latent_paths.append(
                plots.LatentPath(
                    label="with LDM" if with_ldm else "without LDM",
                    xy=xy,
                    color=plots.LATENT_COLORS["with" if with_ldm else "without"],
                    fallback=fallback_steps,
                )
            )
        plots.save_png(plots.latent_figure(train_xy, latent_paths, dt=dt), staging / TABLE3_TSNE_PNG)
        numbers["tsne_points"] = int(sum(len(s) for s in stacked))
        train_text = (
            f"{len(train_x)} training latents (green)" if train_x is not None else "no training latents (train_latents.parquet missing)"
        )
        parts.append(
            f"![Table III latents]({TABLE3_TSNE_PNG})\n\nt-SNE (scikit-learn, perplexity 30, seed {tsne_seed}) of {train_text} and the "
            "episode's latent path with LDM (blue) and without (red); grey centres: steps in fallback."
        )
    return "\n\n".join(parts), numbers
