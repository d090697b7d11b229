"""Switching controllers: δ = ±∞ limits, the ensemble rule, CT timing and the run loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crowdlens.config import CQLConfig, SimConfig
from crowdlens.eval.controllers import Decision, LDMFilter, LDMGate, LearnedController, NoveltyGate, observation_tensors
from crowdlens.eval.records import Controller
from crowdlens.eval.rules import RuleController
from crowdlens.eval.runner import run_method
from crowdlens.models.build import build_q_network
from crowdlens.models.ldm import LDMNetwork
from crowdlens.seeding import episode_seeds
from crowdlens.sim.policies import SocialForcePolicy, make_policy

SIM = SimConfig(n_humans=3)
SEEDS = episode_seeds(500, 12)


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    q = build_q_network("sarl", CQLConfig()).eval()
    ldm = LDMNetwork(latent_dim=q.latent_dim, n_actions=81, hidden_dims=(32, 32)).eval()
    members = [build_q_network("sarl", CQLConfig()).eval() for _ in range(3)]
    return q, ldm, members


def _run(controller, method="x", **kw):
    return run_method(SIM, method, controller, SEEDS, ct_samples=2, **kw).episodes


def _same(a, b):
    for ea, eb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ea.record.robot, eb.record.robot)
        np.testing.assert_array_equal(ea.record.events, eb.record.events)


def test_delta_plus_infinity_is_vanilla_cql_and_minus_infinity_is_force(nets):
    q, ldm, _ = nets
    force = SocialForcePolicy(dt=SIM.dt)
    cql = _run(LearnedController(policies=[q]))
    never = _run(LearnedController(policies=[q], fallback=force, gate=LDMGate(network=ldm, delta=math.inf)))
    always = _run(LearnedController(policies=[q], fallback=force, gate=LDMGate(network=ldm, delta=-math.inf)))
    pure_force = _run(RuleController(make_policy("force", SIM)))
    _same(never, cql)
    _same(always, pure_force)
    assert all(ep.fallback_steps == 0 for ep in never)
    assert all(ep.fallback_steps == ep.record.length for ep in always)
    assert all(np.all(ep.record.actions == -1) for ep in always)
    # G and δ are traced at every step; δ = +∞ everywhere.
    assert all(np.isfinite(ep.ldm_value).all() and np.isinf(ep.delta).all() for ep in never)


def test_a_finite_threshold_switches_and_the_trace_is_consistent(nets):
    q, ldm, _ = nets
    force = SocialForcePolicy(dt=SIM.dt)
    probe = _run(LearnedController(policies=[q], fallback=force, gate=LDMGate(network=ldm, delta=math.inf)))
    median = float(np.median(np.concatenate([ep.ldm_value for ep in probe])))
    mixed = _run(LearnedController(policies=[q], fallback=force, gate=LDMGate(network=ldm, delta=median)))
    fired = np.concatenate([ep.controller for ep in mixed]) == Controller.FALLBACK
    assert 0 < fired.mean() < 1
    for ep in mixed:
        np.testing.assert_array_equal(ep.controller == Controller.FALLBACK, ep.ldm_value >= ep.delta)
        policy_steps = ep.controller == Controller.POLICY
        np.testing.assert_array_equal(ep.record.actions[policy_steps], ep.policy_action[policy_steps])


def test_the_filter_takes_the_best_admissible_action_and_falls_back_when_none_is(nets):
    q, ldm, _ = nets
    force = SocialForcePolicy(dt=SIM.dt)
    from crowdlens.sim.env import CrowdEnv

    obs = CrowdEnv(SIM).reset(SEEDS[:6])
    ego, mask = observation_tensors(obs)
    with torch.no_grad():
        out = q(ego, mask)
        g = ldm(out.latent)
    # δ between the per-state minimum and median of G: some actions admitted in every state
    delta = float(g.min(dim=1).values.max() + 1e-4)
    command = LearnedController(policies=[q], fallback=force, gate=LDMFilter(network=ldm, delta=delta))(obs)
    allowed = g < delta
    expected = out.q.masked_fill(~allowed, -torch.inf).argmax(dim=1).numpy()
    np.testing.assert_array_equal(command.action, expected)
    np.testing.assert_array_equal(command.trace["admissible"], allowed.sum(dim=1).numpy())
    np.testing.assert_array_equal(command.trace["policy_action"], out.q.argmax(dim=1).numpy())
    assert (allowed.gather(1, torch.from_numpy(command.action)[:, None])).all()
    assert (command.trace["controller"] == Controller.POLICY).all()
    # no action admitted anywhere: the fallback's velocity, action −1
    none = LearnedController(policies=[q], fallback=force, gate=LDMFilter(network=ldm, delta=-math.inf))(obs)
    assert (none.trace["controller"] == Controller.FALLBACK).all() and (none.action == -1).all()
    np.testing.assert_allclose(none.velocity, force(obs))
    # δ = +∞ admits every action: vanilla CQL, 81 admissible at every step
    everything = _run(LearnedController(policies=[q], fallback=force, gate=LDMFilter(network=ldm, delta=math.inf)))
    _same(everything, _run(LearnedController(policies=[q])))
    assert all((ep.admissible == 81).all() and not ep.filter_override.any() for ep in everything)


def test_ensemble_picks_the_max_mean_advantage_and_gates_on_novelty(nets):
    _, _, members = nets
    force = SocialForcePolicy(dt=SIM.dt)
    controller = LearnedController(policies=members, fallback=force)
    from crowdlens.eval.controllers import observation_tensors
    from crowdlens.sim.env import CrowdEnv

    obs = CrowdEnv(SIM).reset(SEEDS[:4])
    command = controller(obs)
    ego, mask = observation_tensors(obs)
    with torch.no_grad():
        q = torch.stack([m(ego, mask).q for m in members])
    advantage = q - (torch.softmax(q, 2) * q).sum(2, keepdim=True)
    expected = advantage.mean(0).argmax(1).numpy()
    np.testing.assert_array_equal(command.trace["policy_action"], expected)
    spread = q[:, np.arange(4), expected].std(0).numpy()
    np.testing.assert_allclose(command.trace["novelty"], spread, rtol=1e-6)
    gated = LearnedController(policies=members, fallback=force, gate=NoveltyGate(threshold=float(np.median(spread))))(obs)
    np.testing.assert_array_equal(gated.trace["controller"] == Controller.FALLBACK, spread >= np.median(spread))


def test_ct_is_timed_per_episode_at_batch_one(nets):
    q, _, _ = nets
    episodes = _run(LearnedController(policies=[q], fallback=SocialForcePolicy(dt=SIM.dt)))
    for ep in episodes:
        assert ep.decision_ms.shape == (min(2, ep.record.length),)
        assert np.all(ep.decision_ms > 0)


@pytest.mark.parametrize("encoder", ["sarl", "gcn"])
@pytest.mark.parametrize("rule", ["none", "gate", "filter", "novelty"])
def test_the_traced_decision_is_the_eager_one_bit_for_bit(encoder, rule):
    torch.manual_seed(1)
    members = [build_q_network(encoder, CQLConfig()).eval() for _ in range(3 if rule == "novelty" else 1)]
    ldm = LDMNetwork(latent_dim=members[0].latent_dim, n_actions=81, hidden_dims=(32, 32)).eval()
    # one state and a batch, crowd sizes around the trace's example (one state of two humans)
    inputs = [(torch.randn(b, n, 13) * 3, torch.ones(b, n, dtype=torch.bool)) for b, n in ((1, 1), (1, 4), (1, 13), (6, 3))]
    with torch.inference_mode():
        g = [ldm(members[0](ego, mask).latent) for ego, mask in inputs]
    # some states fire, some do not: the gate at the median G, the filter at the median of each state's least G
    delta = float(torch.cat([x.amin(dim=1) for x in g]).median() if rule == "filter" else torch.cat(g).median())
    gate = {"none": None, "gate": LDMGate(ldm, delta), "filter": LDMFilter(ldm, delta), "novelty": NoveltyGate(0.01)}[rule]
    controller = LearnedController(policies=members, fallback=SocialForcePolicy(dt=SIM.dt) if gate else None, gate=gate)
    fired = 0
    for ego, mask in inputs:
        with torch.inference_mode():
            eager, traced = controller.decide(ego, mask), Decision(*controller.traced(ego, mask))
        for name, x, y in zip(eager._fields, eager, traced, strict=True):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            torch.testing.assert_close(x, y, rtol=0, atol=0, equal_nan=True, msg=name)
        fired += int(eager.fires.sum())
    assert (fired > 0) == (rule != "none")
