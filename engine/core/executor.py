"""A small executor interface for independent tasks (pair registrations), so a distributed engine can
replace the local process pool later.

``map_unordered(fn, items, progress)`` yields ``(item, result)`` as tasks finish; ``fn`` must be a
module-level function (picklable). Cancellation (``progress.check()`` raising ``Cancelled``) stops
submitting, cancels what has not started, and re-raises; results already yielded stay with the caller.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol, TypeVar

from engine.core.progress import NullProgress, Progress

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T], progress: Progress | None = None
    ) -> Iterator[tuple[T, R]]: ...


class SerialExecutor:
    """Runs tasks one by one in this process (tests, debugging, one-core machines)."""

    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T], progress: Progress | None = None
    ) -> Iterator[tuple[T, R]]:
        progress = progress or NullProgress()
        for it in items:
            progress.check()
            yield it, fn(it)


def _exit_with_parent(parent: int, every: float = 2.0) -> None:
    """End this worker process when the process that started it is gone (killed, not shut down): a pool
    worker would otherwise finish the tasks already queued to it with nobody to take the results."""
    import threading
    import time

    def watch() -> None:
        while True:
            time.sleep(every)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _worker_init(env: dict[str, str], initializer: Callable[..., Any] | None, initargs: tuple,
                 parent: int | None = None) -> None:
    os.environ.update(env)
    if parent is not None:
        _exit_with_parent(parent)
    if initializer is not None:
        initializer(*initargs)


class ProcessExecutor:
    """A pool of worker processes (spawned, so it is safe from threaded hosts such as the GUI).

    Each worker runs single-threaded native code (``OMP_NUM_THREADS=1``): with one process per core this
    is fastest, and it makes floating-point reductions, hence results, independent of scheduling.
    """

    def __init__(
        self,
        workers: int = 0,
        initializer: Callable[..., Any] | None = None,
        initargs: tuple = (),
        max_pending: int | None = None,
    ):
        self.workers = workers or (os.cpu_count() or 1)
        self.initializer = initializer
        self.initargs = initargs
        self.max_pending = max_pending or 4 * self.workers

    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T], progress: Progress | None = None
    ) -> Iterator[tuple[T, R]]:
        progress = progress or NullProgress()
        env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=mp.get_context("spawn"),
            initializer=_worker_init,
            initargs=(env, self.initializer, self.initargs, os.getpid()),
        )
        it = iter(items)
        pending: dict[Future[R], T] = {}
        clean = False
        try:
            exhausted = False
            while True:
                while not exhausted and len(pending) < self.max_pending:
                    progress.check()
                    try:
                        item = next(it)
                    except StopIteration:
                        exhausted = True
                        break
                    pending[pool.submit(fn, item)] = item
                if not pending:
                    break
                done, _ = wait(list(pending), timeout=0.2, return_when=FIRST_COMPLETED)
                progress.check()
                for f in done:
                    item = pending.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool as exc:
                        from engine.core.errors import WednesdayError

                        err = WednesdayError(f"a worker process died ({exc})")
                        err.hint = (
                            "Out of memory? Try fewer workers. A script that runs the pipeline must guard its "
                            "entry point with `if __name__ == '__main__':` (worker processes are spawned)."
                        )
                        raise err from exc
                    yield item, res
            clean = True
        finally:
            for f in pending:
                f.cancel()
            pool.shutdown(wait=clean, cancel_futures=True)


def make_executor(
    workers: int, initializer: Callable[..., Any] | None = None, initargs: tuple = (), in_process: bool = True
) -> Executor:
    """A process pool (``workers=0``: one per CPU core); serial in this process for one worker when
    ``in_process`` allows it."""
    n = workers or (os.cpu_count() or 1)
    if n <= 1 and in_process:
        if initializer is not None:
            initializer(*initargs)
        return SerialExecutor()
    return ProcessExecutor(n, initializer, initargs)
