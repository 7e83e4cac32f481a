"""Per-agent hyper-parameters (no torch here: the simulator and coordinator read configs
without loading it)."""

from __future__ import annotations

from dataclasses import dataclass, field

from node.rules.lagrange import LAGRANGE_RULES
from node.rules.registry import RULES

EPISODE_COSTS = ("episodes", "rate", "window")
COST_ADVANTAGES = ("normalize", "running")
# the learner's nested tables, [learner.NAME] in a config file
LEARNER_TABLES = ("lagrange", "trust_region", "cpo", "primal_dual", "dec_pg")


@dataclass
class LagrangeConfig:
    """λ of the Lagrangian rule ([learner.lagrange]; docs/algorithm.md). Defaults are
    MAPPO-L's: its per-minibatch rule with α_λ = 1e-7, J_c over the episodes that ended."""

    rule: str = "mappo-l"  # node/rules/lagrange.py's LAGRANGE_RULES: "mappo-l", "adam" or "pid"
    init: float = 0.78  # λ₀ (pid sets λ from its integral before the first update)
    lr: float = 1e-7  # mappo-l: α_λ per minibatch; adam: the step size per iteration
    kp: float = 0.1  # pid gains, on the error normalised by the limit
    ki: float = 0.01
    kd: float = 0.01
    max: float = 100.0  # adam and pid: λ is kept in [0, max]
    # adam and pid: when > 0, the error they step on is (J_c − d)/d clipped to ±error_clip.
    # Adam's step is scale-free, so only the clip matters: a start 20× over the limit no
    # longer fills the second moment, and an error of 0.1·d late in a run still moves λ
    error_clip: float = 0.0
    # adam and pid: an error under the limit (J_c < d) is multiplied by this. Below the limit
    # the cost reads 0 for whole stretches while the policy still keeps clear of the wall band,
    # and a λ that falls as fast as it rises comes back only after the cost has surged
    fall_scale: float = 1.0
    # J_c: "episodes", the mean cost of the episodes that ended in the rollout (MAPPO-L);
    # "rate", the mean per-step cost times the episode length, so ending early does not help;
    # "window", that rate over the last episode length of steps (several short rollouts), so
    # that J_c does not swing with the phase of the episode a rollout happens to cover
    episode_cost: str = "episodes"

    def validate(self) -> None:
        for name, value, options in (
            ("rule", self.rule, LAGRANGE_RULES),
            ("episode_cost", self.episode_cost, EPISODE_COSTS),
        ):
            if value not in options:
                raise ValueError(
                    f"learner.lagrange.{name} {value!r} is unknown; "
                    f"choose one of {', '.join(options)}"
                )
        for name in ("init", "lr", "kp", "ki", "kd", "max", "error_clip"):
            if getattr(self, name) < 0:
                raise ValueError(f"learner.lagrange.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.fall_scale <= 1:
            raise ValueError(
                f"learner.lagrange.fall_scale must lie in (0, 1] (the weight of an error under "
                f"the target), got {self.fall_scale}"
            )


@dataclass
class TrustRegionConfig:
    """The trust-region step ([learner.trust_region]; docs/algorithm.md). Defaults are
    HARL's HATRPO: the KL bound, conjugate gradient, the Fisher damping, the line search."""

    kl_threshold: float = 0.01  # δ: the mean KL(π_old ‖ π_new) a step may reach
    cg_iterations: int = 10
    cg_residual_tol: float = 1e-10
    damping: float = 0.1  # added to the Fisher matrix: (F + damping·I) v
    line_search_steps: int = 10
    accept_ratio: float = 0.5  # the improvement a step must reach, over its expected one
    backtrack: float = 0.8  # each rejected step is shrunk by this

    def validate(self) -> None:
        for name in ("kl_threshold", "cg_residual_tol", "damping"):
            if getattr(self, name) <= 0:
                raise ValueError(f"learner.trust_region.{name} must be > 0")
        for name in ("cg_iterations", "line_search_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"learner.trust_region.{name} must be >= 1")
        if not 0 < self.backtrack < 1 or not 0 <= self.accept_ratio <= 1:
            raise ValueError(
                "learner.trust_region.backtrack must lie in (0, 1) and accept_ratio in [0, 1]"
            )


@dataclass
class CPOConfig:
    """MACPO's constrained step ([learner.cpo]; docs/algorithm.md). Defaults are MACPO's
    scripts/train_mujoco.sh; conjugate gradient and the damping come from
    [learner.trust_region]."""

    kl_threshold: float = 0.0065  # δ
    line_search_steps: int = 10
    line_search_fraction: float = 0.5  # try i takes fraction_coef · line_search_fraction^i
    fraction_coef: float = 0.27
    max_step_norm: float = 0.5  # a longer step is scaled down to this norm first
    eps: float = 1e-8  # the reference's guard in its divisions

    def validate(self) -> None:
        for name in ("kl_threshold", "fraction_coef", "max_step_norm", "eps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"learner.cpo.{name} must be > 0")
        if self.line_search_steps < 1 or not 0 < self.line_search_fraction < 1:
            raise ValueError(
                "learner.cpo.line_search_steps must be >= 1 and line_search_fraction in (0, 1)"
            )


CONSTRAINTS = ("utility", "cost")


@dataclass
class PrimalDualConfig:
    """Ying et al.'s scalable primal-dual actor-critic ([learner.primal_dual];
    docs/algorithm.md). Defaults are the reference's wireless run (main_wireless.py with
    η_μ = 100 and c = 0.2, the run its figures share)."""

    # "utility": the general-utility constraint g_i = ½(1−γ)²‖λ̂_i‖² ≥ rhs on the occupancy of
    # the sending actions; "cost": the cumulative cost J_c ≤ learner.cost_limit
    constraint: str = "utility"
    rhs: float = 0.2  # c of the utility constraint
    eta_mu: float = 100.0  # μ_i = max(0, η_μ · shortfall): the dual's best response
    tau: float = 0.005  # Polyak step of the target critics, per critic step
    # over this first fraction of the run the actor's score blends from the agent's own
    # critic term (weight 1 at the start) to the κ-hop mean (the reference's first 2/3)
    own_score_fraction: float = 2 / 3

    def validate(self) -> None:
        if self.constraint not in CONSTRAINTS:
            raise ValueError(
                f"learner.primal_dual.constraint {self.constraint!r} is unknown; "
                f"choose one of {', '.join(CONSTRAINTS)}"
            )
        if self.eta_mu < 0:
            raise ValueError(f"learner.primal_dual.eta_mu must be >= 0, got {self.eta_mu}")
        for name in ("tau", "own_score_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(
                    f"learner.primal_dual.{name} must lie in [0, 1], got {getattr(self, name)}"
                )


def consensus_length(action_counts: list[int], input_dims: list[int]) -> int:
    """Values in one safe-dec-pg consensus message: a copy of the joint linear softmax
    policy (A_j × (D_j + 1) per agent j) and the tracker of its gradient, the same size."""
    return 2 * sum(a * (d + 1) for a, d in zip(action_counts, input_dims))


@dataclass
class DecPGConfig:
    """The Safe Dec-PG-style update ([learner.dec_pg]; docs/algorithm.md). The paper's
    settings are not published in what we could reach; these were chosen on wireless_5x5
    (docs/ablations.md)."""

    step: float = 0.1  # α: θ_i ← Σ_j W_ij θ_j + α·y_i (the paper's figure: 0.1 to start)
    dual_lr: float = 0.05  # β of the dual step
    perturbation: float = 0.1  # γ_0: the dual's quadratic term weighs γ_0/√r at iteration r
    lambda_init: float = 0.0
    lambda_max: float = 10.0

    def validate(self) -> None:
        for name in ("step", "dual_lr", "perturbation", "lambda_init", "lambda_max"):
            if getattr(self, name) < 0:
                raise ValueError(f"learner.dec_pg.{name} must be >= 0, got {getattr(self, name)}")
        if self.lambda_init > self.lambda_max:
            raise ValueError("learner.dec_pg.lambda_init must not exceed lambda_max")


@dataclass
class LearnerConfig:
    """Per-agent hyper-parameters; defaults are the paper's MAPPO-L runs (docs/algorithm.md)."""

    actor_lr: float = 9e-5
    critic_lr: float = 5e-3
    epochs: int = 5
    minibatches: int = 40
    clip: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    entropy_coef: float = 0.01
    max_grad_norm: float = 10.0
    hidden: int = 64
    std_x_coef: float = 1.0
    std_y_coef: float = 0.5
    huber_delta: float = 10.0
    value_clip: float = 0.2  # how far a value prediction may move per update (0: no clip)
    # the cost critic's own: clipped at ±0.2 of its old value, a prediction climbs about
    # 0.2σ per iteration into a region of new cost, and the cost advantage lags a surge
    cost_value_clip: float = 0.2
    value_coef: float = 1.0
    # the cost advantage per batch: "normalize", (A_c − mean)/std as MACPO's MAPPO-L; "running",
    # (A_c − mean)/σ̄ with σ̄² a moving average of the batches' variance
    # (node/agent/learner.py), so that a surge which triples σ(A_c) in one batch does not
    # cut the penalty per unit of cost by three
    cost_advantage: str = "normalize"
    update: str = "ppo-lag"  # the actor-update rule; a preset sets it
    cost_limit: float = 25.0  # on the episode cost (sum of per-step costs over an episode)
    lagrange: LagrangeConfig = field(default_factory=LagrangeConfig)
    trust_region: TrustRegionConfig = field(default_factory=TrustRegionConfig)
    cpo: CPOConfig = field(default_factory=CPOConfig)
    primal_dual: PrimalDualConfig = field(default_factory=PrimalDualConfig)
    dec_pg: DecPGConfig = field(default_factory=DecPGConfig)

    def validate(self) -> None:
        positive = (
            "actor_lr", "critic_lr", "gamma", "max_grad_norm", "std_x_coef", "std_y_coef",
            "value_clip", "cost_value_clip",
        )  # fmt: skip
        for name in positive:
            if getattr(self, name) < 0:
                raise ValueError(f"learner.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("epochs", "minibatches", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"learner.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("learner.gamma and learner.gae_lambda must lie in [0, 1]")
        for name, options in (
            ("cost_advantage", COST_ADVANTAGES),
            ("update", tuple(RULES)),
        ):
            if getattr(self, name) not in options:
                raise ValueError(
                    f"learner.{name} {getattr(self, name)!r} is unknown; "
                    f"choose one of {', '.join(options)}"
                )
        self.lagrange.validate()
        self.trust_region.validate()
        self.cpo.validate()
        self.primal_dual.validate()
        self.dec_pg.validate()
