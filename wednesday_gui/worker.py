"""Running engine work off the GUI thread: one job at a time in a QThread, its result back as a signal.

Progress and the other session events reach the GUI through :class:`SessionBridge` (queued signals, so
slots always run on the GUI thread); cancelling goes through ``Session.cancel`` (thread-safe).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from PySide6 import QtCore

from engine.app.session import Session

log = logging.getLogger(__name__)


class SessionBridge(QtCore.QObject):
    """Re-emits every session event as a Qt signal, delivered on the GUI thread (queued when the event
    comes from the worker thread)."""

    event = QtCore.Signal(str, object)

    def __init__(self, session: Session, parent: QtCore.QObject | None = None):
        super().__init__(parent)
        self.session = session
        session.subscribe(self._forward)

    def _forward(self, event: str, info: dict[str, Any]) -> None:
        self.event.emit(event, info)

    def detach(self) -> None:
        self.session.unsubscribe(self._forward)


class _JobThread(QtCore.QThread):
    done = QtCore.Signal(object, object)

    def __init__(self, fn: Callable[[], Any], parent: QtCore.QObject | None = None):
        super().__init__(parent)
        self._fn = fn

    def run(self) -> None:
        try:
            result = self._fn()
        except BaseException as exc:  # everything reaches the GUI as a message, never a crash
            if not isinstance(exc, Exception):
                log.error("worker stopped by %s", type(exc).__name__)
            self.done.emit(None, exc)
        else:
            self.done.emit(result, None)


class JobRunner(QtCore.QObject):
    """Runs one callable at a time in a worker thread.

    ``started(label)`` when it begins, ``finished(label, result, error)`` on the GUI thread when it ends
    (``error`` is the exception the callable raised, or None).
    """

    started = QtCore.Signal(str)
    finished = QtCore.Signal(str, object, object)

    def __init__(self, parent: QtCore.QObject | None = None):
        super().__init__(parent)
        self._thread: _JobThread | None = None
        self._label = ""
        self._callback: Callable[[Any, BaseException | None], None] | None = None

    @property
    def busy(self) -> bool:
        return self._thread is not None

    @property
    def label(self) -> str:
        return self._label

    def start(self, label: str, fn: Callable[[], Any],
              callback: Callable[[Any, BaseException | None], None] | None = None) -> bool:
        if self._thread is not None:
            log.warning("job %r refused: %r is running", label, self._label)
            return False
        self._label = label
        self._callback = callback
        th = _JobThread(fn, self)
        th.done.connect(self._on_done)
        self._thread = th
        th.start()
        self.started.emit(label)
        return True

    def _on_done(self, result: Any, error: BaseException | None) -> None:
        th, label, cb = self._thread, self._label, self._callback
        if th is not None:
            th.wait()
            th.deleteLater()
        self._thread, self._callback = None, None
        if cb is not None:
            try:
                cb(result, error)
            except Exception:
                log.exception("job callback for %r failed", label)
        self.finished.emit(label, result, error)

    def wait(self, ms: int = 60000) -> bool:
        """Block until the running job ends (used when the window closes)."""
        th = self._thread
        if th is None:
            return True
        ok = th.wait(ms)
        if ok:
            # deliver the queued result now, so nothing arrives after the window is gone
            QtCore.QCoreApplication.sendPostedEvents(self)
        return ok
