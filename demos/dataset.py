"""Demonstrations as real Minari datasets: write, read, list, and replay-verify.

Datasets live in $MINARI_DATASETS_PATH (default ~/.minari/datasets) with ids like
`fetch-push/scripted-v0`. Observations are kept whole as dicts (observation, achieved_goal,
desired_goal), so HER can relabel demos; each episode keeps its reset seed, and its infos hold the
env's is_success and the MuJoCo integration state of every step, so it can be replayed exactly. Demos
collected with action noise also keep the expert's own noise-free action of every step (infos
`expert_action`): the stored actions are the executed ones, so replay stays exact, and bc learns the labels.
Written without minari's DataCollector (which needs jax), from EpisodeBuffers.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import socket
import tempfile
import warnings
from collections.abc import Iterable, Iterator
from importlib.metadata import version
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from testbed.collect import STATE_SPEC, clear_warm_start
from testbed.errors import UserError, why
from testbed.stopping import pid_alive, unwinding
from testbed.tasks import Task
from testbed.types import Episodes

ID_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]*/[a-z0-9][a-z0-9_.-]*-v\d+$")


def default_id(task: Task, expert: str) -> str:
    """fetch-push/scripted-v0 style: the task in kebab case, the expert, version 0."""
    kebab = re.sub(r"(?<!^)(?=[A-Z])", "-", task.name.replace("-dense", "")).lower()
    suffix = "-dense" if task.reward_type == "dense" else ""
    return f"{kebab}{suffix}/{expert}-v0"


def datasets_path() -> str:
    """Where Minari keeps datasets: $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    import os

    return os.environ.get("MINARI_DATASETS_PATH", os.path.expanduser("~/.minari/datasets"))


def local_ids() -> set[str]:
    import minari

    return set(minari.list_local_datasets())


def next_free_id(dataset_id: str) -> str:
    """The same name with the first version number not yet used locally."""
    stem, v = dataset_id.rsplit("-v", 1)
    taken = local_ids()
    n = int(v)
    while f"{stem}-v{n}" in taken:
        n += 1
    return f"{stem}-v{n}"


def check_id(dataset_id: str) -> None:
    """UserError unless dataset_id is one the testbed writes and Minari itself parses (namespace/name-vN;
    Minari wants a namespace of 2+ characters and no dots in the name)."""
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import NAMESPACE_REGEX

    try:
        namespace, _, _ = parse_dataset_id(dataset_id)
        ok = bool(ID_RE.match(dataset_id)) and namespace is not None and NAMESPACE_REGEX.fullmatch(namespace)
    except (ValueError, TypeError):  # minari parses an id without -vN into a version of None, then int()s it
        ok = False
    if not ok:
        raise UserError(f"dataset id {dataset_id!r} must look like namespace/name-v0: lower case, a namespace of "
                        "2+ characters, letters, digits, - and _ (e.g. fetch-push/scripted-v0)")


def check_store() -> None:
    """UserError unless the dataset store is a folder this process can write (checked before collecting)."""
    root = Path(datasets_path())
    probe = root
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if root.exists() and not root.is_dir():
        raise UserError(f"the dataset store {root} is a file, not a folder; set MINARI_DATASETS_PATH to a folder")
    if not os.access(probe, os.W_OK):
        raise UserError(f"the dataset store {root} is not writable; set MINARI_DATASETS_PATH to a folder you own")


def refuse_existing(dataset_id: str) -> None:
    """UserError if dataset_id is malformed or exists locally: datasets are never overwritten."""
    check_id(dataset_id)
    if dataset_id in local_ids():
        raise UserError(f"dataset {dataset_id!r} exists and is never overwritten; next free id: "
                        f"{next_free_id(dataset_id)}")


