"""The training loop every agent shares: learn an epoch, test, log a row, checkpoint; resume."""

from __future__ import annotations

import importlib.util
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch

from testbed import grasp, runs
from testbed import settings as settings_mod
from testbed.collect import Collector
from testbed.config import FRACTION, at_least, between, build, config_class, one_of, split_overrides, to_dict, upgraded
from testbed.errors import MISFIT, UserError
from testbed.policy import save_policy
from testbed.registry import AgentSpec, get_agent
from testbed.seeding import seed_everything
from testbed.stopping import unwinding
from testbed.tasks import Task, get_task
from testbed.types import Budget

DEVICES = ("auto", "cpu", "cuda")


@config_class
class TrainConfig:
    """Settings of the training run itself, shared by every agent."""

    n_envs: Annotated[int, between(1, 1_024)] = 2
    """envs stepped together in each rollout (baselines HER: 2 per worker)"""
    n_workers: Annotated[int, between(0, 64)] = 1
    """extra processes stepping envs beside the main one (0: all in this process)"""
    n_test: Annotated[int, between(1, 100_000)] = 10
    """test episodes with the deterministic policy at every test"""
    torch_threads: Annotated[int, between(0, 256)] = 1
    """torch intra-op threads (0 = one per core). One is the default: with two, updates on 2 cores are only
    ~15% faster, and any other busy process makes OpenMP's spinning threads up to 10x slower"""

    device: Annotated[str, one_of(*DEVICES)] = "auto"
    """where the agent's networks and updates run: cpu, cuda, or auto (cuda when present and the agent
    can use it). Replay sampling and envs stay on the CPU"""
    grasp_starts: Annotated[float, FRACTION] = 0.0
    """fraction of training episodes that start with the object held in the closed gripper (PickAndPlace
    only; the HER paper's aid for lifting, testbed/grasp.py); test episodes always start from plain resets"""
    tensorboard: bool = False
    """also write every metrics.csv column as TensorBoard scalars (x: env steps) into run_dir/tb, grouped
    test/, train/, loss/, time/, with the resolved config as hparams (pip install -e ".[tensorboard]");
    `tensorboard --logdir runs/` then shows runs side by side"""
    video_every: Annotated[int, at_least(0, 1_000_000)] = 0
    """every this many tests, a clip of the first two test episodes scored there (replayed from their reset
    seeds and actions) into run_dir/videos/ (and TensorBoard when on); 0: none. Needs MUJOCO_GL=egl or osmesa"""

    def __post_init__(self) -> None:
        if self.tensorboard and importlib.util.find_spec("tensorboard") is None:
            raise ValueError('tensorboard=true needs the tensorboard package: pip install -e ".[tensorboard]"')
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device=cuda but this machine has no CUDA device (torch.cuda.is_available() is "
                             "False); use device=cpu or device=auto")


def movable(run: Run, agent: Any) -> bool:
    """Whether this run's agent can put its networks on another device: its spec says so (an mpc agent on
    the gp or mujoco model cannot, whatever its spec)."""
    return run.spec.movable and getattr(agent, "movable", True)


def choose_device(requested: str, agent_name: str, can_move: bool, cuda: bool) -> str:
    """The device a run uses: `requested` (auto, cpu, cuda) for an agent that can move or not, on a
    machine with CUDA or not. auto picks cuda where both hold; cuda for an agent that cannot move is bad
    input (a machine without CUDA is refused earlier, by TrainConfig)."""
    if requested == "auto":
        return "cuda" if cuda and can_move else "cpu"
    if requested == "cuda" and not can_move:
        raise UserError(f"agent {agent_name!r} runs on the CPU only (as do the gp and mujoco models and pilco); "
                        "use device=cpu or device=auto")
    return requested


