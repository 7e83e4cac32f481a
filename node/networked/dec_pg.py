"""Safe Dec-PG-style decentralised primal-dual policy gradient with gradient tracking, after
Lu, Zhang, Chen, Başar and Horesh (AAAI 2021), *reconstructed*: the paper's update rules
were out of reach, so this is the template its abstract describes (docs/algorithm.md,
"safe-dec-pg", says what is ours).

Every agent i holds a copy θ_i of the *joint* policy's parameters (one linear softmax
policy per agent on the global state), a tracker y_i of the network's mean gradient, and
its own multiplier λ_i. Agent j acts with the j-th block of its own copy. Per iteration:

1. the agents exchange their actions of the rollout (the gradient of the joint policy
   needs the joint action);
2. agent i estimates ĝ_i, the policy gradient at θ_i of its local Lagrangian
   J_i^R(θ) − λ_i (J_i^C(θ) − d) − (γ_r/2) λ_i², from its own reward and cost;
3. it sends (θ_i, y_i) to its neighbours on the communication graph and mixes theirs with
   Metropolis weights W: y_i ← Σ_j W_ij y_j + ĝ_i − ĝ_i^prev, θ_i ← Σ_j W_ij θ_j + α y_i;
4. λ_i ← clip((1 − β γ_r) λ_i + β (Ĵ_i^C − d), 0, λ_max), γ_r = γ_0 / √r (the quadratic
   perturbation that makes the dual step strongly concave).
"""

from __future__ import annotations

import numpy as np
import torch

from node.agent.config import consensus_length
from node.networked.base import Exchange, NetworkedLearner
from node.networked.tracking import metropolis_weights


def softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def to_go(signal: np.ndarray, done: np.ndarray, gamma: float) -> np.ndarray:
    """Σ_{k ≥ t} γ^{k−t} x_k within each episode, per copy ([T, B]); an episode the rollout
    cuts is summed to the rollout's end."""
    out = np.zeros_like(signal, dtype=np.float64)
    acc = np.zeros(signal.shape[1])
    for t in range(signal.shape[0] - 1, -1, -1):
        acc = signal[t] + gamma * acc * (1.0 - done[t])
        out[t] = acc
    return out


def policy_gradient(
    theta: np.ndarray, features: np.ndarray, actions: np.ndarray, psi: np.ndarray, episodes: float
) -> np.ndarray:
    """The REINFORCE gradient of every agent's block of a joint linear softmax policy:
    Σ_samples ψ · ∇ log π^j(a_j | s) per block, per episode. ``theta`` [N, A, D+1],
    ``features`` [n, D+1] (the state and a 1), ``actions`` [N, n], ``psi`` [n]."""
    probs = softmax(np.einsum("nd,jad->jna", features, theta))
    score, taken = -probs, actions[..., None]
    np.put_along_axis(score, taken, np.take_along_axis(score, taken, -1) + 1.0, -1)
    return np.einsum("jna,n,nd->jad", score, psi, features) / max(episodes, 1e-12)


