"""What DDPG, TD3 and SAC do differently, as small rules plugged into agents/offpolicy.py.

Each rule builds its networks, acts, forms the bootstrap value of the TD target and the actor loss.
x is the normalised (obs, goal) input (B, X); actions are (B, A) in [-1, 1].
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.nets import ACTIVATIONS, Critics, DeterministicActor, QuantileCritics, SquashedGaussianActor, polyak_update
from testbed.errors import UserError
from testbed.tasks import Task


class Nets(nn.Module):
    """The learnable parts of an actor-critic: actor, critics, and (SAC) the log entropy temperature."""

    def __init__(self, actor: nn.Module, critic: Critics, log_alpha: float | None = None) -> None:
        super().__init__()
        self.actor, self.critic = actor, critic
        self.log_alpha = None if log_alpha is None else nn.Parameter(torch.tensor(float(log_alpha)))


class Rule(Protocol):
    reads: frozenset[str]
    """the rule-specific settings (RULE_FIELDS) this rule reads; the others it must refuse"""
    baselines_noise: bool
    """explore with baselines' Gaussian + uniformly random actions (else the rule's own sampling)"""
    bounded_targets: bool
    """TD targets stay within the discounted reward range, so clip_target may clip them there"""

    def make_nets(self, inp: int, act_dim: int, hidden: tuple[int, ...], cfg: Any) -> Nets: ...
    def make_extra_opt(self, nets: Nets, cfg: Any) -> torch.optim.Optimizer | None: ...
    def act(self, nets: Nets, x: Tensor, explore: bool) -> Tensor: ...
    def next_value(self, nets: Nets, targets: Nets, x2: Tensor, cfg: Any) -> tuple[Tensor, Tensor | float]:
        """The target critics' value of the next action at x2 (B,), and the entropy bonus the target adds to
        it ((B,), or 0 for a deterministic actor)."""
    def predict(self, nets: Nets, x: Tensor, a: Tensor) -> Tensor:
        """What the critic loss fits at (x, a): the critics' values (n, N), or a distributional critic's atoms
        (n, N, M)."""
    def td_errors(self, pred: Tensor, y: Tensor) -> Tensor:
        """Each critic's loss per row (n, N) of `predict`'s output against the TD targets y: (N,) values, or
        (N, K) target atoms."""
    def actor_loss(self, nets: Nets, x: Tensor, cfg: Any) -> tuple[Tensor, Any]: ...
    def after_actor_step(self, nets: Nets, extra_opt: Any, extra: Any) -> None: ...
    def delay(self, cfg: Any) -> int: ...
    def move_targets(self, nets: Nets, targets: Nets, polyak: float) -> None: ...


def values(t: Tensor, ndim: int) -> Tensor:
    """Values from critics' outputs or TD targets of `ndim` dims: t itself, or with one dim more (atoms of a
    distributional critic, last) their mean."""
    return t if t.ndim == ndim else t.mean(-1)


def predict_values(nets: Nets, x: Tensor, a: Tensor) -> Tensor:
    """The critics' values at (x, a): (n, N)."""
    return nets.critic(x, a)


def squared_errors(pred: Tensor, y: Tensor) -> Tensor:
    """Squared TD errors of values pred (n, N) against targets y (N,): (n, N)."""
    return (pred - y.unsqueeze(0)) ** 2


def quantile_huber(atoms: Tensor, y: Tensor) -> Tensor:
    """The quantile Huber loss (kappa 1) of each critic's atoms (n, N, M), atom m at the quantile midpoint
    tau_m = (m + 1/2) / M, against the target atoms y (N, K), averaged over atoms and targets: (n, N)
    (Dabney et al. 2018; TQC's critic loss)."""
    m = atoms.shape[-1]
    taus = ((torch.arange(m, device=atoms.device, dtype=atoms.dtype) + 0.5) / m)[:, None]  # (M, 1)
    target = y[None, :, None, :].expand(atoms.shape[0], -1, m, -1)  # (n, N, M, K)
    pred = atoms[..., None].expand_as(target)
    huber = F.huber_loss(pred, target, reduction="none", delta=1.0)
    with torch.no_grad():  # |tau - 1(y < atom)|: the quantile's asymmetric weight
        weight = torch.where(target < pred, 1.0 - taus, taus)
    return (weight * huber).mean((-1, -2))


