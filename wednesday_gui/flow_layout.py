"""A layout that puts its widgets in a row and wraps them onto further rows when the row is too narrow.

Used for the button and control bars of the docks, so that a small window (or a narrow dock) shows every
button whole, on two rows, instead of clipping their labels or forcing the window wider than the screen.
Within a row, widgets whose horizontal size policy can expand share the width left over.
"""

from __future__ import annotations

from PySide6 import QtCore, QtWidgets


class FlowLayout(QtWidgets.QLayout):
    """Left-to-right rows of widgets at their size hints, wrapped when the width runs out."""

    def __init__(self, parent: QtWidgets.QWidget | None = None, spacing: int = 3) -> None:
        super().__init__(parent)
        self._items: list[QtWidgets.QLayoutItem] = []
        self.setSpacing(spacing)
        self.setContentsMargins(0, 0, 0, 0)

    # ------------------------------------------------------------------------------------ QLayout API
    def addItem(self, item: QtWidgets.QLayoutItem) -> None:  # noqa: N802 (Qt's name)
        self._items.append(item)

    def count(self) -> int:
        return len(self._items)

    def itemAt(self, index: int) -> QtWidgets.QLayoutItem | None:  # noqa: N802
        return self._items[index] if 0 <= index < len(self._items) else None

    def takeAt(self, index: int) -> QtWidgets.QLayoutItem | None:  # noqa: N802
        return self._items.pop(index) if 0 <= index < len(self._items) else None

    def expandingDirections(self) -> QtCore.Qt.Orientation:  # noqa: N802
        return QtCore.Qt.Orientation.Horizontal

    def hasHeightForWidth(self) -> bool:  # noqa: N802
        return True

    def heightForWidth(self, width: int) -> int:  # noqa: N802
        return self._place(QtCore.QRect(0, 0, width, 0), apply=False)

    def setGeometry(self, rect: QtCore.QRect) -> None:  # noqa: N802
        super().setGeometry(rect)
        self._place(rect, apply=True)

    def sizeHint(self) -> QtCore.QSize:  # noqa: N802
        """One row of everything."""
        items = self._visible()
        m = self.contentsMargins()
        w = sum(i.sizeHint().width() for i in items) + self.spacing() * max(len(items) - 1, 0)
        h = max((i.sizeHint().height() for i in items), default=0)
        return QtCore.QSize(w + m.left() + m.right(), h + m.top() + m.bottom())

    def minimumSize(self) -> QtCore.QSize:  # noqa: N802
        """The widest single widget: anything wider than that wraps."""
        items = self._visible()
        m = self.contentsMargins()
        w = max((max(i.minimumSize().width(), self._width(i)) for i in items), default=0)
        h = max((i.minimumSize().height() for i in items), default=0)
        return QtCore.QSize(w + m.left() + m.right(), h + m.top() + m.bottom())

    # ---------------------------------------------------------------------------------------- layout
    def _visible(self) -> list[QtWidgets.QLayoutItem]:
        return [i for i in self._items if not i.isEmpty()]

    @staticmethod
    def _width(item: QtWidgets.QLayoutItem) -> int:
        """The width an item takes in a row: its size hint, or its minimum where it may shrink."""
        widget = item.widget()
        hint = item.sizeHint().width()
        if widget is not None and _has(widget, QtWidgets.QSizePolicy.PolicyFlag.ShrinkFlag):
            least = widget.minimumSizeHint().width()  # -1: the widget has none
            return max(item.minimumSize().width(), min(hint, least if least > 0 else hint))
        return hint

    @staticmethod
    def _expands(item: QtWidgets.QLayoutItem) -> bool:
        widget = item.widget()
        return widget is not None and _has(widget, QtWidgets.QSizePolicy.PolicyFlag.ExpandFlag)

    def _rows(self, width: int) -> list[list[QtWidgets.QLayoutItem]]:
        rows: list[list[QtWidgets.QLayoutItem]] = [[]]
        used = 0
        for item in self._visible():
            w = self._width(item)
            if rows[-1] and used + self.spacing() + w > width:
                rows.append([])
                used = 0
            used += (self.spacing() if rows[-1] else 0) + w
            rows[-1].append(item)
        return [r for r in rows if r]

    def _place(self, rect: QtCore.QRect, apply: bool) -> int:
        """Lay the items out in ``rect`` (only measure, unless ``apply``); returns the height needed."""
        m = self.contentsMargins()
        area = rect.adjusted(m.left(), m.top(), -m.right(), -m.bottom())
        y = area.y()
        for row in self._rows(area.width()):
            widths = [self._width(i) for i in row]
            spare = area.width() - sum(widths) - self.spacing() * (len(row) - 1)
            growing = [k for k, i in enumerate(row) if self._expands(i)]
            for n, k in enumerate(growing):  # the spare width, shared out (the first ones get the remainder)
                widths[k] += spare // len(growing) + (1 if n < spare % len(growing) else 0) if spare > 0 else 0
            height = max(i.sizeHint().height() for i in row)
            x = area.x()
            for item, w in zip(row, widths, strict=True):
                if apply:
                    h = min(height, max(item.sizeHint().height(), item.minimumSize().height()))
                    item.setGeometry(QtCore.QRect(x, y + (height - h) // 2, w, h))
                x += w + self.spacing()
            y += height + self.spacing()
        return y - self.spacing() - rect.y() + m.bottom() if y > area.y() else m.top() + m.bottom()


def _has(widget: QtWidgets.QWidget, flag: QtWidgets.QSizePolicy.PolicyFlag) -> bool:
    """Whether the widget's horizontal size policy has ``flag`` (Qt's enums do not combine in Python)."""
    return bool(widget.sizePolicy().horizontalPolicy().value & flag.value)
