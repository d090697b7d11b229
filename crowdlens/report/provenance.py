"""The report's provenance: version, code and machine, commands, stage times, dataset and model hashes, configs, cells."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from crowdlens import __version__
from crowdlens.protocol.cells import Cell
from crowdlens.report.load import Metrics, manifests_of
from crowdlens.report.markdown import DASH, NOT_RUN, json_block, md_table, scalar, seconds


def provenance_section(reproduce: Mapping[str, Any] | None, error: str | None = None) -> str:
    """Version, commands, stage times, dataset and model hashes, thresholds and configs."""
    if reproduce is None:
        return f"_No readable reproduce.json ({error or 'missing'}): commands, configs and timings unknown._"
    parts = [f"crowdlens version of the run: `{reproduce.get('crowdlens_version', DASH)}`; of this report: `{__version__}`."]
    parts.append(environment_section(reproduce.get("environment")))
    commands = reproduce.get("commands") or []
    parts.append("### Commands\n\n" + ("```sh\n" + "\n".join(str(c) for c in commands) + "\n```" if commands else "_none recorded_"))
    stages = reproduce.get("stages") or []
    if stages:
        rows = [[str(s.get("name", DASH)), seconds(float(s.get("seconds", 0.0))), f"`{s.get('command', '')}`"] for s in stages]
        total = sum(float(s.get("seconds", 0.0)) for s in stages)
        rows.append(["**total**", f"**{seconds(total)}**", ""])
        parts.append("### Time per stage\n\n" + md_table(["stage", "wall time", "command"], rows, numeric=[False, True, False]))
    else:
        parts.append("### Time per stage\n\n_none recorded_")
    dataset = reproduce.get("dataset")
    if isinstance(dataset, Mapping) and dataset:
        rows = [[str(k), f"`{scalar(v)}`"] for k, v in sorted(dataset.items())]
        parts.append("### Dataset\n\n" + md_table(["field", "value"], rows))
    models = reproduce.get("models")
    if isinstance(models, Mapping) and models:
        rows = []
        for name, info in sorted(models.items()):
            info = info if isinstance(info, Mapping) else {}
            wall = info.get("wall_time_s")
            rows.append(
                [str(name), f"`{info.get('path', DASH)}`", f"`{info.get('sha256', DASH)}`", DASH if wall is None else seconds(float(wall))]
            )
        parts.append("### Models\n\n" + md_table(["model", "path", "sha256", "training time"], rows, numeric=[False, False, False, True]))
    by_seed = reproduce.get("novelty_thresholds_by_seed")
    if not isinstance(by_seed, Mapping) or not by_seed:
        by_seed = {"": reproduce.get("novelty_thresholds")}
    by_seed = {seed: t for seed, t in by_seed.items() if isinstance(t, Mapping) and t}
    if by_seed:
        seeds = sorted(by_seed)
        quantiles = sorted({q for t in by_seed.values() for q in t}, key=float)
        rows = [[str(q), *(f"{float(by_seed[s][q]):.4g}" if q in by_seed[s] else DASH for s in seeds)] for q in quantiles]
        head = ["quantile", *(f"threshold {s}".rstrip() for s in seeds)]
        parts.append(
            "### ESM-NE thresholds\n\nQuantiles of each ensemble's novelty on the training states and the absolute thresholds they give"
            " (one column per training seed).\n\n" + md_table(head, rows, numeric=[True] * len(head))
        )
    config = reproduce.get("config")
    parts.append("### Configuration\n\n<details><summary>reproduce config (JSON)</summary>\n\n" + json_block(config) + "\n\n</details>")
    return "\n\n".join(parts)


def environment_section(environment: Any) -> str:
    """The code and machine a run was made with: git commit, CPU, torch threads, library versions."""
    if not isinstance(environment, Mapping):
        return "### Environment\n\n_not recorded (a run made before crowdlens recorded it)_"
    commit = environment.get("git_commit")
    dirty = environment.get("git_dirty")
    code = (
        DASH
        if commit is None
        else f"`{commit}`" + (" (with uncommitted changes to tracked files)" if dirty else " (clean)" if dirty is False else "")
    )
    rows = [
        ["git commit", code],
        ["CPU", f"{environment.get('cpu', DASH)} ({environment.get('cpu_count', DASH)} cores)"],
        ["torch threads per training", scalar(environment.get("training_threads", DASH))],
        ["torch threads of the driver (evaluation, report)", scalar(environment.get("torch_threads", DASH))],
    ]
    versions = environment.get("versions")
    if isinstance(versions, Mapping):
        rows += [[str(name), f"`{version}`" if version else DASH] for name, version in versions.items()]
    return "### Environment\n\n" + md_table(["", "value"], rows)


def cells_section(cells: Sequence[Cell], results: Mapping[str, Metrics], manifests: Mapping[str, Mapping[str, Any]]) -> str:
    """Every expected cell with its status, plus evaluated directories the layout does not name."""
    expected = {c.name for c in cells}
    rows = []
    for cell in cells:
        m = results.get(cell.name)
        hashes = ", ".join(f"`{manifest.get('config_hash', DASH)}`" for manifest in manifests_of(manifests, cell.name)) or DASH
        rows.append([f"`{cell.name}`", NOT_RUN if m is None else str(m.episodes), NOT_RUN if m is None else str(m.seeds), hashes])
    extra = sorted(set(results) - expected)
    for name in extra:
        hashes = ", ".join(f"`{manifest.get('config_hash', DASH)}`" for manifest in manifests_of(manifests, name)) or DASH
        rows.append([f"`{name}` (not in the layout)", str(results[name].episodes), str(results[name].seeds), hashes])
    ran = sum(c.name in results for c in cells)
    head = f"{ran} of {len(cells)} cells run" + (f"; {len(extra)} further evaluated directories." if extra else ".")
    if not rows:
        return head
    text = (
        head + "\n\n" + md_table(["cell", "episodes", "training seeds", "config hash (per seed)"], rows, numeric=[False, True, True, False])
    )
    # Only the reproducible parts of each manifest: no timings, no creation times.
    kept = {
        name: {key: manifest[key] for key in ("config_hash", "config", "inputs") if key in manifest}
        for name, manifest in sorted(manifests.items())
    }
    if kept:
        text += (
            "\n\n<details><summary>evaluation configs and model inputs per cell (JSON)</summary>\n\n" + json_block(kept) + "\n\n</details>"
        )
    return text
