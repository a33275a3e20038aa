"""Off-policy learners from parts: one update (agents/offpolicy.py) that the recipes (her_bc, ddpgfd, rlpd) feed
through its hooks; no learner imports another; ddpgfd's numbers pinned, and every setting it takes changes them."""

from __future__ import annotations

import ast
import copy
import dataclasses
import importlib
import pkgutil
from pathlib import Path

import numpy as np
import pytest
import torch

import agents
import agents.ddpgfd as fd
from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from testbed.config import build
from testbed.errors import UserError
from testbed.tasks import TASKS
from testbed.types import Episodes

REACH = TASKS["FetchReach"]
MODULES = {m.name: importlib.import_module(f"agents.{m.name}") for m in pkgutil.iter_modules(agents.__path__)}
BASES = {"offpolicy"}
"""learner modules the recipes are built on rather than beside: offpolicy holds the one update they feed"""


def _learner_modules() -> set[str]:
    """agents/ modules that define a learner: a class of their own that acts and learns."""
    return {name for name, mod in MODULES.items()
            if any(isinstance(c, type) and c.__module__ == mod.__name__ and callable(getattr(c, "learn", None))
                   and callable(getattr(c, "act", None)) for c in vars(mod).values())}


def _agents_imports(name: str) -> set[str]:
    """The agents/ modules that module `name` imports (any form: import agents.x, from agents.x import, from
    agents import x)."""
    tree = ast.parse(Path(MODULES[name].__file__).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("agents.")}
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module.startswith("agents."):
                found.add(node.module.split(".")[1])
            elif node.module == "agents":
                found |= {a.name for a in node.names}
    return found - {name}


def test_no_recipe_overrides_the_update():
    """Every subclass of OffPolicyAgent learns through the shared update_on, changing only its parts."""
    recipes = {c for mod in MODULES.values() for c in vars(mod).values()
               if isinstance(c, type) and issubclass(c, OffPolicyAgent) and c is not OffPolicyAgent}
    assert {"HerBCAgent", "DDPGfDAgent", "RLPDAgent"} <= {c.__name__ for c in recipes}
    for cls in recipes:
        for method in ("update", "update_on"):
            assert method not in vars(cls), f"{cls.__name__} overrides {method}"


def test_no_learner_imports_another_learner():
    learners = _learner_modules()
    assert {"ppo", "dapg", "bc", "her_bc", "ddpgfd", "rlpd", "offpolicy", "pilco"} <= learners
    assert {"nets", "rules", "samples", "onpolicy", "memory"}.isdisjoint(learners)
    for name in sorted(learners):
        siblings = (_agents_imports(name) & learners) - BASES
        assert not siblings, f"agents/{name}.py imports the learner module(s) {', '.join(sorted(siblings))}"


# ---- ddpgfd --------------------------------------------------------------------------------------------


def _episodes(b: int, rng: np.random.Generator) -> Episodes:
    t = REACH.horizon
    return Episodes(obs=rng.normal(size=(b, t + 1, REACH.obs_dim)).astype(np.float32),
                    achieved=rng.normal(0, 0.05, (b, t + 1, REACH.goal_dim)).astype(np.float32),
                    desired=rng.normal(0, 0.05, (b, t, REACH.goal_dim)).astype(np.float32),
                    actions=rng.uniform(-1, 1, (b, t, REACH.act_dim)).astype(np.float32),
                    rewards=np.zeros((b, t), np.float32), success=np.zeros((b, t), np.float32), seeds=np.arange(b))


def _ddpgfd(monkeypatch, **overrides) -> tuple[fd.DDPGfDAgent, list[dict[str, float]]]:
    """A small ddpgfd on FetchReach with 2 random demo episodes: 4 pretraining updates, 2 episodes of its own,
    4 more updates. -> the agent, the losses of the last 4."""
    rng = np.random.default_rng(0)
    demos, own = _episodes(2, rng), _episodes(2, rng)
    monkeypatch.setattr(fd, "load_demos", lambda task, dataset_id: demos)
    torch.manual_seed(0)
    cfg = fd.DDPGfDConfig(**{"demos": "x", "batch_size": 16, "hidden": 16, "layers": 2, "pretrain_steps": 4,
                             "n_batches": 2, **overrides})
    agent = fd.DDPGfDAgent(REACH, cfg, seed=0)
    agent.pretrain()
    agent.observe(own)
    return agent, [agent.update() for _ in range(4)]


