"""Watch a trained agent: ``python -m algos.play RUN_OR_CHECKPOINT``.

    python -m algos.play runs/ppo-batched-64/batched-64/seed_0          # its last checkpoint
    python -m algos.play runs/x/sb3/seed_0/checkpoints/step_20000.pt --targets 10000

Loads the agent of a run folder (its latest checkpoint) or of one checkpoint file, ours (``.pt``)
or Stable-Baselines3's (``.zip``, from ``algos.train --library sb3``; its run's ``config.json``
says which algorithm and config), scores it on the paper's test over ``--targets`` random
targets, and writes a GIF of the arm reaching ``--episodes`` of them, deterministic, each for
the test's 5 steps, with the goal and the tool's path drawn (Pillow, which matplotlib brings).
"""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from algos.core.agent import AgentFileError
from algos.core.config import config_from_dict
from algos.core.io import read_json
from algos.evaluate import evaluate
from algos.parsing import command_parser
from algos.registry import ALGOS, agent_class, load_sb3
from kin_panda import EVAL_MAX_EPISODE_STEPS
from kin_panda.reach import KinPandaReachEnv

FPS = 4
"""Frames per second of a clip: a 5-step episode lasts 1.5 s."""
TOOL = slice(7, 10)
"""The tool's position (m, world frame) in a ``KinPandaReach-v0`` observation."""


def latest_checkpoint(run: Path) -> Path:
    """A run folder's checkpoint of the most env steps (ours ``.pt`` or SB3's ``.zip``)."""
    found = [p for p in (run / "checkpoints").glob("step_*") if p.suffix in (".pt", ".zip")]
    if not found:
        raise ValueError(f"{run}: no checkpoints/step_*.pt or .zip in this run folder")
    return max(found, key=lambda p: int(re.sub(r"\D", "", p.stem) or 0))


def load_policy(source: Path) -> tuple[Any, str]:
    """(the agent, its algorithm) of a run folder or a checkpoint file."""
    if not source.exists():
        raise ValueError(f"{source}: no such run folder or checkpoint")
    path = latest_checkpoint(source) if source.is_dir() else source
    if path.suffix == ".zip":  # SB3's: its algorithm and config from its run's config.json
        record = read_json(path.parent.parent / "config.json", "it names the SB3 agent's config")
        algo = record["algo"]
        config = config_from_dict(agent_class(algo).config_class, record["config"])

        return load_sb3(algo, config, path), algo
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        algo = payload["algo"]
    except Exception as error:  # torch raises many kinds for a file that is not one
        raise ValueError(f"{path}: not a kin-panda checkpoint ({type(error).__name__})") from None
    if algo not in ALGOS:
        raise ValueError(f"{path}: a checkpoint of {algo!r}, which this version does not know")
    try:
        return agent_class(algo).load(path), algo
    except AgentFileError as error:
        raise ValueError(str(error)) from None


def record_clip(policy: Any, path: Path, episodes: int, seed: int = 0,
                max_steps: int = EVAL_MAX_EPISODE_STEPS) -> int:  # fmt: skip
    """A GIF of ``policy`` (deterministic) reaching ``episodes`` targets drawn from ``seed``,
    ``max_steps`` steps each (fewer where it reaches one), the goal and the tool's path drawn;
    returns the frames written."""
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
    images = [Image.fromarray(frame) for frame in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 // FPS, loop=0)
    return len(images)


def _predict(policy: Any, obs: np.ndarray) -> np.ndarray:
    out = policy.predict(obs, deterministic=True)
    return out[0] if isinstance(out, tuple) else out  # SB3 returns (actions, state)


def main(argv: Sequence[str] | None = None) -> int:
    parser = command_parser("python -m algos.play", __doc__)
    parser.add_argument("source", type=Path, help="a run folder, or a checkpoint file")
    parser.add_argument("--targets", type=int, default=10_000,
                        help="random targets of the 5-step test to score it on")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=6, help="targets shown in the clip")
    parser.add_argument("--out", type=Path, default=None,
                        help="the GIF (default: the run's clips/<checkpoint>.gif)")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        if args.targets < 1 or args.episodes < 1:
            raise ValueError("--targets and --episodes: at least 1")
        policy, algo = load_policy(args.source)
        path = args.source if args.source.is_file() else latest_checkpoint(args.source)
        out = args.out or path.parent.parent / "clips" / f"{path.stem}.gif"
        if out.suffix.lower() != ".gif":
            raise ValueError(f"--out {out}: a .gif file")
    except ValueError as error:
        parser.error(str(error))
    result = evaluate(policy, n_targets=args.targets)
    print(f"{algo} from {path}: success {result.success_rate:.2%} on {args.targets:,} targets "
          f"(mean {result.mean_steps_on_success:.2f} steps on success)")  # fmt: skip
    frames = record_clip(policy, out, args.episodes)
    print(f"wrote {out} ({frames} frames, {args.episodes} targets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
