"""The actor-update seam: a rule is PPO-clip plus the hooks it overrides."""

import os

import numpy as np
import pytest
import torch

from coordinator.presets import PRESETS
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from node.agent.actors import GaussianActor
from node.agent.config import LearnerConfig
from node.rules.lagrange import Lagrangian, MappoLLambda, PidLambda
from node.rules.registry import LEARNER_INPUTS, PHASE_KINDS, RULES, make_update_rule
from node.rules.trust_region import HATRPO
from node.rules.update import PPOClip, PPOLagrangian, ScorePolicyGradient
from tests import toy_rule
from tests.batches import ACT, OBS, N, random_batch
from tests.cluster_util import ROOT, cfg, deterministic


def _run(rule, lagrange: Lagrangian, factor=None) -> tuple[np.ndarray, dict, list]:
    cfg = rule.cfg
    torch.manual_seed(0)
    actor = GaussianActor(OBS, ACT, cfg)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    rng = np.random.default_rng(1)
    minibatches = [torch.from_numpy(rng.permutation(N)[:16]) for _ in range(8)]
    ratio, stats = rule.update(actor, opt, random_batch(), factor, minibatches, lagrange)
    return ratio, stats, [p.detach().clone() for p in actor.parameters()]


def test_registry_names_every_rule_once_and_every_preset_runs_a_rule_of_its_scheme():
    names = ("ppo", "ppo-lag", "hatrpo", "macpo", "primal-dual", "safe-dec-pg")
    assert tuple(RULES) == names
    for spec in RULES.values():  # every class a spec names exists
        assert spec.update_class() and spec.learner_class()
        assert all(kind in PHASE_KINDS for _, kind in spec.phases)
        assert set(spec.learner_inputs) <= set(LEARNER_INPUTS)
    for name, preset in PRESETS.items():
        assert preset.networked == RULES[preset.update].networked, name
    assert isinstance(make_update_rule(LearnerConfig(update="primal-dual")), ScorePolicyGradient)
    assert isinstance(make_update_rule(LearnerConfig(update="hatrpo")), HATRPO)
    assert isinstance(make_update_rule(LearnerConfig(update="ppo-lag")), PPOLagrangian)
    assert type(make_update_rule(LearnerConfig(update="ppo"))) is PPOClip
    with pytest.raises(ValueError, match="learner.update 'trpo' is unknown"):
        LearnerConfig(update="trpo").validate()


def test_lagrangian_rule_with_lambda_held_at_zero_is_ppo():
    cfg = LearnerConfig()
    ppo = _run(PPOClip(cfg), MappoLLambda(value=0.0, lr=0.0))
    lag = _run(PPOLagrangian(cfg), MappoLLambda(value=0.0, lr=0.0))
    np.testing.assert_array_equal(ppo[0], lag[0])
    for a, b in zip(ppo[2], lag[2]):
        assert torch.equal(a, b)


def test_lagrangian_rule_moves_lambda_and_changes_the_step():
    cfg = LearnerConfig()
    lagrange = MappoLLambda(value=1.0, lr=0.5)
    _, _, lag_params = _run(PPOLagrangian(cfg), lagrange)
    # J_c = 40 over the limit of 25: λ rises from 1.0 (8 minibatch steps)
    assert lagrange.value > 1.0
    _, _, ppo_params = _run(PPOClip(cfg), MappoLLambda(value=1.0, lr=0.5))
    assert any(not torch.equal(a, b) for a, b in zip(lag_params, ppo_params))


