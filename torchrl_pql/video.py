"""Videos of the policy: evaluation episodes rendered by the environment itself (MuJoCo offscreen, through torchrl's
``PixelRenderTransform``), one file per episode, named with its success and return.

Files are mp4 through imageio's FFmpeg writer (``pip install "torchrl_pql[video]"``, which brings its own FFmpeg), else
gif through torchrl's Pillow writer (``torchrl.render.video``), said once. Written here, not taken from torchrl: its
``VideoRecorder`` hands frames to a logger whose mp4 writer needs torchcodec and FFmpeg's libraries on the system, and a
file named by its episode's outcome can only be written once the episode has ended.
"""
from __future__ import annotations

import importlib.util
import pathlib

from torchrl_pql.extras import require

require("train", "torchrl_pql.video")

import gymnasium
import numpy as np
import torch
from torchrl.record import PixelRenderTransform

from torchrl_pql._compat import headless_mujoco_gl
from torchrl_pql.data import OfflineDataset
from torchrl_pql.evaluate import EvalPolicy, make_torchrl_env, start_as_the_evaluator

SIZE = 160  # pixels a side: small files, and a CPU draws a frame in tens of milliseconds
FPS = 20  # OGBench's control rate (0.05 s a step)


class QuickShadows(gymnasium.Wrapper):
    """A 1024-pixel shadow map and no multisampling for MuJoCo's offscreen frames, set at each reset (OGBench compiles its
    model there): faster on a CPU than OGBench's 4096 and 4 samples, the same picture at this size (benchmarks/render.py)."""

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        if (model := getattr(self.env.unwrapped, "model", None)) is not None:
            model.vis.quality.shadowsize, model.vis.quality.offsamples = 1024, 0
        return out


def check_video(episodes: int, size: int) -> None:
    if episodes < 1 or size < 16:
        raise ValueError(f"video: episodes must be >= 1 and size >= 16 pixels, got {episodes} and {size}")


def render_episodes(actor_network, dataset: OfflineDataset, *, episodes: int = 4, seed: int = 0,
                    size: int = SIZE) -> list[dict]:
    """``episodes`` episodes of the one-step policy (fresh noise per step from a generator seeded ``seed``, as
    :func:`~torchrl_pql.evaluate.evaluate` runs it; the first is the first episode ``evaluate`` plays with that seed),
    each as ``{"frames": uint8 [steps + 1, size, size, 3], "return": float, "success": bool | None}``."""
    check_video(episodes, size)
    headless_mujoco_gl()
    env, max_steps = make_torchrl_env(dataset, seed=seed, wrappers=[QuickShadows], render_mode="rgb_array",
                                      width=size, height=size)
    env.append_transform(PixelRenderTransform())
    policy = EvalPolicy(actor_network, seed=seed).eval()
    start_as_the_evaluator(env, policy)
    out = []
    try:
        for _ in range(episodes):
            with torch.no_grad():
                episode = env.rollout(max_steps, policy, break_when_any_done=True)
            success = episode.get(("next", "success"), None)
            out.append({"frames": torch.cat([episode["pixels"], episode["next", "pixels"][-1:]]),
                        "return": episode["next", "reward"].sum().item(),
                        "success": None if success is None else bool(success[-1].item())})
    finally:
        env.close()
    return out


def write_video(frames, path: pathlib.Path, *, fps: float = FPS) -> pathlib.Path:
    """``frames`` (uint8 [T, H, W, 3]) as ``path`` + ".mp4" (imageio's FFmpeg writer, where ``imageio-ffmpeg`` is
    installed) or else + ".gif" (torchrl's Pillow writer); returns the path written."""
    frames = np.asarray(frames, dtype=np.uint8)
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        import imageio.v2 as imageio

        path = path.with_name(path.name + ".mp4")
        imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)  # any size, no resizing
        return path
    from torchrl.render.video import encode_gif

    return encode_gif(list(frames), path.with_name(path.name + ".gif"), fps)


def record(actor_network, dataset: OfflineDataset, directory, *, episodes: int = 4, seed: int = 0,
           size: int = SIZE, prefix: str = "", log=print) -> tuple[list[pathlib.Path], list[torch.Tensor]]:
    """Renders ``episodes`` episodes (:func:`render_episodes`) into ``directory``, one file each,
    ``<prefix>episode-<i>_success-<0|1>_return<+r>.mp4`` (``success`` if the env reports one); returns paths and frames."""
    rendered = render_episodes(actor_network, dataset, episodes=episodes, seed=seed, size=size)
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if importlib.util.find_spec("imageio_ffmpeg") is None and not any(directory.glob("*.gif")):  # once
        log('video: no mp4 encoder installed (pip install "torchrl_pql[video]"): writing gifs')
    paths = []
    for i, episode in enumerate(rendered):
        outcome = "" if episode["success"] is None else f"_success-{int(episode['success'])}"
        paths.append(write_video(episode["frames"], directory / f"{prefix}episode-{i}{outcome}_return{episode['return']:+.1f}"))
    return paths, [episode["frames"] for episode in rendered]
