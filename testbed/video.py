"""Offscreen rendering of a policy to GIF (pillow) or MP4 (imageio-ffmpeg). Needs MUJOCO_GL=egl or osmesa."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from testbed.errors import UserError
from testbed.tasks import Task


def check_output(path: Path) -> None:
    """UserError now, before any evaluating or rendering, if `path` cannot take a video: its extension,
    an existing file, a missing or read-only folder, an .mp4 without imageio-ffmpeg."""
    import os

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


def record(agent: Any, task: Task, path: Path, episodes: int = 2, seed: int = 0) -> int:
    """Render `episodes` deterministic episodes to path (.gif or .mp4); returns the frame count."""
    check_output(path)
    env = task.make_env(render_mode="rgb_array")
    frames = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            frames.append(env.render())
            for _ in range(task.horizon):
                action = agent.act({k: v[None].astype(np.float32) for k, v in obs.items()}, explore=False)[0]
                obs, *_ = env.step(action)
                frames.append(env.render())
    except Exception as e:  # a missing GL backend shows up here
        raise UserError(f"offscreen rendering failed ({e}); set MUJOCO_GL=egl (Mesa EGL) or osmesa") from None
    finally:
        env.close()
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0)
    else:
        import imageio.v2 as imageio

        imageio.mimwrite(path, frames, fps=25)
    return len(frames)
