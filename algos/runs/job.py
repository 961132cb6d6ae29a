"""One training run as a worker process receives it (:class:`RunJob`), its deadline, and the
progress line it prints.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any

from tqdm.auto import tqdm

from kin_panda import ENV_ID

LIBRARIES = ("ours", "sb3")
"""Whose agent trains: ours (algos/) or Stable-Baselines3's with the same config."""


class OutOfTime(BaseException):
    """A run's ``deadline`` passed while it trained (raised from its training callback, so at
    the next rollout or 1,000 off-policy env steps, in any thread; a BaseException, as
    KeyboardInterrupt, so no ``except Exception`` on the way out of training swallows it). The
    run stops as a Ctrl-C stops it: its folder keeps the points it reached, and it resumes."""


def check_deadline(deadline: float | None) -> None:
    """Raise :class:`OutOfTime` once the clock (``time.time()``) is past ``deadline``."""
    if deadline is not None and time.time() >= deadline:
        raise OutOfTime()


DEFAULT_SAVE_EVERY = 10_000
"""Env steps between a run's resume points: a kill loses at most this much training (an
algorithm whose steps cost more sets its own: ``save_every`` in ``algos.registry``)."""


@dataclasses.dataclass(frozen=True)
class RunJob:
    """One (variant, seed) training run: everything a worker process needs."""

    algo: str
    label: str
    seed: int
    config: dict[str, Any]
    timesteps: int
    checkpoints: tuple[int, ...]
    n_targets: int
    eval_seed: int
    folder: str
    tensorboard: bool
    progress_bar: bool
    torch_threads: int
    library: str = "ours"
    """"ours" (algos/) or "sb3" (Stable-Baselines3's agent with the same config)."""
    env: str = ENV_ID
    """The Gymnasium id trained and evaluated on (``--env``): the reach task's, or any with Box
    spaces, whose evaluation is the mean return of ``eval_episodes`` episodes."""
    env_packages: tuple[str, ...] = ()
    """Modules imported before the env is made (``--env-package``: they register it)."""
    eval_episodes: int = 10
    """Episodes of each evaluation on an env other than the reach task."""
    save_every: int = DEFAULT_SAVE_EVERY
    """Env steps between resume points (``checkpoints/resume.pt``); 0: checkpoints only."""
    stop_at: int | None = None
    """Train no further than this env step in this call (our agents only): a run stopped there
    short of ``timesteps`` is paused, not finished (no ``result.json``; its checkpoints are
    written and a later call resumes it). Not part of the request, like ``save_every``."""
    quiet: bool = False
    """No progress lines on stderr (``--quiet``); not part of the request."""
    video: int = 0
    """Targets in the clip recorded beside each checkpoint's evaluation (``--video``; 0: no
    clips); not part of the request."""
    deadline: float | None = None
    """Stop training with :class:`OutOfTime` once ``time.time()`` passes this (a study's time
    budget; our agents only), at the next callback; not part of the request."""

    @property
    def target(self) -> int:
        """The env step this call trains to."""
        return self.timesteps if self.stop_at is None else min(self.stop_at, self.timesteps)


PAUSED = "paused"
"""The status of a run stopped at its job's ``stop_at``: resumable, no ``result.json``."""


def progress_line(
    job: RunJob,
    steps: int,
    start_steps: int,
    start: float,
    evaluation: dict[str, Any] | None = None,
) -> None:
    """A run's progress as one line on stderr, at its resume points and evaluations, when it
    has no progress bar of its own (``--jobs`` > 1: the parent's bar counts finished runs only,
    and a SAC run can take hours): its steps, speed and time to go, and the success measured."""
    if job.progress_bar or job.quiet:
        return
    elapsed = time.perf_counter() - start
    rate = (steps - start_steps) / elapsed if elapsed > 0 else 0.0
    if steps > job.target:  # a rollout or vector step can end past the target: done
        line = f"{job.label} seed {job.seed}: {steps:,} env steps, done ({rate:.1f}/s)"
    else:
        left = f", {tqdm.format_interval((job.target - steps) / rate)} to go" if rate > 0 else ""
        line = f"{job.label} seed {job.seed}: {steps:,} of {job.target:,} env steps"
        line += f" ({rate:.1f}/s{left})"
    if evaluation is not None and "success_rate" in evaluation:
        line += f"; success {evaluation['success_rate']:.2%} on {evaluation['n_targets']:,} targets"
    elif evaluation is not None:
        line += (f"; mean return {evaluation['mean_return']:.2f} over "
                 f"{evaluation['n_episodes']} episodes")  # fmt: skip
    print(line, file=sys.stderr, flush=True)
