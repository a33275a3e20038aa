"""DAPG (Rajeswaran et al. 2018): behaviour cloning, then natural policy gradient with demo-augmented gradients.

The Gaussian policy (an MLP mean, tanh-squashed by default, on normalised (observation, desired goal), and a
state-independent log std) is first fitted to the demonstrations by MSE on its mean: that is epoch 1, and spends
no env steps. Every later epoch collects `rollouts` rollouts of every env and takes one NPG step. Its gradient is
the policy gradient of the rollouts (GAE advantages, standardised, with a value baseline fitted by regression)
plus the demo pairs, each weighted as if its advantage were w_k = lam0 * lam1**k * max(advantages of the batch)
at NPG step k (the paper's weighting, which fades the demos out), averaged over rollout and demo pairs together
as in mjrl. The natural direction x solves F x = g by conjugate gradient on Fisher-vector products (the Hessian
of the mean KL on the rollout states); the step is scaled so that its quadratic KL estimate, x^T F x / 2 times
the squared step, equals `kl_delta` (mjrl's normalised step size delta gives half that).

The input normalisers are fitted on the demonstrations and then frozen, so that the NPG step is the only thing
that changes the policy. Timeouts are truncations: V(s_T) bootstraps the last step.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Annotated, Any

import numpy as np
import torch
from torch import nn

from agents.nets import ACTIVATIONS
from agents.onpolicy import ActorCritic, gae, sample_rollouts
from demos import dataset as ds
from testbed.collect import Collector
from testbed.config import FRACTION, LAYERS, STEP_SIZE, UNITS, above, at_least, between, config_class, one_of
from testbed.normalizer import Normalizer
from testbed.tasks import Task
from testbed.types import Budget, EpochStats, Obs


@config_class
class DAPGConfig:
    """Hyper-parameters of DAPG (NPG and demo weights after mjrl's DAPG configs; networks sized as bc's)."""

    demos: str = ""
    """Minari dataset id of the demonstrations (required), e.g. fetch-reach-dense/scripted-v0"""
    rollouts: Annotated[int, between(1, 10_000)] = 10
    """rollouts of every env per epoch, then one NPG step (10 x 2 envs x 50 steps = 1,000 env steps)"""
    kl_delta: Annotated[float, above(0)] = 0.05
    """KL(old || new) the step is scaled to, by its quadratic estimate"""
    lam0: Annotated[float, at_least(0)] = 0.1
    """demo weight at the first NPG step, in units of the batch's largest (standardised) advantage"""
    lam1: Annotated[float, FRACTION] = 0.95
    """decay of the demo weight per NPG step"""
    gamma: Annotated[float, above(0, 1)] = 0.98
    """discount"""
    gae_lambda: Annotated[float, FRACTION] = 0.97
    """GAE lambda"""
    cg_iters: Annotated[int, between(1, 10_000)] = 10
    """conjugate gradient iterations for F x = g"""
    cg_damping: Annotated[float, at_least(0)] = 1e-4
    """added to the Fisher-vector product (F + damping I) x"""
    vf_epochs: Annotated[int, between(1, 10_000)] = 5
    """passes of the value regression over each epoch's rollouts"""
    vf_batch: Annotated[int, between(1, 1_000_000)] = 64
    """transitions per value gradient step"""
    vf_lr: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate of the value baseline"""
    bc_epochs: Annotated[int, at_least(0, 10_000)] = 60
    """passes over the demos in the behaviour-cloning pretraining (epoch 1)"""
    bc_batch: Annotated[int, between(1, 1_000_000)] = 256
    """demo pairs per behaviour-cloning step"""
    bc_lr: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate of the behaviour cloning"""
    hidden: Annotated[int, UNITS] = 256
    """units per hidden layer (policy and value); bc's size: 2 x 64 clones FetchPush's expert too poorly"""
    layers: Annotated[int, LAYERS] = 3
    """hidden layers"""
    activation: Annotated[str, one_of(*ACTIVATIONS)] = "tanh"
    """tanh or relu between hidden layers"""
    squash: bool = True
    """tanh on the policy mean (in [-1, 1], as the demo actions)"""
    init_log_std: Annotated[float, between(-20, 2)] = -1.0
    """initial log std of the action noise (kept by behaviour cloning, then learned by NPG; at most 2: a std of
    e^2 ~ 7 for actions in [-1, 1])"""

    def __post_init__(self) -> None:
        if not self.demos:
            raise ValueError("dapg needs a dataset: --demos ID (see `testbed demos list`)")


