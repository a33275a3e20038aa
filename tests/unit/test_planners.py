"""Planners: each finds a known optimum, warm starts shift, configs validate, casadi matches LQR / a QP."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
import torch

from planners import (
    CEM,
    ICEM,
    PLANNERS,
    CasadiConfig,
    CasadiMPC,
    CEMConfig,
    ICEMConfig,
    MPPIConfig,
    RandomConfig,
    make_planner,
)
from planners.base import plan_together
from planners.icem import coloured_noise, coloured_scales
from testbed.config import field_docs
from testbed.errors import UserError

torch.set_num_threads(1)

H, A = 5, 2
QUADRATIC = {  # name -> (config, tolerance on the max action error)
    "random": (RandomConfig(horizon=1, population=2000), 0.1),  # 1 step x 2 dims: uniform search suffices
    "cem": (CEMConfig(horizon=H, population=500, elites=50, iterations=15), 0.01),
    "icem": (ICEMConfig(horizon=H, population=300, elites=30, iterations=15, beta=0.5), 0.05),
    "mppi": (MPPIConfig(horizon=H, population=1000, iterations=30, lam=0.01, noise_std=0.1, alpha=0.5), 0.05),
}
SAMPLING = list(QUADRATIC)


def _target(seed: int, horizon: int = H, scale: float = 0.7) -> torch.Tensor:
    return (torch.rand(horizon, A, generator=torch.Generator().manual_seed(seed)) * 2 - 1) * scale


def _shifted(seq: torch.Tensor) -> torch.Tensor:
    """seq (H, A) advanced by one step, a zero step appended (written out here, not planners.shift)."""
    return torch.cat([seq[1:], torch.zeros_like(seq[:1])])


def _quadratic(target: torch.Tensor):
    """sum_h ||a_h - a*_h||^2: (P, H, A) -> (P,), minimised by the target sequence."""
    return lambda seqs: ((seqs - target) ** 2).sum((1, 2))


class _Recorder:
    """A cost that keeps a copy of every batch it is shown."""

    def __init__(self, cost):
        self.cost, self.batches = cost, []

    def __call__(self, seqs: torch.Tensor) -> torch.Tensor:
        self.batches.append(seqs.clone())
        return self.cost(seqs)


@pytest.mark.parametrize("name", SAMPLING)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sampling_planner_finds_the_quadratic_optimum(name, seed):
    cfg, tol = QUADRATIC[name]
    target = _target(seed, cfg.horizon)
    plan = make_planner(name, cfg, A, seed).plan(_quadratic(target))
    assert plan.shape == (cfg.horizon, A) and plan.dtype == np.float32
    assert np.abs(plan - target.numpy()).max() < tol


@pytest.mark.parametrize("name", SAMPLING)
def test_plans_stay_inside_the_action_bounds(name):
    cfg, _ = QUADRATIC[name]
    target = torch.full((cfg.horizon, A), 3.0)
    target[:, 1] = -3.0  # optimum outside [-1, 1]: the plan should sit at the bounds
    plan = make_planner(name, cfg, A, 0).plan(_quadratic(target))
    assert np.abs(plan).max() <= 1.0
    assert plan[:, 0].min() > 0.8 and plan[:, 1].max() < -0.8


@pytest.mark.parametrize("fill", ["zero", "repeat"])
@pytest.mark.parametrize("name", ["cem", "mppi"])
def test_warm_start_is_the_shifted_previous_plan(name, fill):
    extra = {"noise_std": 0.1} if name == "mppi" else {}  # small noise: clipping at the bounds biases no mean
    cfg = PLANNERS[name][0](horizon=H, population=4000, iterations=3, shift_fill=fill, **extra)
    planner = make_planner(name, cfg, A, 0)
    assert torch.equal(planner.initial_mean(), torch.zeros(H, A))
    plan = planner.plan(_quadratic(_target(3)))
    expected = np.concatenate([plan[1:], plan[-1:] if fill == "repeat" else np.zeros((1, A))])
    np.testing.assert_allclose(planner.initial_mean().numpy(), expected, atol=1e-6)
    # the next plan's first population is centred on it (the cost moved: a different target)
    rec = _Recorder(_quadratic(_target(4)))
    planner.plan(rec)
    np.testing.assert_allclose(rec.batches[0].mean(0).numpy(), expected, atol=0.03)
    planner.reset()
    assert torch.equal(planner.initial_mean(), torch.zeros(H, A))


def test_random_shooting_evaluates_the_shifted_best_first():
    planner = make_planner("random", RandomConfig(horizon=H, population=64), A, 0)
    plan = planner.plan(_quadratic(_target(5)))
    rec = _Recorder(_quadratic(_target(5)))
    again = planner.plan(rec)
    shifted = _shifted(torch.from_numpy(plan))
    assert torch.equal(rec.batches[0][0], shifted)
    cost = _quadratic(_target(5))
    assert cost(torch.from_numpy(again)[None]) <= cost(shifted[None])


def test_icem_carries_shifted_elites_decays_the_population_and_tries_the_mean():
    cfg = ICEMConfig(horizon=H, population=100, elites=10, iterations=4, decay=2.0, keep_elites=0.3)
    planner = make_planner("icem", cfg, A, 0)
    assert planner.populations() == [100, 50, 25, 20]  # never below 2 x elites
    rec = _Recorder(_quadratic(_target(6)))
    plan = planner.plan(rec)
    assert [len(b) for b in rec.batches] == [100, 50 + 3, 25 + 3, 20 + 3 + 1]
    # the best sequence seen survives as the first elite, so it is the first carried one, shifted
    carried = planner.carried_elites()
    assert carried.shape == (3, H, A)
    np.testing.assert_allclose(carried[0].numpy(), _shifted(torch.from_numpy(plan)).numpy(), atol=1e-6)
    rec2 = _Recorder(_quadratic(_target(6)))
    planner.plan(rec2)
    assert [len(b) for b in rec2.batches] == [100 + 3, 50 + 3, 25 + 3, 20 + 3 + 1]
    assert torch.equal(rec2.batches[0][100:], carried)
    # the mean itself is the last sequence of the last iteration: replay the smoothed elite-mean updates
    cost = _quadratic(_target(6))
    first_mean = _replayed_mean(rec.batches, cost, cfg, torch.zeros(H, A))
    mean = _replayed_mean(rec2.batches[:-1], cost, cfg, _shifted(first_mean))
    assert torch.allclose(rec2.batches[-1][-1], mean, atol=1e-5)
    planner.reset()
    assert planner.carried_elites() is None


def _replayed_mean(batches, cost, cfg, mean):
    for batch in batches:
        elites = batch[torch.topk(cost(batch), cfg.elites, largest=False).indices]
        mean = cfg.alpha * mean + (1 - cfg.alpha) * elites.mean(0)
    return mean


def test_icem_returns_the_best_sequence_seen():
    """A cost the planner cannot improve on after the first batch: the plan is that batch's best."""
    planner = make_planner("icem", ICEMConfig(horizon=H, population=50, elites=5, iterations=3), A, 0)
    seen: list[torch.Tensor] = []

    def cost(seqs: torch.Tensor) -> torch.Tensor:
        c = ((seqs - _target(7)) ** 2).sum((1, 2))
        if seen:  # later iterations are penalised: nothing beats the first batch
            c = c + 100.0
        seen.append(seqs[c.argmin()].clone())
        return c

    plan = planner.plan(cost)
    np.testing.assert_array_equal(plan, seen[0].numpy())


