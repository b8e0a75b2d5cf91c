"""The log of this session (engine and GUI messages), for the details behind a message."""

from __future__ import annotations

import html
import logging

from PySide6 import QtCore, QtGui, QtWidgets


class _Emitter(QtCore.QObject):
    record = QtCore.Signal(str, int)


class QtLogHandler(logging.Handler):
    """A logging handler that hands records to the GUI thread through a queued signal."""

    def __init__(self, level: int = logging.INFO):
        super().__init__(level)
        self.emitter = _Emitter()
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.emitter.record.emit(self.format(record), record.levelno)
        except RuntimeError:  # the widget is gone (shutdown)
            pass


class LogView(QtWidgets.QPlainTextEdit):
    def __init__(self, parent: QtWidgets.QWidget | None = None, max_lines: int = 5000):
        super().__init__(parent)
        self.setObjectName("logView")
        self.setReadOnly(True)
        self.setMaximumBlockCount(max_lines)
        self.setFont(QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont))
        self.handler = QtLogHandler()
        self.handler.emitter.record.connect(self.append_record)
        logging.getLogger().addHandler(self.handler)
        if logging.getLogger().level > logging.INFO or logging.getLogger().level == logging.NOTSET:
            logging.getLogger().setLevel(logging.INFO)

    def append_record(self, text: str, level: int) -> None:
        color = "#c62828" if level >= logging.ERROR else ("#b26a00" if level >= logging.WARNING else None)
        if color:
            self.appendHtml(f"<span style='color:{color}'>{html.escape(text)}</span>")
        else:
            self.appendPlainText(text)

    def detach(self) -> None:
        logging.getLogger().removeHandler(self.handler)
