"""Dataset files: byte-identical reruns, atomic writes, one-line errors, ``data info`` / ``data validate``."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fakes import generate_cfg
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.data.generate import dataset_metadata, expert_controller, generate_dataset, simulate
from crowdlens.data.loader import load_transitions, read_info
from crowdlens.data.mcap_io import METADATA_HASH_KEY, DatasetWriter, dt_ns, encode_episode, encode_transitions, metadata_digest
from crowdlens.data.schema import (
    DATASET_SCHEMA_VERSION,
    EPISODE_SCHEMA,
    EPISODE_TOPIC,
    METADATA_NAME,
    TRANSITION_SCHEMA,
    TRANSITION_TOPIC,
)
from crowdlens.errors import CrowdlensError
from crowdlens.provenance import atomic_path, remove_stale_staging, staged_directory
from crowdlens.seeding import episode_seeds

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _generate(out: Path, *args: str) -> None:
    result = runner.invoke(app, ["generate", "--episodes", "6", "--humans", "3", "--out", str(out), *args])
    assert result.exit_code == 0, result.output


def test_the_same_command_twice_gives_byte_identical_files(tmp_path):
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    _generate(a, "--seed", "3")
    _generate(b, "--seed", "3")
    _generate(c, "--seed", "4")
    assert a.read_bytes() == b.read_bytes()
    assert read_info(a).content_sha256 != read_info(c).content_sha256


def test_a_dataset_of_another_configuration_is_replaced_only_with_overwrite(tmp_path):
    out = tmp_path / "d.mcap"
    _generate(out, "--seed", "3")
    before = out.read_bytes()
    _generate(out, "--seed", "3")  # the same configuration: the same episodes again
    assert out.read_bytes() == before
    refused = runner.invoke(app, ["generate", "--episodes", "6", "--humans", "3", "--out", str(out), "--seed", "4"])
    assert refused.exit_code == 2 and "holds a dataset of another configuration (6 episodes, seed 3)" in refused.output
    assert out.read_bytes() == before
    _generate(out, "--seed", "4", "--overwrite")
    assert read_info(out).config["seed"] == 4


def test_generate_json_and_data_info_report_the_counts(tmp_path):
    out = tmp_path / "d.mcap"
    result = runner.invoke(app, ["generate", "--episodes", "8", "--humans", "2", "--out", str(out), "--json", "--no-viz-topics"])
    assert result.exit_code == 0, result.output
    made = json.loads(result.stdout)
    info = runner.invoke(app, ["data", "info", str(out), "--json"])
    assert info.exit_code == 0, info.output
    summary = json.loads(info.stdout)
    assert summary["episodes"] == made["episodes"] == 8
    assert summary["transitions"] == made["transitions"] == len(load_transitions(out))
    assert sum(summary["outcome_rates"].values()) == pytest.approx(1.0)
    assert summary["mean_length"] == pytest.approx(made["transitions"] / 8)
    assert summary["config"]["sim"]["n_humans"] == 2 and summary["config"]["viz_topics"] is False
    assert set(summary["topics"]) == {TRANSITION_TOPIC, EPISODE_TOPIC}
    assert summary["provenance"]["schema_version"] == str(DATASET_SCHEMA_VERSION)
    assert 1 <= len(summary["top_actions"]) <= 5
    text = runner.invoke(app, ["data", "info", str(out)])
    assert text.exit_code == 0 and "episodes     8" in text.stdout
    ok = runner.invoke(app, ["data", "validate", str(out)])
    assert ok.exit_code == 0 and "ok (8 episodes" in ok.stdout


def test_an_interrupted_generate_leaves_no_file(tmp_path):
    cfg = generate_cfg(episodes=6, viz_topics=True)
    expert = expert_controller(cfg)
    calls = {"n": 0}

    def failing(obs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] > 40:  # the first batch is written, the second fails mid-way
            raise RuntimeError("simulated crash")
        return expert(obs)

    out = tmp_path / "sub" / "crash.mcap"
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate_dataset(out, cfg, batch_size=3, controller=failing)
    assert calls["n"] > 40
    assert list(tmp_path.iterdir()) == []  # neither the final file, a temporary, a lock nor the directory made for them


def test_a_terminated_generate_process_leaves_no_file(tmp_path):
    out = tmp_path / "big.mcap"
    cmd = [
        sys.executable,
        str(ROOT / "cli.py"),
        "generate",
        "--episodes",
        "5000",
        "--batch-size",
        "250",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # the temporary is gone too (unless killed before start-up)
    assert "Traceback" not in err


# --------------------------------------------------------------------------- errors


def _write(path: Path, records, *, metadata=None, drop=None) -> None:
    """A small file through the writer's low-level API; ``drop`` removes (episode index, step) messages."""
    with open(path, "wb") as stream:
        writer = DatasetWriter(stream, viz_topics=False)
        for k, record in enumerate(records):
            start = writer.next_start_ns
            payloads = encode_transitions(record, record.episode_seed)
            for t, payload in enumerate(payloads):
                if drop is not None and (k, t) in drop:
                    continue
                writer.add(TRANSITION_TOPIC, payload, start + t * dt_ns(record.dt))
            end = start + record.length * dt_ns(record.dt)
            writer.add(EPISODE_TOPIC, encode_episode(record, record.episode_seed), end)
            writer.end_episode(end)
        writer.finish(metadata if metadata is not None else dataset_metadata(generate_cfg(episodes=len(records))))


