"""The trust-region rules (node/rules/trust_region.py): conjugate gradient, the Fisher-vector
product, a HATRPO step that keeps the KL bound, and the hatrpo preset end to end: the Zenoh
cluster equals the in-process trainer bit for bit, and a resumed run equals an unbroken one."""

import numpy as np
import pytest
import torch

from coordinator.config import load_config
from coordinator.rundir import RunDir
from coordinator.runners import resume_run, start_run
from node.agent.actors import CategoricalActor, GaussianActor
from node.agent.config import LearnerConfig
from node.rules.lagrange import MappoLLambda
from node.rules.trust_region import (
    HATRPO,
    MACPO,
    conjugate_gradient,
    cpo_step,
    fisher_vector_product,
    flat,
    set_flat,
)
from tests.batches import ACT, OBS, N, random_batch
from tests.cluster_util import cfg, deterministic


def test_conjugate_gradient_solves_a_symmetric_positive_definite_system():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(12, 12, generator=g, dtype=torch.float64)
    a = q @ q.T + 12 * torch.eye(12, dtype=torch.float64)
    b = torch.randn(12, generator=g, dtype=torch.float64)
    x = conjugate_gradient(lambda v: v @ a, b, iterations=12, tol=1e-20)
    assert torch.allclose(a @ x, b, atol=1e-9)
    assert torch.allclose(x, torch.linalg.solve(a, b), atol=1e-9)


def test_conjugate_gradient_on_rows_solves_each_row_as_alone():
    """Rows solved together take the steps each takes alone, a row that has converged
    stopping where it would alone (the second right-hand side is an eigenvector: one
    step)."""
    g = torch.Generator().manual_seed(1)
    q = torch.randn(12, 12, generator=g, dtype=torch.float64)
    a = q @ q.T + 12 * torch.eye(12, dtype=torch.float64)
    eigenvector = torch.linalg.eigh(a)[1][:, 0]
    b = torch.stack([torch.randn(12, generator=g, dtype=torch.float64), eigenvector])
    both = conjugate_gradient(lambda v: v @ a, b, iterations=5, tol=1e-20)
    for row, together in zip(b, both):
        alone = conjugate_gradient(lambda v: v @ a, row, iterations=5, tol=1e-20)
        assert torch.allclose(together, alone, rtol=1e-12, atol=1e-14)
    assert torch.allclose(a @ both[1], b[1], atol=1e-12)


def _double_backward_fisher(actor, obs, v):
    """The Hessian of the mean KL(π_now ‖ π) at π_now times v, by autograd's double
    backward (how MACPO's and HARL's code compute it)."""
    params = list(actor.parameters())
    kl = actor.kl_from(actor.snapshot(obs), obs).mean()
    grad = flat(torch.autograd.grad(kl, params, create_graph=True))
    return flat(torch.autograd.grad(grad @ v, params))


@pytest.mark.parametrize("kind", ["gaussian", "categorical", "linear"])
def test_the_gauss_newton_fisher_product_is_the_double_backward_hessian(kind):
    """node/rules/fisher.py's J and Jᵀ by hand give autograd's Hessian of the KL to rounding,
    for each of several vectors at once."""
    torch.manual_seed(1)
    cfg = LearnerConfig(hidden=8, update="safe-dec-pg" if kind == "linear" else "ppo")
    actor = GaussianActor(OBS, ACT, cfg) if kind == "gaussian" else CategoricalActor(OBS, 4, cfg)
    actor.double()
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    obs = torch.randn(32, OBS, dtype=torch.float64)
    size = flat(actor.parameters()).numel()
    vs = torch.randn(3, size, dtype=torch.float64)
    together = fisher_vector_product(actor, obs, damping=0.0)(vs)
    for v, fv in zip(vs, together):
        assert torch.allclose(fv, _double_backward_fisher(actor, obs, v), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", ["gaussian", "categorical"])
def test_the_fisher_vector_product_is_the_hessian_of_the_kl(kind):
    """(F v) against central differences of ∇KL(π_now ‖ π_θ) along v."""
    torch.manual_seed(0)
    cfg = LearnerConfig(hidden=8)
    actor = GaussianActor(OBS, ACT, cfg) if kind == "gaussian" else CategoricalActor(OBS, 4, cfg)
    actor.double()
    obs = torch.randn(32, OBS, dtype=torch.float64)
    with torch.no_grad():  # away from the zero-mean start, where the mean head is tiny
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    params = list(actor.parameters())
    start = flat(params).detach().clone()
    now = actor.snapshot(obs)
    v = torch.randn(start.numel(), dtype=torch.float64)
    fv = fisher_vector_product(actor, obs, damping=0.0)(v)

    def kl_grad(at):
        set_flat(actor, at)
        return flat(torch.autograd.grad(actor.kl_from(now, obs).mean(), params))

    eps = 1e-5
    numeric = (kl_grad(start + eps * v) - kl_grad(start - eps * v)) / (2 * eps)
    set_flat(actor, start)
    assert torch.allclose(fv, numeric, rtol=1e-4, atol=1e-7)
    damped = fisher_vector_product(actor, obs, damping=0.1)(v)
    assert torch.allclose(damped, fv + 0.1 * v, atol=1e-10)


@pytest.mark.parametrize("delta", [0.01, 0.001])
def test_a_hatrpo_step_improves_the_surrogate_within_the_kl_bound(delta):
    cfg = LearnerConfig(update="hatrpo")
    cfg.trust_region.kl_threshold = delta
    rule = HATRPO(cfg)
    torch.manual_seed(0)
    actor = GaussianActor(OBS, ACT, cfg)
    batch = random_batch()
    # the old log-probabilities are the actor's own, as after a real rollout
    batch.logp = actor.log_prob(batch.obs, batch.actions).detach()
    old = actor.snapshot(batch.obs)
    before = [p.detach().clone() for p in actor.parameters()]
    factor = np.random.default_rng(3).uniform(0.8, 1.2, N)
    ratio, stats = rule.update(actor, None, batch, factor, [], MappoLLambda(0.0))
    kl = float(actor.kl_from(old, batch.obs).mean().detach())
    assert stats["step_accepted"] == 1.0 and 0 < kl <= delta and stats["kl"] == pytest.approx(kl)
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters()))
    with torch.no_grad():
        r = torch.exp(actor.log_prob(batch.obs, batch.actions) - batch.logp)
    assert np.allclose(ratio, r.numpy())
    m = torch.tensor(factor, dtype=torch.float32)
    adv = (batch.reward_advantage - batch.reward_advantage.mean()) / (
        batch.reward_advantage.std(ddof=1) + 1e-8
    )
    improved = float((m * r * torch.tensor(adv, dtype=torch.float32)).mean())
    assert improved > float((m * torch.tensor(adv, dtype=torch.float32)).mean())


