"""Issue 9's options of the off-policy agents: worker emulation, baselines' deviations, REDQ critics, SAC targets."""

import numpy as np
import pytest
import torch

from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig
from agents.rules import target_min
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.replay import EpisodeReplay, HerConfig, WorkerReplays
from testbed.tasks import TASKS
from testbed.types import Budget, Episodes

REACH = TASKS["FetchReach"]


def _episodes(task, b, rng, tag=0.0):
    t = task.horizon
    obs = rng.normal(size=(b, t + 1, task.obs_dim)).astype(np.float32)
    obs[..., 0] = tag  # says which worker stored it
    return Episodes(obs=obs, achieved=rng.normal(0, 0.05, (b, t + 1, task.goal_dim)).astype(np.float32),
                    desired=rng.normal(0, 0.05, (b, t, task.goal_dim)).astype(np.float32),
                    actions=rng.uniform(-1, 1, (b, t, task.act_dim)).astype(np.float32),
                    rewards=np.zeros((b, t), np.float32), success=np.zeros((b, t), np.float32), seeds=np.arange(b))


def test_future_goals_are_uniform_over_the_later_steps():
    """HER future: for a transition at step t the goal is the achieved goal of a step uniform over [t+1, T]
    (a chi-square test at the 0.1% level, for several t)."""
    rng = np.random.default_rng(0)
    replay = EpisodeReplay(1000, REACH.horizon, REACH.obs_dim, REACH.goal_dim, REACH.act_dim)
    ep = _episodes(REACH, 1, rng)
    ep.achieved[0, :, 0] = np.arange(REACH.horizon + 1)
    replay.add(ep)
    horizon = REACH.horizon
    for t in (0, 17, 40, 48):
        n = 20_000
        b = replay.gather(np.zeros(n, np.int64), np.full(n, t), HerConfig("future", 1e9), REACH.reward, rng)
        steps = b.goal[:, 0].astype(int)
        counts = np.bincount(steps - (t + 1), minlength=horizon - t)
        assert steps.min() >= t + 1 and steps.max() <= horizon and len(counts) == horizon - t
        expected = n / (horizon - t)
        chi2 = ((counts - expected) ** 2 / expected).sum()
        k = horizon - t - 1  # degrees of freedom; the 99.9% quantile by Wilson-Hilferty (z = 3.09)
        quantile = k * (1 - 2 / (9 * k) + 3.09 * np.sqrt(2 / (9 * k))) ** 3
        assert chi2 < quantile, (t, chi2, quantile)


def test_worker_replays_draw_equally_from_every_worker():
    rng = np.random.default_rng(1)
    replays = WorkerReplays(4, 10_000, REACH.horizon, REACH.obs_dim, REACH.goal_dim, REACH.act_dim)
    for w in range(4):
        replays.add(_episodes(REACH, 2 + w, rng, tag=w), w)  # unequal fills: strata, not a pooled draw
    b = replays.sample(4 * 256, HerConfig(), REACH.reward, rng)
    np.testing.assert_array_equal(np.bincount(b.obs[:, 0].astype(int)), [256] * 4)
    with pytest.raises(ValueError, match="split evenly"):
        replays.sample(1001, HerConfig(), REACH.reward, rng)
    other = WorkerReplays(4, 10_000, REACH.horizon, REACH.obs_dim, REACH.goal_dim, REACH.act_dim)
    other.load_state_dict(replays.state_dict())
    assert [p.size for p in other.parts] == [2, 3, 4, 5]


def test_emulated_workers_collect_a_rollout_each_per_cycle_and_batch_256_each():
    agent = OffPolicyAgent(REACH, OffPolicyConfig(workers=3, n_cycles=2, n_batches=1, batch_size=8), "ddpg")
    seen = []
    sample = agent.replay.sample
    agent.replay.sample = lambda n, *a: seen.append(n) or sample(n, *a)
    with Collector(REACH, 2, 0, seed=0) as c:
        stats = next(agent.learn(c, Budget(epochs=1)))
    assert stats.env_steps == 2 * 3 * 2 * REACH.horizon  # cycles x workers x envs x T
    assert [p.n_episodes for p in agent.replay.parts] == [4, 4, 4] and seen == [24, 24]


