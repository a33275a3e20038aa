"""PILCO's analytic pieces against Monte Carlo sampling of the same quantities, and the agent's wiring."""

import numpy as np
import pytest
import torch

from planners.pilco import (
    GPParams,
    PilcoModel,
    RBFController,
    gp_moments,
    point_cost,
    prepare,
    propagate,
    saturating_cost,
    sin_squash_moments,
    sincos_moments,
    sincos_points,
    trajectory_cost,
)

torch.set_num_threads(1)
F64 = torch.float64
N_MC = 100_000
SE = 5.0  # Monte Carlo tolerance in standard errors


def _gaussian(d: int, seed: int, scale: float = 0.4) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(d, d, generator=g, dtype=F64) * scale
    return torch.randn(d, generator=g, dtype=F64) * 0.3, a @ a.T + 0.05 * torch.eye(d, dtype=F64)


def _samples(m: torch.Tensor, s: torch.Tensor, n: int = N_MC, seed: int = 1) -> torch.Tensor:
    torch.manual_seed(seed)
    return torch.distributions.MultivariateNormal(m, s).sample((n,))


def _kernel(a, b, ls, sf2):
    """(O, Na, Nb) ARD RBF, written independently of the module under test."""
    return torch.stack([v * torch.exp(-0.5 * torch.cdist(a / ell, b / ell).square()) for ell, v in zip(ls, sf2)])


def _exact_gp(seed: int = 0, n: int = 40, d: int = 3) -> GPParams:
    """An exact GP conditioned on a smooth two-output function, hyper-parameters chosen by hand."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=F64)
    y = torch.stack([torch.sin(x[:, 0]) + x[:, 1] * x[:, 2], torch.cos(x[:, 1]) - 0.5 * x[:, 0]], 1)
    ls = torch.tensor([[1.0, 0.8, 1.5], [0.7, 1.2, 2.0]], dtype=F64)
    sf2, sn2 = torch.tensor([1.5, 0.8], dtype=F64), torch.tensor([0.01, 0.02], dtype=F64)
    ik = torch.linalg.inv(_kernel(x, x, ls, sf2) + sn2[:, None, None] * torch.eye(n, dtype=F64))
    mean = torch.tensor([0.3, -0.2], dtype=F64)
    return GPParams(x, (ik @ (y.T - mean[:, None])[..., None])[..., 0], ik, ls, sf2, mean)


def _posterior(gp: GPParams, xs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GP posterior mean and latent variance at points xs (B, D): (B, E), (B, E)."""
    k = _kernel(xs, gp.X, gp.lengthscales, gp.signal_var)  # (E, B, N)
    mean = (k @ gp.beta[..., None])[..., 0].T + gp.mean
    var = gp.signal_var[:, None] - ((k @ gp.iK) * k).sum(-1)
    return mean, var.T


def _close(analytic: torch.Tensor, per_sample: torch.Tensor) -> None:
    """analytic equals the mean over the sample axis 0 of per_sample within SE standard errors."""
    n = per_sample.shape[0]
    est, se = per_sample.mean(0), per_sample.std(0) / n**0.5
    np.testing.assert_array_less((analytic.detach() - est).abs(), SE * se + 1e-9)


def _check(xs, fs, mean, cov, v, extra_var=None):
    """Mean, covariance (plus diag E[extra_var]) and cross-covariance against samples xs, fs. The
    cross-covariance is compared as (sample cov of xs) @ v, which cancels part of the sampling noise."""
    fc, xc = fs - fs.mean(0), xs - xs.mean(0)
    _close(mean, fs)
    second = fc[:, :, None] * fc[:, None, :]
    if extra_var is not None:
        second = second + torch.diag_embed(extra_var)
    _close(cov, second)
    s = torch.cov(xs.T)
    _close(s @ v, xc[:, :, None] * fc[:, None, :])


@pytest.mark.parametrize("prepared", [False, True])
def test_gp_moment_matching_equals_monte_carlo(prepared):
    gp = _exact_gp()
    gp = prepare(gp) if prepared else gp
    m, s = _gaussian(3, seed=2)
    mean, cov, v = gp_moments(gp, m, s)
    xs = _samples(m, s)
    mu, var = _posterior(gp, xs)
    # law of total variance: Cov = Cov(posterior mean) + diag E[posterior variance]; outputs independent
    _check(xs, mu, mean, cov, v, var)


def test_deterministic_rbf_network_moments_equal_monte_carlo():
    gp = _exact_gp()._replace(iK=None)
    m, s = _gaussian(3, seed=4)
    mean, cov, v = gp_moments(gp, m, s)
    xs = _samples(m, s)
    mu = _posterior(gp._replace(iK=torch.zeros_like(_exact_gp().iK)), xs)[0]
    _check(xs, mu, mean, cov, v)


def test_sin_cos_and_squash_moments_equal_monte_carlo():
    m, s = _gaussian(2, seed=5, scale=0.8)  # two correlated angles, wide enough to wrap
    xs = _samples(m, s)
    mean, cov, v = sincos_moments(m, s)
    _check(xs, sincos_points(xs), mean, cov, v)
    u_max = torch.tensor([2.0, 0.5], dtype=F64)
    mean, cov, v = sin_squash_moments(m, s, u_max)
    _check(xs, u_max * torch.sin(xs), mean, cov, v)