@pytest.mark.parametrize("horizon", [1, 2, 7, 16])
def test_coloured_noise_has_unit_variance_and_beta_sets_its_smoothness(horizon):
    g = torch.Generator().manual_seed(0)
    white = coloured_noise(20000, 1, coloured_scales(horizon, 0.0), horizon, g)[..., 0]
    red = coloured_noise(20000, 1, coloured_scales(horizon, 2.0), horizon, g)[..., 0]
    assert white.shape == (20000, horizon)
    for x in (white, red):
        np.testing.assert_allclose(x.var(0).numpy(), 1.0, atol=0.06)
    if horizon > 1:
        cov = torch.atleast_2d(torch.cov(white.T))
        assert (cov - torch.diag(cov.diag())).abs().max() < 0.05  # beta 0: white
    if horizon > 2:
        lag1 = (red[:, 1:] * red[:, :-1]).mean()
        assert lag1 > 0.3  # beta 2: neighbouring steps strongly correlated


@pytest.mark.parametrize("name", SAMPLING)
def test_same_seed_same_plans_other_seed_other_plans(name):
    cfg, _ = QUADRATIC[name]
    cost = _quadratic(_target(8, cfg.horizon))
    a, b, c = (make_planner(name, cfg, A, s) for s in (3, 3, 4))
    pa = [a.plan(cost) for _ in range(2)]
    pb = [b.plan(cost) for _ in range(2)]
    np.testing.assert_array_equal(pa, pb)
    assert not np.array_equal(pa[0], c.plan(cost))
    a.reset(seed=3)
    np.testing.assert_array_equal(a.plan(cost), pa[0])