def test_xavier_init_zeroes_biases():
    agent = OffPolicyAgent(REACH, OffPolicyConfig(init="xavier"), "ddpg")
    linears = [m for m in agent.nets.modules() if isinstance(m, torch.nn.Linear)]
    assert linears and all(float(m.bias.detach().abs().max()) == 0.0 for m in linears)
    fan = linears[1].weight.shape
    bound = float(np.sqrt(6.0 / sum(fan)))
    assert float(linears[1].weight.detach().abs().max()) <= bound


def _actor_after_one_update(same_params: bool, lr_critic: float) -> torch.Tensor:
    torch.manual_seed(0)
    agent = OffPolicyAgent(REACH, OffPolicyConfig(same_params=same_params, lr_critic=lr_critic, batch_size=64), "ddpg",
                           seed=0)
    agent.observe(_episodes(REACH, 4, np.random.default_rng(2)))
    agent.update()
    return torch.cat([p.detach().flatten() for p in agent.nets.actor.parameters()])


def test_same_params_takes_the_actor_gradient_before_the_critic_step():
    """With same_params the actor's step does not see the critic's step: it is the same whatever lr_critic."""
    assert torch.equal(_actor_after_one_update(True, 1e-3), _actor_after_one_update(True, 1.0))
    assert not torch.equal(_actor_after_one_update(False, 1e-3), _actor_after_one_update(False, 1.0))


def test_her_normaliser_sees_relabelled_goals():
    rng = np.random.default_rng(3)
    ep = _episodes(REACH, 2, rng)
    ep.achieved[...] += 10.0  # achieved goals far from desired ones
    stored = OffPolicyAgent(REACH, OffPolicyConfig(), "ddpg")
    her = OffPolicyAgent(REACH, OffPolicyConfig(norm_goals="her"), "ddpg")
    stored.observe(ep), her.observe(ep)
    # stored: half desired, half achieved (mean ~5); her: 80% relabelled to achieved goals (mean ~8)
    assert 4.0 < stored.goal_norm.mean[0] < 6.0 and 7.0 < her.goal_norm.mean[0] < 9.0


def test_redq_target_takes_the_min_of_a_random_pair():
    q = torch.tensor([[0.0, 5.0], [1.0, 6.0], [2.0, 7.0], [3.0, 8.0], [4.0, 9.0]])  # (n=5, B=2)

    class Cfg:
        min_over = 2

    mins = {tuple(target_min(q, Cfg).tolist()) for _ in range(200)}
    assert mins <= {(float(i), float(i) + 5) for i in range(4)} and len(mins) > 1  # never member 4, varies
    Cfg.min_over = 0
    assert target_min(q, Cfg).tolist() == [0.0, 5.0]


def test_ensembles_build_for_td3_and_sac_but_not_ddpg():
    for rule in ("td3", "sac"):
        agent = OffPolicyAgent(REACH, OffPolicyConfig(n_critics=5, min_over=2, critic_layernorm=True), rule)
        assert len(agent.nets.critic.qs) == 5
        assert any(isinstance(m, torch.nn.LayerNorm) for m in agent.nets.critic.modules())
    with pytest.raises(UserError, match="ensembles are for td3_her and sac_her"):
        OffPolicyAgent(REACH, OffPolicyConfig(n_critics=3), "ddpg")


def test_sac_soft_targets_are_not_clipped_at_zero():
    """The entropy bonus lifts a soft value above the sparse reward's 0: SAC's targets stay unclipped."""
    sac = OffPolicyAgent(REACH, OffPolicyConfig(init_alpha=10.0), "sac")
    ddpg = OffPolicyAgent(REACH, OffPolicyConfig(), "ddpg")
    assert sac.target_range == (-np.inf, np.inf)
    np.testing.assert_allclose(ddpg.target_range, (-50.0, 0.0))
    x2 = torch.zeros(256, REACH.obs_dim + REACH.goal_dim)
    y = sac.td_target(x2, torch.zeros(256), sac.gamma)
    assert float(y.mean()) > 0.0  # alpha 10 x entropy of a wide 4-d Gaussian policy


