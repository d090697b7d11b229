"""The Gymnasium environment follows the current API (checked by Gymnasium's own checker) and renders."""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from crowdlens.gym import CrowdNavEnv  # noqa: E402


# Built directly, without a spec: given one, check_env also opens render_mode="human", which refuses
# to start without a display (as it should on a headless CI machine).
@pytest.mark.filterwarnings("ignore:.*Not able to test alternative render modes")
@pytest.mark.parametrize(("scenario", "observation"), [("circle", "ego"), ("street", "joint"), ("static", "ego")])
def test_check_env_passes(scenario, observation):
    env = CrowdNavEnv(scenario=scenario, n_humans=3, observation=observation, render_mode="rgb_array")
    check_env(env)  # the render check included
    assert env.observation_space.shape == ((3, 13) if observation == "ego" else (9 + 3 * 5,))


def _fresh_interpreter(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    environment = {**os.environ, **env}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=environment)


_RENDER_A_FRAME = (
    "import json, sys, gymnasium as gym\n"
    "assert 'crowdlens' not in sys.modules\n"
    "env = gym.make('{env_id}', n_humans=3, render_mode='rgb_array')\n"
    "env.reset(seed=1)\n"
    "frame = env.render()\n"
    "print(json.dumps([list(frame.shape), str(frame.dtype), int(frame.min()), int(frame.max())]))\n"
)


@pytest.mark.parametrize("env_id", ["crowdlens/CrowdNav-v0", "crowdlens.gym:crowdlens/CrowdNav-v0"])
def test_make_with_no_crowdlens_import_renders_a_frame(env_id):
    # A fresh interpreter: the installed .pth hook registers the bare id when gymnasium is imported.
    out = _fresh_interpreter(_RENDER_A_FRAME.format(env_id=env_id))
    assert out.returncode == 0, out.stderr
    shape, dtype, low, high = json.loads(out.stdout.splitlines()[-1])
    assert (shape, dtype) == ([480, 480, 3], "uint8") and low < high  # a drawn scene, not a blank canvas


def test_the_bare_id_comes_from_the_installed_hook():
    pth = [Path(directory) / "crowdlens-gymnasium.pth" for directory in site.getsitepackages()]
    assert any(path.is_file() for path in pth), f"the install wrote no crowdlens-gymnasium.pth in {pth} (see setup.py)"
    disabled = _fresh_interpreter(_RENDER_A_FRAME.format(env_id="crowdlens/CrowdNav-v0"), CROWDLENS_NO_GYMNASIUM_HOOK="1")
    assert disabled.returncode != 0 and "NamespaceNotFound" in disabled.stderr  # no hook, no id


def test_frames_follow_the_state_and_human_mode_needs_a_display(monkeypatch):
    env = CrowdNavEnv(n_humans=2, render_mode="rgb_array")
    env.reset(seed=3)
    first = env.render()
    env.step(21)
    assert first.shape == (480, 480, 3) and not np.array_equal(first, env.render())
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with pytest.raises(RuntimeError, match="needs a display"):
        CrowdNavEnv(render_mode="human")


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


def test_step_after_the_end_raises_until_reset():
    env = CrowdNavEnv(n_humans=2)
    env.reset(seed=0)
    for _ in range(200):
        *_, terminated, truncated, _info = env.step(21)
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(21)
    env.reset()
    env.step(21)  # a new episode steps again


def test_a_dense_street_resets_for_every_seed_and_a_too_dense_one_fails_at_construction():
    from crowdlens.errors import CrowdlensError

    # Street with 10 humans: sequential placement jammed at seeds 14, 17 and 30 (reset raised) before
    # jammed episodes were placed again from their own Generator.
    env = CrowdNavEnv(scenario="street", n_humans=10)
    for seed in (14, 17, 30):
        obs, info = env.reset(seed=seed)
        assert info["episode_seed"] == seed and np.isfinite(obs).all()
    first, _ = env.reset(seed=14)
    again, _ = CrowdNavEnv(scenario="street", n_humans=10).reset(seed=14)
    np.testing.assert_array_equal(first, again)  # still a function of the seed alone
    with pytest.raises(CrowdlensError, match="could not place 12 humans"):
        CrowdNavEnv(scenario="street", n_humans=12)