def test_nan_costs_rank_last_and_a_wrong_cost_shape_is_refused():
    target = _target(9)

    def cost(seqs: torch.Tensor) -> torch.Tensor:
        c = ((seqs - target) ** 2).sum((1, 2))
        return torch.where(seqs[:, 0, 0] > 0.9, torch.nan, c)  # a diverged model on some samples

    for name in SAMPLING:
        plan = make_planner(name, QUADRATIC[name][0], A, 0).plan(cost)
        assert np.isfinite(plan).all()
    with pytest.raises(ValueError, match="cost returned shape"):
        make_planner("cem", None, A, 0).plan(lambda seqs: seqs.sum(-1))


@pytest.mark.parametrize(
    ("name", "values", "message"),
    [
        ("cem", {"horizon": 0}, r"horizon must be in \[1, 1,000\], got 0"),
        ("cem", {"population": 0}, r"population must be in \[1, 100,000\], got 0"),
        ("icem", {"iterations": 0}, r"iterations must be in \[1, 10,000\], got 0"),
        ("cem", {"population": 10, "elites": 11}, "elites must be between 1 and population"),
        ("icem", {"elites": 0}, r"elites must be in \[1, 100,000\], got 0"),
        ("cem", {"alpha": 1.0}, "alpha must be in"),
        ("cem", {"init_std": 0.0}, "init_std must be > 0"),
        ("random", {"shift_fill": "mean"}, "shift_fill must be one of"),
        ("icem", {"beta": -1.0}, "beta must be >= 0"),
        ("icem", {"decay": 0.5}, "decay must be >= 1"),
        ("icem", {"keep_elites": 1.5}, "keep_elites must be in"),
        ("mppi", {"lam": 0.0}, "lam must be > 0"),
        ("mppi", {"noise_std": -1.0}, "noise_std must be > 0"),
        ("mppi", {"alpha": -0.1}, "alpha must be in"),
        ("casadi", {"horizon": 0}, r"horizon must be in \[1, 1,000\], got 0"),
        ("casadi", {"max_iter": 0}, r"max_iter must be in \[1, 1,000,000\], got 0"),
        ("casadi", {"time_limit": -1.0}, "time_limit must be >= 0"),
        ("casadi", {"hessian": "bfgs"}, "hessian must be one of"),
    ],
)
def test_bad_configs_raise_a_clear_value_error(name, values, message):
    with pytest.raises(ValueError, match=message):
        PLANNERS[name][0](**values)


