"""A single-episode Gymnasium environment over the crowdlens simulator (extra ``crowdlens[gym]``).

``crowdlens/CrowdNav-v0`` is registered when Gymnasium is imported, by the installed import hook
(``crowdlens_gymnasium_hook``: Gymnasium 1.x has no entry-point plugins), and again when this module
is imported, so no crowdlens import is needed::

    import gymnasium as gym
    env = gym.make("crowdlens/CrowdNav-v0", n_humans=4, render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    frame = env.render()  # (480, 480, 3) uint8

(With the hook turned off, ``CROWDLENS_NO_GYMNASIUM_HOOK=1``, name the module in the id,
``"crowdlens.gym:crowdlens/CrowdNav-v0"``, or ``import crowdlens.gym`` first.)

Arguments: ``sim`` (a ``SimConfig``, or its ``to_dict`` form as Minari stores it), any
``SimConfig`` field as a keyword override (``scenario="street"``, ``n_humans=6``, …),
``observation`` and ``render_mode``.
Observation: ``observation="ego"`` (default) the ego-centric rows (N, 13) float32 of
``crowdlens.sim.observe.ego_rows``; ``"joint"`` the world-frame joint state (9 + 5N,) float32
(``crowdlens.sim.observe.observation_array``). ``crowdlens data export`` writes the same layouts.
Action: ``Discrete(81)``, the paper's eq. 4 actions in CrowdNav's order (world frame).
Reward: eq. 3. ``terminated``: collision or goal. ``truncated``: the 25 s time limit.
``info``: ``episode_seed``, ``event`` (none / discomfort / collision / goal / timeout), ``d_min`` (m).
Rendering: ``rgb_array`` returns a top-down frame (robot, humans, goals;
``crowdlens.viz.frames``); ``human`` shows the frames in a matplotlib window and needs a display.

Seeding: ``reset(seed=s)`` starts episode seed s; each later ``reset()`` without a seed takes
the next episode seed (s + 1, s + 2, ...), the same episodes as ``crowdlens simulate --seed s``.
Version history: v0 — initial release; rendering and the ``joint`` observation added without a
change of dynamics.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from crowdlens.config import DEFAULT_OBSERVATION, SimConfig, from_dict, override, to_dict
from crowdlens.sim.actions import N_ACTIONS, action_velocities
from crowdlens.sim.dynamics import Event
from crowdlens.sim.env import CrowdEnv
from crowdlens.sim.observe import (
    OBSERVATION_BOUND,
    OBSERVATION_KINDS,
    JointObservation,
    ObservationKind,
    observation_array,
    observation_shape,
    v_pref,
)
from crowdlens.sim.scenarios import check_layout
from crowdlens_gymnasium_hook import ENTRY_POINT, ENV_ID  # the id's one home, installed beside crowdlens


def observation_space(n_humans: int, observation: ObservationKind = DEFAULT_OBSERVATION) -> spaces.Box:
    """The env's observation space (also the Minari exports'): float32 within ±OBSERVATION_BOUND."""
    shape = observation_shape(n_humans, observation)
    return spaces.Box(-OBSERVATION_BOUND, OBSERVATION_BOUND, shape=shape, dtype=np.float32)


def env_spec(sim: SimConfig, observation: ObservationKind = DEFAULT_OBSERVATION) -> EnvSpec:
    """The spec of the env on ``sim`` with JSON kwargs (what a Minari dataset stores as ``env_spec``)."""
    return EnvSpec(id=ENV_ID, entry_point=ENTRY_POINT, kwargs={"sim": to_dict(sim), "observation": observation})


def has_display() -> bool:
    """Whether a window can open: on Linux and BSD an X11 or Wayland display must be set."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd")):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


class CrowdNavEnv(gymnasium.Env[np.ndarray, np.int64]):
    """One crowd-navigation episode at a time, with the Gymnasium API (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        sim: SimConfig | Mapping[str, Any] | None = None,
        *,
        observation: ObservationKind = DEFAULT_OBSERVATION,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        base = sim if isinstance(sim, SimConfig) else from_dict(SimConfig, sim) if sim is not None else SimConfig()
        self.cfg = override(base, overrides)
        if observation not in OBSERVATION_KINDS:
            raise ValueError(f"observation must be one of {', '.join(OBSERVATION_KINDS)}, got {observation!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {', '.join(self.metadata['render_modes'])} or None, got {render_mode!r}")
        if render_mode == "human" and not has_display():
            raise RuntimeError("render_mode='human' needs a display and none is set (DISPLAY / WAYLAND_DISPLAY); use 'rgb_array'")
        self.observation = observation
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.cfg.dt)}
        check_layout(self.cfg)  # a crowd that cannot be placed fails here, not at some seed of reset()
        self._env = CrowdEnv(self.cfg)
        self.observation_space = observation_space(self.cfg.n_humans, observation)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._next_seed: int | None = None
        self._obs: JointObservation | None = None
        self._ended = False
        self._renderer: Any = None
        self._window: Any = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._next_seed = int(seed)
        elif self._next_seed is None:
            self._next_seed = int(self.np_random.integers(0, 2**31 - 1))
        episode_seed = self._next_seed
        self._next_seed += 1
        self._obs = self._env.reset([episode_seed])
        self._ended = False
        if self.render_mode == "human":
            self.render()
        return self._observation(), {"episode_seed": episode_seed}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {N_ACTIONS}), got {action!r}")
        velocity = action_velocities(np.array([int(action)]), v_pref(self._obs.robot))
        self._obs, result = self._env.step(velocity)
        info = {
            "episode_seed": int(self._env.episode_seeds[0]),
            "event": Event(int(result.event[0])).name.lower(),
            "d_min": float(result.d_min[0]),
        }
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        self._ended = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(result.reward[0]), terminated, truncated, info

    def _observation(self) -> np.ndarray:
        assert self._obs is not None
        obs: np.ndarray = observation_array(self._obs.robot, self._obs.humans, self.observation, self._obs.human_mask)[0]
        return obs

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the current state as an (H, W, 3) uint8 frame; ``human``: draw it in a window."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self._obs is None:
            raise RuntimeError("call reset() before render()")
        frame = self._frame()
        if self.render_mode == "rgb_array":
            return frame
        import matplotlib.pyplot as plt  # an interactive backend only for the window

        if self._window is None:
            figure, ax = plt.subplots(figsize=(frame.shape[1] / 100, frame.shape[0] / 100))
            ax.set_axis_off()
            self._window = (figure, ax.imshow(frame))
            plt.show(block=False)
        else:
            self._window[1].set_data(frame)
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def _frame(self) -> np.ndarray:
        from crowdlens.viz.frames import FrameRenderer, SceneFrame  # matplotlib only when rendering

        state = self._env.state
        active = state.active[0, 1:]
        if self._renderer is None:
            self._renderer = FrameRenderer(int(active.sum()))
        frame = SceneFrame(
            robot_xy=state.positions[0, 0],
            robot_radius=float(state.radii[0, 0]),
            robot_goal=state.goals[0, 0],
            humans_xy=state.positions[0, 1:][active],
            human_radii=state.radii[0, 1:][active],
            human_static=state.static[0, 1:][active],
            human_goals=state.goals[0, 1:][active],
            caption=f"t = {float(state.time[0]):.2f} s",
        )
        image: np.ndarray = self._renderer.draw(frame)
        return image

    def close(self) -> None:
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None
        self._renderer = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)
