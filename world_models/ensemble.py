"""PETS' probabilistic ensemble (Chua et al. 2018): E Gaussian MLPs evaluated in one batched forward.

Each member outputs mean and log-variance of the standardised delta; the log-variance is softly
bounded by learned max/min bounds (penalised so they stay tight). Members train on bootstrap
resamples of the training split with Gaussian NLL; each keeps its own best-validation weights, and
the `elites` best members by validation MSE are used for prediction. Propagation of particles:
  ts1    every step, the rows are shuffled and dealt evenly over the elites (a random elite per
         particle per step, counts balanced, as mbrl-lib's TS1), then one sample each;
  tsinf  row i always uses elite i mod n_elites, then one sample each;
  mean   the mean over elites of their means, no sampling.
Shapes: E members, n elites, B batch, D observation, A action, X = D + A inputs.
"""

from __future__ import annotations

import functools
import math
import sys
from typing import Annotated, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from testbed.config import LAYERS, STEP_SIZE, above, at_least, below, between, config_class, one_of
from testbed.protocols import FitStats, Transitions
from testbed.tasks import Task
from world_models.common import (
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

PROPAGATIONS = ("ts1", "tsinf", "mean")
PLAN_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
BF16_FLAGS = ("amx_bf16", "avx512_bf16", "bf16")
"""CPU flags (Linux /proc/cpuinfo; bf16: aarch64's) of native bfloat16 matmuls; without them oneDNN emulates
bf16, measured ~23x slower than float32 per plan (AMD EPYC with AVX2, bench/RESULTS.md, chapter 2)"""

MAX_LOGVAR_INIT, MIN_LOGVAR_INIT = 0.5, -10.0
"""where the soft bounds of the standardised log-variance start (PETS' values)"""
VAR_RESET_RATIO = 10.0
"""a refit of the standardisers that moves a delta's std by more than this factor resets its variance head"""
_ACT = {"silu": F.silu, "relu": F.relu, "tanh": torch.tanh}
_ACT_INPLACE = {"silu": lambda x: F.silu(x, inplace=True), "relu": torch.relu_, "tanh": torch.tanh_}


@functools.cache
def native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True when the CPU has bfloat16 matmuls in hardware, or when its flags cannot be read (not Linux); read
    once per process (each refit rebuilds the planning weights and asks again)."""
    try:
        with open(cpuinfo) as f:
            words = set(f.read().split())
    except OSError:
        return True
    return any(flag in words for flag in BF16_FLAGS)


@config_class
class EnsembleConfig:
    """Hyper-parameters of the probabilistic ensemble; defaults follow PETS (swish, Adam 1e-3, 5 elites)."""

    members: Annotated[int, between(1, 64)] = 7
    """ensemble members E, trained together in one batched forward"""
    elites: Annotated[int, between(1, 64)] = 5
    """members used for prediction: the best by validation MSE, at most members"""
    hidden: Annotated[int, between(1, 4_096)] = 200
    """units per hidden layer"""
    layers: Annotated[int, LAYERS] = 3
    """hidden layers"""
    activation: Annotated[str, one_of(*_ACT)] = "silu"
    """hidden activation: silu (swish), relu or tanh"""
    propagation: Annotated[str, one_of(*PROPAGATIONS)] = "ts1"
    """how particles use the elites: ts1, tsinf or mean (see the module docstring)"""
    lr: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate"""
    weight_decay: Annotated[float, at_least(0)] = 5e-5
    """L2 penalty on the weights, added to the loss (PETS uses 2.5e-5..1e-4 per layer)"""
    logvar_penalty: Annotated[float, at_least(0)] = 0.01
    """weight of (sum max_logvar - sum min_logvar) in the loss, keeping the soft bounds tight"""
    batch_size: Annotated[int, between(1, 1_000_000)] = 256
    """transitions per member per gradient step"""
    max_epochs: Annotated[int, between(1, 100_000)] = 200
    """upper bound on passes over the training split per fit"""
    max_updates: Annotated[int, at_least(0, 100_000_000)] = 0
    """if > 0, a fit also stops after the whole epochs that hold this many gradient steps (at least one
    epoch): on a growing replay, warm-started refits then cost the same however much data there is;
    0 = epochs only"""
    patience: Annotated[int, between(1, 100_000)] = 10
    """stop after this many epochs in which no member improved its validation MSE by 1%"""
    val_fraction: Annotated[float, below(0, 1)] = 0.1
    """share of the transitions held out for validation, elites and early stopping"""
    bootstrap: bool = True
    """each member trains on its own resample (with replacement) of the training split"""
    min_std: Annotated[float, above(0)] = 1e-4
    """floor of the per-feature std used to standardise the deltas"""
    min_input_std: Annotated[float, above(0)] = 1e-2
    """floor of the per-feature std used to standardise the inputs (see MLPConfig.min_input_std)"""
    warm_start: bool = True
    """a later fit continues from the current weights, carried over exactly to the refitted standardisers;
    else it restarts"""
    plan_dtype: Annotated[str, one_of(*PLAN_DTYPES)] = "float32"
    """dtype of the hidden and output layers in no-grad prediction (planning): float32, or bfloat16, which
    runs ~1.5x faster at PETS size on CPUs with AMX/AVX512-BF16 at ~0.5% relative error in the predicted
    delta (the mpc agents refuse it on CPUs without them); the first layer (raw inputs, folded
    standardisation) and the propagated state stay float32"""

    def __post_init__(self) -> None:
        if self.elites > self.members:
            raise ValueError(f"elites must be <= members ({self.members}), got {self.elites}")


class EnsembleNet(nn.Module):
    """E MLPs as batched matmuls. Weights w[i] (E, in, out), biases b[i] (E, 1, out).

    forward(x (E, N, X)) -> mean (E, N, D), logvar (E, N, D), logvar softly inside [min, max].
    """

    def __init__(self, members: int, inp: int, out: int, cfg: EnsembleConfig, generator: torch.Generator) -> None:
        super().__init__()
        sizes = [inp] + [cfg.hidden] * cfg.layers + [2 * out]
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for i, o in zip(sizes[:-1], sizes[1:]):
            w = torch.empty(members, i, o)
            nn.init.trunc_normal_(w, std=1.0 / (2.0 * math.sqrt(i)), a=-1.0 / math.sqrt(i),
                                  b=1.0 / math.sqrt(i), generator=generator)
            self.w.append(nn.Parameter(w))
            self.b.append(nn.Parameter(torch.zeros(members, 1, o)))
        self.max_logvar = nn.Parameter(torch.full((1, 1, out), MAX_LOGVAR_INIT))
        self.min_logvar = nn.Parameter(torch.full((1, 1, out), MIN_LOGVAR_INIT))
        self.act = _ACT[cfg.activation]
        self.act_ = _ACT_INPLACE[cfg.activation]
        self.out = out

    def forward(self, x: Tensor, members: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """x (E, N, X) for all members, or (n, N, X) for the members indexed by `members` (n,)."""
        ws = [w if members is None else w[members] for w in self.w]
        bs = [b if members is None else b[members] for b in self.b]
        return self.forward_with(ws, bs, x)

    def forward_with(self, ws: list[Tensor], bs: list[Tensor], x: Tensor) -> tuple[Tensor, Tensor]:
        """Each layer runs in its weights' dtype; the outputs come back in the bounds' dtype."""
        act = self.act if torch.is_grad_enabled() else self.act_  # in place when no graph is built
        for w, b in zip(ws[:-1], bs[:-1]):
            x = act(torch.baddbmm(b, x.to(w.dtype), w))
        y = torch.baddbmm(bs[-1], x.to(ws[-1].dtype), ws[-1]).to(self.max_logvar.dtype)
        mean, raw = y[..., :self.out], y[..., self.out:]
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar


class EnsembleModel:
    """PETS probabilistic ensemble over a task's flat observation; see the module docstring."""

    dtype = torch.float32

    def __init__(self, task: Task, cfg: EnsembleConfig | None = None, seed: int = 0) -> None:
        self.task, self.cfg = task, cfg or EnsembleConfig()
        self.obs_dim, self.act_dim = task.obs_dim, task.act_dim
        self.rng = np.random.default_rng([seed, 37])
        self.generator = torch.Generator().manual_seed(seed)
        self.device = CPU
        self._new_net()
        self.x_norm = Standardizer.identity(self.obs_dim + self.act_dim)
        self.y_norm = Standardizer.identity(self.obs_dim)
        self.elite_idx = torch.arange(self.cfg.elites)
        self.fitted = False
        self._elite_params: tuple[list[Tensor], list[Tensor]] | None = None
        self._told_float32 = False

    def _plan_dtype(self) -> torch.dtype:
        """cfg.plan_dtype, except bfloat16 on a CPU without bfloat16 matmuls, which plans in float32 (said once):
        the device decides, so a run moved to a GPU plans in bfloat16 as asked."""
        if self.cfg.plan_dtype == "bfloat16" and self.device.type == "cpu" and not native_bf16():
            if not self._told_float32:
                print("model.plan_dtype=bfloat16 needs a CPU with bfloat16 matmuls (amx_bf16, "
                      "avx512_bf16 or bf16), which this one lacks (emulated: ~23x slower); planning in float32",
                      file=sys.stderr)
                self._told_float32 = True
            return torch.float32
        return PLAN_DTYPES[self.cfg.plan_dtype]

    def to_device(self, device: str | torch.device) -> None:
        """Fit and step on `device`; the random draws (bootstraps, shuffles, sampled deltas) stay on the
        CPU generator, so a seed draws the same on every device."""
        self.device = torch.device(device)
        self.net.to(self.device)
        self.x_norm, self.y_norm = self.x_norm.to(self.device), self.y_norm.to(self.device)
        self.elite_idx = self.elite_idx.to(self.device)
        self._elite_params = None

    def _new_net(self) -> None:
        self.net = EnsembleNet(self.cfg.members, self.obs_dim + self.act_dim, self.obs_dim, self.cfg,
                               self.generator).to(self.device)

    @property
    def deterministic(self) -> bool:
        """True with propagation "mean" (no sampling)."""
        return self.cfg.propagation == "mean"

    @property
    def n_elites(self) -> int:
        return int(self.elite_idx.numel())

    # fitting ------------------------------------------------------------------------------------
    def _loss(self, x: Tensor, y: Tensor) -> Tensor:
        """Gaussian NLL summed over members (mean over rows and dims) + bound and weight penalties.
        x (E, N, X), y (E, N, D)."""
        mean, logvar = self.net(x)
        nll = ((mean - y).square() * torch.exp(-logvar) + logvar).mean((1, 2)).sum()
        bounds = self.cfg.logvar_penalty * (self.net.max_logvar.sum() - self.net.min_logvar.sum())
        decay = self.cfg.weight_decay * sum(w.square().sum() for w in self.net.w)
        return nll + bounds + decay

    def fit(self, data: Transitions) -> FitStats:
        """Train every member on N transitions; pick the elites by validation MSE."""
        cfg, e = self.cfg, self.cfg.members
        x, y = transition_arrays(data, self.obs_dim, self.act_dim)
        tr, va = split_data(data, cfg.val_fraction, self.rng)
        if self.fitted and not cfg.warm_start:
            self._new_net()
            self.fitted = False
        x, y = x.to(self.device), y.to(self.device)
        self.renormalise(x[tr], y[tr])
        xn, yn = self.x_norm(x), self.y_norm(y)
        n_tr = len(tr)
        members_idx = (torch.as_tensor(self.rng.integers(0, n_tr, (e, n_tr))) if cfg.bootstrap
                       else torch.arange(n_tr).expand(e, n_tr))
        x_tr, y_tr = xn[tr], yn[tr]
        x_va, y_va = (xn[va], yn[va]) if len(va) else (x_tr, y_tr)
        opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        best = torch.full((e,), float("inf"), device=self.device)
        best_state = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        bad, epochs, train_loss = 0, 0, 0.0
        for epochs in range(1, self._epoch_budget(n_tr) + 1):  # noqa: B007 - the count is reported
            order = torch.argsort(torch.rand(e, n_tr, generator=self.generator), dim=1)
            rows = torch.gather(members_idx, 1, order)  # (E, n_tr): each member's own shuffled resample
            total, count = 0.0, 0
            for i in range(0, n_tr, cfg.batch_size):
                idx = rows[:, i:i + cfg.batch_size]
                loss = self._loss(x_tr[idx], y_tr[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * idx.shape[1]
                count += idx.shape[1]
            train_loss = total / count / e
            val = self._val_mse(x_va, y_va)
            improved = val < best * 0.99
            if improved.any():
                best = torch.where(improved, val, best)
                state = self.net.state_dict()
                for k in ("w", "b"):
                    for j in range(len(self.net.w)):
                        key = f"{k}.{j}"
                        best_state[key][improved] = state[key].detach()[improved]
                for key in ("max_logvar", "min_logvar"):
                    best_state[key] = state[key].detach().clone()
                bad = 0
            else:
                bad += 1
                if bad >= cfg.patience:
                    break
        self.net.load_state_dict(best_state)
        best = self._val_mse(x_va, y_va)
        self.elite_idx = torch.argsort(best)[:cfg.elites]
        self._elite_params = None
        self.fitted = True
        with torch.no_grad():
            x_raw = x[va] if len(va) else x[tr]
            # the float32 path (grad=True, here without a graph), so the figure does not depend on plan_dtype
            pred, _ = self._forward_elites(x_raw.expand(self.n_elites, -1, -1), grad=True)
            dims = (pred.mean(0) - (y[va] if len(va) else y[tr])).square().mean(0)  # (D,)
        return FitStats(epochs, train_loss, float(best[self.elite_idx].mean()), float(dims.mean()),
                        tuple(dims.tolist()))

    def _epoch_budget(self, n_train: int) -> int:
        """Epochs a fit may run on n_train transitions: max_epochs, fewer where max_updates caps them."""
        cfg = self.cfg
        if not cfg.max_updates:
            return cfg.max_epochs
        per_epoch = math.ceil(n_train / cfg.batch_size)
        return max(1, min(cfg.max_epochs, math.ceil(cfg.max_updates / per_epoch)))

    def renormalise(self, x: Tensor, y: Tensor) -> None:
        """Refit the standardisers on inputs x (N, X) and deltas y (N, D); a fitted ensemble is carried
        over to them exactly (normalize.carry_over), its log-variances and their bounds shifted too, except
        for deltas whose std moved more than VAR_RESET_RATIO-fold, whose variance head starts afresh."""
        new_x, new_y = Standardizer.fit(x, self.cfg.min_input_std), Standardizer.fit(y, self.cfg.min_std)
        if self.fitted:
            net = self.net
            shift = carry_over(net.w[0], net.b[0], net.w[-1], net.b[-1], self.x_norm, new_x, self.y_norm, new_y)
            # A delta whose std moved more than VAR_RESET_RATIO-fold (e.g. constant in the first data, its std
            # at the min_std floor, and varying later) gets a fresh variance head instead: carried over, its
            # log-variance would sit 2 log(ratio) (~17 for FetchPush's object rotation) below anything the new
            # data allow, too far for a refit to climb, and its NLL swamped the loss of every other dim.
            fresh = shift.abs() > 2.0 * math.log(VAR_RESET_RATIO)
            shift = torch.where(fresh, 0.0, shift)
            d = self.obs_dim
            with torch.no_grad():
                net.b[-1][..., d:] += shift
                net.max_logvar += shift
                net.min_logvar += shift
                net.w[-1][..., d:][..., fresh] = 0.0
                net.b[-1][..., d:][..., fresh] = 0.0
                net.max_logvar[..., fresh] = MAX_LOGVAR_INIT
                net.min_logvar[..., fresh] = MIN_LOGVAR_INIT
        self.x_norm, self.y_norm = new_x, new_y
        self._elite_params = None

    @torch.no_grad()
    def _val_mse(self, x: Tensor, y: Tensor) -> Tensor:
        """Per-member MSE of the mean in standardised units, (E,)."""
        mean, _ = self.net(x.expand(self.cfg.members, -1, -1))
        return (mean - y).square().mean((1, 2))

    # prediction ---------------------------------------------------------------------------------
    def _elites(self) -> tuple[list[Tensor], list[Tensor]]:
        """The elites' weights gathered once into contiguous (n, in, out) tensors, with the input
        standardisation folded into the first layer and the delta's de-standardisation into the mean
        columns of the last: the no-grad forward then maps raw (obs, action) to the delta in obs units. The
        layers after the first are cast to cfg.plan_dtype."""
        if self._elite_params is None:
            idx, d = self.elite_idx, self.obs_dim
            ws = [w.detach()[idx].clone() for w in self.net.w]
            bs = [b.detach()[idx].clone() for b in self.net.b]
            mu, sd = self.x_norm.mean, self.x_norm.std
            bs[0] = bs[0] - ((mu / sd) @ ws[0])[:, None, :]  # x_n @ W + b = x @ (W / sd) + (b - mu / sd @ W)
            ws[0] = ws[0] / sd[:, None]
            ws[-1][..., :d] *= self.y_norm.std
            bs[-1][..., :d] = bs[-1][..., :d] * self.y_norm.std + self.y_norm.mean
            low = self._plan_dtype()  # layers after the first; raw inputs need float32
            ws[1:], bs[1:] = [w.to(low) for w in ws[1:]], [b.to(low) for b in bs[1:]]
            self._elite_params = ([w.contiguous() for w in ws], [b.contiguous() for b in bs])
        return self._elite_params

    def _forward_elites(self, x: Tensor, grad: bool) -> tuple[Tensor, Tensor]:
        """x (n, N, X) raw inputs -> the elites' delta mean and log std, (n, N, D), in obs units."""
        log_sd = self.y_norm.std.log()
        if grad:
            mean, logvar = self.net(self.x_norm(x), self.elite_idx)
            return self.y_norm.inverse(mean), 0.5 * logvar + log_sd
        ws, bs = self._elites()
        mean, logvar = self.net.forward_with(ws, bs, x)
        return mean, logvar.mul_(0.5).add_(log_sd)

    def predict(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Every elite's Gaussian over the delta, in observation units: (B, D), (B, A) ->
        mean (n, B, D), var (n, B, D). Total predictive variance: var.mean(0) + mean.var(0)."""
        require_fitted(self.fitted, "EnsembleModel")
        x = model_inputs(obs, action, self.obs_dim, self.act_dim, self.dtype, self.device)
        grad = step_grad(obs, action)
        with torch.set_grad_enabled(grad):
            mean, log_std = self._forward_elites(x.expand(self.n_elites, -1, -1), grad)
            return mean, torch.exp(2.0 * log_std)

    def step(self, obs: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, D), (B, A) in [-1, 1] (clipped) -> next obs (B, D), propagated as cfg.propagation says;
        samples are drawn from `generator` (the model's own seeded one when None)."""
        require_fitted(self.fitted, "EnsembleModel")
        gen = generator if generator is not None else self.generator
        x = model_inputs(obs, action, self.obs_dim, self.act_dim, self.dtype, self.device)
        obs = obs.to(self.device, self.dtype)
        b, n, mode = x.shape[0], self.n_elites, self.cfg.propagation
        grad = step_grad(obs, action)
        with torch.set_grad_enabled(grad):
            if mode == "mean":
                mean, _ = self._forward_elites(x.expand(n, -1, -1), grad)
                return obs + mean.mean(0)
            m = -(-b // n)  # rows per elite, after padding B up to a multiple of n
            xp = x[torch.arange(m * n) % b] if m * n != b else x  # padded rows repeat real ones
            perm = torch.randperm(m * n, generator=gen).to(self.device) if mode == "ts1" else None
            if perm is not None:
                xp = xp[perm]
            # row i of xp goes to elite i mod n: (m*n, X) -> (m, n, X) -> (n, m, X)
            mean, log_std = self._forward_elites(xp.view(m, n, -1).transpose(0, 1), grad)
            noise = torch.randn(mean.shape, generator=gen, dtype=mean.dtype).to(self.device)
            y = torch.addcmul(mean, noise, log_std.exp()).transpose(0, 1).reshape(m * n, -1)
            if perm is not None:
                y = torch.empty_like(y).index_copy_(0, perm, y)
            return obs + y[:b]

    def achieved(self, obs: Tensor) -> Tensor:
        """(..., D) -> (..., G), via task.achieved_slice."""
        return achieved_of(self.task, obs)

    def gripper(self, obs: Tensor) -> Tensor:
        """(..., D) -> (..., 3), via task.gripper_slice."""
        return gripper_of(self.task, obs)

    # checkpoints --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"net": self.net.state_dict(), "x_norm": self.x_norm.state_dict(), "y_norm": self.y_norm.state_dict(),
                "elite_idx": self.elite_idx.clone(), "fitted": self.fitted}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.x_norm = Standardizer.from_state_dict(state["x_norm"]).to(self.device)
        self.y_norm = Standardizer.from_state_dict(state["y_norm"]).to(self.device)
        self.elite_idx = torch.as_tensor(state["elite_idx"]).to(self.device)
        self.fitted = bool(state["fitted"])
        self._elite_params = None
