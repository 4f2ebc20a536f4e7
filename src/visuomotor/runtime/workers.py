"""Worker processes that never outlive the process that started them."""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

#: How often a worker checks that its parent is alive (seconds).
WATCH_PERIOD = 0.5


def watch_parent(parent: int) -> None:
    """In a worker: exit at once when ``parent`` is gone (killed, even with SIGKILL), instead of finishing
    its job and idling as an orphan (a worker process initializer)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(WATCH_PERIOD)
        os._exit(3)

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, else the machine's count)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else os.cpu_count() or 1


def bounded_workers(workers: int) -> int:
    """``workers``, at most one per usable core (saying so when it cuts): more processes than cores only
    share them, each with a renderer and a model in memory. What a run computes does not depend on it."""
    cores = usable_cores()
    if workers > cores:
        print(f"visuomotor: --workers {workers} on {cores} cores: using {cores}", file=sys.stderr)
        return cores
    return workers


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes (one renderer each, no state inherited), each watching this one;
    at most one per core (:func:`bounded_workers`)."""
    context = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(
        bounded_workers(workers), mp_context=context, initializer=watch_parent, initargs=(os.getpid(),)
    )
