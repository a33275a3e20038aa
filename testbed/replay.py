"""Episode-structured replay buffer with hindsight goal relabelling (HER) as a sampling strategy.

Episodes are stored whole in preallocated ring arrays, so sampling is O(batch) whatever the fill,
and relabelled rewards come from one batched call of the task reward.
Strategies: `future` (goal from a later step of the same episode, with probability
1 - 1/(1+k)), `final` (the episode's last achieved goal), `episode` (any step of the episode),
`none` (the original goal, plain replay).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from testbed.errors import UserError
from testbed.tasks import RewardFn
from testbed.types import Batch, Episodes

HER_STRATEGIES = ("future", "final", "episode", "none")
PRIORITIES = ("uniform", "energy")
"""How episodes are drawn: uniform, or energy (EBP, Zhao & Tresp 2018: by how much the object moved)"""
DT = 0.04
"""seconds per env step of the Fetch and Hand tasks, for the object's velocity in `trajectory_energy`"""


def trajectory_energy(achieved: np.ndarray, clip: float = 0.5, g: float = 9.81) -> np.ndarray:
    """EBP's trajectory energy of each episode from its achieved goals (B, T+1, G), the object's position in
    the first 3: the sum over steps of the rise in the object's potential plus kinetic energy per unit mass
    (g z + |v|^2 / 2, v from position differences), each step's rise clipped to [0, clip]. -> (B,)"""
    pos = achieved[..., :3].astype(np.float64)
    v = np.diff(pos, axis=1) / DT  # (B, T, 3): the velocity over each step
    e = g * pos[..., 2]  # (B, T+1): potential; the object starts at rest
    e[:, 1:] += 0.5 * (v**2).sum(-1)
    return np.clip(np.diff(e, axis=1), 0.0, clip).sum(1)


@dataclass(frozen=True)
class HerConfig:
    """Hindsight relabelling."""

    strategy: str = "future"
    """one of future, final, episode, none"""
    k: float = 4.0
    """relabelled goals per real goal; the relabel fraction is 1 - 1/(1+k) (k=4: 80%)"""
    moved: float = 0.0
    """future: the share of relabels that take, where the episode has one, a uniform later step at which the
    object (the goal's first 3 dims) lies more than `away` from where it was at the row's step; the rest,
    and rows of episodes in which it never moved so far, take a uniform later step"""
    away: float = 0.0
    """the distance in metres that counts as moved (the task's success threshold)"""
    next: float = 0.0
    """future: the share of relabels that take the next step (t + 1); drawn over all of them, so a row that
    `moved` picked may take the next step instead"""

    def __post_init__(self) -> None:
        if self.strategy not in HER_STRATEGIES:
            raise UserError(f"unknown HER strategy {self.strategy!r}; valid: {', '.join(HER_STRATEGIES)}")
        if self.k < 0:
            raise UserError(f"HER k must be >= 0, got {self.k}")
        for name in ("moved", "next"):
            share = getattr(self, name)
            if not 0 <= share <= 1:
                raise UserError(f"HER {name} must be in [0, 1], got {share}")
            if share and self.strategy != "future":
                raise UserError(f"her_{name} picks among later steps: it needs her=future, not {self.strategy!r}")
        if self.moved and self.away <= 0:
            raise UserError(f"her_moved needs a distance that counts as moved (> 0), got {self.away}")

    @property
    def relabel_fraction(self) -> float:
        return 0.0 if self.strategy == "none" else 1.0 - 1.0 / (1.0 + self.k)


