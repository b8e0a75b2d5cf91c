"""Pairwise registration on a Dask cluster: an executor with the interface of :mod:`engine.core.executor`
that sends the tasks to the workers of a ``dask.distributed`` scheduler.

Where it runs (``pairwise.scheduler``, ``--scheduler``, ``$WEDNESDAY_SCHEDULER``, see
:func:`resolve_scheduler`):

* ``tcp://host:port`` (also ``tls://``, ``ws://``, ``wss://``, ``ucx://``; ``host:port`` means ``tcp://``):
  a running scheduler (``dask scheduler``) and its workers (``dask worker tcp://host:port``);
* ``local:N``: a ``LocalCluster`` of N worker processes on 127.0.0.1, started in this process on first use
  and kept until it exits;
* ``pool`` or nothing: the local process pool (no Dask).

Data placement: by default the workers read the prepared working copies from the files the client names
(shared storage). Before the tasks go out, every worker checks that it can read them (one small task per
worker, ``client.run``). When one cannot, or with ``ship`` (``pairwise.ship_scans``), the client sends the
working copies instead: each is scattered once (``client.scatter``) and every task of its pairs gets its
future, so a scan crosses the network once per worker that needs it, not once per pair.

Results are bit-identical to the local pool's: the workers run single-threaded native code (the nanny of
``dask worker`` sets ``OMP_NUM_THREADS=1`` and the like before a worker starts; each task sets open3d's
thread limit to this process's, see :mod:`engine.core.o3dutil`), and each pair is registered from the
same inputs by the same code.

Faults: an unreachable scheduler is a :class:`~engine.core.errors.SchedulerError` after :data:`CONNECT_TIMEOUT`
seconds; so is a version mismatch between this process and the workers in a package that makes the
results (Dask's own check, ``client.get_versions(check=True)``); a task whose worker dies is run again on
another worker by the scheduler (up to its ``distributed.scheduler.allowed-failures``, then
``KilledWorker``, reported naming the worker); a task that raises is retried ``retries`` times (a
worker that could not read a file, say) before its error is raised here.
"""

from __future__ import annotations

import atexit
import logging
import os
import re
import threading
import time
import uuid
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, TypeVar

from engine.core.errors import ConfigError, SchedulerError, WednesdayError
from engine.core.progress import NullProgress, Progress

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

#: the environment variable that names the scheduler when the config does not
ENV = "WEDNESDAY_SCHEDULER"
#: seconds to wait for a scheduler to answer
CONNECT_TIMEOUT = 10.0
#: packages whose versions must be the same on the client and every worker for the results to be the same
RESULT_PACKAGES = ("wednesday", "numpy", "scipy", "open3d-cpu", "open3d", "torch", "dask", "distributed",
                   "cloudpickle")

_ADDRESS = re.compile(r"^(?:(?P<scheme>[a-z]+)://)?(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+)(?::(?P<port>\d+))?$")
_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


# --------------------------------------------------------------------------- the setting
def normalize_scheduler(value: str | None) -> str | None:
    """The scheduler setting in its canonical form: None (not set), ``"pool"``, ``"local:N"`` or
    ``"scheme://host:port"`` (default scheme tcp, default port 8786). ``ValueError`` says what is wrong."""
    if value is None:
        return None
    text = str(value).strip()
    if not text:
        return None
    low = text.lower()
    if low in ("pool", "none"):
        return "pool"
    if low == "local" or low.startswith("local:"):
        m = re.fullmatch(r"local:(\d+)", low)
        if not m or int(m.group(1)) < 1:
            raise ValueError(f"{text!r}: write local:N with N >= 1 worker processes (e.g. local:4)")
        return f"local:{int(m.group(1))}"
    m = _ADDRESS.match(text)
    if not m:
        raise ValueError(f"{text!r} is not a scheduler address: write tcp://host:port, local:N or pool")
    scheme = (m.group("scheme") or "tcp").lower()
    if scheme not in _SCHEMES:
        raise ValueError(f"{text!r}: unknown protocol {scheme!r} (one of {', '.join(_SCHEMES)})")
    port = int(m.group("port") or 8786)
    if not 0 < port < 65536:
        raise ValueError(f"{text!r}: port {port} is out of range")
    return f"{scheme}://{m.group('host')}:{port}"


