"""The report's provenance: version, commands, stage times, dataset and model hashes, configs, cells."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from crowdlens import __version__
from crowdlens.protocol.cells import Cell
from crowdlens.report.load import Metrics
from crowdlens.report.markdown import DASH, NOT_RUN, json_block, md_table, scalar, seconds


def provenance_section(reproduce: Mapping[str, Any] | None, error: str | None = None) -> str:
    """Version, commands, stage times, dataset and model hashes, thresholds and configs."""
    if reproduce is None:
        return f"_No readable reproduce.json ({error or 'missing'}): commands, configs and timings unknown._"
    parts = [f"crowdlens version of the run: `{reproduce.get('crowdlens_version', DASH)}`; of this report: `{__version__}`."]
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
    thresholds = reproduce.get("novelty_thresholds")
    if isinstance(thresholds, Mapping) and thresholds:
        rows = [[str(q), f"{float(v):.4g}"] for q, v in sorted(thresholds.items(), key=lambda kv: float(kv[0]))]
        parts.append(
            "### ESM-NE thresholds\n\nQuantiles of the ensemble's novelty on the training states and the absolute thresholds they give.\n\n"
            + md_table(["quantile", "threshold"], rows, numeric=[True, True])
        )
    config = reproduce.get("config")
    parts.append("### Configuration\n\n<details><summary>reproduce config (JSON)</summary>\n\n" + json_block(config) + "\n\n</details>")
    return "\n\n".join(parts)


def cells_section(cells: Sequence[Cell], results: Mapping[str, Metrics], manifests: Mapping[str, Mapping[str, Any]]) -> str:
    """Every expected cell with its status, plus evaluated directories the layout does not name."""
    expected = {c.name for c in cells}
    rows = []
    for cell in cells:
        m = results.get(cell.name)
        manifest = manifests.get(cell.name, {})
        rows.append([f"`{cell.name}`", NOT_RUN if m is None else str(m.episodes), f"`{manifest.get('config_hash', DASH)}`"])
    extra = sorted(set(results) - expected)
    for name in extra:
        rows.append([f"`{name}` (not in the layout)", str(results[name].episodes), f"`{manifests.get(name, {}).get('config_hash', DASH)}`"])
    ran = sum(c.name in results for c in cells)
    head = f"{ran} of {len(cells)} cells run" + (f"; {len(extra)} further evaluated directories." if extra else ".")
    if not rows:
        return head
    text = head + "\n\n" + md_table(["cell", "episodes", "config hash"], rows, numeric=[False, True, False])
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