def test_quantile_huber_atoms_fitted_to_samples_land_on_their_quantiles():
    """Free atoms fitted by the quantile Huber loss to draws of N(0, 10^2) settle at its quantile midpoints (the
    Huber's kappa of 1 is small beside a spread of 10), in order: the loss TQC's critics learn by. With the
    asymmetric weight dropped or the taus reversed, the atoms would sit at the median or in reverse order."""
    from statistics import NormalDist

    from agents.rules import quantile_huber

    gen = torch.Generator().manual_seed(0)
    y = 10.0 * torch.randn(1, 4000, generator=gen)  # (N=1, K) target atoms
    atoms = torch.zeros(1, 1, 9, requires_grad=True)  # (n=1, N=1, M=9)
    opt = torch.optim.Adam([atoms], lr=0.1)
    for _ in range(3000):
        opt.zero_grad()
        quantile_huber(atoms, y).sum().backward()
        opt.step()
    got = atoms.detach().flatten()
    # the draws' quantiles, within 5% (the Huber part pulls the tail atoms a little towards the centre)
    np.testing.assert_allclose(got, torch.quantile(y, (torch.arange(9) + 0.5) / 9), rtol=0.05, atol=0.2)
    want = [10.0 * NormalDist().inv_cdf((m + 0.5) / 9) for m in range(9)]  # and, within their noise, N(0, 10^2)'s
    np.testing.assert_allclose(got, want, atol=1.0)


def test_tqc_targets_pool_the_critics_atoms_and_drop_the_top_ones():
    tqc = OffPolicyAgent(REACH, OffPolicyConfig(quantiles=10, drop_quantiles=3, init_alpha=1e-9), "tqc")
    assert len(tqc.nets.critic.qs) == 2
    x2 = torch.randn(64, REACH.obs_dim + REACH.goal_dim)
    kept, bonus = tqc.rule.next_value(tqc.nets, tqc.targets, x2, tqc.cfg)
    assert kept.shape == (64, 2 * 10 - 2 * 3) and bonus.shape == (64, 1)
    with torch.no_grad():
        a2, _ = tqc.nets.actor(x2)
    pooled = tqc.targets.critic.atoms(x2, a2).permute(1, 0, 2).reshape(64, -1)  # (B, 50); a2 is drawn afresh:
    assert (kept[:, -1] <= pooled.max(-1).values).all()  # compare only what does not depend on the draw
    assert torch.equal(kept, kept.sort(-1).values)
    y = tqc.td_target(x2, torch.zeros(64), tqc.gamma)  # the reward and discount reach every atom
    assert y.shape == (64, 14)
    for bad, said in (("drop_quantiles=10", "would drop every one"), ("min_over=2", "tqc drops"),
                      ("ibrl=true", "ibrl: tqc")):
        field, value = bad.split("=")
        with pytest.raises(UserError, match=said):
            OffPolicyAgent(REACH, OffPolicyConfig(quantiles=10, **{field: eval(value.title())}), "tqc")
    with pytest.raises(UserError, match="quantiles=5: td3 does not read it"):
        from agents.rules import check_reads

        check_reads("td3", OffPolicyConfig(quantiles=5))


def test_bf16_precision_runs_the_updates_products_in_bfloat16_and_keeps_the_weights_fp32():
    seen = []
    agent = OffPolicyAgent(REACH, OffPolicyConfig(precision="bf16", batch_size=64), "td3")
    agent.nets.critic.qs[0][0].register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    with Collector(REACH, 2, 0, seed=0) as c:
        agent.observe(c.rollout(lambda o: np.random.uniform(-1, 1, (2, 4)).astype(np.float32)))
    before = [p.detach().clone() for p in agent.nets.critic.parameters()]
    losses = agent.update()
    assert seen and set(seen) == {torch.bfloat16} and np.isfinite(losses["critic_loss"])
    assert all(p.dtype == torch.float32 for p in agent.nets.parameters())
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.nets.critic.parameters()))  # it learnt
    acted = []
    agent.nets.actor.net[0].register_forward_hook(lambda m, i, o: acted.append(o.dtype))
    agent.act({"observation": np.zeros((2, REACH.obs_dim), np.float32),
               "desired_goal": np.zeros((2, REACH.goal_dim), np.float32)}, explore=False)
    assert acted == [torch.float32]  # acting (and the tests) stay fp32