class EpisodeReplay:
    """A ring of whole episodes of fixed horizon T, stored in float32.

    capacity_steps is in transitions; it holds capacity_steps // T episodes.
    """

    def __init__(self, capacity_steps: int, horizon: int, obs_dim: int, goal_dim: int, act_dim: int,
                 priority: str = "uniform") -> None:
        if priority not in PRIORITIES:
            raise UserError(f"unknown replay priority {priority!r}; valid: {', '.join(PRIORITIES)}")
        self.horizon, self.priority = horizon, priority
        self.capacity = max(1, capacity_steps // horizon)
        n, t = self.capacity, horizon
        self.obs = np.zeros((n, t + 1, obs_dim), np.float32)
        self.achieved = np.zeros((n, t + 1, goal_dim), np.float32)
        self.desired = np.zeros((n, t, goal_dim), np.float32)
        self.actions = np.zeros((n, t, act_dim), np.float32)
        self.energy = np.zeros(n)  # EBP's trajectory energy per slot (priority energy)
        self.n_episodes = 0  # total ever stored; the ring index is n_episodes % capacity

    @property
    def size(self) -> int:
        """Episodes currently held."""
        return min(self.n_episodes, self.capacity)

    @property
    def n_transitions(self) -> int:
        return self.size * self.horizon

    def add(self, episodes: Episodes) -> None:
        """Store B episodes (see `Episodes` for shapes)."""
        b = episodes.actions.shape[0]
        idx = (self.n_episodes + np.arange(b)) % self.capacity
        self.obs[idx] = episodes.obs
        self.achieved[idx] = episodes.achieved
        self.desired[idx] = episodes.desired
        self.actions[idx] = episodes.actions
        if self.priority == "energy":
            self.energy[idx] = trajectory_energy(episodes.achieved)
        self.n_episodes += b

    def sample(self, n: int, her: HerConfig, reward_fn: RewardFn, rng: np.random.Generator) -> Batch:
        """n transitions, a fraction relabelled by `her`, rewards from one call of reward_fn."""
        return self.gather(*self.draw(n, rng), her, reward_fn, rng)

    def draw(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n (episode slot, step) pairs to sample: slots by `episodes`, steps uniform. -> ep (n,), t (n,)"""
        if self.size == 0:
            raise RuntimeError("sample() on an empty replay buffer")
        return self.episodes(n, rng), rng.integers(0, self.horizon, size=n)

    ENERGY_FLOOR = 0.01
    """added to every episode's energy, so episodes in which the object never moved are still drawn"""

    def episodes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n episode slots: uniform, or with priority energy in proportion to energy + ENERGY_FLOOR. (n,)"""
        if self.priority == "uniform":
            return rng.integers(0, self.size, size=n)
        weights = np.cumsum(self.energy[: self.size] + self.ENERGY_FLOOR)
        return np.minimum(np.searchsorted(weights, rng.random(n) * weights[-1], side="right"), self.size - 1)

    def sample_n_step(self, n: int, her: HerConfig, reward_fn: RewardFn, rng: np.random.Generator, steps: int,
                      gamma: float, returns: bool = False) -> tuple[Batch, np.ndarray, np.ndarray | None]:
        """As `sample`, with reward the `steps`-step return towards each (relabelled) goal and next_obs the
        observation to bootstrap from. -> (batch, its bootstrap discount (n,), with `returns` each row's
        `returns` to the horizon (n,), else None)."""
        ep, t = self.draw(n, rng)
        b = self.gather(ep, t, her, reward_fn, rng)
        ret, boot_obs, discount = self.n_step(ep, t, b.goal, steps, gamma, reward_fn)
        to_end = self.returns(ep, t, b.goal, gamma, reward_fn) if returns else None
        return b._replace(reward=ret, next_obs=boot_obs), discount, to_end

    def gather(self, ep: np.ndarray, t: np.ndarray, her: HerConfig, reward_fn: RewardFn,
               rng: np.random.Generator) -> Batch:
        """The transitions at episode slots ep (N,) and steps t (N,), goals relabelled by `her`."""
        n, t_max = ep.shape[0], self.horizon
        goal = self.desired[ep, t].copy()
        relabel = rng.random(n) < her.relabel_fraction
        goal_t = np.zeros(n, np.int64)
        if relabel.any():
            if her.strategy == "future":
                # a step strictly after t, up to the final achieved goal at T
                goal_t = t + 1 + (rng.random(n) * (t_max - t)).astype(np.int64)
                if her.moved:
                    self._moved_steps(ep, t, goal_t, relabel & (rng.random(n) < her.moved), her.away, rng)
                if her.next:
                    goal_t = np.where(rng.random(n) < her.next, t + 1, goal_t)
            elif her.strategy == "final":
                goal_t = np.full(n, t_max)
            else:  # episode
                goal_t = rng.integers(0, t_max + 1, size=n)
            goal[relabel] = self.achieved[ep[relabel], goal_t[relabel]]
        next_achieved = self.achieved[ep, t + 1]
        return Batch(
            obs=self.obs[ep, t],
            achieved=self.achieved[ep, t],
            goal=goal,
            action=self.actions[ep, t],
            reward=np.asarray(reward_fn(next_achieved, goal), np.float32),
            next_obs=self.obs[ep, t + 1],
            next_achieved=next_achieved,
            hindsight=relabel & (goal_t > t),
        )

    def _moved_steps(self, ep: np.ndarray, t: np.ndarray, goal_t: np.ndarray, pick: np.ndarray, away: float,
                     rng: np.random.Generator) -> None:
        """In place: goal_t (N,) of the rows `pick` (N,) bool becomes a uniform step after t at which the
        object lies more than `away` from its place at t, for the rows whose episode has such a step."""
        rows = np.flatnonzero(pick)
        if rows.size == 0:
            return
        ach = self.achieved[ep[rows], :, :3]  # (m, T+1, 3)
        dist = np.linalg.norm(ach - ach[np.arange(rows.size), t[rows]][:, None], axis=-1)  # (m, T+1)
        ok = (np.arange(self.horizon + 1) > t[rows, None]) & (dist > away)
        has = ok.any(1)
        goal_t[rows[has]] = (rng.random(ok.shape) * ok).argmax(1)[has]

    def n_step(self, ep: np.ndarray, t: np.ndarray, goal: np.ndarray, n: int, gamma: float,
               reward_fn: RewardFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n-step returns towards `goal` (N, G) from (ep, t), cut at the horizon (a truncation, so it
        bootstraps there). -> return (N,), the observation to bootstrap from (N, D), its discount (N,)."""
        steps = np.minimum(n, self.horizon - t)  # (N,) rewards summed, >= 1
        k = np.arange(n)
        tk = np.minimum(t[:, None] + 1 + k, self.horizon)  # (N, n) achieved index after each step
        r = np.asarray(reward_fn(self.achieved[ep[:, None], tk].reshape(-1, goal.shape[1]),
                                 np.repeat(goal, n, axis=0)), np.float32).reshape(-1, n)
        valid = k[None, :] < steps[:, None]
        ret = (r * valid * gamma ** k[None, :]).sum(1).astype(np.float32)
        return ret, self.obs[ep, t + steps], (gamma**steps).astype(np.float32)

    def returns(self, ep: np.ndarray, t: np.ndarray, goal: np.ndarray, gamma: float,
                reward_fn: RewardFn) -> np.ndarray:
        """Each row's discounted return towards `goal` (N, G) from step t (N,) of its stored episode ep (N,)
        to the horizon, the last step's reward taken to go on for ever after (the episode is truncated, not
        ended: what sits at the goal at the end stays there, what is away stays away); the value of the
        policy that collected the episode, as Cal-QL's reference. -> (N,)"""
        to_horizon, _, _ = self.n_step(ep, t, goal, self.horizon, gamma, reward_fn)
        last = np.asarray(reward_fn(self.achieved[ep, self.horizon], goal), np.float64)  # (N,): the last step's
        return to_horizon + (gamma ** (self.horizon - t) * last / (1.0 - gamma)).astype(np.float32)

    def sample_returns(self, n: int, her: HerConfig, reward_fn: RewardFn, rng: np.random.Generator,
                       gamma: float) -> tuple[Batch, np.ndarray]:
        """As `sample`, with each row's `returns` towards its (relabelled) goal. -> (batch, returns (n,))"""
        ep, t = self.draw(n, rng)
        b = self.gather(ep, t, her, reward_fn, rng)
        return b, self.returns(ep, t, b.goal, gamma, reward_fn)

    def all_episodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(obs, achieved, desired, actions) of every held episode, oldest first not guaranteed."""
        s = self.size
        return self.obs[:s], self.achieved[:s], self.desired[:s], self.actions[:s]

    def state_dict(self) -> dict[str, Any]:
        s = self.size
        return {
            "obs": self.obs[:s].copy(),
            "achieved": self.achieved[:s].copy(),
            "desired": self.desired[:s].copy(),
            "actions": self.actions[:s].copy(),
            "energy": self.energy[:s].copy(),
            "n_episodes": self.n_episodes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        s = state["obs"].shape[0]
        if s > self.capacity or state["obs"].shape[1:] != self.obs.shape[1:]:
            raise ValueError("replay state does not fit this buffer's shape")
        self.obs[:s] = state["obs"]
        self.achieved[:s] = state["achieved"]
        self.desired[:s] = state["desired"]
        self.actions[:s] = state["actions"]
        if "energy" in state:  # checkpoints written before the energy priority lack it
            self.energy[:s] = state["energy"]
        elif self.priority == "energy":
            self.energy[:s] = trajectory_energy(self.achieved[:s])
        self.n_episodes = int(state["n_episodes"])


class WorkerReplays:
    """One replay per emulated openai/baselines worker: a worker's episodes go to its own replay, and every
    update draws `n / workers` transitions from each, as N MPI workers that each sample their own buffer
    and average their gradients (the mean loss over the joined batch). Same surface as EpisodeReplay's
    add / sample / size / state_dict; `add(episodes, worker)` says whose episodes they are."""

    def __init__(self, workers: int, capacity_steps: int, horizon: int, obs_dim: int, goal_dim: int,
                 act_dim: int, priority: str = "uniform") -> None:
        self.parts = [EpisodeReplay(capacity_steps, horizon, obs_dim, goal_dim, act_dim, priority)
                      for _ in range(workers)]
        self.horizon = horizon

    @property
    def size(self) -> int:
        return sum(p.size for p in self.parts)

    @property
    def n_transitions(self) -> int:
        return sum(p.n_transitions for p in self.parts)

    @property
    def n_episodes(self) -> int:
        return sum(p.n_episodes for p in self.parts)

    def add(self, episodes: Episodes, worker: int = 0) -> None:
        self.parts[worker].add(episodes)

    def sample(self, n: int, her: HerConfig, reward_fn: RewardFn, rng: np.random.Generator) -> Batch:
        """n transitions, n / workers from every worker's replay (n must divide evenly)."""
        per = self._per_worker(n)
        batches = [p.sample(per, her, reward_fn, rng) for p in self.parts]
        return Batch(*(np.concatenate(cols) for cols in zip(*batches)))

    def sample_n_step(self, n: int, her: HerConfig, reward_fn: RewardFn, rng: np.random.Generator, steps: int,
                      gamma: float, returns: bool = False) -> tuple[Batch, np.ndarray, np.ndarray | None]:
        """EpisodeReplay.sample_n_step, n / workers from every worker's replay."""
        per = self._per_worker(n)
        batch, discount, to_end = self._joined([p.sample_n_step(per, her, reward_fn, rng, steps, gamma, returns)
                                                for p in self.parts])
        return batch, discount, to_end

    def sample_returns(self, n: int, her: HerConfig, reward_fn: RewardFn, rng: np.random.Generator,
                       gamma: float) -> tuple[Batch, np.ndarray]:
        """EpisodeReplay.sample_returns, n / workers from every worker's replay."""
        per = self._per_worker(n)
        batch, to_end = self._joined([p.sample_returns(per, her, reward_fn, rng, gamma) for p in self.parts])
        return batch, to_end

    @staticmethod
    def _joined(parts: list[tuple[Any, ...]]) -> tuple[Any, ...]:
        """The workers' (batch, per-row arrays (or None)...) tuples, joined in worker order."""
        batch = Batch(*(np.concatenate(cols) for cols in zip(*(part[0] for part in parts))))
        arrays = [None if column[0] is None else np.concatenate(column) for column in zip(*(p[1:] for p in parts))]
        return (batch, *arrays)

    def _per_worker(self, n: int) -> int:
        per, rest = divmod(n, len(self.parts))
        if rest:
            raise ValueError(f"a batch of {n} does not split evenly over {len(self.parts)} workers")
        return per

    def all_episodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(obs, achieved, desired, actions) of every held episode, workers in turn."""
        held = [p.all_episodes() for p in self.parts]
        return tuple(np.concatenate(cols) for cols in zip(*held))  # type: ignore[return-value]

    def state_dict(self) -> dict[str, Any]:
        return {"workers": [p.state_dict() for p in self.parts]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state.get("workers", ())) != len(self.parts):
            raise ValueError("replay state holds another number of workers than this run")
        for p, s in zip(self.parts, state["workers"]):
            p.load_state_dict(s)
