"""The real simulator as a world model: the MuJoCo integration state is the "observation".

`MujocoModel.step(state (B, S), action (B, A))` reproduces the env's own `step` from each state:
  Fetch: mocap <- the gripper body's current pose + (0.05 * action[:3], quat [1, 0, 1, 0]); the
         gripper's position actuators (PickAndPlace) get ctrl = finger qpos + action[3]; n_substeps
         mj_step; then, where the gripper is blocked (Reach, Push, Slide), the finger joints are set
         to 0, as MujocoFetchEnv._step_callback does (its mj_forward changes nothing the integration
         state holds, so it is skipped; mj_kinematics recomputes the pose at the next step).
  Hand:  ctrl = clip(centre + action * half range) of actuator_ctrlrange; n_substeps mj_step.
Each sample is mj_setState / apply / mj_step / mj_getState on a per-thread scratch MjData; MuJoCo
releases the GIL inside mj_step, so `nthread` Python threads step in parallel, as fast as
mujoco.rollout on the same work (bench/model_speed.py). mujoco.rollout would need one call per env
step anyway (the Fetch mocap target depends on the pose at every step), and its output state lacks
qacc_warmstart, so chained calls would not replay the env bit for bit.

Exact for Reach/Push/Slide and the Hand tasks. PickAndPlace (gripper not blocked) has no
mj_forward after its step, so the env reads the gripper pose (for the next mocap target and for its
observation) from the kinematics of the state one substep before the step's end; that pose is not
part of the integration state, and this model uses the current one instead (a one-substep lag).

Shapes: B batch, S = mj_stateSize(model, STATE_SPEC), A action, G goal. States are float64; step
and achieved return obs's dtype (pass float64 to stay exact).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated, Any

import mujoco
import numpy as np
import torch
from torch import Tensor

from testbed.collect import STATE_SPEC
from testbed.config import between, config_class
from testbed.errors import UserError
from testbed.protocols import FitStats, Transitions
from testbed.tasks import Task, make_gym_env
from world_models.common import require_gripper

_QUAT_DELTA = np.array([1.0, 0.0, 1.0, 0.0])  # fetch_env._set_action's fixed rotation, added to the quat


@config_class
class MujocoModelConfig:
    """Settings of the ground-truth simulator model."""

    nthread: Annotated[int, between(1, 256)] = 2
    """threads stepping a batch in parallel (each with its own scratch MjData)"""
    chunks_per_thread: Annotated[int, between(1, 1_000)] = 4
    """a batch is cut into nthread * chunks_per_thread pieces so uneven contact costs balance out"""


def state_of(env: Any) -> np.ndarray:
    """The MuJoCo integration state of a (wrapped or unwrapped) env, (S,) float64."""
    u = getattr(env, "unwrapped", env)
    out = np.empty(mujoco.mj_stateSize(u.model, STATE_SPEC))
    mujoco.mj_getState(u.model, u.data, out, STATE_SPEC)
    return out


def state_offset(model: Any, component: int, spec: int = STATE_SPEC) -> int:
    """Where mjtState `component` starts inside a state vector of `spec` (components are stored in bit order)."""
    off, bit, component, spec = 0, 1, int(component), int(spec)
    while bit < component:
        if spec & bit:
            off += mujoco.mj_stateSize(model, bit)
        bit <<= 1
    return off


def _joint_qposadr(model: Any, name: str) -> int:
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if j < 0:
        raise ValueError(f"joint {name!r} not in the model")
    return int(model.jnt_qposadr[j])


class MujocoModel:
    """The task's simulator behind the WorldModel protocol, over integration states; see the module docstring."""

    dtype = torch.float64
    deterministic = True
    uses_state = True
    """its observations are simulator states (S,), not the task's flat observation"""

    def __init__(self, task: Task, cfg: MujocoModelConfig | None = None, seed: int = 0) -> None:
        if task.family not in ("fetch", "hand") or (task.family == "hand" and not task.pose_goal):
            raise UserError(f"the mujoco model supports the Fetch and Hand manipulation tasks, not {task.name!r}")
        self.task, self.cfg = task, cfg or MujocoModelConfig()
        self.env = make_gym_env(task.env_id).unwrapped  # its model carries the env's setup (mocap welds)
        m = self.model = self.env.model
        self.n_substeps = int(self.env.n_substeps)
        self.state_dim = int(mujoco.mj_stateSize(m, STATE_SPEC))
        self.act_dim = task.act_dim
        self._qpos0 = state_offset(m, mujoco.mjtState.mjSTATE_QPOS)
        self._local = threading.local()
        self._pool = ThreadPoolExecutor(self.cfg.nthread) if self.cfg.nthread > 1 else None
        if task.family == "fetch":
            self._init_fetch()
        else:
            if getattr(self.env, "relative_control", False):
                raise UserError("the mujoco model does not support relative_control hand envs")
            lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
            self._ctrl_lo, self._ctrl_hi = lo, hi
            self._ctrl_range, self._ctrl_centre = (hi - lo) / 2.0, (hi + lo) / 2.0
            self._object_qpos = _joint_qposadr(m, "object:joint")

    def _init_fetch(self) -> None:
        m = self.model
        welds = [(int(a), int(b)) for t, a, b in zip(m.eq_type, m.eq_obj1id, m.eq_obj2id)
                 if t == mujoco.mjtEq.mjEQ_WELD]
        if m.nmocap != 1 or len(welds) != 1:
            raise ValueError("expected one mocap body welded to the gripper")
        a, b = welds[0]
        self._mocap, self._body = (int(m.body_mocapid[a]), b) if m.body_mocapid[a] >= 0 else (int(m.body_mocapid[b]), a)
        self._block = bool(self.env.block_gripper)
        self._fingers = [_joint_qposadr(m, f"robot0:{s}_gripper_finger_joint") for s in ("l", "r")]
        self._ctrl_qpos = [None if m.actuator_biastype[i] == 0 else int(m.jnt_qposadr[m.actuator_trnid[i, 0]])
                           for i in range(m.nu)]
        grip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "robot0:grip")
        obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "object0") if self.env.has_object else grip
        self._sites = {"gripper": grip, "achieved": obj}

    # the simulator ------------------------------------------------------------------------------
    def _scratch(self) -> tuple[Any, dict[str, np.ndarray]]:
        """This thread's scratch MjData and views into it (views stay valid: MjData buffers never move)."""
        cached = getattr(self._local, "scratch", None)
        if cached is None:
            d = mujoco.MjData(self.model)
            views = {"ctrl": d.ctrl, "qpos": d.qpos}
            if self.task.family == "fetch":
                views.update(xpos=d.xpos[self._body], xquat=d.xquat[self._body], mocap_pos=d.mocap_pos[self._mocap],
                             mocap_quat=d.mocap_quat[self._mocap],
                             **{k: d.site_xpos[i] for k, i in self._sites.items()})
            cached = self._local.scratch = (d, views)
        return cached

    def _apply(self, d: Any, v: dict[str, np.ndarray], a: np.ndarray) -> None:
        """The env's _set_action on scratch data d (views v) holding the current state."""
        if self.task.family == "hand":
            np.clip(self._ctrl_centre + a * self._ctrl_range, self._ctrl_lo, self._ctrl_hi, out=v["ctrl"])
            return
        mujoco.mj_kinematics(self.model, d)  # the pose the env's data holds after its last mj_forward
        np.add(v["xpos"], a[:3] * 0.05, out=v["mocap_pos"])
        np.add(v["xquat"], _QUAT_DELTA, out=v["mocap_quat"])
        g = 0.0 if self._block else a[3]
        for i, adr in enumerate(self._ctrl_qpos):
            v["ctrl"][i] = g if adr is None else v["qpos"][adr] + g

    def _step_chunk(self, states: np.ndarray, actions: np.ndarray, out: np.ndarray) -> None:
        m, (d, v) = self.model, self._scratch()
        block = self.task.family == "fetch" and self._block
        for i in range(len(states)):
            mujoco.mj_setState(m, d, states[i], STATE_SPEC)
            self._apply(d, v, actions[i])
            mujoco.mj_step(m, d, nstep=self.n_substeps)
            if block:  # the env's _step_callback; its mj_forward changes nothing in the integration state
                v["qpos"][self._fingers] = 0.0
            mujoco.mj_getState(m, d, out[i], STATE_SPEC)

    def _site_chunk(self, states: np.ndarray, out: np.ndarray, site: str) -> None:
        m, (d, v) = self.model, self._scratch()
        for i in range(len(states)):
            mujoco.mj_setState(m, d, states[i], STATE_SPEC)
            mujoco.mj_kinematics(m, d)
            out[i] = v[site]

    def _parallel(self, fn: Any, n: int, *arrays: np.ndarray) -> None:
        """fn(*(a[lo:hi] for a in arrays)) over contiguous pieces of range(n), on the thread pool."""
        pieces = 1 if self._pool is None else min(n, self.cfg.nthread * self.cfg.chunks_per_thread)
        bounds = np.linspace(0, n, pieces + 1).astype(int)
        jobs = [tuple(a[lo:hi] for a in arrays) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
        if self._pool is None or len(jobs) == 1:
            for job in jobs:
                fn(*job)
        else:
            for f in [self._pool.submit(fn, *job) for job in jobs]:
                f.result()

    # the WorldModel protocol --------------------------------------------------------------------
    def fit(self, data: Transitions) -> FitStats:
        """Nothing to learn."""
        return FitStats(0, 0.0, 0.0, 0.0)

    def step(self, obs: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """states (B, S), actions (B, A) (clipped to [-1, 1]) -> next states (B, S), in obs's dtype."""
        if obs.ndim != 2 or obs.shape[1] != self.state_dim or action.shape != (obs.shape[0], self.act_dim):
            raise ValueError(f"step expects states (B, {self.state_dim}) and actions (B, {self.act_dim}); "
                             f"got {tuple(obs.shape)} and {tuple(action.shape)}")
        states = np.ascontiguousarray(obs.detach().cpu().numpy(), np.float64)
        actions = np.clip(np.asarray(action.detach().cpu().numpy(), np.float64), -1.0, 1.0)
        out = np.empty_like(states)
        self._parallel(self._step_chunk, len(states), states, actions, out)
        return torch.from_numpy(out).to(obs.dtype)

    def achieved(self, obs: Tensor) -> Tensor:
        """The env's achieved goal of states (..., S) -> (..., G): Hand the object's qpos (xyz + quat),
        Fetch the object site's position (the grip site's on Reach)."""
        if self.task.family == "hand":
            lo = self._qpos0 + self._object_qpos
            return obs[..., lo:lo + 7]
        return self._site(obs, "achieved")

    def gripper(self, obs: Tensor) -> Tensor:
        """The Fetch grip site's position in states (..., S) -> (..., 3)."""
        require_gripper(self.task)
        return self._site(obs, "gripper")

    def _site(self, obs: Tensor, site: str) -> Tensor:
        flat = np.ascontiguousarray(obs.detach().cpu().numpy().reshape(-1, self.state_dim), np.float64)
        out = np.empty((len(flat), 3))
        self._parallel(lambda s, o: self._site_chunk(s, o, site), len(flat), flat, out)
        return torch.from_numpy(out).to(obs.dtype).reshape(*obs.shape[:-1], 3)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        self.env.close()