def test_every_config_field_is_documented():
    for name, (config_cls, _) in PLANNERS.items():
        fields = {f.name for f in dataclasses.fields(config_cls)}
        assert fields == set(field_docs(config_cls)), name


def test_cem_truncated_noise_is_a_two_std_truncated_normal():
    z = make_planner("cem", CEMConfig(horizon=10, population=5000), A, 0)._noise()
    assert z.abs().max() <= 2.0
    assert abs(z.mean().item()) < 0.01 and abs(z.std().item() - 0.8796) < 0.01  # std of N(0,1) cut at +-2


def test_make_planner_refuses_unknown_names_and_foreign_configs():
    with pytest.raises(UserError, match="valid planners: random, cem, icem, mppi, casadi"):
        make_planner("cma", None, A, 0)
    with pytest.raises(ValueError, match="takes a CEMConfig"):
        make_planner("cem", ICEMConfig(), A, 0)
    with pytest.raises(ValueError, match="act_dim"):
        make_planner("mppi", None, 0, 0)
    assert isinstance(make_planner("cem", None, A, 0), CEM)
    assert isinstance(make_planner("icem", None, A, 0), ICEM)


# ---- casadi -----------------------------------------------------------------------------------


def _linear_system(seed: int, d: int = 4, a: int = 2):
    rng = np.random.default_rng(seed)
    return np.eye(d) + 0.1 * rng.normal(size=(d, d)), 0.3 * rng.normal(size=(d, a)), rng


def _lq_planner(am, bm, q, r, qf, horizon, **cfg) -> CasadiMPC:
    d, a = bm.shape
    return CasadiMPC(
        CasadiConfig(horizon=horizon, tol=1e-10, **cfg), a, obs_dim=d, goal_dim=d,
        dynamics=lambda x, u: ca.mtimes(am, x) + ca.mtimes(bm, u),
        stage_cost=lambda x, u, g: ca.bilin(q, x - g, x - g) + ca.bilin(r, u, u),
        terminal_cost=lambda x, g: ca.bilin(qf, x - g, x - g),
    )


def test_casadi_matches_the_riccati_lqr_solution():
    am, bm, rng = _linear_system(0)
    d, a = bm.shape
    q, r, qf, horizon = np.eye(d), 0.5 * np.eye(a), 5.0 * np.eye(d), 10
    x0 = 0.3 * rng.normal(size=d)
    p, gains = qf, []  # backward Riccati recursion of the finite-horizon LQR
    for _ in range(horizon):
        k = np.linalg.solve(r + bm.T @ p @ bm, bm.T @ p @ am)
        p = q + am.T @ p @ (am - bm @ k)
        gains.insert(0, k)
    x, lqr = x0, []
    for k in gains:
        lqr.append(-k @ x)
        x = am @ x + bm @ lqr[-1]
    lqr = np.array(lqr)
    assert np.abs(lqr).max() < 1.0  # bounds inactive: the unconstrained LQR is the optimum
    planner = _lq_planner(am, bm, q, r, qf, horizon)
    plan = planner.solve(x0, np.zeros(d))
    assert planner.last.success and planner.failures == 0
    np.testing.assert_allclose(plan, lqr, atol=1e-5)
    np.testing.assert_allclose(planner.states, planner.rollout(x0, plan), atol=1e-5)