def test_factor_weights_the_surrogate():
    cfg = LearnerConfig()
    ones = _run(PPOClip(cfg), MappoLLambda(), factor=np.ones(N))
    none = _run(PPOClip(cfg), MappoLLambda(), factor=None)
    np.testing.assert_array_equal(ones[0], none[0])
    # M = 0 on half the samples takes them out of the objective: a different step
    half = _run(PPOClip(cfg), MappoLLambda(), factor=np.repeat([0.0, 1.0], N // 2))
    assert not np.array_equal(half[0], none[0])
    assert set(none[1]) == {"actor_loss", "entropy", "kl"}


def test_adaptive_rules_scale_the_lagrangian_advantage_by_one_plus_lambda():
    rule = PPOLagrangian(LearnerConfig())
    reward, cost = torch.tensor([1.0, -2.0]), torch.tensor([0.5, 1.0])
    paper = MappoLLambda(value=3.0)
    adaptive = PidLambda(value=3.0)
    torch.testing.assert_close(rule.advantage(reward, cost, paper), reward - 3.0 * cost)
    torch.testing.assert_close(rule.advantage(reward, cost, adaptive), (reward - 3.0 * cost) / 4)


def test_an_unknown_cost_advantage_is_refused():
    with pytest.raises(ValueError, match="learner.cost_advantage 'center' is unknown"):
        LearnerConfig(cost_advantage="center").validate()


class _Seen(PPOLagrangian):
    """PPO-Lagrangian that records the λ each minibatch's advantage is weighed with."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.lambdas = []

    def advantage(self, reward, cost, lagrange):
        self.lambdas.append(lagrange.value)
        return super().advantage(reward, cost, lagrange)


@pytest.mark.parametrize("rule", [PPOLagrangian, HATRPO])
def test_an_adaptive_lambda_moves_on_this_rollouts_cost_before_the_actor_learns(rule):
    """The actor of an iteration weighs the cost with λ stepped on J_c of the same rollout
    (OmniSafe's order), not with the previous rollout's λ."""
    seen_cls = type("Seen", (_Seen, rule), {}) if rule is HATRPO else _Seen
    seen = seen_cls(LearnerConfig())
    lagrange = PidLambda(value=0.0)
    _run(seen, lagrange)  # J_c = 40 over the limit of 25
    expected = PidLambda(value=0.0)
    expected.iteration_step(40.0, LearnerConfig().cost_limit)
    assert expected.value > 0
    assert seen.lambdas and set(seen.lambdas) == {expected.value}
    assert lagrange.value == expected.value  # one step per iteration, not a second after


def test_mappo_l_keeps_its_per_minibatch_step_after_each_minibatch():
    seen = _Seen(LearnerConfig())
    lagrange = MappoLLambda(value=1.0, lr=0.5)
    _run(seen, lagrange)
    assert seen.lambdas[0] == 1.0  # the first minibatch sees λ₀
    assert len(set(seen.lambdas)) == len(seen.lambdas)  # a new λ for every minibatch
    assert lagrange.value != seen.lambdas[-1]  # and a step after the last one


def test_a_running_cost_scale_keeps_a_surge_in_its_units():
    """cost_advantage = "running" divides the centred A_c by the batch's σ̄ (a moving
    average), not by the batch's own σ: a batch whose A_c is three times as spread keeps
    three times the weight, where per-batch normalisation gives both unit scale."""
    rule = PPOClip(LearnerConfig(cost_advantage="running"))
    calm, surge = random_batch(), random_batch()
    surge.cost_advantage = 3 * calm.cost_advantage
    calm.cost_scale = surge.cost_scale = float(np.std(calm.cost_advantage))
    _, _, c_calm = rule.weights(calm, None)
    _, _, c_surge = rule.weights(surge, None)
    torch.testing.assert_close(c_surge, 3 * c_calm)
    torch.testing.assert_close(c_calm.std(unbiased=False), torch.tensor(1.0), rtol=1e-4, atol=0)
    normal = PPOClip(LearnerConfig())
    torch.testing.assert_close(normal.weights(surge, None)[2], normal.weights(calm, None)[2])


@pytest.mark.cluster
def test_a_new_rule_is_one_module_and_one_registry_line_on_both_transports(tmp_path, monkeypatch):
    """tests/toy_rule.py's rule, registered by one RuleSpec (and a preset that names it) in
    this process and, through a sitecustomize on PYTHONPATH, in every process the cluster
    starts: it trains on both transports with the same numbers, and they are its own."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(toy_rule.REGISTER)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), str(ROOT)]))
    exec(toy_rule.REGISTER, {})
    try:
        runs = {}
        for transport in ("zenoh", "inproc"):
            start_run(cfg(transport, preset="sign-happo"), tmp_path / transport).run(progress=False)
            runs[transport] = deterministic(RunDir(tmp_path / transport).read_metrics())
        start_run(cfg("inproc", preset="happo"), tmp_path / "happo").run(progress=False)
        happo = deterministic(RunDir(tmp_path / "happo").read_metrics())
    finally:
        RULES.pop("sign-ppo")
        PRESETS.pop("sign-happo")
    assert runs["zenoh"] == runs["inproc"]
    assert runs["inproc"] != happo
