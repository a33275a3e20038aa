"""The `testbed` command line. Bad input prints one line and exits 2; nothing existing is overwritten."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path

from testbed.stopping import stop_now  # noqa: E402  (light: os and signal only)

# first, before the imports: a signal while nothing is written stops at once (exit 130); the commands that
# write switch to unwinding for that (testbed/stopping.py)
# not in a grid's worker process, which imports this module as __mp_main__ (its name is set before that import)
if multiprocessing.current_process().name == "MainProcess":
    signal.signal(signal.SIGTERM, stop_now)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not where the shell ignores it (nohup &)
        signal.signal(signal.SIGINT, stop_now)
os.environ.setdefault("MUJOCO_GL", "egl")

import typer  # noqa: E402
from rich.table import Table  # noqa: E402

from testbed.errors import UserError  # noqa: E402
from testbed.fmt import format_duration, make_console  # noqa: E402
from testbed.registry import AGENTS, SUBCOMMANDS, load_plugins  # noqa: E402
from testbed.tasks import TASKS, get_task  # noqa: E402
from testbed.types import Budget  # noqa: E402

app = typer.Typer(
    help="Train and compare manipulation-learning agents on Fetch and Shadow Hand tasks.",
    add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None, no_args_is_help=True,
)
console = make_console()


@app.command()
def tasks() -> None:
    """List the tasks: CLI name, env id, reward, horizon, observation and goal sizes."""
    table = Table("task", "env id", "reward", "horizon", "obs", "goal", "action")
    for t in TASKS.values():
        table.add_row(t.name, t.env_id, t.reward_type, str(t.horizon), str(t.obs_dim), str(t.goal_dim), str(t.act_dim))
    console.print(table)


@app.command()
def agents(
    settings: str | None = typer.Option(None, help="list the settings (field=value overrides) of this agent"),
    task: str | None = typer.Option(None, help="with --settings: the values a run of this task starts from "
                                    "(the agent's tuned settings for it applied)"),
    use: str = typer.Option("tuned", "--use", help="with --task: which named set of shipped settings to show"),
) -> None:
    """List the agents with their family, or one agent's settings with defaults (and, with --task, the
    shipped settings a run of that task takes unless the command line overrides them)."""
    load_plugins()
    if settings is None:
        if task is not None:
            raise UserError("--task needs --settings AGENT")
        table = Table("agent", "family", "what")
        for spec in AGENTS.values():
            table.add_row(spec.name, spec.family, spec.summary)
        console.print(table)
        return
    from rich.markup import escape

    from testbed import settings as settings_mod
    from testbed.config import setting_rows
    from testbed.loop import TrainConfig, resolve
    from testbed.registry import get_agent

    spec = get_agent(settings)
    needs = {"demos": "ID"} if spec.takes_demos else {}
    cfgs, shipped = (TrainConfig(), spec.config_cls(**needs)), set()
    if task is not None:
        run = resolve(task, settings, 0, [f"settings={use}", *(f"{k}={v}" for k, v in needs.items())],
                      Budget(epochs=1), Path("unused"))
        cfgs, shipped = (run.train_cfg, run.agent_cfg), {o.split("=", 1)[0] for o in run.settings_applied}
    title = f"settings of {settings}" + (f" on {task} (settings={use}; * = shipped for this task)" if task else "")
    table = Table("setting", "value" if task else "default", "valid", "what", title=f"{title} (train field=value ...)")
    for cfg in cfgs:
        for name, value, valid, what in setting_rows(cfg):
            table.add_row(name + (" *" if name in shipped else ""), escape(repr(value)), escape(valid), escape(what))
    console.print(table)
    console.print(f"named sets (settings=NAME): {', '.join(settings_mod.names(spec.settings_file))}; "
                  f"default {settings_mod.DEFAULT}")


class _Progress:
    """Progress over epochs or env steps with test success, steps/s and an ETA: a bar on a terminal, one plain
    line per test when stdout is a file or a pipe (`testbed train ... > run.log` can be followed with tail -f)."""

    def __init__(self, budget: Budget, done_rows: list[dict]) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.by_steps = budget.env_steps is not None
        self.total = budget.env_steps if self.by_steps else budget.epochs
        self.plain = not console.is_terminal
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 TextColumn("{task.completed:,.0f}/{task.total:,.0f}"), TimeElapsedColumn(),
                                 TextColumn("ETA"), TimeRemainingColumn(), console=console, disable=self.plain)
        self.bar = self.progress.add_task("training", total=self.total)
        self.t0, self.s0 = time.perf_counter(), (done_rows[-1]["env_steps"] if done_rows else 0)
        self.e0 = done_rows[-1]["epoch"] if done_rows else 0
        if done_rows:
            self(done_rows[-1])

    def __call__(self, row: dict) -> None:
        elapsed = max(1e-9, time.perf_counter() - self.t0)
        rate = (row["env_steps"] - self.s0) / elapsed
        done = row["env_steps"] if self.by_steps else row["epoch"]
        self.progress.update(self.bar, completed=min(done, self.total or done),
                             description=f"epoch {int(row['epoch'])} test success {row['test_success_rate']:.2f} "
                             f"{rate:.0f} steps/s")
        if self.plain:
            pace = (done - (self.s0 if self.by_steps else self.e0)) / elapsed
            left = max(0.0, (self.total or done) - done) / pace if pace > 0 else None
            unit = "env steps" if self.by_steps else "epochs"
            eta = "-" if left is None else format_duration(left)
            total = int(self.total or done)  # past the budget (an epoch larger than it): say so, not "1,000/100"
            of = f"{int(done):,}/{total:,}" if done <= total else \
                f"{int(done):,} (budget {total:,}: this epoch ends it)"
            print(f"epoch {int(row['epoch'])}  {unit} {of}  test success "
                  f"{row['test_success_rate']:.2f}  {rate:.0f} steps/s  ETA {eta}", flush=True)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def train(
    ctx: typer.Context,
    task: str | None = typer.Option(None, help="task name, see `testbed tasks` (e.g. FetchPush, FetchPush-dense)"),
    agent: str | None = typer.Option(None, help="agent name, see `testbed agents`"),
    seed: int | None = typer.Option(None, help="random seed, in [0, 2**32) (default 0)"),
    epochs: int | None = typer.Option(None, help="train this many epochs (default 50 unless --steps)"),
    steps: int | None = typer.Option(None, help="budget of env steps: stop at the first epoch end at or past it"),
    until: float | None = typer.Option(None, help="also stop at the first epoch whose test success is >= this "
                                       "(e.g. 0.9: env steps to 0.9)"),
    eval_every: int | None = typer.Option(None, help="test at the first epoch end at or past every multiple of "
                                          "this many env steps (default: after every epoch)"),
    out: Path | None = typer.Option(None, help="run directory (default: a new folder under runs/)"),
    resume: Path | None = typer.Option(None, help="continue the killed or finished run in this directory"),
    demos: str | None = typer.Option(None, help="demonstration dataset id, for agents that learn from demos"),
    init_from: Path | None = typer.Option(None, help="start from the policy of this run (e.g. a bc run), then "
                                          "fine-tune; its hidden/layers/activation are taken over"),
) -> None:
    """Train one agent on one task. Extra arguments `field=value` override config fields
    (`testbed agents --settings AGENT` lists them with their defaults)."""
    from testbed import runs
    from testbed.loop import check_budget, from_run_dir, resolve
    from testbed.loop import train as run_training

    overrides = list(ctx.args) + ([f"demos={demos}"] if demos else [])
    check_budget(Budget(epochs, steps, until, eval_every))
    if resume is not None:
        if seed is not None or out is not None:
            raise UserError("--resume continues the run in its own folder with its own seed; drop --seed and --out")
        run = from_run_dir(resume)
        for label, given, recorded in (("task", task, run.task.name), ("agent", agent, run.spec.name)):
            if given is not None and given != recorded:
                raise UserError(f"--resume {resume}: that run is {label} {recorded!r}, not {given!r}")
        if overrides or init_from is not None or eval_every is not None:
            raise UserError("--resume takes no overrides, --eval-every or --init-from; the run keeps the config "
                            "it was started with")
        if epochs is not None or steps is not None:
            run.budget = Budget(epochs, steps, until, run.budget.eval_every)
        elif until is not None:
            run.budget = Budget(run.budget.epochs, run.budget.env_steps, until, run.budget.eval_every)
    else:
        if task is None or agent is None:
            raise UserError("train needs --task and --agent (or --resume DIR)")
        from testbed.config import check_seed

        seed = check_seed(0 if seed is None else seed)
        budget = Budget(epochs if epochs is not None or steps is not None else 50, steps, until, eval_every)
        run_dir = out or runs.default_run_dir(task, agent, seed)
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise UserError(f"--out {run_dir} already exists and is not empty; choose another folder or --resume it")
        if init_from is not None:
            from testbed.loop import inherited_overrides, init_source
            from testbed.registry import get_agent

            source, _ = init_source(init_from, get_task(task))
            overrides = inherited_overrides(source, get_agent(agent), overrides) + overrides
        run = resolve(task, agent, seed, overrides, budget, run_dir)
        run.init_from = str(init_from) if init_from is not None else None
    try:  # the rows so far, for the bar; a damaged metrics.csv is rewritten from the checkpoint on resume
        done = runs.read_metrics(run.run_dir) if resume else []
    except UserError:
        done = []
    if done:  # a new budget below what is done would rewrite the run's budget to less than it holds
        last = done[-1]
        for label, given, have in (("--steps", steps, int(last["env_steps"])),
                                   ("--epochs", epochs, int(last["epoch"]))):
            if given is not None and given < have:
                raise UserError(f"--resume {resume}: {label} {given} is below the {have:,} this run has done; give "
                                f"more, or leave {label} out")
    bar = _Progress(run.budget, done)
    with bar.progress:
        rows = run_training(run, resume=resume is not None, on_epoch=bar)
    last = rows[-1] if rows else {}
    console.print(f"run {run.run_dir}: {len(rows)} epochs, {int(last.get('env_steps', 0))} env steps, "
                  f"final test success {last.get('test_success_rate', float('nan')):.2f}")


@app.command(name="eval")
def evaluate_cmd(
    run_dir: Path = typer.Argument(..., help="a run directory written by `testbed train`"),
    episodes: int = typer.Option(10, help="test episodes"),
    video: Path | None = typer.Option(None, help="render episodes offscreen to this .gif or .mp4"),
) -> None:
    """Evaluate a run's checkpoint with the deterministic policy."""
    from testbed import runs
    from testbed.collect import Collector
    from testbed.loop import from_run_dir, load_agent, make_agent, score_episodes

    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    if video is not None:
        from testbed.video import check_output

        check_output(video)  # before evaluating: a bad path is found in a second, not after the work
    run = from_run_dir(run_dir)
    state = runs.load_checkpoint(run_dir)
    agent = make_agent(run)
    load_agent(run, agent, state, f"eval {run_dir}")  # a checkpoint of another task, agent or seed: one line
    with Collector(run.task, min(episodes, run.train_cfg.n_envs), run.train_cfg.n_workers, seed=run.seed + 10_000,
                   record_states=run.spec.needs_states) as c:
        successes, returns, batches = score_episodes(agent, c, episodes)
    console.print(f"{run.task.name} {run.spec.name}: test success {sum(successes) / episodes:.2f}, return "
                  f"{sum(returns) / episodes:.2f} over {episodes} episodes")
    if video is not None:
        from testbed.video import replay, scored, write_clip

        shown = scored(batches)
        frames, _ = replay(run.task, shown)
        write_clip(frames, video)
        about = ", ".join(f"reset seed {int(ep.seeds[i])} (success {ep.success[i, -1]:.0f})" for ep, i in shown)
        console.print(f"wrote {video} ({len(frames)} frames): the first {len(shown)} episodes scored above, {about}")