def _params(agent: OffPolicyAgent) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in agent.nets.parameters()])


# what ddpgfd's update gave as a method of its own (before it fed the shared update): reproduced bit for bit
PINNED_LOSSES = [(5.195127010345459, -0.133531391620636, 0.375, 0.141278475522995),
                 (0.8793752193450928, -0.12114152312278748, 0.4375, 0.12460806220769882),
                 (0.7503563761711121, -0.11280526220798492, 0.4375, 0.1211458146572113),
                 (0.6609854102134705, -0.0943545326590538, 0.4375, 0.12038477510213852)]
PINNED_LEAVES = {"sum": 254.08740829023458,
                 "head": [1.4770271952825351, 1.0, 1.567880124556017, 1.0, 1.4162287181215656],
                 "own": [0.9682175159983252, 0.048499618324470736, 1.5989466382410986, 1.5989466382410986,
                         0.9179236196278916]}


def test_ddpgfd_update_is_pinned(monkeypatch):
    """Losses, priorities, weights and the random stream after 8 updates: the numbers recorded above."""
    agent, losses = _ddpgfd(monkeypatch)
    got = [(x["critic_loss"], x["q_mean"], x["demo_fraction"], x["actor_loss"]) for x in losses]
    np.testing.assert_allclose(got, PINNED_LOSSES, rtol=1e-5)
    leaves = agent.tree.get(np.arange(agent.n_demo + agent.replay.n_transitions))
    assert leaves.sum() == pytest.approx(PINNED_LEAVES["sum"], rel=1e-6)
    np.testing.assert_allclose(leaves[:5], PINNED_LEAVES["head"], rtol=1e-5)
    np.testing.assert_allclose(leaves[100:105], PINNED_LEAVES["own"], rtol=1e-5)
    assert agent.max_priority == pytest.approx(1.5989466382410986, rel=1e-6)
    actor = torch.cat([p.detach().flatten() for p in agent.nets.actor.parameters()]).double().sum()
    critic = torch.cat([p.detach().flatten() for p in agent.nets.critic.parameters()]).double().sum()
    assert float(actor) == pytest.approx(-2.859458201099187, rel=1e-5)
    assert float(critic) == pytest.approx(0.2140476756321732, rel=1e-5)
    assert int(agent.rng.integers(1 << 30)) == 1027792123  # the same draws, in the same order


def test_ddpgfd_update_follows_its_formulas(monkeypatch):
    """One more update, checked against the paper's formulas computed here from copies of the networks:
    critic loss mean(w (td1^2 + n_step_weight td_n^2)), new priorities (td1^2 + lambda |dQ/da|^2 + eps
    (+ eps_demo))^alpha."""
    agent, _ = _ddpgfd(monkeypatch)
    cfg = agent.cfg
    seen = {}
    sample_batch, after_update = agent.sample_batch, agent.after_update

    def sample():
        seen["sample"] = sample_batch()
        return seen["sample"]

    def after(done):
        seen["done"] = done
        return after_update(done)

    agent.sample_batch, agent.after_update = sample, after
    nets, targets = copy.deepcopy(agent.nets), copy.deepcopy(agent.targets)
    losses = agent.update()
    s, done = seen["sample"], seen["done"]
    (term,) = s.more
    x, x2, a, r = agent.tensors(s.batch)

    def target(x_next: torch.Tensor, reward: torch.Tensor, discount: torch.Tensor | float) -> torch.Tensor:
        q_next = targets.critic(x_next, targets.actor(x_next))[0]
        return (reward + discount * q_next).clamp(*agent.target_range)

    with torch.no_grad():
        q = nets.critic(x, a)[0]
        td1 = q - target(x2, r, agent.gamma)
        td_n = q - target(agent._inputs(term.next_obs, s.batch.goal), torch.from_numpy(term.reward),
                          torch.from_numpy(term.discount))
        w = torch.from_numpy(s.weights)
    assert term.weight == cfg.n_step_weight and s.weights.min() > 0 and s.weights.max() <= 1
    torch.testing.assert_close(done.td, td1)
    loss = (w * (td1**2 + cfg.n_step_weight * td_n**2)).mean()
    assert losses["critic_loss"] == pytest.approx(float(loss), rel=1e-5)
    pi = nets.actor(x).detach().requires_grad_(True)  # the actor before its step, the critic after its own
    grad = torch.autograd.grad(agent.nets.critic(x, pi)[0].sum(), pi)[0]
    torch.testing.assert_close(done.action_grad, grad)
    demo = s.slots < agent.n_demo
    p = (td1**2 + cfg.lambda_grad * (grad**2).sum(-1) + cfg.eps).double().numpy()
    want = (p + cfg.eps_demo * demo) ** cfg.alpha
    slots, counts = np.unique(s.slots, return_counts=True)
    once = np.isin(s.slots, slots[counts == 1])  # a slot drawn twice keeps one of its two new priorities
    np.testing.assert_allclose(agent.tree.get(s.slots[once]), want[once], rtol=1e-5)
    assert losses["demo_fraction"] == demo.mean()