def place(agent: Any, run: Run) -> Any:
    """Move the agent to the run's device: one decision, made here (choose_device)."""
    device = choose_device(run.train_cfg.device, run.spec.name, movable(run, agent), torch.cuda.is_available())
    if device != "cpu":
        agent.to_device(device)
    return agent


def score_episodes(agent: Any, collector: Collector, n_episodes: int) -> tuple[list[float], list[float], list[Any]]:
    """The success at the final step and the return of each of n_episodes deterministic test episodes, and
    the collector's Episodes batches they came from (their reset seeds and actions replay them exactly)."""
    success, returns, batches = [], [], []
    while len(success) < n_episodes:
        ep = collector.rollout(lambda o: agent.act(o, explore=False), stream="test")
        success.extend(ep.success[:, -1].tolist())
        returns.extend(ep.rewards.sum(1).tolist())
        batches.append(ep)
    return success[:n_episodes], returns[:n_episodes], batches


@dataclass
class Run:
    """A resolved training run: what to train, how long, and where it writes."""

    task: Task
    spec: AgentSpec
    seed: int
    train_cfg: TrainConfig
    agent_cfg: Any
    budget: Budget
    run_dir: Path
    init_from: str | None = None
    """the run directory whose policy this run starts from (--init-from), if any"""
    settings: str = settings_mod.NONE
    """the named set of shipped settings applied under the command line's overrides"""
    settings_applied: tuple[str, ...] = ()
    """the `field=value` pairs that set gave this task (the command line may have overridden some)"""

    def config(self) -> dict[str, Any]:
        return {
            "task": self.task.name,
            "agent": self.spec.name,
            "seed": self.seed,
            "budget": {"epochs": self.budget.epochs, "env_steps": self.budget.env_steps,
                       "success": self.budget.success, "eval_every": self.budget.eval_every},
            "train": to_dict(self.train_cfg),
            "agent_config": to_dict(self.agent_cfg),
            "init_from": self.init_from,
            "settings": self.settings,
            "settings_applied": list(self.settings_applied),
        }


def check_budget(budget: Budget) -> None:
    """UserError unless every given part of the budget (--epochs, --steps) is >= 1 and --until in (0, 1]."""
    for label, value in (("epochs", budget.epochs), ("steps", budget.env_steps), ("eval-every", budget.eval_every)):
        if value is not None and value < 1:
            raise UserError(f"--{label} must be >= 1, got {value}")
    if budget.success is not None and not 0 < budget.success <= 1:
        raise UserError(f"--until is a test success rate in (0, 1], got {budget.success}")


def resolve(task_name: str, agent_name: str, seed: int, overrides: list[str], budget: Budget,
            run_dir: Path) -> Run:
    """Check every name and number and build the Run; bad input raises UserError."""
    task = get_task(task_name)
    spec = get_agent(agent_name)
    if not spec.supports(task):
        raise UserError(f"agent {agent_name!r} cannot serve task {task_name!r}")
    check_budget(budget)
    choice, overrides = settings_mod.split_choice(overrides)
    shipped = settings_mod.as_overrides(settings_mod.pick(spec.settings_file, task.name, choice))
    parts = split_overrides(shipped + overrides, {"train": TrainConfig, "agent": spec.config_cls})
    train_cfg = build(TrainConfig, parts["train"], "train")
    try:
        grasp.check_task(task, train_cfg.grasp_starts)  # refused before the run folder is written
    except ValueError as e:
        raise UserError(str(e)) from None
    agent_cfg = build(spec.config_cls, parts["agent"], agent_name)
    spec.check(agent_cfg, task)
    return Run(task, spec, seed, train_cfg, agent_cfg, budget, run_dir, settings=choice,
               settings_applied=tuple(shipped))


def from_run_dir(run_dir: Path) -> Run:
    """Rebuild the Run recorded in run_dir/config.json."""
    return run_from_config(runs.read_config(run_dir), run_dir)


