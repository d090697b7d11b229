"""Thread leases: a training without --threads takes the cores other live crowdlens trainings do not hold."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import torch

from crowdlens.train.resources import free_threads, leased_elsewhere, thread_lease, usable_cores


def _lease(root, pid: int, threads: int) -> None:
    root.mkdir(exist_ok=True)
    (root / f"{pid}.json").write_text(json.dumps({"pid": pid, "threads": threads}))


def test_live_leases_count_and_dead_ones_are_removed(tmp_path):
    root = tmp_path / "leases"
    with subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) as live:
        dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
        _lease(root, live.pid, 1)
        _lease(root, int(dead.stdout), 5)
        _lease(root, os.getppid(), 3)
        os.utime(root / f"{os.getppid()}.json", (1e9, 1e9))  # written in 2001: its pid is now another process's
        (root / "garbage.json").write_text("{")  # unreadable: ignored, not counted
        try:
            assert leased_elsewhere(root) == 1
            assert not (root / f"{int(dead.stdout)}.json").exists() and not (root / f"{os.getppid()}.json").exists()
            assert free_threads(root) == max(1, usable_cores() - 1)
        finally:
            live.kill()


def test_a_lease_is_held_for_the_block_and_sets_torch_threads(tmp_path):
    root = tmp_path / "leases"
    before = torch.get_num_threads()
    with thread_lease(None, root) as count:
        assert count == free_threads(root) == usable_cores()  # no other lease
        assert torch.get_num_threads() == count
        held = [json.loads(p.read_text()) for p in root.glob("*.json")]
        assert [lease["threads"] for lease in held] == [count]
    assert not list(root.glob("*.json")) and torch.get_num_threads() == before


def test_more_threads_than_free_cores_are_kept_with_a_warning(tmp_path, caplog):
    root = tmp_path / "leases"
    with caplog.at_level(logging.WARNING, logger="crowdlens.train.resources"):
        with thread_lease(usable_cores(), root) as count:
            assert count == usable_cores()
        assert not caplog.records
        with thread_lease(usable_cores() + 1, root) as count:
            assert count == usable_cores() + 1
    assert [r.getMessage().split(" oversubscribe")[0] for r in caplog.records] == [
        f"{usable_cores() + 1} torch threads on {usable_cores()} free cores"
    ]