@pytest.mark.parametrize("setting", [{"same_params": True}, {"weight_decay": 0.0}, {"critic_layernorm": True},
                                     {"norm_goals": "her"}, {"polyak_every": 1}, {"n_step": 1},
                                     {"n_step_weight": 0.0}, {"lambda_grad": 0.0}, {"eps_demo": 0.0},
                                     {"critic_warmup": 1}, {"her": "none"}, {"clip_target": False}])
def test_every_setting_ddpgfd_takes_changes_its_numbers(monkeypatch, setting):
    """Same seed, same data: an accepted setting that were ignored would leave the networks as they are."""
    base, _ = _ddpgfd(monkeypatch)
    other, _ = _ddpgfd(monkeypatch, **setting)
    a, b = _params(base), _params(other)
    assert a.shape != b.shape or not torch.equal(a, b), setting


def test_ddpgfd_anchor_and_ibrl_act_after_a_start_policy(monkeypatch):
    """anchor pulls the actor towards the start policy and ibrl bootstraps from it, in ddpgfd as everywhere."""
    results = []
    for setting in ({}, {"anchor": 10.0}, {"ibrl": True}):
        rng = np.random.default_rng(0)
        demos, own = _episodes(2, rng), _episodes(2, rng)
        monkeypatch.setattr(fd, "load_demos", lambda task, dataset_id, demos=demos: demos)
        torch.manual_seed(0)
        agent = fd.DDPGfDAgent(REACH, fd.DDPGfDConfig(demos="x", batch_size=16, hidden=16, layers=2, **setting))
        start = copy.deepcopy(agent.nets).requires_grad_(False)
        with torch.no_grad():
            for p in start.actor.parameters():
                p.add_(0.5)
        agent.start = start  # as --init-from leaves it
        agent.observe(own)
        for _ in range(3):
            agent.update()
        results.append(_params(agent))
    assert not torch.equal(results[0], results[1]) and not torch.equal(results[0], results[2])


@pytest.mark.parametrize("setting, needle", [({"replay_priority": "energy"}, "replay_priority must be one of uniform"),
                                             ({"workers": 2}, "workers must be 1"),
                                             ({"demos": ""}, "needs a dataset")])
def test_ddpgfd_refuses_what_it_cannot_honour_in_one_line(setting, needle):
    with pytest.raises(UserError) as e:
        build(fd.DDPGfDConfig, {"demos": "x", **setting}, "agent ddpgfd")
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("setting", [{"n_critics": 2}, {"min_over": 1}])
def test_ddpgfd_refuses_critic_ensembles(monkeypatch, setting):
    """DDPG's one critic: an ensemble setting is refused when the agent is built, before any data is read."""
    monkeypatch.setattr(fd, "load_demos", lambda task, dataset_id: pytest.fail("read the demos"))
    with pytest.raises(UserError, match="td3_her and sac_her"):
        fd.DDPGfDAgent(REACH, fd.DDPGfDConfig(demos="x", **setting))


def test_weight_decay_is_a_setting_of_the_shared_optimisers():
    plain = OffPolicyAgent(REACH, OffPolicyConfig(), "ddpg")
    decayed = OffPolicyAgent(REACH, OffPolicyConfig(weight_decay=0.1), "td3")
    assert [g["weight_decay"] for g in plain.actor_opt.param_groups + plain.critic_opt.param_groups] == [0.0, 0.0]
    assert [g["weight_decay"] for g in decayed.actor_opt.param_groups + decayed.critic_opt.param_groups] == [0.1, 0.1]
    assert fd.DDPGfDConfig(demos="x").weight_decay == 1e-5


