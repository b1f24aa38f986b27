"""Write black-box episodes to a GIF or video: one episode, or several side by side (e.g. different skills in the
same context)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, cast

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

if TYPE_CHECKING:
    from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv

TILE_GAP = 4  # white pixels between two tiled episodes


def tile_episodes(episodes: list[np.ndarray], gap: int = TILE_GAP) -> np.ndarray:
    """Frames of several episodes side by side, each held at its last frame until the longest one ends.

    :param episodes: per episode (F_i, H, W, 3) uint8 frames, all of one H x W
    :param gap: white pixels between two episodes
    :return: (max F_i, H, n W + (n - 1) gap, 3) uint8
    """
    if not episodes:
        raise ValueError("episodes must hold at least one episode's frames")
    shapes = {frames.shape[1:] for frames in episodes}
    if len(shapes) != 1 or any(frames.ndim != 4 for frames in episodes):
        raise ValueError(f"every episode's frames must be (F, H, W, 3) of one size, got {sorted(shapes)}")
    length = max(len(frames) for frames in episodes)
    padded = [np.concatenate([f, np.repeat(f[-1:], length - len(f), axis=0)]) for f in episodes]  # (F, H, W, 3)
    height = padded[0].shape[1]
    white = np.full((length, height, gap, 3), 255, dtype=np.uint8)
    parts = [part for frames in padded for part in (frames, white)][:-1]
    return np.concatenate(parts, axis=2)


def save_episode(
    path: str | Path,
    env: gym.Env,
    context: np.ndarray,
    params: np.ndarray,
    fps: float | None = None,
    every: int | None = None,
) -> int:
    """Render one episode (context, params) of a MuJoCo black-box env, or several side by side, with imageio.

    The file type follows the suffix: ``.gif`` needs only Pillow; ``.mp4`` needs imageio-ffmpeg.

    :param path: output file
    :param env: a ``diskill/...`` MuJoCo black-box env made with ``render_mode="rgb_array"``
    :param context: (dc,), or (B, dc) for B episodes side by side (:func:`tile_episodes`)
    :param params: (P,), or (B, P) with the contexts
    :param fps: frames per second (default: real time, the env's ``render_fps`` or one frame per ``every`` steps)
    :param every: physics steps between frames (default: about ``render_fps`` frames per second); larger values
        give smaller files (e.g. the tiled GIFs of :mod:`sb3_diskill.evaluate.export`)
    :return: number of frames written
    """
    base = cast("MuJoCoBlackBoxEnv", env.unwrapped)  # what ``env`` must be (not checked: duck-typed)
    if getattr(base, "render_mode", None) != "rgb_array":
        raise ValueError("env must be made with render_mode='rgb_array'")
    context, params = np.asarray(context, dtype=np.float64), np.asarray(params, dtype=np.float64)
    if context.ndim == 1 and params.ndim == 1:
        frames = base.render_episode(context, params, every=every)
    elif context.ndim == 2 and params.ndim == 2 and len(context) == len(params):
        frames = tile_episodes([base.render_episode(c, p, every=every) for c, p in zip(context, params, strict=True)])
    else:
        raise ValueError(
            f"context and params must be (dc,) and (P,) or (B, dc) and (B, P), got {context.shape} and {params.shape}"
        )
    if fps is None:
        fps = base.metadata.get("render_fps", 25) if every is None else 1.0 / (every * base.model.opt.timestep)
    path = Path(path)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, frames, fps=fps)
    return len(frames)
