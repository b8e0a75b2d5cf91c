"""A parameter form generated from a stage's pydantic config section: one widget per field (check box,
spin box, choice, number), nested sections as groups, the field descriptions as tooltips. The values go
back through ``Session.update_config``, so pydantic validates them and names a bad field."""

from __future__ import annotations

import types
import typing
from typing import Any, Literal, get_args, get_origin

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from PySide6 import QtCore, QtWidgets

INT_MIN, INT_MAX = -(2**31), 2**31 - 1


def _bounds(info: FieldInfo) -> tuple[float | None, float | None]:
    lo = hi = None
    for m in info.metadata:
        for attr, is_lo in (("ge", True), ("gt", True), ("le", False), ("lt", False)):
            v = getattr(m, attr, None)
            if v is not None:
                if is_lo:
                    lo = v
                else:
                    hi = v
    return lo, hi


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _label(name: str) -> str:
    return name.replace("_", " ")


def _tooltip(name: str, info: FieldInfo) -> str:
    lo, hi = _bounds(info)
    parts = [f"<b>{name}</b>"]
    if info.description:
        parts.append(info.description)
    rng = []
    if lo is not None:
        rng.append(f"≥ {lo}")
    if hi is not None:
        rng.append(f"≤ {hi}")
    if rng:
        parts.append("allowed: " + ", ".join(rng))
    default = info.get_default(call_default_factory=True)
    if not isinstance(default, BaseModel):
        parts.append(f"default: {default!r}")
    return "<br>".join(parts)


class _Field:
    """One editable value: its widget, how to show a value and how to read it back."""

    def __init__(self, name: str, info: FieldInfo, on_change: Any):
        self.name = name
        tp, self.optional = _unwrap_optional(info.annotation)
        self.kind = "text"
        self.choices: list[Any] = []
        lo, hi = _bounds(info)
        if get_origin(tp) is Literal:
            self.kind = "choice"
            self.choices = list(get_args(tp))
            w: QtWidgets.QWidget = QtWidgets.QComboBox()
            for c in self.choices:
                w.addItem(str(c))
            w.currentIndexChanged.connect(on_change)
        elif tp is bool:
            self.kind = "bool"
            w = QtWidgets.QCheckBox()
            w.toggled.connect(on_change)
        elif tp is int and not self.optional:
            self.kind = "int"
            w = QtWidgets.QSpinBox()
            w.setRange(int(lo) if lo is not None else INT_MIN, int(hi) if hi is not None else INT_MAX)
            w.setGroupSeparatorShown(True)
            w.valueChanged.connect(on_change)
        else:  # floats (any magnitude: 1e-9 tolerances, 100000 iterations), optional numbers, strings
            self.kind = "float" if tp is float else ("int" if tp is int else "text")
            w = QtWidgets.QLineEdit()
            if self.optional:  # what null means: "auto", unless the field says (json_schema_extra placeholder)
                extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
                w.setPlaceholderText(str(extra.get("placeholder", "auto")))
            w.textEdited.connect(on_change)
        w.setToolTip(_tooltip(name, info))
        w.setObjectName(f"field_{name}")
        self.widget = w

    def set(self, value: Any) -> None:
        w = self.widget
        w.blockSignals(True)
        try:
            if self.kind == "choice":
                assert isinstance(w, QtWidgets.QComboBox)
                w.setCurrentIndex(self.choices.index(value) if value in self.choices else 0)
            elif self.kind == "bool":
                assert isinstance(w, QtWidgets.QCheckBox)
                w.setChecked(bool(value))
            elif isinstance(w, QtWidgets.QSpinBox):
                w.setValue(int(value))
            else:
                assert isinstance(w, QtWidgets.QLineEdit)
                w.setText("" if value is None else (f"{value:.10g}" if isinstance(value, float) else str(value)))
            self.mark(False)
        finally:
            w.blockSignals(False)

    def get(self) -> Any:
        w = self.widget
        if self.kind == "choice":
            assert isinstance(w, QtWidgets.QComboBox)
            return self.choices[w.currentIndex()]
        if self.kind == "bool":
            assert isinstance(w, QtWidgets.QCheckBox)
            return w.isChecked()
        if isinstance(w, QtWidgets.QSpinBox):
            return w.value()
        assert isinstance(w, QtWidgets.QLineEdit)
        text = w.text().strip()
        if text == "" and self.optional:
            return None
        return text  # pydantic converts (and rejects) it, naming the field

    def mark(self, bad: bool) -> None:
        self.widget.setStyleSheet("background: #ffd6d6;" if bad else "")


