"""One agent's Learner on a synthetic rollout: acting, recording, J_c, and a critic update
whose numbers do not depend on when it runs."""

import numpy as np
import pytest

from node.config import LearnerConfig
from node.learner import Learner

T, B, OBS, ACT = 20, 3, 6, 2


def _filled(seed: int = 0) -> tuple[Learner, np.ndarray]:
    learner = Learner(0, OBS, ACT, LearnerConfig(minibatches=4), seed, T, B, episode_length=10)
    g = np.random.default_rng(seed)
    obs = g.standard_normal((B, OBS)).astype(np.float32)
    for t in range(T):
        action, logp = learner.act(obs)
        nxt = g.standard_normal((B, OBS)).astype(np.float32)
        done = np.full(B, float(t % 10 == 9))  # every copy ends an episode at t = 9 and 19
        cost = (g.random(B) < 0.3).astype(np.float32)
        learner.record(obs, action, logp, g.standard_normal(B), cost, 0 * done, done, nxt)
        obs = nxt
    learner.prepare(obs)
    return learner, obs


def test_episode_cost_is_the_mean_of_the_episodes_that_ended():
    learner, _ = _filled()
    costs = learner.buffer.data.costs
    per_episode = np.concatenate([costs[:10].sum(0), costs[10:].sum(0)])
    assert learner.episode_cost() == pytest.approx(per_episode.mean())


def test_critic_update_gives_the_same_numbers_whenever_it_runs():
    after, _ = _filled()  # actor first, then the whole critic update (the in-process order)
    after.update_actor(None)
    after.update_critics()
    before, _ = _filled()  # critics first
    before.update_critics()
    before.update_actor(None)
    between, _ = _filled()  # the node's order: a few critic minibatches, the actor, the rest
    between.start_critics()
    for _ in range(5):
        assert between.critic_step()
    between.update_actor(None)
    between.finish_critics()
    np.testing.assert_array_equal(after.parameters_vector(), before.parameters_vector())
    np.testing.assert_array_equal(after.parameters_vector(), between.parameters_vector())


def test_checkpoint_round_trip_continues_bit_for_bit():
    a, obs = _filled()
    a.update_actor(None)
    a.update_critics()
    a.finish_iteration()
    b = Learner(0, OBS, ACT, LearnerConfig(minibatches=4), 99, T, B, episode_length=10)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.act(obs)[0], b.act(obs)[0])
    np.testing.assert_array_equal(a.parameters_vector(), b.parameters_vector())
    with pytest.raises(ValueError, match="checkpoint is of agent 0, not 1"):
        Learner(1, OBS, ACT, LearnerConfig(), 0, T, B).load_state_dict(a.state_dict())