class DDPG:
    """Deterministic actor, one critic, targets for both (Lillicrap et al.; baselines HER)."""

    reads = frozenset({"action_l2", "random_eps", "noise_eps", "noise_color", "clip_target"})
    baselines_noise = True
    bounded_targets = True
    n_critics = 1
    ensembles = False
    """takes n_critics > its own number (a REDQ ensemble)"""

    def make_nets(self, inp: int, act_dim: int, hidden: tuple[int, ...], cfg: Any) -> Nets:
        if not self.ensembles and cfg.n_critics not in (0, self.n_critics):
            raise UserError(f"n_critics: DDPG has {self.n_critics} critic; ensembles are for td3_her and sac_her")
        if not self.ensembles and cfg.min_over:
            raise UserError("min_over: DDPG's target takes its one critic; min_over is for td3_her and sac_her")
        check_min_over(cfg, n_critics(cfg, self.n_critics))
        actor = DeterministicActor(inp, act_dim, hidden, ACTIVATIONS[cfg.activation])
        return Nets(actor, Critics(inp, act_dim, hidden, n_critics(cfg, self.n_critics), cfg.critic_layernorm))

    def make_extra_opt(self, nets: Nets, cfg: Any) -> None:
        return None

    predict = staticmethod(predict_values)
    td_errors = staticmethod(squared_errors)

    def act(self, nets: Nets, x: Tensor, explore: bool) -> Tensor:
        return nets.actor(x)

    def next_value(self, nets: Nets, targets: Nets, x2: Tensor, cfg: Any) -> tuple[Tensor, Tensor | float]:
        return targets.critic(x2, targets.actor(x2))[0], 0.0

    def actor_loss(self, nets: Nets, x: Tensor, cfg: Any) -> tuple[Tensor, Any]:
        a = nets.actor(x)
        return -nets.critic(x, a)[0].mean() + cfg.action_l2 * (a**2).mean(), None

    def after_actor_step(self, nets: Nets, extra_opt: Any, extra: Any) -> None:
        return None

    def delay(self, cfg: Any) -> int:
        return 1

    def move_targets(self, nets: Nets, targets: Nets, polyak: float) -> None:
        polyak_update(targets, nets, polyak)


def n_critics(cfg: Any, default: int) -> int:
    """The critics a rule builds: cfg.n_critics, or the rule's own number when that is 0."""
    return cfg.n_critics or default


def check_min_over(cfg: Any, n: int) -> None:
    """min_over above the n critics would silently take all n: refused."""
    if cfg.min_over > n:
        raise UserError(f"min_over={cfg.min_over} is more than the {n} critics; give n_critics >= {cfg.min_over} "
                        "(a REDQ ensemble) or a smaller min_over")


def target_min(q: Tensor, cfg: Any) -> Tensor:
    """The pessimistic value of critics' estimates q (n, B): the minimum over all of them, or, for an
    ensemble with min_over < n (REDQ), over a random subset of min_over of them. -> (B,)."""
    n = q.shape[0]
    if 0 < cfg.min_over < n:
        q = q[torch.randperm(n)[: cfg.min_over]]
    return q.min(0).values


def actor_value(q: Tensor) -> Tensor:
    """What the actor climbs, from critics' estimates q (n, B): the first critic of a pair (TD3), the mean
    of a larger ensemble (REDQ). -> (B,)."""
    return q[0] if q.shape[0] <= 2 else q.mean(0)