def test_expected_saturating_cost_equals_monte_carlo():
    m, s = _gaussian(3, seed=6)
    c = torch.tensor([[1.0, -0.6, 0.0], [0.0, 0.0, 0.6]], dtype=F64)
    model = PilcoModel(3, (), (0,), (0,), (0, 1, 2), (0.1, 0.0, -0.2), tuple(map(tuple, (c.T @ c).tolist())), 0.25)
    target, root = model.cost_root()
    np.testing.assert_allclose(root @ root, model.weight()[1], atol=1e-12)
    expected = saturating_cost(m, s, target, root)
    _close(expected, point_cost(_samples(m, s), model))
    assert 0.05 < float(expected) < 0.95  # neither saturated nor trivial
    # a point mass gives the point cost
    tiny = saturating_cost(m, 1e-12 * torch.eye(3, dtype=F64), target, root)
    np.testing.assert_allclose(tiny, point_cost(m[None], model)[0], atol=1e-9)


def test_controller_squashing_bounds_and_moments():
    u_max = torch.tensor([1.0, 3.0], dtype=F64)
    pol = RBFController(20, 4, u_max, torch.Generator().manual_seed(0))
    with torch.no_grad():
        pol.weights.mul_(100.0)  # pre-squash outputs far beyond pi
        u = pol(torch.randn(5000, 4, dtype=F64) * 3)
    assert (u.abs() <= u_max + 1e-12).all() and (u.abs() > 0.9 * u_max).any()
    m, s = _gaussian(4, seed=7, scale=0.2)
    mean, cov, v = pol.moments(m, s)
    assert (mean.abs() <= u_max).all() and (torch.diagonal(cov) <= u_max**2 + 1e-9).all()
    assert torch.linalg.eigvalsh(cov).min() > -1e-9
    # moderate weights: the Gaussian approximation of the pre-squash output is close to Monte Carlo
    pol2 = RBFController(20, 4, u_max, torch.Generator().manual_seed(1))
    mean, cov, v = pol2.moments(m, s)
    xs = _samples(m, s, 100_000)
    with torch.no_grad():
        us = pol2(xs)
    np.testing.assert_allclose(mean.detach(), us.mean(0), atol=0.02)
    np.testing.assert_allclose(cov.detach(), torch.cov(us.T), atol=0.02)
    np.testing.assert_allclose((torch.cov(xs.T) @ v).detach(), torch.cov(torch.cat([xs, us], 1).T)[:4, 4:], atol=0.02)


def _cartpole_like() -> tuple[GPParams, PilcoModel, RBFController]:
    """A GP fitted by hand to a smooth made-up 2-state dynamics with one angle, and a controller."""
    g = torch.Generator().manual_seed(3)
    n = 60
    x = torch.randn(n, 2, generator=g, dtype=F64)  # (position, angle)
    u = torch.rand(n, 1, generator=g, dtype=F64) * 2 - 1
    inp = torch.cat([x[:, :1], torch.sin(x[:, 1:]), torch.cos(x[:, 1:]), u], 1)  # dyn_idx (0, 2, 3) + u
    y = torch.stack([0.1 * u[:, 0] + 0.05 * torch.sin(x[:, 1]), 0.2 * u[:, 0] - 0.1 * x[:, 0]], 1)
    ls = torch.full((2, 4), 1.2, dtype=F64)
    sf2, sn2 = torch.tensor([0.05, 0.1], dtype=F64), torch.tensor([1e-4, 1e-4], dtype=F64)
    ik = torch.linalg.inv(_kernel(inp, inp, ls, sf2) + sn2[:, None, None] * torch.eye(n, dtype=F64))
    gp = GPParams(inp, (ik @ y.T[..., None])[..., 0], ik, ls, sf2, torch.zeros(2, dtype=F64))
    model = PilcoModel(2, (1,), (0, 2, 3), (0, 2, 3), (0, 2, 3), (0.0, 0.0, -1.0),
                       ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)), 0.5)
    return gp, model, RBFController(10, 3, torch.ones(1, dtype=F64), g)


def test_one_step_propagation_is_close_to_monte_carlo():
    """Moment matching approximates the (non-Gaussian) GP input by a Gaussian: close, not exact."""
    gp, model, pol = _cartpole_like()
    m, s = torch.tensor([0.2, 0.5], dtype=F64), torch.tensor([[0.02, 0.005], [0.005, 0.03]], dtype=F64)
    m1, s1 = propagate(m, s, gp, pol, model)
    xs = _samples(m, s, 100_000)
    with torch.no_grad():
        z = torch.cat([xs[:, :1], torch.sin(xs[:, 1:]), torch.cos(xs[:, 1:])], 1)
        inp = torch.cat([z, pol(z)], 1)
        mu, var = _posterior(gp, inp)
        nxt = xs + mu + var.clamp_min(0).sqrt() * torch.randn_like(mu)
    np.testing.assert_allclose(m1.detach(), nxt.mean(0), atol=2e-3)
    np.testing.assert_allclose(s1.detach(), torch.cov(nxt.T), rtol=0.05, atol=2e-4)