@app.command()
def export(
    run_dir: Path = typer.Argument(..., help="a run directory written by `testbed train`"),
    out: Path = typer.Option(..., help="the policy file to write (must not exist), e.g. policy.pt"),
) -> None:
    """Write a run's policy (its config and what acting needs, no replay or optimisers) into one file that
    `testbed.load_policy(FILE).predict(obs)` reads."""
    from testbed.policy import export as export_policy

    export_policy(run_dir, out)
    console.print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): testbed.load_policy({str(out)!r})")


INTERRUPTED = 130
INTERRUPT_HINTS = {
    "train": "interrupted; the run continues from its last finished epoch with `testbed train --resume DIR`",
    "compare": "interrupted; rerun the same `testbed compare` to go on: finished cells are kept, the others "
               "resume from their last finished epoch",
    "tune": "interrupted; rerun the same `testbed tune` to go on: finished trials are kept, a running one is "
            "repeated from its last finished epoch",
    "demos": "interrupted; no dataset was published (a dataset is written whole or not at all)",
}
"""what a Ctrl-C or SIGTERM leaves, per command; the others print plain `interrupted`"""


def interrupt_hint(argv: list[str]) -> str:
    command = next((a for a in argv if not a.startswith("-")), "")
    return INTERRUPT_HINTS.get(command, "interrupted")