def conjugate_gradient(fvp: Callable[[torch.Tensor], torch.Tensor], g: torch.Tensor, iters: int) -> torch.Tensor:
    """x with fvp(x) ~ g for a symmetric positive definite fvp, after `iters` CG iterations. g (P,) -> (P,)."""
    x = torch.zeros_like(g)
    r, p = g.clone(), g.clone()
    rr = r @ r
    for _ in range(iters):
        fp = fvp(p)
        alpha = rr / (p @ fp + 1e-12)
        x += alpha * p
        r -= alpha * fp
        rr_new = r @ r
        if rr_new < 1e-12:
            break
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def epoch_steps(task: Task, cfg: DAPGConfig, n_envs: int) -> int:
    """Env steps per epoch after the first (BC pretraining, none): `rollouts` rollouts of every env."""
    return cfg.rollouts * n_envs * task.horizon


class DAPGAgent:
    def __init__(self, task: Task, cfg: DAPGConfig, seed: int = 0) -> None:
        self.task, self.cfg = task, cfg
        self.obs_norm = Normalizer(task.obs_dim)
        self.goal_norm = Normalizer(task.goal_dim)
        self.net = ActorCritic(task.obs_dim + task.goal_dim, task.act_dim, cfg)
        self.policy_params = [*self.net.pi.parameters(), self.net.log_std]
        self.vf_opt = torch.optim.Adam(self.net.v.parameters(), lr=cfg.vf_lr)
        self.gen = torch.Generator().manual_seed(seed)
        self.epoch, self.npg_steps, self.pretrained = 0, 0, False
        self.device = torch.device("cpu")
        # a missing or mismatched dataset fails here, before any training; the normalisers are fitted on it
        eps = ds.to_episodes(ds.load(cfg.demos), task)
        self.obs_norm.update(eps.obs[:, :-1])
        self.goal_norm.update(eps.desired)
        self.demo_x = self._x(eps.obs[:, :-1].reshape(-1, task.obs_dim), eps.desired.reshape(-1, task.goal_dim))
        self.demo_a = torch.from_numpy(eps.actions.reshape(-1, task.act_dim))  # (M, A)

    def to_device(self, device: str) -> None:
        """Put the network, the demos and the updates on `device` (testbed.loop.place decides which); the
        random draws stay on the CPU generator."""
        self.device = torch.device(device)
        self.net.to(self.device)
        self.demo_x, self.demo_a = self.demo_x.to(self.device), self.demo_a.to(self.device)

    def _x(self, obs: np.ndarray, goal: np.ndarray) -> torch.Tensor:
        """(B, D+G) normalised input of obs (B, D) and goals (B, G)."""
        return torch.from_numpy(np.concatenate([self.obs_norm(obs), self.goal_norm(goal)], -1)).to(self.device)

    def _inputs(self, obs: Obs) -> torch.Tensor:
        return self._x(obs["observation"], obs["desired_goal"])

    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        return self.net.act(self._inputs(obs), explore, self.gen).cpu().numpy()

    def _pretrain(self) -> float:
        """Behaviour cloning of the policy mean on the demos (MSE); the mean loss of the last pass."""
        opt = torch.optim.Adam(self.net.pi.parameters(), lr=self.cfg.bc_lr)
        losses = [float("nan")]
        for _ in range(self.cfg.bc_epochs):
            losses = []
            for idx in torch.randperm(len(self.demo_a), generator=self.gen).to(self.device).split(self.cfg.bc_batch):
                loss = ((self.net.dist(self.demo_x[idx]).mean - self.demo_a[idx]) ** 2).sum(-1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                losses.append(loss.detach().item())
        self.pretrained = True
        return float(np.mean(losses))

    def _flat_grad(self, y: torch.Tensor, create_graph: bool = False, retain_graph: bool = False) -> torch.Tensor:
        """d y / d (policy parameters), flattened to (P,)."""
        grads = torch.autograd.grad(y, self.policy_params, create_graph=create_graph,
                                    retain_graph=retain_graph or create_graph)
        return torch.cat([g.reshape(-1) for g in grads])

    def _npg_step(self, x: torch.Tensor, a: torch.Tensor, adv: torch.Tensor) -> dict[str, float]:
        """One natural gradient step on rollout pairs x (N, X), a (N, A) with advantages adv (N,) and the demos."""
        cfg = self.cfg
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        demo_w = cfg.lam0 * cfg.lam1**self.npg_steps * adv.max().item()
        all_x = torch.cat([x, self.demo_x]) if demo_w > 0 else x
        all_a = torch.cat([a, self.demo_a]) if demo_w > 0 else a
        all_adv = torch.cat([adv, torch.full_like(self.demo_a[:, 0], demo_w)]) if demo_w > 0 else adv
        with torch.no_grad():
            old = self.net.dist(x)
            old_all_logp = self.net.dist(all_x).log_prob(all_a).sum(-1)

        def surrogate() -> torch.Tensor:
            return ((self.net.dist(all_x).log_prob(all_a).sum(-1) - old_all_logp).exp() * all_adv).mean()

        def mean_kl() -> torch.Tensor:
            return torch.distributions.kl_divergence(old, self.net.dist(x)).sum(-1).mean()

        g_kl = self._flat_grad(mean_kl(), create_graph=True)  # zero at theta_old; its derivative is F

        def fvp(v: torch.Tensor) -> torch.Tensor:
            return self._flat_grad(g_kl @ v, retain_graph=True) + cfg.cg_damping * v

        surr_before = surrogate()
        g = self._flat_grad(surr_before)
        direction = conjugate_gradient(fvp, g, cfg.cg_iters)
        quad = (direction @ fvp(direction)).clamp_min(1e-12)
        step = torch.sqrt(2 * cfg.kl_delta / quad)
        theta = nn.utils.parameters_to_vector(self.policy_params).detach()
        nn.utils.vector_to_parameters(theta + step * direction, self.policy_params)
        with torch.no_grad():
            kl, surr_after = mean_kl().item(), surrogate().item()
        return {"kl": kl, "surrogate": surr_after - surr_before.item(), "demo_weight": demo_w,
                "step_size": step.item(), "grad_norm": g.norm().item(), "log_std": self.net.log_std.mean().item()}

    def _fit_value(self, x: torch.Tensor, ret: torch.Tensor) -> float:
        """Regress V on the lambda-returns ret (N,) at inputs x (N, X); the mean loss of the last pass."""
        losses = [float("nan")]
        for _ in range(self.cfg.vf_epochs):
            losses = []
            for idx in torch.randperm(len(ret), generator=self.gen).to(self.device).split(self.cfg.vf_batch):
                loss = ((self.net.value(x[idx]) - ret[idx]) ** 2).mean()
                self.vf_opt.zero_grad(set_to_none=True)
                loss.backward()
                self.vf_opt.step()
                losses.append(loss.detach().item())
        return float(np.mean(losses))

    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        if not self.pretrained and not budget.reached(self.epoch, collector.env_steps):
            bc_loss = self._pretrain()
            self.epoch += 1
            yield EpochStats(self.epoch, collector.env_steps, float("nan"), float("nan"), {"bc_loss": bc_loss})
        while not budget.reached(self.epoch, collector.env_steps):
            x, a, r, eps = sample_rollouts(collector, self.net, self._inputs, self.gen, self.cfg.rollouts)
            flat_x = x[:, :-1].reshape(-1, x.shape[-1])
            with torch.no_grad():
                v = self.net.value(x)  # (N, T+1)
            adv = gae(r, v, self.cfg.gamma, self.cfg.gae_lambda)
            ret = (adv + v[:, :-1]).reshape(-1)
            stats = self._npg_step(flat_x, a.reshape(-1, a.shape[-1]), adv.reshape(-1))
            stats["value_loss"] = self._fit_value(flat_x, ret)
            self.npg_steps += 1
            self.epoch += 1
            yield EpochStats(self.epoch, collector.env_steps,
                             float(np.mean(np.concatenate([e.success[:, -1] for e in eps]))),
                             float(np.mean(np.concatenate([e.rewards.sum(1) for e in eps]))), stats)

    def state_dict(self) -> dict[str, Any]:
        return {"net": self.net.state_dict(), "vf_opt": self.vf_opt.state_dict(),
                "obs_norm": self.obs_norm.state_dict(), "goal_norm": self.goal_norm.state_dict(),
                "gen": self.gen.get_state(), "epoch": self.epoch, "npg_steps": self.npg_steps,
                "pretrained": self.pretrained}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.vf_opt.load_state_dict(state["vf_opt"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.gen.set_state(state["gen"])
        self.epoch, self.npg_steps, self.pretrained = int(state["epoch"]), int(state["npg_steps"]), state["pretrained"]
