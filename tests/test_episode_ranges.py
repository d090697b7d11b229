"""Checkpoints record the training episode seeds, also across multi-file loads."""

from __future__ import annotations

import numpy as np


def test_episode_seed_ranges_see_through_multi_file_offsets():
    from crowdlens.data.loader import EPISODE_FILE_STRIDE
    from crowdlens.train.features import episode_ranges

    ids = np.concatenate([np.arange(0, 5), EPISODE_FILE_STRIDE + np.arange(500, 503)])
    assert episode_ranges(ids) == ((0, 5), (500, 503))