@pytest.fixture(scope="module")
def records():
    cfg = generate_cfg(episodes=3, n_humans=2)
    return simulate(cfg, episode_seeds(cfg.seed, cfg.episodes))


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, records):
    root = tmp_path_factory.mktemp("bad")
    good = root / "good.mcap"
    _write(good, records)
    data = good.read_bytes()
    (root / "truncated.mcap").write_bytes(data[: len(data) // 2])
    (root / "not_mcap.mcap").write_text("episode,step\n0,0\n")
    _foreign(root / "newer.mcap", TRANSITION_SCHEMA, schema_version=DATASET_SCHEMA_VERSION + 1)
    _foreign(root / "foreign.mcap", "acme.Trajectory", schema_version=DATASET_SCHEMA_VERSION)
    _write(root / "bare_meta.mcap", records, metadata={})
    _foreign(root / "no_meta.mcap", TRANSITION_SCHEMA, schema_version=None)
    # dt 0.25 → 0.75 in the config JSON and in its copy (same length: every offset stays valid)
    edited = data.replace(b'"dt":0.25', b'"dt":0.75').replace(b"dt\x04\x00\x00\x000.25", b"dt\x04\x00\x00\x000.75")
    assert edited.count(b"0.75") >= 2 and len(edited) == len(data)
    (root / "edited_dt.mcap").write_bytes(edited)
    return root


def _foreign(path: Path, transition_schema: str, *, schema_version: int | None) -> None:
    """An MCAP file that claims to be a crowdlens dataset but has another schema or version."""
    from mcap.writer import Writer

    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        for topic, schema in ((TRANSITION_TOPIC, transition_schema), (EPISODE_TOPIC, EPISODE_SCHEMA)):
            channel = writer.register_channel(topic, "protobuf", writer.register_schema(schema, "protobuf", b""))
            writer.add_message(channel, 0, b"", 0)
        if schema_version is not None:
            writer.add_metadata(METADATA_NAME, {"schema_version": str(schema_version), "episodes": "1"})
        writer.finish()


CASES = {
    "missing.mcap": "no such file",
    "truncated.mcap": "truncated MCAP file",
    "not_mcap.mcap": "not an MCAP file",
    "newer.mcap": "newer than this crowdlens reads",
    "foreign.mcap": "expected protobuf crowdlens.v1.Transition",
    "edited_dt.mcap": "does not match its metadata_sha256",
}


def test_stale_staging_of_dead_writers_goes_and_a_private_directory_is_not_swept(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    names = [
        f".a.rrd.{dead.pid}.x1.part",  # a dead writer of a.rrd: removed
        f".a.rrd.{os.getpid()}.x0.part",  # written before this process started: an earlier life's pid (a reboot), removed
        f".a.rrd.{os.getpid()}.x2.part",  # this process's own: kept
        f".b.rrd.{dead.pid}.x3.part",  # a dead writer of another file: kept when sweeping for a.rrd
        "a.rrd",
        ".hidden",
    ]
    for name in names:
        (tmp_path / name).write_bytes(b"")
    os.utime(tmp_path / names[1], (1e9, 1e9))  # 2001
    assert sorted(remove_stale_staging(tmp_path, "a.rrd")) == sorted(tmp_path / name for name in names[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:])
    # a private directory (an evaluation's own staging) is not listed on each write
    with atomic_path(tmp_path / "b.rrd", private_directory=True) as tmp:
        tmp.write_bytes(b"done")
    assert (tmp_path / names[3]).exists() and (tmp_path / "b.rrd").read_bytes() == b"done"
    with atomic_path(tmp_path / "b.rrd") as tmp:
        tmp.write_bytes(b"again")
    assert not (tmp_path / names[3]).exists()


def test_an_output_directory_gets_the_permissions_of_a_plain_mkdir(tmp_path):
    # An evaluation's, a detector run's or a report's directory is renamed from a staging one;
    # mkdtemp made those 0700, so colleagues sharing a machine could not read the results.
    with staged_directory(tmp_path / "run") as staging:
        (staging / "episodes.parquet").write_bytes(b"")
        staging.rename(tmp_path / "run")
    (tmp_path / "plain").mkdir()
    assert stat.S_IMODE((tmp_path / "run").stat().st_mode) == stat.S_IMODE((tmp_path / "plain").stat().st_mode)


@pytest.mark.parametrize(
    ("name_failed", "name_raised"),
    [
        (lambda staging, root: str(staging / "recordings" / "a.rrd"), lambda root: str(root / "run" / "recordings" / "a.rrd")),
        (lambda staging, root: str(staging), lambda root: str(root / "run")),
        (lambda staging, root: None, lambda root: str(root / "run")),
        (lambda staging, root: str(root / "elsewhere"), lambda root: str(root / "elsewhere")),  # not ours: kept
        (lambda staging, root: 7, lambda root: 7),  # a file descriptor's error (os.stat(fd)) names its number
    ],
    ids=["inside", "itself", "none", "outside", "descriptor"],
)
def test_a_failed_write_in_a_staged_directory_names_the_file_under_the_output(tmp_path, name_failed, name_raised):
    # The staging directory's name means nothing to a user: a failed write names its file under the output.
    with pytest.raises(OSError, match="No space left") as failed, staged_directory(tmp_path / "run") as staging:
        raise OSError(28, "No space left on device", name_failed(staging, tmp_path))
    assert failed.value.filename == name_raised(tmp_path) and not list(tmp_path.iterdir())


def test_a_killed_generate_leaves_a_temporary_the_next_run_removes(tmp_path):
    out = tmp_path / "big.mcap"
    cmd = [sys.executable, str(ROOT / "cli.py"), "generate", "--episodes", "5000", "--batch-size", "250", "--out", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL, cwd=ROOT)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".big.mcap.*.part")) and time.monotonic() < deadline:
        time.sleep(0.1)
    proc.kill()  # SIGKILL: no handler runs, the temporary stays
    proc.wait(timeout=30)
    leftovers = list(tmp_path.glob(".big.mcap.*.part"))
    assert len(leftovers) == 1 and f".{proc.pid}." in leftovers[0].name  # named after its owner
    # a live writer's temporary (this test's process) is not touched by the next run
    live = tmp_path / f".big.mcap.{os.getpid()}.live.part"
    live.write_bytes(b"in progress")
    result = runner.invoke(app, ["generate", "--episodes", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["big.mcap", live.name])
    fresh = tmp_path / "fresh" / "big.mcap"
    assert runner.invoke(app, ["generate", "--episodes", "2", "--out", str(fresh)]).exit_code == 0
    assert out.read_bytes() == fresh.read_bytes()  # the run after the kill wrote what an undisturbed one writes


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_files_give_one_line_and_exit_1(bad_files, name):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "cli.py"), "data", "info", str(bad_files / name)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("crowdlens: error:"), proc.stderr
    assert CASES[name] in lines[0].replace(str(bad_files / name), "FILE") and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_loader_refuses_bad_files(bad_files, name):
    with pytest.raises(CrowdlensError) as err:
        load_transitions(bad_files / name)
    assert CASES[name] in str(err.value).replace(str(bad_files / name), "FILE")


def test_validate_accepts_a_good_file_and_the_loader_reads_it(bad_files, records):
    result = runner.invoke(app, ["data", "validate", str(bad_files / "good.mcap")])
    assert result.exit_code == 0, result.output
    assert len(load_transitions(bad_files / "good.mcap")) == sum(r.length for r in records)


def test_a_dataset_given_twice_or_copied_is_refused_and_two_different_ones_load(bad_files, tmp_path):
    good = bad_files / "good.mcap"
    shards = tmp_path / "shards"
    shards.mkdir()
    (shards / "a.mcap").write_bytes(good.read_bytes())
    cases = {"given twice": ([good, good], [shards, shards / "a.mcap"]), f"holds the same bytes as {good}": ([good, shards / "a.mcap"],)}
    for message, given in cases.items():
        for paths in given:
            with pytest.raises(CrowdlensError, match=message):
                load_transitions(paths)
    other = tmp_path / "other.mcap"
    generate_dataset(other, generate_cfg(episodes=2, seed=50, viz_topics=False))
    assert len(load_transitions([good, other])) == len(load_transitions(good)) + len(load_transitions(other))


def test_a_file_without_crowdlens_metadata_is_refused(bad_files):
    result = runner.invoke(app, ["data", "validate", str(bad_files / "no_meta.mcap")])
    assert result.exit_code == 2 and f"no '{METADATA_NAME}' metadata" in result.output
    result = runner.invoke(app, ["data", "validate", str(bad_files / "bare_meta.mcap")])
    assert result.exit_code == 2 and "metadata lacks 'config'" in result.output


@pytest.mark.parametrize(
    ("drop", "message"),
    [
        ({(1, 4)}, "episode 1: step 5 follows step 3 (gap)"),
        ({(2, "final")}, "episode 2: not closed"),
    ],
)
def test_validate_catches_a_corrupted_episode(tmp_path, records, drop, message):
    drop = {(k, records[k].length if t == "final" else t) for k, t in drop}
    path = tmp_path / "corrupt.mcap"
    _write(path, records, drop=drop)
    result = runner.invoke(app, ["data", "validate", str(path)])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], result.output
    with pytest.raises(CrowdlensError, match="crowdlens data validate"):
        load_transitions(path)


