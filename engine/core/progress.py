"""Progress reporting and cancellation: one small protocol for the CLI (tqdm), the GUI (Qt signals,
through :class:`CallbackProgress`) and tests.

Stages call ``progress.start(task, total)``, ``progress.advance(n)``, and ``progress.check()``
(which raises :class:`engine.core.errors.Cancelled` once cancellation was requested).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from engine.core.errors import Cancelled

log = logging.getLogger(__name__)


class CancelToken:
    """Thread-safe cancellation flag shared by the caller and the running work."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    def reset(self) -> None:
        self._event.clear()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()


@runtime_checkable
class Progress(Protocol):
    token: CancelToken

    def start(self, task: str, total: int | None = None) -> None: ...

    def advance(self, n: int = 1) -> None: ...

    def message(self, text: str) -> None: ...

    def finish(self) -> None: ...

    def check(self) -> None: ...


class _Base:
    def __init__(self, token: CancelToken | None = None):
        self.token = token or CancelToken()
        self.task = ""
        self.total: int | None = None
        self.done = 0

    def start(self, task: str, total: int | None = None) -> None:
        self.task, self.total, self.done = task, total, 0

    def advance(self, n: int = 1) -> None:
        self.done += n

    def message(self, text: str) -> None:
        log.debug("%s: %s", self.task or "progress", text)

    def finish(self) -> None:
        pass

    def check(self) -> None:
        if self.token.cancelled:
            raise Cancelled(self.task or "operation")


class NullProgress(_Base):
    """Progress that shows nothing but still honours cancellation."""


class CallbackProgress(_Base):
    """Forwards every update to ``callback(task, done, total, message)`` (the GUI wraps it in a signal).

    Updates are rate limited to ``min_interval`` seconds, except the first and the last of a task.
    """

    def __init__(
        self,
        callback: Callable[[str, int, int | None, str], None],
        token: CancelToken | None = None,
        min_interval: float = 0.05,
    ):
        super().__init__(token)
        self._cb = callback
        self._min = min_interval
        self._last = 0.0

    def start(self, task: str, total: int | None = None) -> None:
        super().start(task, total)
        self._last = time.monotonic()
        self._cb(task, 0, total, "")

    def advance(self, n: int = 1) -> None:
        super().advance(n)
        now = time.monotonic()
        if now - self._last >= self._min or (self.total is not None and self.done >= self.total):
            self._last = now
            self._cb(self.task, self.done, self.total, "")

    def message(self, text: str) -> None:
        super().message(text)
        self._cb(self.task, self.done, self.total, text)

    def finish(self) -> None:
        self._cb(self.task, self.done, self.total, "done")


#: what a task's steps count, for the rates tqdm shows ("1.2 pairs/s")
_UNITS = {"pairwise": " pairs", "reading scans": " scans", "preparing scans": " scans", "loading previews": " scans",
          "exporting": " points", "relocating scans": " scans", "translation_reestimation": " edges",
          "spanning_tree": " scans",
          "rotation_averaging": " iterations", "diffusion_refinement": " steps"}


class TqdmProgress(_Base):
    """A tqdm bar per task, on stderr (the CLI's default)."""

    def __init__(self, token: CancelToken | None = None, disable: bool = False):
        super().__init__(token)
        self._bar = None
        self._disable = disable

    def start(self, task: str, total: int | None = None) -> None:
        from tqdm.auto import tqdm

        self.finish()
        super().start(task, total)
        # disable=None: no bar when stderr is not a terminal (a log file gets the log lines, not \r frames)
        self._bar = tqdm(total=total, desc=task, unit=_UNITS.get(task, " steps"), leave=False,
                         disable=True if self._disable else None, dynamic_ncols=True)

    def advance(self, n: int = 1) -> None:
        super().advance(n)
        if self._bar is not None:
            self._bar.update(n)

    def message(self, text: str) -> None:
        super().message(text)
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=True)

    def finish(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class RecordingProgress(_Base):
    """Keeps every event (tests use it to check that stages report progress); can cancel itself
    after a given number of ``advance`` calls to simulate a user pressing Cancel mid-run."""

    def __init__(self, cancel_after: int | None = None, token: CancelToken | None = None):
        super().__init__(token)
        self.events: list[tuple[str, str, int, int | None]] = []
        self._cancel_after = cancel_after
        self._advances = 0

    def start(self, task: str, total: int | None = None) -> None:
        super().start(task, total)
        self.events.append(("start", task, 0, total))

    def advance(self, n: int = 1) -> None:
        super().advance(n)
        self._advances += 1
        self.events.append(("advance", self.task, self.done, self.total))
        if self._cancel_after is not None and self._advances >= self._cancel_after:
            self.token.cancel()

    def finish(self) -> None:
        self.events.append(("finish", self.task, self.done, self.total))
