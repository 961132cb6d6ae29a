"""The threads an agent computes with: torch's intra-op pool and NumPy's BLAS, held to one count.

A float result depends on how many threads computed it: OpenBLAS and MKL split a product, and
torch a reduction, differently at another thread count, and the last bits differ. Left alone,
OpenBLAS takes one thread per core (or ``OPENBLAS_NUM_THREADS``) and torch ``OMP_NUM_THREADS``,
so the same seed gave other numbers on a machine with another core count (issue 49). So every
agent holds both to its own :attr:`algos.core.agent.Agent.threads` (default 1, the fastest for these
small networks on CPU) in everything it computes: ``learn`` (acting, updates, the evaluations
its callbacks run) and :func:`algos.evaluate.evaluate`. The environment's variables and the core
count then decide nothing, and :func:`thread_settings` records them beside every result.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from functools import cache
from typing import Any

import torch
from threadpoolctl import ThreadpoolController

DEFAULT_THREADS = 1
"""Threads per agent unless set: small MLPs on CPU run fastest on one (docs/performance.md)."""

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The environment's thread variables, recorded (they no longer decide a held computation)."""


@cache
def _pools() -> ThreadpoolController:
    """The process's native thread pools (NumPy's OpenBLAS, torch's OpenMP), found once."""
    import numpy as np

    np.ones((2, 2)) @ np.ones((2, 2))  # NumPy's BLAS loaded before the pools are listed
    return ThreadpoolController()


def check_threads(threads: Any, name: str = "threads") -> int:
    """``threads`` as a count >= 1, or ``ValueError`` naming ``name``."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"{name}={threads!r}: a whole number of threads >= 1")
    return threads


@contextlib.contextmanager
def held_threads(threads: int) -> Iterator[None]:
    """Torch's intra-op threads and every BLAS and OpenMP pool of the process at ``threads``
    inside the block, then as they were. Nests: an inner block holds its own count."""
    check_threads(threads)
    before = torch.get_num_threads()
    if before != threads:
        torch.set_num_threads(threads)
    try:
        with _pools().limit(limits=threads):
            yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def thread_settings(threads: int) -> dict[str, Any]:
    """What a result records of its threads: the count it held (which decides its numbers), and
    the environment's variables and core count (which do not, and are kept to show it)."""
    variables = {name: os.environ[name] for name in THREAD_VARIABLES if name in os.environ}
    return {"threads": threads, "variables": variables, "cores": os.cpu_count()}