def write(dataset_id: str, task: Task, episodes: list[Episodes], expert: str, noise: float) -> Any:
    """Create the Minari dataset `dataset_id` from batches of episodes; refuses an id that exists."""
    import minari
    from minari.data_collector import EpisodeBuffer

    refuse_existing(dataset_id)
    buffers, successes = [], []
    for batch in episodes:
        for b in range(batch.actions.shape[0]):
            t = batch.actions.shape[1]
            desired = np.concatenate([batch.desired[b], batch.desired[b, -1:]])
            infos = {"is_success": np.concatenate([[0.0], batch.success[b]])}
            if batch.states is not None:
                infos["state"] = batch.states[b]
            if batch.labels is not None:  # like is_success: row 0 for the reset, row t + 1 for action t
                labels = batch.labels[b].astype(np.float32)
                infos["expert_action"] = np.concatenate([np.zeros_like(labels[:1]), labels])
            buffers.append(EpisodeBuffer(
                id=len(buffers), seed=int(batch.seeds[b]),
                observations={"observation": batch.obs[b].astype(np.float64),
                              "achieved_goal": batch.achieved[b].astype(np.float64),
                              "desired_goal": desired.astype(np.float64)},
                actions=batch.actions[b].astype(np.float32),
                rewards=batch.rewards[b].astype(np.float64).tolist(),
                terminations=[False] * t, truncations=[False] * (t - 1) + [True], infos=infos,
            ))
            successes.append(float(batch.success[b, -1]))
    check_room(sum(b.nbytes for batch in episodes for b in batch if isinstance(b, np.ndarray)))
    with staging_store() as staging, unwinding():  # written aside, moved into place whole: no half dataset
        with warnings.catch_warnings():  # minari asks for an e-mail address and a code permalink
            warnings.simplefilter("ignore", UserWarning)
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=task.env_id, algorithm_name=expert, author="manipulation-testbed",
                description=f"{task.name} demonstrations by {expert} (action noise {noise}), written by the testbed",
            )
        dataset.storage.update_metadata({
            "testbed_sha256": ",".join(episode_digests(dataset.iterate_episodes())),  # metadata holds strings
            "testbed_task": task.name, "testbed_expert": expert, "testbed_noise": noise,
            "testbed_success_rate": float(np.mean(successes)),
            "testbed_versions": {p: version(p) for p in ("mujoco", "gymnasium-robotics", "minari", "numpy")},
        })
        del dataset
        publish(staging, dataset_id)
    return minari.load_dataset(dataset_id)


def check_room(nbytes: int) -> None:
    """UserError before writing if the store's disk lacks room for a dataset of about nbytes of arrays (the
    HDF5 file holds the observations as float64: 1.3x the arrays on FetchReach; 1.5x here, plus a megabyte).
    A full disk inside h5py's write crashes the process, so it is found here instead."""
    root = Path(datasets_path())
    probe = root if root.exists() else next((p for p in root.parents if p.exists()), Path("/"))
    need, free = 3 * nbytes // 2 + (1 << 20), shutil.disk_usage(probe).free
    if need > free:
        raise UserError(f"the dataset store {root} has {free / 2**20:.1f} MB free, the dataset needs about "
                        f"{need / 2**20:.1f} MB; free some space or set MINARI_DATASETS_PATH elsewhere")


STAGING = ".testbed-staging-"
"""Prefix of the hidden folders a dataset is written into before it is moved into the store (Minari
lists no hidden folder, so a killed write's leftover is never shown as a dataset). The folder's name goes on
with its writer's pid@host@: a store shared by several machines (a Ray grid) holds other hosts' writes."""


def staging_prefix(pid: int) -> str:
    """The start of the staging folders' names of process `pid` on this host."""
    return f"{STAGING}{pid}@{socket.gethostname()}@"


@contextlib.contextmanager
def staging_store() -> Iterator[Path]:
    """A private hidden store beside the real one; MINARI_DATASETS_PATH points there inside the block."""
    root = Path(datasets_path())
    drop_leftovers()
    try:
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=staging_prefix(os.getpid()), dir=root))
    except OSError as e:
        raise UserError(f"the dataset store {root} is not writable ({e.strerror}); set MINARI_DATASETS_PATH") from None
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(staging)
    try:
        yield staging
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
        shutil.rmtree(staging, ignore_errors=True)


def publish(staging: Path, dataset_id: str) -> None:
    """Move a dataset written into `staging` into the real store in one rename (with its namespace's
    metadata if the store lacks it); an id taken meanwhile is refused, the staged copy dropped."""
    namespace, name = dataset_id.split("/", 1)
    root = staging.parent
    src, dst = staging / namespace / name, root / namespace / name
    (root / namespace).mkdir(parents=True, exist_ok=True)
    meta = "namespace_metadata.json"
    if (staging / namespace / meta).exists() and not (root / namespace / meta).exists():
        os.rename(staging / namespace / meta, root / namespace / meta)  # moved whole: a kill leaves no half file
    try:
        os.rename(src, dst)  # fails if dst exists and is not empty: never overwritten
    except OSError:
        raise UserError(f"dataset {dataset_id!r} was written by another process meanwhile; nothing overwritten, "
                        f"next free id: {next_free_id(dataset_id)}") from None


