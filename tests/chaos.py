"""Kill anywhere (issue 29 item 6): a command killed with SIGKILL at random moments and rerun after each kill
must end as if it had never been killed, with no process and no temp file left behind. Two drills:

- grid_drill: a small `testbed compare` grid (ddpg_her and ppo x 2 seeds on FetchReach); each kill hits the
  driver or one of its cells; at the end every run's metrics.csv equals an uninterrupted run's (all columns
  but wall_s and cpu_s), and after every kill each run's rows are a prefix of those.
- collect_drill: a scripted `testbed demos collect` into a private Minari store; each kill hits the command
  or its collector worker; after it the dataset is absent or whole (the uninterrupted run's checksums, every
  episode replays exactly), and the last rerun writes it whole.

The kill moments and victims are seeded random draws. Half the kills come at a random time within the
expected duration of the attempt, worked out from an uninterrupted reference run; the other half wait for
the work itself (a cell training, the dataset's staging folder) and come within a span of it, so kills land
in start-up, in training and in the final writes alike. Every process a drill starts carries CHAOS_TAG in
its environment, which its children inherit: a process left over is one that still carries it, whoever its
parent is now.

Used by tests/cli/test_chaos.py (the suite) and bench/chaos.py (the figures).
"""

from __future__ import annotations

import contextlib
import csv
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from demos import dataset as ds
from demos.dataset import STAGING, staging_prefix
from testbed.errors import UserError
from testbed.tasks import get_task

REPO = Path(__file__).resolve().parent.parent
GRID = """summary = "chaos: a small grid killed anywhere"
tasks = ["FetchReach"]
agents = ["ddpg_her", "ppo"]
seeds = [0, 1]
steps = 600
eval_every = 200
n_test = 2
[agent_overrides]
ddpg_her = ["n_cycles=1", "n_batches=5"]
ppo = ["n_cycles=1", "rollouts_per_cycle=1", "update_epochs=2"]
"""
"""6 epochs of 100 env steps per cell, a checkpoint after each and a test after every second one (so a resume
also starts from a checkpoint whose row is still to come)"""
TIMED = ("wall_s", "cpu_s")
"""metrics columns that measure time, not learning: left out of the comparison"""
CHAOS_TAG = "TESTBED_CHAOS_TAG"
"""the environment variable that marks every process a drill started, and their children"""
DATASET = "fetch-reach/scripted-v0"


@dataclass
class Drill:
    """What a drill did and found; `problems` is empty when every check held."""

    kills: list[tuple[str, str, float]] = field(default_factory=list)
    """(victim, what the command was doing, seconds into its attempt) of each kill"""
    finished_early: int = 0
    """attempts that ended before their kill moment (checked whole, then given work again)"""
    problems: list[str] = field(default_factory=list)
    reference_s: float = 0.0
    """seconds of the uninterrupted reference run"""
    seconds: float = 0.0
    """seconds of the whole drill, reference included"""

    def summary(self, what: str) -> str:
        victims, phases = Counter(k[0] for k in self.kills), Counter(k[1] for k in self.kills)
        return (f"{what}: {len(self.kills)} kills (of {dict(victims)}; while {dict(phases)}; at {self.kill_s():.1f} s "
                f"into an attempt on average), {self.finished_early} attempts finished before their kill; reference "
                f"{self.reference_s:.0f} s, {self.seconds:.0f} s in all; "
                f"{'all recovered' if not self.problems else 'PROBLEMS: ' + '; '.join(self.problems)}")

    def kill_s(self) -> float:
        """The mean seconds from an attempt's start to its kill."""
        return sum(k[2] for k in self.kills) / max(len(self.kills), 1)


# ---- processes