def resolve_scheduler(configured: str | None) -> tuple[str | None, str]:
    """The scheduler to use and where the setting came from: the config (which ``--scheduler`` sets) when it
    is set, else ``$WEDNESDAY_SCHEDULER``, else none. None means the local process pool (also for ``pool``,
    which overrides the environment)."""
    value = normalize_scheduler(configured)
    source = "pairwise.scheduler"
    if value is None:
        env = os.environ.get(ENV, "")
        try:
            value = normalize_scheduler(env)
        except ValueError as exc:
            raise ConfigError(f"${ENV}: {exc}") from None
        source = f"${ENV}"
    if value in (None, "pool"):
        return None, source
    return value, source


# --------------------------------------------------------------------------- worker side
_TASK = threading.local()  # the shipped objects of the task running in this thread
_STATE_LOCK = threading.Condition()
_STATE: dict[str, Any] = {"token": None, "active": 0}


class Shipped(Mapping[str, Any]):
    """Stands, in a worker, for the objects shipped with the running task (the working copies of its pair):
    put it where the initializer expects the objects in memory."""

    def _objects(self) -> Mapping[str, Any]:
        return getattr(_TASK, "objects", None) or {}

    def __getitem__(self, key: str) -> Any:
        try:
            return self._objects()[key]
        except KeyError:
            raise KeyError(f"{key!r} was not shipped with this task") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._objects())

    def __len__(self) -> int:
        return len(self._objects())


def _run_task(
    fn: Callable[[Any], Any], token: str, initializer: Callable[..., Any] | None, initargs: tuple,
    env: dict[str, str], item: Any, shipped: dict[str, Any],
) -> tuple[Any, float]:
    """One task in a worker: the initializer once per run (``token``) and worker process, then ``fn(item)``;
    returns the result and the seconds ``fn`` took. A worker runs the tasks of one run at a time (a task of
    another run waits for the running ones, then initializes the worker for its own)."""
    os.environ.update(env)
    with _STATE_LOCK:
        while _STATE["token"] != token and _STATE["active"] > 0:
            _STATE_LOCK.wait()
        if _STATE["token"] != token:
            _STATE["token"] = None
            if initializer is not None:
                initializer(*initargs)
            _STATE["token"] = token
        _STATE["active"] += 1
    _TASK.objects = shipped
    try:
        t0 = time.perf_counter()
        result = fn(item)
        return result, time.perf_counter() - t0
    finally:
        _TASK.objects = None
        with _STATE_LOCK:
            _STATE["active"] -= 1
            _STATE_LOCK.notify_all()


def _release(token: str, finalizer: Callable[[], Any] | None) -> None:
    """After a run: forget its state in this worker (``finalizer``, e.g. the loaded working copies)."""
    with _STATE_LOCK:
        if _STATE["token"] == token and _STATE["active"] == 0:
            _STATE["token"] = None
            if finalizer is not None:
                finalizer()


def _unreadable(paths: list[str]) -> list[str]:
    """The files of ``paths`` that this process cannot read."""
    return [p for p in paths if not (os.path.isfile(p) and os.access(p, os.R_OK))]


def _probe(paths: list[str]) -> dict[str, Any]:
    """What a worker reports before the tasks go out: which of the files it cannot read, its process,
    its threading environment and the engine's version."""
    import socket

    from engine import __version__

    bad = _unreadable(paths)
    return {"pid": os.getpid(), "host": socket.gethostname(), "engine": __version__, "unreadable": len(bad),
            "example": bad[0] if bad else "", "omp": os.environ.get("OMP_NUM_THREADS", "")}


# --------------------------------------------------------------------------- client side
_LOCAL_CLUSTERS: dict[int, Any] = {}
_LOCAL_LOCK = threading.Lock()


def _close_local_clusters() -> None:
    for cluster in list(_LOCAL_CLUSTERS.values()):
        try:
            cluster.close()
        except Exception:  # pragma: no cover - shutting down anyway
            pass
    _LOCAL_CLUSTERS.clear()


def local_cluster(n_workers: int) -> Any:
    """The ``LocalCluster`` of ``local:N`` (N worker processes of one thread each, on 127.0.0.1): started on
    first use, then kept for this process's later runs."""
    with _LOCAL_LOCK:
        cluster = _LOCAL_CLUSTERS.get(n_workers)
        if cluster is not None and getattr(cluster, "status", None) is not None and cluster.status.name == "running":
            return cluster
        import importlib.util

        from distributed import LocalCluster

        dashboard = "127.0.0.1:0" if importlib.util.find_spec("bokeh") is not None else None
        log.info("starting a local Dask cluster of %d worker processes", n_workers)
        try:
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=dashboard)
        except Exception as exc:
            raise SchedulerError(f"local:{n_workers}", f"cannot start a local cluster: {exc}",
                                 "A script that runs the pipeline must guard its entry point with "
                                 "`if __name__ == '__main__':` (the workers are spawned).") from exc
        if not _LOCAL_CLUSTERS:
            atexit.register(_close_local_clusters)
        _LOCAL_CLUSTERS[n_workers] = cluster
        if dashboard is not None:
            log.info("local Dask cluster: dashboard at %s", cluster.dashboard_link)
        return cluster