def test_device_is_one_run_setting_checked_up_front(tmp_path):
    from pathlib import Path

    from testbed.loop import make_agent, resolve

    run = resolve("FetchReach", "ddpg_her", 0, ["device=cpu"], Budget(epochs=1), Path("unused"))
    agent = make_agent(run)
    assert agent.device == torch.device("cpu")
    agent.to_device("cpu")  # the path a GPU takes, on the CPU: networks and batches follow self.device
    agent.observe(_episodes(REACH, 2, np.random.default_rng(4)))
    assert "critic_loss" in agent.update()
    assert resolve("FetchReach", "ddpg_her", 0, [], Budget(epochs=1), Path("unused")).train_cfg.device == "auto"
    with pytest.raises(UserError, match="device must be one of auto, cpu, cuda"):
        resolve("FetchReach", "ddpg_her", 0, ["device=tpu"], Budget(epochs=1), Path("unused"))
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="no CUDA device"):
            resolve("FetchReach", "ddpg_her", 0, ["device=cuda"], Budget(epochs=1), Path("unused"))


@pytest.mark.parametrize("workers", [1, 2])
def test_n_step_targets_sum_the_relabelled_rewards_and_bootstrap_n_steps_later(workers):
    """reward = sum_k gamma^k r(achieved[t+1+k], goal) over min(n, T - t) steps, next_obs = obs[t + that],
    discount = gamma^that: checked row by row against the stored episode (obs[..., 0] holds the step)."""
    rng, n, gamma = np.random.default_rng(3), 3, 0.9
    dims = (REACH.horizon, REACH.obs_dim, REACH.goal_dim, REACH.act_dim)
    replay = EpisodeReplay(10_000, *dims) if workers == 1 else WorkerReplays(workers, 10_000, *dims)
    ep = _episodes(REACH, 1, rng)
    ep.obs[0, :, 0] = np.arange(REACH.horizon + 1)
    for w in range(workers):
        replay.add(ep, w) if workers > 1 else replay.add(ep)
    b, disc, floor = replay.sample_n_step(512, HerConfig("future", 4), REACH.reward, rng, n, gamma)
    assert floor is None  # drawn only when asked
    t = b.obs[:, 0].astype(int)
    steps = np.minimum(n, REACH.horizon - t)
    assert (t == REACH.horizon - 1).any() and (steps == n).any()  # cut at the horizon and not
    np.testing.assert_array_equal(b.next_obs[:, 0], t + steps)
    np.testing.assert_allclose(disc, gamma**steps, rtol=1e-6)
    for i in range(0, 512, 37):
        r = [REACH.reward(ep.achieved[0, t[i] + 1 + k][None], b.goal[i][None])[0] for k in range(steps[i])]
        assert b.reward[i] == pytest.approx(sum(gamma**k * x for k, x in enumerate(r)), abs=1e-5)


def test_n_step_is_an_option_of_the_agent_and_her_bc_refuses_it():
    losses = []
    for n in (1, 3):  # same seed, same data: only the targets differ, so an ignored n_step shows as equal losses
        torch.manual_seed(0)
        agent = OffPolicyAgent(REACH, OffPolicyConfig(n_step=n, n_cycles=1, n_batches=2, batch_size=8), "td3", 0)
        with Collector(REACH, 2, 0, seed=0) as c:
            losses.append(next(agent.learn(c, Budget(epochs=1))).losses["critic_loss"])
    assert all(np.isfinite(losses)) and losses[0] != losses[1], losses
    with pytest.raises(ValueError, match="n_step"):
        OffPolicyConfig(n_step=0)
    from agents.her_bc import HerBCConfig
    with pytest.raises(ValueError, match="n_step must be 1"):
        HerBCConfig(demos="x", n_step=2)