def test_validate_catches_a_content_hash_mismatch(tmp_path, records):
    path = tmp_path / "edited.mcap"
    metadata = dataset_metadata(generate_cfg(episodes=3))
    _write(path, records, metadata=metadata)
    with open(path, "rb") as f:
        data = f.read()
    # flip the hash in the metadata record (same length, so the file stays well formed), and
    # rewrite the metadata hash to match, as a careful editor would: the content check still fails
    info = read_info(path)
    digest = info.content_sha256.encode()
    edited = {**info.metadata, "content_sha256": digest[::-1].decode()}
    flipped = data.replace(digest, digest[::-1]).replace(info.metadata[METADATA_HASH_KEY].encode(), metadata_digest(edited).encode())
    assert flipped != data
    path.write_bytes(_with_data_crc(flipped))  # and the data section's CRC
    result = runner.invoke(app, ["data", "validate", str(path)])
    assert result.exit_code == 2 and "content hash mismatch" in result.output


def _with_data_crc(data: bytes) -> bytes:
    """``data`` (an MCAP file) with its DataEnd record's CRC recomputed over its data section."""
    import struct
    import zlib

    footer = len(data) - 8 - 29
    (summary_start,) = struct.unpack_from("<Q", data, footer + 9)
    data_end = summary_start - 13
    assert data[data_end] == 0x0F
    return data[: data_end + 9] + struct.pack("<I", zlib.crc32(data[:data_end])) + data[data_end + 13 :]