@pytest.mark.parametrize("agent", ["ddpg", "ddpg_her", "td3_her", "sac_her", "her_bc", "ddpgfd", "rlpd", "mpc_value"])
def test_a_setting_only_another_rule_reads_is_refused_not_ignored(agent, tmp_path):
    """Every off-policy agent takes all the family's fields; those its rule never reads (TD3's smoothing on
    DDPG, exploration noise on SAC, ...) are refused when set, the rest accepted."""
    from agents.rules import RULE_FIELDS, RULES
    from testbed.loop import resolve
    from testbed.registry import AGENTS
    from testbed.types import Budget

    spec = AGENTS[agent]
    needs = ["demos=x"] if spec.takes_demos else []
    rule = resolve("FetchReach", agent, 0, needs, Budget(epochs=1), tmp_path).agent_cfg
    name = getattr(rule, "rule", None) or agents.RULE_OF[agent]
    defaults = {f.name: f.default for f in dataclasses.fields(spec.config_cls)}
    for field in sorted(RULE_FIELDS):
        other = defaults[field] * 2 + 0.05 if isinstance(defaults[field], float) else \
            (not defaults[field]) if isinstance(defaults[field], bool) else defaults[field] + 1
        given = [*needs, f"{field}={str(other).lower()}"]
        if field in RULES[name].reads:
            resolve("FetchReach", agent, 0, given, Budget(epochs=1), tmp_path)
        else:
            with pytest.raises(UserError, match=f"{field}=.*{name} does not read it"):
                resolve("FetchReach", agent, 0, given, Budget(epochs=1), tmp_path)


@pytest.mark.parametrize("name", ["her_bc", "ddpgfd", "rlpd"])
def test_every_recipe_hands_the_floor_of_its_own_and_demo_rows_to_the_update(monkeypatch, name):
    """conservative_floor in a recipe that draws its own batch: each row's floor is its stored episode's
    return towards its goal (rows whose goal the episode reaches by the end earn more than -1/(1-gamma)), one
    per row, and the update logs what the floor lifted; without the setting no floor is drawn."""
    import agents.her_bc as hb
    import agents.rlpd as rp

    module, config, agent_cls = {"her_bc": (hb, hb.HerBCConfig, hb.HerBCAgent),
                                 "ddpgfd": (fd, fd.DDPGfDConfig, fd.DDPGfDAgent),
                                 "rlpd": (rp, rp.RLPDConfig, rp.RLPDAgent)}[name]
    rng = np.random.default_rng(0)
    demos, own = _episodes(2, rng), _episodes(2, rng)
    for tag, episodes in ((100, demos), (0, own)):  # obs[..., 0] says the step, obs[..., 1] which episode
        episodes.obs[:, :, 0] = np.arange(REACH.horizon + 1)
        episodes.obs[:, :, 1] = tag + np.arange(2)[:, None]
    monkeypatch.setattr(module, "load_demos", lambda task, dataset_id: demos)
    for floor in (False, True):
        torch.manual_seed(0)
        cfg = config(demos="x", batch_size=16, hidden=16, layers=2, conservative=1.0, conservative_floor=floor,
                     **({"demo_batch_size": 16} if name == "her_bc" else {}))
        agent = agent_cls(REACH, cfg, seed=0)
        agent.observe(own)
        s = agent.sample_batch()
        losses = agent.update()
        assert ("conservative_floored" in losses) == floor and (s.floor is not None) == floor
    t, which = s.batch.obs[:, 0].astype(int), s.batch.obs[:, 1].astype(int)
    assert s.floor.shape == t.shape and {0, 100} <= set(which // 100 * 100)  # own rows and demo rows
    for i in range(t.size):  # each row's floor is the return of its own stored episode, from its own step
        store = agent.demos if which[i] >= 100 else agent.replay
        want = store.returns(which[i:i + 1] % 100, t[i:i + 1], s.batch.goal[i:i + 1], agent.gamma, REACH.reward)
        assert s.floor[i] == pytest.approx(want[0], abs=1e-5)
