"""Goal-conditioned behaviour cloning from a Minari demonstration dataset.

Inputs are the normalised (observation, desired goal); the policy is a tanh MLP trained by MSE
(`head=mse`) or a tanh-mean Gaussian trained by negative log-likelihood (`head=gaussian`).
Demos collected with action noise are cloned on the expert's own actions (DART), `targets=executed` on the
actions taken. Episodes are split into training and validation sets; training stops when the validation loss has
not improved for `patience` epochs, and the best weights are kept. BC uses no env steps to learn;
the shared loop still tests it after every epoch.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from typing import Annotated, Any

import numpy as np
import torch
from torch import nn

from agents.nets import ACTIVATIONS, mlp
from demos import dataset as ds
from testbed.collect import Collector
from testbed.config import LAYERS, STEP_SIZE, UNITS, Range, between, config_class, one_of
from testbed.errors import UserError
from testbed.normalizer import Normalizer
from testbed.tasks import Task
from testbed.types import Budget, EpochStats, Obs

HEADS = ("mse", "gaussian")
TARGETS = ("expert", "executed")


@config_class
class BCConfig:
    """Behaviour cloning settings."""

    demos: str = ""
    """Minari dataset id of the demonstrations (required), e.g. fetch-reach/scripted-v0"""
    head: Annotated[str, one_of(*HEADS)] = "mse"
    """mse (deterministic) or gaussian (NLL, learned std)"""
    passes: Annotated[int, between(1, 10_000)] = 20
    """passes over the training demos per epoch"""
    batch_size: Annotated[int, between(1, 1_000_000)] = 256
    """transitions per gradient step"""
    lr: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate"""
    hidden: Annotated[int, UNITS] = 256
    """units per hidden layer"""
    layers: Annotated[int, LAYERS] = 3
    """hidden layers"""
    activation: Annotated[str, one_of(*ACTIVATIONS)] = "relu"
    """relu or tanh between hidden layers (tanh to fine-tune the policy with ppo: --init-from)"""
    val_frac: Annotated[float, Range(0.0, 1.0, lo_open=True, hi_open=True)] = 0.1
    """fraction of episodes held out for validation"""
    patience: Annotated[int, between(1, 100_000)] = 3
    """epochs without a better validation loss before stopping"""
    targets: Annotated[str, one_of(*TARGETS)] = "expert"
    """what is cloned: `expert`, the expert's own actions where the dataset keeps them (demos collected with
    --noise: DART, Laskey et al. 2017), else the executed ones; `executed`, always the actions taken"""

    def __post_init__(self) -> None:
        if not self.demos:
            raise ValueError("bc needs a dataset: --demos ID (see `testbed demos list`)")


