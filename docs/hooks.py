"""MkDocs hooks: the generated parts of the documentation site.

``mkdocs.yml`` loads this file (``hooks: [docs/hooks.py]``). Pages ask for generated text with a placeholder
alone on its line:

* ``<!-- cli-reference -->``: the help of every ``wednesday`` command and sub-command, from the Typer app
  ``engine.cli.main:app``;
* ``<!-- config-reference -->``: the top-level settings of ``engine.core.config.PipelineConfig``;
  ``<!-- config-reference SECTION -->``: the settings of one section (``pairwise``, ``spanning_tree``, ...),
  nested sections included, one table each;
* ``<!-- api-reference -->``: signatures and docstrings of the Python API, ``engine.api.__all__``.

A section of ``PipelineConfig`` that no page shows, or an unknown placeholder, is a warning, so
``mkdocs build --strict`` fails on it.
"""

from __future__ import annotations

import inspect
import json
import logging
import os
import re
import subprocess
import sys
import types
from pathlib import Path
from typing import Any, Literal, TypeGuard, Union, get_args, get_origin
from unittest import mock

from pydantic import BaseModel

# a logger under "mkdocs": its warnings count for `mkdocs build --strict`
log = logging.getLogger("mkdocs.hooks.wednesday")

REPO = Path(__file__).resolve().parent.parent
WIDTH = 100
#: a plain, uncoloured terminal of a fixed width for the help texts
PLAIN_TERMINAL = {"TERM": "dumb", "NO_COLOR": "1", "COLUMNS": str(WIDTH), "TYPER_USE_RICH": "0"}
#: commands that hand their options to another parser: their sub-commands' help comes from running them
PASS_THROUGH = {"train": ("odin", "diffusion")}

PLACEHOLDER = re.compile(r"^<!--\s*(cli|config|api)-reference(?:\s+([\w.]+))?\s*-->[ \t]*$", re.MULTILINE)

#: config sections shown during this build ("" = the top-level settings)
_shown_sections: set[str] = set()


def on_pre_build(config: Any) -> None:
    _shown_sections.clear()


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Replace the placeholders of a page by the generated reference."""

    def replace(match: re.Match[str]) -> str:
        kind, arg = match.group(1), match.group(2) or ""
        if kind == "cli":
            return cli_reference()
        if kind == "config":
            return config_reference(arg, page.file.src_path)
        return api_reference()

    return PLACEHOLDER.sub(replace, markdown)


def on_post_build(config: Any) -> None:
    from engine.core.config import PipelineConfig

    expected = {""} | {name for name, f in PipelineConfig.model_fields.items() if _is_section(f.annotation)}
    for name in sorted(expected - _shown_sections):
        log.warning("config section %r of PipelineConfig is on no page (<!-- config-reference %s -->)",
                    name, name or "")


# ---------------------------------------------------------------------------------------------- CLI


def cli_reference() -> str:
    """The help of every command, as ``wednesday COMMAND --help`` prints it, under a heading each."""
    with mock.patch.dict(os.environ, PLAIN_TERMINAL):
        import typer.main

        from engine.cli.main import app

        blocks = [f"### {name}\n\n```text\n{text.rstrip()}\n```\n" for name, text in _command_helps(
            typer.main.get_command(app), "wednesday", None)]
    return "\n".join(blocks)


def _command_helps(cmd: Any, name: str, parent: Any) -> list[tuple[str, str]]:
    """``(full name, help text)`` of a click command and of its sub-commands, depth first."""
    cmd.rich_markup_mode = None  # typer: click's plain formatter instead of rich panels
    ctx = cmd.context_class(cmd, info_name=name.rsplit(" ", 1)[-1], parent=parent,
                            terminal_width=WIDTH, max_content_width=WIDTH)
    helps = [(name, cmd.get_help(ctx))]
    for sub in cmd.list_commands(ctx) if hasattr(cmd, "list_commands") else []:
        helps += _command_helps(cmd.get_command(ctx, sub), f"{name} {sub}", ctx)
    for sub in PASS_THROUGH.get(name.removeprefix("wednesday "), ()):
        helps.append((f"{name} {sub}", _run_help(name.split()[1:] + [sub])))
    return helps


def _run_help(args: list[str]) -> str:
    """What ``wednesday ARGS --help`` prints, run in a fresh interpreter."""
    proc = subprocess.run([sys.executable, "-m", "engine.cli", *args, "--help"], cwd=REPO, capture_output=True,
                          text=True, env={**os.environ, **PLAIN_TERMINAL}, timeout=300, check=False)
    if proc.returncode != 0:
        log.warning("wednesday %s --help failed (exit %d): %s", " ".join(args), proc.returncode, proc.stderr)
    return proc.stdout


# ------------------------------------------------------------------------------------------- config


def config_reference(section: str, page: str) -> str:
    """Tables of the settings of ``PipelineConfig`` (``section`` ""), or of one of its sections."""
    from engine.core.config import PipelineConfig

    model: type[BaseModel] = PipelineConfig
    for part in section.split(".") if section else []:
        field = model.model_fields.get(part)
        if field is None or not _is_section(field.annotation):
            log.warning("%s: <!-- config-reference %s -->: PipelineConfig has no section %r", page, section, part)
            return ""
        model = field.annotation
    _shown_sections.add(section.split(".")[0])
    return _tables(model, section, top=not section)


def _tables(model: type[BaseModel], prefix: str, top: bool = False) -> str:
    """A table of the model's plain settings, then one per nested section (not for ``top``)."""
    rows = ["| key | type | default | description |", "|---|---|---|---|"]
    nested: list[tuple[str, type[BaseModel]]] = []
    for name, field in model.model_fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if _is_section(field.annotation):
            nested.append((key, field.annotation))
            continue
        default = field.get_default(call_default_factory=True)
        rows.append(f"| `{key}` | {_type_text(field.annotation, field.metadata)} | `{json.dumps(default)}` "
                    f"| {_escape(field.description or '')} |")
    doc = inspect.cleandoc(model.__dict__.get("__doc__") or "")
    parts = [f"`{prefix}`: {_escape(doc)}" if prefix and doc else _escape(doc), "\n".join(rows)]
    if not top:
        parts += [_tables(sub, key) for key, sub in nested]
    return "\n\n".join(p for p in parts if p) + "\n"