class ConfigForm(QtWidgets.QWidget):
    """Edits config sections, e.g. ``[("rotation_averaging", cfg.rotation_averaging)]``."""

    changed = QtCore.Signal()

    def __init__(self, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self._fields: dict[tuple[str, ...], _Field] = {}
        self._layout = QtWidgets.QVBoxLayout(self)
        self._layout.setContentsMargins(0, 0, 0, 0)
        self._body: QtWidgets.QWidget | None = None
        self._sections: list[tuple[str, BaseModel]] = []
        #: what each field showed when the values were set (the baseline of :meth:`edits`)
        self._shown: dict[tuple[str, ...], Any] = {}
        self.dirty = False

    def set_sections(self, sections: list[tuple[str, BaseModel]]) -> None:
        if self._body is not None:
            self._body.deleteLater()
        self._fields.clear()
        self._sections = list(sections)
        body = QtWidgets.QWidget()
        lay = QtWidgets.QVBoxLayout(body)
        lay.setContentsMargins(0, 0, 0, 0)
        for key, model in sections:
            box = QtWidgets.QGroupBox(_label(key)) if len(sections) > 1 else None
            form = self._build(model, (key,))
            if box is not None:
                QtWidgets.QVBoxLayout(box).addWidget(form)
                lay.addWidget(box)
            else:
                lay.addWidget(form)
        lay.addStretch(1)
        self._layout.addWidget(body)
        self._body = body
        self.set_values(sections)

    def _build(self, model: BaseModel, path: tuple[str, ...]) -> QtWidgets.QWidget:
        w = QtWidgets.QWidget()
        form = QtWidgets.QFormLayout(w)
        form.setContentsMargins(2, 2, 2, 2)
        form.setFieldGrowthPolicy(QtWidgets.QFormLayout.FieldGrowthPolicy.AllNonFixedFieldsGrow)
        for name, info in type(model).model_fields.items():
            value = getattr(model, name)
            if isinstance(value, BaseModel):
                box = QtWidgets.QGroupBox(_label(name))
                box.setToolTip(info.description or type(value).__doc__ or "")
                QtWidgets.QVBoxLayout(box).addWidget(self._build(value, (*path, name)))
                form.addRow(box)
                continue
            if isinstance(value, list | dict):
                continue
            f = _Field(name, info, self._on_change)
            self._fields[(*path, name)] = f
            label = QtWidgets.QLabel(_label(name))
            label.setToolTip(f.widget.toolTip())
            form.addRow(label, f.widget)
        return w

    def set_values(self, sections: list[tuple[str, BaseModel]]) -> None:
        self._sections = list(sections)
        models = dict(sections)
        for path, f in self._fields.items():
            obj: Any = models.get(path[0])
            for part in path[1:]:
                obj = getattr(obj, part)
            f.set(obj)
        self._shown = {path: f.get() for path, f in self._fields.items()}
        self.dirty = False

    def _on_change(self, *_: Any) -> None:
        self.dirty = True
        self.changed.emit()

    def values(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for path, f in self._fields.items():
            d = out.setdefault(path[0], {})
            for part in path[1:-1]:
                d = d.setdefault(part, {})
            d[path[-1]] = f.get()
        return out

    def edits(self) -> dict[tuple[str, ...], Any]:
        """The fields the user changed since the values were set, as typed (not validated): to put back
        with :meth:`restore`, over the values of that time or newer ones."""
        return {path: v for path, f in self._fields.items() if (v := f.get()) != self._shown.get(path)}

    def restore(self, edits: dict[tuple[str, ...], Any]) -> None:
        """Put back what :meth:`edits` took (a field it does not know is left out); the form is dirty."""
        for path, value in edits.items():
            f = self._fields.get(path)
            if f is not None:
                f.set(value)
        self.dirty = True
        self.changed.emit()

    def field(self, *path: str) -> QtWidgets.QWidget:
        return self._fields[tuple(path)].widget

    def mark_error(self, message: str) -> None:
        """Highlight the fields a validation message names (``section.field: ...``)."""
        for path, f in self._fields.items():
            f.mark(".".join(path) in message)
