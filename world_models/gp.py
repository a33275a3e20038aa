"""Gaussian-process regression in torch: ARD RBF kernel, one GP per output, batched over outputs.

Hyper-parameters (log lengthscales, log signal variance, noise variance above a floor) maximise the
marginal likelihood with L-BFGS or Adam, on standardised data; the fitted GP is then stored in data
units. Exact GP, or sparse FITC with M inducing inputs drawn from the data (and optionally optimised).

Shapes: N training points, M inducing points, B query points, I inputs, O outputs. Every stored
quantity is in data units, float64, and is what PILCO's moment matching reads:
  X (N, I) training inputs (exact) or inducing inputs (M, I) (sparse), called the "support" below;
  lengthscales (O, I), signal_var (O,), noise_var (O,), y_mean (O,) the constant prior mean;
  beta (O, N): mean(x) = y_mean + k(x, X) @ beta;   exact: beta = (K + noise I)^-1 (y - y_mean);
  iK (O, N, N): var_f(x) = signal_var - k(x, X) @ iK @ k(X, x);   exact: iK = (K + noise I)^-1,
      FITC: iK = Kuu^-1 - (Kuu + Kuf Lambda^-1 Kfu)^-1 (computed without subtracting the two inverses);
  chol (O, N, N): exact only, lower Cholesky factor of K + noise I (None for FITC).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
import torch
from torch import Tensor

from testbed.config import STEP_SIZE, above, at_least, below, between, config_class, one_of
from testbed.protocols import FitStats, Transitions
from testbed.tasks import Task
from world_models.common import achieved_of, model_inputs, require_fitted, split

OPTIMIZERS = ("lbfgs", "adam")
STEP_MODES = ("mean", "sample")
SUBSETS = ("random", "recent")
_LOG2PI = math.log(2.0 * math.pi)


@config_class
class GPConfig:
    """Hyper-parameters of the GP regression and of its use as a dynamics model."""

    inducing: Annotated[int, at_least(0, 10_000)] = 0
    """M inducing inputs of the sparse FITC variant; 0 = exact GP"""
    optimize_inducing: bool = True
    """FITC: optimise the inducing inputs with the hyper-parameters (else keep the drawn data points)"""
    max_points: Annotated[int, between(1, 10_000)] = 500
    """training points used at most (a subset beyond, see `subset`; the exact GP costs N^3 per iteration)"""
    subset: Annotated[str, one_of(*SUBSETS)] = "random"
    """which max_points points are kept when there are more: random, or recent (the last rows: data given
    in the order of collection keep the latest trials, where the current controller's states lie)"""
    optimizer: Annotated[str, one_of(*OPTIMIZERS)] = "lbfgs"
    """marginal-likelihood optimiser: lbfgs (strong Wolfe line search) or adam"""
    iters: Annotated[int, between(1, 100_000)] = 100
    """optimiser iterations (L-BFGS iterations or Adam steps)"""
    lr: Annotated[float, STEP_SIZE] = 0.05
    """Adam learning rate (L-BFGS uses its line search)"""
    noise_floor: Annotated[float, above(0)] = 1e-6
    """lower bound of the noise variance, as a fraction of each output's variance; below init_noise"""
    init_noise: Annotated[float, above(0)] = 0.01
    """initial noise variance, as a fraction of each output's variance"""
    max_snr: Annotated[float, at_least(0)] = 500.0
    """soft cap on signal std / noise std (PILCO's hyper-parameter curb), which bounds the condition
    number of K + noise I and keeps iK usable; 0 = no cap, else > 1"""
    max_lengthscale: Annotated[float, at_least(0)] = 100.0
    """soft cap on the lengthscales, in multiples of each input's std (PILCO's curb); 0 = no cap, else > 1"""
    val_fraction: Annotated[float, below(0, 1)] = 0.1
    """share of the points held out to report validation figures (added back afterwards)"""
    step_mode: Annotated[str, one_of(*STEP_MODES)] = "mean"
    """as a dynamics model, step returns the predictive mean, or a sample of the predictive Gaussian
    (latent variance plus noise variance) drawn from the generator"""

    def __post_init__(self) -> None:
        if not self.noise_floor < self.init_noise:
            raise ValueError(f"noise_floor must be below init_noise ({self.init_noise:g}), got {self.noise_floor:g}")
        for name in ("max_snr", "max_lengthscale"):  # a Range cannot say "0 or > 1"
            if 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be 0 (no cap) or > 1, got {getattr(self, name):g}")


def rbf(a: Tensor, b: Tensor, lengthscales: Tensor, signal_var: Tensor) -> Tensor:
    """ARD squared-exponential kernel per output: a (Na, I), b (Nb, I), lengthscales (O, I),
    signal_var (O,) -> (O, Na, Nb) = signal_var * exp(-0.5 * sum_i ((a_i - b_i) / l_i)^2)."""
    sa = a[None] / lengthscales[:, None, :]
    sb = b[None] / lengthscales[:, None, :]
    # exp(log sf2 - |sa|^2 / 2 - |sb|^2 / 2 + sa . sb) in three passes over the (O, Na, Nb) result
    base = signal_var.log()[:, None, None] - 0.5 * (sa.square().sum(-1)[:, :, None] + sb.square().sum(-1)[:, None, :])
    return torch.exp(torch.baddbmm(base, sa, sb.transpose(1, 2)))


def _chol(k: Tensor) -> Tensor:
    """Lower Cholesky factor of each (n, n) matrix in k (O, n, n), adding jitter where one fails."""
    eye = torch.eye(k.shape[-1], dtype=k.dtype)
    scale = k.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None]
    for jitter in (0.0, 1e-10, 1e-8, 1e-6, 1e-4):
        lower, info = torch.linalg.cholesky_ex(k + jitter * scale * eye)
        if not bool(info.any()):
            return lower
    raise ValueError("GP kernel matrix is not positive definite even with jitter; check the data for NaNs")