def leftovers() -> list[Path]:
    """Staging folders of killed writes in the store: this host's whose pids are gone (another host's pids
    cannot be judged here, so its folders stay; a name without a host is of an older testbed, this host's)."""
    root, here = Path(datasets_path()), socket.gethostname()
    out = []
    for p in root.glob(f"{STAGING}*") if root.is_dir() else []:
        owner = p.name.removeprefix(STAGING)
        pid, host = owner.split("@")[:2] if "@" in owner else (owner.split("-", 1)[0], here)
        if host == here and not (pid.isdigit() and pid_alive(int(pid))):
            out.append(p)
    return out


def drop_leftovers() -> None:
    """Delete the staging folders of killed writes (a SIGKILL runs no finally block, so the next write, or
    the next `demos collect`, clears what one left)."""
    for left in leftovers():
        shutil.rmtree(left, ignore_errors=True)


def unlisted() -> list[str]:
    """Ids of dataset folders in the store that Minari does not list (its metadata.json is empty, cut short
    or missing), so `demos check` names them instead of counting past them."""
    root = Path(datasets_path())
    found = {str(d.parent.relative_to(root)) for d in root.glob("**/data") if d.is_dir()} if root.is_dir() else set()
    return sorted(i for i in found - local_ids() if not i.startswith(STAGING))  # staging: a write under way


def load(dataset_id: str) -> Any:
    """minari.load_dataset, with a UserError for a missing or unreadable dataset."""
    import minari

    if dataset_id not in local_ids():
        raise UserError(f"no local dataset {dataset_id!r}; local datasets: {', '.join(sorted(local_ids())) or 'none'}"
                        " (see `testbed demos list`)")
    try:
        dataset = minari.load_dataset(dataset_id)
        next(iter(dataset.iterate_episodes()))  # the episode data is read lazily: touch it now
        return dataset
    except StopIteration:
        raise UserError(f"dataset {dataset_id!r} holds no episodes; collect it again (`testbed demos collect`)"
                        ) from None
    except Exception as e:  # h5py / json errors of a damaged dataset
        raise UserError(f"dataset {dataset_id!r} is corrupt or unreadable ({why(e)})") from None


def episode_digests(episodes: Iterable[Any]) -> list[str]:
    """One sha256 per episode over its observations, actions, rewards and infos as stored (hex strings)."""
    out = []
    for ep in episodes:
        h = hashlib.sha256()
        obs = ep.observations if isinstance(ep.observations, dict) else {"": ep.observations}
        infos = ep.infos or {}
        for part in (obs, infos):
            for key in sorted(part):
                h.update(np.ascontiguousarray(part[key]).tobytes())
        h.update(np.ascontiguousarray(ep.actions).tobytes())
        h.update(np.ascontiguousarray(ep.rewards, np.float64).tobytes())
        out.append(h.hexdigest())
    return out


def check_digests(dataset: Any, episodes: list[Any]) -> None:
    """UserError naming the first episode whose data differ from the checksums written with the dataset
    (a dataset written elsewhere, without them, passes)."""
    stored = dataset.storage.metadata.get("testbed_sha256")
    if stored is None:
        return
    stored, now = str(stored).split(","), episode_digests(episodes)
    bad = next((i for i, (a, b) in enumerate(zip(now, stored)) if a != b), None)
    if bad is not None or len(now) != len(stored):
        which = f"episode {bad}" if bad is not None else f"{len(now)} episodes where {len(stored)} were written"
        raise UserError(f"dataset {dataset.spec.dataset_id!r} is corrupt: {which} differs from the checksum "
                        "written with it; collect it again (`testbed demos collect`)")


def read_episodes(dataset: Any) -> list[Any]:
    """Every episode of a dataset, read whole; an episode group that is missing or cannot be read (a damaged
    file) is a UserError naming the episode."""
    try:
        return list(dataset.iterate_episodes())
    except Exception:  # h5py's KeyError / OSError of a missing or damaged group: find which one
        for i in range(dataset.total_episodes):
            try:
                list(dataset.iterate_episodes([i]))
            except Exception as e:
                raise UserError(f"dataset {dataset.spec.dataset_id!r} is corrupt: episode {i} cannot be read "
                                f"({why(e)}); collect it again (`testbed demos collect`)") from None
        raise UserError(f"dataset {dataset.spec.dataset_id!r} cannot be read; collect it again") from None


