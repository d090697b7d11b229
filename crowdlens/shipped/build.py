"""Assemble the shipped directory from trained files: copy them, hash them, write ``manifest.json``.

    python -m crowdlens.shipped.build --dataset D.mcap --dataset-command "crowdlens generate ..." \\
        --file policy=P.safetensors="crowdlens train policy ..." --file ldm=L.safetensors="..." ...

Each ``--file`` is ``role=path=command``; a calibration file's method is read from it. The
total stays within ``MAX_SHIPPED_BYTES``. Checkpoints are checked by loading them as
``evaluate`` would (an LDM against the shipped policy), so a broken set cannot be shipped.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from crowdlens import __version__
from crowdlens.data.loader import read_info
from crowdlens.provenance import atomic_write_bytes, file_sha256
from crowdlens.shipped import MANIFEST, MAX_SHIPPED_BYTES, shipped_dir

ROLE_FILES = {"policy": "policy.safetensors", "ldm": "ldm.safetensors", "ensemble": "ensemble.safetensors"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="the dataset the models were trained on (hashed, not shipped)")
    parser.add_argument("--dataset-command", required=True)
    parser.add_argument("--file", action="append", required=True, help="role=path=command")
    args = parser.parse_args()
    target = shipped_dir()
    entries = []
    for spec in args.file:
        role, path_text, command = spec.split("=", 2)
        source = Path(path_text)
        method = None
        if role == "calibration":
            method = json.loads(source.read_text())["config"]["method"]["name"]
            name = f"calibration-{method}.json"
        else:
            name = ROLE_FILES[role]
        shutil.copyfile(source, target / name)
        entries.append(
            {"name": name, "role": role, "sha256": file_sha256(target / name), "bytes": (target / name).stat().st_size, "command": command}
            | ({"method": method} if method else {})
        )
    total = sum(e["bytes"] for e in entries)
    if total > MAX_SHIPPED_BYTES:
        raise SystemExit(f"the shipped files take {total} bytes, over the {MAX_SHIPPED_BYTES} budget")
    manifest = {
        "crowdlens_version": __version__,
        "dataset": {
            "name": args.dataset.name,
            "sha256": file_sha256(args.dataset),
            "command": args.dataset_command,
            "sim": read_info(args.dataset).config["sim"],  # the training environment, for checkpoints that predate recording it
        },
        "files": entries,
    }
    atomic_write_bytes(target / MANIFEST, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    _check()


def _check() -> None:
    """Load every shipped checkpoint as ``evaluate`` would."""
    from crowdlens.eval.methods import CheckpointPaths, load_models, method_spec
    from crowdlens.shipped import shipped_models

    shipped = shipped_models()
    for name in ("cql", "cql-ldm", "cql-esm-ne"):
        spec = method_spec(name)
        load_models(spec, CheckpointPaths(**{role: shipped.path(role) for role in spec.needs}))


if __name__ == "__main__":
    main()