def run_from_config(cfg: dict[str, Any], run_dir: Path) -> Run:
    """Rebuild the Run a config.json records (read from run_dir, or carried in a policy file); a config of
    any wrong shape (a list, a seed "abc" or -5, settings that are not a table) is a UserError naming it."""
    if not isinstance(cfg, dict):
        raise UserError(f"{run_dir}: its config is not a table of task, agent, seed, ...")
    where = f"{run_dir}/config.json"
    try:
        for key, kind, what in (("task", str, "a task name"), ("agent", str, "an agent name"),
                                ("seed", int, "a seed in [0, 2**32)"), ("train", dict, "a table of run settings"),
                                ("agent_config", dict, "a table of agent settings")):
            value = cfg[key]
            if not isinstance(value, kind) or isinstance(value, bool) or (key == "seed" and not 0 <= value < 2**32):
                raise UserError(f"{where}: {key} must be {what}, got {value!r}; it was not written by this testbed")
        if not isinstance(cfg.get("init_from"), str | None) or not isinstance(cfg.get("settings", ""), str) or \
                not all(isinstance(o, str) for o in cfg.get("settings_applied", ())):
            raise UserError(f"{where}: init_from, settings or settings_applied is of the wrong kind")
        spec = get_agent(cfg["agent"])
        budget = recorded_budget(cfg["budget"], run_dir)
        return Run(get_task(cfg["task"]), spec, cfg["seed"], build(TrainConfig, cfg["train"], "train"),
                   build(spec.config_cls, upgraded(spec.config_cls, cfg["agent_config"]), cfg["agent"]),
                   budget, run_dir, cfg.get("init_from"),
                   cfg.get("settings", settings_mod.NONE), tuple(cfg.get("settings_applied", ())))
    except KeyError as e:
        raise UserError(f"{where} lacks {e}; it was not written by this testbed") from None


def recorded_budget(recorded: Any, run_dir: Path) -> Budget:
    """The budget config.json records (epochs, env_steps, success, eval_every: the last two absent in runs
    from before they existed), checked."""
    def number(key: str, kind: tuple[type, ...]) -> Any:
        value = recorded.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, kind)):
            raise UserError(f"{run_dir}/config.json: budget.{key} must be a number or null, got {value!r}")
        return value

    if not isinstance(recorded, dict):
        raise UserError(f"{run_dir}/config.json: budget must be a table of epochs, env_steps, success")
    budget = Budget(number("epochs", (int,)), number("env_steps", (int,)), number("success", (int, float)),
                    number("eval_every", (int,)))
    try:
        check_budget(budget)
    except UserError as e:
        raise UserError(f"{run_dir}/config.json: {e}") from None
    return budget


def make_agent(run: Run) -> Any:
    return place(run.spec.make(run.task, run.agent_cfg, run.seed), run)


def check_memory(run: Run, available: int | None = None) -> None:
    """UserError before anything is built if the run's agent would hold more than the machine's available
    memory (MemAvailable of /proc/meminfo; not checked where that is unknown)."""
    if run.spec.memory is None:
        return
    need = run.spec.memory(run.task, run.agent_cfg, run.train_cfg.n_envs)
    available = available if available is not None else available_memory()
    if available is not None and need > available:
        raise UserError(f"this run would hold about {need / 2**30:,.1f} GiB (replays, networks, batches, GPs; "
                        f"agents/memory.py) and the machine has {available / 2**30:,.1f} GiB available; lower "
                        "buffer_size (or workers, hidden, layers, the batch and population sizes; pilco: "
                        "gp_inducing or gp_max_points, plan_horizon)")


