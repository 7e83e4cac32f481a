"""The named baselines (presets: an update scheme, a rule, κ and the settings they run with)
and the profiles (the learner settings beneath the config file and --set)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Preset:
    """A named baseline: how agents update (``scheme``: sequential, passing the factor M
    along the token; simultaneous; or networked, simultaneous with values exchanged between
    κ-hop neighbours), the actor-update rule (``update``, a name in node/rules/registry.py),
    κ (None: the user's κ; "diameter": the graph diameter, i.e. a global view), and the settings it
    runs with: over the profile's, beneath the task's, the config file and --set (the
    reference's, where the profile's were tuned for another algorithm)."""

    scheme: str
    update: str
    kappa: int | str | None
    summary: str
    settings: dict = field(default_factory=dict, compare=False)

    @property
    def sequential(self) -> bool:
        return self.scheme == "sequential"

    @property
    def networked(self) -> bool:
        return self.scheme == "networked"

    @property
    def simultaneous(self) -> bool:
        return self.scheme == "simultaneous"


PRIMAL_DUAL_SETTINGS = {
    "steps": 800 * 16 * 12,
    "rollout_length": 12,
    "epochs": 1,
    "minibatches": 1,
    "actor_lr": 5e-4,
    "critic_lr": 5e-4,
    "max_grad_norm": 1.0,
    # the reference's actor and critics have layers of 256 and 64 units; at our default 64
    # the return reached 2.5 by the end where 256 reaches it in 40% of the run
    "hidden": 256,
}

# MACPO's scripts/train_mujoco.sh: one epoch of 40 minibatches (--ppo_epoch 1
# --num_mini_batch 40), each minibatch one constrained step
MACPO_SETTINGS = {"epochs": 1, "minibatches": 40}

# Safe Dec-PG publishes no settings we could reach; the primal-dual run's budget and
# rollouts, so that the two networked presets compare at one cost
DEC_PG_SETTINGS = {"steps": 800 * 16 * 12, "rollout_length": 12}

PRESETS: dict[str, Preset] = {
    "scal-mappo-l": Preset("sequential", "ppo-lag", None, "κ-hop sequential MAPPO-Lagrangian"),
    "mappo-l": Preset("sequential", "ppo-lag", "diameter", "Scal-MAPPO-L with κ = diameter"),
    "ippo-l": Preset("sequential", "ppo-lag", 0, "Scal-MAPPO-L with κ = 0"),
    "happo": Preset("sequential", "ppo", "diameter", "sequential updates, no Lagrangian"),
    "mappo": Preset("simultaneous", "ppo", "diameter", "simultaneous updates, global view"),
    "ippo": Preset("simultaneous", "ppo", 0, "simultaneous updates, local view"),
    "hatrpo": Preset("sequential", "hatrpo", "diameter", "sequential trust-region steps"),
    "macpo": Preset(
        "sequential",
        "macpo",
        "diameter",
        "sequential constrained (CPO) steps",
        settings=MACPO_SETTINGS,
    ),
    "scal-macpo": Preset("sequential", "macpo", None, "κ-hop MACPO", settings=MACPO_SETTINGS),
    # main_wireless.py: 800 updates of 15 twelve-step trajectories (ours: one episode of each
    # of the 16 copies), one critic and one actor step per update, lr 5e-4, gradients
    # clipped at 1
    "primal-dual-ac": Preset(
        "networked",
        "primal-dual",
        None,
        "κ-hop primal-dual actor-critic (Ying et al.)",
        settings=PRIMAL_DUAL_SETTINGS,
    ),
    # the same on the cumulative cost that the MAPPO-L family constrains (J_c ≤ d)
    "primal-dual-ac-cost": Preset(
        "networked",
        "primal-dual",
        None,
        "primal-dual-ac on the cumulative cost",
        settings={**PRIMAL_DUAL_SETTINGS, "primal_dual": {"constraint": "cost"}},
    ),
    # each agent keeps a copy of the joint policy, so it needs the global state and the
    # joint action (κ = diameter); the copies mix between graph neighbours only
    "safe-dec-pg": Preset(
        "networked",
        "safe-dec-pg",
        "diameter",
        "decentralised primal-dual PG with gradient tracking (Safe Dec-PG-style)",
        settings=DEC_PG_SETTINGS,
    ),
}


# Settings under the config file and --set, by profile: run settings (RunConfig fields),
# learner settings, and "lagrange" for [learner.lagrange]. "paper" is MACPO's scripts for
# MAPPO-L (the defaults: 16 x 1000-step rollouts, actor lr 9e-5, 40 minibatches, σ₀ 0.366,
# λ moving by α_λ = 1e-7, so that the cost acts as a fixed penalty). "default" is what the
# sweep of docs/ablations.md chose: a smaller σ₀ (std_y_coef 0.3: 0.22), a larger actor lr
# with minibatches of 1000 samples, 1000-step rollouts (the paper's, one episode: 250 did not
# hold the limit over 2e6 steps), and a Lagrangian that enforces the limit: λ an integral of
# the clipped error that falls at a quarter of the rate it rises (docs/ablations.md, rows 2
# and 10).
PROFILES: dict[str, dict] = {
    "paper": {},
    "default": {
        "rollout_length": 1000,
        "actor_lr": 5e-4,
        "minibatches": 16,
        "std_y_coef": 0.3,
        "lagrange": {
            "rule": "pid",
            "episode_cost": "window",
            # a rule's own settings go with the rule the file or --set chose, so that a
            # run made with `rule = "adam"` loads back as it ran
            "pid": {"kp": 0.0, "ki": 0.1, "kd": 0.0, "error_clip": 1.0, "fall_scale": 0.25},
            "adam": {"lr": 0.14},
        },
    },
}
