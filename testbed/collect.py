"""Collection of whole episodes from n_envs copies of a task's env, stepped in worker processes.

Workers write observations straight into shared memory and exchange one tiny message per step,
so both cores spend their time in MuJoCo rather than in pickling. With n_workers=0 the envs are
stepped in this process (what a grid runner uses when it runs one job per core).
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from testbed.errors import WorkerDied
from testbed.fastenv import speed_up
from testbed.grasp import check_task, grasp
from testbed.tasks import Task, make_gym_env
from testbed.types import Episodes, Obs, Starts

Policy = Callable[[Obs], np.ndarray]
"""Maps a batched observation to actions (B, A) in [-1, 1]."""


STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
"""What a recorded simulator state holds: everything mj_step reads, so mj_setState replays exactly."""


def state_size(task: Task) -> int:
    env = make_gym_env(task.env_id).unwrapped
    return int(mujoco.mj_stateSize(env.model, STATE_SPEC))


class _Shared:
    """Views of the shared step buffers for n envs: observation, goals, action, reward, success, state."""

    def __init__(self, task: Task, n: int, raw: dict[str, Any] | None = None, ctx: Any = None,
                 n_state: int = 0) -> None:
        shapes = {
            "observation": (n, task.obs_dim),
            "achieved_goal": (n, task.goal_dim),
            "desired_goal": (n, task.goal_dim),
            "action": (n, task.act_dim),
            "reward": (n,),
            "success": (n,),
            "state": (n, n_state),
            "start_on": (n,),
            "start_goal": (n, task.goal_dim),
            "grasp_on": (n,),
        }
        if raw is None:
            make = ctx.RawArray if ctx is not None else (lambda _t, size: bytearray(8 * size))
            raw = {k: make("d", max(1, int(np.prod(s)))) for k, s in shapes.items()}
        self.raw = raw
        self.arrays = {k: np.frombuffer(raw[k], dtype=np.float64)[: int(np.prod(s))].reshape(s)
                       for k, s in shapes.items()}


def clear_warm_start(env: Any) -> None:
    """Zero MuJoCo's solver warm start (qacc_warmstart), which a reset keeps from the episode before: every
    episode then depends on its reset seed and actions alone, so `reset(seed=s)`, this, and the actions
    replay a recorded episode exactly in any env (README, Demonstrations)."""
    data = getattr(env, "data", None)
    if data is not None and hasattr(data, "qacc_warmstart"):
        data.qacc_warmstart[:] = 0.0


class _EnvGroup:
    """The envs with global indices [lo, hi), writing into shared buffers."""

    def __init__(self, task: Task, lo: int, hi: int, shared: _Shared) -> None:
        self.envs = [speed_up(make_gym_env(task.env_id).unwrapped) for _ in range(lo, hi)]
        self.lo, self.hi, self.a = lo, hi, shared.arrays
        self.record = shared.arrays["state"].shape[1] > 0

    def _write(self, i: int, obs: dict[str, np.ndarray]) -> None:
        for key in ("observation", "achieved_goal", "desired_goal"):
            self.a[key][i] = obs[key]
        if self.record:
            env = self.envs[i - self.lo]
            mujoco.mj_getState(env.model, env.data, self.a["state"][i], STATE_SPEC)

    def reset(self, seeds: np.ndarray) -> None:
        """Reset every env from its seed; where start_on is set, then restore the state in the state buffer
        and pursue the goal in start_goal (a reset to a demo state); else where grasp_on is set, put the
        object in the closed gripper (testbed/grasp.py)."""
        for j, env in enumerate(self.envs):
            i = self.lo + j
            obs, _ = env.reset(seed=int(seeds[i]))
            clear_warm_start(env)
            if self.a["start_on"][i]:
                mujoco.mj_setState(env.model, env.data, self.a["state"][i], STATE_SPEC)
                mujoco.mj_forward(env.model, env.data)
                env.goal = self.a["start_goal"][i].copy()
                obs = env._get_obs()
            elif self.a["grasp_on"][i]:
                obs = grasp(env)
            self._write(i, obs)

    def step(self) -> None:
        for j, env in enumerate(self.envs):
            i = self.lo + j
            # float32, the action space's dtype and what datasets store: the env scales the action in its
            # dtype, so a replay of the stored actions computes exactly what the recording did
            obs, reward, _, _, info = env.step(self.a["action"][i].astype(np.float32))
            self._write(i, obs)
            self.a["reward"][i] = reward
            self.a["success"][i] = float(info.get("is_success", 0.0))

    def close(self) -> None:
        for env in self.envs:
            env.close()


SPIN_S = 0.005
"""How long a waiting side polls before it sleeps: a sleeping vCPU takes ~0.5 ms to wake, an env step ~1 ms."""


def _wait(conn: Any, spin: float = SPIN_S) -> Any:
    """Receive from conn, polling for `spin` seconds first, then blocking."""
    deadline = time.perf_counter() + spin
    while not conn.poll() and time.perf_counter() < deadline:
        pass
    return conn.recv()


def _worker(task: Task, lo: int, hi: int, raw: dict[str, Any], n: int, n_state: int, conn: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    group = _EnvGroup(task, lo, hi, _Shared(task, n, raw=raw, n_state=n_state))
    try:
        conn.send("ready")
    except OSError:  # the main process died while this worker started (BrokenPipeError): leave quietly
        group.close()
        return
    spin = SPIN_S
    while True:
        start = time.perf_counter()
        try:
            cmd, arg = _wait(conn, spin)
        except (EOFError, OSError):  # the main process is gone (killed): leave quietly
            group.close()
            return
        # a policy slower than the spin (a planner) gets this core back: block until the waits are short again
        spin = SPIN_S if time.perf_counter() - start < SPIN_S else 0.0
        if cmd == "close":
            group.close()
            conn.send(None)
            return
        if cmd == "cpu":  # this worker's CPU seconds so far, polling included
            conn.send(time.process_time())
            continue
        getattr(group, cmd)(*arg)
        conn.send(None)


class Collector:
    """n_envs envs of one task, split between this process and n_workers worker processes.

    Every episode is reset with a seed drawn from the collector's own generators (one stream for
    training episodes, one for test episodes), so runs are reproducible and episodes replayable.
    With record_states, episodes also carry the simulator state of every step (for demonstrations).
    With grasp_starts=p, each training episode starts with the object in the gripper with probability p
    (drawn from the training stream after its seeds; test episodes never).
    """

    def __init__(self, task: Task, n_envs: int = 2, n_workers: int = 2, seed: int = 0,
                 record_states: bool = False, grasp_starts: float = 0.0) -> None:
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        check_task(task, grasp_starts)
        self.grasp_starts = grasp_starts
        self.task, self.n_envs = task, n_envs
        self.n_workers = min(n_workers, n_envs)
        self.env_steps = 0
        self.rngs = {"train": np.random.default_rng([seed, 1]), "test": np.random.default_rng([seed, 2])}
        ctx = mp.get_context("spawn")
        n_state = state_size(task) if record_states else 0
        self.shared = _Shared(task, n_envs, ctx=ctx if self.n_workers else None, n_state=n_state)
        # this process steps the first share of the envs itself while the workers step theirs,
        # which hides the workers' wake-up latency behind real work
        bounds = np.linspace(0, n_envs, self.n_workers + 2).astype(int) if self.n_workers else np.array([0, n_envs])
        self._local = _EnvGroup(task, 0, int(bounds[1]), self.shared)
        self._conns: list[Any] = []
        self._procs: list[Any] = []
        for lo, hi in zip(bounds[1:-1], bounds[2:]):
            parent, child = ctx.Pipe()
            args = (task, lo, hi, self.shared.raw, n_envs, n_state, child)
            proc = ctx.Process(target=_worker, args=args, daemon=True)
            proc.start()
            child.close()  # only the worker holds its end: if it dies, recv() here raises EOFError
            self._conns.append(parent)
            self._procs.append(proc)
        for i in range(len(self._conns)):
            self._receive(i)

    def _receive(self, i: int) -> Any:
        """Worker i's reply; a WorkerDied naming how it ended if it died instead of answering."""
        try:
            return _wait(self._conns[i])
        except (EOFError, ConnectionResetError):
            self._procs[i].join(timeout=5)
            code = self._procs[i].exitcode
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            raise WorkerDied(f"collector worker {i} died ({how}); what it was collecting is lost: run the "
                             "command again to go on") from None

    def _send(self, cmd: str, *arg: Any) -> None:
        """Send cmd to every worker; a WorkerDied naming the one that is gone."""
        for i, conn in enumerate(self._conns):
            try:
                conn.send((cmd, arg))
            except (BrokenPipeError, ConnectionResetError):
                self._receive(i)  # raises the error that names the dead worker

    def _call(self, cmd: str, *arg: Any) -> None:
        self._send(cmd, *arg)
        getattr(self._local, cmd)(*arg)
        for i in range(len(self._conns)):
            self._receive(i)

    def _obs(self) -> dict[str, np.ndarray]:
        """What the policy sees; with record_states also "state" (B, S) float64, the MuJoCo state."""
        a = self.shared.arrays
        obs = {k: a[k].astype(np.float32) for k in ("observation", "achieved_goal", "desired_goal")}
        if a["state"].shape[1]:
            obs["state"] = a["state"].copy()
        return obs

    def rollout(self, policy: Policy, stream: str = "train", seeds: np.ndarray | None = None,
                starts: Starts | None = None) -> Episodes:
        """One full episode in every env, acting with `policy`. Counts env steps of the train stream.
        With `starts` (needs record_states), the envs it marks begin from its states and goals."""
        t_max, task = self.task.horizon, self.task
        b = self.n_envs
        seeds = self.rngs[stream].integers(0, 2**31 - 1, size=b) if seeds is None else np.asarray(seeds)
        on = self.shared.arrays["start_on"]
        on[:] = 0.0
        if starts is not None and starts.on.any():
            if not self.shared.arrays["state"].shape[1]:
                raise ValueError("starts need a collector with record_states=True")
            on[:] = starts.on
            self.shared.arrays["state"][starts.on] = starts.states[starts.on]
            self.shared.arrays["start_goal"][starts.on] = starts.goals[starts.on]
        grasp_on = self.shared.arrays["grasp_on"]
        grasp_on[:] = 0.0
        if stream == "train" and self.grasp_starts:
            grasp_on[:] = self.rngs["train"].random(b) < self.grasp_starts
        self._call("reset", seeds)
        obs = np.zeros((b, t_max + 1, task.obs_dim), np.float32)
        ach = np.zeros((b, t_max + 1, task.goal_dim), np.float32)
        des = np.zeros((b, t_max, task.goal_dim), np.float32)
        act = np.zeros((b, t_max, task.act_dim), np.float32)
        rew = np.zeros((b, t_max), np.float32)
        suc = np.zeros((b, t_max), np.float32)
        a_shared = self.shared.arrays
        states = np.zeros((b, t_max + 1, a_shared["state"].shape[1])) if a_shared["state"].shape[1] else None
        o = self._obs()
        for t in range(t_max):
            obs[:, t], ach[:, t], des[:, t] = o["observation"], o["achieved_goal"], o["desired_goal"]
            if states is not None:
                states[:, t] = a_shared["state"]
            o["step"] = np.full(b, t)  # steps into the episode: 0 tells the policy an episode starts
            action = np.clip(np.asarray(policy(o), np.float32), -1.0, 1.0)
            act[:, t] = action
            a_shared["action"][:] = action
            self._call("step")
            o = self._obs()
            rew[:, t], suc[:, t] = a_shared["reward"], a_shared["success"]
        obs[:, t_max], ach[:, t_max] = o["observation"], o["achieved_goal"]
        if states is not None:
            states[:, t_max] = a_shared["state"]
        if stream == "train":
            self.env_steps += b * t_max
        return Episodes(obs, ach, des, act, rew, suc, seeds, states)

    def worker_cpu_s(self) -> float:
        """CPU seconds the worker processes have spent so far (0.0 without workers): with this process's own,
        the CPU a run costs."""
        self._send("cpu")
        return float(sum(self._receive(i) for i in range(len(self._conns))))

    def state_dict(self) -> dict[str, Any]:
        return {"env_steps": self.env_steps, "rngs": {k: r.bit_generator.state for k, r in self.rngs.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env_steps = int(state["env_steps"])
        for k, s in state["rngs"].items():
            self.rngs[k].bit_generator.state = s

    def close(self) -> None:
        self._local.close()
        for conn in self._conns:
            try:
                conn.send(("close", ()))
                conn.recv()
            except (BrokenPipeError, EOFError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)

    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