def test_trajectory_cost_gradient_matches_finite_differences():
    gp, model, pol = _cartpole_like()
    gp = prepare(gp)
    m, s = torch.tensor([0.2, 0.5], dtype=F64), 0.01 * torch.eye(2, dtype=F64)

    def cost(weights):
        with torch.no_grad():
            pol.weights.copy_(weights)
        return trajectory_cost(m, s, gp, pol, model, 5)[0].sum()

    w0 = pol.weights.detach().clone()
    pol.zero_grad()
    cost(w0).backward()
    grad = pol.weights.grad.clone()
    eps, num = 1e-6, torch.zeros_like(w0)
    for j in range(w0.shape[1]):
        d = torch.zeros_like(w0)
        d[0, j] = eps
        with torch.no_grad():
            num[0, j] = (cost(w0 + d) - cost(w0 - d)) / (2 * eps)
    np.testing.assert_allclose(grad, num, rtol=1e-4, atol=1e-8)


def test_moments_use_world_models_gp_conventions():
    """GPParams built from world_models.gp give its predictions at a (nearly) point-mass input."""
    from world_models.gp import GPConfig, GPRegressor

    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 3))
    y = np.stack([np.sin(x[:, 0]) + 0.1 * x[:, 1], np.cos(x[:, 2])], 1) + 0.05 * rng.normal(size=(60, 2))
    for inducing in (0, 20):
        gp = GPRegressor(GPConfig(iters=30, val_fraction=0.0, inducing=inducing), seed=0)
        gp.fit_xy(x, y)
        params = prepare(GPParams(gp.X, gp.beta, gp.iK, gp.lengthscales, gp.signal_var, gp.y_mean))
        q = torch.tensor([0.3, -0.2, 0.5], dtype=F64)
        mean, cov, _ = gp_moments(params, q, 1e-10 * torch.eye(3, dtype=F64))
        p_mean, p_var = gp.predict(q[None])
        np.testing.assert_allclose(mean, p_mean[0], atol=1e-6)
        np.testing.assert_allclose(torch.diagonal(cov), p_var[0], rtol=1e-4, atol=1e-8)


def test_cartpole_wiring_angles_and_cost():
    from agents.pilco import WIRINGS

    w = WIRINGS["dmc:cartpole-swingup"]
    # dm-control obs (x, cos t, sin t, x_dot, t_dot), t = 0 upright; swing through t = 0 (phi = pi)
    t = np.linspace(np.pi, -np.pi + 0.1, 50) + np.linspace(0, 2 * np.pi - 0.2, 50)  # pi -> 3 pi - 0.1
    obs = np.stack([np.zeros(50), np.cos(t), np.sin(t), np.zeros(50), np.ones(50)], -1)[None]
    x = w.states(obs, np.zeros((1, 50, 0)))[0]
    assert abs(x[0, 2]) < 1e-9 and np.abs(np.diff(x[:, 2])).max() < 0.2  # unwrapped, continuous
    np.testing.assert_allclose(x[-1, 2], t[-1] - np.pi, atol=1e-9)
    upright = torch.tensor([[0.0, 0.0, np.pi, 0.0], [0.0, 0.0, -np.pi, 0.0]], dtype=F64)
    hanging = torch.tensor([[0.0, 0.0, 0.0, 0.0]], dtype=F64)
    np.testing.assert_allclose(point_cost(upright, w.model), 0.0, atol=1e-12)
    assert float(point_cost(hanging, w.model)) > 0.99
    # balance: phi is the angle from upright
    b = WIRINGS["dmc:cartpole-balance"]
    np.testing.assert_allclose(point_cost(hanging, b.model), 0.0, atol=1e-12)


def test_agent_acts_in_bounds_and_checkpoints_round_trip():
    from agents.pilco import PilcoAgent, PilcoConfig
    from testbed.collect import Collector
    from testbed.tasks import TASKS

    task = TASKS["FetchReach"]
    agent = PilcoAgent(task, PilcoConfig(n_basis=5), seed=3)
    with Collector(task, n_envs=2, n_workers=0, seed=0) as c:
        agent._record(c, agent._random)
        agent._init_policy()
        ep = c.rollout(lambda o: agent.act(o, explore=False))
    obs = {"observation": ep.obs[:, 5], "desired_goal": ep.desired[:, 5]}
    a = agent.act(obs, explore=False)
    assert a.shape == (2, 4) and (np.abs(a) <= 1).all() and (a[:, 3] == 0).all()  # the gripper stays put
    other = PilcoAgent(task, PilcoConfig(n_basis=5), seed=4)
    other.load_state_dict(agent.state_dict())
    np.testing.assert_array_equal(other.act(obs, explore=False), a)
    np.testing.assert_array_equal(np.concatenate(other.states), np.concatenate(agent.states))
    assert other._random(obs).tolist() == agent._random(obs).tolist()  # the rng resumes too
