"""Small torch networks shared by the agents. Inputs are normalised (obs, goal) concatenations."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh}


@contextmanager
def one_thread() -> Iterator[None]:
    """Torch on one thread inside: for acting on a few rows, where a second intra-op thread only waits for a
    core that an env worker is polling on (FetchPush, 2 cores: 3 ms instead of 0.3 ms per IBRL choice)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def mlp(inp: int, out: int, hidden: tuple[int, ...], act: type[nn.Module] = nn.ReLU,
        layernorm: bool = False) -> nn.Sequential:
    """inp -> hidden... -> out, activation between layers (after a LayerNorm if asked), none at the end."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(inp, h), *([nn.LayerNorm(h)] if layernorm else []), act()]
        inp = h
    layers.append(nn.Linear(inp, out))
    return nn.Sequential(*layers)


class DeterministicActor(nn.Module):
    """pi(x) = tanh(mlp(x)). x (B, X) -> action (B, A) in [-1, 1]."""

    def __init__(self, inp: int, act_dim: int, hidden: tuple[int, ...], act: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.net = mlp(inp, act_dim, hidden, act)

    def forward(self, x: Tensor) -> Tensor:
        return torch.tanh(self.net(x))


class SquashedGaussianActor(nn.Module):
    """tanh of a diagonal Gaussian (SAC). x (B, X) -> action (B, A), log-prob (B,)."""

    def __init__(self, inp: int, act_dim: int, hidden: tuple[int, ...], act: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.net = mlp(inp, 2 * act_dim, hidden, act)

    def forward(self, x: Tensor, deterministic: bool = False) -> tuple[Tensor, Tensor]:
        mu, log_std = self.net(x).chunk(2, dim=-1)
        log_std = log_std.clamp(-5.0, 2.0)
        u = mu if deterministic else mu + log_std.exp() * torch.randn_like(mu)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return a, logp


class Critics(nn.Module):
    """n independent Q networks (LayerNorm in their hidden layers if asked). x (B, X), a (B, A) -> (n, B)."""

    def __init__(self, inp: int, act_dim: int, hidden: tuple[int, ...], n: int, layernorm: bool = False) -> None:
        super().__init__()
        self.qs = nn.ModuleList(mlp(inp + act_dim, 1, hidden, layernorm=layernorm) for _ in range(n))

    def forward(self, x: Tensor, a: Tensor) -> Tensor:
        xa = torch.cat([x, a], dim=-1)
        return torch.stack([q(xa).squeeze(-1) for q in self.qs])


class QuantileCritics(nn.Module):
    """n distributional Q networks, each `quantiles` atoms of the return (the loss places atom m at the
    quantile midpoint (m + 1/2) / quantiles). atoms(x (B, X), a (B, A)) -> (n, B, quantiles); forward gives
    each critic's mean atom (n, B), the value every consumer of Critics reads."""

    def __init__(self, inp: int, act_dim: int, hidden: tuple[int, ...], n: int, quantiles: int,
                 layernorm: bool = False) -> None:
        super().__init__()
        self.qs = nn.ModuleList(mlp(inp + act_dim, quantiles, hidden, layernorm=layernorm) for _ in range(n))

    def atoms(self, x: Tensor, a: Tensor) -> Tensor:
        xa = torch.cat([x, a], dim=-1)
        return torch.stack([q(xa) for q in self.qs])

    def forward(self, x: Tensor, a: Tensor) -> Tensor:
        return self.atoms(x, a).mean(-1)


@torch.no_grad()
def xavier_init(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases in every linear layer (openai/baselines' initialiser)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)


INITS = {"torch": lambda module: None, "xavier": xavier_init}
"""Weight initialisers by name; `torch` keeps PyTorch's default (Kaiming-uniform weights and biases)."""

INIT_NORMS = ("keep", "update")
"""what the normalisers do after --init-from: keep the bc run's, or go on tracking the new data"""


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, polyak: float) -> None:
    """target <- polyak * target + (1 - polyak) * source, in place."""
    tp, sp = list(target.parameters()), list(source.parameters())
    torch._foreach_mul_(tp, polyak)
    torch._foreach_add_(tp, sp, alpha=1.0 - polyak)
