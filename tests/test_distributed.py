"""Pairwise registration on a Dask cluster (engine.core.distributed), on loopback only: the same results as
the local process pool, a worker killed mid-run, an unreachable scheduler, cancelling, shipping the working
copies when the workers cannot read their files, and the scheduler setting."""

from __future__ import annotations

import logging
import os
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("distributed")

from distributed import Client, LocalCluster  # noqa: E402

import engine.core.distributed as dist  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.errors import Cancelled, ConfigError, SchedulerError  # noqa: E402
from engine.core.progress import NullProgress, RecordingProgress  # noqa: E402
from engine.io import read_folder  # noqa: E402
from engine.stages.base import StageStatus  # noqa: E402
from engine.synthetic import make_dataset, save_dataset  # noqa: E402


def _cluster(**kw) -> LocalCluster:
    return LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None, **kw)


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four small synthetic room scans with large overlaps: six pairs of about a second each."""
    d = tmp_path_factory.mktemp("dask") / "scans"
    save_dataset(make_dataset(kind="room", n_scans=4, seed=3, points_per_scan=4000, overlap="random",
                              overlap_range=(0.5, 0.9)), d)
    return d


@pytest.fixture(scope="module")
def cluster():
    c = _cluster()
    yield c
    c.close()


def _pipeline(scans: Path, work: Path, **pairwise) -> Pipeline:
    cfg = PipelineConfig.from_dict({"pairwise": {"workers": 2, **pairwise}})
    return Pipeline(read_folder(scans).scans, cfg, work_dir=work)


def _edges(pipe: Pipeline) -> dict:
    return {e.key: e.target_from_source.copy() for e in pipe.graph.edges}


def _same(a: Pipeline, b: Pipeline) -> None:
    pa, pb = a.poses(), b.poses()
    assert set(pa) == set(pb) and all(np.array_equal(pa[k], pb[k]) for k in pa)
    ea, eb = _edges(a), _edges(b)
    assert set(ea) == set(eb) and all(np.array_equal(ea[k], eb[k]) for k in ea)


@pytest.fixture(scope="module")
def pool_run(scans: Path, tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    """The reference: the local process pool (single-threaded workers, like the serial registration of
    each pair in a fresh process)."""
    pipe = _pipeline(scans, tmp_path_factory.mktemp("pool"))
    pipe.run()
    return pipe


# --------------------------------------------------------------------------- the setting
def test_scheduler_setting_forms() -> None:
    n = dist.normalize_scheduler
    assert n(None) is None and n("  ") is None
    assert n("tcp://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
    assert n("10.0.0.5:9000") == "tcp://10.0.0.5:9000"
    assert n("head-node") == "tcp://head-node:8786"
    assert n("localhost:8786") == "tcp://localhost:8786"
    assert n("tls://sched.example.org:8786") == "tls://sched.example.org:8786"
    assert n("local:4") == "local:4" and n("Pool") == "pool"
    for bad in ("local", "local:0", "http://x:1", "tcp://x:99999", "a b"):
        with pytest.raises(ValueError):
            n(bad)
    with pytest.raises(ConfigError, match="pairwise.scheduler"):
        PipelineConfig.from_dict({"pairwise": {"scheduler": "local:zero"}})
    assert PipelineConfig.from_dict({"pairwise": {"scheduler": "h:1"}}).pairwise.scheduler == "tcp://h:1"


def test_scheduler_precedence(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(dist.ENV, raising=False)
    assert dist.resolve_scheduler(None) == (None, f"${dist.ENV}")
    monkeypatch.setenv(dist.ENV, "tcp://10.1.1.1:8786")
    assert dist.resolve_scheduler(None) == ("tcp://10.1.1.1:8786", f"${dist.ENV}")
    assert dist.resolve_scheduler("local:2") == ("local:2", "pairwise.scheduler")  # the config wins
    assert dist.resolve_scheduler("pool") == (None, "pairwise.scheduler")  # also over the environment
    monkeypatch.setenv(dist.ENV, "ftp://x")
    with pytest.raises(ConfigError, match=dist.ENV):
        dist.resolve_scheduler(None)


def test_cli_takes_and_checks_the_scheduler(scans: Path, tmp_path: Path) -> None:
    from engine.cli.main import app

    runner = CliRunner()
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:  # the command sets up its own logging
        r = runner.invoke(app, ["align", str(scans), "-o", str(tmp_path / "out"), "-q", "--scheduler", "udp://x:1"])
    finally:
        for h in list(root.handlers):
            if h not in handlers:
                root.removeHandler(h)
                h.close()
        for h in handlers:
            if h not in root.handlers:
                root.addHandler(h)
        root.setLevel(level)
    assert r.exit_code == 1 and "unknown protocol 'udp'" in r.output
    r = runner.invoke(app, ["resume", "--help"])
    assert "--scheduler" in r.output and "--ship-scans" in r.output


def test_where_the_pairs_run_makes_nothing_stale(pool_run: Pipeline) -> None:
    cfg = pool_run.config
    pool_run.set_config(PipelineConfig.from_dict(
        {**cfg.model_dump(), "pairwise": {**cfg.pairwise.model_dump(), "scheduler": "local:3", "ship_scans": True}}))
    try:
        assert all(pool_run.status[s] == StageStatus.DONE for s in pool_run.stages)
    finally:
        pool_run.set_config(cfg)


# --------------------------------------------------------------------------- faults
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(60)
def test_unreachable_scheduler_is_a_typed_error_quickly(scans: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    with pytest.raises(SchedulerError, match="no answer within 2 s") as exc:
        list(dist.DaskExecutor(address, timeout=2).map_unordered(abs, [1, 2]))
    assert exc.value.address == address and exc.value.hint
    assert time.perf_counter() - t0 < 15
    # the same through the pipeline, with the default timeout shortened
    monkeypatch.setattr(dist, "CONNECT_TIMEOUT", 2.0)
    pipe = _pipeline(scans, tmp_path, scheduler=address)
    t0 = time.perf_counter()
    with pytest.raises(SchedulerError, match=address):
        pipe.run()
    assert time.perf_counter() - t0 < 60  # preparing the scans included
    assert pipe.status["pairwise"] == StageStatus.FAILED


# --------------------------------------------------------------------------- results
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_dask_gives_the_local_pools_results(scans: Path, cluster, pool_run: Pipeline, tmp_path: Path,
                                           caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="engine.core.distributed")
    pipe = _pipeline(scans, tmp_path / "shared", scheduler=cluster.scheduler_address)
    pipe.run()
    _same(pool_run, pipe)
    assert "read the 4 working-copy files from shared storage" in caplog.text
    caplog.clear()
    shipped = _pipeline(scans, tmp_path / "shipped", scheduler=cluster.scheduler_address, ship_scans=True)
    shipped.run()
    _same(pool_run, shipped)
    assert "(ship_scans)" in caplog.text


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_working_copies_are_shipped_when_the_workers_cannot_read_them(
        scans: Path, cluster, pool_run: Pipeline, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    def see(blind: bool) -> None:  # in each worker: every file unreadable, or back to the real check
        import engine.core.distributed as d

        if not hasattr(d, "_real_unreadable"):
            d._real_unreadable = d._unreadable  # type: ignore[attr-defined]
        d._unreadable = list if blind else d._real_unreadable  # type: ignore[attr-defined,assignment]

    caplog.set_level(logging.INFO, logger="engine.core.distributed")
    with Client(cluster, set_as_default=False) as client:
        client.run(see, True)
        try:
            pipe = _pipeline(scans, tmp_path, scheduler=cluster.scheduler_address)
            pipe.run()
        finally:
            client.run(see, False)
    assert "2 of 2 workers cannot read the working-copy files" in caplog.text
    _same(pool_run, pipe)


class _KillAfterFirst(NullProgress):
    """SIGKILLs one worker process when the first pair is in (the others are running then)."""

    def __init__(self, pid: int):
        super().__init__()
        self.pid, self.killed = pid, False

    def advance(self, n: int = 1) -> None:
        super().advance(n)
        if self.task == "pairwise" and not self.killed:
            os.kill(self.pid, signal.SIGKILL)
            self.killed = True


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_worker_killed_mid_run_loses_only_its_tasks(scans: Path, pool_run: Pipeline, tmp_path: Path) -> None:
    with _cluster() as c, Client(c, set_as_default=False) as client:
        pids = sorted(client.run(os.getpid).values())
        pipe = _pipeline(scans, tmp_path, scheduler=c.scheduler_address)
        pipe.prepare()
        progress = _KillAfterFirst(pids[0])
        pipe.run(progress)
        assert progress.killed
        assert pipe.results["pairwise"].summary["candidate_pairs"] == 6
    _same(pool_run, pipe)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_worker_that_dies_under_a_task_is_named(tmp_path: Path) -> None:
    import dask

    class KillAll(NullProgress):
        def __init__(self, pids: list[int]):
            super().__init__()
            self.pids, self.t0 = pids, time.perf_counter()

        def check(self) -> None:
            if self.pids and time.perf_counter() - self.t0 > 1.5:
                for p in self.pids:
                    os.kill(p, signal.SIGKILL)
                self.pids = []

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with _cluster() as c, Client(c, set_as_default=False) as client:
            pids = list(client.run(os.getpid).values())
            ex = dist.DaskExecutor(c.scheduler_address, retries=0)
            with pytest.raises(SchedulerError, match="died under it") as exc:
                list(ex.map_unordered(time.sleep, [20.0, 20.0], KillAll(pids)))
            assert "--scan-memory" in exc.value.hint and "--memory-limit" in exc.value.hint


# --------------------------------------------------------------------------- cancelling
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_cancel_keeps_the_finished_pairs(scans: Path, cluster, tmp_path: Path,
                                         caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="engine.core.distributed")
    pipe = _pipeline(scans, tmp_path, scheduler=cluster.scheduler_address)
    pipe.prepare()
    with pytest.raises(Cancelled):
        pipe.run(RecordingProgress(cancel_after=1))
    assert "Dask: cancelled" in caplog.text
    with Client(cluster, set_as_default=False) as client:  # nothing left running on the cluster
        deadline = time.perf_counter() + 20
        while client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) and \
                time.perf_counter() < deadline:
            time.sleep(0.2)
        assert client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) == 0
    again = _pipeline(scans, tmp_path, scheduler=cluster.scheduler_address)
    again.run()
    assert 1 <= again.results["pairwise"].summary["from_cache"] < 6


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_executor_cancels_its_pending_tasks(cluster) -> None:
    ex = dist.DaskExecutor(cluster.scheduler_address, max_pending=4)
    progress = RecordingProgress()
    got = []
    with pytest.raises(Cancelled):
        for item, _ in ex.map_unordered(time.sleep, [0.2] + [5.0] * 9, progress):
            got.append(item)
            progress.token.cancel()
    assert got == [0.2]
    assert ex.stats["cancelled"] == 3 and ex.stats["tasks"] == 1  # the other three submitted (at most 4 pending)


def test_the_scans_are_prepared_on_the_cluster(scans: Path, cluster, pool_run: Pipeline, tmp_path: Path,
                                               caplog: pytest.LogCaptureFixture) -> None:
    """With a scheduler, the workers read the scan files and prepare the working copies (into the shared
    cache): the same copies as prepared here, bit for bit, and the same result."""
    caplog.set_level(logging.INFO)
    pipe = _pipeline(scans, tmp_path / "remote", scheduler=cluster.scheduler_address)
    pipe.prepare()
    assert "preparing 4 scans on the Dask scheduler" in caplog.text
    assert "workers read the 4 scan files from shared storage" in caplog.text
    for n, ws in pipe.working.items():
        ref = pool_run.working[n]
        for a in ("coarse", "coarse_normals", "features", "fine", "fine_normals"):
            assert np.array_equal(getattr(ws, a), getattr(ref, a)), (n, a)
        assert Path(pipe.working_files[n]).is_file()
    pipe.run()
    _same(pool_run, pipe)
    # a second pipeline over the same work folder finds every copy in the cache: nothing goes to the cluster
    caplog.clear()
    again = _pipeline(scans, tmp_path / "remote", scheduler=cluster.scheduler_address)
    again.prepare()
    assert "preparing" not in caplog.text or "on the Dask scheduler" not in caplog.text