class SafeDecPGLearner(NetworkedLearner):
    """A Learner whose policy is its block of a joint linear softmax policy of which it
    keeps a copy. It keeps the Learner's buffer and J_c; its torch actor and critics are
    not used. ``neighbours``: N_i^κ (whose actions it receives); ``links``: every agent's
    closed neighbourhood on the communication graph (whose copies it mixes)."""

    def __init__(
        self, *args, neighbours: tuple[int, ...], links: tuple[tuple[int, ...], ...], **kwargs
    ):
        """The Learner's arguments (``agent, obs_dim, action_space, cfg, seed, ...``)."""
        n = len(links)
        if tuple(neighbours) != tuple(range(n)):
            raise ValueError(
                "safe-dec-pg needs the global state and the joint action: run it with "
                "κ = the graph diameter (its preset's)"
            )
        super().__init__(*args, neighbours=neighbours, **kwargs)
        agent, obs_dim, cfg, seed = self.agent, self.obs_dim, self.cfg, self.seed
        self.links = links
        self.weights = metropolis_weights(links, agent)
        shape = (n, self.n_actions, obs_dim + 1)
        assert 2 * int(np.prod(shape)) == consensus_length([self.n_actions] * n, [obs_dim] * n)
        # every copy starts at the same point (the uniform policy): consensus from the start
        self.theta = np.zeros(shape)
        self.tracker = np.zeros(shape)  # y_i, the tracked mean gradient
        self.last_gradient = np.zeros(shape)  # ĝ_i of the previous iteration
        self.lam = cfg.dec_pg.lambda_init
        self.rounds = 0  # r, the iterations done
        self.act_rng = np.random.default_rng([seed, 3])
        self._sync_actor()

    # ------------------------------------------------------------------ rollout

    def _own_policy(self, features: np.ndarray) -> np.ndarray:
        """π^i(· | s) of this agent's block of its copy, per row of [s, 1]."""
        return softmax(features @ self.theta[self.agent].T)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        probs = self._own_policy(np.concatenate([obs, np.ones((len(obs), 1))], axis=1))
        u = self.act_rng.random(len(obs))
        action = np.minimum((probs.cumsum(axis=1) < u[:, None]).sum(axis=1), self.n_actions - 1)
        logp = np.log(probs[np.arange(len(obs)), action])
        return action.astype(np.int64)[:, None], logp.astype(np.float32)

    def prepare(self, last_obs: np.ndarray) -> None:
        if not self.buffer.full:
            raise RuntimeError(f"rollout has {self.buffer.t} of {self.buffer.steps} steps")
        d = self.buffer.data
        T, B = d.rewards.shape
        self._data = {
            "features": np.concatenate(
                [d.obs.reshape(T * B, -1), np.ones((T * B, 1), np.float32)], axis=1
            ).astype(np.float64),
            "actions": d.actions.reshape(T * B).astype(np.int64),
            "rewards": d.rewards.astype(np.float64),
            "costs": d.costs.astype(np.float64),
            "done": d.done.astype(np.float64),
            "episode_cost": self.episode_cost(),
        }

    def own_actions(self) -> np.ndarray:
        return self._data["actions"]

    # ------------------------------------------------------------------ the update

    def sources(self, phase: str) -> tuple[int, ...]:
        """Whose message of ``phase`` this agent needs (itself included)."""
        return self.links[self.agent] if phase == "consensus" else self.neighbours

    def exchange(self, progress: float) -> Exchange:
        """This agent's update of one iteration as a coroutine (node/networked/primal_dual.py's
        protocol): it yields (phase, what it sends) and is sent {j: what j sent}."""
        actions = yield "actions", self.own_actions()
        gradient = self.local_gradient(np.stack([actions[j] for j in range(len(self.links))]))
        copies = yield "consensus", np.concatenate([self.theta.ravel(), self.tracker.ravel()])
        return self.mix(copies, gradient)

    def local_gradient(self, joint_actions: np.ndarray) -> np.ndarray:
        """ĝ_i at θ_i: the gradient of J_i^R − λ_i J_i^C, each from its to-go sums with the
        mean over the copies at the same step as the baseline."""
        data, cfg = self._data, self.cfg
        reward = to_go(data["rewards"], data["done"], cfg.gamma)
        cost = to_go(data["costs"], data["done"], 1.0)
        psi = (reward - reward.mean(axis=1, keepdims=True)) - self.lam * (
            cost - cost.mean(axis=1, keepdims=True)
        )
        episodes = psi.size / self.episode_length
        return policy_gradient(
            self.theta, data["features"], joint_actions, psi.reshape(-1), episodes
        )

    def mix(self, copies: dict[int, np.ndarray], gradient: np.ndarray) -> dict:
        """The consensus and tracking step on the neighbours' (θ_j, y_j), then the dual
        step; the statistics."""
        rule = self.update_rule
        theta, self.tracker = rule.step(self.weights, copies, gradient, self.last_gradient)
        disagreement = max(
            float(np.abs(copies[j][: theta.size] - copies[self.agent][: theta.size]).max())
            for j in self.weights
        )
        features = self._data["features"]
        before = self._own_policy(features)
        self.theta, self.last_gradient = theta, gradient
        self.rounds += 1
        jc = self._data["episode_cost"]
        self.lam = rule.dual_step(self.lam, jc, self.rounds)
        self._sync_actor()
        probs = self._own_policy(features)
        log_probs = np.log(np.maximum(probs, 1e-12))
        kl = (before * (np.log(np.maximum(before, 1e-12)) - log_probs)).sum(axis=1).mean()
        return {
            "lambda": self.lam,
            "episode_cost_jc": jc,
            "entropy": float(-(probs * log_probs).sum(axis=1).mean()),
            "kl": float(kl),  # of this agent's own policy, over the rollout's states
            "gradient_norm": float(np.linalg.norm(gradient)),
            "tracker_norm": float(np.linalg.norm(self.tracker)),
            "disagreement": disagreement,
        }

    def _sync_actor(self) -> None:
        """The torch actor (a linear softmax: what ``safehop eval`` loads) set to this
        agent's block of its copy."""
        block = torch.from_numpy(self.theta[self.agent].astype(np.float32))
        layer = self.actor.logits
        with torch.no_grad():
            layer.weight.copy_(block[:, :-1])
            layer.bias.copy_(block[:, -1])

    # ------------------------------------------------------------------ checkpoints

    def actor_state(self) -> dict:
        return {
            **super().actor_state(),
            "dec_pg": {
                "theta": self.theta.copy(),
                "tracker": self.tracker.copy(),
                "last_gradient": self.last_gradient.copy(),
                "lambda": self.lam,
                "rounds": self.rounds,
                "act_rng": self.act_rng.bit_generator.state,
            },
        }

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        s = state["dec_pg"]
        self.theta, self.tracker = s["theta"].copy(), s["tracker"].copy()
        self.last_gradient = s["last_gradient"].copy()
        self.lam, self.rounds = s["lambda"], s["rounds"]
        self.act_rng.bit_generator.state = s["act_rng"]

    def parameters_vector(self) -> np.ndarray:
        return np.concatenate([self.theta.ravel(), self.tracker.ravel(), [self.lam]])
