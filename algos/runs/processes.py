"""Process control: SIGTERM as Ctrl-C, a pool of worker processes that Ctrl-C stops, and a
folder that one process at a time owns.

Used by the training command, the report and the tuner (``hpo.run``).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import socket
import threading
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import filelock
from tqdm import tqdm


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` of this machine is alive (one of another user's counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stop_on_sigterm() -> None:
    """SIGTERM raises KeyboardInterrupt, so ``kill`` stops as cleanly as Ctrl-C (a job started
    in the background by a shell ignores SIGINT). Only from the main thread."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


@contextlib.contextmanager
def sigint_held() -> Iterator[None]:
    """SIGINT held back inside (in the main thread; elsewhere a no-op): one that arrives is
    raised, as KeyboardInterrupt, when the block ends.

    Held by Python's handler, not by blocking the OS signal: Python runs a signal's handler
    between bytecodes, so a SIGINT that arrived just before the block (the terminal's and the
    first worker's, one after the other) can still be handled inside it. Blocking the signal
    (``pthread_sigmask``, as this did once) did not hold that one back, and it cut a stopped
    trial's record short between its FAIL and its requeue: its config was lost."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught and callable(previous):
        previous(signal.SIGINT, None)  # Python's default handler raises KeyboardInterrupt
    elif caught and previous == signal.SIG_DFL:
        raise KeyboardInterrupt


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def ignore_sigint() -> None:
    """A pool worker's start: SIGINT ignored (the parent decides; workers die with it), and
    tqdm's lock a thread lock, not its default multiprocessing one: a named semaphore, which a
    worker the parent terminates leaves behind, and the resource tracker then warned of "leaked
    semaphore objects" on a clean stop by SIGTERM (issue 53 item 6)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    tqdm.set_lock(threading.RLock())


def map_in_processes(
    function: Callable[[Any], Any],
    items: Sequence[Any],
    workers: int,
    unit: str,
    desc: str,
    progress: bool = True,
) -> list[Any]:
    """``function`` of every item, ``workers`` spawned processes at a time (in this process when
    ``workers`` is 1), results in completion order, with a progress bar when there are several
    (and ``progress``)."""
    results = []
    with tqdm(total=len(items), unit=unit, desc=desc,
              disable=len(items) < 2 or not progress) as bar:  # fmt: skip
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


class FolderBusy(RuntimeError):
    """Another live process owns the folder (the message names it)."""


class FolderLock:
    """Ownership of a folder by one process at a time: an exclusive lock on
    ``folder/owner.lock`` (``filelock``: ``flock`` on POSIX, ``msvcrt`` on Windows), which records
    its owner (host, pid, since when) for the message another process gets.

    The operating system drops the lock when its process ends, however it ends (SIGKILL
    included), so a dead owner's folder is taken over at once, with no stale lock to clear. It
    holds between processes on one machine (as ``hpo.run``'s trial slots do); it is not meant
    for network file systems.
    """

    NAME = "owner.lock"

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / self.NAME
        self.lock: filelock.FileLock | None = None

    def acquire(self) -> None:
        """Take the folder, or raise :class:`FolderBusy` naming its owner."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lock = filelock.FileLock(self.path)
        try:
            lock.acquire(timeout=0)
        except filelock.Timeout:
            try:
                owner = self.path.read_text(errors="replace").strip()
            except OSError:
                owner = ""
            raise FolderBusy(
                f"{self.path.parent} is owned by {owner or 'another process'}"
            ) from None
        record = {"host": socket.gethostname(), "pid": os.getpid(),
                  "since": datetime.now(UTC).isoformat(timespec="seconds")}  # fmt: skip
        self.path.write_text(json.dumps(record))  # another process's try leaves it as it is
        self.lock = lock

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    @classmethod
    def is_held(cls, folder: Path) -> bool:
        """Whether a live process owns ``folder`` now (False for no lock file)."""
        path = Path(folder) / cls.NAME
        if not path.is_file():
            return False
        lock = filelock.FileLock(path)
        try:
            lock.acquire(timeout=0)
        except filelock.Timeout:
            return True
        lock.release()  # this call took it: nobody holds it
        return False