def test_energy_priority_draws_episodes_in_which_the_object_moved():
    """EBP: an episode whose object is pushed along has energy; one at rest only the floor: drawn in proportion."""
    from testbed.replay import trajectory_energy

    task, rng = TASKS["FetchPush"], np.random.default_rng(5)
    still, pushed = _episodes(task, 1, rng), _episodes(task, 1, rng)
    still.achieved[:] = 0.4
    pushed.achieved[:] = 0.4
    pushed.achieved[0, 10:21, 0] += np.linspace(0, 0.1, 11)  # 10 cm in 10 steps: 0.25 m/s, then at rest
    pushed.achieved[0, 21:, 0] += 0.1
    energy = trajectory_energy(np.concatenate([still.achieved, pushed.achieved]))
    assert energy[0] == 0 and energy[1] == pytest.approx(0.5 * 0.25**2, rel=1e-3)  # rest -> 0.25 m/s, once
    lifted, jerked = _episodes(task, 1, rng), _episodes(task, 1, rng)
    lifted.achieved[:] = jerked.achieved[:] = 0.4
    lifted.achieved[0, 10:16, 2] += np.linspace(0, 0.05, 6)  # 1 cm a step for 5 steps (0.25 m/s), then held
    lifted.achieved[0, 16:, 2] += 0.05
    jerked.achieved[0, 10:, 2] += 0.1  # 10 cm in one step: its rise is clipped
    lift = trajectory_energy(np.concatenate([lifted.achieved, jerked.achieved]))
    assert lift[0] == pytest.approx(9.81 * 0.05 + 0.5 * 0.25**2, rel=1e-3)  # the potential term counts
    assert lift[1] == pytest.approx(0.5, rel=1e-6)  # one step's rise, clipped to 0.5
    replay = EpisodeReplay(10_000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim, "energy")
    replay.add(still)
    replay.add(pushed)
    drawn = replay.episodes(100_000, rng)
    expected = (energy[1] + replay.ENERGY_FLOOR) / (energy.sum() + 2 * replay.ENERGY_FLOOR)
    assert (drawn == 1).mean() == pytest.approx(expected, abs=0.01)
    other = EpisodeReplay(10_000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim, "energy")
    other.load_state_dict(replay.state_dict())
    np.testing.assert_array_equal(other.energy[:2], replay.energy[:2])
    with pytest.raises(ValueError, match="replay_priority"):
        OffPolicyConfig(replay_priority="td")


