"""Watch a trained agent: ``python -m algos.play RUN_OR_CHECKPOINT``.

    python -m algos.play runs/ppo-batched-64/batched-64/seed_0          # its last checkpoint
    python -m algos.play runs/x/sb3/seed_0/checkpoints/step_20000.pt --targets 10000

Loads the agent of a run folder (its latest checkpoint) or of one checkpoint file, ours (``.pt``)
or Stable-Baselines3's (``.zip``, from ``algos.train --library sb3``; its run's ``config.json``
says which algorithm and config), scores it on the paper's test over ``--targets`` random
targets, and writes a GIF of the arm reaching ``--episodes`` of them, deterministic, each for
the test's 5 steps, with the goal and the tool's path drawn (:mod:`algos.clips`).
"""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

from algos.clips import record_clip
from algos.core.agent import AgentFileError
from algos.core.config import config_from_dict
from algos.core.io import read_json
from algos.evaluate import evaluate
from algos.parsing import command_parser
from algos.registry import ALGOS, agent_class, load_sb3
from kin_panda import ENV_ID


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


def check_reach_agent(policy: Any, source: Path) -> None:
    """Refuse, by name, an agent trained on another env (``algos.train --env``): it is scored
    and drawn on the reach task, whose spaces it must have."""
    space = getattr(policy, "observation_space", None)  # SB3's model
    dims = ((space.shape[0], policy.action_space.shape[0]) if space is not None
            else (policy.obs_dim, policy.action_dim))  # fmt: skip
    env = gym.make(ENV_ID)
    reach = (env.observation_space.shape[0], env.action_space.shape[0])
    env.close()
    if dims != reach:
        raise ValueError(
            f"{source}: an agent of {dims[0]} observations and {dims[1]} actions, not "
            f"{ENV_ID}'s {reach[0]} and {reach[1]}: algos.play scores and draws the reach task "
            "only (a run on another --env has its mean returns in its report.md)"
        )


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
        check_reach_agent(policy, args.source)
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