def main() -> None:
    """Entry point: run the app, turning a UserError into one line on stderr and exit code 2."""
    load_plugins()  # under stop_now: nothing is written before the command runs
    for name, sub in SUBCOMMANDS.items():
        if isinstance(sub, typer.Typer):
            app.add_typer(sub, name=name)
        else:  # one command, which may take extra field=value arguments
            app.command(name=name, context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(sub)
    try:
        rc = app(standalone_mode=False)  # returns the code of a typer.Exit; typer turns Ctrl-C into 130
        if rc == INTERRUPTED:
            print(interrupt_hint(sys.argv[1:]), file=sys.stderr)
        sys.exit(rc if isinstance(rc, int) else 0)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except OSError as e:  # a path the system refuses (too long, read-only, a file where a folder should be)
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        print(f"error: cannot write or read{where}: {e.strerror or e}", file=sys.stderr)
        sys.exit(2)
    except (typer.Exit, SystemExit) as e:
        sys.exit(getattr(e, "exit_code", getattr(e, "code", 0)))
    except (typer.Abort, KeyboardInterrupt):
        print(interrupt_hint(sys.argv[1:]), file=sys.stderr)
        sys.exit(INTERRUPTED)
    except typer.TyperException as e:  # usage errors of the parser: bad option values, unknown options
        message = e.format_message() if hasattr(e, "format_message") else str(e)
        print(f"error: {' '.join(message.split())}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
