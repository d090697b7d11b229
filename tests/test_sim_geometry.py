"""Constant-velocity geometry: time to collision, and the force policy's field and look-ahead filter."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from crowdlens.config import SocialForceParams
from crowdlens.sim.actions import unit_action_table
from crowdlens.sim.geometry import dot2, time_to_collision
from crowdlens.sim.observe import JointObservation, goal, position, radius, v_pref, velocity
from crowdlens.sim.social_force import lookahead_filter, social_force_velocities


def test_time_to_collision_known_answers():
    rel_position = np.array([[5.0, 0.0], [5.0, 0.0], [0.5, 0.0], [5.0, 0.0], [5.0, 3.0]])
    rel_velocity = np.array([[-2.0, 0.0], [2.0, 0.0], [1.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])
    ttc = time_to_collision(rel_position, rel_velocity, 1.0)
    # Head-on at 2 m/s from 5 m with radii summing to 1 m: contact after (5 − 1) / 2 = 2 s.
    np.testing.assert_allclose(ttc[0], 2.0)
    assert ttc[1] == np.inf  # moving apart
    assert ttc[2] == 0.0  # already overlapping
    assert ttc[3] == np.inf  # no relative motion
    assert ttc[4] == np.inf  # passes 3 m to the side, radii 1 m


def test_dot2_is_the_two_term_sum_bit_for_bit():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(2, 500, 82, 8, 2)) * rng.uniform(0.0, 1e3, size=(2, 500, 82, 8, 1))
    np.testing.assert_array_equal(dot2(x, y), np.sum(x * y, axis=-1))
    # on a non-contiguous view too (time_to_collision gets broadcast slices)
    np.testing.assert_array_equal(dot2(x[:, ::3], y[:, ::3]), np.sum(x[:, ::3] * y[:, ::3], axis=-1))


def _observation(human_xy: tuple[float, float], human_v: tuple[float, float]) -> JointObservation:
    robot = np.array([[0.0, 0.0, 0.0, 0.0, 0.3, 0.0, 8.0, 1.0, 0.0]])
    humans = np.array([[[*human_xy, *human_v, 0.3]]])
    return JointObservation(robot=robot, humans=humans, human_mask=np.ones((1, 1), dtype=bool))


def test_lookahead_keeps_a_safe_velocity_and_vetoes_one_that_touches_a_human():
    preferred = np.array([[0.0, 0.6]])
    speed = np.array([0.6])
    clear = lookahead_filter(_observation((3.0, 3.0), (0.0, 0.0)), preferred, speed, horizon=4.0, clearance=0.0)
    np.testing.assert_array_equal(clear, preferred)  # nothing in the way: unchanged

    # A human standing 1.5 m ahead: at 0.6 m/s contact comes after 1.5 s, within the 4 s horizon.
    blocked = _observation((0.0, 1.5), (0.0, 0.0))
    chosen = lookahead_filter(blocked, preferred, speed, horizon=4.0, clearance=0.0)
    assert not np.allclose(chosen, preferred)
    rel_position = blocked.humans[0, :, :2]
    assert time_to_collision(rel_position, -chosen, 0.6).min() >= 4.0
    assert np.linalg.norm(chosen) <= 0.6 + 1e-9


def test_lookahead_with_no_safe_candidate_takes_the_latest_contact():
    # Touching already (overlap): every candidate has contact time 0, so the preferred velocity stays.
    preferred = np.array([[0.0, 0.6]])
    overlap = _observation((0.0, 0.5), (0.0, 0.0))
    chosen = lookahead_filter(overlap, preferred, np.array([0.6]), horizon=4.0, clearance=0.0)
    np.testing.assert_array_equal(chosen, preferred)


def _scored_in_numpy(obs: JointObservation, preferred: np.ndarray, speed: np.ndarray, horizon: float, clearance: float) -> np.ndarray:
    """The look-ahead's rule written with numpy arrays, every row scored over all 82 candidates (the reference)."""
    rel_position = position(obs.humans) - position(obs.robot)[:, None]
    radius_sum = radius(obs.humans) + radius(obs.robot)[:, None] + clearance
    candidates = np.concatenate([preferred[:, None, :], unit_action_table()[None] * speed[:, None, None]], axis=1)  # (B, 82, 2)
    rel_velocity = velocity(obs.humans)[:, None] - candidates[:, :, None]  # (B, 82, N, 2)
    ttc = np.where(obs.human_mask[:, None], time_to_collision(rel_position[:, None], rel_velocity, radius_sum[:, None]), np.inf)
    first_contact = ttc.min(axis=2)
    safe = first_contact >= horizon
    offset = candidates - preferred[:, None]
    deviation = dot2(offset, offset)
    best = np.argmin(np.where(safe, deviation, np.inf), axis=1)
    latest = first_contact == first_contact.max(axis=1, keepdims=True)
    best = np.where(safe.any(axis=1), best, np.argmin(np.where(latest, deviation, np.inf), axis=1))
    chosen: np.ndarray = candidates[np.arange(len(best)), best]
    return chosen