def connect(scheduler: str, timeout: float | None = None) -> Any:
    """A ``distributed.Client`` of ``scheduler`` (an address or ``local:N``); a :class:`SchedulerError`
    after ``timeout`` seconds (default :data:`CONNECT_TIMEOUT`) when it does not answer."""
    timeout = CONNECT_TIMEOUT if timeout is None else timeout
    from distributed import Client

    dlog = logging.getLogger("distributed")
    if dlog.level == logging.INFO:  # Dask's default (its connections, a local cluster's scheduler): our log says
        dlog.setLevel(logging.WARNING)  # what the run did; a level set on purpose is left as it is
    target: Any = scheduler
    if scheduler.startswith("local:"):
        target = local_cluster(int(scheduler.split(":", 1)[1]))
    try:
        return Client(target, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise SchedulerError(
            scheduler, f"no answer within {timeout:g} s ({type(exc).__name__}: {exc})",
            "Check that `dask scheduler` runs there and that its port is open to this machine (a firewall, "
            "another port, a scheduler on another interface), or run without it: `--scheduler pool`.",
        ) from None


def check_versions(client: Any, scheduler: str) -> None:
    """Dask's version check of this process, the scheduler and the workers. A mismatch of a package that
    makes the results (:data:`RESULT_PACKAGES`) is a :class:`SchedulerError`; of another, a warning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            versions = client.get_versions(check=True, packages=list(RESULT_PACKAGES))
        except ValueError as exc:  # Dask versions that raise on a mismatch
            raise SchedulerError(scheduler, f"versions differ between this process and the cluster: {exc}",
                                 _VERSION_HINT) from None
    table = "\n".join(str(w.message) for w in caught if "mismatch" in str(w.message).lower())
    mine = versions.get("client", {}).get("packages", {})
    bad = []
    for addr, info in (versions.get("workers") or {}).items():
        theirs = (info or {}).get("packages", {})
        for pkg in RESULT_PACKAGES:
            if mine.get(pkg) != theirs.get(pkg):
                bad.append(f"{pkg} {mine.get(pkg) or 'missing'} here, {theirs.get(pkg) or 'missing'} on {addr}")
    if bad:
        shown = "; ".join(bad[:6]) + (f"; and {len(bad) - 6} more" if len(bad) > 6 else "")
        raise SchedulerError(scheduler, f"the workers run other versions: {shown}", _VERSION_HINT)
    if table:
        log.warning("Dask version check: %s", table)


_VERSION_HINT = ("Install the same versions on the workers as here (requirements/base.txt and this Wednesday, "
                 "`pip install -e . --no-deps`), then restart them; the results are the same only with the same "
                 "code and libraries.")


class DaskExecutor:
    """Runs ``fn(item)`` on the workers of a Dask scheduler (the :class:`engine.core.executor.Executor`
    interface).

    ``initializer(*initargs)`` runs once per run in every worker process before its first task (what the
    local pool's initializer does). ``files``: the files ``initargs`` point the workers at (checked on every
    worker); ``objects``: the same data in memory, by name, and ``needs(item)``: the names a task reads.
    When the workers cannot read ``files`` (or ``ship``, or there are no files), the objects are scattered
    and ``ship_initargs`` are the initializer's arguments instead, with a :class:`Shipped` where the objects
    go. ``finalizer()`` runs in every worker after the run (to free what the initializer loaded).
    """

    def __init__(
        self,
        scheduler: str,
        initializer: Callable[..., Any] | None = None,
        initargs: tuple = (),
        *,
        files: Mapping[str, str] | None = None,
        objects: Mapping[str, Any] | None = None,
        needs: Callable[[Any], Iterable[str]] | None = None,
        ship_initargs: tuple | None = None,
        ship: bool = False,
        finalizer: Callable[[], Any] | None = None,
        retries: int = 2,
        max_pending: int | None = None,
        timeout: float | None = None,
        what: str = "working-copy files",
    ):
        self.scheduler = scheduler
        #: what ``files`` are, for the log
        self.what = what
        self.initializer = initializer
        self.initargs = initargs
        self.files = dict(files) if files is not None else None
        self.objects = objects
        self.needs = needs
        self.ship_initargs = ship_initargs
        self.ship = ship
        self.finalizer = finalizer
        self.retries = retries
        self.max_pending = max_pending
        self.timeout = timeout
        #: the last run's numbers: route, workers, tasks, task_seconds, wall_seconds, cancelled, shipped
        self.stats: dict[str, Any] = {}

    # ------------------------------------------------------------------ placement
    def _choose_route(self, client: Any, progress: Progress) -> str:
        """``"shared"`` (the workers read the files), ``"ship"`` (the objects are scattered) or ``"none"``
        (the tasks read nothing), after checking every worker (it runs Wednesday's code, of this version,
        single-threaded); logged."""
        can_ship = self.objects is not None and self.ship_initargs is not None and self.needs is not None
        paths = sorted(set(self.files.values())) if self.files is not None and not (self.ship and can_ship) else []
        try:
            reports = client.run(_probe, paths)
        except WednesdayError:
            raise
        except Exception as exc:
            raise SchedulerError(self.scheduler, f"the workers cannot run Wednesday's code ({type(exc).__name__}: "
                                 f"{exc})", _VERSION_HINT) from exc
        progress.check()
        from engine import __version__

        for addr, r in reports.items():
            if r["engine"] != __version__:
                raise SchedulerError(self.scheduler, f"worker {addr} runs Wednesday {r['engine']}, this is "
                                     f"{__version__}", _VERSION_HINT)
            if r["omp"] != "1":
                log.warning("Dask worker %s (%s, pid %s): OMP_NUM_THREADS is %r, not 1; start the workers with "
                            "`dask worker` (its nanny sets it) so that results are the same as the local pool's",
                            addr, r["host"], r["pid"], r["omp"])
        if self.files is None:
            if not can_ship:
                return "none"
            log.info("Dask: the working copies go to the workers from this process (they have no files)")
            return "ship"
        if self.ship and can_ship:
            log.info("Dask: the working copies go to the workers from this process (ship_scans)")
            return "ship"
        blind = {a: r for a, r in reports.items() if r["unreadable"]}
        if not blind:
            log.info("Dask: %d workers read the %d %s from shared storage", len(reports), len(paths), self.what)
            return "shared"
        a, r = next(iter(blind.items()))
        if not can_ship:
            raise SchedulerError(self.scheduler, f"worker {a} ({r['host']}) cannot read {r['unreadable']} of the "
                                 f"{len(paths)} files, e.g. {r['example']}",
                                 "Put the results folder on storage that the workers mount at the same path.")
        log.info("Dask: %d of %d workers cannot read the working-copy files (worker %s on %s: %d of %d, e.g. %s); "
                 "the working copies go to the workers from this process", len(blind), len(reports), a, r["host"],
                 r["unreadable"], len(paths), r["example"])
        return "ship"

    def _wait_for_workers(self, client: Any, progress: Progress) -> None:
        told = False
        while True:
            progress.check()
            try:
                client.wait_for_workers(1, timeout=1.0)
                return
            except (TimeoutError, OSError):
                if not told:
                    log.info("Dask scheduler %s has no workers yet; waiting for the first one", self.scheduler)
                    told = True

    # ------------------------------------------------------------------ running
    def map_unordered(
        self, fn: Callable[[T], R], items: Iterable[T], progress: Progress | None = None
    ) -> Iterator[tuple[T, R]]:
        progress = progress or NullProgress()
        todo = list(items)
        if not todo:
            return
        t_start = time.perf_counter()
        client = connect(self.scheduler, self.timeout)
        token = uuid.uuid4().hex
        pending: dict[Any, T] = {}
        route = "none"
        stats: dict[str, Any] = {"tasks": 0, "task_seconds": 0.0, "cancelled": 0, "shipped": 0}
        self.stats = stats
        try:
            check_versions(client, self.scheduler)
            self._wait_for_workers(client, progress)
            route = self._choose_route(client, progress)
            nthreads = sum(client.nthreads().values()) or 1
            max_pending = self.max_pending or max(4, 4 * nthreads)
            stats.update(route=route, workers=len(client.nthreads()), threads=nthreads)
            from distributed import as_completed

            from engine.core.o3dutil import ENV as O3D_ENV
            from engine.core.o3dutil import threads

            env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                   O3D_ENV: str(threads())}
            args = self.ship_initargs if route == "ship" else self.initargs
            [init_future] = client.scatter([args], hash=False)
            uses: Counter[str] = Counter()
            if route == "ship":
                assert self.needs is not None
                for x in todo:
                    uses.update(self.needs(x))
            scattered: dict[str, Any] = {}
            name = getattr(fn, "__name__", "task").strip("_") or "task"
            ac = as_completed(loop=client.loop)
            ready = threading.Event()  # set when a task finishes
            it = iter(todo)
            exhausted = False
            while True:
                while not exhausted and len(pending) < max_pending:
                    progress.check()
                    try:
                        item = next(it)
                    except StopIteration:
                        exhausted = True
                        break
                    shipped: dict[str, Any] = {}
                    if route == "ship":
                        assert self.needs is not None and self.objects is not None
                        for n in self.needs(item):
                            if n not in scattered:
                                scattered[n] = client.scatter(self.objects[n], hash=False)
                                stats["shipped"] += 1
                            shipped[n] = scattered[n]
                    fut = client.submit(_run_task, fn, token, self.initializer, init_future, env, item, shipped,
                                        key=f"{name}-{uuid.uuid4().hex}", pure=False, retries=self.retries)
                    pending[fut] = item
                    fut.add_done_callback(lambda _f: ready.set())
                    ac.add(fut)
                if not pending:
                    break
                ready.clear()
                if not ac.has_ready():
                    ready.wait(0.2)  # until a task finishes; at most 0.2 s, to see a cancel
                done = ac.next_batch(block=False) if ac.has_ready() else []
                progress.check()
                for f in done:
                    item = pending.pop(f)
                    res, seconds = self._result(f, item)
                    stats["tasks"] += 1
                    stats["task_seconds"] += seconds
                    if route == "ship":
                        assert self.needs is not None
                        for n in self.needs(item):
                            uses[n] -= 1
                            if uses[n] <= 0:
                                scattered.pop(n, None)  # released: no task left needs it
                    yield item, res
            stats["wall_seconds"] = time.perf_counter() - t_start
            per = (stats["wall_seconds"] * nthreads - stats["task_seconds"]) / max(1, stats["tasks"])
            log.info("Dask: %d tasks on %d workers (%s) in %.1f s; task time %.1f s; overhead %.3f s per task "
                     "and worker thread", stats["tasks"], stats["workers"], route, stats["wall_seconds"],
                     stats["task_seconds"], per)
        finally:
            if pending:
                stats["cancelled"] = len(pending)
                try:
                    client.cancel(list(pending))
                except Exception as exc:  # pragma: no cover - the connection is gone anyway
                    log.debug("cancelling %d tasks: %s", len(pending), exc)
                log.info("Dask: cancelled %d pending tasks", len(pending))
            pending.clear()
            try:
                client.run(_release, token, self.finalizer)
            except Exception as exc:  # a worker gone, or the scheduler: nothing to release there
                log.debug("releasing the workers' state: %s", exc)
            client.close()

    def _result(self, fut: Any, item: Any) -> tuple[Any, float]:
        from distributed import KilledWorker

        try:
            return fut.result()  # type: ignore[no-any-return]
        except KilledWorker as exc:
            w = getattr(exc, "last_worker", None)
            worker = getattr(w, "address", None) or str(w)
            host = getattr(w, "host", "")
            raise SchedulerError(
                self.scheduler,
                f"task {item!r} was running each time a worker died under it ({exc.allowed_failures + 1} "
                f"workers; the last: {worker}{f' on {host}' if host else ''}): out of memory?",
                "Give the workers more memory (`dask worker --memory-limit`, or fewer workers per machine), and "
                "fewer threads per worker (`--nthreads 1`). When a worker runs on this machine, `--scan-memory` "
                "lowers what Wednesday itself holds. The pairs that finished are kept: run again to go on.",
            ) from None
        except WednesdayError:
            raise
        except Exception as exc:
            from distributed.client import FutureCancelledError

            if isinstance(exc, FutureCancelledError):
                raise SchedulerError(self.scheduler, f"task {item!r} was cancelled by the cluster ({exc}); "
                                     "was the connection to the scheduler lost?",
                                     "Run again when the scheduler is back: the pairs that finished are kept.") from None
            raise