def test_a_batch_without_signal_leaves_the_policy_as_it_was():
    cfg = LearnerConfig(update="hatrpo")
    torch.manual_seed(0)
    actor = GaussianActor(OBS, ACT, cfg)
    batch = random_batch()
    batch.logp = actor.log_prob(batch.obs, batch.actions).detach()
    batch.reward_advantage[:] = 1.5  # normalised: all zero, so no gradient and no direction
    before = [p.detach().clone() for p in actor.parameters()]
    _, stats = HATRPO(cfg).update(actor, None, batch, None, [], MappoLLambda(0.0))
    assert stats["step_accepted"] == 0.0 and stats["kl"] == 0.0
    assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters()))


HATRPO_RUN = {"preset": "hatrpo", "task": "manyagent_ant_3x2", "rollout_length": 100}


@pytest.mark.cluster
def test_hatrpo_on_the_cluster_equals_in_process(tmp_path):
    runs = {}
    for transport in ("inproc", "zenoh"):
        start_run(cfg(transport, steps=1200, **HATRPO_RUN), tmp_path / transport).run(
            progress=False
        )
        runs[transport] = deterministic(RunDir(tmp_path / transport).read_metrics())
    assert runs["inproc"] == runs["zenoh"]
    assert {r["step_accepted.0"] for r in runs["inproc"]} <= {"0.0", "1.0"}


def test_hatrpo_resumed_equals_unbroken(tmp_path):
    whole = start_run(cfg("inproc", steps=1200, **HATRPO_RUN), tmp_path / "whole")
    whole.run(progress=False)
    cut = start_run(cfg("inproc", steps=800, **HATRPO_RUN), tmp_path / "cut")
    cut.run(progress=False)
    resume_run(tmp_path / "cut", steps=1200).run(progress=False)
    got = deterministic(RunDir(tmp_path / "cut").read_metrics())
    assert got == deterministic(RunDir(tmp_path / "whole").read_metrics())


# --- MACPO: CPO's dual on constructed g, b, c with H = I (so u = g, v = b), δ = 0.5

E1, E2 = (
    torch.tensor([1.0, 0.0], dtype=torch.float64),
    torch.tensor([0.0, 1.0], dtype=torch.float64),
)


def solve(g, b, c, delta=0.5):
    return cpo_step(g, b, g, b, c, delta, eps=1e-8)


def test_cpo_with_the_constraint_inactive_takes_the_trust_region_step():
    sol = solve(E1, E2, c=-2.0)  # feasible, and the boundary lies outside the trust region
    assert sol.case == 3 and sol.nu == 0.0 and sol.lam == pytest.approx(1.0)
    assert torch.allclose(sol.step, E1, atol=1e-7)  # ½|x|² = δ along g
    plain = solve(E1, torch.zeros(2, dtype=torch.float64), c=-1.0)  # no cost gradient
    assert plain.case == 4 and torch.allclose(plain.step, E1, atol=1e-7)