def test_casadi_matches_a_box_constrained_qp_solved_in_numpy():
    am, bm, rng = _linear_system(1)
    d, a = bm.shape
    q, r, qf, horizon = np.eye(d), 0.1 * np.eye(a), 5.0 * np.eye(d), 8
    x0 = 3.0 * rng.normal(size=d)
    # condensed QP: states = phi x0 + gam u, cost = u' m u + 2 c' u + const, subject to |u| <= 1
    phi = np.concatenate([np.linalg.matrix_power(am, h) for h in range(horizon + 1)])
    gam = np.zeros(((horizon + 1) * d, horizon * a))
    for h in range(1, horizon + 1):
        for j in range(h):
            gam[h * d:(h + 1) * d, j * a:(j + 1) * a] = np.linalg.matrix_power(am, h - 1 - j) @ bm
    qbar = np.kron(np.eye(horizon + 1), q)
    qbar[-d:, -d:] = qf
    m = gam.T @ qbar @ gam + np.kron(np.eye(horizon), r)
    c = gam.T @ qbar @ phi @ x0
    u, y, t, step = np.zeros(horizon * a), np.zeros(horizon * a), 1.0, 0.5 / np.linalg.eigvalsh(m).max()
    for _ in range(20000):  # FISTA, projected onto the box
        u_next = np.clip(y - step * 2 * (m @ y + c), -1, 1)
        t_next = (1 + np.sqrt(1 + 4 * t * t)) / 2
        y, u, t = u_next + (t - 1) / t_next * (u_next - u), u_next, t_next
    qp = u.reshape(horizon, a)
    assert (np.abs(qp) > 1 - 1e-9).sum() >= 2  # bounds active
    plan = _lq_planner(am, bm, q, r, qf, horizon).solve(x0, np.zeros(d))
    np.testing.assert_allclose(plan, qp, atol=1e-4)


def _tanh_mlp(seed: int, d: int, a: int, hidden: int = 16):
    """A residual 2-layer tanh network from numpy weights, as a casadi expression and in numpy."""
    rng = np.random.default_rng(seed)
    w1, b1 = rng.normal(size=(hidden, d + a)) / np.sqrt(d + a), 0.1 * rng.normal(size=hidden)
    w2, b2 = rng.normal(size=(hidden, hidden)) / np.sqrt(hidden), 0.1 * rng.normal(size=hidden)
    w3 = 0.5 * rng.normal(size=(d, hidden)) / np.sqrt(hidden)

    def sym(x, u):
        h = ca.tanh(ca.mtimes(w1, ca.vertcat(x, u)) + b1)
        return x + ca.mtimes(w3, ca.tanh(ca.mtimes(w2, h) + b2))

    def num(x, u):
        h = np.tanh(w1 @ np.concatenate([x, u]) + b1)
        return x + w3 @ np.tanh(w2 @ h + b2)

    return sym, num


def _mlp_planner(sym, d, a, horizon, **cfg) -> CasadiMPC:
    return CasadiMPC(
        CasadiConfig(horizon=horizon, **cfg), a, obs_dim=d, goal_dim=2, dynamics=sym,
        stage_cost=lambda x, u, g: ca.sumsqr(x[:2] - g) + 0.01 * ca.sumsqr(u),
        terminal_cost=lambda x, g: 10.0 * ca.sumsqr(x[:2] - g),
    )


def _mlp_cost(num, x0, goal, plan) -> float:
    x, total = x0, 0.0
    for u in plan:
        total += np.sum((x[:2] - goal) ** 2) + 0.01 * np.sum(u**2)
        x = num(x, u)
    return total + 10.0 * np.sum((x[:2] - goal) ** 2)


def test_casadi_plans_through_a_tanh_network_and_is_locally_optimal():
    d, a, horizon = 4, 2, 8
    sym, num = _tanh_mlp(0, d, a)
    planner = _mlp_planner(sym, d, a, horizon)
    x0, goal = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.6, 0.4])
    plan = planner.solve(x0, goal)
    assert planner.last.success, planner.last
    assert plan.shape == (horizon, a) and np.abs(plan).max() <= 1.0
    xs = [x0]
    for u in plan.astype(float):
        xs.append(num(xs[-1], u))
    np.testing.assert_allclose(planner.states, np.array(xs), atol=1e-5)  # the dynamics hold
    best = _mlp_cost(num, x0, goal, plan.astype(float))
    assert best < 0.5 * _mlp_cost(num, x0, goal, np.zeros((horizon, a)))
    rng = np.random.default_rng(0)
    for _ in range(30):
        nearby = np.clip(plan + 0.02 * rng.normal(size=plan.shape), -1, 1)
        assert best <= _mlp_cost(num, x0, goal, nearby) + 1e-6


