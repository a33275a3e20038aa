"""The off-policy agent's settings (agents/offpolicy.py): networks, replay and HER, exploration, update
ratio, the recipes' options, and what follows from them (cycles and env steps per epoch, memory held)."""

from __future__ import annotations

from typing import Annotated

from agents.nets import ACTIVATIONS, INIT_NORMS, INITS
from testbed.config import FRACTION, LAYERS, STEP_SIZE, UNITS, above, at_least, below, between, config_class, one_of
from testbed.replay import HER_STRATEGIES, PRIORITIES
from testbed.tasks import Task

MAX_BUFFER = 100_000_000
"""the largest replay accepted (FetchPush at 1e8 transitions holds ~14 GB)"""


@config_class
class OffPolicyConfig:
    """Hyper-parameters of DDPG/TD3/SAC with HER; defaults follow openai/baselines HER."""

    her: Annotated[str, one_of(*HER_STRATEGIES)] = "future"
    """relabelling strategy: future, final, episode, none"""
    her_k: Annotated[float, at_least(0, 1_000)] = 4.0
    """relabelled goals per real goal (k=4: 80% of samples relabelled)"""
    her_moved: Annotated[float, FRACTION] = 0.0
    """future relabels: the share that take a later step at which the object (the goal's first 3 dims: its
    position) has moved beyond the task's success threshold from where it was at the row's step, where the
    episode has one (the others: any later step, most of them with the object where it was, a goal already
    met). Fetch object tasks and the Hand tasks whose goal holds a position"""
    her_next: Annotated[float, FRACTION] = 0.0
    """future relabels: the share that take the next step's achieved goal, so the row's own transition reaches
    its goal and earns the success reward (Next-Future, Ozgur et al. 2025); a row both pick takes the next step.
    Both act on the agent's own replay (and ddpgfd's demos, which share it), not on her_bc's or rlpd's demo
    batches (demo_her)"""
    n_cycles: Annotated[int, at_least(0, 100_000)] = 0
    """cycles per epoch; 0 = baselines' choice (10 on FetchReach, 50 elsewhere)"""
    n_batches: Annotated[int, between(1, 100_000)] = 40
    """gradient steps per cycle"""
    batch_size: Annotated[int, between(1, 1_000_000)] = 256
    """transitions per gradient step"""
    buffer_size: Annotated[int, between(1, MAX_BUFFER)] = 1_000_000
    """replay capacity in transitions"""
    gamma: Annotated[float, below(0, 1)] = 0.0
    """discount; 0 = 1 - 1/horizon"""
    polyak: Annotated[float, FRACTION] = 0.95
    """target <- polyak * target + (1 - polyak) * online, once per cycle (or every polyak_every updates)"""
    polyak_every: Annotated[int, at_least(0, 100_000)] = 0
    """move the targets after every this many updates instead of once per cycle (0: per cycle, baselines;
    1 with polyak 0.95: SB3/rl-zoo's tau 0.05 per gradient step)"""
    lr_actor: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate of the actor"""
    lr_critic: Annotated[float, STEP_SIZE] = 1e-3
    """Adam learning rate of the critic(s)"""
    hidden: Annotated[int, UNITS] = 256
    """units per hidden layer"""
    layers: Annotated[int, LAYERS] = 3
    """hidden layers per network"""
    activation: Annotated[str, one_of(*ACTIVATIONS)] = "relu"
    """relu or tanh between the actor's hidden layers (critics use relu)"""
    action_l2: Annotated[float, at_least(0)] = 1.0
    """penalty on the squared pre-scaled action in the actor loss (DDPG/TD3)"""
    random_eps: Annotated[float, FRACTION] = 0.3
    """probability of a uniformly random action while exploring (DDPG/TD3)"""
    noise_eps: Annotated[float, at_least(0)] = 0.2
    """std of the Gaussian action noise while exploring (DDPG/TD3)"""
    noise_color: Annotated[float, between(0, 3)] = 0.0
    """exponent beta of that noise's power spectrum along each episode, f^-beta (DDPG/TD3, agents/noise.py):
    0 white (baselines), 1 pink, 2 red; colored noise keeps pushing the same way for several steps"""
    clip_obs: Annotated[float, above(0)] = 200.0
    """raw observations are clipped to +-clip_obs before normalising"""
    clip_norm: Annotated[float, above(0)] = 5.0
    """normalised inputs are clipped to +-clip_norm"""
    clip_target: bool = True
    """clip TD targets to the range the rewards allow, e.g. [-1/(1-gamma), 0] for sparse tasks (DDPG/TD3;
    SAC's soft targets carry the entropy bonus, which the reward range does not bound, so they are not clipped)"""
    policy_delay: Annotated[int, between(1, 1_000)] = 2
    """TD3: actor and target updates every policy_delay critic steps"""
    target_noise: Annotated[float, at_least(0)] = 0.2
    """TD3: std of the smoothing noise on target actions"""
    target_noise_clip: Annotated[float, at_least(0)] = 0.5
    """TD3: clip of that noise"""
    init_alpha: Annotated[float, above(0)] = 0.1
    """SAC: initial entropy temperature (tuned towards entropy -|A| afterwards)"""
    n_critics: Annotated[int, between(0, 64)] = 0
    """critics: 0 = the algorithm's own (DDPG 1, TD3/SAC/TQC 2); more makes a REDQ-style ensemble (TD3/SAC)
    or pools more critics' atoms (TQC; the paper's 5)"""
    min_over: Annotated[int, between(0, 64)] = 0
    """TD3/SAC: the target takes the minimum over this many randomly drawn critics (REDQ: 2); 0 = over all"""
    precision: Annotated[str, one_of("fp32", "bf16")] = "fp32"
    """the updates' matrix products: fp32, or bf16 (torch.autocast; weights, gradients and Adam stay fp32).
    bf16 pays only on a CPU with bf16 instructions (avx512_bf16 or amx_bf16 in /proc/cpuinfo: there a tuned
    ddpg_her FetchPush update took 5.8 ms against 14.9) or on a GPU; elsewhere it is slower. Acting and the
    tests stay fp32"""
    quantiles: Annotated[int, between(1, 1_000)] = 25
    """TQC: atoms of the return each distributional critic predicts"""
    drop_quantiles: Annotated[int, between(0, 1_000)] = 2
    """TQC: atoms per critic dropped from the top of the pooled target atoms (the overestimation control)"""
    critic_layernorm: bool = False
    """LayerNorm in the critics' hidden layers (REDQ/RLPD-style critics stay stable at high update ratios)"""
    critic_warmup: Annotated[int, at_least(0, 1_000_000)] = 0
    """cycles at the start in which only the critic learns: after --init-from, a random critic then
    cannot undo the pretrained actor. Counted as critic_warmup x n_batches updates from the first, so ddpgfd's
    pretraining updates on the demos count towards it"""
    anchor: Annotated[float, at_least(0)] = 0.0
    """after --init-from: weight of an L2 pull of the actor's deterministic actions towards the start policy's
    (a frozen copy) on every actor update's states, falling linearly to 0 over anchor_updates actor updates,
    so the first steps of a fresh critic cannot throw the pretrained actor away; 0 = none"""
    anchor_updates: Annotated[int, between(1, 100_000_000)] = 10000
    """actor updates over which the anchor's weight falls to 0"""
    ibrl: bool = False
    """after --init-from: keep the start policy (a frozen copy) beside the actor, and both act and bootstrap
    with whichever of the two actions the critics value more (IBRL, Hu et al. 2023), so an actor that
    drifts while its critic is young cannot take the agent below its start"""
    init_norm: Annotated[str, one_of(*INIT_NORMS)] = "keep"
    """after --init-from: keep (the observation and goal normalisers stay the pretrained run's, so the
    actor's inputs keep their meaning) or update (they go on tracking the new data, as from scratch: the
    inputs drift under the pretrained actor, which alone took a bc start on FetchPush from 0.55 to 0.05
    within 6,000 env steps, bench/RESULTS.md)"""
    conservative: Annotated[float, at_least(0)] = 0.0
    """weight of a conservative critic term (CQL's logsumexp form, agents/conservative.py) added to the critic
    loss: per row, the logsumexp of each critic's values at the actor's action and conservative_samples uniform
    random actions, less the value at the stored action; it holds the critics' values down off the data, so
    the actor cannot climb to actions they overrate (after --init-from, the dip once the actor moves). 0 = none"""
    conservative_samples: Annotated[int, between(1, 64)] = 3
    """uniform random actions per row in the conservative term (besides the actor's own)"""
    conservative_updates: Annotated[int, between(0, 100_000_000)] = 0
    """updates over which the conservative weight falls linearly to 0 once the critic warmup is over (it is
    held through the warmup); 0 = held throughout"""
    conservative_floor: bool = False
    """calibrate the conservative term (Cal-QL, Nakamoto et al. 2023): the value at the actor's action enters it
    no lower than the row's reference value, the discounted return of its stored episode towards its goal (the
    last reward held after the horizon), so the critics are not pushed below what the data's own policy earned
    (the demos' success). The return carries no entropy bonus, so under SAC's soft values (sac_her, rlpd) it
    sits below them by about the bonus / (1 - gamma), and binds less"""
    workers: Annotated[int, between(1, 64)] = 1
    """emulated openai/baselines workers: every cycle each worker collects one rollout of n_envs envs into
    its own replay, and every update draws batch_size transitions from each worker's replay (batch_size x
    workers in all), as N MPI workers averaging their gradients do; targets still move once per cycle"""
    replay_priority: Annotated[str, one_of(*PRIORITIES)] = "uniform"
    """which episodes updates draw: uniform, or energy (energy-based prioritisation, Zhao & Tresp 2018:
    in proportion to how much the object gained potential + kinetic energy, clipped per step)"""
    guide: Annotated[float, FRACTION] = 0.0
    """share of training episodes that start under a reach skill learned from the agent's own transitions
    (the gripper's position read as the achieved goal), which walks the gripper to the object before the actor
    takes over (self-guided exploration, agents/guide.py; Fetch object tasks); test episodes never are"""
    guide_steps: Annotated[int, between(1, 1_000)] = 20
    """the most steps of an episode's guided start; it ends sooner once the gripper is within the task's
    distance threshold of the object"""
    n_step: Annotated[int, between(1, 1_000)] = 1
    """TD targets from n-step returns towards the (relabelled) goal, uncorrected for the exploring policy
    (multi-step HER, Yang et al. 2021); 1 = one-step targets, baselines"""
    init: Annotated[str, one_of(*INITS)] = "torch"
    """weight init: torch (PyTorch's default) or xavier (Xavier-uniform weights, zero biases, as baselines)"""
    same_params: bool = False
    """take the actor's gradient from the critic before the critic's step (baselines computes both losses
    from the same parameters); else from the critic just updated"""
    norm_goals: Annotated[str, one_of("stored", "her")] = "stored"
    """what feeds the normalisers: stored (every stored observation, every desired and achieved goal) or
    her (a HER-sampled batch of each new rollout's transitions, as baselines)"""
    weight_decay: Annotated[float, at_least(0)] = 0.0
    """L2 weight decay of the actor's and the critics' Adam optimisers (0: none, baselines)"""
    self_imitation: Annotated[float, at_least(0)] = 0.0
    """weight of hindsight self-imitation in the actor loss: a squared error to the replay's own actions on
    the rows whose HER goal the episode reached later and had not reached at the row's step (the episode's
    actions from there are a demonstration for that goal), kept where the critic rates the stored action
    above the actor's (self_imitation_filter); the mean over those rows. 0 = none"""
    self_imitation_filter: bool = True
    """clone a row's stored action only where the first critic rates it above the actor's (the Q-filter of
    Nair et al.); false: clone every such row (goal-conditioned supervised learning)"""