class _Hyper(torch.nn.Module):
    """Log-parametrised hyper-parameters in standardised units (and the inducing inputs for FITC)."""

    def __init__(self, n_out: int, n_in: int, init_noise: float, floor: float, z: Tensor | None) -> None:
        super().__init__()
        self.log_ls = torch.nn.Parameter(torch.zeros(n_out, n_in, dtype=torch.float64))
        self.log_sf2 = torch.nn.Parameter(torch.zeros(n_out, dtype=torch.float64))
        self.raw_noise = torch.nn.Parameter(torch.full((n_out,), math.log(init_noise - floor), dtype=torch.float64))
        self.z = None if z is None else torch.nn.Parameter(z.clone())
        self.floor = floor

    def values(self) -> tuple[Tensor, Tensor, Tensor]:
        return self.log_ls.exp(), self.log_sf2.exp(), self.floor + self.raw_noise.exp()

    def curb(self, max_snr: float, max_ls: float, power: int = 30) -> Tensor:
        """PILCO's soft walls: ((log ls / log max_ls)^p + (log snr / log max_snr)^p), summed; ~0 inside."""
        _, sf2, n2 = self.values()
        total = torch.zeros((), dtype=torch.float64)
        if max_ls:
            total = total + (self.log_ls / math.log(max_ls)).pow(power).sum()
        if max_snr:
            total = total + (0.5 * (sf2.log() - n2.log()) / math.log(max_snr)).pow(power).sum()
        return total