def test_self_imitation_clones_the_stored_actions_of_goals_reached_later():
    """The rows it clones are HER goals of later steps not yet reached at the row's step; on those, the actor
    moves to the stored actions, and without the term it does not. (Unfiltered: the Q-filter would ask a
    critic that these made-up episodes cannot teach; with it, only the rows it passes count.)"""
    rng = np.random.default_rng(6)
    ep = _episodes(REACH, 4, rng)
    ep.achieved[...] = np.linspace(0, 1, REACH.horizon + 1)[None, :, None]  # 2 cm a step per dim, 3.5 cm in all
    ep.achieved[:, :10] = 0.0  # ... except that the first 10 steps stay where they are
    ep.actions[...] = 0.5
    gaps = {}
    for weight in (0.0, 10.0):
        torch.manual_seed(0)
        agent = OffPolicyAgent(REACH, OffPolicyConfig(self_imitation=weight, self_imitation_filter=False,
                                                     action_l2=0.0, hidden=64, layers=2, batch_size=64), "ddpg")
        agent.observe(ep)
        b = agent.replay.sample(4096, agent.her, REACH.reward, np.random.default_rng(1))
        rows = agent.imitation_rows(b).numpy().astype(bool)
        t = np.rint(b.achieved[:, 0] / (1 / REACH.horizon)).astype(int)  # 0 for the first 10 steps
        reached = REACH.success(b.achieved, b.goal) == 1
        assert rows.mean() > 0.5 and not rows[reached].any() and not rows[~b.hindsight].any()
        assert not rows[(t == 0) & (b.goal[:, 0] == 0)].any()  # goals of the first 10 steps, met where they are
        for _ in range(300):
            agent.update()
        x = agent._inputs(b.obs[rows], b.goal[rows])  # the marked rows' states and hindsight goals
        with torch.no_grad():
            gaps[weight] = (agent.nets.actor(x) - 0.5).abs().mean().item()
    assert gaps[10.0] < 0.1 < gaps[0.0]
    ep.actions[...] = rng.uniform(-1, 1, ep.actions.shape)  # actions that differ, so the critic's verdicts do
    filtered = OffPolicyAgent(REACH, OffPolicyConfig(self_imitation=1.0, hidden=64, layers=2, batch_size=64), "ddpg")
    filtered.observe(ep)
    b = filtered.replay.sample(64, filtered.her, REACH.reward, np.random.default_rng(2))
    x, a = filtered._inputs(b.obs, b.goal), torch.from_numpy(b.action)
    rows = filtered.imitation_rows(b)
    with torch.no_grad():
        better = (filtered.nets.critic(x, a)[0] > filtered.nets.critic(x, filtered.nets.actor(x))[0]).float()
    _, logged = filtered.self_imitation(x, a, rows, torch.zeros(()))
    assert logged["si_kept"] == pytest.approx((rows * better).mean().item())  # kept: marked and rated higher
    assert 0 < logged["si_kept"] < logged["si_rows"]


def test_relabelling_settings_that_would_change_nothing_are_refused():
    from agents.rules import check_reads

    for cfg, message in [(OffPolicyConfig(her="none", self_imitation=1.0), "relabels none"),
                         (OffPolicyConfig(her="final", her_moved=0.5), "needs her=future"),
                         (OffPolicyConfig(her_k=0, her_next=0.5), "needs her=future"),
                         (OffPolicyConfig(her_next=1.0, her_moved=0.5), "her_moved picks nothing"),
                         (OffPolicyConfig(self_imitation_filter=False), "which is off"),
                         (OffPolicyConfig(conservative_updates=100), "conservative term, which is off")]:
        with pytest.raises(UserError, match=message):
            check_reads("ddpg", cfg)
    check_reads("ddpg", OffPolicyConfig(her_moved=0.5, self_imitation=1.0, self_imitation_filter=False))
    push = TASKS["FetchPush"]
    assert OffPolicyAgent(push, OffPolicyConfig(her_moved=0.5), "ddpg").her == HerConfig("future", 4.0, 0.5, 0.05)
    with pytest.raises(UserError, match="does not ask where the object is"):
        OffPolicyAgent(TASKS["HandManipulateBlockRotateZ"], OffPolicyConfig(her_moved=0.5), "ddpg")


def test_her_moved_on_a_rotation_task_is_refused_when_the_run_resolves(tmp_path):
    """The refusal comes from the run's check, which builds no agent, so a grid's dry run finds it; for the
    agents of a fixed rule and for her_bc, whose rule is a setting."""
    from testbed.loop import resolve
    from testbed.types import Budget

    demos = ["demos=fetch-push/scripted100-push-v0"]
    for agent, extra in (("td3_her", []), ("her_bc", demos)):
        with pytest.raises(UserError, match="does not ask where the object is"):
            resolve("HandManipulateBlockRotateZ", agent, 0, ["her_moved=0.5", *extra], Budget(env_steps=1000),
                    tmp_path / "run")
        resolve("FetchPush", agent, 0, ["her_moved=0.5", *extra], Budget(env_steps=1000), tmp_path / "run")


