"""Off-policy goal-conditioned actor-critic (DDPG, TD3, SAC) with HER replay, baselines' epoch protocol.

An epoch is n_cycles x (one rollout of every env + n_batches updates), with the target networks
moved once per cycle, as in openai/baselines HER. What differs between DDPG, TD3 and SAC lives in a
small `Rule` (agents/rules.py); the loop, replay, normalisers and checkpoints are shared here.

There is one update, `update_on`: the critic loss sums weighted squared TD errors, one term per target of a
`Sample`, and the actor loss is the rule's plus the terms a recipe adds. A recipe built on this agent (her_bc,
ddpgfd, rlpd) changes only its parts: what `sample_batch` draws (rows, importance weights, further n-step
targets, the rows' replay slots), what `actor_terms` adds, and what `after_update` does with each row's TD
error (ddpgfd's priorities).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from agents import conservative
from agents.cloning import cloning_loss
from agents.guide import ReachGuide
from agents.nets import INITS, one_thread
from agents.noise import Exploration
from agents.offpolicy_config import OffPolicyConfig, cycles, reach_config
from agents.rules import RULES, Nets, check_moved, target_min, values
from agents.samples import Sample, Updated
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.normalizer import Normalizer
from testbed.replay import EpisodeReplay, HerConfig, WorkerReplays
from testbed.tasks import Task
from testbed.types import Batch, Budget, Episodes, EpochStats, Obs, Starts


class OffPolicyAgent:
    """A goal-conditioned actor-critic; `rule` picks DDPG, TD3 or SAC."""

    wants_action_grad = False
    """hand `after_update` the critic's gradient at the actor's actions (ddpgfd's priorities use it)"""

    def __init__(self, task: Task, cfg: OffPolicyConfig, rule: str, seed: int = 0) -> None:
        self.task, self.cfg = task, cfg
        self.rule = RULES[rule]()
        check_moved(cfg, task)  # the runner's check sees it first; this one serves direct API use
        self.her = HerConfig(cfg.her, cfg.her_k, cfg.her_moved, task.distance_threshold, cfg.her_next)
        self.gamma = cfg.gamma or 1.0 - 1.0 / task.horizon
        self.n_cycles = cycles(task, cfg)
        lo, hi = task.reward_range
        bounded = cfg.clip_target and self.rule.bounded_targets  # SAC's soft targets are not: never clipped
        self.target_range = (lo / (1 - self.gamma), hi / (1 - self.gamma)) if bounded else (-np.inf, np.inf)
        self.rng = np.random.default_rng([seed, 7])
        self.explore = Exploration(cfg, task.horizon, self.rng)
        self.guide = None if not cfg.guide else \
            ReachGuide(task, cfg, self.rng, lambda reach: OffPolicyAgent(reach, reach_config(cfg), "ddpg", seed))
        self.obs_norm = Normalizer(task.obs_dim, cfg.clip_norm)
        self.goal_norm = Normalizer(task.goal_dim, cfg.clip_norm)
        inp = task.obs_dim + task.goal_dim
        hidden = (cfg.hidden,) * cfg.layers
        self.nets: Nets = self.rule.make_nets(inp, task.act_dim, hidden, cfg)
        INITS[cfg.init](self.nets)
        self.targets: Nets = copy.deepcopy(self.nets)
        self.actor_opt = torch.optim.Adam(self.nets.actor.parameters(), lr=cfg.lr_actor, weight_decay=cfg.weight_decay)
        self.critic_opt = torch.optim.Adam(self.nets.critic.parameters(), lr=cfg.lr_critic,
                                           weight_decay=cfg.weight_decay)
        self.extra_opt = self.rule.make_extra_opt(self.nets, cfg)
        dims = self.replay_dims = (task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
        self.replay = EpisodeReplay(cfg.buffer_size, *dims, cfg.replay_priority) if cfg.workers == 1 else \
            WorkerReplays(cfg.workers, cfg.buffer_size, *dims, cfg.replay_priority)
        self.epoch = 0
        self.updates = 0
        self.norm_frozen = False  # after --init-from with init_norm=keep
        self.start: Nets | None = None  # after --init-from with anchor > 0 or ibrl: a frozen copy of the start
        self.anchor_steps = 0
        self.start_taken = self.start_seen = 0  # ibrl: exploring steps that took the start's action, and all
        self.device = torch.device("cpu")

    def to_device(self, device: str) -> None:
        """Put networks and updates on `device` (testbed.loop.place decides which); the replay stays on the CPU."""
        self.device = torch.device(device)
        self.nets.to(self.device)
        self.targets.to(self.device)

    # acting -----------------------------------------------------------------------------------
    def _inputs(self, obs: np.ndarray, goal: np.ndarray) -> torch.Tensor:
        """Normalised (obs, goal) concatenation. (B, D), (B, G) -> (B, D+G)."""
        o = self.obs_norm(np.clip(obs, -self.cfg.clip_obs, self.cfg.clip_obs))
        g = self.goal_norm(np.clip(goal, -self.cfg.clip_obs, self.cfg.clip_obs))
        return torch.from_numpy(np.concatenate([o, g], axis=-1)).to(self.device)

    def act(self, obs: Obs, *, explore: bool) -> np.ndarray:
        """Actions (B, A) in [-1, 1] for a batched observation."""
        x = self._inputs(obs["observation"], obs["desired_goal"])
        with torch.no_grad(), one_thread():
            a = self.rule.act(self.nets, x, explore)
            if self.cfg.ibrl and self.start is not None:
                a = self._ibrl_choice(x, a, explore)
            a = a.cpu().numpy()
        if explore and self.guide is not None:
            a = self.guide.steer(obs, a)
        if explore and self.rule.baselines_noise:
            a = self.explore(a, obs)
        return a.astype(np.float32)

    def _ibrl_choice(self, x: torch.Tensor, a: torch.Tensor, explore: bool) -> torch.Tensor:
        """Per row, the actor's action a (B, A) or the start policy's, whichever the critics' minimum values
        more. -> (B, A)"""
        start = self.rule.act(self.start, x, False)
        take = self.nets.critic(x, start).min(0).values > self.nets.critic(x, a).min(0).values  # (B,)
        if explore:
            self.start_taken += int(take.sum())
            self.start_seen += take.numel()
        return torch.where(take.unsqueeze(-1), start, a)

    # learning ---------------------------------------------------------------------------------
    def observe(self, episodes: Episodes, worker: int = 0) -> None:
        """Store episodes (in `worker`'s replay, when workers are emulated) and update the normalisers."""
        if isinstance(self.replay, WorkerReplays):
            self.replay.add(episodes, worker)
        else:
            self.replay.add(episodes)
        self.update_normalisers(episodes)
        if self.guide is not None:
            self.guide.observe(episodes)

    def update_normalisers(self, episodes: Episodes) -> None:
        if self.norm_frozen:
            return
        if self.cfg.norm_goals == "her":  # baselines: a HER-sampled batch of the new transitions
            fresh = EpisodeReplay(episodes.n_steps, *self.replay_dims)
            fresh.add(episodes)
            b = fresh.sample(episodes.n_steps, self.her, self.task.reward, self.rng)
            self.obs_norm.update(np.clip(b.obs, -self.cfg.clip_obs, self.cfg.clip_obs))
            self.goal_norm.update(np.clip(b.goal, -self.cfg.clip_obs, self.cfg.clip_obs))
            return
        self.obs_norm.update(np.clip(episodes.obs, -self.cfg.clip_obs, self.cfg.clip_obs))
        goals = np.concatenate([episodes.desired.reshape(-1, self.task.goal_dim),
                                episodes.achieved.reshape(-1, self.task.goal_dim)])
        self.goal_norm.update(np.clip(goals, -self.cfg.clip_obs, self.cfg.clip_obs))

    def tensors(self, b: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """A batch as network inputs: x (N, X), x2 (N, X), action (N, A), reward (N,)."""
        return (self._inputs(b.obs, b.goal), self._inputs(b.next_obs, b.goal),
                torch.from_numpy(b.action).to(self.device), torch.from_numpy(b.reward).to(self.device))

    def td_target(self, x2: torch.Tensor, reward: torch.Tensor, discount: float | torch.Tensor) -> torch.Tensor:
        """r + discount * V'(x2), clipped to the range the rewards allow; V' is the rule's next value plus its
        entropy bonus, or with ibrl the start policy's plain value where the critics rate it higher. -> (N,),
        or (N, K) for a rule whose next value is K target atoms (TQC)."""
        with torch.no_grad():
            q2, bonus = self.rule.next_value(self.nets, self.targets, x2, self.cfg)
            v2 = q2 + bonus
            if self.cfg.ibrl and self.start is not None:  # bootstrap from the better of the two policies, by
                # the critics' plain values: the start policy is deterministic and earns no entropy bonus
                q_start = target_min(self.targets.critic(x2, self.rule.act(self.start, x2, False)), self.cfg)
                v2 = torch.where(q_start > q2, q_start, v2)
            if v2.ndim == 2:  # target atoms (N, K) of a distributional critic: one return per atom
                reward = reward.unsqueeze(-1)
                if isinstance(discount, torch.Tensor):
                    discount = discount.unsqueeze(-1)
            return (reward + discount * v2).clamp(*self.target_range)

    def critic_step(self, loss: torch.Tensor) -> None:
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()

    def actor_due(self) -> bool:
        """Count one update; True when the actor moves on this one (TD3 delays it)."""
        self.updates += 1
        if self.updates <= self.cfg.critic_warmup * self.cfg.n_batches:
            return False
        return self.updates % self.rule.delay(self.cfg) == 0

    def actor_step(self, loss: torch.Tensor, extra: Any = None, grads: tuple[torch.Tensor, ...] | None = None) -> None:
        # gradients for the actor only: autograd skips the critic's weight gradients
        params = list(self.nets.actor.parameters())
        for p, g in zip(params, grads if grads is not None else torch.autograd.grad(loss, params)):
            p.grad = g
        self.actor_opt.step()
        self.rule.after_actor_step(self.nets, self.extra_opt, extra)

    def sample_batch(self) -> Sample:
        """A HER batch (batch_size from every emulated worker) and the discount of its targets: gamma, or with
        n_step > 1 each row's gamma^steps."""
        n = self.cfg.batch_size * self.cfg.workers
        if self.cfg.n_step == 1:
            batch, floor = self.rows(self.replay, n, self.her)
            return Sample(batch, self.gamma, floor=floor)
        batch, discount, floor = self.replay.sample_n_step(n, self.her, self.task.reward, self.rng, self.cfg.n_step,
                                                           self.gamma, self.cfg.conservative_floor)
        return Sample(batch, discount, floor=floor)

    def rows(self, replay: EpisodeReplay | WorkerReplays, n: int, her: HerConfig) -> tuple[Batch, np.ndarray | None]:
        """n one-step rows of `replay` relabelled by `her`, and with conservative_floor their reference values
        (N,) (their episodes' returns towards their goals), else None."""
        if self.cfg.conservative_floor:
            return replay.sample_returns(n, her, self.task.reward, self.rng, self.gamma)
        return replay.sample(n, her, self.task.reward, self.rng), None

    def update(self) -> dict[str, float]:
        """One gradient step on a sampled batch; returns losses."""
        return self.update_on(self.sample_batch())

    def update_on(self, s: Sample) -> dict[str, float]:
        """One gradient step of the critic(s) and, when due, the actor on sample s; returns losses (with what
        `after_update` adds). The critic loss, summed over critics, is the mean over rows of
        weights * sum over targets of weight_k * (Q(x, a) - y_k)^2 (the rule's td_errors), plus with
        `conservative` its weighted gap (agents/conservative.py; logged apart). With precision
        bf16 the step's matrix products run in bfloat16 (torch.autocast; weights and Adam stay fp32)."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.precision == "bf16"):
            return self._step_on(s)

    def _step_on(self, s: Sample) -> dict[str, float]:
        x, x2, a, r = self.tensors(s.batch)
        targets = [(1.0, self.td_target(x2, r, self.on_device(s.discount)))]
        for term in s.more:
            y = self.td_target(self._inputs(term.next_obs, s.batch.goal), self.on_device(term.reward),
                               self.on_device(term.discount))
            targets.append((term.weight, y))
        pred = self.rule.predict(self.nets, x, a)  # (n critics, N) values, or a distributional critic's atoms
        errors = sum(weight * self.rule.td_errors(pred, y) for weight, y in targets)  # (n critics, N)
        q = values(pred, 2)  # (n critics, N)
        if s.weights is not None:
            errors = self.on_device(s.weights) * errors
        td_loss = critic_loss = errors.mean(dim=1).sum()
        more: dict[str, float] = {}
        if self.cfg.conservative and (w := conservative.weight(self.cfg, self.updates)) > 0:
            floor = None if s.floor is None else self.on_device(s.floor)
            gap, floored = conservative.conservative_gap(self.rule, self.nets, x, q, self.cfg.conservative_samples,
                                                         floor)
            if s.weights is not None:  # the importance weights correct it as they correct the TD errors
                gap = self.on_device(s.weights) * gap
            critic_loss = td_loss + w * gap.mean(dim=1).sum()
            more = {"conservative_gap": gap[0].detach().mean().item()}
            if floor is not None:
                more["conservative_floored"] = floored
        actor_due, grads = self.actor_due(), None
        imitate = self.imitation_rows(s.batch) if actor_due and self.cfg.self_imitation else None
        if actor_due and self.cfg.same_params:  # the actor's loss through the critic before its step
            actor_loss, extra, logged = self.actor_loss(x, a, imitate)
            grads = torch.autograd.grad(actor_loss, list(self.nets.actor.parameters()))
        self.critic_step(critic_loss)
        losses = {"critic_loss": td_loss.detach().item() / q.shape[0], "q_mean": q[0].detach().mean().item(),
                  **more}
        action_grad = self.action_grad(x) if self.wants_action_grad else None
        if actor_due:
            if grads is None:
                actor_loss, extra, logged = self.actor_loss(x, a, imitate)
            self.actor_step(actor_loss, extra, grads)
            losses |= logged
        td = (q[0] - values(targets[0][1], 1)).detach().float()
        return losses | self.after_update(Updated(s.slots, td, None if action_grad is None else action_grad.float()))

    def on_device(self, v: float | np.ndarray) -> float | torch.Tensor:
        """A per-row array (N,) as a tensor on the agent's device; a float stays a float."""
        return v if isinstance(v, float) else torch.from_numpy(v).to(self.device)

    def action_grad(self, x: torch.Tensor) -> torch.Tensor:
        """dQ/da of the first critic at the actor's deterministic actions on inputs x (N, X). -> (N, A)"""
        with torch.no_grad():
            pi = self.rule.act(self.nets, x, False)
        pi.requires_grad_(True)
        return torch.autograd.grad(self.nets.critic(x, pi)[0].sum(), pi)[0]

    def after_update(self, done: Updated) -> dict[str, float]:
        """A hook after every update, on what it saw of each row (ddpgfd sets its priorities here); returns
        more to log. Nothing here."""
        return {}

    def imitation_rows(self, b: Batch) -> torch.Tensor:
        """The rows hindsight self-imitation clones: a HER goal of a later step that the row's step had not
        yet reached. -> (N,) float, 1 or 0"""
        rows = b.hindsight & (self.task.success(b.achieved, b.goal) == 0)
        return torch.from_numpy(rows.astype(np.float32)).to(self.device)

    def actor_loss(self, x: torch.Tensor, a: torch.Tensor,
                   imitate: torch.Tensor | None = None) -> tuple[torch.Tensor, Any, dict[str, float]]:
        """The actor's whole loss on the batch's inputs x (N, X) and actions a (N, A): the rule's (with the
        anchor), the terms a recipe adds (which may reweigh the rule's), then hindsight self-imitation on the
        rows `imitate` (N,) marks at its own weight; the rule's extra; what to log (actor_loss: the rule's part)."""
        loss, extra = self.actor_objective(x)
        logged = {"actor_loss": loss.detach().item()}
        loss, more = self.actor_terms(x, a, loss)
        if imitate is not None:
            loss, imitated = self.self_imitation(x, a, imitate, loss)
            more |= imitated
        return loss, extra, logged | more

    def self_imitation(self, x: torch.Tensor, a: torch.Tensor, imitate: torch.Tensor,
                       loss: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """loss + self_imitation x the mean over the `imitate` rows (N,) of the squared error between the
        actor's deterministic action and the stored one, where the first critic rates the stored action
        higher (the Q-filter, unless self_imitation_filter is off); and what to log of it."""
        pi = self.rule.act(self.nets, x, False)
        si_loss, keep = cloning_loss(self.nets, x, pi, a, imitate, self.cfg.self_imitation_filter)
        return loss + self.cfg.self_imitation * si_loss, {"si_loss": si_loss.detach().item(),
                                                          "si_rows": imitate.mean().item(),
                                                          "si_kept": keep.mean().item()}

    def actor_terms(self, x: torch.Tensor, a: torch.Tensor,
                    loss: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """The actor's loss with any terms beyond the rule's and the anchor's, on the batch's inputs x (N, X)
        and actions a (N, A); and what to log of them. None here: agents built on this one add theirs."""
        return loss, {}

    def actor_objective(self, x: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """The rule's actor loss on inputs x (N, X), plus the anchor's pull towards the start policy while its
        weight lasts; -> (loss, the rule's extra)."""
        loss, extra = self.rule.actor_loss(self.nets, x, self.cfg)
        if self.start is None or not self.cfg.anchor or self.anchor_steps >= self.cfg.anchor_updates:
            return loss, extra
        weight = self.cfg.anchor * (1.0 - self.anchor_steps / self.cfg.anchor_updates)
        self.anchor_steps += 1
        with torch.no_grad():
            start = self.rule.act(self.start, x, False)
        pull = (self.rule.act(self.nets, x, False) - start).square().sum(-1).mean()
        return loss + weight * pull, extra

    def starts(self, n_envs: int) -> Starts | None:
        """Where the next training rollout's episodes start: None, plain resets (her_bc may reset to demo states)."""
        return None

    def after_cycle(self, sums: dict[str, float], counts: dict[str, int]) -> None:
        """A hook after every cycle's updates (mpc_value refits its model here); adds to the epoch's losses."""

    def pretrain(self) -> None:
        """Updates before the first rollout; none here (DDPGfD pretrains on its demos)."""

    def init_policy(self, source: str, state: dict[str, Any]) -> None:
        """Start from an imitation policy (`testbed train --init-from RUN`): copy a bc run's network into
        the actor (an MSE head for DDPG/TD3, a Gaussian head for SAC), and its normalisers."""
        if source != "bc" or not hasattr(self.nets.actor, "net"):
            raise UserError(f"--init-from: {self.rule.__class__.__name__} agents start from a bc run, not {source!r}")
        net = {k.removeprefix("net."): v for k, v in state["policy"].items()}
        mine = self.nets.actor.net.state_dict()
        if {k: tuple(v.shape) for k, v in net.items()} != {k: tuple(v.shape) for k, v in mine.items()}:
            raise UserError(f"--init-from: the bc network has other layer sizes than this actor "
                            f"(hidden={self.cfg.hidden}, layers={self.cfg.layers}); train bc with the same "
                            f"hidden= and layers=, and head=mse for ddpg/td3 or head=gaussian for sac")
        self.nets.actor.net.load_state_dict(net)
        self.targets.actor.load_state_dict(self.nets.actor.state_dict())
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.norm_frozen = self.cfg.init_norm == "keep"
        if self.cfg.anchor or self.cfg.ibrl:
            self.start = copy.deepcopy(self.nets).requires_grad_(False)

    def learn(self, collector: Collector, budget: Budget) -> Iterator[EpochStats]:
        """Run epochs until the budget is reached, yielding after each."""
        if self.epoch == 0 and self.updates == 0:
            self.pretrain()
        while not budget.reached(self.epoch, collector.env_steps):
            final_success, returns, sums, counts = [], [], {}, {}
            for _ in range(self.n_cycles):
                for worker in range(self.cfg.workers):
                    ep = collector.rollout(lambda o: self.act(o, explore=True), starts=self.starts(collector.n_envs))
                    self.observe(ep, worker)
                    final_success.append(ep.success[:, -1])
                    returns.append(ep.rewards.sum(1))
                every = self.cfg.polyak_every
                for _ in range(self.cfg.n_batches):
                    for k, v in self.update().items():
                        sums[k] = sums.get(k, 0.0) + v
                        counts[k] = counts.get(k, 0) + 1
                    if every and self.updates % every == 0:
                        self.rule.move_targets(self.nets, self.targets, self.cfg.polyak)
                if not every:
                    self.rule.move_targets(self.nets, self.targets, self.cfg.polyak)
                if self.guide is not None:
                    for k, v in self.guide.train().items():
                        sums[k], counts[k] = sums.get(k, 0.0) + v, counts.get(k, 0) + 1
                self.after_cycle(sums, counts)
            if self.start_seen:
                sums["start_share"], counts["start_share"] = self.start_taken, self.start_seen
                self.start_taken = self.start_seen = 0
            self.epoch += 1
            yield EpochStats(
                epoch=self.epoch,
                env_steps=collector.env_steps,
                train_success_rate=float(np.mean(np.concatenate(final_success))),
                train_return=float(np.mean(np.concatenate(returns))),
                losses={k: sums[k] / counts[k] for k in sums},
            )

    # checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "nets": self.nets.state_dict(),
            "targets": self.targets.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "extra_opt": self.extra_opt.state_dict() if self.extra_opt else None,
            "obs_norm": self.obs_norm.state_dict(),
            "goal_norm": self.goal_norm.state_dict(),
            "replay": self.replay.state_dict(),
            "rng": self.rng.bit_generator.state,
            "epoch": self.epoch,
            "updates": self.updates,
            "norm_frozen": self.norm_frozen,
            "start_actor": None if self.start is None else self.start.actor.state_dict(),
            "anchor_steps": self.anchor_steps,
            "guide": None if self.guide is None else self.guide.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.nets.load_state_dict(state["nets"])
        self.targets.load_state_dict(state["targets"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        if self.extra_opt and state["extra_opt"]:
            self.extra_opt.load_state_dict(state["extra_opt"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.replay.load_state_dict(state["replay"])
        self.rng.bit_generator.state = state["rng"]
        self.epoch, self.updates = int(state["epoch"]), int(state["updates"])
        self.norm_frozen = bool(state.get("norm_frozen", False))
        self.anchor_steps = int(state.get("anchor_steps", 0))
        if self.guide is not None:
            self.guide.load_state_dict(state["guide"])
        start = state.get("start_actor", state.get("anchor_actor"))  # anchor_actor: checkpoints before ibrl
        if start is not None:
            self.start = copy.deepcopy(self.nets).requires_grad_(False)
            self.start.actor.load_state_dict(start)