def _is_section(annotation: Any) -> TypeGuard[type[BaseModel]]:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _type_text(annotation: Any, metadata: list[Any]) -> str:
    """``float`` (> 0), ``"all" | "knn"``, ``int | null``: the type as a reader of the YAML sees it."""
    bounds = {"gt": ">", "ge": "≥", "lt": "<", "le": "≤"}
    limits = [f"{sign} {getattr(m, attr)}" for m in metadata for attr, sign in bounds.items() if hasattr(m, attr)]
    return f"`{_annotation_text(annotation)}`" + (f" ({', '.join(limits)})" if limits else "")


def _annotation_text(annotation: Any) -> str:
    origin = get_origin(annotation)
    if annotation is type(None):
        return "null"
    if origin is Literal:
        return " | ".join(json.dumps(v) for v in get_args(annotation))
    if origin in (Union, types.UnionType):
        return " | ".join(_annotation_text(a) for a in get_args(annotation))
    if origin is not None:
        return f"{origin.__name__}[{', '.join(_annotation_text(a) for a in get_args(annotation))}]"
    return getattr(annotation, "__name__", str(annotation))


def _escape(text: str) -> str:
    """Text for a Markdown table cell."""
    return text.replace("|", "\\|").replace("*", "\\*").replace("<", "&lt;")


# ---------------------------------------------------------------------------------------------- API


class _Raw(str):
    """An annotation kept as a string (``from __future__ import annotations``), shown without quotes."""

    def __repr__(self) -> str:
        return str(self)


def api_reference() -> str:
    """Signature and docstring of every name of ``engine.api.__all__``; a class with its public members."""
    import engine.api

    objects = [(name, getattr(engine.api, name)) for name in engine.api.__all__]
    functions = [(n, o) for n, o in objects if not inspect.isclass(o)]
    classes = [(n, o) for n, o in objects if inspect.isclass(o)]
    out = [_entry(f"engine.{name}", _signature("def " + name, obj), inspect.getdoc(obj)) for name, obj in functions]
    for name, cls in classes:
        out.append(_entry(f"engine.{name}", f"class {name}", inspect.getdoc(cls)))
        for member, value in vars(cls).items():
            if member.startswith("_"):
                continue
            if isinstance(value, property):
                returns = inspect.signature(value.fget).return_annotation if value.fget else inspect.Signature.empty
                head = f"@property\ndef {member}(self)" + (f" -> {returns}" if returns is not inspect.Signature.empty
                                                          else "")
                out.append(_entry(f"{name}.{member}", head, inspect.getdoc(value), level=4))
            elif inspect.isfunction(value):
                out.append(_entry(f"{name}.{member}", _signature("def " + member, value), inspect.getdoc(value),
                                  level=4))
    return "\n".join(out)


def _entry(title: str, head: str, doc: str | None, level: int = 3) -> str:
    body = f"```text\n{doc}\n```\n" if doc else ""
    return f"{'#' * level} `{title}`\n\n```python\n{head}\n```\n\n{body}"


def _signature(head: str, obj: Any) -> str:
    """``head(params) -> returns``, one parameter a line when it does not fit on one."""
    sig = inspect.signature(obj)
    params, star = [], False
    for p in sig.parameters.values():
        if p.kind is p.KEYWORD_ONLY and not star:
            params.append("*")
        star = star or p.kind in (p.KEYWORD_ONLY, p.VAR_POSITIONAL)
        params.append(str(p.replace(annotation=_Raw(p.annotation)) if p.annotation is not p.empty else p))
    returns = f" -> {sig.return_annotation}" if sig.return_annotation is not sig.empty else ""
    line = f"{head}({', '.join(params)}){returns}:"
    if len(line) <= WIDTH:
        return line + " ..."
    return f"{head}(\n" + "".join(f"    {p},\n" for p in params) + f"){returns}: ..."