def _nll(x: Tensor, y: Tensor, ls: Tensor, sf2: Tensor, n2: Tensor, z: Tensor | None) -> Tensor:
    """Negative log marginal likelihood, summed over outputs, per point. x (N, I), y (O, N)."""
    n = x.shape[0]
    if z is None:
        # value without autograd through the Cholesky (its backward costs several N^3); the gradient
        # comes from a surrogate with dNLL/dK = 0.5 (K^-1 - alpha alpha^T), which only rbf's backward sees
        k = rbf(x, x, ls, sf2) + n2[:, None, None] * torch.eye(n, dtype=x.dtype)
        with torch.no_grad():
            lower = _chol(k)
            alpha = torch.cholesky_solve(y[..., None], lower)
            quad = (y[..., None] * alpha).sum((1, 2))
            logdet = 2.0 * lower.diagonal(dim1=-2, dim2=-1).log().sum(-1)
            value = (0.5 * (quad + logdet + n * _LOG2PI)).sum()
            dk = 0.5 * (torch.cholesky_inverse(lower) - alpha @ alpha.transpose(1, 2))
        surrogate = (dk * k).sum()
        return (value + surrogate - surrogate.detach()) / n
    else:  # FITC: K ~ Q + Lambda, Q = Kfu Kuu^-1 Kuf, Lambda = diag(K - Q) + noise; Woodbury on M x M
        m = z.shape[0]
        lu = _chol(rbf(z, z, ls, sf2) + 1e-8 * sf2[:, None, None] * torch.eye(m, dtype=x.dtype))
        v = torch.linalg.solve_triangular(lu, rbf(z, x, ls, sf2), upper=False)  # (O, M, N)
        lam = (sf2[:, None] - v.square().sum(1)).clamp_min(0.0) + n2[:, None]  # (O, N)
        vs = v / lam.sqrt()[:, None, :]
        lb = _chol(torch.eye(m, dtype=x.dtype) + vs @ vs.transpose(1, 2))
        c = torch.linalg.solve_triangular(lb, vs @ (y / lam.sqrt())[..., None], upper=False)
        quad = (y.square() / lam).sum(-1) - c.square().sum((1, 2))
        logdet = lam.log().sum(-1) + 2.0 * lb.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return (0.5 * (quad + logdet + n * _LOG2PI)).sum() / n


