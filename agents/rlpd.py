"""RLPD (Ball et al. 2023): online RL with prior data, as SAC + HER here.

Every update draws half its batch from the demonstrations and half from the agent's own replay
("symmetric sampling"), both relabelled by HER; the critics are a LayerNorm ensemble whose targets take
the minimum over a random pair (REDQ-style, agents/rules.py), so a high update ratio stays stable. No BC
term: the demos enter only through the critic's data. Defaults: 5 critics (the paper: 10), min over 2,
LayerNorm, and one update of 256 per env step (n_batches 100 per cycle of 2 x 50 steps; the paper: 20,
which a 2-core machine cannot afford).
"""

from __future__ import annotations

from typing import Annotated

from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from agents.samples import Sample, joined
from demos.replay import concat, demo_replay, load_demos
from testbed.config import Range, config_class, one_of
from testbed.replay import HER_STRATEGIES, HerConfig
from testbed.tasks import Task


@config_class
class RLPDConfig(OffPolicyConfig):
    """SAC + HER settings with RLPD's critics and batch composition."""

    demos: str = ""
    """Minari dataset id of the prior data (required), e.g. fetch-pick-and-place/scripted-v0"""
    demo_fraction: Annotated[float, Range(0.0, 1.0, lo_open=True, hi_open=True)] = 0.5
    """share of every batch drawn from the demos (RLPD: 0.5, symmetric sampling)"""
    demo_her: Annotated[str, one_of(*HER_STRATEGIES)] = "future"
    """relabelling of demo goals: future, final, episode (as her) or none"""
    # new defaults only: OffPolicyConfig's docstrings and rules describe these fields (field_docs and declared
    # read the bases)
    n_critics: int = 5
    min_over: int = 2
    critic_layernorm: bool = True
    n_batches: int = 100

    def __post_init__(self) -> None:
        if not self.demos:
            raise ValueError("rlpd needs a dataset: --demos ID (see `testbed demos list`)")
        if self.workers != 1 or self.n_step != 1:
            raise ValueError("rlpd draws its own batch composition: workers and n_step must be 1")


class RLPDAgent(OffPolicyAgent):
    """SAC + HER + a LayerNorm critic ensemble, every batch half demos, half own data."""

    rule_name = "sac"
    """its learning rule (agents/rules.py)"""

    def __init__(self, task: Task, cfg: RLPDConfig, seed: int = 0) -> None:
        super().__init__(task, cfg, self.rule_name, seed)
        self.cfg: RLPDConfig = cfg
        episodes = load_demos(task, cfg.demos)  # fails here, before any training, on a bad dataset
        self.demos = demo_replay(task, episodes)
        self.demo_her = HerConfig(cfg.demo_her, cfg.her_k)
        self.update_normalisers(episodes)  # the demos count; restored from the checkpoint on resume

    def sample_batch(self) -> Sample:
        """batch_size rows: the agent's own (HER-relabelled), then demo_fraction of them from the demos (their
        goals relabelled as demo_her says); one-step targets."""
        n_demo = int(round(self.cfg.batch_size * self.cfg.demo_fraction))
        own, own_floor = self.rows(self.replay, self.cfg.batch_size - n_demo, self.her)
        demo, demo_floor = self.rows(self.demos, n_demo, self.demo_her)
        return Sample(concat(own, demo), self.gamma, floor=joined(own_floor, demo_floor))
