"""Constant-velocity geometry: time to collision, and the force fallback's look-ahead filter."""

from __future__ import annotations

import numpy as np

from crowdlens.sim.geometry import dot2, time_to_collision
from crowdlens.sim.observe import JointObservation
from crowdlens.sim.social_force import lookahead_filter, nearest_safe_candidate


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
    # on a non-contiguous view too (the look-ahead passes broadcast slices)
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


def test_the_preferred_first_shortcut_is_the_full_scoring_bit_for_bit():
    # lookahead_filter scores all 82 candidates only for rows whose preferred velocity is unsafe;
    # every row (safe, vetoed, none safe, padded humans) must equal the full scoring exactly.
    rng = np.random.default_rng(7)
    batch, humans = 400, 5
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
    mask = rng.random((batch, humans)) < 0.8
    obs = JointObservation(robot=robot, humans=crowd, human_mask=mask)
    preferred, speed = rng.uniform(-0.6, 0.6, (batch, 2)), np.full(batch, 0.6)
    chosen = lookahead_filter(obs, preferred, speed, horizon=4.0, clearance=0.05)
    rel_position = crowd[..., :2] - robot[:, None, :2]
    full = nearest_safe_candidate(rel_position, crowd[..., 2:4], crowd[..., 4] + 0.3 + 0.05, mask, preferred, speed, 4.0)
    kept = np.all(chosen == preferred, axis=1)
    assert 0.2 < kept.mean() < 0.9  # both branches exercised
    assert chosen.tobytes() == full.tobytes()
