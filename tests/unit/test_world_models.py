"""The learned world models really learn, the GP is calibrated, the torch reward equals Task.reward,
the planning cost prefers progress, and bad input gets clear errors."""

import dataclasses
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import torch

from testbed.collect import Collector
from testbed.errors import UserError
from testbed.protocols import FitStats, Transitions
from testbed.tasks import TASKS, Task
from tests.helpers import cli
from world_models import diagnostics as dg
from world_models import reward as R
from world_models.cli import model_check
from world_models.common import NotFittedError, part_errors, split_data, transition_arrays
from world_models.cost import CLEARANCE, HOVER, CostConfig, make_batched_cost, make_cost, reach_target, standoff
from world_models.ensemble import EnsembleConfig, EnsembleModel
from world_models.gp import GPConfig, GPModel, GPRegressor, rbf
from world_models.ground_truth import MujocoModel, MujocoModelConfig, state_of
from world_models.mlp import MLPConfig, MLPModel
from world_models.registry import MODELS, get_model, make_model

torch.set_num_threads(1)

TOY = Task("toy", "", "toy", "dense", 10, 2, 2, 1, (0, 2), 0.05)
"""A damped, rotating 2-D linear system x' = A x + B u: observation = goal = x, one action."""
A_TOY = np.array([[0.95, 0.1], [-0.1, 0.9]])
B_TOY = np.array([[0.0], [0.1]])


def toy_data(n: int, seed: int, noise: float = 0.0, scale: float = 1.0) -> Transitions:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-scale, scale, (n, 2))
    u = rng.uniform(-1, 1, (n, 1))
    return Transitions(x, u, x @ A_TOY.T + u @ B_TOY.T + noise * rng.normal(size=(n, 2)))


def t32(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32)


def test_mlp_fits_damped_linear_system():
    model = MLPModel(TOY, MLPConfig(hidden=64, layers=2, max_epochs=150), seed=0)
    stats = model.fit(toy_data(800, 0))
    assert 1 <= stats.epochs <= 150 and stats.val_mse < 2e-5
    test = toy_data(500, 1)
    pred = model.step(t32(test.obs), t32(test.action)).numpy()
    assert ((pred - test.next_obs) ** 2).mean() < 2e-5  # the "no change" guess scores ~5e-3
    np.testing.assert_array_equal(model.achieved(t32(test.obs)).numpy(), test.obs.astype(np.float32))


def test_mlp_casadi_export_equals_torch_forward_with_exact_jacobian():
    ca = pytest.importorskip("casadi")
    model = MLPModel(TOY, MLPConfig(hidden=32, layers=2, max_epochs=5), seed=1)
    model.fit(toy_data(300, 2))
    x, u = ca.MX.sym("x", 2), ca.MX.sym("u", 1)
    expr = model.to_casadi(x, u)
    f = ca.Function("f", [x, u], [expr])
    jac = ca.Function("j", [x, u], [ca.jacobian(expr, ca.vertcat(x, u))])
    f_sx = model.casadi_function("SX")
    test = toy_data(20, 3, scale=1.5)
    torch_next = model.step(t32(test.obs), t32(test.action)).numpy()
    for i in range(20):
        got = np.array(f(test.obs[i], test.action[i])).ravel()
        np.testing.assert_allclose(got, torch_next[i], atol=1e-5)
        np.testing.assert_allclose(np.array(f_sx(test.obs[i], test.action[i])).ravel(), got, atol=1e-12)
    xu = torch.tensor(np.concatenate([test.obs[0], test.action[0]]), dtype=torch.float32)
    torch_jac = torch.autograd.functional.jacobian(lambda v: model.step(v[None, :2], v[None, 2:])[0], xu)
    np.testing.assert_allclose(np.array(jac(test.obs[0], test.action[0])), torch_jac.numpy(), atol=1e-4)


def _toy_ensemble(propagation: str = "ts1") -> EnsembleModel:
    cfg = EnsembleConfig(members=5, elites=3, hidden=64, layers=2, max_epochs=150, propagation=propagation)
    model = EnsembleModel(TOY, cfg, seed=0)
    model.fit(toy_data(800, 4, noise=0.01))
    return model


