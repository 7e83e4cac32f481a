"""The reward and cost critics' loss (MAPPO's clipped Huber loss) and an iteration's critic
statistics; the learner's critic update and the stacked one (node/stacked.py) share them."""

from __future__ import annotations

import torch
from torch import nn


def value_loss(
    pred: torch.Tensor, target: torch.Tensor, anchor: torch.Tensor, clip: float, delta: float
) -> torch.Tensor:
    """Huber loss per sample, clipped as in MAPPO: the prediction may move at most ``clip``
    (normalised units) from its value at collection before the loss stops rewarding it."""
    loss = nn.functional.huber_loss(pred, target, reduction="none", delta=delta)
    if clip > 0:
        clipped = anchor + (pred - anchor).clamp(-clip, clip)
        loss = torch.max(
            loss, nn.functional.huber_loss(clipped, target, reduction="none", delta=delta)
        )
    return loss


def critic_stats(losses: list[torch.Tensor], clipped: list[torch.Tensor]) -> dict:
    """An iteration's critic statistics from its minibatches' [reward, cost] losses and the
    fractions of samples their value clips held back."""
    lr, lc = torch.stack(losses).mean(0).tolist()
    clip_r, clip_c = torch.stack(clipped).mean(0).tolist()
    return {
        "critic_loss": lr,
        "cost_critic_loss": lc,
        "critic_clip_fraction": clip_r,
        "cost_critic_clip_fraction": clip_c,
    }