class GPRegressor:
    """Multi-output GP regression on generic arrays: `fit_xy(X (N, I), Y (N, O))`, `predict(x (B, I))`.
    The attributes listed in the module docstring exist after a fit."""

    def __init__(self, cfg: GPConfig | None = None, seed: int = 0) -> None:
        self.cfg = cfg or GPConfig()
        self.rng = np.random.default_rng([seed, 41])
        self.fitted = False
        self.sparse = self.cfg.inducing > 0
        self.X: Tensor
        self.lengthscales: Tensor
        self.signal_var: Tensor
        self.noise_var: Tensor
        self.y_mean: Tensor
        self.beta: Tensor
        self.chol: Tensor | None = None
        self._l1: Tensor  # with a = l1^-1 k: var_f = signal_var - |a|^2 (+ |l2^-1 a|^2 for FITC)
        self._l2: Tensor | None = None

    # fitting ------------------------------------------------------------------------------------
    def fit_xy(self, x_data: Any, y_data: Any) -> FitStats:
        """Fit hyper-parameters on X (N, I), Y (N, O); report held-out figures; condition on all points.

        FitStats: epochs = optimiser iterations, train_loss = final NLL per point (standardised),
        val_loss = held-out negative log predictive density per point and output (standardised),
        val_mse = held-out MSE of the mean in Y units (both nan without a held-out split)."""
        cfg = self.cfg
        x = torch.as_tensor(np.asarray(x_data, np.float64))
        y = torch.as_tensor(np.asarray(y_data, np.float64))
        if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0] or x.shape[0] < 2:
            raise ValueError(f"fit_xy expects X (N, I) and Y (N, O) with N >= 2; "
                             f"got {tuple(x.shape)}, {tuple(y.shape)}")
        if not (torch.isfinite(x).all() and torch.isfinite(y).all()):
            raise ValueError("GP data contain NaN or inf")
        if len(x) > cfg.max_points:
            keep = (torch.as_tensor(self.rng.choice(len(x), cfg.max_points, replace=False)) if cfg.subset == "random"
                    else torch.arange(len(x) - cfg.max_points, len(x)))
            x, y = x[keep], y[keep]
        tr, va = split(len(x), cfg.val_fraction, self.rng)
        x_mu, x_sd = x[tr].mean(0), x[tr].std(0, unbiased=False).clamp_min(1e-9)
        y_mu, y_sd = y[tr].mean(0), y[tr].std(0, unbiased=False).clamp_min(1e-9)
        xn, yn = (x - x_mu) / x_sd, ((y - y_mu) / y_sd).T  # (N, I), (O, N)
        z0 = None
        if self.sparse:
            m = min(cfg.inducing, len(tr))
            z0 = xn[tr][torch.as_tensor(self.rng.choice(len(tr), m, replace=False))]
        hyp = _Hyper(y.shape[1], x.shape[1], cfg.init_noise, cfg.noise_floor, z0)
        if hyp.z is not None and not cfg.optimize_inducing:
            hyp.z.requires_grad_(False)
        iters, loss = self._optimise(hyp, xn[tr], yn[:, tr])
        ls, sf2, n2 = (t.detach() for t in hyp.values())
        z = None if hyp.z is None else hyp.z.detach() * x_sd + x_mu
        # store in data units: lengthscales scale with the input std, variances with the output variance
        self.lengthscales, self.signal_var, self.noise_var = ls * x_sd, sf2 * y_sd.square(), n2 * y_sd.square()
        self.y_mean = y_mu
        val_loss = val_mse = float("nan")
        self.fitted = True
        if len(va):
            self._condition(x[tr], y[tr], z)
            mean, var = self.predict(x[va], noise=True)
            val_mse = float((mean - y[va]).square().mean())
            std_var = var / y_sd.square()
            val_loss = float((0.5 * ((mean - y[va]).square() / var + std_var.log() + _LOG2PI)).mean())
        self._condition(x, y, z)
        return FitStats(iters, loss, val_loss, val_mse)

    def _optimise(self, hyp: _Hyper, x: Tensor, y: Tensor) -> tuple[int, float]:
        params = [p for p in hyp.parameters() if p.requires_grad]

        cfg = self.cfg

        def objective() -> Tensor:
            return _nll(x, y, *hyp.values(), hyp.z) + hyp.curb(cfg.max_snr, cfg.max_lengthscale) / x.shape[0]

        def closure() -> Tensor:
            opt.zero_grad()
            loss = objective()
            loss.backward()
            return loss

        if self.cfg.optimizer == "lbfgs":
            opt = torch.optim.LBFGS(params, lr=1.0, max_iter=self.cfg.iters, line_search_fn="strong_wolfe",
                                    tolerance_grad=1e-6, tolerance_change=1e-8)
            opt.step(closure)
            iters = int(opt.state_dict()["state"][0]["n_iter"])
        else:
            opt = torch.optim.Adam(params, lr=self.cfg.lr)
            for _ in range(self.cfg.iters):
                opt.step(closure)
            iters = self.cfg.iters
        with torch.no_grad():
            return iters, float(objective())

    def _condition(self, x: Tensor, y: Tensor, z: Tensor | None) -> None:
        """Solve for beta and the factors on data (x (N, I), y (N, O)) with the current hyper-parameters."""
        ls, sf2, n2 = self.lengthscales, self.signal_var, self.noise_var
        r = (y - self.y_mean).T[..., None]  # (O, N, 1)
        if z is None:
            lower = _chol(rbf(x, x, ls, sf2) + n2[:, None, None] * torch.eye(len(x), dtype=x.dtype))
            self.X, self.chol, self._l1, self._l2 = x, lower, lower, None
            self.beta = torch.cholesky_solve(r, lower)[..., 0]
            return
        m = len(z)
        kuu = rbf(z, z, ls, sf2) + 1e-8 * sf2[:, None, None] * torch.eye(m, dtype=x.dtype)
        lu = _chol(kuu)
        kuf = rbf(z, x, ls, sf2)
        v = torch.linalg.solve_triangular(lu, kuf, upper=False)  # (O, M, N)
        lam = (sf2[:, None] - v.square().sum(1)).clamp_min(0.0) + n2[:, None]  # (O, N)
        # A = Kuu + Kuf Lambda^-1 Kfu = Lu B Lu^T with the well-conditioned B = I + V Lambda^-1 V^T
        vl = v / lam[:, None, :]
        lb = _chol(torch.eye(m, dtype=x.dtype) + vl @ v.transpose(1, 2))
        self.X, self.chol, self._l1, self._l2 = z, None, lu, lb
        # beta = A^-1 Kuf Lambda^-1 r = Lu^-T B^-1 V Lambda^-1 r
        self.beta = torch.linalg.solve_triangular(lu.transpose(1, 2), torch.cholesky_solve(vl @ r, lb),
                                                  upper=True)[..., 0]

    # prediction ---------------------------------------------------------------------------------
    @property
    def iK(self) -> Tensor:  # noqa: N802 - the name PILCO's papers use
        """(O, N, N): var_f(x) = signal_var - k(x, X) @ iK @ k(X, x); see the module docstring."""
        require_fitted(self.fitted, "GP")
        if self._l2 is None:
            return torch.cholesky_inverse(self._l1)
        # FITC: Kuu^-1 - A^-1 = Lu^-T (I - B^-1) Lu^-1, without subtracting two large inverses
        eye = torch.eye(self._l2.shape[-1], dtype=self._l2.dtype)
        inner = eye - torch.cholesky_inverse(self._l2)
        lut = self._l1.transpose(1, 2)
        left = torch.linalg.solve_triangular(lut, inner, upper=True)  # Lu^-T (I - B^-1)
        ik = torch.linalg.solve_triangular(lut, left.transpose(1, 2), upper=True).transpose(1, 2)
        return 0.5 * (ik + ik.transpose(1, 2))

    def predict(self, x: Any, noise: bool = False) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance per output: x (B, I) -> mean (B, O), var (B, O), float64.
        var is the latent function's, plus noise_var when `noise` (the variance of a new observation)."""
        require_fitted(self.fitted, "GP")
        x = torch.as_tensor(x).to(torch.float64)
        if x.ndim != 2 or x.shape[1] != self.X.shape[1]:
            raise ValueError(f"predict expects x (B, {self.X.shape[1]}), got {tuple(x.shape)}")
        ks = rbf(self.X, x, self.lengthscales, self.signal_var)  # (O, N, B)
        mean = self.y_mean + (self.beta[:, None, :] @ ks)[:, 0, :].T
        a = torch.linalg.solve_triangular(self._l1, ks, upper=False)  # (O, N, B)
        var = self.signal_var[:, None] - a.square().sum(1)
        if self._l2 is not None:
            var = var + torch.linalg.solve_triangular(self._l2, a, upper=False).square().sum(1)
        var = var.clamp_min(1e-12).T
        return mean, var + self.noise_var if noise else var