def available_memory() -> int | None:
    """Bytes the kernel says a new process can use without swapping (MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


OnEpoch = Callable[[dict[str, Any]], None]


def init_source(source_dir: Path, task: Task) -> tuple[Run, dict[str, Any]]:
    """The run and agent state that --init-from names; it must be of the same task (sparse or dense)."""
    source = from_run_dir(source_dir)
    if source.task.name.removesuffix("-dense") != task.name.removesuffix("-dense"):
        raise UserError(f"--init-from {source_dir} was trained on {source.task.name}, not {task.name}")
    return source, runs.load_checkpoint(source_dir)["agent"]


INHERITED = ("hidden", "layers", "activation")
"""Network fields a fine-tuned agent takes from the run it starts from, unless given on the command line."""


def inherited_overrides(source: Run, target: AgentSpec, given: list[str]) -> list[str]:
    """`field=value` overrides that give the target agent the source policy's network shape."""
    names = {f.name for f in fields(target.config_cls)}
    mine = {o.split("=", 1)[0].removeprefix("agent.") for o in given}
    src = to_dict(source.agent_cfg)
    out = [f"{k}={src[k]}" for k in INHERITED if k in names and k in src and k not in mine]
    return out + (["squash=true"] if "squash" in names and "squash" not in mine else [])


START_SETTINGS = ("anchor", "ibrl")
"""agent settings that only mean something after --init-from (they hold or choose the start policy)"""


def train(run: Run, resume: bool = False, on_epoch: OnEpoch | None = None) -> list[dict[str, Any]]:
    """Train until the budget (or its test success, --until), writing a row and a checkpoint per epoch.
    Returns the metric rows.

    The run folder's lock is held throughout (a second writer gets a UserError); config.json says
    `"finished": true` once the budget (or --until) ends the run, false while it runs. With resume, continues
    from run_dir/checkpoint.pt (from scratch only if the run died before its first epoch); rows after the
    checkpoint are dropped, so no epoch is lost or repeated.
    """
    torch.set_num_threads(run.train_cfg.torch_threads or os.cpu_count() or 1)
    seed_everything(run.seed)
    check_memory(run)
    agent = make_agent(run)  # before the run folder exists: an agent's bad input leaves nothing behind
    started = [f for f in START_SETTINGS if getattr(run.agent_cfg, f, False)]
    if run.init_from is None and not resume and started:
        raise UserError(f"{', '.join(started)} act on the start policy of --init-from RUN; give one, or drop them")
    if run.init_from is not None and not (resume and (run.run_dir / "checkpoint.pt").exists()):
        # a resume that finds no checkpoint (the run died before its first epoch) starts over: from the source
        source, state = init_source(Path(run.init_from), run.task)
        if not run.spec.starts_from_run:
            raise UserError(f"agent {run.spec.name!r} cannot start from another run (--init-from)")
        agent.init_policy(source.spec.name, state)
    with runs.hold(run.run_dir), unwinding():  # a signal from here unwinds: files close, children stop
        checkpoint = _restore(run, agent) if resume else None
        if not resume and (run.run_dir / "config.json").exists():
            raise UserError(f"--out {run.run_dir} already holds a run; choose another folder or --resume it")
        if resume and (run.run_dir / "config.json").exists():  # keep its provenance; record the budget now
            runs.update_config(run.run_dir, budget=run.config()["budget"], finished=False,
                               **_resumed(run, checkpoint))
        else:
            runs.write_config(run.run_dir, {**run.config(), "finished": False, "cpu_s_counts_workers": True})
        collector = Collector(run.task, run.train_cfg.n_envs, run.train_cfg.n_workers, seed=run.seed,
                              record_states=run.spec.needs_states, grasp_starts=run.train_cfg.grasp_starts)
        try:
            rows = _epochs(run, agent, collector, checkpoint, on_epoch)
        finally:
            collector.close()
        runs.update_config(run.run_dir, finished=True)  # its budget (or its --until) reached, not killed
        return rows