def test_the_conservative_gap_is_the_logsumexp_over_sampled_actions_less_the_stored_value():
    from agents import conservative

    push = TASKS["FetchPush"]
    agent = OffPolicyAgent(push, OffPolicyConfig(hidden=16, layers=1), "td3")
    x, a = torch.randn(5, push.obs_dim + push.goal_dim), torch.rand(5, 4) * 2 - 1
    q = agent.nets.critic(x, a)  # (2, 5)
    torch.manual_seed(3)
    gap, floored = conservative.conservative_gap(agent.rule, agent.nets, x, q, 2)
    assert floored == 0.0
    torch.manual_seed(3)
    uniform = torch.rand(2, 5, 4) * 2 - 1
    sampled = torch.stack([agent.nets.critic(x, agent.nets.actor(x)), *(agent.nets.critic(x, u) for u in uniform)])
    expected = torch.logsumexp(sampled, dim=0) - np.log(3) - q
    assert torch.allclose(gap, expected, atol=1e-5)
    # a floor under the actor's action only: half a unit above the first critic's value there on rows 0 and 2,
    # below it on the others; the uniform actions' values stay as they are
    floor = sampled[0, 0] + torch.tensor([0.5, -0.5, 0.5, -0.5, -0.5])
    torch.manual_seed(3)
    lifted, floored = conservative.conservative_gap(agent.rule, agent.nets, x, q, 2, floor)
    want = torch.logsumexp(torch.cat([torch.maximum(sampled[:1], floor), sampled[1:]]), 0) - np.log(3) - q
    assert floored == pytest.approx(0.4) and torch.allclose(lifted, want, atol=1e-5)
    assert not torch.allclose(lifted, expected, atol=1e-3)
    cfg = OffPolicyConfig(conservative=2.0, conservative_updates=100, critic_warmup=2, n_batches=10)
    # held through the warmup's 20 updates, then falling to 0 over 100
    assert [conservative.weight(cfg, u) for u in (0, 20, 70, 120, 500)] == [2.0, 2.0, 1.0, 0.0, 0.0]
    assert conservative.weight(OffPolicyConfig(conservative=2.0), 10**6) == 2.0


@pytest.mark.parametrize("rule", ["sac", "tqc"])
def test_the_conservative_term_runs_on_stochastic_and_distributional_critics_in_bf16(rule):
    agent = OffPolicyAgent(REACH, OffPolicyConfig(conservative=1.0, precision="bf16", batch_size=64), rule)
    with Collector(REACH, 2, 0, seed=0) as c:
        agent.observe(c.rollout(lambda o: np.random.uniform(-1, 1, (2, 4)).astype(np.float32)))
    losses = agent.update()
    assert np.isfinite(losses["conservative_gap"]) and np.isfinite(losses["critic_loss"])


def test_a_conservative_critic_rates_the_stored_actions_above_random_ones():
    """The same replay (one constant action) and updates with and without the term: with it, the critic's
    values at uniform random actions fall below its values at the stored action by more."""
    task = TASKS["FetchPush"]
    gaps = []
    for weight in (0.0, 5.0):
        torch.manual_seed(0)
        agent = OffPolicyAgent(task, OffPolicyConfig(conservative=weight, hidden=64, batch_size=128), "ddpg",
                               seed=0)
        with Collector(task, n_envs=2, n_workers=0, seed=0) as c:
            agent.observe(c.rollout(lambda o: np.full((2, 4), 0.5, np.float32)))
        for _ in range(50):
            losses = agent.update()
        x, _, a, _ = agent.tensors(agent.sample_batch().batch)
        with torch.no_grad():
            off = agent.nets.critic(x, torch.rand_like(a) * 2 - 1)[0].mean()
            gaps.append((agent.nets.critic(x, a)[0].mean() - off).item())
    assert "conservative_gap" in losses
    assert gaps[1] > gaps[0] + 0.5  # Q spans [-50, 0] here; without the term the gap stays near 0 (0.02)