def test_ensemble_fits_and_is_more_uncertain_off_the_data():
    model = _toy_ensemble("mean")
    test = toy_data(400, 5)
    pred = model.step(t32(test.obs), t32(test.action)).numpy()
    assert ((pred - test.next_obs) ** 2).mean() < 5e-5  # the data noise has variance 1e-4 per dim
    mean, var = model.predict(t32(test.obs), t32(test.action))
    assert mean.shape == var.shape == (3, 400, 2)
    on_total, on_spread = (var.mean(0) + mean.var(0)).mean(), mean.var(0).mean()
    mean, var = model.predict(t32(test.obs * 4.0), t32(test.action))  # inputs outside the data's [-1, 1]
    assert mean.var(0).mean() > 30 * on_spread  # the members disagree off the data
    mean, var = model.predict(t32(test.obs * 10.0), t32(test.action))
    assert (var.mean(0) + mean.var(0)).mean() > 10 * on_total
    # the learned noise is about the data's (0.01^2 per dim)
    assert 2e-5 < float(model.predict(t32(test.obs), t32(test.action))[1].mean()) < 5e-4
    # the fast no-grad path (standardisation folded into the weights) equals the differentiable one
    obs = t32(test.obs[:50]).requires_grad_()
    grad_mean, grad_var = model.predict(obs, t32(test.action[:50]))
    fast_mean, fast_var = model.predict(obs.detach(), t32(test.action[:50]))
    assert grad_mean.requires_grad and not fast_mean.requires_grad
    torch.testing.assert_close(fast_mean, grad_mean.detach(), atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(fast_var, grad_var.detach(), atol=1e-9, rtol=1e-4)


@pytest.mark.parametrize("kind", ["ensemble", "mlp"])
def test_fits_report_the_held_out_error_per_dim_and_per_part(kind):
    """val_mse_dims (D,) averages to val_mse; part_errors reads the goal's and the gripper's dims."""
    model = (EnsembleModel(TOY, EnsembleConfig(max_epochs=3), seed=0) if kind == "ensemble"
             else MLPModel(TOY, MLPConfig(max_epochs=3), seed=0))
    stats = model.fit(toy_data(300, 0))
    assert len(stats.val_mse_dims) == 2 and np.isclose(np.mean(stats.val_mse_dims), stats.val_mse)
    dims = tuple(float(i) for i in range(25))
    push = part_errors(TASKS["FetchPush"], FitStats(1, 0.0, 0.0, 12.0, dims))
    assert push == {"model_val_mse_goal": 4.0, "model_val_mse_gripper": 1.0}  # object xyz 3:6, gripper 0:3
    assert part_errors(TASKS["FetchReach"], FitStats(1, 0.0, 0.0, 0.0, dims[:10])) == {"model_val_mse_goal": 1.0}
    assert part_errors(TASKS["FetchReach"], FitStats(1, 0.0, 0.0, 0.0)) == {}


def test_ensemble_max_updates_caps_a_fit_in_whole_epochs():
    """900 training rows at batch 256 are 4 steps an epoch: 10 updates allow 3 epochs; 0 leaves max_epochs."""
    data = toy_data(1000, 4, noise=0.01)
    cfg = EnsembleConfig(members=2, elites=1, hidden=16, layers=1, max_epochs=40, patience=1000, val_fraction=0.1)
    assert EnsembleModel(TOY, dataclasses.replace(cfg, max_updates=10), seed=0).fit(data).epochs == 3
    assert EnsembleModel(TOY, dataclasses.replace(cfg, max_updates=1), seed=0).fit(data).epochs == 1
    assert EnsembleModel(TOY, cfg, seed=0).fit(data).epochs == 40
    with pytest.raises(ValueError, match="max_updates"):
        EnsembleConfig(max_updates=-1)


def test_ensemble_bfloat16_planning_path_stays_close_to_float32(monkeypatch):
    monkeypatch.setattr("world_models.ensemble.native_bf16", lambda: True)  # emulated bf16 computes the same
    model = _toy_ensemble("mean")
    test = toy_data(200, 6)
    obs, act = t32(test.obs), t32(test.action)
    full_mean, full_var = model.predict(obs, act)
    model.cfg = dataclasses.replace(model.cfg, plan_dtype="bfloat16")
    model._elite_params = None  # the cached planning weights are rebuilt in the new dtype
    low_mean, low_var = model.predict(obs, act)
    assert low_mean.dtype == torch.float32 and model._elites()[0][1].dtype == torch.bfloat16
    assert not torch.equal(low_mean, full_mean)  # really computed in bfloat16
    err = (low_mean - full_mean).norm() / full_mean.norm()
    assert err < 0.02, err
    assert ((low_var / full_var).log().abs() < 0.1).all()
    with pytest.raises(ValueError, match="plan_dtype"):
        EnsembleConfig(plan_dtype="float16")


def test_ensemble_propagation_modes_use_the_elites_as_documented():
    model = _toy_ensemble("tsinf")
    with torch.no_grad():  # silence the aleatoric noise, so a step shows which elite produced it
        model.net.max_logvar.fill_(-40.0)
        model.net.min_logvar.fill_(-50.0)
    n, b = model.n_elites, 12
    obs = t32(np.random.default_rng(0).uniform(-1, 1, (1, 2))).expand(b, -1)
    act = torch.zeros(b, 1)
    per_elite = obs[0] + model.predict(obs[:1], act[:1])[0][:, 0]  # (n, D): each elite's next obs
    which = lambda nxt: torch.cdist(nxt, per_elite).argmin(1)  # noqa: E731
    nxt = model.step(obs, act, torch.Generator().manual_seed(0))
    assert torch.equal(which(nxt), torch.arange(b) % n)
    assert torch.allclose(nxt, per_elite[torch.arange(b) % n], atol=1e-5)
    object.__setattr__(model.cfg, "propagation", "ts1")
    picks = [which(model.step(obs, act, torch.Generator().manual_seed(s))) for s in range(3)]
    for p in picks:  # a random elite per row, dealt evenly
        assert torch.equal(torch.bincount(p, minlength=n), torch.full((n,), b // n))
    assert not torch.equal(picks[0], picks[1]) or not torch.equal(picks[1], picks[2])
    assert torch.equal(picks[0], which(model.step(obs, act, torch.Generator().manual_seed(0))))
    for mode in ("ts1", "tsinf"):  # fewer rows than elites
        object.__setattr__(model.cfg, "propagation", mode)
        assert model.step(obs[:1], act[:1]).shape == (1, 2) and model.step(obs[:4], act[:4]).shape == (4, 2)
    object.__setattr__(model.cfg, "propagation", "mean")
    torch.testing.assert_close(model.step(obs, act)[0], per_elite.mean(0))


def _sin_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3, 3, (n, 1))
    return x, np.sin(x) + 0.1 * rng.normal(size=x.shape)


def test_gp_recovers_sin_with_calibrated_variance_and_sparse_close_to_exact():
    x, y = _sin_data(150, 0)
    xt, yt = _sin_data(1000, 1)
    exact = GPRegressor(GPConfig(), seed=0)
    stats = exact.fit_xy(x, y)
    assert stats.val_mse < 0.03
    mean, var = exact.predict(xt, noise=True)
    assert ((mean.numpy() - np.sin(xt)) ** 2).mean() < 3e-3
    inside = (np.abs(mean.numpy() - yt) < 2 * var.sqrt().numpy()).mean()
    assert 0.92 < inside < 0.98
    assert abs(float(exact.noise_var[0]) - 0.01) < 0.005
    sparse = GPRegressor(GPConfig(inducing=15), seed=0)
    sparse.fit_xy(x, y)
    s_mean, s_var = sparse.predict(xt, noise=True)
    assert (s_mean - mean).abs().max() < 0.05
    assert 0.92 < (np.abs(s_mean.numpy() - yt) < 2 * s_var.sqrt().numpy()).mean() < 0.98
    assert sparse.X.shape == (15, 1) and sparse.chol is None


@pytest.mark.parametrize("inducing", [0, 20])
def test_gp_exposes_what_moment_matching_needs(inducing):
    rng = np.random.default_rng(0)  # nearly noise-free data and an irrelevant input: an ill-conditioned K
    x = rng.normal(size=(60, 3))
    y2 = np.stack([np.sin(x[:, 0]) + 0.1 * x[:, 1], x[:, 2] ** 2], 1) + 0.01 * rng.normal(size=(60, 2))
    gp = GPRegressor(GPConfig(inducing=inducing, iters=30, val_fraction=0.0), seed=0)
    gp.fit_xy(x, y2)
    n = 20 if inducing else 60
    assert gp.X.shape == (n, 3) and gp.lengthscales.shape == (2, 3) and gp.beta.shape == (2, n)
    assert gp.signal_var.shape == gp.noise_var.shape == gp.y_mean.shape == (2,) and gp.iK.shape == (2, n, n)
    xs = torch.as_tensor(np.concatenate([x[:10], rng.normal(size=(15, 3))]))
    k = rbf(gp.X, xs, gp.lengthscales, gp.signal_var)  # (O, N, B)
    mean, var = gp.predict(xs)
    torch.testing.assert_close(gp.y_mean + torch.einsum("on,onb->bo", gp.beta, k), mean)
    via_ik = gp.signal_var - torch.einsum("onb,onm,omb->bo", k, gp.iK, k)
    torch.testing.assert_close(via_ik, var, atol=2e-8, rtol=1e-2)  # var is ~1e-5 of signal_var at the data
    if not inducing:
        eye = torch.eye(n, dtype=torch.float64)
        kxx = rbf(gp.X, gp.X, gp.lengthscales, gp.signal_var) + gp.noise_var[:, None, None] * eye
        torch.testing.assert_close(gp.chol @ gp.chol.transpose(1, 2), kxx)


@pytest.mark.parametrize("subset", ["random", "recent"])
def test_gp_subset_keeps_the_points_it_names(subset):
    """Beyond max_points the GP keeps a random subset, or the last rows (the latest trials)."""
    x, y = _sin_data(100, 0)
    gp = GPRegressor(GPConfig(max_points=30, subset=subset, iters=5, val_fraction=0.0), seed=0)
    gp.fit_xy(x, y)
    kept = {float(v) for v in gp.X[:, 0]}
    if subset == "recent":
        assert kept == {float(v) for v in x[-30:, 0]}
    else:
        assert len(kept) == 30 and kept != {float(v) for v in x[-30:, 0]}
    with pytest.raises(ValueError, match="subset"):
        GPConfig(subset="latest")


def test_gp_model_steps_a_dynamical_system_from_dims():
    model = GPModel((2, 1), GPConfig(iters=50), seed=0)
    model.fit(toy_data(200, 6, noise=0.001))
    test = toy_data(200, 7)
    pred = model.step(t32(test.obs), t32(test.action))
    assert pred.dtype == torch.float32 and ((pred.numpy() - test.next_obs) ** 2).mean() < 1e-5
    sampler = GPModel((2, 1), GPConfig(iters=50, step_mode="sample"), seed=0)
    sampler.fit(toy_data(200, 6, noise=0.001))
    a = sampler.step(t32(test.obs), t32(test.action), torch.Generator().manual_seed(3))
    b = sampler.step(t32(test.obs), t32(test.action), torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and not torch.equal(a, pred) and (a - pred).abs().max() < 0.01
    with pytest.raises(ValueError, match="no achieved goal"):
        model.achieved(pred)


def _goal_pairs(task: Task, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Far and near pairs of goals, so both sparse outcomes occur."""
    a = rng.normal(size=(600, task.goal_dim)) * 0.2
    d = a.copy()
    d[:300] += rng.normal(size=(300, task.goal_dim)) * 0.2
    d[300:, :3] += rng.normal(scale=task.distance_threshold / 3, size=(300, 3))
    if task.pose_goal:
        a[:, 3:] = rng.normal(size=(600, 4))
        a[:, 3:] /= np.linalg.norm(a[:, 3:], axis=1, keepdims=True)
        d[:300, 3:] = rng.normal(size=(300, 4))
        d[300:, 3:] = a[300:, 3:] + rng.normal(scale=0.02, size=(300, 4))
        d[:, 3:] /= np.linalg.norm(d[:, 3:], axis=1, keepdims=True)
    return a, d


@pytest.mark.parametrize("name", [n for n, t in TASKS.items() if t.goal_dim > 0])
def test_torch_reward_equals_task_reward(name):
    task = TASKS[name]
    a, d = _goal_pairs(task, np.random.default_rng(0))
    expected = task.reward(a, d)
    got = R.reward(task, torch.tensor(a), torch.tensor(d)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    if task.reward_type == "sparse":
        assert 0.05 < (got == 0).mean() < 0.95  # both outcomes exercised
    got32 = R.reward(task, t32(a), t32(d)).numpy()  # float32, as planners use it
    assert np.mean(np.abs(got32 - expected) < 1e-4) > 0.99


def test_goal_less_tasks_refuse_goal_rewards():
    for task in [t for t in TASKS.values() if t.goal_dim == 0][:1]:
        with pytest.raises(UserError, match="no goals"):
            R.reward(task, torch.zeros(1, 0), torch.zeros(1, 0))


def test_cost_prefers_moving_the_gripper_towards_the_goal():
    task = TASKS["FetchReach"]
    model = MujocoModel(task, MujocoModelConfig(nthread=2))
    env = task.make_env()
    obs, _ = env.reset(seed=1)
    grip, goal = obs["achieved_goal"], obs["desired_goal"]
    far_goal = grip + np.array([0.0, 0.0, 5.0])  # out of reach: no sequence succeeds
    h = 8
    seqs = np.zeros((3, h, 4), np.float32)
    seqs[0, :, :3] = (goal - grip) / np.linalg.norm(goal - grip)  # towards
    seqs[1, :, :3] = -seqs[0, :, :3]  # away
    costs = make_cost(model, task, state_of(env), goal, particles=4, shaping="dense")(torch.tensor(seqs))
    assert costs.shape == (3,) and costs[0] < costs[2] < costs[1]
    flat = make_cost(model, task, state_of(env), far_goal, shaping="none")(torch.tensor(seqs))
    torch.testing.assert_close(flat, torch.full((3,), float(h)))  # sparse: -(-1) per step, no signal
    shaped = make_cost(model, task, state_of(env), far_goal, shaping="dense")(torch.tensor(seqs))
    assert shaped.min() > h and len(set(shaped.tolist())) == 3



def test_a_batched_cost_scores_each_sequence_from_its_own_start_and_goal():
    task = TASKS["FetchPush"]
    model = MLPModel(task)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(300, task.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(300, task.act_dim)).astype(np.float32)
    model.fit(Transitions(obs, act, obs + 0.01 * rng.normal(size=obs.shape).astype(np.float32)))
    starts, goals = obs[:2], rng.normal(size=(2, 3)).astype(np.float32)
    seqs = torch.tensor(rng.uniform(-1, 1, size=(6, 4, task.act_dim)), dtype=torch.float32)
    env = torch.tensor([0, 1, 1, 0, 1, 0])
    value = lambda s, g: -(s[:, :3] - g).square().sum(-1)  # noqa: E731  a stand-in critic of (obs, goal)
    batched = make_batched_cost(model, task, starts, goals, gamma=0.9, terminal=value)(seqs, env)
    for e in (0, 1):
        alone = make_cost(model, task, starts[e], goals[e], gamma=0.9,
                          terminal=lambda s, g=torch.tensor(goals[e]): value(s, g))(seqs[env == e])
        torch.testing.assert_close(batched[env == e], alone)
    with pytest.raises(ValueError, match="one per start"):
        make_batched_cost(model, task, starts, goals[:1])


@pytest.mark.parametrize("name", ["FetchPush", "FetchSlide"])
def test_the_reach_target_sits_outside_the_objects_contact_zone(name):
    """The shut fingers at the target clear the object: its horizontal distance from the object's centre is
    the object's half-size plus the fingers' half-extent (both read from the MuJoCo model) plus clearance;
    the gripper travels above the object's height until it is behind it, then comes down."""
    task = TASKS[name]
    m = task.make_env().unwrapped.model
    obj_half = m.geom_size[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object0")][0]
    fingers = standoff(task.env_id) - obj_half - CLEARANCE  # the shut fingers' reach about the grip site
    assert obj_half == 0.025 and 0.0137 <= fingers < 0.02  # the scripted expert's measured half-extents: 1.37-1.49 cm
    rng = np.random.default_rng(0)
    shift = torch.tensor(rng.uniform(-0.1, 0.1, (64, 3)) * [1, 1, 0], dtype=torch.float32)
    obj = torch.tensor([1.3, 0.75, 0.425]) + shift
    goal = torch.tensor([1.3, 0.75, 0.425])
    target = reach_target(task, obj, goal, obj)  # a gripper at the object itself: not yet behind it
    horizontal = torch.linalg.vector_norm((target - obj)[:, :2], dim=-1)
    assert torch.allclose(horizontal, torch.full((64,), standoff(task.env_id), dtype=horizontal.dtype))
    assert torch.allclose(target[:, 2] - obj[:, 2], torch.full((64,), HOVER), atol=1e-3)  # over, not through
    behind = target.clone()
    behind[:, 2] = obj[:, 2]
    low = reach_target(task, obj, goal, behind)  # the gripper is behind it: the target comes down
    assert torch.allclose(low, behind, atol=1e-4)


def test_reach_shaping_leads_the_gripper_to_the_object_before_it_moves():
    task = TASKS["FetchPush"]
    model = MujocoModel(task, MujocoModelConfig(nthread=2))
    env = task.make_env()
    obs, _ = env.reset(seed=2)
    grip, obj, goal = obs["observation"][:3], obs["achieved_goal"], obs["desired_goal"]
    torch.testing.assert_close(model.gripper(torch.as_tensor(state_of(env))), torch.tensor(grip, dtype=torch.float64))
    target = reach_target(task, torch.tensor(obj), torch.tensor(goal), torch.tensor(grip)).numpy()
    assert np.isclose(np.linalg.norm((target - obj)[:2]), standoff(task.env_id))  # behind it, seen from the goal
    assert np.linalg.norm((target - goal)[:2]) > np.linalg.norm((obj - goal)[:2])
    h = 3  # too short to touch the object: it stays where it is
    seqs = np.zeros((2, h, 4), np.float32)
    towards = (target - grip) / np.linalg.norm(target - grip)
    seqs[0, :, :3], seqs[1, :, :3] = 0.3 * towards, -0.3 * towards
    dense = make_cost(model, task, state_of(env), goal, shaping="dense")(torch.tensor(seqs))
    reach = make_cost(model, task, state_of(env), goal, shaping="reach")(torch.tensor(seqs))
    assert abs(float(dense[0] - dense[1])) < 1e-6  # the object did not move: dense shaping cannot tell them apart
    assert reach[0] < reach[1] - 0.05
    pick = TASKS["FetchPickAndPlace"]  # a gripper that can grasp aims at the object's centre
    torch.testing.assert_close(reach_target(pick, torch.tensor(obj), torch.tensor(goal), torch.tensor(grip)),
                               torch.tensor(obj))
    flat = MLPModel(task, seed=0)  # flat observations hold the gripper in task.gripper_slice
    flat_obs = torch.as_tensor(obs["observation"])
    torch.testing.assert_close(flat.gripper(flat_obs), flat_obs[:3])
    with pytest.raises(ValueError, match="no gripper"):
        MLPModel(TASKS["FetchReach"], seed=0).gripper(torch.zeros(10))


def test_cost_spreads_particles_and_averages_them():
    model = _toy_ensemble("tsinf")
    with torch.no_grad():  # no aleatoric noise: a row's prediction depends only on its elite
        model.net.max_logvar.fill_(-40.0)
        model.net.min_logvar.fill_(-50.0)
    calls = []
    step = model.step
    model.step = lambda o, a, g=None: calls.append(o.shape[0]) or step(o, a, g)  # count rows per step
    goal = np.array([0.5, 0.5])
    cost = make_cost(model, TOY, np.zeros(2), goal, particles=6, shaping="none", generator=torch.Generator())
    seqs = torch.zeros(4, 5, 1)
    seqs[1] = 1.0
    c = cost(seqs)
    assert calls == [24] * 5 and c.shape == (4,)
    # 6 particles over 3 elites: every sequence sees each elite twice, so equal sequences cost the same
    torch.testing.assert_close(c[[2, 3]], c[[0, 0]])
    assert abs(float(c[1] - c[0])) > 1e-3
    assert CostConfig().particles == 20



def test_risk_charges_the_particles_spread_where_the_members_disagree():
    model = _toy_ensemble("tsinf")
    with torch.no_grad():  # no aleatoric noise: the spread is the elites' disagreement alone
        model.net.max_logvar.fill_(-40.0)
        model.net.min_logvar.fill_(-50.0)
    goal = np.array([0.5, 0.5])
    seqs = torch.zeros(2, 5, 1)
    seqs[1] = 1.0
    start = np.array([4.0, -4.0])  # far outside the data's [-1, 1]: the elites disagree there

    def costs(risk: float, obs: np.ndarray) -> torch.Tensor:
        return make_cost(model, TOY, obs, goal, particles=6, shaping="none", generator=torch.Generator(),
                         risk=risk)(seqs)

    extra_far = costs(1.0, start) - costs(0.0, start)
    extra_near = costs(1.0, np.zeros(2)) - costs(0.0, np.zeros(2))
    assert torch.all(extra_far > 0) and torch.all(extra_near >= 0)
    assert extra_far.min() > 5 * extra_near.max()
    with pytest.raises(ValueError, match="risk must be >= 0"):
        CostConfig(risk=-1.0)

def test_mlp_on_fetchreach_random_transitions_has_low_one_step_error():
    task = TASKS["FetchReach"]
    train = dg.collect_random(task, 20, seed=0)  # 1000 transitions
    test = dg.collect_random(task, 4, seed=1)
    model = MLPModel(task, MLPConfig(max_epochs=100), seed=0)
    stats = model.fit(dg.transitions(model, train))
    errors = dg.kstep_errors(model, test, horizon=3)
    lazy = ((test.obs[:, 1:] - test.obs[:, :-1]) ** 2).mean()  # predicting "no change"
    assert stats.val_mse < 1e-5 and errors.obs_mse[0] < 1e-5 and errors.obs_mse[0] < lazy / 50
    assert errors.goal_err[0] < 0.003  # metres, one step
    assert np.all(np.diff(errors.obs_mse) > 0)  # open-loop errors grow with the horizon


# bad input ----------------------------------------------------------------------------------------
def test_registry_names_every_model_and_refuses_unknown_ones():
    assert set(MODELS) == {"mlp", "ensemble", "gp", "mujoco"}
    with pytest.raises(UserError, match="valid models: mlp, ensemble, gp, mujoco"):
        get_model("pets")
    assert isinstance(make_model("mlp", TOY), MLPModel)


@pytest.mark.parametrize("make", [lambda: MLPModel(TOY), lambda: EnsembleModel(TOY), lambda: GPModel(TOY)])
def test_stepping_before_fit_is_a_clear_error(make):
    with pytest.raises(NotFittedError, match="not fitted yet"):
        make().step(torch.zeros(3, 2), torch.zeros(3, 1))


@pytest.mark.parametrize("cfg_cls, field", [(MLPConfig, "hidden"), (MLPConfig, "patience"), (EnsembleConfig, "members"),
                                            (EnsembleConfig, "batch_size"), (GPConfig, "iters"),
                                            (MujocoModelConfig, "nthread"), (CostConfig, "particles")])
def test_config_numbers_below_one_are_refused(cfg_cls, field):
    with pytest.raises(ValueError, match=rf"{field} must be in \[1, [\d,]+\], got 0"):
        cfg_cls(**{field: 0})


def test_bad_config_choices_and_shapes_are_refused():
    with pytest.raises(ValueError, match="elites must be <= members"):
        EnsembleConfig(members=3, elites=5)
    with pytest.raises(ValueError, match="propagation must be one of ts1, tsinf, mean"):
        EnsembleConfig(propagation="ts2")
    with pytest.raises(ValueError, match="shaping must be one of none, dense"):
        CostConfig(shaping="sparse")
    with pytest.raises(ValueError, match="transitions must be obs"):
        MLPModel(TOY).fit(Transitions(np.zeros((5, 3)), np.zeros((5, 1)), np.zeros((5, 3))))
    model = MLPModel(TOY, MLPConfig(max_epochs=1))
    model.fit(toy_data(20, 0))
    with pytest.raises(ValueError, match=r"step expects obs \(B, 2\) and action \(B, 1\)"):
        model.step(torch.zeros(3, 2), torch.zeros(3, 2))
    assert dataclasses.is_dataclass(MLPConfig) and MLPConfig.__dataclass_params__.frozen


def test_model_check_cli_writes_the_table_and_refuses_bad_input(tmp_path):
    out = tmp_path / "check"
    r = cli("model-check", "--task", "FetchReach", "--model", "mlp", "--episodes", "4", "--test-episodes", "1",
            "--horizon", "3", "--out", str(out), "max_epochs=20")  # field=value as train takes it (or --set)
    assert r.returncode == 0, r.stderr
    assert "obs MSE" in r.stdout and (out / "kstep.png").stat().st_size > 0
    rows = (out / "kstep.csv").read_text().splitlines()
    assert rows[0] == "horizon,obs_mse,goal_err" and len(rows) == 4
    # the refusals, in-process (each is a UserError, which the CLI prints as one line with exit code 2)
    base = dict(ctx=SimpleNamespace(args=[]), task="FetchReach", model="mlp", episodes=2, test_episodes=1, horizon=3,
                out=tmp_path / "new", seed=0, settings=[])
    for change, message in [({"model": "pets"}, "unknown model 'pets'; valid models: mlp, ensemble, gp, mujoco"),
                            ({"settings": ["hidden=0"]}, r"bad mlp setting: hidden must be in \[1, 16,384\], got 0"),
                            ({"settings": ["depth=3"]}, "unknown setting 'depth'"),
                            ({"horizon": 0}, "--horizon must be >= 1"), ({"horizon": 51}, "--horizon must be <= "),
                            ({"task": "FetchPoke"}, "unknown task 'FetchPoke'"), ({"out": out}, "already exists")]:
        with pytest.raises(UserError, match=message):
            model_check(**{**base, **change})
    assert not (tmp_path / "new").exists()


def test_validation_holds_out_whole_episodes_never_trained_on_later():
    """Episodes 1, 11, 21, ... validate (val_fraction 0.1); every row of an episode is on one side; as data
    grow, what validated still validates and what trained still trains."""
    t = 50
    sides = []
    for n_ep in (2, 25, 40):
        ep = np.repeat(np.arange(n_ep), t)
        data = Transitions(np.zeros((n_ep * t, 2)), np.zeros((n_ep * t, 1)), np.zeros((n_ep * t, 2)), ep)
        tr, va = split_data(data, 0.1, np.random.default_rng(0))
        assert len(tr) + len(va) == n_ep * t and not set(ep[tr]) & set(ep[va])
        sides.append((set(ep[tr]), set(ep[va])))
    assert sides[0] == ({0}, {1}) and sides[1][1] == {1, 11, 21}
    for (tr0, va0), (tr1, va1) in zip(sides, sides[1:]):
        assert va0 <= va1 and tr0 <= tr1
    task = TASKS["FetchPush"]  # the agents' and the CLI's transitions carry the episode ids
    with Collector(task, 2, 0, seed=0) as c:
        eps = c.rollout(lambda o: np.zeros((2, 4), np.float32))
    model = MLPModel(task, seed=0)
    np.testing.assert_array_equal(dg.transitions(model, eps).episode, np.repeat([0, 1], task.horizon))


@pytest.mark.parametrize("kind", ["mlp", "ensemble"])
def test_a_refit_of_the_standardisers_keeps_what_the_model_predicts(kind):
    """Warm start after new data: the standardisers change, the carried-over weights predict the same."""
    model = (MLPModel(TOY, MLPConfig(hidden=32, layers=2, max_epochs=5), seed=0) if kind == "mlp" else
             EnsembleModel(TOY, EnsembleConfig(members=3, elites=2, hidden=32, layers=2, max_epochs=5), seed=0))
    model.fit(toy_data(300, 0))
    probe = toy_data(50, 1)
    obs, act = t32(probe.obs), t32(probe.action)
    before = model.predict(obs, act) if kind == "ensemble" else (model.step(obs, act),)
    other = toy_data(300, 2, scale=3.0)  # three times the spread, so every mean and std moves
    x = torch.as_tensor(np.concatenate([other.obs, other.action], 1), dtype=torch.float32)
    y = torch.as_tensor(other.next_obs - other.obs, dtype=torch.float32)
    old_std = model.x_norm.std.clone()
    model.renormalise(x + 0.5, y * 2.0)
    assert not torch.allclose(model.x_norm.std, old_std)
    after = model.predict(obs, act) if kind == "ensemble" else (model.step(obs, act),)
    for b, a in zip(before, after):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_a_warm_refit_can_learn_the_noise_of_a_once_constant_delta():
    """FetchPush's object rotation: constant in the first random episodes (its delta's std at the floor), noisy
    later. Carried over exactly, that dim's log-variance would sit ~2 log(0.5 / 1e-4) = 17 below anything the
    new data allow, too far for a refit to climb, and its NLL swamped the loss of the other dims (measured on
    a FetchPush replay: 24 mm gripper error after the refit). It gets a fresh variance head instead."""
    toy3 = Task("toy3", "", "toy", "dense", 10, 3, 2, 1, (0, 2), 0.05)

    def data(n: int, seed: int, jumps: float) -> Transitions:
        d = toy_data(n, seed)
        rng = np.random.default_rng(seed + 100)
        extra = rng.uniform(-1, 1, (n, 1))
        obs = np.concatenate([d.obs, extra], 1)
        return Transitions(obs, d.action, np.concatenate([d.next_obs, extra + jumps * rng.normal(size=(n, 1))], 1))

    model = EnsembleModel(toy3, EnsembleConfig(members=3, elites=2, hidden=64, layers=2, max_epochs=60), seed=0)
    model.fit(data(400, 0, jumps=0.0))  # the third delta is exactly 0: its std is min_std
    later = data(1200, 1, jumps=0.5)
    model.renormalise(*transition_arrays(later, 3, 1))
    assert (model.net.max_logvar[..., 2] == 0.5).all()  # the third dim's bounds start where a fresh net's do
    model.fit(later)
    test = data(300, 2, jumps=0.5)
    var = model.predict(t32(test.obs), t32(test.action))[1].mean((0, 1))
    assert 0.1 < float(var[2]) < 0.6, var  # the jumps' variance, 0.25


def test_kstep_errors_split_contact_windows_from_free_motion():
    """On Push, windows in which the block moves are scored apart from the rest: the model errs more there."""
    task = TASKS["FetchPush"]
    train, test = dg.collect_random(task, 30, seed=0), dg.collect_random(task, 12, seed=1)
    model = MLPModel(task, MLPConfig(max_epochs=30), seed=0)
    model.fit(dg.transitions(model, train))
    e = dg.kstep_errors(model, test, horizon=5)
    moved = np.linalg.norm(np.diff(test.achieved, axis=1), axis=-1) > dg.MOVED  # (N, T) steps moving the block
    assert moved.any() and e.contact_starts > 0 and e.free_starts > e.contact_starts
    assert e.contact_goal_err[0] > 2 * e.free_goal_err[0]  # contact is where the model is wrong
    reach = MLPModel(TASKS["FetchReach"], MLPConfig(max_epochs=2), seed=0)  # no object: no split
    reach.fit(dg.transitions(reach, dg.collect_random(TASKS["FetchReach"], 2, seed=0)))
    assert dg.kstep_errors(reach, dg.collect_random(TASKS["FetchReach"], 1, seed=1), 3).contact_goal_err is None


def test_native_bf16_reads_the_cpu_flags(tmp_path):
    from world_models.ensemble import native_bf16
    amx, avx2 = tmp_path / "amx", tmp_path / "avx2"
    amx.write_text("flags\t\t: fpu avx2 avx512f amx_bf16 amx_tile\n")
    avx2.write_text("flags\t\t: fpu avx2 fma\n")
    assert native_bf16(str(amx)) and not native_bf16(str(avx2))
    assert native_bf16(str(tmp_path / "missing"))  # flags unreadable (not Linux): not refused