class TD3(DDPG):
    """Twin critics with the minimum in the target, target-action smoothing, delayed actor (Fujimoto et al.).
    With n_critics > 2 an ensemble (REDQ): the target's minimum is over min_over random members."""

    reads = DDPG.reads | {"policy_delay", "target_noise", "target_noise_clip"}
    n_critics = 2
    ensembles = True

    def next_value(self, nets: Nets, targets: Nets, x2: Tensor, cfg: Any) -> tuple[Tensor, Tensor | float]:
        a2 = targets.actor(x2)
        noise = (torch.randn_like(a2) * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        return target_min(targets.critic(x2, (a2 + noise).clamp(-1.0, 1.0)), cfg), 0.0

    def actor_loss(self, nets: Nets, x: Tensor, cfg: Any) -> tuple[Tensor, Any]:
        a = nets.actor(x)
        return -actor_value(nets.critic(x, a)).mean() + cfg.action_l2 * (a**2).mean(), None

    def delay(self, cfg: Any) -> int:
        return cfg.policy_delay


class SAC:
    """Squashed-Gaussian actor, twin critics, entropy temperature tuned to -|A| (Haarnoja et al.). With
    n_critics > 2 an ensemble (REDQ): min over min_over random members in the target, the mean for the actor."""

    reads = frozenset({"init_alpha"})
    baselines_noise = False
    bounded_targets = False
    """the entropy bonus -alpha * log pi can lift a soft value above the rewards' range (or below it)"""

    def make_nets(self, inp: int, act_dim: int, hidden: tuple[int, ...], cfg: Any) -> Nets:
        self.target_entropy = -float(act_dim)
        actor = SquashedGaussianActor(inp, act_dim, hidden, ACTIVATIONS[cfg.activation])
        critics = self.make_critics(inp, act_dim, hidden, cfg)
        return Nets(actor, critics, log_alpha=torch.log(torch.tensor(cfg.init_alpha)))

    def make_critics(self, inp: int, act_dim: int, hidden: tuple[int, ...], cfg: Any) -> nn.Module:
        """Twin critics, or with n_critics > 2 a REDQ ensemble."""
        check_min_over(cfg, n_critics(cfg, 2))
        return Critics(inp, act_dim, hidden, n_critics(cfg, 2), cfg.critic_layernorm)

    def make_extra_opt(self, nets: Nets, cfg: Any) -> torch.optim.Optimizer:
        return torch.optim.Adam([nets.log_alpha], lr=cfg.lr_actor)

    predict = staticmethod(predict_values)
    td_errors = staticmethod(squared_errors)

    def act(self, nets: Nets, x: Tensor, explore: bool) -> Tensor:
        return nets.actor(x, deterministic=not explore)[0]

    def next_value(self, nets: Nets, targets: Nets, x2: Tensor, cfg: Any) -> tuple[Tensor, Tensor | float]:
        a2, logp2 = nets.actor(x2)
        return target_min(targets.critic(x2, a2), cfg), -nets.log_alpha.exp() * logp2

    def actor_loss(self, nets: Nets, x: Tensor, cfg: Any) -> tuple[Tensor, Any]:
        a, logp = nets.actor(x)
        alpha = nets.log_alpha.exp().detach()
        q = nets.critic(x, a)
        return (alpha * logp - (q.min(0).values if q.shape[0] <= 2 else q.mean(0))).mean(), logp.detach()

    def after_actor_step(self, nets: Nets, extra_opt: Any, logp: Tensor) -> None:
        alpha_loss = -(nets.log_alpha * (logp + self.target_entropy)).mean()
        extra_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        extra_opt.step()

    def delay(self, cfg: Any) -> int:
        return 1

    def move_targets(self, nets: Nets, targets: Nets, polyak: float) -> None:
        polyak_update(targets.critic, nets.critic, polyak)


class TQC(SAC):
    """SAC with distributional critics whose target drops its highest atoms (Kuznetsov et al. 2020): each of n
    critics (2 unless n_critics says: Stable-Baselines3's default and rl-zoo's on Fetch; the paper's 5 cost
    3.6x the update on FetchPush) predicts `quantiles` atoms of the return; the target pools every target
    critic's atoms at the next action, sorted, less the top drop_quantiles x n, minus the entropy term; each
    critic fits the kept atoms by the quantile Huber loss; the actor climbs the mean of all atoms."""

    reads = SAC.reads | {"quantiles", "drop_quantiles"}
    n_critics = 2

    def make_critics(self, inp: int, act_dim: int, hidden: tuple[int, ...], cfg: Any) -> nn.Module:
        if cfg.min_over:
            raise UserError("min_over: tqc drops its critics' top atoms, not whole critics; drop min_over")
        if cfg.ibrl:
            raise UserError("ibrl: tqc's targets are atoms, not the one value ibrl compares; drop ibrl")
        if cfg.drop_quantiles >= cfg.quantiles:
            raise UserError(f"drop_quantiles={cfg.drop_quantiles} would drop every one of the {cfg.quantiles} "
                            "atoms per critic; give drop_quantiles < quantiles")
        n = n_critics(cfg, self.n_critics)
        self.drop = cfg.drop_quantiles * n
        return QuantileCritics(inp, act_dim, hidden, n, cfg.quantiles, cfg.critic_layernorm)

    def predict(self, nets: Nets, x: Tensor, a: Tensor) -> Tensor:
        return nets.critic.atoms(x, a)

    def td_errors(self, pred: Tensor, y: Tensor) -> Tensor:
        return quantile_huber(pred, y)

    def next_value(self, nets: Nets, targets: Nets, x2: Tensor, cfg: Any) -> tuple[Tensor, Tensor | float]:
        a2, logp2 = nets.actor(x2)
        atoms = targets.critic.atoms(x2, a2)  # (n, B, M)
        pooled = atoms.permute(1, 0, 2).reshape(x2.shape[0], -1).sort(-1).values  # (B, n M)
        return pooled[:, : pooled.shape[1] - self.drop], (-nets.log_alpha.exp() * logp2).unsqueeze(-1)

    def actor_loss(self, nets: Nets, x: Tensor, cfg: Any) -> tuple[Tensor, Any]:
        a, logp = nets.actor(x)
        alpha = nets.log_alpha.exp().detach()
        return (alpha * logp - nets.critic(x, a).mean(0)).mean(), logp.detach()


def check_moved(cfg: Any, task: Task) -> None:
    """UserError for her_moved on a task whose success ignores where the object is: the Hand rotation tasks.
    The Fetch tasks pass (FetchReach's goal is the gripper's position)."""
    if cfg.her_moved and not (task.family == "fetch" or task.pose_goal and not task.ignore_position):
        raise UserError(f"her_moved: {task.name}'s success does not ask where the object is; it serves the "
                        "Fetch object tasks and the Hand tasks whose goal holds a position")


RULES: dict[str, type] = {"ddpg": DDPG, "td3": TD3, "sac": SAC, "tqc": TQC}
RULE_FIELDS = frozenset().union(*(r.reads for r in RULES.values()))
"""settings that only some rules read (exploration noise, TD3's smoothing and delay, SAC's temperature)"""


def check_reads(name: str, cfg: Any, task: Task | None = None) -> None:
    """UserError naming a rule-specific setting that cfg sets (away from its default) and rule `name` never
    reads, or a relabelling setting that the relabelling cfg asks for (or the task's success, where a task
    is given) leaves nothing to act on: accepted, it would change nothing."""
    defaults = {f.name: f.default for f in dataclasses.fields(cfg)}
    for field in sorted(RULE_FIELDS - RULES[name].reads):
        if getattr(cfg, field) != defaults[field]:
            readers = ", ".join(n for n, r in RULES.items() if field in r.reads)
            raise UserError(f"{field}={getattr(cfg, field)}: {name} does not read it (only {readers}); drop it")
    relabels = cfg.her != "none" and cfg.her_k > 0
    for field in ("her_moved", "her_next"):
        if getattr(cfg, field) and not (relabels and cfg.her == "future"):
            raise UserError(f"{field}={getattr(cfg, field)}: it picks among future relabels; it needs her=future "
                            f"and her_k > 0 (here her={cfg.her}, her_k={cfg.her_k})")
    if task is not None:
        check_moved(cfg, task)
    if cfg.her_next == 1 and cfg.her_moved:
        raise UserError(f"her_moved={cfg.her_moved} with her_next=1: every future relabel takes the next step, so "
                        "her_moved picks nothing; lower her_next or drop her_moved")
    if cfg.self_imitation and not relabels:
        raise UserError(f"self_imitation={cfg.self_imitation}: it clones HER-relabelled rows, and her={cfg.her} "
                        f"her_k={cfg.her_k} relabels none; use ddpg_her, td3_her or sac_her")
    for field in ("conservative_samples", "conservative_updates", "conservative_floor"):
        if not cfg.conservative and getattr(cfg, field) != defaults[field]:
            raise UserError(f"{field}={getattr(cfg, field)}: it shapes the conservative term, which is off; set "
                            "conservative=W or drop it")
    if not cfg.self_imitation_filter and not cfg.self_imitation:
        raise UserError("self_imitation_filter=false: it filters self_imitation, which is off; set "
                        "self_imitation=W or drop it")