def _resumed(run: Run, checkpoint: dict[str, Any] | None) -> dict[str, Any]:
    """config.json's `resumes` with this resume added where it trains with other settings than the run had
    (n_workers, torch_threads, device, ...): each entry is {"env_steps": where, "changed": {field: [was, now]},
    "git_commit": ...}. Nothing when the settings are the same: config.json keeps the settings it started with."""
    recorded = runs.read_config(run.run_dir)
    resumes = list(recorded.get("resumes", []))
    was = runs.segments(recorded)[-1]
    # settings added to the testbed after the run began are not changes: compare what it recorded
    changed = {k: [was[k], v] for k, v in run.config()["train"].items() if k in was and was[k] != v}
    if not changed:
        return {}
    at = int(checkpoint["collector"]["env_steps"]) if checkpoint is not None else 0
    return {"resumes": [*resumes, {"env_steps": at, "changed": changed,
                                   "git_commit": runs.provenance()["git_commit"]}]}


def _restore(run: Run, agent: Any) -> dict[str, Any] | None:
    """The checkpoint a resumed run continues from, loaded into agent; None if the run died before its
    first epoch. A missing checkpoint beside finished epochs, or one of another agent or task: UserError."""
    ckpt_path = run.run_dir / "checkpoint.pt"
    if not ckpt_path.exists():
        if runs.read_metrics(run.run_dir):
            raise UserError(f"--resume {run.run_dir}: metrics.csv holds epochs but checkpoint.pt is missing; "
                            "resuming would lose them (restore the checkpoint, or start a new run)")
        return None
    state = runs.load_checkpoint(ckpt_path)
    load_agent(run, agent, state, f"--resume {run.run_dir}")
    return state


def load_agent(run: Run, agent: Any, state: dict[str, Any], label: str) -> None:
    """Load a checkpoint's agent state into `agent`, built from `run`; a checkpoint of another task or agent,
    or one whose tensors do not fit, is a UserError starting with `label`."""
    for key, mine in (("task", run.task.name), ("agent_name", run.spec.name), ("seed", run.seed)):
        if state.get(key, mine) != mine:  # checkpoints from before the seed was kept have none
            raise UserError(f"{label}: its checkpoint is of {key.removesuffix('_name')} {state[key]!r}, but "
                            f"config.json says {mine!r}")
    try:
        agent.load_state_dict(state["agent"])
    except (KeyError, RuntimeError, ValueError, TypeError):
        raise UserError(f"{label}: its checkpoint does not fit agent {run.spec.name!r}" + MISFIT) from None


