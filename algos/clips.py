"""A clip of a policy reaching: a GIF of the arm, the goal and the tool's path.

What ``python -m algos.play`` writes, and what ``algos.train --video N`` writes beside each
checkpoint's evaluation (``<run>/clips/step_<steps>.gif``). Any agent with ``predict``: ours, or
Stable-Baselines3's (which returns ``(actions, state)``). Drawn by the env's own renderer
(matplotlib), encoded by Pillow (which matplotlib brings), written atomically.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from algos.core.io import atomic_write_bytes
from kin_panda import EVAL_MAX_EPISODE_STEPS
from kin_panda.reach import KinPandaReachEnv

FPS = 4
"""Frames per second of a clip: a 5-step episode lasts 1.5 s."""
TOOL = slice(7, 10)
"""The tool's position (m, world frame) in a ``KinPandaReach-v0`` observation."""


def clip_frames(
    policy: Any, episodes: int, seed: int = 0, max_steps: int = EVAL_MAX_EPISODE_STEPS
) -> list[np.ndarray]:
    """The frames of ``policy`` (deterministic) reaching ``episodes`` targets drawn from
    ``seed``, ``max_steps`` steps each (fewer where it reaches one), each titled with its
    target, its step and the distance left."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: a clip shows at least 1 target")
    env = KinPandaReachEnv(render_mode="rgb_array")
    frames = []
    try:
        for episode in range(episodes):
            obs, info = env.reset(seed=seed + episode)
            tool = [obs[TOOL].copy()]  # the tool's path, drawn
            title = f"target {episode + 1}/{episodes}"
            frames.append(env.render_frame(tool, f"{title}: start"))
            for step in range(1, max_steps + 1):
                action = np.asarray(_predict(policy, obs), dtype=np.float32)
                obs, _, terminated, _, info = env.step(action)
                tool.append(obs[TOOL].copy())
                said = f"{title}: step {step}, {100 * info['distance']:.1f} cm away"
                frames.append(env.render_frame(tool, said + (", reached" if terminated else "")))
                if terminated:
                    break
    finally:
        env.close()
    return frames


def record_clip(
    policy: Any,
    path: str | Path,
    episodes: int,
    seed: int = 0,
    max_steps: int = EVAL_MAX_EPISODE_STEPS,
) -> int:
    """A GIF at ``path`` of :func:`clip_frames` (:data:`FPS` frames a second, looping),
    written so that a reader sees the old file or the new one, never half; returns the frames
    written."""
    images = [Image.fromarray(frame) for frame in clip_frames(policy, episodes, seed, max_steps)]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=1000 // FPS, loop=0)  # fmt: skip
    atomic_write_bytes(path, buffer.getvalue())
    return len(images)


def _predict(policy: Any, obs: np.ndarray) -> np.ndarray:
    out = policy.predict(obs, deterministic=True)
    return out[0] if isinstance(out, tuple) else out  # SB3 returns (actions, state)
