"""A deterministic MLP dynamics model: next = obs + denormalise(net(normalise(obs, action))).

Trained on standardised inputs and standardised deltas with minibatch Adam, a held-out split,
early stopping on the validation loss and the best weights restored. `to_casadi` writes the trained
network (normalisation included) as a casadi expression, so IPOPT gets exact derivatives.
Shapes: B batch, D observation, A action.
"""

from __future__ import annotations

import copy
from typing import Annotated, Any

import numpy as np
import torch
from torch import Tensor, nn

from testbed.config import LAYERS, STEP_SIZE, UNITS, above, at_least, below, between, config_class, one_of
from testbed.protocols import FitStats, Transitions
from testbed.tasks import Task
from world_models.common import (
    ACTIVATIONS,
    CPU,
    achieved_of,
    gripper_of,
    model_inputs,
    require_fitted,
    split_data,
    step_grad,
    transition_arrays,
)
from world_models.normalize import Standardizer, carry_over


@config_class
class MLPConfig:
    """Hyper-parameters of the deterministic MLP model."""

    hidden: Annotated[int, UNITS] = 200
    """units per hidden layer"""
    layers: Annotated[int, LAYERS] = 3
    """hidden layers"""
    activation: Annotated[str, one_of(*ACTIVATIONS)] = "silu"
    """hidden activation: silu (swish, as PETS), relu or tanh"""
    lr: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate"""
    weight_decay: Annotated[float, at_least(0)] = 1e-5
    """Adam L2 weight decay"""
    batch_size: Annotated[int, between(1, 1_000_000)] = 256
    """transitions per gradient step"""
    max_epochs: Annotated[int, between(1, 100_000)] = 200
    """upper bound on passes over the training split per fit"""
    patience: Annotated[int, between(1, 100_000)] = 10
    """stop after this many epochs without a better validation loss"""
    val_fraction: Annotated[float, below(0, 1)] = 0.1
    """share of the transitions held out for validation and early stopping"""
    min_std: Annotated[float, above(0)] = 1e-4
    """floor of the per-feature std used to standardise the deltas"""
    min_input_std: Annotated[float, above(0)] = 1e-2
    """floor of the per-feature std used to standardise the inputs (metres, radians, scaled velocities):
    a near-constant input (block height, rotation, finger opening on random Push data) is not blown up,
    so a millimetre's drift in an open-loop rollout stays a small input"""
    warm_start: bool = True
    """a later fit continues from the current weights, carried over exactly to the refitted standardisers;
    else it restarts"""


def build_net(inp: int, out: int, cfg: MLPConfig, generator: torch.Generator) -> nn.Sequential:
    """inp -> layers x hidden (activation) -> out, initialised from `generator`."""
    mods: list[nn.Module] = []
    for _ in range(cfg.layers):
        mods += [nn.Linear(inp, cfg.hidden), ACTIVATIONS[cfg.activation]()]
        inp = cfg.hidden
    mods.append(nn.Linear(inp, out))
    net = nn.Sequential(*mods)
    with torch.no_grad():
        for m in net:
            if isinstance(m, nn.Linear):
                bound = 1.0 / np.sqrt(m.in_features)
                m.weight.uniform_(-bound, bound, generator=generator)
                m.bias.uniform_(-bound, bound, generator=generator)
    return net


