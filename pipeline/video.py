"""Videos of deterministic episodes: rendered offscreen, written as MP4 or logged to tensorboard.

MuJoCo renders through EGL where no display is set (``MUJOCO_GL=egl``: Mesa's, on a headless
machine); other gymnasium envs render through their own ``rgb_array`` mode (classic control's
through pygame). What is missing is named in one line, with what to install.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import gymnasium as gym
import numpy as np

from collectors.envs import Render
from collectors.errors import described

#: What each part of the ``video`` extra is for.
VIDEO_EXTRA = {"imageio": "MP4 files", "imageio_ffmpeg": "MP4 files", "PIL": "the return burned in",
               "moviepy": "tensorboard videos"}
#: Evaluation videos in tensorboard: small frames, every 4th step, at most this many frames (a
#: software-rendered MuJoCo frame costs about 0.1 s on 2 cores: docs/results/video-cost-2026-12-23.md).
TENSORBOARD_SIZE, TENSORBOARD_EVERY, TENSORBOARD_FRAMES = (160, 160), 4, 100


class VideoError(ValueError):
    """A video that cannot be made here (no render mode, no GL backend, no extra): one line."""


def require_extra(*modules: str) -> None:
    """Raise ``VideoError`` naming the first of ``modules`` that is not installed."""
    for module in modules:
        if importlib.util.find_spec(module) is None:
            raise VideoError(f"video: {module} is missing (for {VIDEO_EXTRA[module]}): pip install 'offpolicy[video]'")


def check_renders(env_id: str, size: tuple[int, int] | None = None, env_kwargs: dict | None = None) -> None:
    """One frame of ``env_id`` (made with ``env_kwargs``) rendered offscreen, or ``VideoError`` saying why not.

    Without a display, sets ``MUJOCO_GL=egl`` where unset (gymnasium would try GLFW first, which
    needs one) and SDL's drivers to its dummy ones (classic control draws with pygame).
    """
    if not os.environ.get("DISPLAY"):
        for name, value in (("MUJOCO_GL", "egl"), ("SDL_VIDEODRIVER", "dummy"), ("SDL_AUDIODRIVER", "dummy")):
            os.environ.setdefault(name, value)
    try:
        env = Render(size).make(env_id, env_kwargs)
    except gym.error.Error as err:
        raise VideoError(f"video: {env_id!r} has no rgb_array render mode ({str(err).splitlines()[0]})") from None
    if "rgb_array" not in env.metadata.get("render_modes", []):
        env.close()
        raise VideoError(f"video: {env_id!r} has no rgb_array render mode (it offers {env.metadata.get('render_modes')})")
    try:
        env.reset(seed=0)
        frame = env.render()
    except gym.error.DependencyNotInstalled as err:
        raise VideoError(f"video: {env_id!r} cannot render: {str(err).splitlines()[0]}") from None
    except Exception as err:  # no GL backend loads: the message of MuJoCo's or gymnasium's loader
        backend = os.environ.get("MUJOCO_GL", "")
        raise VideoError(
            f"video: {env_id!r} cannot render offscreen with MUJOCO_GL={backend} ({described(err)}); install Mesa's "
            "EGL (Debian: apt-get install libegl1 libgl1-mesa-dri) or OSMesa (libosmesa6, then MUJOCO_GL=osmesa)"
        ) from None
    finally:
        env.close()
    if not (isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[-1] == 3):
        raise VideoError(f"video: {env_id!r} renders {type(frame).__name__}, not an RGB frame")


def labelled(frames: list[np.ndarray], text) -> list[np.ndarray]:
    """Each frame with ``text(i)`` burned into its top-left corner."""
    from PIL import Image, ImageDraw

    out = []
    for i, frame in enumerate(frames):
        image = Image.fromarray(frame)
        draw = ImageDraw.Draw(image)
        label = text(i)
        box = draw.textbbox((6, 6), label)
        draw.rectangle((box[0] - 3, box[1] - 3, box[2] + 3, box[3] + 3), fill=(0, 0, 0))
        draw.text((6, 6), label, fill=(255, 255, 255))
        out.append(np.asarray(image))
    return out


def thumbnails(frames: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """The frames shrunk to fit ``size`` (width, height), as one (T, H, W, 3) array: for an env
    that renders at its own size only."""
    from PIL import Image

    height, width = frames[0].shape[:2]
    if width <= size[0] and height <= size[1]:
        return np.stack(frames)
    scale = min(size[0] / width, size[1] / height)
    shape = (max(1, round(width * scale)), max(1, round(height * scale)))
    return np.stack([np.asarray(Image.fromarray(f).resize(shape, Image.BILINEAR)) for f in frames])


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """An H.264 MP4 (yuv420p, which every player reads: even sizes, padded if need be)."""
    import imageio.v2 as imageio

    height, width = frames[0].shape[:2]
    pad = ((0, height % 2), (0, width % 2), (0, 0))
    with imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=1, ffmpeg_log_level="error") as writer:
        for frame in frames:
            writer.append_data(np.pad(frame, pad) if any(p[1] for p in pad) else frame)


def episode_videos(evaluation, every: int = 1) -> list[list[np.ndarray]]:
    """The recorded episodes' frames, each labelled with its episode and its return so far."""
    videos = []
    for episode, (frames, rewards) in enumerate(zip(evaluation.frames, evaluation.rewards), start=1):
        so_far = np.concatenate([[0.0], np.cumsum(rewards)])
        videos.append(labelled(frames, lambda i, r=so_far, e=episode: f"episode {e}  return {r[min(i * every, len(r) - 1)]:.1f}"))
    return videos