def to_episodes(dataset: Any, task: Task) -> Episodes:
    """Every episode of a Minari dataset for `task` as one Episodes batch (shapes and checksums checked)."""
    spec = dataset.spec.env_spec
    if spec is not None and spec.id != task.env_id:
        raise UserError(f"dataset {dataset.spec.dataset_id!r} is for {spec.id}, not {task.env_id} ({task.name})")
    eps = read_episodes(dataset)
    check_digests(dataset, eps)
    meta = list(dataset.storage.get_episode_metadata(range(dataset.total_episodes)))
    obs, ach, des, act, rew, suc, seeds, states, labels = [], [], [], [], [], [], [], [], []
    for ep in eps:
        o = ep.observations
        if not isinstance(o, dict) or o["observation"].shape[1:] != (task.obs_dim,) or \
                o["achieved_goal"].shape[1:] != (task.goal_dim,) or ep.actions.shape[1:] != (task.act_dim,):
            raise UserError(f"dataset {dataset.spec.dataset_id!r} has other observation or action shapes than "
                            f"{task.name}")
        if ep.actions.shape[0] != task.horizon:
            raise UserError(f"dataset {dataset.spec.dataset_id!r} has an episode of {ep.actions.shape[0]} steps; "
                            f"{task.name} episodes have {task.horizon}")
        obs.append(o["observation"])
        ach.append(o["achieved_goal"])
        des.append(o["desired_goal"][:-1])
        act.append(ep.actions)
        rew.append(ep.rewards)
        info = ep.infos or {}
        suc.append(np.asarray(info.get("is_success", np.zeros(task.horizon + 1)))[1:])
        states.append(info.get("state"))
        labels.append(None if "expert_action" not in info else np.asarray(info["expert_action"])[1:])
        seed = meta[len(seeds)].get("seed")
        seeds.append(-1 if seed is None else int(seed))
    f32 = np.float32
    full = all(s is not None for s in states)  # every episode recorded its MuJoCo states
    labelled = bool(labels) and all(x is not None for x in labels)
    if labelled and any(x.shape != (task.horizon, task.act_dim) for x in labels):
        raise UserError(f"dataset {dataset.spec.dataset_id!r} has expert actions of another shape than its actions")
    return Episodes(np.array(obs, f32), np.array(ach, f32), np.array(des, f32), np.array(act, f32),
                    np.array(rew, f32), np.array(suc, f32), np.array(seeds),
                    np.array(states, np.float64) if full and states else None,
                    np.array(labels, f32) if labelled else None)


def verify(dataset: Any, task: Task, tol: float = 1e-6) -> tuple[int, int, list[int]]:
    """Replay every episode from its reset seed with its actions; (episodes matching, episodes, the indices
    of those that do not).

    The replayer's recipe, which the README gives: one env for all episodes, `reset(seed=episode seed)`,
    the solver's warm start cleared (testbed.collect.clear_warm_start, as the recorder did), then the
    stored (float32) actions. The reset must give the recorded first observation and, where states were recorded, the
    recorded first state. Observations are stored in float32, so they are compared to a relative
    tolerance `tol`; recorded states are float64 and must match to 1e-9.
    """
    eps = read_episodes(dataset)
    check_digests(dataset, eps)
    env = task.make_env().unwrapped
    good, failing = 0, []
    seeds = dataset.storage.get_episode_metadata(range(dataset.total_episodes))
    for i, (ep, meta) in enumerate(zip(eps, seeds)):
        obs, _ = env.reset(seed=int(meta["seed"]))
        clear_warm_start(env)
        ok = np.allclose(obs["observation"], ep.observations["observation"][0], rtol=tol, atol=tol)
        states = (ep.infos or {}).get("state")
        state = np.zeros(mujoco.mj_stateSize(env.model, STATE_SPEC))
        if states is not None:
            mujoco.mj_getState(env.model, env.data, state, STATE_SPEC)
            ok = ok and np.allclose(state, states[0], rtol=0, atol=1e-9)
        for t, a in enumerate(ep.actions):
            if not ok:
                break
            obs, *_ = env.step(a)  # the stored float32 actions, as the collector stepped them
            ok = np.allclose(obs["observation"], ep.observations["observation"][t + 1], rtol=tol, atol=tol)
            if states is not None:
                mujoco.mj_getState(env.model, env.data, state, STATE_SPEC)
                ok = ok and np.allclose(state, states[t + 1], rtol=0, atol=1e-9)
        good += bool(ok)
        failing += [] if ok else [i]
    return good, dataset.total_episodes, failing