def _stat(pid: int | str) -> list[str]:
    """The fields of /proc/pid/stat after the command name (state first, then ppid); [] if it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return []


def tagged(tag: str) -> list[int]:
    """Live processes (not zombies) whose environment holds CHAOS_TAG=tag."""
    needle = f"{CHAOS_TAG}={tag}\0".encode()
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and int(p.name) != os.getpid():
            try:
                env = (p / "environ").read_bytes()
            except OSError:
                continue
            if needle in env and _stat(p.name)[:1] not in ([], ["Z"]):
                out.append(int(p.name))
    return out


def children(pid: int) -> list[int]:
    """The worker processes pid started (multiprocessing's spawned children, not its resource tracker)."""
    out = []
    for p in Path("/proc").iterdir():
        fields = _stat(p.name) if p.name.isdigit() else []
        if len(fields) > 1 and fields[0] != "Z" and int(fields[1]) == pid:
            with contextlib.suppress(OSError):
                cmd = (p / "cmdline").read_bytes()
                if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
                    out.append(int(p.name))
    return out


def settle(tag: str, timeout: float, problems: list[str], when: str) -> None:
    """Wait until no process carries tag; those still there after timeout are a problem (and are killed)."""
    deadline = time.monotonic() + timeout
    while (left := tagged(tag)) and time.monotonic() < deadline:
        time.sleep(0.1)
    if left:
        problems.append(f"{when}: {len(left)} processes left ({', '.join(_cmd(p) for p in left)})")
        for pid in left:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


def _cmd(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:80]
    except OSError:
        return str(pid)


def start(args: list[str], tag: str, log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """The testbed CLI with args, tagged, its output in log (a pipe nobody reads could fill and block it)."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), CHAOS_TAG: tag, **(env or {})}
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        return subprocess.Popen([sys.executable, "-m", "testbed.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                                cwd=REPO, env=env)


def ended(proc: subprocess.Popen, seconds: float) -> bool:
    """Whether proc ends within seconds."""
    try:
        proc.wait(seconds)
        return True
    except subprocess.TimeoutExpired:
        return False


def leftovers(root: Path) -> list[Path]:
    """Temp files of atomic writes and staging folders under root."""
    return [p for p in root.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(STAGING)]


# ---- the grid


def metrics(out: Path) -> dict[str, list[dict[str, str]]]:
    """Each run's metrics.csv rows without the TIMED columns, by run folder name."""
    runs = {}
    for path in sorted(out.glob("runs/*/metrics.csv")):
        with open(path) as f:
            runs[path.parent.name] = [{k: v for k, v in r.items() if k not in TIMED} for r in csv.DictReader(f)]
    return runs


def training(out: Path) -> set[int]:
    """The pids holding a run folder's lock under out now (cells inside `train`), from the kernel's locks."""
    inodes = set()
    for lock in out.glob("runs/*/.lock"):
        with contextlib.suppress(OSError):
            inodes.add(str(lock.stat().st_ino))
    try:  # a line: "1: FLOCK  ADVISORY  WRITE <pid> <major>:<minor>:<inode> 0 EOF"
        held = [line.split() for line in Path("/proc/locks").read_text().splitlines()]
    except OSError:
        return set()
    return {int(f[4]) for f in held if len(f) > 5 and f[1] == "FLOCK" and f[5].rsplit(":", 1)[-1] in inodes}


def _test_s(path: Path) -> float:
    """The mean seconds between two tests of the run whose metrics.csv is at path."""
    with open(path) as f:
        walls = [float(r["wall_s"]) for r in csv.DictReader(f)]
    return walls[-1] / len(walls)


def grid_drill(root: Path, kills: int = 20, seed: int = 0, grid: str = GRID) -> Drill:
    """SIGKILL `testbed compare --grid` (the driver or a cell) `kills` times, rerunning after each, under root.

    While cells have work left, even kills wait until a cell of the attempt trains, then come within the time
    between two of its tests (an epoch or two and their checkpoints), so a share of kills lands in training
    whatever the start-up costs; the others come at a random moment within the expected duration of the
    attempt (its start-up, as long as the reference's, then what is left to train). An attempt that ends
    before its kill is checked against the reference, then one of its cells (chosen at random) is deleted so
    that the next attempt has work again."""
    rng, drill, t0 = random.Random(seed), Drill(), time.perf_counter()
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    (root / "grid.toml").write_text(grid)
    tag = f"{root.resolve()}-{os.getpid()}"
    logs: list[Path] = []

    def compare(out: Path) -> subprocess.Popen:
        logs.append(root / "logs" / f"{len(logs) + 1}.log")
        return start(["compare", "--grid", str(root / "grid.toml"), "--out", str(out)], tag, logs[-1])

    # the reference, and when its cells began (each writes its lock file once) and when the last row came
    began = time.time()
    if compare(root / "ref").wait(600) != 0:
        drill.problems.append(f"the reference run failed: {logs[-1].read_text()[-500:]}")
        return drill
    drill.reference_s = time.time() - began
    want = metrics(root / "ref")
    cells_s = min(p.stat().st_mtime for p in (root / "ref").glob("runs/*/.lock")) - began
    trained_s = max(p.stat().st_mtime for p in (root / "ref").glob("runs/*/metrics.csv")) - began
    rows = sum(map(len, want.values()))
    test_s = max(_test_s(p) for p in (root / "ref").glob("runs/*/metrics.csv"))  # of the slowest cell
    chaos = root / "chaos"

    while len(drill.kills) < kills:
        left = 1 - sum(map(len, metrics(chaos).values())) / rows
        in_training = len(drill.kills) % 2 == 0 and left > 0
        at = rng.uniform(0, test_s) if in_training else rng.uniform(0.3, cells_s + left * (trained_s - cells_s))
        pick, which = rng.random(), rng.random()
        proc, started = compare(chaos), time.perf_counter()
        deadline = time.monotonic() + 300
        while in_training and proc.poll() is None and time.monotonic() < deadline and \
                not ((held := training(chaos)) and held & set(children(proc.pid))):  # a lock held by its cell
            time.sleep(0.02)
        if ended(proc, at):  # the grid is done: check it, then delete a cell to have something to kill
            if proc.returncode != 0 or metrics(chaos) != want:
                drill.problems.append(f"attempt {len(logs)} ended with rc {proc.returncode} or other metrics")
            drill.finished_early += 1
            shutil.rmtree(sorted(chaos.glob("runs/*"))[int(which * len(want))])
            continue
        cells = children(proc.pid)
        victim = cells[int(which * len(cells))] if cells and pick < 0.5 else proc.pid
        phase = ("training" if training(chaos) & set(cells) else "after training" if metrics(chaos) == want
                 else "cell start-up" if cells else "start-up")
        os.kill(victim, signal.SIGKILL)
        drill.kills.append(("driver" if victim == proc.pid else "cell", phase, time.perf_counter() - started))
        if not ended(proc, 120):  # a dead cell fails the grid: the driver reports it and ends by itself
            drill.problems.append(f"kill {len(drill.kills)}: the driver did not end after its cell was killed")
            proc.kill()
        settle(tag, 60, drill.problems, f"kill {len(drill.kills)} {drill.kills[-1]}")
        if any(got != want.get(name, [])[:len(got)] for name, got in metrics(chaos).items()):
            drill.problems.append(f"kill {len(drill.kills)}: metrics differ from the reference's")
    if compare(chaos).wait(600) != 0:
        drill.problems.append(f"the last rerun failed: {logs[-1].read_text()[-500:]}")
    if metrics(chaos) != want:
        drill.problems.append("the results differ from the uninterrupted run's")
    settle(tag, 30, drill.problems, "the end")
    if left_over := leftovers(chaos):
        drill.problems.append(f"temp files left: {', '.join(str(p.relative_to(chaos)) for p in left_over)}")
    drill.seconds = time.perf_counter() - t0
    return drill


# ---- demos collect


@contextlib.contextmanager
def store(path: Path) -> Iterator[None]:
    """MINARI_DATASETS_PATH=path in this process for the block."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def dataset_state(path: Path, digests: str | None, episodes: int) -> str:
    """'absent', 'whole' (it has the given checksums and replays exactly) or why it is neither."""
    with store(path):
        if broken := ds.unlisted():
            return f"broken: {broken} is a folder Minari does not list"
        if DATASET not in ds.local_ids():
            return "absent"
        try:
            data = ds.load(DATASET)
            good, total, _ = ds.verify(data, get_task("FetchReach"))
            sums = data.storage.metadata.get("testbed_sha256")
        except UserError as e:
            return f"broken: {e}"
        if digests is not None and sums != digests:
            return "broken: other episodes than the uninterrupted run's"
        return "whole" if good == total == episodes else f"broken: {good}/{total} of {episodes} episodes replay"


def collect_drill(root: Path, kills: int = 6, seed: int = 0, episodes: int = 16) -> Drill:
    """SIGKILL `testbed demos collect` (the command or its collector worker) `kills` times under root: after
    each kill the dataset is absent or whole; a whole one is deleted so that the next attempt writes it again.
    Even kills come at a random moment within the reference run's duration; odd ones wait for the attempt's
    staging folder, then come within 1.5 times the reference's write (so they land in the write and publish)."""
    rng, drill, t0 = random.Random(seed), Drill(), time.perf_counter()
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    tag = f"{root.resolve()}-{os.getpid()}"
    logs: list[Path] = []

    def collect(path: Path) -> subprocess.Popen:
        logs.append(root / "logs" / f"{len(logs) + 1}.log")
        return start(["demos", "collect", "--task", "FetchReach", "--episodes", str(episodes)], tag, logs[-1],
                     env={"MINARI_DATASETS_PATH": str(path)})

    began = time.time()
    if collect(root / "ref").wait(600) != 0:
        drill.problems.append(f"the reference run failed: {logs[-1].read_text()[-500:]}")
        return drill
    drill.reference_s = time.time() - began
    # the dataset folder's mtime: its data folder was made (the write began); its namespace's: it was moved in
    write_s = (root / "ref" / DATASET).parent.stat().st_mtime - (root / "ref" / DATASET).stat().st_mtime
    with store(root / "ref"):
        digests = ds.load(DATASET).storage.metadata["testbed_sha256"]

    chaos = root / "chaos"
    while len(drill.kills) < kills:
        in_write = len(drill.kills) % 2 == 1
        at = rng.uniform(0, 1.5 * write_s) if in_write else rng.uniform(0.3, drill.reference_s)
        pick = rng.random()
        proc, started = collect(chaos), time.perf_counter()
        deadline = time.monotonic() + 300
        while in_write and proc.poll() is None and time.monotonic() < deadline and \
                not list(chaos.glob(f"{staging_prefix(proc.pid)}*")):
            time.sleep(0.005)
        if ended(proc, at):
            state = dataset_state(chaos, digests, episodes)
            if proc.returncode != 0 or state != "whole":
                drill.problems.append(f"attempt {len(logs)} ended with rc {proc.returncode}, dataset {state}")
            drill.finished_early += 1
            shutil.rmtree(chaos / DATASET, ignore_errors=True)
            continue
        workers = children(proc.pid)
        victim = workers[0] if workers and pick < 0.5 else proc.pid
        staged = list(chaos.glob(f"{staging_prefix(proc.pid)}*"))
        phase = ("after publish" if (chaos / DATASET).exists() else "write" if staged
                 else "collecting" if workers else "start-up")
        os.kill(victim, signal.SIGKILL)
        drill.kills.append(("collect" if victim == proc.pid else "worker", phase, time.perf_counter() - started))
        if not ended(proc, 60):  # a dead worker fails the command: it says so and ends by itself
            drill.problems.append(f"kill {len(drill.kills)}: collect did not end after its worker was killed")
            proc.kill()
        settle(tag, 30, drill.problems, f"kill {len(drill.kills)} {drill.kills[-1]}")
        if (state := dataset_state(chaos, digests, episodes)) not in ("absent", "whole"):
            drill.problems.append(f"kill {len(drill.kills)} {drill.kills[-1]}: dataset {state}")
        shutil.rmtree(chaos / DATASET, ignore_errors=True)  # a whole one: the next attempt writes it again
    if collect(chaos).wait(600) != 0:
        drill.problems.append(f"the last rerun failed: {logs[-1].read_text()[-500:]}")
    if (state := dataset_state(chaos, digests, episodes)) != "whole":
        drill.problems.append(f"after the last rerun the dataset is {state}")
    settle(tag, 30, drill.problems, "the end")
    if left_over := leftovers(chaos):
        drill.problems.append(f"temp files left: {', '.join(str(p.relative_to(chaos)) for p in left_over)}")
    drill.seconds = time.perf_counter() - t0
    return drill
