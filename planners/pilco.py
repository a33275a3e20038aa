"""PILCO's analytic policy evaluation (Deisenroth & Rasmussen 2011): moment matching of a Gaussian
state through GP dynamics, an RBF controller with sine squashing, and the saturating cost.

Everything works on plain float64 torch tensors of GP hyper-parameters (`GPParams`), so this module
needs no particular GP implementation. One time step of `propagate`:

  x ~ N(m, s) (S,)  -> augment with sin/cos of the angle dims         z = (x, trig)  (S + 2k,)
                    -> controller u = u_max sin(rbf(z[policy_idx]))    (A,)
                    -> GP on (z[dyn_idx], u) predicts delta = x' - x   (S,)
                    -> x' ~ N(m + E[delta], s + cov(delta) + cov(x, delta) + cov(x, delta)^T)

Each moment-matching function maps an input Gaussian N(m (D,), s (D, D)) to the output mean M (E,),
covariance S (E, E) and V (D, E) = s^-1 cov(input, output), so the cross-covariance of any other
variable y jointly Gaussian with the input is cov(y, input) @ V (the convention of PILCO's code).
The formulas are exact for the GP posterior under a Gaussian input (Deisenroth's thesis, sec. 2.3);
tests/unit/test_pilco.py checks them against Monte Carlo sampling.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor, nn


class GPParams(NamedTuple):
    """E independent ARD-RBF GPs on shared support points, in data units, float64.

    X (N, D) training (or inducing) inputs; beta (E, N) with mean_a(x) = mean[a] + k_a(x, X) @ beta[a];
    iK (E, N, N) with var_a(x) = signal_var[a] - k_a(x, X) iK[a] k_a(X, x), or None for a deterministic
    function (an RBF network: the mean only); lengthscales (E, D); signal_var (E,); mean (E,) the
    constant prior mean; pair_w (P, N, N) the cached beta_a beta_b^T of the pairs a <= b (`prepare`), or None.
    k_a(x, x') = signal_var[a] exp(-0.5 sum_d ((x_d - x'_d) / lengthscales[a, d])^2).
    """

    X: Tensor
    beta: Tensor
    iK: Tensor | None
    lengthscales: Tensor
    signal_var: Tensor
    mean: Tensor
    pair_w: Tensor | None = None


def _sym(s: Tensor) -> Tensor:
    return 0.5 * (s + s.transpose(-1, -2))


def pair_weights(gp: GPParams, ia: Tensor, ib: Tensor) -> Tensor:
    """beta_a beta_b^T for the output pairs (ia, ib) (P,): (P, N, N). A constant of the fitted GP:
    `prepare` stores it (gp.pair_w) so that every moment-matching call reuses it."""
    if gp.pair_w is not None:
        return gp.pair_w
    return gp.beta[ia][:, :, None] * gp.beta[ib][:, None, :]


def prepare(gp: GPParams) -> GPParams:
    """gp with its pair weights computed once (see `pair_weights`)."""
    ia, ib = torch.triu_indices(gp.beta.shape[0], gp.beta.shape[0])
    return gp._replace(pair_w=pair_weights(gp._replace(pair_w=None), ia, ib).detach())


def gp_moments(gp: GPParams, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Exact mean, covariance and input-output covariance of GP outputs at a Gaussian input.

    m (D,), s (D, D) -> M (E,), S (E, E), V (D, E) with cov(x, f) = s @ V. With gp.iK None the
    outputs are a deterministic RBF network (no posterior-variance term).
    """
    x, beta, ls, sf2 = gp.X, gp.beta, gp.lengthscales, gp.signal_var
    n_out = ls.shape[0]
    nu = x - m  # (N, D)
    il = ls.pow(-2)  # (E, D) inverse squared lengthscales
    # mean: q_ai = sf2_a |s L_a^-1 + I|^-1/2 exp(-0.5 nu_i^T (s + L_a)^-1 nu_i), L_a = diag(ls_a^2);
    # |s L^-1 + I| = |s + L| |L^-1|. Small SPD systems go through Cholesky (the cheapest LAPACK call here)
    chol = torch.linalg.cholesky_ex(s + torch.diag_embed(ls.square()))[0]  # (E, D, D)
    t = torch.cholesky_inverse(chol) @ nu.T  # (E, D, N) = (s + L_a)^-1 nu^T
    logdet_b = 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1) + il.log().sum(-1)  # (E,)
    q = torch.exp((sf2.log() - 0.5 * logdet_b)[:, None] - 0.5 * (nu.T * t).sum(1))  # (E, N)
    bq = beta * q
    mean_f = bq.sum(-1)  # (E,) without the prior mean
    v = torch.einsum("en,edn->de", bq, t)  # (D, E)
    # covariance: Q_ab,ij = k_a(X_i, m) k_b(X_j, m) |R|^-1/2 exp(0.5 z^T R^-1 s z), z = L_a^-1 nu_i + L_b^-1 nu_j,
    # over the pairs a <= b only (Q_ba = Q_ab^T). R = s G + I with G = diag(il_a + il_b); through the SPD
    # P = s + G^-1: |R| = |P| |G| and R^-1 s = G^-1 - G^-1 P^-1 G^-1 (symmetric; s may be singular)
    ia, ib = torch.triu_indices(n_out, n_out)
    zeta = nu[None] * il[:, None, :]  # (E, N, D)
    logk = sf2.log()[:, None] - 0.5 * (nu[None] * zeta).sum(-1)  # (E, N)
    ig = 1.0 / (il[ia] + il[ib])  # (P, D) = diag of G^-1
    chol_p = torch.linalg.cholesky_ex(s + torch.diag_embed(ig))[0]
    tt = torch.diag_embed(ig) - ig[:, :, None] * torch.cholesky_inverse(chol_p) * ig[:, None, :]  # R^-1 s
    half = -0.5 * chol_p.diagonal(dim1=-2, dim2=-1).log().sum(-1, keepdim=True) + 0.25 * ig.log().sum(-1, keepdim=True)
    # log Q_ij = u_i + w_j + zeta_a,i^T T zeta_b,j as one batched product of augmented vectors
    # (T zeta_a,i, u_i, 1) . (zeta_b,j, 1, w_j): the only (P, N, N) tensors are the product and its exp;
    # half = -0.5 log|R| / 2 goes to each side
    za, zb = zeta[ia] @ tt, zeta[ib] @ tt  # (P, N, D)
    u = logk[ia] + 0.5 * (za * zeta[ia]).sum(-1) + half  # (P, N)
    w = logk[ib] + 0.5 * (zb * zeta[ib]).sum(-1) + half
    ones = torch.ones_like(u)[..., None]
    left = torch.cat([za, u[..., None], ones], -1)  # (P, N, D + 2)
    right = torch.cat([zeta[ib], ones, w[..., None]], -1)
    qab = torch.exp(left @ right.transpose(-1, -2))  # (P, N, N)
    second = (qab * pair_weights(gp, ia, ib)).sum((-1, -2))  # (P,) E[m_a(x) m_b(x)] = beta_a^T Q_ab beta_b
    full = torch.zeros(n_out, n_out, dtype=m.dtype).index_put((ia, ib), second).index_put((ib, ia), second)
    cov = full - mean_f[:, None] * mean_f[None, :]
    if gp.iK is not None:  # + E[var_a(x)] = sf2_a - tr(iK_a Q_aa), >= 0 (rounding in an ill-conditioned iK is not)
        e_var = (sf2 - (gp.iK * qab[ia == ib]).sum((-1, -2))).clamp_min(0.0)
        cov = cov + torch.diag(e_var)
    return gp.mean + mean_f, _sym(cov), v


