"""Learned policies act in the goal frame; datasets record world-frame actions."""

from __future__ import annotations

import numpy as np

from crowdlens.sim.actions import N_ACTIONS, action_velocities, goal_frame_actions, goal_frame_velocities
from crowdlens.sim.observe import goal_heading


def test_goal_frame_round_trip_and_meaning():
    rng = np.random.default_rng(0)
    heading = rng.uniform(-np.pi, np.pi, N_ACTIONS)
    actions = np.arange(N_ACTIONS)
    world = goal_frame_velocities(actions, 1.0, heading)
    np.testing.assert_array_equal(goal_frame_actions(world, 1.0, heading), actions)
    # Goal-frame action 5 (full speed, heading 0) points straight at the goal, whatever the world heading.
    robot = np.array([[1.0, 2.0, 0, 0, 0.3, -2.0, 6.0, 1.0, 0.0]])
    to_goal = robot[0, 5:7] - robot[0, 0:2]
    velocity = goal_frame_velocities(np.array([5]), 1.0, goal_heading(robot))[0]
    np.testing.assert_allclose(velocity, to_goal / np.linalg.norm(to_goal), atol=1e-12)
    # With the goal straight along +x the two frames coincide.
    np.testing.assert_allclose(goal_frame_velocities(actions, 0.7, 0.0), action_velocities(actions, 0.7), atol=1e-15)
