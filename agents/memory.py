"""What each agent will hold in memory, estimated from its config before anything is built.

testbed.loop.check_memory compares an estimate with the machine's available memory and refuses a run that
would not fit in one line, instead of a run that allocates until the kernel kills it. Each estimate counts
what grows with the settings: networks while they train (the weight, its gradient and Adam's two moments),
the activations of one batch, replays and rollouts, a world model and the batch a planner scores at once.
Estimates are upper bounds within a factor of about two; fixed costs (torch, MuJoCo, the envs) are not in.
"""

from __future__ import annotations

from typing import Any

from agents.offpolicy_config import memory_bytes as offpolicy_bytes
from agents.pilco import WIRINGS
from testbed.config import part
from testbed.tasks import Task

F32 = 4
"""bytes of a float32"""
F64 = 8
"""bytes of a float64 (PILCO's GPs and moment matching)"""
TRAINED = 4
"""copies of each trained weight: itself, its gradient and Adam's two moments"""


def mlp_weights(inp: int, out: int, hidden: int, layers: int) -> int:
    """Weights and biases of an MLP inp -> layers x hidden -> out."""
    return (inp + 1) * hidden + (layers - 1) * (hidden + 1) * hidden + (hidden + 1) * out


def trained(weights: int) -> int:
    return F32 * TRAINED * weights


def activations(batch: int, hidden: int, layers: int) -> int:
    """A batch's hidden activations kept for the backward pass, and their gradients."""
    return F32 * 2 * batch * hidden * layers


def ppo(task: Task, cfg: Any, n_envs: int) -> int:
    """Actor and critic; one cycle's rollouts (inputs, actions, returns); a minibatch through both nets."""
    inp = task.obs_dim + task.goal_dim
    nets = mlp_weights(inp, task.act_dim, cfg.hidden, cfg.layers) + mlp_weights(inp, 1, cfg.hidden, cfg.layers)
    steps = n_envs * cfg.rollouts_per_cycle * task.horizon
    return trained(nets) + F32 * steps * (inp + task.act_dim + 8) + 2 * activations(cfg.minibatch, cfg.hidden,
                                                                                    cfg.layers)


def dapg(task: Task, cfg: Any, n_envs: int) -> int:
    """Policy and value nets; an iteration's rollouts, whose whole batch goes through the policy at once (the
    natural gradient's Fisher products); the bc and value-fit batches."""
    inp = task.obs_dim + task.goal_dim
    nets = mlp_weights(inp, task.act_dim, cfg.hidden, cfg.layers) + mlp_weights(inp, 1, cfg.hidden, cfg.layers)
    steps = n_envs * cfg.rollouts * task.horizon
    batches = activations(steps + max(cfg.bc_batch, cfg.vf_batch), cfg.hidden, cfg.layers)
    return trained(nets) + F32 * steps * (inp + task.act_dim + 8) + 2 * batches


def bc(task: Task, cfg: Any, n_envs: int) -> int:
    """The policy and one batch through it (the demos themselves are small beside them)."""
    inp = task.obs_dim + task.goal_dim
    return trained(mlp_weights(inp, 2 * task.act_dim, cfg.hidden, cfg.layers)) + \
        activations(cfg.batch_size, cfg.hidden, cfg.layers)


def world_model(cfg: Any, task: Task) -> int:
    """A learned model's members while they fit, and a fitting batch through them (mujoco: nothing learned)."""
    if cfg.model == "mujoco":
        return 0
    m = part(cfg, "model_settings")
    members = getattr(m, "members", 1)
    inp, out = task.obs_dim + task.act_dim, 2 * task.obs_dim
    return members * (trained(mlp_weights(inp, out, m.hidden, m.layers)) + activations(m.batch_size, m.hidden,
                                                                                        m.layers))


def planning(task: Task, n_envs: int, cfg: Any, extra: int = 0) -> int:
    """The batch all envs' planners score in one model step (population (+ extra) x particles rollouts per
    env): the sequences, the rolled-out states and one hidden layer's activations at a time."""
    plan = part(cfg, "planner_settings")
    hidden = 0 if cfg.model == "mujoco" else part(cfg, "model_settings").hidden
    particles = cfg.particles if cfg.model == "ensemble" else 1
    batch = n_envs * (getattr(plan, "population", 1) + extra) * particles
    return F32 * batch * (plan.horizon * task.act_dim + 4 * task.obs_dim + 2 * hidden)


def mpc(task: Task, cfg: Any, n_envs: int) -> int:
    """An mpc agent: its world model and its plans."""
    return world_model(cfg, task) + planning(task, n_envs, cfg)


def mpc_value(task: Task, cfg: Any, n_envs: int) -> int:
    """The off-policy learner's replay and nets, the world model, and plans over population + proposals."""
    return offpolicy_bytes(task, cfg, n_envs) + world_model(cfg, task) + planning(task, n_envs, cfg, cfg.proposals)


def pilco(task: Task, cfg: Any, n_envs: int) -> int:
    """PILCO's moment matching over the planning horizon, kept for the policy gradient: per step, for each
    pair of the S modelled dims a (N, N) matrix of the GP's N points and its exp (planners/pilco.gp_moments),
    and the same for the controller's n_basis centres and its A driven actions; then the fitted GP's
    constants (its pair weights and inverse kernels) and its fit (S kernels of N x N with their gradients).
    N is gp_inducing when set, else gp_max_points. An unsupported task holds nothing: the agent refuses it."""
    if task.name not in WIRINGS:
        return 0
    w = WIRINGS[task.name]
    s, a = w.model.state_dim, len(w.act_idx)
    n, nb = cfg.gp_inducing or cfg.gp_max_points, cfg.n_basis
    horizon = cfg.plan_horizon or w.plan_horizon or task.horizon
    pairs, act_pairs = s * (s + 1) // 2, a * (a + 1) // 2
    per_step = 4 * (pairs * n * n + act_pairs * nb * nb)
    return F64 * (horizon * per_step + (pairs + s) * n * n + 4 * s * n * n)