def sincos_moments(m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of (sin a_1, cos a_1, ..., sin a_k, cos a_k) for a ~ N(m (k,), s (k, k)).

    -> M (2k,), S (2k, 2k), V (k, 2k) with cov(a, out) = s @ V. Exact (trigonometric identities and
    E[cos(w^T a)] = exp(-w^T s w / 2) cos(w^T m)).
    """
    k = m.shape[0]
    var = torch.diagonal(s)
    e = torch.exp(-0.5 * var)
    mean = torch.stack([e * torch.sin(m), e * torch.cos(m)], -1).reshape(2 * k)
    vp = var[:, None] + var[None, :] + 2.0 * s  # Var(a_i + a_j)
    vm = var[:, None] + var[None, :] - 2.0 * s  # Var(a_i - a_j)
    mp, mm = m[:, None] + m[None, :], m[:, None] - m[None, :]
    ep, em = torch.exp(-0.5 * vp), torch.exp(-0.5 * vm)
    ss = 0.5 * (em * torch.cos(mm) - ep * torch.cos(mp))  # E[sin a_i sin a_j]
    cc = 0.5 * (em * torch.cos(mm) + ep * torch.cos(mp))  # E[cos a_i cos a_j]
    sc = 0.5 * (ep * torch.sin(mp) + em * torch.sin(mm))  # E[sin a_i cos a_j]
    second = torch.stack([torch.stack([ss, sc], -1), torch.stack([sc.T, cc], -1)], -2)  # (k, k, 2, 2)
    second = second.permute(0, 2, 1, 3).reshape(2 * k, 2 * k)
    cov = second - mean[:, None] * mean[None, :]
    v = torch.zeros(k, 2 * k, dtype=m.dtype)
    idx = torch.arange(k)
    v = v.index_put((idx, 2 * idx), e * torch.cos(m)).index_put((idx, 2 * idx + 1), -e * torch.sin(m))
    return mean, _sym(cov), v


def sincos_points(a: Tensor) -> Tensor:
    """(..., k) angles -> (..., 2k) = (sin a_1, cos a_1, ..., sin a_k, cos a_k), as sincos_moments orders them."""
    return torch.stack([torch.sin(a), torch.cos(a)], -1).flatten(-2)


def sin_squash_moments(m: Tensor, s: Tensor, u_max: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of u = u_max * sin(x) for x ~ N(m (A,), s (A, A)): M (A,), S (A, A), V (A, A). Exact:
    E[sin x_i sin x_j] = (E[cos(x_i - x_j)] - E[cos(x_i + x_j)]) / 2."""
    var = torch.diagonal(s)
    e = torch.exp(-0.5 * var)
    mean = e * torch.sin(m)
    vsum = var[:, None] + var[None, :]
    second = 0.5 * (torch.exp(-0.5 * vsum + s) * torch.cos(m[:, None] - m[None, :])
                    - torch.exp(-0.5 * vsum - s) * torch.cos(m[:, None] + m[None, :]))
    scale = u_max[:, None] * u_max[None, :]
    return u_max * mean, scale * (second - mean[:, None] * mean[None, :]), torch.diag(u_max * e * torch.cos(m))


def augment(m: Tensor, s: Tensor, angle_idx: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """Joint Gaussian of (x, sin/cos of x[angle_idx]): m (S,), s (S, S) -> (S + 2k,), (S + 2k, S + 2k)."""
    if not angle_idx:
        return m, s
    idx = list(angle_idx)
    mt, st, vt = sincos_moments(m[idx], s[idx][:, idx])
    c = s[:, idx] @ vt
    return torch.cat([m, mt]), torch.cat([torch.cat([s, c], 1), torch.cat([c.T, st], 1)], 0)


def augment_points(x: Tensor, angle_idx: tuple[int, ...]) -> Tensor:
    """The point version of `augment`: (..., S) -> (..., S + 2k)."""
    if not angle_idx:
        return x
    return torch.cat([x, sincos_points(x[..., list(angle_idx)])], -1)


class RBFController(nn.Module):
    """u = u_max * sin(sum_i w_i exp(-0.5 |(x - c_i) / l|^2)): an RBF network squashed into [-u_max, u_max].

    centers (n, D), log_lengthscales (A, D), weights (A, n); u_max (A,). x (B, D) -> u (B, A).
    """

    def __init__(self, n_basis: int, in_dim: int, u_max: Tensor, generator: torch.Generator | None = None,
                 center_mean: Tensor | None = None, center_std: Tensor | None = None) -> None:
        super().__init__()
        a = u_max.shape[0]
        mean = torch.zeros(in_dim, dtype=torch.float64) if center_mean is None else center_mean.double()
        std = torch.ones(in_dim, dtype=torch.float64) if center_std is None else center_std.double()
        noise = torch.randn(n_basis, in_dim, generator=generator, dtype=torch.float64)
        self.centers = nn.Parameter(mean + std * noise)
        self.log_lengthscales = nn.Parameter(std.log().expand(a, in_dim).clone())
        self.weights = nn.Parameter(0.1 * torch.randn(a, n_basis, generator=generator, dtype=torch.float64))
        self.register_buffer("u_max", u_max.double())

    def as_gp(self) -> GPParams:
        """The pre-squash RBF network as a deterministic GPParams (signal_var 1, no iK)."""
        a = self.weights.shape[0]
        one = torch.ones(a, dtype=torch.float64)
        return GPParams(self.centers, self.weights, None, self.log_lengthscales.exp(), one, 0.0 * one)

    def forward(self, x: Tensor) -> Tensor:
        ls = self.log_lengthscales.exp()  # (A, D)
        d = (x[:, None, None, :] - self.centers[None, None]) / ls[None, :, None, :]  # (B, A, n, D)
        pre = (torch.exp(-0.5 * d.square().sum(-1)) * self.weights[None]).sum(-1)  # (B, A)
        return self.u_max * torch.sin(pre)

    def moments(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Moments of u at x ~ N(m (D,), s (D, D)): M (A,), S (A, A), V (D, A), cov(x, u) = s @ V."""
        m1, s1, v1 = gp_moments(self.as_gp(), m, s)
        m2, s2, v2 = sin_squash_moments(m1, s1, self.u_max)
        return m2, s2, v1 @ v2


@dataclass(frozen=True)
class PilcoModel:
    """How one task's state is wired through PILCO; indices refer to the augmented state z = (x, trig).

    state_dim: S, the modelled state x (angles in radians, unwrapped);
    angle_idx: dims of x that get sin/cos appended (z has S + 2k dims, sin/cos interleaved per angle);
    policy_idx: dims of z the controller sees; dyn_idx: dims of z the GP sees (the action follows them);
    cost_idx: dims of z the cost sees; cost_target (len(cost_idx),); cost_weight (C, C) positive
    semi-definite; cost_width sigma_c of the saturating cost 1 - exp(-|z - target|^2_W / (2 sigma_c^2)).
    """

    state_dim: int
    angle_idx: tuple[int, ...]
    policy_idx: tuple[int, ...]
    dyn_idx: tuple[int, ...]
    cost_idx: tuple[int, ...]
    cost_target: tuple[float, ...]
    cost_weight: tuple[tuple[float, ...], ...]
    cost_width: float

    def weight(self) -> tuple[Tensor, Tensor]:
        """(target (C,), W / sigma_c^2 (C, C)) as float64 tensors."""
        w = torch.tensor(self.cost_weight, dtype=torch.float64) / self.cost_width**2
        return torch.tensor(self.cost_target, dtype=torch.float64), w

    def cost_root(self) -> tuple[Tensor, Tensor]:
        """(target (C,), G (C, C)) with G the symmetric square root of W / sigma_c^2."""
        target, w = self.weight()
        vals, vecs = torch.linalg.eigh(w)
        return target, (vecs * vals.clamp_min(0.0).sqrt()) @ vecs.T


def saturating_cost(m: Tensor, s: Tensor, target: Tensor, root: Tensor) -> Tensor:
    """E[1 - exp(-0.5 (z - target)^T W (z - target))] for z ~ N(m (C,), s (C, C)), W = root @ root
    (root symmetric, W including 1 / sigma_c^2). With d = root (m - target) and B = I + root s root:
    1 - |B|^-1/2 exp(-0.5 d^T B^-1 d) (|I + s W| = |B|, W (I + s W)^-1 = root B^-1 root). -> ()"""
    b = torch.eye(m.shape[0], dtype=m.dtype) + root @ s @ root
    chol = torch.linalg.cholesky_ex(b)[0]
    y = torch.linalg.solve_triangular(chol, (root @ (m - target))[:, None], upper=False)
    return 1.0 - torch.exp(-0.5 * y.square().sum() - chol.diagonal().log().sum())


def saturating_cost_points(z: Tensor, target: Tensor, root: Tensor) -> Tensor:
    """The cost at points: z (..., C) -> (...)."""
    return 1.0 - torch.exp(-0.5 * ((z - target) @ root).square().sum(-1))


def _step(m: Tensor, s: Tensor, ma: Tensor, sa: Tensor, dynamics: GPParams, policy: RBFController,
          model: PilcoModel) -> tuple[Tensor, Tensor]:
    """propagate, given the augmented moments (ma, sa) of (m, s)."""
    n_state = model.state_dim
    ip = list(model.policy_idx)
    mu, su, vu = policy.moments(ma[ip], sa[ip][:, ip])
    cu = sa[:, ip] @ vu  # cov(z, u)
    mf = torch.cat([ma, mu])
    sf = torch.cat([torch.cat([sa, cu], 1), torch.cat([cu.T, su], 1)], 0)
    idx = list(model.dyn_idx) + list(range(ma.shape[0], mf.shape[0]))
    md, sd, vd = gp_moments(dynamics, mf[idx], sf[idx][:, idx])
    c = sf[:n_state, idx] @ vd  # cov(x, delta)
    return m + md, _sym(s + sd + c + c.T)


def propagate(m: Tensor, s: Tensor, dynamics: GPParams, policy: RBFController, model: PilcoModel
              ) -> tuple[Tensor, Tensor]:
    """One time step of the state distribution: x ~ N(m (S,), s (S, S)) -> N(m', s') (see the module doc)."""
    return _step(m, s, *augment(m, s, model.angle_idx), dynamics, policy, model)


def _aug_cost(ma: Tensor, sa: Tensor, model: PilcoModel, root: tuple[Tensor, Tensor]) -> Tensor:
    ic = list(model.cost_idx)
    return saturating_cost(ma[ic], sa[ic][:, ic], *root)


def expected_cost(m: Tensor, s: Tensor, model: PilcoModel) -> Tensor:
    """The saturating cost in expectation over x ~ N(m (S,), s (S, S)) -> ()."""
    return _aug_cost(*augment(m, s, model.angle_idx), model, model.cost_root())


def trajectory_cost(m0: Tensor, s0: Tensor, dynamics: GPParams, policy: RBFController, model: PilcoModel,
                    horizon: int) -> tuple[Tensor, Tensor]:
    """Expected cost of each step t = 1..horizon from x_0 ~ N(m0, s0): (horizon,), and the last state's
    std (S,) as a diagnostic."""
    root = model.cost_root()
    m, s = m0, s0
    ma, sa = augment(m, s, model.angle_idx)
    costs = []
    for _ in range(horizon):
        m, s = _step(m, s, ma, sa, dynamics, policy, model)
        ma, sa = augment(m, s, model.angle_idx)  # shared by this step's cost and the next step
        costs.append(_aug_cost(ma, sa, model, root))
    return torch.stack(costs), torch.diagonal(s).clamp_min(0.0).sqrt()


def point_cost(x: Tensor, model: PilcoModel) -> Tensor:
    """The cost at states x (..., S) -> (...)."""
    return saturating_cost_points(augment_points(x, model.angle_idx)[..., list(model.cost_idx)], *model.cost_root())


@dataclass(frozen=True)
class PolicySearchResult:
    """What `optimise_policy` reports: expected total cost before and after, cost evaluations (each a
    forward and backward pass over the horizon), seconds."""

    cost_before: float
    cost_after: float
    evaluations: int
    seconds: float


def optimise_policy(policy: RBFController, m0: Tensor, s0: Tensor, dynamics: GPParams, model: PilcoModel,
                    horizon: int, iters: int = 50, lr: float = 0.05, method: str = "lbfgs") -> PolicySearchResult:
    """Minimise the expected total cost over the controller's parameters by autograd: L-BFGS (strong
    Wolfe line search, `iters` iterations) or Adam (`iters` steps of size lr). Keeps the best parameters
    seen, so a NaN in a line search cannot spoil the controller."""
    start = time.perf_counter()
    params = list(policy.parameters())

    def total() -> Tensor:
        return trajectory_cost(m0, s0, dynamics, policy, model, horizon)[0].sum()

    with torch.no_grad():
        before = float(total())
    best = [before, [p.detach().clone() for p in params]]
    n_eval = 0

    def closure() -> Tensor:
        nonlocal n_eval
        opt.zero_grad()
        loss = total()
        if not torch.isfinite(loss):
            return torch.tensor(math.inf, dtype=torch.float64)
        loss.backward()
        n_eval += 1
        value = float(loss.detach())
        if value < best[0]:
            best[0], best[1] = value, [p.detach().clone() for p in params]
        return loss

    if method == "lbfgs":
        opt: torch.optim.Optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=iters, max_eval=int(iters * 1.5),
                                                       line_search_fn="strong_wolfe", history_size=20)
        opt.step(closure)
    elif method == "adam":
        opt = torch.optim.Adam(params, lr=lr)
        for _ in range(iters):
            opt.step(closure)
    else:
        raise ValueError(f"unknown policy optimiser {method!r}; valid: lbfgs, adam")
    with torch.no_grad():
        for p, b in zip(params, best[1]):
            p.copy_(b)
    return PolicySearchResult(before, best[0], n_eval, time.perf_counter() - start)
