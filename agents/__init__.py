"""Learners that act in an env. Importing this package registers them in testbed.registry.AGENTS."""

from dataclasses import replace
from functools import partial
from pathlib import Path

from agents import dapg, memory, mpc, offpolicy_config, ppo
from agents.bc import BCAgent, BCConfig
from agents.dapg import DAPGAgent, DAPGConfig
from agents.ddpgfd import DDPGfDAgent, DDPGfDConfig
from agents.her_bc import HerBCAgent, HerBCConfig
from agents.mpc import MLPMPCConfig, MPCAgent, MPCConfig, OracleMPCConfig
from agents.mpc_value import MPCValueAgent, MPCValueConfig
from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from agents.pilco import PILCO_SPEC
from agents.ppo import PPOAgent, PPOConfig
from agents.rlpd import RLPDAgent, RLPDConfig
from agents.rules import check_reads
from testbed.config import config_class
from testbed.registry import AGENTS, AgentSpec, register_agent


@config_class
class PlainReplayConfig(OffPolicyConfig):
    """DDPG without hindsight: the replay keeps the goals it saw."""

    her: str = "none"
    """relabelling strategy: future, final, episode, none"""


PLAIN_RULES = {"ddpg": "ddpg", "ddpg_her": "ddpg", "td3_her": "td3", "sac_her": "sac", "tqc_her": "tqc"}
"""the plain off-policy agents, each one rule on the shared update"""


def _offpolicy(agent: str):
    return lambda task, cfg, seed: OffPolicyAgent(task, cfg, PLAIN_RULES[agent], seed)


for _spec in [
    AgentSpec("ddpg", "model-free", "DDPG, plain replay (no HER)", PlainReplayConfig, _offpolicy("ddpg")),
    AgentSpec("ddpg_her", "model-free", "DDPG + HER, openai/baselines defaults", OffPolicyConfig,
              _offpolicy("ddpg_her")),
    AgentSpec("td3_her", "model-free", "TD3 + HER (twin critics, delayed actor)", OffPolicyConfig,
              _offpolicy("td3_her")),
    AgentSpec("sac_her", "model-free", "SAC + HER (entropy-tuned Gaussian actor)", OffPolicyConfig,
              _offpolicy("sac_her")),
    AgentSpec("tqc_her", "model-free", "TQC + HER: SAC with 2 distributional critics, the top atoms dropped from "
              "the target (Kuznetsov et al. 2020)", OffPolicyConfig, _offpolicy("tqc_her")),
    AgentSpec("ppo", "model-free", "PPO (GAE, clipped objective), goal-conditioned", PPOConfig,
              lambda task, cfg, seed: PPOAgent(task, cfg, seed)),
    AgentSpec("bc", "imitation", "goal-conditioned behaviour cloning from a Minari dataset (--demos ID)", BCConfig,
              lambda task, cfg, seed: BCAgent(task, cfg, seed)),
    AgentSpec("her_bc", "rl+demos", "DDPG (or TD3) + HER + BC loss with Q-filter on demos (Nair et al.; --demos ID)",
              HerBCConfig, lambda task, cfg, seed: HerBCAgent(task, cfg, seed), needs_states=True),
    AgentSpec("ddpgfd", "rl+demos", "DDPGfD: prioritised replay keeping demos, n-step loss, L2, demo pretraining",
              DDPGfDConfig, lambda task, cfg, seed: DDPGfDAgent(task, cfg, seed)),
    AgentSpec("rlpd", "rl+demos", "RLPD: SAC + HER, every batch half demos, a LayerNorm critic ensemble (min of "
              "a random pair), one update per env step (Ball et al. 2023; --demos ID)", RLPDConfig,
              lambda task, cfg, seed: RLPDAgent(task, cfg, seed)),
    AgentSpec("mpc_mlp", "model-based", "MPC (iCEM) on a deterministic MLP dynamics model, refitted every epoch",
              MLPMPCConfig, MPCAgent),
    AgentSpec("mpc_ensemble", "model-based", "PETS: MPC (iCEM) on a probabilistic ensemble with trajectory sampling",
              MPCConfig, MPCAgent),
    AgentSpec("mpc_value", "model-based", "MPC (iCEM) on a learned ensemble, plans scored by reward + a HER critic's "
              "value at the horizon, warm-started by the actor (TD-MPC/LOOP style)", MPCValueConfig,
              lambda task, cfg, seed: MPCValueAgent(task, cfg, seed)),
    AgentSpec("mpc_oracle", "model-based", "MPC (iCEM) on the MuJoCo simulator itself: the upper bound of planning",
              OracleMPCConfig, MPCAgent, needs_states=True),
]:
    register_agent(_spec)
