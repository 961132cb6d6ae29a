"""An ``algos.train`` request as data: :class:`ExperimentSpec`.

The command line parses into one (:func:`parse_spec`), and ``hpo.validate`` and ``hpo.report``
build theirs directly, with no command line in between; :func:`algos.runs.experiment.build`
validates a spec into an :class:`algos.runs.experiment.Experiment`. :meth:`ExperimentSpec.command`
is the command line that asks for the same, which ``experiment.json`` records.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from algos.evaluate import EVAL_SEED, N_EPISODES, N_TARGETS
from algos.parsing import command_parser, parse_int_list, parse_set
from algos.registry import ALGOS, stacking_algos
from algos.runs.job import DEFAULT_SAVE_EVERY, LIBRARIES
from kin_panda import ENV_ID


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """Configs crossed with field overrides, trained on seeds: one field per ``algos.train``
    option, with its default."""

    algo: str
    """The algorithm (``algos.registry``)."""
    configs: tuple[str, ...] = ()
    """Presets or config files (JSON/YAML), one variant each (none: the algorithm's
    recommended preset, ``algos.registry``)."""
    sets: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """Field overrides, each with its values: several values make an ablation (``--set``)."""
    timesteps: int = 100_000
    """Env steps per run."""
    checkpoints: tuple[int, ...] = ()
    """Steps to checkpoint and evaluate at (none: at ``timesteps``)."""
    seeds: tuple[int, ...] = (0,)
    """Training seeds."""
    jobs: int = 1
    """Runs trained in parallel processes."""
    stack_seeds: int = 1
    """Seeds of a config trained together in one process, for an algorithm that stacks."""
    eval_targets: int = N_TARGETS
    """Targets of the paper's 5-step test at each checkpoint."""
    eval_seed: int = EVAL_SEED
    """Seed the test's targets are drawn from."""
    ceiling: bool = False
    """Also the oracle's ceiling for the test's targets (slow)."""
    out: Path = Path("runs")
    """Parent folder."""
    name: str | None = None
    """Experiment folder (None: from the algo and configs)."""
    tensorboard: bool = True
    """TensorBoard logs beside metrics.csv."""
    torch_threads: int = 1
    """Torch threads per run."""
    save_every: int = DEFAULT_SAVE_EVERY
    """Env steps between resume points (0: checkpoints only)."""
    library: str = "ours"
    """Whose agent trains: ours, or SB3's with the same config."""
    quiet: bool = False
    """No progress bars or lines."""
    video: int = 0
    """Targets shown in the clip recorded beside each checkpoint's evaluation (0: no clips)."""
    env: str = ENV_ID
    """The Gymnasium env id trained and evaluated on (any other than the reach task is scored
    by its mean return over ``eval_episodes`` episodes)."""
    env_packages: tuple[str, ...] = ()
    """Modules imported first, which register ``env`` (rl-zoo3's ``--gym-packages``)."""
    eval_episodes: int = N_EPISODES
    """Episodes of each evaluation on an env other than the reach task."""

    def command(self) -> list[str]:
        """The ``algos.train`` arguments that ask for this spec (its non-default fields);
        :func:`parse_spec` of them gives it back."""
        default = ExperimentSpec(self.algo)
        argv = ["--algo", self.algo]

        def changed(field: str) -> bool:
            return getattr(self, field) != getattr(default, field)

        if changed("configs"):
            argv += ["--config", *self.configs]
        for field, values in self.sets:
            argv += ["--set", f"{field}={','.join(map(_value_text, values))}"]
        options = {
            "timesteps": "--timesteps", "checkpoints": "--checkpoints", "seeds": "--seeds",
            "jobs": "--jobs", "stack_seeds": "--stack-seeds", "eval_targets": "--eval-targets",
            "eval_seed": "--eval-seed", "out": "--out", "name": "--name",
            "torch_threads": "--torch-threads", "save_every": "--save-every",
            "library": "--library", "video": "--video", "env": "--env",
            "eval_episodes": "--eval-episodes",
        }  # fmt: skip
        for field, flag in options.items():
            if changed(field):
                value = getattr(self, field)
                text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
                argv += [flag, text]
        for package in self.env_packages:
            argv += ["--env-package", package]
        argv += ["--ceiling"] if self.ceiling else []
        argv += [] if self.tensorboard else ["--no-tensorboard"]
        argv += ["--quiet"] if self.quiet else []
        return argv


