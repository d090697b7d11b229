"""A checkpoint records the environment its datasets were generated in, and evaluate, detectors and
calibrate say in a note when they run it in another one (how the two differ), never when they match."""

from __future__ import annotations

import pytest
from fakes import generate_cfg
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.config import sim_config, sim_differences, to_dict
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import read_info
from crowdlens.experiments.evaluate import environment_notes
from crowdlens.shipped import shipped_dataset_environments, shipped_models
from crowdlens.train.artifacts import describe
from crowdlens.train.checkpoint import read_checkpoint

runner = CliRunner()
TINY = ["--set", "n_steps=20", "--set", "log_every=10", "--set", "checkpoint_every=10", "--set", "batch_size=16"]
EVAL = ["--episodes", "1", "--seed", "100000", "--record", "none", "--ct-samples", "0"]
NOTE = "trained in another environment"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("environments")
    dataset = root / "street3.mcap"
    generate_dataset(dataset, generate_cfg(scenario="street", n_humans=3, episodes=2, seed=0, viz_topics=False))
    result = runner.invoke(
        app, ["train", "policy", "--dataset", str(dataset), "--seed", "0", "--threads", "1", "--out", str(root / "p"), *TINY]
    )
    assert result.exit_code == 0, result.output
    return {"root": root, "dataset": dataset, "policy": root / "p" / "policy.safetensors"}


def test_sim_differences_name_nested_fields_and_skip_fields_one_side_lacks():
    recorded = to_dict(sim_config("paper"))
    recorded["orca"] = {**recorded["orca"], "time_horizon": 2.0}
    recorded["a_field_of_another_version"] = 1
    del recorded["dt"]
    differences = sim_differences(recorded, sim_config("paper", n_humans=6))
    assert differences == {"n_humans": (4, 6), "orca.time_horizon": (2.0, 5.0)}
    assert sim_differences(to_dict(sim_config("crowdnav")), sim_config("crowdnav")) == {}


def test_a_trained_checkpoint_records_its_datasets_environment(trained):
    meta = describe(read_checkpoint(trained["policy"]))
    assert dict(meta.dataset_environments) == {"street3.mcap": read_info(trained["dataset"]).config["sim"]}
    assert meta.dataset_environments["street3.mcap"]["scenario"] == "street"


def _evaluate_cql(policy, scenario, out):
    result = runner.invoke(
        app, ["evaluate", "--method", "cql", "--policy", str(policy), "--scenario", scenario, "--humans", "3", *EVAL, "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    return [line for line in result.stderr.splitlines() if NOTE in line]


def test_evaluate_notes_another_environment_and_stays_quiet_in_the_training_one(trained):
    assert _evaluate_cql(trained["policy"], "circle", trained["root"] / "e1") == [
        "crowdlens: note: policy.safetensors was trained in another environment than this one: "
        "street3.mcap differs in scenario ('street' there, 'circle' here)"
    ]
    assert _evaluate_cql(trained["policy"], "street", trained["root"] / "e2") == []


def test_calibrate_and_detectors_note_it_before_any_work(trained):
    policy = str(trained["policy"])
    # both are refused later (two episodes without a collision; no LDM given) and have printed the note first
    detectors = runner.invoke(
        app, ["detectors", "--policy", policy, "--episodes", "2", "--seed", "100000", "--out", str(trained["root"] / "d"), "--humans", "5"]
    )
    first = detectors.stderr.splitlines()[0]
    assert first.startswith(f"crowdlens: note: policy.safetensors was {NOTE}") and "n_humans (3 there, 5 here)" in first, detectors.output
    assert detectors.exit_code == 2 and "no calibration episode ends in a collision" in detectors.stderr
    calibrate = runner.invoke(
        app, ["calibrate", "--method", "cql-ldm", "--policy", policy, "--target-cr", "0.1", "--out", str(trained["root"] / "c.json")]
    )
    assert calibrate.exit_code == 2 and calibrate.stderr.startswith(f"crowdlens: note: policy.safetensors was {NOTE}"), calibrate.output


def test_the_shipped_models_are_compared_through_their_datasets_hash(tmp_path):
    shipped = shipped_models()
    known = shipped_dataset_environments()
    assert list(known) == [shipped.dataset["sha256"]] and known[shipped.dataset["sha256"]]["n_humans"] == 4
    result = runner.invoke(app, ["evaluate", "--method", "cql", "--humans", "5", *EVAL, "--out", str(tmp_path / "e")])
    assert result.exit_code == 0, result.output
    assert f"policy.safetensors was {NOTE} than this one: circle4.mcap differs in n_humans (4 there, 5 here)" in result.stderr


def _description(**environments):
    return {"dataset_environments": {name: to_dict(sim) for name, sim in environments.items()}, "datasets": {}}


def test_notes_group_checkpoints_pick_the_closest_dataset_and_ignore_what_they_cannot_read():
    four, street = sim_config("paper"), sim_config("paper", scenario="street", n_humans=6)
    here = sim_config("paper", scenario="street", n_humans=4)
    descriptions = [
        ("policy.safetensors", _description(a=four)),
        ("ldm.safetensors", _description(a=four)),
        ("mixed.safetensors", _description(a=four, b=here)),  # trained on both: b is this environment
        ("far.safetensors", _description(b=street, c=sim_config("crowdnav"))),
        ("old.safetensors", {"datasets": {"d.mcap": "unknown"}}),  # records nothing comparable
        ("odd.safetensors", {"dataset_environments": "not a mapping", "datasets": ["x"]}),
    ]
    assert environment_notes(here, descriptions, known={}) == [
        "policy.safetensors and ldm.safetensors were trained in another environment than this one: "
        "a differs in scenario ('circle' there, 'street' here)",
        "far.safetensors was trained in another environment than this one: "
        "b (the closest of its 2 training datasets) differs in n_humans (6 there, 4 here)",
    ]
    assert environment_notes(four, [("old.safetensors", {"datasets": {"d.mcap": "h"}})], known={"h": to_dict(street)}) == [
        "old.safetensors was trained in another environment than this one: "
        "d.mcap differs in scenario ('street' there, 'circle' here), n_humans (6 there, 4 here)"
    ]