def _random_scene(rng: np.random.Generator, batch: int, humans: int) -> JointObservation:
    robot = np.concatenate(
        [
            rng.uniform(-3, 3, (batch, 2)),
            rng.uniform(-0.7, 0.7, (batch, 2)),
            np.full((batch, 1), 0.3),
            rng.uniform(-4, 4, (batch, 2)),
            np.ones((batch, 2)),
        ],
        axis=1,
    )
    crowd = np.concatenate(
        [rng.uniform(-3, 3, (batch, humans, 2)), rng.uniform(-1, 1, (batch, humans, 2)), np.full((batch, humans, 1), 0.3)], axis=-1
    )
    return JointObservation(robot=robot, humans=crowd, human_mask=rng.random((batch, humans)) < 0.8)


def test_the_lookahead_kernel_is_the_numpy_rule_bit_for_bit():
    # Every kind of row (safe, vetoed, none safe, padded humans, ties on a grid) must equal the
    # reference exactly: the kernel replaced it and the evaluations may not move.
    rng = np.random.default_rng(7)
    for batch, humans, scale in ((400, 5, 1.0), (300, 1, 1.0), (300, 10, 1.0), (200, 4, 0.5)):
        obs = _random_scene(rng, batch, humans)
        preferred = rng.uniform(-0.6, 0.6, (batch, 2))
        if scale != 1.0:  # a coarse grid: equal contact times and equal deviations occur
            obs = JointObservation(
                robot=np.round(obs.robot / scale) * scale, humans=np.round(obs.humans / scale) * scale, human_mask=obs.human_mask
            )
            preferred = np.round(preferred / 0.3) * 0.3
        speed = rng.uniform(0.3, 1.0, batch)
        chosen = lookahead_filter(obs, preferred, speed, horizon=4.0, clearance=0.05)
        kept = np.all(chosen == preferred, axis=1)
        assert 0.05 < kept.mean() < 0.95  # both branches exercised
        assert chosen.tobytes() == _scored_in_numpy(obs, preferred, speed, 4.0, 0.05).tobytes()


def _field_in_numpy(obs: JointObservation, params: SocialForceParams, dt: float) -> np.ndarray:
    """The force field and guard of the module docstring written with numpy arrays (the reference).

    exp is the C library's (``math.exp``), which the kernel calls too; numpy's own float64 exp is
    that one on AVX2 CPUs (checked on 1e8 values) but has a SIMD version of its own on AVX-512 ones.
    """
    robot, humans = obs.robot, obs.humans
    to_goal = goal(robot) - position(robot)
    goal_dist = np.linalg.norm(to_goal, axis=1)
    v_des = params.speed_fraction * v_pref(robot)
    force = params.goal_gain * (v_des[:, None] * (to_goal / np.maximum(goal_dist, 1e-6)[:, None]) - velocity(robot))
    away = position(robot)[:, None] - position(humans)
    centre_dist = np.maximum(np.linalg.norm(away, axis=2), 1e-6)
    normal = away / centre_dist[..., None]
    surface = centre_dist - radius(robot)[:, None] - radius(humans)
    near = obs.human_mask & (surface < params.cutoff)
    magnitude = np.where(near, params.repulsion_strength * np.vectorize(math.exp, otypes=[float])(-surface / params.repulsion_range), 0.0)
    new_velocity = velocity(robot) + dt * (force + np.sum(magnitude[..., None] * normal, axis=1))
    new_velocity *= np.minimum(1.0, v_des / np.maximum(np.linalg.norm(new_velocity, axis=1), 1e-12))[:, None]
    too_close = obs.human_mask & (surface < params.stop_distance)
    for j in np.flatnonzero(too_close.any(axis=0)):
        toward = np.sum(new_velocity * normal[:, j], axis=1)
        cut = too_close[:, j] & (toward < 0.0)
        new_velocity[cut] -= toward[cut, None] * normal[cut, j]
    field: np.ndarray = np.where((goal_dist < 1e-6)[:, None], 0.0, new_velocity)
    return field


def test_the_force_field_kernel_is_the_numpy_rule_bit_for_bit():
    # Rows near and far from humans, within the guard's stop distance, padded humans and rows at
    # their goal: the kernel must give the reference's bits (the evaluations may not move).
    rng = np.random.default_rng(11)
    params = dataclasses.replace(SocialForceParams(), lookahead=0.0)
    for batch, humans, spread in ((500, 5, 3.0), (300, 1, 1.0), (300, 10, 1.5), (200, 0, 1.0)):
        obs = _random_scene(rng, batch, humans)
        crowd = obs.humans.copy()
        position(crowd)[...] *= spread / 3.0  # crowd the robot: the repulsion and the guard act
        robot = obs.robot.copy()
        goal(robot)[: batch // 10] = position(robot)[: batch // 10]  # at the goal
        obs = JointObservation(robot=robot, humans=crowd, human_mask=obs.human_mask)
        got = social_force_velocities(obs, params, 0.25)
        assert got.tobytes() == _field_in_numpy(obs, params, 0.25).tobytes()
        if humans:  # the branches were exercised: humans in range, inside the guard's distance, padded
            surface = np.linalg.norm(position(robot)[:, None] - position(crowd), axis=2) - radius(robot)[:, None] - radius(crowd)
            real = obs.human_mask
            assert (real & (surface < params.cutoff)).any() and (real & (surface < params.stop_distance)).any() and (~real).any()
