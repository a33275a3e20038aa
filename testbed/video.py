"""Offscreen clips of test episodes as GIF (pillow) or MP4 (imageio-ffmpeg). Needs MUJOCO_GL=egl or osmesa.

A clip shows episodes that were scored: each is replayed from its reset seed and recorded actions, which
reproduce it exactly (testbed/collect.py), so a clip and the success beside it are of the same episodes."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from testbed.collect import clear_warm_start
from testbed.errors import UserError
from testbed.runs import atomic
from testbed.tasks import Task
from testbed.types import Episodes


def check_output(path: Path) -> None:
    """UserError now, before any evaluating or rendering, if `path` cannot take a video: its extension,
    an existing file, a missing or read-only folder, an .mp4 without imageio-ffmpeg."""
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise UserError(f"--video must end in .gif or .mp4, got {path.name!r}")
    if path.exists():
        raise UserError(f"--video {path} already exists; it is not overwritten")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise UserError(f"--video {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UserError(f"--video {path}: the folder {folder} is not writable")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise UserError("--video .mp4 needs `pip install imageio-ffmpeg`; or write a .gif") from None


CLIP_EPISODES = 2
"""test episodes a clip shows"""


def scored(batches: list[Episodes], n: int = CLIP_EPISODES) -> list[tuple[Episodes, int]]:
    """The first n episodes of a test's batches, in the order they were scored: (batch, index in it)."""
    return [(ep, i) for ep in batches for i in range(len(ep.seeds))][:n]


def replay(task: Task, episodes: list[tuple[Episodes, int]]) -> tuple[np.ndarray, list[float]]:
    """The frames of recorded episodes, replayed in a rendering env from each one's reset seed and actions
    (an episode depends on those alone, testbed/collect.py): what was scored, whatever the policy's own
    randomness. Frames (N, H, W, 3) uint8, the first of each episode its reset; and each replayed episode's
    success at its last step (equal to the recorded one: a test checks it)."""
    env = task.make_env(render_mode="rgb_array")
    frames, success = [], []
    try:
        sim = env.unwrapped
        for ep, i in episodes:
            sim.reset(seed=int(ep.seeds[i]))
            clear_warm_start(sim)
            frames.append(sim.render())
            info: dict[str, Any] = {}
            for action in ep.actions[i]:
                *_, info = sim.step(action.astype(np.float32))
                frames.append(sim.render())
            success.append(float(info.get("is_success", 0.0)))
    except Exception as e:  # a missing GL backend shows up here
        raise UserError(f"offscreen rendering failed ({e}); set MUJOCO_GL=egl (Mesa EGL) or osmesa") from None
    finally:
        env.close()
    return np.stack(frames), success


def write_clip(frames: np.ndarray, path: Path) -> None:
    """frames (N, H, W, 3) uint8 to path (.gif or .mp4), written whole or not at all."""
    with atomic(path) as tmp:
        if path.suffix.lower() == ".gif":
            tmp.write_bytes(gif_bytes(frames))
        else:
            import imageio.v2 as imageio

            imageio.mimwrite(tmp, list(frames), fps=25, format="mp4")


def gif_bytes(frames: np.ndarray) -> bytes:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=40, loop=0)
    return buffer.getvalue()


def write_test_clip(task: Task, batches: list[Episodes], folder: Path, env_steps: int) -> np.ndarray:
    """The first test episodes of a test as folder/steps_<env steps>.gif, with a .json beside it naming
    their reset seeds and successes; returns the frames (for TensorBoard)."""
    chosen = scored(batches)
    frames, replayed = replay(task, chosen)
    folder.mkdir(exist_ok=True)
    path = folder / f"steps_{env_steps:09d}.gif"
    write_clip(frames, path)
    about = {"env_steps": env_steps, "reset_seeds": [int(ep.seeds[i]) for ep, i in chosen],
             "success": [float(ep.success[i, -1]) for ep, i in chosen], "replayed_success": replayed}
    with atomic(path.with_suffix(".json")) as tmp:
        tmp.write_text(json.dumps(about) + "\n")
    return frames


def gif_summary(tag: str, frames: np.ndarray) -> Any:
    """A TensorBoard summary showing frames (N, H, W, 3) as an animated image, as add_video shows a clip
    (without the moviepy that add_video needs)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    n, h, w, c = frames.shape
    image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif_bytes(frames))
    return Summary(value=[Summary.Value(tag=tag, image=image)])