def test_cpo_infeasible_beyond_reach_recovers_along_the_cost_gradient_only():
    sol = solve(E1, E2, c=2.0)  # bᵀx + 2 ≤ 0 needs |x| ≥ 2, the trust region has |x| ≤ 1
    assert sol.case == 0 and sol.lam == 0.0 and sol.nu == pytest.approx(1.0)
    assert torch.allclose(sol.step, -E2, atol=1e-7)  # √(2δ/s) against b


def test_cpo_infeasible_within_reach_lands_on_both_boundaries():
    sol = solve(E1, E2, c=0.5)
    # by hand: A = q − r²/s = 1, B = 2δ − c²/s = 0.75, λ = √(A/B) = 1.1547,
    # ν = (λc − r)/s = 0.5774, x = (g − νb)/λ = (0.866, −0.5)
    assert sol.case == 1
    assert sol.lam == pytest.approx(2 / np.sqrt(3), rel=1e-6)
    assert sol.nu == pytest.approx(1 / np.sqrt(3), rel=1e-6)
    assert torch.allclose(sol.step, torch.tensor([np.sqrt(3) / 2, -0.5], dtype=torch.float64))
    assert float(E2 @ sol.step) + 0.5 == pytest.approx(0.0, abs=1e-6)  # on the constraint
    assert 0.5 * float(sol.step @ sol.step) == pytest.approx(0.5, rel=1e-6)  # on the KL bound


def test_cpo_feasible_with_the_boundary_in_reach_keeps_to_the_safe_side():
    g = torch.tensor([1.0, 1.0], dtype=torch.float64) / np.sqrt(2)  # reward and cost aligned
    sol = solve(g, E2, c=-0.5)
    # the unconstrained step g would reach x₂ = 0.707 > 0.5; by hand (KKT on the unit
    # disk): x = (0.866, 0.5), λ = 0.8165, ν = 0.2989
    assert sol.case == 2
    assert sol.lam == pytest.approx(np.sqrt(2 / 3), rel=1e-6)
    assert sol.nu == pytest.approx(1 / np.sqrt(2) - np.sqrt(2 / 3) / 2, rel=1e-6)
    assert torch.allclose(sol.step, torch.tensor([np.sqrt(3) / 2, 0.5], dtype=torch.float64))


def test_a_macpo_update_keeps_the_kl_bound_on_every_minibatch():
    cfg = LearnerConfig(update="macpo")
    torch.manual_seed(0)
    actor = GaussianActor(OBS, ACT, cfg)
    batch = random_batch(episode_cost=400.0)  # far over the limit: the cost must come down
    batch.logp = actor.log_prob(batch.obs, batch.actions).detach()
    rng = np.random.default_rng(1)
    minibatches = [torch.from_numpy(rng.permutation(N)[:32]) for _ in range(4)]
    old = actor.snapshot(batch.obs)
    ratio, stats = MACPO(cfg).update(actor, None, batch, None, minibatches, MappoLLambda(0))
    assert stats["step_accepted"] > 0 and stats["cpo_case"] in (0.0, 1.0)  # infeasible
    assert ratio.shape == (N,) and np.isfinite(ratio).all()
    assert float(actor.kl_from(old, batch.obs).mean().detach()) < 4 * cfg.cpo.kl_threshold


MACPO_RUN = {**HATRPO_RUN, "preset": "scal-macpo", "kappa": 1}


@pytest.mark.cluster
def test_scal_macpo_on_the_cluster_equals_in_process(tmp_path):
    runs = {}
    for transport in ("inproc", "zenoh"):
        start_run(cfg(transport, steps=1200, **MACPO_RUN), tmp_path / transport).run(progress=False)
        runs[transport] = deterministic(RunDir(tmp_path / transport).read_metrics())
    assert runs["inproc"] == runs["zenoh"]


def test_scal_macpo_resumed_equals_unbroken(tmp_path):
    start_run(cfg("inproc", steps=1200, **MACPO_RUN), tmp_path / "whole").run(progress=False)
    start_run(cfg("inproc", steps=800, **MACPO_RUN), tmp_path / "cut").run(progress=False)
    resume_run(tmp_path / "cut", steps=1200).run(progress=False)
    got = deterministic(RunDir(tmp_path / "cut").read_metrics())
    assert got == deterministic(RunDir(tmp_path / "whole").read_metrics())


def test_macpo_runs_its_scripts_epochs_and_minibatches_unless_told_otherwise():
    """MACPO's train_mujoco.sh: --ppo_epoch 1 --num_mini_batch 40, over the profile's."""
    ran = load_config(None, {"preset": "macpo"}).learner
    assert (ran.epochs, ran.minibatches) == (1, 40)
    told = load_config(None, {"preset": "scal-macpo", "learner.minibatches": 8}).learner
    assert (told.epochs, told.minibatches) == (1, 8)
    assert load_config(None, {"preset": "mappo-l"}).learner.epochs == 5