def _epochs(run: Run, agent: Any, collector: Collector, checkpoint: dict[str, Any] | None,
            on_epoch: OnEpoch | None) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    wall_before = cpu_before = 0.0
    if checkpoint is not None:
        collector.load_state_dict(checkpoint["collector"])
        torch.set_rng_state(checkpoint["torch_rng"])
        if "cuda_rng" in checkpoint and torch.cuda.is_available():  # the noise drawn with randn_like on a GPU
            torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
        rows, wall_before = checkpoint["metrics"], float(checkpoint["wall_s"])
        cpu_before = float(checkpoint.get("cpu_s", 0.0))  # 0: a checkpoint from before cpu_s was kept
        runs.write_metrics(run.run_dir, rows)
        if any(run.budget.met(r["test_success_rate"]) for r in rows):  # its first such epoch is already there
            return rows
    board = scalars_writer(run, rows)
    start, cpu_start = time.perf_counter(), time.process_time() + collector.worker_cpu_s()

    def cpu_now() -> float:  # this process's CPU seconds and its env workers', since the run began
        return cpu_before + time.process_time() + collector.worker_cpu_s() - cpu_start

    for stats in agent.learn(collector, run.budget):
        last_tested = int(rows[-1]["env_steps"]) if rows else 0
        last = run.budget.reached(stats.epoch, stats.env_steps)
        tested = last or run.budget.due(stats.env_steps, last_tested)
        if tested:
            successes, returns, batches = score_episodes(agent, collector, run.train_cfg.n_test)
            test_success, test_return = float(np.mean(successes)), float(np.mean(returns))
            wall, cpu = wall_before + time.perf_counter() - start, cpu_now()
            rows.append({
                "epoch": stats.epoch, "env_steps": stats.env_steps, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                "test_success_rate": test_success, "test_return": test_return,
                "train_success_rate": stats.train_success_rate, "train_return": stats.train_return,
                **stats.losses,
            })
        wall, cpu = wall_before + time.perf_counter() - start, cpu_now()
        save_policy(run.run_dir / "policy.pt", run.config(), agent_state := agent.state_dict())
        runs.save_checkpoint(run.run_dir, {
            "format": 1, "task": run.task.name, "agent_name": run.spec.name, "seed": run.seed,
            "agent": agent_state, "collector": collector.state_dict(),
            "torch_rng": torch.get_rng_state(), "metrics": rows, "wall_s": wall, "cpu_s": cpu,
            **({"cuda_rng": torch.cuda.get_rng_state_all()} if torch.cuda.is_initialized() else {}),
        })
        if not tested:  # the epoch's checkpoint is written; its row comes with the next test
            continue
        runs.write_metrics(run.run_dir, rows)
        if test_success >= max(r["test_success_rate"] for r in rows):  # the best test so far (latest of ties)
            save_policy(run.run_dir / "best.pt", run.config(), agent_state)
        clip = None
        if run.train_cfg.video_every and len(rows) % run.train_cfg.video_every == 0:
            from testbed.video import write_test_clip

            clip = write_test_clip(run.task, batches, run.run_dir / "videos", stats.env_steps)
        if board is not None:
            log_scalars(board, rows[-1], stats.env_steps, clip)
        if on_epoch is not None:
            on_epoch(rows[-1])
        if run.budget.met(test_success):
            break
    if board is not None:
        log_hparams(board, run, rows)
        board.close()
    return rows


def tag(column: str) -> str:
    """A metrics.csv column's TensorBoard tag: test/..., train/..., time/..., loss/... (the agent's own)."""
    for prefix in ("test", "train"):
        if column.startswith(prefix + "_"):
            return f"{prefix}/{column.removeprefix(prefix + '_')}"
    return f"time/{column}" if column in ("wall_s", "cpu_s") else f"loss/{column}"


def log_scalars(board: Any, row: dict[str, Any], env_steps: int, clip: Any = None) -> None:
    """One test's row as grouped scalars at env_steps, and its clip (frames (T, H, W, 3) uint8) if any."""
    for key, value in row.items():
        if key not in ("epoch", "env_steps") and isinstance(value, int | float):
            board.add_scalar(tag(key), value, global_step=env_steps)
    if clip is not None:
        from testbed.video import gif_summary

        board._get_file_writer().add_summary(gif_summary("test/episodes", clip), env_steps)
    board.flush()


def log_hparams(board: Any, run: Run, rows: list[dict[str, Any]]) -> None:
    """The resolved config as TensorBoard hparams, beside the run's final test success."""
    cfg = {**to_dict(run.train_cfg), **to_dict(run.agent_cfg), "agent": run.spec.name, "task": run.task.name,
           "seed": run.seed, "settings": run.settings}
    hparams = {k: v for k, v in cfg.items() if isinstance(v, int | float | str | bool)}
    final = float(np.mean([r["test_success_rate"] for r in rows[-3:]])) if rows else 0.0
    board.add_hparams(hparams, {"hparams/final_success": final}, run_name=".")


def scalars_writer(run: Run, rows: list[dict[str, Any]]) -> Any:
    """A TensorBoard writer into run_dir/tb when the run asks for one; on resume it purges the events past
    the checkpoint (those of epochs a kill lost), as metrics.csv drops their rows."""
    if not run.train_cfg.tensorboard:
        return None
    from torch.utils.tensorboard import SummaryWriter

    purge = int(rows[-1]["env_steps"]) + 1 if rows else None
    return SummaryWriter(str(run.run_dir / "tb"), purge_step=purge)
