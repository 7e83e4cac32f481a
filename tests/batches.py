"""A random PPO batch that the update-rule tests share."""

import numpy as np
import torch

from node.rules.update import Batch

N, OBS, ACT = 64, 5, 2


def random_batch(seed: int = 0, episode_cost: float = 40.0) -> Batch:
    g = np.random.default_rng(seed)
    return Batch(
        obs=torch.tensor(g.standard_normal((N, OBS)), dtype=torch.float32),
        actions=torch.tensor(g.standard_normal((N, ACT)), dtype=torch.float32),
        logp=torch.tensor(g.standard_normal(N) - 2.0, dtype=torch.float32),
        reward_advantage=g.standard_normal(N),
        reward_return=g.standard_normal(N),
        cost_advantage=g.standard_normal(N),
        cost_return=g.standard_normal(N),
        reward_value=g.standard_normal(N),
        cost_value=g.standard_normal(N),
        episode_cost=episode_cost,
    )