register_agent(PILCO_SPEC)
register_agent(AgentSpec("dapg", "rl+demos", "DAPG: BC pretraining, then NPG with demo-augmented gradients (--demos)",
                         DAPGConfig, lambda task, cfg, seed: DAPGAgent(task, cfg, seed)))

EPOCH_STEPS = {**dict.fromkeys(("ddpg", "ddpg_her", "td3_her", "sac_her", "tqc_her", "her_bc", "ddpgfd", "rlpd",
                                "mpc_value"), offpolicy_config.epoch_steps),
               "ppo": ppo.epoch_steps, "dapg": dapg.epoch_steps, "bc": lambda task, cfg, n_envs: 0,
               **dict.fromkeys(("mpc_mlp", "mpc_ensemble", "mpc_oracle"), mpc.epoch_steps)}
"""env steps per epoch by agent (pilco's trials are not fixed in size)"""
for _name, _steps in EPOCH_STEPS.items():
    register_agent(replace(AGENTS[_name], epoch_steps=_steps))

MEMORY = {**dict.fromkeys(("ddpg", "ddpg_her", "td3_her", "sac_her", "tqc_her", "her_bc", "ddpgfd", "rlpd"),
                          offpolicy_config.memory_bytes),
          "mpc_value": memory.mpc_value, "ppo": memory.ppo, "dapg": memory.dapg, "bc": memory.bc,
          "pilco": memory.pilco,
          **dict.fromkeys(("mpc_mlp", "mpc_ensemble", "mpc_oracle"), memory.mpc)}
"""what each agent holds once built and full, checked before a run starts"""
for _name, _memory in MEMORY.items():
    register_agent(replace(AGENTS[_name], memory=_memory))

RULE_OF = {**PLAIN_RULES, "ddpgfd": DDPGfDAgent.rule_name, "rlpd": RLPDAgent.rule_name}
"""the learning rule of each off-policy agent (her_bc's and mpc_value's is their `rule` setting)"""
for _name, _rule in RULE_OF.items():
    register_agent(replace(AGENTS[_name], check=partial(check_reads, _rule)))
for _name in ("her_bc", "mpc_value"):
    register_agent(replace(AGENTS[_name], check=lambda cfg, task: check_reads(cfg.rule, cfg, task)))

MOVABLE = ("ddpg", "ddpg_her", "td3_her", "sac_her", "tqc_her", "her_bc", "ddpgfd", "rlpd", "ppo", "bc", "dapg",
           "mpc_mlp", "mpc_ensemble", "mpc_value")
"""agents whose networks (and learned world models) move to a device; mpc_oracle and pilco stay on the CPU"""
STARTS_FROM_RUN = ("ddpg", "ddpg_her", "td3_her", "sac_her", "tqc_her", "her_bc", "ddpgfd", "rlpd", "mpc_value", "ppo")
"""agents that take --init-from (the off-policy family from a bc run, ppo from a bc or ppo run)"""
for _name in AGENTS:
    register_agent(replace(AGENTS[_name], movable=_name in MOVABLE, starts_from_run=_name in STARTS_FROM_RUN))

SETTINGS = Path(__file__).parent / "settings"
"""Tuned settings per agent and task, one TOML file per agent (testbed/settings.py)."""
for _name, _spec in list(AGENTS.items()):
    if (SETTINGS / f"{_name}.toml").exists():
        register_agent(replace(_spec, settings_file=SETTINGS / f"{_name}.toml"))
