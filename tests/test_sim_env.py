"""Environment: actions, ego transform, step rules, seeding, batching, scenarios."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import outcome_rates

from crowdlens.config import SimConfig
from crowdlens.seeding import episode_rng, episode_seeds
from crowdlens.sim.actions import N_ACTIONS, action_velocities, quantize_velocities, unit_action_table
from crowdlens.sim.dynamics import Event
from crowdlens.sim.env import CrowdEnv, sample_inits
from crowdlens.sim.observe import ego_rows
from crowdlens.sim.policies import OrcaExpert, SocialForcePolicy
from crowdlens.sim.rollout import policy_controller, run_batch, run_batch_traced, run_episodes
from crowdlens.sim.scenarios import EpisodeInit, sample_episode


def make_init(starts, goals, static=None) -> EpisodeInit:
    starts = np.asarray(starts, dtype=float)
    n = len(starts)
    return EpisodeInit(
        starts=starts,
        goals=np.asarray(goals, dtype=float),
        radii=np.full(n, 0.3),
        v_pref=np.ones(n),
        static=np.zeros(n, dtype=bool) if static is None else np.asarray(static),
    )


# ----------------------------------------------------------------------------- actions


def test_81_actions_follow_eq4_in_crowdnav_order():
    table = unit_action_table()
    assert table.shape == (N_ACTIONS, 2)
    np.testing.assert_array_equal(table[0], [0.0, 0.0])
    speeds = [(np.exp((i + 1) / 5) - 1) / (np.e - 1) for i in range(5)]
    np.testing.assert_allclose(speeds, [0.128851, 0.286231, 0.478454, 0.713236, 1.0], atol=1e-6)
    for j in range(16):
        for i in range(5):
            expected = speeds[i] * np.array([np.cos(j * np.pi / 8), np.sin(j * np.pi / 8)])
            np.testing.assert_allclose(table[1 + 5 * j + i], expected, atol=1e-12)
    np.testing.assert_allclose(action_velocities(np.array([80]), 0.5), [[0.5 * np.cos(15 * np.pi / 8), 0.5 * np.sin(15 * np.pi / 8)]])


def test_quantizer_maps_each_action_to_itself_and_snaps_to_nearest():
    v_pref = np.full(N_ACTIONS, 1.3)
    np.testing.assert_array_equal(quantize_velocities(action_velocities(np.arange(N_ACTIONS), v_pref), v_pref), np.arange(N_ACTIONS))
    # A slightly perturbed full-speed velocity along +y (heading 4·π/8) snaps to index 1 + 5·4 + 4.
    assert quantize_velocities(np.array([0.02, 0.97]), 1.0) == 1 + 5 * 4 + 4
    assert quantize_velocities(np.array([0.01, -0.02]), 1.0) == 0


def _nearest_over_whole_table(velocities: np.ndarray, v_pref: np.ndarray | float) -> np.ndarray:
    scale = np.asarray(v_pref, dtype=np.float64)[..., None, None]
    return np.argmin(np.sum((velocities[..., None, :] - unit_action_table() * scale) ** 2, axis=-1), axis=-1)


def test_quantizer_equals_the_argmin_over_all_81_actions_ties_included():
    rng = np.random.default_rng(7)
    velocities = rng.normal(size=(200_000, 2)) * rng.uniform(0.0, 1.6, size=(200_000, 1))
    v_pref = rng.uniform(0.5, 1.5, size=200_000)
    np.testing.assert_array_equal(quantize_velocities(velocities, v_pref), _nearest_over_whole_table(velocities, v_pref))
    # Exact ties and edges: every heading and every bisector between two, at every speed, halfway
    # between speeds, below the slowest, zero, subnormal and beyond v_pref; and a zero v_pref
    # (all 81 actions at the origin: the lowest index, stop, wins).
    angles = np.concatenate([np.arange(16) * np.pi / 8, np.arange(16) * np.pi / 8 + np.pi / 16])
    fractions = unit_action_table()[1:6, 0]
    speeds = np.concatenate([fractions, (fractions[1:] + fractions[:-1]) / 2, [fractions[0] / 2, 0.0, 1e-310, 2.0]])
    a, s = np.meshgrid(angles, speeds)
    edges = np.stack([s * np.cos(a), s * np.sin(a)], axis=-1).reshape(-1, 2)
    for scale in (1.0, 0.7, 0.0):
        np.testing.assert_array_equal(quantize_velocities(edges, scale), _nearest_over_whole_table(edges, scale))
    # Batched shapes (episodes, humans, 2) keep their leading axes.
    assert quantize_velocities(velocities[:24].reshape(3, 8, 2), v_pref[:24].reshape(3, 8)).shape == (3, 8)


# ----------------------------------------------------------------------------- observation


def test_ego_transform_of_a_hand_made_state():
    # Robot at (1, 1) heading for (1, 5): the ego x axis is world +y, the ego y axis is world −x.
    robot = np.array([[1.0, 1.0, 0.0, 0.5, 0.3, 1.0, 5.0, 1.0, 0.0]])
    humans = np.array([[[0.0, 1.0, 0.2, 0.0, 0.4]]])  # one metre to the robot's world-left
    row = ego_rows(robot, humans)[0, 0]
    expected = [4.0, 1.0, 0.0, 0.3, 0.5, 0.0, 0.0, 1.0, 0.0, -0.2, 0.4, 1.0, 0.7]
    np.testing.assert_allclose(row, expected, atol=1e-12)


# ----------------------------------------------------------------------------- step rules


def test_collision_when_driving_into_a_standing_human():
    cfg = SimConfig(n_humans=1)
    env = CrowdEnv(cfg)
    env.reset_to([make_init([[0, 0], [0, 1.5]], [[0, 4], [0, 1.5]], static=[False, True])])
    events, rewards = [], []
    while not env.done.all():
        _, result = env.step(np.array([[0.0, 1.0]]))
        events.append(result.event[0])
        rewards.append(result.reward[0])
    # Surface gap 0.9 m closes at 1 m/s: contact during the fourth step (0.75 s < 0.9 s < 1.0 s).
    assert len(events) == 4
    assert events[-1] == Event.COLLISION and rewards[-1] == pytest.approx(-0.25)
    # The step before contact ends 0.15 m from the human (closest approach ≤ that): discomfort.
    assert events[-2] == Event.DISCOMFORT
    assert rewards[-2] == pytest.approx(0.5 * (0.15 - 0.2) * 0.25)


def test_goal_reached_gives_plus_one_and_ends():
    cfg = SimConfig(n_humans=1)
    env = CrowdEnv(cfg)
    env.reset_to([make_init([[0, 3.6], [3.0, -3.0]], [[0, 4.0], [3.0, -3.0]], static=[False, True])])
    _, first = env.step(np.array([[0.0, 1.0]]))  # ends at y = 3.85, 0.15 m from the goal < radius
    assert first.event[0] == Event.GOAL and first.reward[0] == 1.0 and first.terminated[0]
    _, after = env.step(np.array([[0.0, 1.0]]))
    assert after.event[0] == Event.NONE and after.reward[0] == 0.0, "a finished episode stays frozen"


def test_timeout_after_the_time_limit():
    cfg = SimConfig(n_humans=1)
    env = CrowdEnv(cfg)
    env.reset_to([make_init([[0, -4], [3.0, 3.0]], [[0, 4], [3.0, 3.0]], static=[False, True])])
    steps = 0
    while not env.done.all():
        _, result = env.step(np.zeros((1, 2)))
        steps += 1
    assert steps == cfg.max_steps == 100
    assert result.truncated[0] and not result.terminated[0] and result.event[0] == Event.TIMEOUT
    assert env.state.time[0] == pytest.approx(25.0)


def test_discomfort_reward_value():
    cfg = SimConfig(n_humans=1)
    env = CrowdEnv(cfg)
    env.reset_to([make_init([[0, 0], [0.7, 0.0]], [[0, 4], [0.7, 0.0]], static=[False, True])])
    _, result = env.step(np.zeros((1, 2)))
    assert result.d_min[0] == pytest.approx(0.1)
    assert result.event[0] == Event.DISCOMFORT
    assert result.reward[0] == pytest.approx(0.5 * (0.1 - 0.2) * 0.25)


def test_speed_is_clipped_to_v_pref():
    env = CrowdEnv(SimConfig(n_humans=1))
    env.reset_to([make_init([[0, 0], [3.0, 3.0]], [[0, 4], [3.0, 3.0]], static=[False, True])])
    _, result = env.step(np.array([[0.0, 5.0]]))
    np.testing.assert_allclose(result.robot_velocity, [[0.0, 1.0]])


# ----------------------------------------------------------------------------- seeding and batching


def _orca():
    cfg = SimConfig(n_humans=4)
    return cfg, policy_controller(OrcaExpert(dt=cfg.dt, orca=cfg.orca), quantize=True)


def _assert_same_episode(a, b):
    assert a.episode_seed == b.episode_seed
    for name in ("robot", "humans", "actions", "velocities", "rewards", "events", "d_min", "human_goals"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_same_seed_gives_identical_episodes_and_different_seeds_differ():
    cfg, controller = _orca()
    first = run_batch(cfg, controller, episode_seeds(3, 6))
    second = run_batch(cfg, controller, episode_seeds(3, 6))
    for a, b in zip(first, second, strict=True):
        _assert_same_episode(a, b)
    assert not np.array_equal(first[0].robot[0], first[1].robot[0])


def test_episode_regenerated_alone_equals_its_row_in_a_batch():
    cfg, controller = _orca()
    batch = run_episodes(cfg, controller, episode_seeds(100, 12), batch_size=5)
    alone = run_batch(cfg, controller, [107])[0]
    _assert_same_episode(batch[7], alone)


def test_the_controller_decides_for_running_episodes_only():
    cfg, orca = _orca()
    seen: list[np.ndarray] = []

    def controller(obs):
        seen.append(obs.robot.copy())
        command = orca(obs)
        command.trace["speed"] = np.hypot(command.velocity[:, 0], command.velocity[:, 1])
        command.trace["row"] = np.arange(obs.batch_size)
        return command

    traced = run_batch_traced(cfg, controller, episode_seeds(100, 12))
    lengths = np.array([record.length for record, _ in traced])
    assert lengths.min() < lengths.max()  # some episodes end before others
    assert [len(robots) for robots in seen] == [int((lengths > t).sum()) for t in range(lengths.max())]
    for (record, trace), seed in zip(traced, episode_seeds(100, 12), strict=True):
        _assert_same_episode(record, run_batch(cfg, orca, [seed])[0])  # a batch of one never drops a row
        # the traces are the episode's own rows, whatever its place among the running ones
        np.testing.assert_array_equal(trace["speed"], np.hypot(record.velocities[:, 0], record.velocities[:, 1]))
        assert trace["row"].shape == (record.length,) and (trace["row"] >= 0).all()


def test_mixed_human_counts_in_one_batch_equal_separate_runs():
    base, controller = _orca()
    cfgs = [SimConfig(n_humans=n) for n in (2, 5, 3)]
    env = CrowdEnv(base)
    obs = env.reset([10, 11, 12], cfgs=cfgs)
    assert obs.humans.shape == (3, 5, 5)
    np.testing.assert_array_equal(obs.human_mask.sum(axis=1), [2, 5, 3])
    mixed = []
    while not env.done.all():
        obs, _ = env.step(controller(obs).velocity)
        mixed.append(obs.robot)
    mixed = np.stack(mixed, axis=1)
    for row, (cfg, seed) in enumerate(zip(cfgs, [10, 11, 12], strict=True)):
        alone = run_batch(cfg, controller, [seed])[0]
        t = alone.length
        np.testing.assert_array_equal(mixed[row, :t], alone.robot[1:])


# ----------------------------------------------------------------------------- scenarios


@pytest.mark.parametrize("scenario", ["circle", "street", "static"])
def test_spawns_respect_the_separation_rule(scenario):
    cfg = SimConfig(scenario=scenario, n_humans=6)
    for seed in range(30):
        init = sample_episode(cfg, episode_rng(seed))
        points = [(init.starts[i], init.goals[i]) for i in range(7)]
        for i in range(1, 7):
            for j in range(i):
                gap = 0.3 + 0.3 + cfg.spawn_margin
                for p in points[i]:
                    for q in points[j]:
                        assert np.linalg.norm(p - q) >= gap - 1e-12
        assert np.all(np.abs(init.v_pref[1:] - 1.0) <= 0.5) and init.v_pref[0] == 1.0


def test_scenario_geometry():
    circle = sample_episode(SimConfig(scenario="circle", n_humans=4), episode_rng(0))
    np.testing.assert_array_less(np.abs(np.linalg.norm(circle.starts, axis=1) - 4.0), 0.5 * np.sqrt(2) + 1e-9)
    street = sample_episode(SimConfig(scenario="street", n_humans=4), episode_rng(0))
    assert np.all(np.abs(np.abs(street.starts[:, 1]) - 4.0) <= 0.5) and street.starts[0, 1] < 0 < street.goals[0, 1]
    static = [sample_episode(SimConfig(scenario="static", n_humans=8), episode_rng(s)) for s in range(50)]
    share = np.mean([init.static[1:].mean() for init in static])
    assert 0.35 < share < 0.65
    for init in static:
        np.testing.assert_array_equal(init.starts[init.static], init.goals[init.static])
        np.testing.assert_array_less(np.linalg.norm(init.starts[1:], axis=1), 2.0 + 0.75)


def test_static_humans_never_move_and_variable_counts_sample():
    cfg = SimConfig(scenario="static", n_humans=6)
    records = run_batch(cfg, policy_controller(OrcaExpert(dt=cfg.dt), quantize=False), episode_seeds(0, 20))
    moved = 0
    for rec in records:
        steady = rec.humans[:, rec.human_static, :2]
        np.testing.assert_array_equal(steady, np.broadcast_to(steady[0], steady.shape))
        moved += int(np.any(rec.humans[-1, ~rec.human_static, :2] != rec.humans[0, ~rec.human_static, :2]))
    assert moved > 0


def test_crowdnav_preset_places_the_robot_like_crowdnav():
    from crowdlens.config import sim_config

    cfg = sim_config("crowdnav")
    assert (cfg.n_humans, cfg.robot_visible, cfg.human_v_pref_noise) == (5, False, 0.0)
    init = sample_inits(cfg, [0])[0]
    np.testing.assert_array_equal(init.starts[0], [0, -4])
    np.testing.assert_array_equal(init.goals[0], [0, 4])


# ----------------------------------------------------------------------------- scenario sanity


def test_orca_robot_succeeds_and_social_force_is_safe_but_slower():
    # ORCA assumes reciprocating humans: with the humans' own (unquantized) ORCA it nearly always succeeds.
    cfg = SimConfig(scenario="circle", n_humans=4, human_action_quantization=False)
    seeds = episode_seeds(0, 200)
    orca = outcome_rates(run_episodes(cfg, policy_controller(OrcaExpert(dt=cfg.dt), quantize=False), seeds))
    force = outcome_rates(run_episodes(cfg, policy_controller(SocialForcePolicy(dt=cfg.dt), quantize=False), seeds))
    assert orca["success_rate"] >= 0.95
    assert 1.0 - force["collision_rate"] >= 0.95
    assert force["nav_time"] > orca["nav_time"]


def test_invisible_robot_is_ignored_by_humans():
    # A robot standing in a human's path: visible, the human swerves; invisible, it walks into it.
    init = make_init([[0.0, 0.0], [-2.0, 0.0]], [[0.0, 4.0], [2.0, 0.0]])
    outcomes = {}
    for visible in (True, False):
        env = CrowdEnv(SimConfig(n_humans=1, robot_visible=visible))
        env.reset_to([init])
        result = None
        for _ in range(12):
            _, result = env.step(np.zeros((1, 2)))
            if env.done.all():
                break
        outcomes[visible] = int(result.event[0])
    assert outcomes[False] == Event.COLLISION
    assert outcomes[True] != Event.COLLISION