class BCPolicy(nn.Module):
    """x (B, X) -> mean action (B, A) in [-1, 1] and log std (B, A)."""

    def __init__(self, inp: int, act_dim: int, cfg: BCConfig) -> None:
        super().__init__()
        self.gaussian = cfg.head == "gaussian"
        self.net = mlp(inp, act_dim * (2 if self.gaussian else 1), (cfg.hidden,) * cfg.layers,
                       ACTIVATIONS[cfg.activation])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(x)
        if not self.gaussian:
            return torch.tanh(out), torch.zeros_like(out)
        mu, log_std = out.chunk(2, dim=-1)
        return torch.tanh(mu), log_std.clamp(-6.0, 1.0)

    def loss(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        mu, log_std = self(x)
        if not self.gaussian:
            return ((mu - a) ** 2).sum(-1).mean()
        return (0.5 * ((a - mu) / log_std.exp()) ** 2 + log_std).sum(-1).mean()


class BCAgent:
    def __init__(self, task: Task, cfg: BCConfig, seed: int = 0) -> None:
        self.task, self.cfg = task, cfg
        self.obs_norm = Normalizer(task.obs_dim)
        self.goal_norm = Normalizer(task.goal_dim)
        self.policy = BCPolicy(task.obs_dim + task.goal_dim, task.act_dim, cfg)
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr)
        self.gen = torch.Generator().manual_seed(seed)
        self.seed = seed
        self.epoch, self.best_val, self.bad_epochs = 0, float("inf"), 0
        self.best_state: dict[str, Any] | None = None
        self.device = torch.device("cpu")
        self.data = self._load()  # a missing or mismatched dataset fails here, before any training

    def to_device(self, device: str) -> None:
        """Put the policy, the demos and the updates on `device` (testbed.loop.place decides which); the
        random draws stay on the CPU generator."""
        self.device = torch.device(device)
        self.policy.to(self.device)
        self.data = tuple(t.to(self.device) for t in self.data)

    def _x(self, obs: np.ndarray, goal: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.concatenate([self.obs_norm(obs), self.goal_norm(goal)], -1)).to(self.device)

    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        with torch.no_grad():
            mu, log_std = self.policy(self._x(obs["observation"], obs["desired_goal"]))
            if explore and self.policy.gaussian:
                mu = mu + log_std.exp() * torch.randn(mu.shape, generator=self.gen).to(self.device)
        return mu.cpu().numpy()

    def _load(self) -> tuple[torch.Tensor, ...]:
        """(x_train, a_train, x_val, a_val) from the dataset; fits the normalisers on the training part."""
        eps = ds.to_episodes(ds.load(self.cfg.demos), self.task)
        if self.cfg.targets == "executed" and eps.labels is None:
            raise UserError(f"targets=executed: {self.cfg.demos!r} keeps no expert actions besides the executed "
                            "ones (collected without --noise), so there is nothing to choose; drop it")
        targets = eps.labels if eps.labels is not None and self.cfg.targets == "expert" else eps.actions
        n = eps.actions.shape[0]
        order = np.random.default_rng([self.seed, 13]).permutation(n)  # the same split on resume
        n_val = max(1, int(round(self.cfg.val_frac * n))) if n > 1 else 0
        val, train = order[:n_val], order[n_val:]
        self.obs_norm.update(eps.obs[train, :-1])  # the same split gives the same statistics on resume
        self.goal_norm.update(eps.desired[train])

        def flat(idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
            obs = eps.obs[idx, :-1].reshape(-1, self.task.obs_dim)
            x = self._x(obs, eps.desired[idx].reshape(-1, self.task.goal_dim))
            return x, torch.from_numpy(targets[idx].reshape(-1, self.task.act_dim)).to(x.device)

        return (*flat(train), *flat(val if n_val else train))

    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        x, a, xv, av = self.data
        # BC spends no env steps, so only an epoch budget or early stopping ends it
        while not (budget.epochs is not None and self.epoch >= budget.epochs) and self.bad_epochs < self.cfg.patience:
            losses = []
            for _ in range(self.cfg.passes):
                for idx in torch.randperm(x.shape[0], generator=self.gen).to(self.device).split(self.cfg.batch_size):
                    loss = self.policy.loss(x[idx], a[idx])
                    self.opt.zero_grad(set_to_none=True)
                    loss.backward()
                    self.opt.step()
                    losses.append(loss.detach().item())
            with torch.no_grad():
                val = self.policy.loss(xv, av).item()
            if val < self.best_val - 1e-6:
                self.best_val, self.bad_epochs = val, 0
                self.best_state = copy.deepcopy(self.policy.state_dict())
            else:
                self.bad_epochs += 1
                self.policy.load_state_dict(self.best_state)  # act with the best weights so far
            self.epoch += 1
            yield EpochStats(self.epoch, collector.env_steps, float("nan"), float("nan"),
                             {"bc_loss": float(np.mean(losses)), "val_loss": val})

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "opt": self.opt.state_dict(),
                "obs_norm": self.obs_norm.state_dict(), "goal_norm": self.goal_norm.state_dict(),
                "gen": self.gen.get_state(), "epoch": self.epoch,
                "best_val": self.best_val, "bad_epochs": self.bad_epochs, "best_state": self.best_state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.opt.load_state_dict(state["opt"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.gen.set_state(state["gen"])
        self.epoch, self.best_val, self.bad_epochs = int(state["epoch"]), state["best_val"], state["bad_epochs"]
        self.best_state = state["best_state"]
