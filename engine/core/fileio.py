"""Small file helpers: atomic writes (temp file in the same folder, then rename), hashing, and reading the
text files a user hands in besides the scans (picks, transforms, targets, control points)."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any


@functools.cache
def code_digest(*modules: str) -> str:
    """A digest of the source files of the named modules (``"engine.matching.preprocess"``), for cache keys: what
    other code made is never taken for what this code would make."""
    import importlib

    h = hashlib.sha256()
    for name in modules:
        h.update(Path(str(importlib.import_module(name).__file__)).read_bytes())
    return h.hexdigest()[:16]


def file_mode() -> int:
    """The permissions a new file gets under the process umask (0666 minus it), read without changing the
    umask (setting it to read it races with other threads creating files)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o644


def new_temporary(path: Path, folder: Path | None = None) -> tuple[int, str]:
    """A new temporary file beside ``path`` (in ``folder``, default its folder) with the permissions of a
    plain file (mkstemp makes 0600 ones): ``(fd, name)``. An ``OSError`` names ``path``, not the temporary."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder or path.parent)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    with contextlib.suppress(OSError):
        os.chmod(tmp, file_mode())
    return fd, tmp


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success it replaces ``path``, on error it is removed.

    A failed or cancelled write therefore never leaves a half-written file under the final name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = new_temporary(path)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def atomic_write_json(path: str | Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def read_input_text(path: str | Path, error: Callable[[str], Exception] | None = None) -> str:
    """The text of a file the user handed in (UTF-8, a byte-order mark allowed). When it cannot be read
    (missing, unreadable, not UTF-8) raises ``error(reason)``, by default ``InputFileError`` naming it."""
    from engine.core.errors import InputFileError

    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        reason = f"cannot read it ({exc.strerror or exc})"
    except UnicodeDecodeError as exc:
        reason = f"not a text file: byte 0x{exc.object[exc.start]:02x} at offset {exc.start} is not UTF-8"
    raise (error(reason) if error is not None else InputFileError(path, reason)) from None


def is_number(text: str | bytes) -> bool:
    """Whether ``float(text)`` reads it (a header cell is not a number)."""
    try:
        float(text)
    except ValueError:
        return False
    return True