def test_casadi_warm_start_is_the_shifted_previous_solution():
    d, a, horizon = 4, 2, 6
    sym, _ = _tanh_mlp(1, d, a)
    planner = _mlp_planner(sym, d, a, horizon, shift_fill="repeat")
    x0, goal = np.zeros(d), np.array([0.3, -0.3])
    xs0, us0 = planner.initial_guess(x0)
    assert np.array_equal(us0, np.zeros((horizon, a)))
    np.testing.assert_allclose(xs0, planner.rollout(x0, us0))
    plan = planner.solve(x0, goal)
    states = planner.states
    x1 = states[1] + 0.01
    xs, us = planner.initial_guess(x1)
    np.testing.assert_allclose(us, np.concatenate([plan[1:], plan[-1:]]), atol=1e-6)
    np.testing.assert_allclose(xs[1:-1], states[2:])
    np.testing.assert_allclose(xs[0], x1)
    planner.reset()
    assert planner.states is None


def test_casadi_failure_falls_back_to_the_shifted_previous_plan():
    d, a, horizon = 4, 2, 6
    sym, _ = _tanh_mlp(2, d, a)
    x0, goal = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.6, 0.4])
    # too few iterations on a nonlinear problem: IPOPT stops with Maximum_Iterations_Exceeded
    starved = _mlp_planner(sym, d, a, horizon, max_iter=1)
    plan = starved.solve(x0, goal)
    assert starved.failures == 1 and not starved.last.success
    assert starved.last.status == "Maximum_Iterations_Exceeded"
    np.testing.assert_array_equal(plan, np.zeros((horizon, a)))  # nothing to fall back on but zeros
    # a solve that succeeds, then one IPOPT cannot even start (a NaN goal)
    planner = _mlp_planner(sym, d, a, horizon)
    good = planner.solve(x0, goal)
    assert planner.failures == 0
    fallback = planner.solve(x0, np.array([np.nan, 0.0]))
    assert planner.failures == 1 and planner.solves == 2 and not planner.last.success
    np.testing.assert_allclose(fallback, np.concatenate([good[1:], np.zeros((1, a))]), atol=1e-6)
    # and the planner recovers on the next sane goal
    planner.solve(x0, goal)
    assert planner.last.success and planner.failures == 1


def test_casadi_wall_time_limit_counts_as_a_failure_and_bad_shapes_are_refused():
    sym, _ = _tanh_mlp(3, 4, 2)
    planner = _mlp_planner(sym, 4, 2, 6, time_limit=1e-9)
    planner.solve(np.zeros(4), np.array([0.5, 0.5]))
    assert planner.failures == 1 and "WallTime" in planner.last.status
    with pytest.raises(ValueError, match="x0 and goal must have shapes"):
        planner.solve(np.zeros(3), np.zeros(2))


def _fitted_mlp(task, seed: int):
    """An mlp world model of `task` fitted on random transitions (a linear map plus noise): a real fit."""
    from testbed.protocols import Transitions
    from world_models.mlp import MLPConfig, MLPModel

    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(400, task.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (400, task.act_dim)).astype(np.float32)
    nxt = obs + 0.05 * np.pad(act, ((0, 0), (0, task.obs_dim - task.act_dim)))[:, :task.obs_dim]
    model = MLPModel(task, MLPConfig(hidden=16, layers=1, max_epochs=3), seed=seed)
    model.fit(Transitions(obs, act, nxt.astype(np.float32)))
    return model, obs


