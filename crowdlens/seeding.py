"""Named random streams derived from explicit seeds.

Episode i of a run with root seed s has the *episode seed* s + i (CrowdNav's convention:
test case i uses seed 1000 + i). All randomness of that episode comes from
``episode_rng(s + i)``, so it can be regenerated alone, in any batch, in any process.
"""

from __future__ import annotations

import zlib

import numpy as np


def _stream_id(name: str) -> int:
    return zlib.crc32(name.encode())


def episode_seeds(seed: int, n_episodes: int) -> np.ndarray:
    """Episode seeds (n_episodes,) int64 of a run with root seed ``seed``."""
    if seed < 0:
        raise ValueError("seed must be non-negative")
    return np.arange(seed, seed + n_episodes, dtype=np.int64)


def episode_rng(episode_seed: int, stream: str = "scenario") -> np.random.Generator:
    """The Generator of one named stream of one episode."""
    return np.random.default_rng(np.random.SeedSequence([int(episode_seed), _stream_id(stream)]))


def named_rng(seed: int, *names: str | int) -> np.random.Generator:
    """A Generator for a named purpose under a root seed, e.g. ``named_rng(0, "shuffle", 3)``."""
    keys = [int(seed)] + [_stream_id(n) if isinstance(n, str) else int(n) for n in names]
    return np.random.default_rng(np.random.SeedSequence(keys))