def _value_text(value: Any) -> str:
    """One ``--set`` value as :func:`algos.parsing.parse_value` reads it back."""
    if isinstance(value, str):
        return value
    if isinstance(value, tuple | list):
        return "[" + ",".join(map(_value_text, value)) + "]"
    return json.dumps(value)


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser(
        "python -m algos.train",
        "Train configs on seeds, checkpoint, evaluate on the paper's test, compare.",
    )
    parser.add_argument("--algo", required=True, choices=sorted(ALGOS), help="the algorithm")
    recommended = ", ".join(f"{a} {e.recommended}" for a, e in sorted(ALGOS.items()))
    parser.add_argument("--config", nargs="+", default=None,
                        help="presets, config files (JSON/YAML) or rl-zoo3 entries "
                        "(hyperparams/sac.yml:Pendulum-v1), one variant each; default: "
                        f"the algorithm's recommended preset ({recommended}); sb3: SB3's "
                        "own defaults")  # fmt: skip
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=V1[,V2...]",
                        help="override a field; several values make an ablation")  # fmt: skip
    parser.add_argument("--timesteps", type=str, default="100000",
                        help="env steps per run (20k, 2e4 and 20000 are the same)")  # fmt: skip
    parser.add_argument("--checkpoints", type=str, default=None,
                        help="steps to checkpoint and evaluate (default: --timesteps)")  # fmt: skip
    parser.add_argument("--seeds", type=str, default="0", help="for example 0-4 or 0,3,7")
    parser.add_argument("--jobs", type=int, default=1, help="runs trained in parallel processes")
    parser.add_argument("--stack-seeds", type=int, default=1, metavar="N",
                        help=f"train up to N seeds of a config together in one process, for "
                        f"{' and '.join(stacking_algos()).upper()} (each run as if alone, up to "
                        "float rounding)")  # fmt: skip
    parser.add_argument("--eval-targets", type=int, default=N_TARGETS,
                        help="targets of the paper's 5-step test at each checkpoint")  # fmt: skip
    parser.add_argument("--env", default=ENV_ID, metavar="ID",
                        help=f"the Gymnasium env to train on (default {ENV_ID}); any registered "
                        "env with Box spaces, scored by its mean return over --eval-episodes "
                        "deterministic episodes")  # fmt: skip
    parser.add_argument("--env-package", action="append", default=[], metavar="MODULE",
                        help="import MODULE first, to register --env (repeatable; rl-zoo3's "
                        "--gym-packages)")  # fmt: skip
    parser.add_argument("--eval-episodes", type=int, default=N_EPISODES,
                        help=f"episodes of each evaluation on an --env other than {ENV_ID}, "
                        "reset with seeds --eval-seed, --eval-seed + 1, ...")  # fmt: skip
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED,
                        help="seed the test's targets are drawn from")  # fmt: skip
    parser.add_argument("--ceiling", action="store_true",
                        help="also the oracle's ceiling for the test's targets (slow)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("runs"), help="parent folder")
    parser.add_argument("--name", type=str, default=None,
                        help="experiment folder (default: from the algo and configs)")  # fmt: skip
    parser.add_argument("--no-tensorboard", action="store_true",
                        help="no TensorBoard logs beside metrics.csv")  # fmt: skip
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--save-every", type=int, default=DEFAULT_SAVE_EVERY,
                        help="env steps between resume points, 0 for none")  # fmt: skip
    parser.add_argument("--library", choices=LIBRARIES, default="ours",
                        help="whose agent trains: ours, or SB3's with the same config")  # fmt: skip
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bars or lines, as in a notebook: the report and any "
                        "warning or error still print")  # fmt: skip
    parser.add_argument("--video", type=int, default=0, metavar="N",
                        help="a GIF of the arm reaching N targets beside each checkpoint's "
                        "evaluation, <run>/clips/step_<steps>.gif, as python -m algos.play "
                        "draws it (made when the checkpoint is evaluated; 0: none)")  # fmt: skip
    return parser


def parse_timesteps(text: str, flag: str = "--timesteps") -> int:
    """One env-step count (``20k``, ``2e4`` and ``20000`` are the same)."""
    steps = parse_int_list(text, flag)
    if len(steps) != 1:
        raise ValueError(f"{flag} {text!r}: one number")
    return steps[0]


def parse_spec(argv: Sequence[str]) -> ExperimentSpec:
    """An ``algos.train`` command line as a spec; ``ValueError`` names a value that is not one
    (argparse's own errors exit with status 2, as on the command line)."""
    args = build_parser().parse_args(list(argv))
    checkpoints = parse_int_list(args.checkpoints, "checkpoint") if args.checkpoints else []
    return ExperimentSpec(
        algo=args.algo,
        configs=tuple(args.config or ()),
        sets=tuple((field, tuple(values)) for field, values in map(parse_set, args.set)),
        timesteps=parse_timesteps(args.timesteps),
        checkpoints=tuple(checkpoints),
        seeds=tuple(parse_int_list(args.seeds, "seed")),
        jobs=args.jobs,
        stack_seeds=args.stack_seeds,
        eval_targets=args.eval_targets,
        eval_seed=args.eval_seed,
        ceiling=args.ceiling,
        out=args.out,
        name=args.name,
        tensorboard=not args.no_tensorboard,
        torch_threads=args.torch_threads,
        save_every=args.save_every,
        library=args.library,
        quiet=args.quiet,
        video=args.video,
        env=args.env,
        env_packages=tuple(args.env_package),
        eval_episodes=args.eval_episodes,
    )