def test_the_casadi_planner_plans_from_the_cost_it_is_given_and_rebuilds_after_a_fit():
    """make_planner("casadi") follows the Planner protocol: plan(cost) reads the problem the cost names (start,
    goal, model, task, shaping), solves the same NLP as a CasadiMPC built by hand, and builds it again when the
    model's weights change (a fit), keeping its failure count."""
    from planners.casadi_mpc import goal_stage_cost
    from testbed.protocols import Transitions
    from testbed.tasks import get_task
    from world_models.cost import make_cost

    task = get_task("FetchPush")
    model, obs = _fitted_mlp(task, 0)
    cfg = CasadiConfig(horizon=4)
    planner = make_planner("casadi", cfg, task.act_dim, 0)
    goal = obs[1, task.achieved_slice[0]:task.achieved_slice[1]] + 0.1
    cost = make_cost(model, task, obs[0], goal, shaping="reach")
    plan = planner.plan(cost)
    by_hand = CasadiMPC(cfg, task.act_dim, obs_dim=task.obs_dim, goal_dim=task.goal_dim, dynamics=model.to_casadi,
                        stage_cost=goal_stage_cost(task, "reach"))
    np.testing.assert_allclose(plan, by_hand.solve(obs[0].astype(float), goal.astype(float)), atol=1e-6)
    first = planner.mpc
    planner.reset()
    planner.plan(cost)
    assert planner.mpc is first  # the same weights: the same NLP, warm start forgotten
    model.fit(Transitions(obs, np.zeros((len(obs), task.act_dim), np.float32), obs))  # a model that stands still
    planner.plan(make_cost(model, task, obs[0], goal, shaping="reach"))
    assert planner.mpc is not first and planner.failures == first.failures + planner.mpc.failures
    with pytest.raises(ValueError, match="shaping dense or reach, not none"):
        goal_stage_cost(task, "none")


def test_icem_scores_proposed_sequences_in_its_first_iteration():
    """A proposal at the cost's minimum, which a small population of samples does not find, is planned."""
    from planners.icem import ICEM, ICEMConfig

    target = torch.linspace(-0.9, 0.9, 5 * 2).view(5, 2)

    def cost(seqs):
        return (seqs - target).square().sum((1, 2))

    cfg = ICEMConfig(horizon=5, population=8, elites=2, iterations=2)
    plain, proposed = ICEM(cfg, 2, seed=0), ICEM(cfg, 2, seed=0)
    proposed.propose(target[None])
    assert cost(torch.as_tensor(plain.plan(cost))[None]) > 0.5
    np.testing.assert_allclose(proposed.plan(cost), target.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="proposals must be"):
        proposed.propose(torch.zeros(5, 2))


def test_icem_plans_of_several_envs_together_equal_their_plans_alone():
    """plan_together scores every planner's samples in one cost call, and changes no plan: each env gets the
    plan it would get alone (same seed, same warm start, same cost)."""
    targets = [_target(seed) for seed in range(3)]
    cfg = ICEMConfig(horizon=H, population=40, elites=8, iterations=3)
    alone = [ICEM(cfg, A, seed=e) for e in range(3)]
    together = [ICEM(cfg, A, seed=e) for e in range(3)]
    calls = []

    def cost(seqs, env):
        calls.append(env.unique().tolist())
        return ((seqs - torch.stack(targets)[env]) ** 2).sum((1, 2))

    for _ in range(2):  # the second plan starts from each planner's own warm start and carried elites
        plans = plan_together([p.steps() for p in together], cost)
        for e, p in enumerate(alone):
            np.testing.assert_array_equal(plans[e], p.plan(lambda seqs, e=e: ((seqs - targets[e]) ** 2).sum((1, 2))))
    assert calls == [[0, 1, 2]] * 2 * cfg.iterations  # one call per iteration, for all envs


@pytest.mark.parametrize("name", SAMPLING)
def test_costs_are_called_without_autograd(name):
    """Planners run under torch.no_grad, so a cost that calls a network builds no graph."""
    seen = []

    def cost(seqs):
        seen.append(torch.is_grad_enabled())
        return (seqs**2).sum((1, 2))

    make_planner(name, QUADRATIC[name][0], A, 0).plan(cost)
    assert seen and not any(seen)