class MLPModel:
    """Deterministic one-step model over a task's flat observation; see the module docstring.

    `generator` in step is accepted for the WorldModel protocol and unused (no sampling).
    """

    dtype = torch.float32
    deterministic = True

    def __init__(self, task: Task, cfg: MLPConfig | None = None, seed: int = 0) -> None:
        self.task, self.cfg = task, cfg or MLPConfig()
        self.obs_dim, self.act_dim = task.obs_dim, task.act_dim
        self.rng = np.random.default_rng([seed, 31])
        self.generator = torch.Generator().manual_seed(seed)
        self.net = build_net(self.obs_dim + self.act_dim, self.obs_dim, self.cfg, self.generator)
        self.x_norm = Standardizer.identity(self.obs_dim + self.act_dim)
        self.y_norm = Standardizer.identity(self.obs_dim)
        self.fitted = False
        self.fits = 0
        """times the weights changed (a fit or a load): what has compiled them (casadi's NLP) rebuilds"""
        self.device = CPU

    def to_device(self, device: str | torch.device) -> None:
        """Fit and step on `device`; the random draws (shuffles, fresh weights) stay on the CPU generator."""
        self.device = torch.device(device)
        self.net.to(self.device)
        self.x_norm, self.y_norm = self.x_norm.to(self.device), self.y_norm.to(self.device)

    # fitting ------------------------------------------------------------------------------------
    def fit(self, data: Transitions) -> FitStats:
        """Train on N transitions (obs (N, D), action (N, A), next_obs (N, D)); returns the fit's figures."""
        cfg = self.cfg
        x, y = transition_arrays(data, self.obs_dim, self.act_dim)
        tr, va = split_data(data, cfg.val_fraction, self.rng)
        if self.fitted and not cfg.warm_start:
            self.net = build_net(self.obs_dim + self.act_dim, self.obs_dim, cfg, self.generator).to(self.device)
            self.fitted = False
        x, y = x.to(self.device), y.to(self.device)
        self.renormalise(x[tr], y[tr])
        xn, yn = self.x_norm(x), self.y_norm(y)
        x_tr, y_tr = xn[tr], yn[tr]
        x_va, y_va = (xn[va], yn[va]) if len(va) else (x_tr, y_tr)
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        best, best_state, bad, epochs, train_loss = float("inf"), copy.deepcopy(self.net.state_dict()), 0, 0, 0.0
        for epochs in range(1, cfg.max_epochs + 1):  # noqa: B007 - the count is reported
            perm = torch.randperm(len(x_tr), generator=self.generator)
            total = 0.0
            for i in range(0, len(perm), cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = (self.net(x_tr[idx]) - y_tr[idx]).square().mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
            train_loss = total / len(perm)
            with torch.no_grad():
                val = float((self.net(x_va) - y_va).square().mean())
            if val < best * (1.0 - 1e-4):
                best, best_state, bad = val, copy.deepcopy(self.net.state_dict()), 0
            else:
                bad += 1
                if bad >= cfg.patience:
                    break
        self.net.load_state_dict(best_state)
        self.fitted = True
        self.fits += 1
        with torch.no_grad():
            pred = self.y_norm.inverse(self.net(x_va))
            dims = (pred - (y[va] if len(va) else y[tr])).square().mean(0)  # (D,)
        return FitStats(epochs, train_loss, best, float(dims.mean()), tuple(dims.tolist()))

    def renormalise(self, x: Tensor, y: Tensor) -> None:
        """Refit the standardisers on inputs x (N, D+A) and deltas y (N, D); a fitted net is carried over
        to them exactly (normalize.carry_over), so it predicts what it did before."""
        new_x, new_y = Standardizer.fit(x, self.cfg.min_input_std), Standardizer.fit(y, self.cfg.min_std)
        if self.fitted:
            first, last = self.net[0], self.net[-1]
            carry_over(first.weight.T, first.bias, last.weight.T, last.bias, self.x_norm, new_x, self.y_norm, new_y)
        self.x_norm, self.y_norm = new_x, new_y

    # prediction ---------------------------------------------------------------------------------
    def predict_delta(self, obs: Tensor, action: Tensor) -> Tensor:
        """The predicted next_obs - obs in observation units. (B, D), (B, A) -> (B, D)."""
        require_fitted(self.fitted, "MLPModel")
        x = model_inputs(obs, action, self.obs_dim, self.act_dim, self.dtype, self.device)
        with torch.set_grad_enabled(step_grad(obs, action)):
            return self.y_norm.inverse(self.net(self.x_norm(x)))

    def step(self, obs: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, D), (B, A) in [-1, 1] (clipped) -> next obs (B, D) float32."""
        return obs.to(self.device, self.dtype) + self.predict_delta(obs, action)

    def achieved(self, obs: Tensor) -> Tensor:
        """(..., D) -> (..., G), via task.achieved_slice."""
        return achieved_of(self.task, obs)

    def gripper(self, obs: Tensor) -> Tensor:
        """(..., D) -> (..., 3), via task.gripper_slice."""
        return gripper_of(self.task, obs)

    # casadi -------------------------------------------------------------------------------------
    def to_casadi(self, x: Any, u: Any) -> Any:
        """The trained step as a casadi expression: x (D,) and u (A,) casadi SX/MX column symbols ->
        next x (D,). Normalisation included; no action clipping (bound u to [-1, 1] in the NLP), so the
        expression is smooth and IPOPT gets exact first and second derivatives."""
        import casadi as ca

        require_fitted(self.fitted, "MLPModel")

        def dm(t: Tensor) -> Any:
            return ca.DM(t.detach().double().cpu().numpy())

        z = (ca.vertcat(x, u) - dm(self.x_norm.mean)) / dm(self.x_norm.std)
        for m in self.net:
            if isinstance(m, nn.Linear):
                z = ca.mtimes(dm(m.weight), z) + dm(m.bias)
            elif isinstance(m, nn.SiLU):
                z = z / (1 + ca.exp(-z))
            elif isinstance(m, nn.ReLU):
                z = ca.fmax(z, 0)
            elif isinstance(m, nn.Tanh):
                z = ca.tanh(z)
            else:  # pragma: no cover - build_net makes only the three above
                raise TypeError(f"no casadi form for {type(m).__name__}")
        return x + z * dm(self.y_norm.std) + dm(self.y_norm.mean)

    def casadi_function(self, symbol: str = "MX") -> Any:
        """casadi.Function('mlp_step', [x (D,), u (A,)], [next x (D,)]) built on SX or MX symbols."""
        import casadi as ca

        sym = getattr(ca, symbol)
        x, u = sym.sym("x", self.obs_dim), sym.sym("u", self.act_dim)
        return ca.Function("mlp_step", [x, u], [self.to_casadi(x, u)], ["x", "u"], ["next_x"])

    # checkpoints --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"net": self.net.state_dict(), "x_norm": self.x_norm.state_dict(),
                "y_norm": self.y_norm.state_dict(), "fitted": self.fitted}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.x_norm = Standardizer.from_state_dict(state["x_norm"]).to(self.device)
        self.y_norm = Standardizer.from_state_dict(state["y_norm"]).to(self.device)
        self.fitted = bool(state["fitted"])
        self.fits += 1
