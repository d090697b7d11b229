"""The Gymnasium environment follows the current API (checked by Gymnasium's own checker)."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import crowdlens.gym  # noqa: E402,F401
from crowdlens.gym import CrowdNavEnv  # noqa: E402


@pytest.mark.parametrize("scenario", ["circle", "street", "static"])
def test_check_env_passes(scenario):
    check_env(CrowdNavEnv(scenario=scenario, n_humans=3), skip_render_check=True)


def test_make_reset_step_and_seeded_determinism():
    env = gymnasium.make("crowdlens/CrowdNav-v0", n_humans=4)
    obs, info = env.reset(seed=7)
    assert obs.shape == (4, 13) and obs.dtype == np.float32 and info["episode_seed"] == 7
    trace = []
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(21)
        trace.append((obs.copy(), reward))
        if terminated or truncated:
            break
    assert terminated or truncated
    obs2, _ = env.reset(seed=7)
    for saved_obs, saved_reward in trace:
        obs2, reward, *_ = env.step(21)
        np.testing.assert_array_equal(saved_obs, obs2)
        assert reward == saved_reward
    assert env.reset()[1]["episode_seed"] == 8  # the next episode seed


def test_invalid_action_is_refused():
    env = CrowdNavEnv(n_humans=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be"):
        env.step(81)
