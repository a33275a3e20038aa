"""A conservative critic term (CQL, Kumar et al. 2020, its logsumexp form): push the critics' values down at
actions the data never took and up at the stored ones, so an actor that follows the critic's gradient off the
data finds no overrated actions there. N rows, X inputs, A action, n critics, K sampled actions.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from agents.rules import Nets, values


def conservative_gap(rule: Any, nets: Nets, x: Tensor, q_data: Tensor, samples: int) -> Tensor:
    """Each critic's logsumexp of its values at K = 1 + samples actions (the rule's exploring action and
    `samples` uniform ones in [-1, 1]) less log K, less its value q_data (n, N) at the stored action: (n, N).
    A row's gap is at most max_k Q(x, a_k) - Q(x, a); it shrinks as the critics rate the stored action above
    the others. Gradients reach the critics only (the sampled actions are constants)."""
    n_rows = x.shape[0]
    with torch.no_grad():
        pi = rule.act(nets, x, True)  # (N, A): the actor's own (SAC: a sample), the action it would take
        uniform = torch.rand((samples, *pi.shape), device=x.device, dtype=pi.dtype) * 2 - 1
        actions = torch.cat([pi.unsqueeze(0), uniform]).reshape(-1, pi.shape[-1])  # (K N, A)
    k = samples + 1
    q = values(rule.predict(nets, x.repeat(k, 1), actions), 2)  # (n, K N)
    q = q.reshape(q.shape[0], k, n_rows).float()
    return torch.logsumexp(q, dim=1) - math.log(k) - q_data.float()


def weight(cfg: Any, updates: int) -> float:
    """The term's weight at this update: `conservative`, falling linearly to 0 over conservative_updates
    updates from the first (0: held throughout)."""
    if not cfg.conservative_updates:
        return cfg.conservative
    return cfg.conservative * max(0.0, 1.0 - updates / cfg.conservative_updates)
