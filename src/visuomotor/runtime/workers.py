"""Worker processes that never outlive the process that started them."""

from __future__ import annotations

import multiprocessing
import os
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


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes (one renderer each, no state inherited), each watching this one."""
    context = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(workers, mp_context=context, initializer=watch_parent, initargs=(os.getpid(),))