class GPModel(GPRegressor):
    """A GP dynamics model: inputs (obs, clipped action) (D+A), outputs the delta next_obs - obs (D).

    Built from a Task (achieved goals via its achieved_slice) or from dims (D, A) (no achieved goal).
    step: next = obs + mean, or a sample when cfg.step_mode == "sample". Float64 inside; step returns
    the dtype of obs.
    """

    dtype = torch.float32

    def __init__(self, task_or_dims: Task | tuple[int, int], cfg: GPConfig | None = None, seed: int = 0) -> None:
        super().__init__(cfg, seed)
        if isinstance(task_or_dims, Task):
            self.task: Task | None = task_or_dims
            self.obs_dim, self.act_dim = task_or_dims.obs_dim, task_or_dims.act_dim
        else:
            self.task = None
            self.obs_dim, self.act_dim = (int(v) for v in task_or_dims)
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def deterministic(self) -> bool:
        """True with step_mode "mean" (no sampling)."""
        return self.cfg.step_mode == "mean"

    def fit(self, data: Transitions) -> FitStats:
        """Fit on N transitions: X = (obs, clipped action) (N, D+A), Y = next_obs - obs (N, D)."""
        obs, action, nxt = (np.asarray(a, np.float64) for a in data[:3])
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim or action.shape != (len(obs), self.act_dim) \
                or nxt.shape != obs.shape:
            raise ValueError(f"transitions must be obs (N, {self.obs_dim}), action (N, {self.act_dim}), "
                             f"next_obs (N, {self.obs_dim}); got {obs.shape}, {action.shape}, {nxt.shape}")
        return self.fit_xy(np.concatenate([obs, np.clip(action, -1.0, 1.0)], 1), nxt - obs)

    def step(self, obs: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, D), (B, A) -> next obs (B, D) in obs's dtype."""
        require_fitted(self.fitted, "GPModel")
        x = model_inputs(obs, action, self.obs_dim, self.act_dim, torch.float64)
        mean, var = self.predict(x, noise=True)
        if self.cfg.step_mode == "sample":
            gen = generator if generator is not None else self.generator
            mean = mean + var.sqrt() * torch.randn(mean.shape, generator=gen, dtype=mean.dtype)
        return (obs.to(torch.float64) + mean).to(obs.dtype)

    def achieved(self, obs: Tensor) -> Tensor:
        """(..., D) -> (..., G), via task.achieved_slice."""
        return achieved_of(self.task, obs)