def test_counts_in_metadata_match_what_was_written(tmp_path, records):
    path = tmp_path / "n.mcap"
    _write(path, records)
    info = read_info(path)
    assert info.episodes == 3 and info.transitions == sum(r.length for r in records)
    assert np.isclose(info.dt, 0.25)


def test_every_flipped_bit_is_caught_or_harmless(tmp_path, records):
    """Seeded single-bit flips anywhere in a file: validation always refuses with a one-line
    CrowdlensError, and whatever ``data info`` and the loader still accept is the whole file."""
    from crowdlens.data.inspect import dataset_summary, validate_dataset

    good = tmp_path / "good.mcap"
    _write(good, records)
    data = good.read_bytes()
    reference = load_transitions(good)
    rng = np.random.default_rng(14)
    for position in rng.integers(0, len(data), size=60):
        flipped = bytearray(data)
        flipped[position] ^= 1 << int(rng.integers(8))
        path = tmp_path / "flipped.mcap"
        path.write_bytes(bytes(flipped))
        with pytest.raises(CrowdlensError):
            validate_dataset(path)
        try:
            info = dataset_summary(path)
        except CrowdlensError:
            pass
        else:
            assert info["episodes"] == len(records), position
        try:
            loaded = load_transitions(path)
        except CrowdlensError:
            continue
        for name in ("robot", "humans", "action", "reward", "terminal", "episode"):
            np.testing.assert_array_equal(getattr(loaded, name), getattr(reference, name), err_msg=f"{name} at byte {position}")