@pytest.mark.parametrize("workers", [1, 2])
def test_returns_sum_the_relabelled_rewards_to_the_horizon_and_hold_the_last_one(workers):
    """returns = sum_{k=t}^{T-1} gamma^(k-t) r(achieved[k+1], goal) + gamma^(T-t) r(achieved[T], goal) / (1 - gamma),
    row by row against the stored episode (obs[..., 0] holds the step); in the critic's range [-1/(1-gamma), 0]."""
    rng, gamma, horizon = np.random.default_rng(4), 0.9, REACH.horizon
    dims = (horizon, REACH.obs_dim, REACH.goal_dim, REACH.act_dim)
    replay = EpisodeReplay(10_000, *dims) if workers == 1 else WorkerReplays(workers, 10_000, *dims)
    stored = []
    for w in range(workers):
        ep = _episodes(REACH, 2, rng)  # episodes of their own in every worker: obs[..., 1] says which
        ep.obs[:, :, 0] = np.arange(horizon + 1)
        ep.obs[:, :, 1] = len(stored) + np.arange(2)[:, None]
        stored += list(ep.achieved)
        replay.add(ep, w) if workers > 1 else replay.add(ep)
    b, ret = replay.sample_returns(512, HerConfig("future", 4), REACH.reward, rng, gamma)
    t, which = b.obs[:, 0].astype(int), b.obs[:, 1].astype(int)
    assert len(set(which)) == len(stored)
    assert (ret < -1).any() and (ret > -1 / (1 - gamma)).any() and (ret == 0).any()  # successes, failures, mixes
    assert ret.min() >= -1 / (1 - gamma) - 1e-4 and ret.max() <= 0
    for i in range(0, 512, 7):
        r = REACH.reward(stored[which[i]][t[i] + 1:], np.repeat(b.goal[i][None], horizon - t[i], 0))
        want = sum(gamma**k * x for k, x in enumerate(r)) + gamma ** (horizon - t[i]) * r[-1] / (1 - gamma)
        assert ret[i] == pytest.approx(want, abs=1e-4)
    _, _, to_end = replay.sample_n_step(64, HerConfig("future", 4), REACH.reward, rng, 3, gamma, returns=True)
    assert to_end.shape == (64,)  # the n-step draw gives them too


def test_a_floored_conservative_term_stops_pushing_the_actors_value_below_the_datas_return():
    """The same replay and updates, the actor held (critic warmup), the conservative term with and without the
    floor: without it the critic's value at the actor's action sinks far below the stored episodes' own
    returns (measured: 78-96 below, 3 seeds), with it only what the push at the uniform actions drags along
    (9-11 below)."""
    task, below = TASKS["FetchPush"], {}
    for floor in (False, True):
        torch.manual_seed(0)
        cfg = OffPolicyConfig(conservative=5.0, conservative_floor=floor, gamma=0.5, critic_warmup=1000,
                              hidden=64, batch_size=128)
        agent = OffPolicyAgent(task, cfg, "ddpg", seed=0)
        with Collector(task, n_envs=2, n_workers=0, seed=0) as c:
            agent.observe(c.rollout(lambda o: np.full((2, 4), 0.5, np.float32)))
        for _ in range(100):
            losses = agent.update()
        b, ret = agent.replay.sample_returns(512, agent.her, task.reward, np.random.default_rng(1), agent.gamma)
        x = agent.tensors(b)[0]
        with torch.no_grad():
            below[floor] = (torch.from_numpy(ret) - agent.nets.critic(x, agent.nets.actor(x))[0]).mean().item()
        assert ("conservative_floored" in losses) == floor
    assert below[False] > 3 * below[True] > 0, below


def test_the_floor_needs_the_conservative_term_and_reaches_n_step_updates_too():
    from agents.rules import check_reads

    with pytest.raises(UserError, match="conservative term, which is off"):
        check_reads("ddpg", OffPolicyConfig(conservative_floor=True))
    agent = OffPolicyAgent(REACH, OffPolicyConfig(conservative=1.0, conservative_floor=True, n_step=3,
                                                  batch_size=16), "ddpg")
    agent.observe(_episodes(REACH, 2, np.random.default_rng(0)))
    assert agent.sample_batch().floor.shape == (16,) and "conservative_floored" in agent.update()
