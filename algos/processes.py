"""Process control: SIGTERM as Ctrl-C, and a pool of worker processes that Ctrl-C stops.

Used by the training command, the report and the tuner (``hpo.run``).
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any

from tqdm import tqdm


def stop_on_sigterm() -> None:
    """SIGTERM raises KeyboardInterrupt, so ``kill`` stops as cleanly as Ctrl-C (a job started
    in the background by a shell ignores SIGINT). Only from the main thread."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; workers die with it


def map_in_processes(
    function: Callable[[Any], Any], items: Sequence[Any], workers: int, unit: str, desc: str
) -> list[Any]:
    """``function`` of every item, ``workers`` spawned processes at a time (in this process when
    ``workers`` is 1), results in completion order, with a progress bar when there are several."""
    results = []
    with tqdm(total=len(items), unit=unit, desc=desc, disable=len(items) < 2) as bar:
        if workers <= 1:
            for item in items:
                results.append(function(item))
                bar.update()
            return results
        context = multiprocessing.get_context("spawn")
        with context.Pool(min(workers, len(items)), initializer=ignore_sigint) as pool:
            try:
                for result in pool.imap_unordered(function, items, chunksize=1):
                    results.append(result)
                    bar.update()
                pool.close()  # let the workers exit on their own: terminating them leaks
                pool.join()  # their semaphores (the resource tracker warns at exit)
            except KeyboardInterrupt:
                pool.terminate()
                raise
    return results
