"""ibrl=true after --init-from: the agent acts and bootstraps with the better of the start policy's and the
actor's actions, as its critics value them (IBRL, Hu et al. 2023)."""

import numpy as np
import torch

from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from testbed.tasks import TASKS

REACH = TASKS["FetchReach"]


def _fine_tuned(rule: str, ibrl: bool) -> OffPolicyAgent:
    """An agent started from a 'bc run' that is a copy of its own actor, whose actor (and target actor) then
    moves away."""
    torch.manual_seed(0)
    agent = OffPolicyAgent(REACH, OffPolicyConfig(ibrl=ibrl), rule)
    state = {"policy": {f"net.{k}": v.clone() for k, v in agent.nets.actor.net.state_dict().items()},
             "obs_norm": agent.obs_norm.state_dict(), "goal_norm": agent.goal_norm.state_dict()}
    agent.init_policy("bc", state)
    with torch.no_grad():
        for p in agent.nets.actor.parameters():
            p.add_(torch.randn_like(p) * 0.5)
        agent.targets.actor.load_state_dict(agent.nets.actor.state_dict())
    return agent


def test_ibrl_acts_with_the_action_the_critics_value_more():
    agent = _fine_tuned("td3", ibrl=True)
    x = torch.randn(512, REACH.obs_dim + REACH.goal_dim)
    with torch.no_grad():
        mine, start = agent.nets.actor(x), agent.start.actor(x)
        chosen = agent._ibrl_choice(x, mine, explore=True)
        q_mine, q_start = (agent.nets.critic(x, a).min(0).values for a in (mine, start))
    from_start = (chosen == start).all(-1)
    assert torch.equal(from_start, q_start > q_mine)
    assert torch.equal(chosen[~from_start], mine[~from_start])
    assert 0 < agent.start_taken < 512 and agent.start_seen == 512  # both policies win somewhere


def test_ibrl_bootstraps_from_the_better_policy_and_only_with_the_setting():
    x2 = torch.randn(256, REACH.obs_dim + REACH.goal_dim)
    r = torch.full((256,), -1.0)
    with_ibrl, without = _fine_tuned("ddpg", ibrl=True), _fine_tuned("ddpg", ibrl=False)
    assert without.start is None  # no frozen copy without ibrl or an anchor
    y, y_plain = with_ibrl.td_target(x2, r, 0.98), without.td_target(x2, r, 0.98)
    with torch.no_grad():
        q_start = with_ibrl.targets.critic(x2, with_ibrl.start.actor(x2))[0]
    expected = (r + 0.98 * torch.maximum(without.targets.critic(x2, without.targets.actor(x2))[0], q_start))
    torch.testing.assert_close(y, expected.clamp(*with_ibrl.target_range))
    assert (y >= y_plain).all() and (y > y_plain).any()
    a = with_ibrl.act({"observation": np.zeros((4, REACH.obs_dim)), "desired_goal": np.zeros((4, REACH.goal_dim))},
                      explore=False)
    assert a.shape == (4, REACH.act_dim) and with_ibrl.start_seen == 0  # tests do not count


def test_ibrl_with_sac_picks_by_plain_values_and_adds_the_bonus_only_to_the_actor():
    """SAC's target is the soft value q2 - alpha log pi; the deterministic start earns no entropy bonus, so the
    choice compares the critics' plain values and a row taken from the start bootstraps its plain value."""
    agent = _fine_tuned("sac", ibrl=True)
    x2 = torch.randn(256, REACH.obs_dim + REACH.goal_dim)
    r = torch.full((256,), -1.0)
    torch.manual_seed(1)
    y = agent.td_target(x2, r, 0.98)
    torch.manual_seed(1)
    with torch.no_grad():
        q2, bonus = agent.rule.next_value(agent.nets, agent.targets, x2, agent.cfg)
        q_start = agent.targets.critic(x2, agent.start.actor(x2, deterministic=True)[0]).min(0).values
    take = q_start > q2
    assert 0 < int(take.sum()) < 256  # both policies win somewhere
    expected = r + 0.98 * torch.where(take, q_start, q2 + bonus)
    torch.testing.assert_close(y, expected.clamp(*agent.target_range))
    soft_vs_plain = (r + 0.98 * torch.maximum(q2 + bonus, q_start)).clamp(*agent.target_range)
    assert not torch.allclose(y, soft_vs_plain)  # the old rule (soft value against plain) differs here
