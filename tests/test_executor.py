"""The local process pool (engine/core/executor.py): workers end with the process that started them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (ended, not yet reaped by init) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_a_killed_parent_takes_its_workers_with_it(tmp_path: Path) -> None:
    """A run killed outright (SIGKILL: no clean shutdown) leaves no worker behind finishing queued tasks."""
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from engine.core.executor import ProcessExecutor
        from tests.test_executor import _slow_task

        if __name__ == "__main__":
            for _ in ProcessExecutor(workers=1).map_unordered(_slow_task, [{str(tmp_path)!r}] * 3):
                pass
    """))
    parent = subprocess.Popen([sys.executable, str(script)], cwd=REPO)
    pid_file = tmp_path / "worker.pid"
    try:
        deadline = time.monotonic() + 60
        while not pid_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert pid_file.is_file(), "the worker never started its task"
        worker = int(pid_file.read_text())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 15
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(worker), "the worker outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def _slow_task(folder: str) -> int:
    (Path(folder) / "worker.pid").write_text(str(os.getpid()))
    time.sleep(60)
    return 0