def cycles(task: Task, cfg: OffPolicyConfig) -> int:
    """Cycles per epoch: n_cycles, or baselines' choice (10 on FetchReach, 50 elsewhere)."""
    return cfg.n_cycles or (10 if task.name.startswith("FetchReach") else 50)


def epoch_steps(task: Task, cfg: OffPolicyConfig, n_envs: int) -> int:
    """Env steps per epoch: every cycle each worker rolls out n_envs episodes."""
    return cycles(task, cfg) * cfg.workers * n_envs * task.horizon


def memory_bytes(task: Task, cfg: OffPolicyConfig, n_envs: int, critics: int = 2) -> int:
    """What the agent holds once its replays are full: every worker's replay of buffer_size transitions
    (float32 observation, achieved and desired goal, action; the episode's last observation besides), and
    the networks with their targets and Adam moments (4 copies of each weight); `critics` is the rule's own
    number when n_critics is 0."""
    per_step = task.obs_dim + 2 * task.goal_dim + task.act_dim
    replay = cfg.workers * cfg.buffer_size * per_step * 4 * (task.horizon + 1) // task.horizon
    width, depth = cfg.hidden, cfg.layers
    inp = task.obs_dim + task.goal_dim
    weights = (inp * width + (depth - 1) * width * width + width * task.act_dim) * (1 + max(cfg.n_critics, critics))
    guide = memory_bytes(task, reach_config(cfg), n_envs, 1) if cfg.guide else 0  # the reach learner's
    return int(replay + 4 * 4 * weights + guide)


def reach_config(cfg: OffPolicyConfig) -> OffPolicyConfig:
    """The guide's reach learner (agents/guide.py): DDPG+HER with baselines' defaults on nets of 2 x 64, one
    replay of the agent's size, the agent's update count per cycle and precision."""
    return OffPolicyConfig(hidden=64, layers=2, buffer_size=cfg.buffer_size, n_batches=cfg.n_batches,
                           precision=cfg.precision)
