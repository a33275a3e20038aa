"""A conservative critic term (CQL, Kumar et al. 2020, its logsumexp form): push the critics' values down at
actions the data never took and up at the stored ones, so an actor that follows the critic's gradient off the
data finds no overrated actions there. N rows, X inputs, A action, n critics, K sampled actions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from agents.offpolicy_config import OffPolicyConfig
from agents.rules import Nets, Rule, values


def conservative_gap(rule: Rule, nets: Nets, x: Tensor, q_data: Tensor, samples: int,
                     floor: Tensor | None = None) -> tuple[Tensor, float]:
    """Each critic's logsumexp of its values at K = 1 + samples actions (the rule's own action at x: DDPG's and
    TD3's deterministic one, SAC's a sample; and `samples` uniform ones in [-1, 1]) less log K, less its value
    q_data (n, N) at the stored action, (n, N). A row's gap is at most max_k Q(x, a_k) - Q(x, a); it shrinks as
    the critics rate the stored action above the others. Gradients reach the critics only (the sampled actions
    are constants). With few samples (CQL uses ~10) the logsumexp is a biased estimate; the term costs K more
    critic passes over the batch, every critic of an ensemble.

    With a floor (N,) (Cal-QL), the value at the rule's own action enters no lower than the row's floor, so
    where the critics already rate the actor below the data's own return the term no longer pushes it down.
    -> (the gaps, the share of the first critic's rows the floor lifted; 0.0 without one)"""
    n_rows = x.shape[0]
    with torch.no_grad():
        pi = rule.act(nets, x, True).float()  # (N, A); fp32 also under bf16 autocast: the uniform draws stay
        uniform = torch.rand((samples, *pi.shape), device=x.device) * 2 - 1  # unquantised
        actions = torch.cat([pi.unsqueeze(0), uniform]).reshape(-1, pi.shape[-1])  # (K N, A)
    k = samples + 1
    q = values(rule.predict(nets, x.repeat(k, 1), actions), 2)  # (n, K N)
    q = q.reshape(q.shape[0], k, n_rows).float()
    floored = 0.0
    if floor is not None:
        own = q[:, :1]  # (n, 1, N): the rule's action
        floored = (own[0, 0] < floor).float().mean().item()
        q = torch.cat([torch.maximum(own, floor.float()), q[:, 1:]], dim=1)
    return torch.logsumexp(q, dim=1) - math.log(k) - q_data.float(), floored


def weight(cfg: OffPolicyConfig, updates: int) -> float:
    """The term's weight at update number `updates` (counted from the first, ddpgfd's pretraining included):
    `conservative` through the critic warmup, then falling linearly to 0 over conservative_updates updates
    (0: held throughout)."""
    if not cfg.conservative_updates:
        return cfg.conservative
    after = max(0, updates - cfg.critic_warmup * cfg.n_batches)
    return cfg.conservative * max(0.0, 1.0 - after / cfg.conservative_updates)
