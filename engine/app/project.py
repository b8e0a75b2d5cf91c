"""Project files: one SQLite database per project that never loses the user's work.

A project holds the scan list (paths, sizes, content hashes), the config, every pairwise result with its
correspondences, every stage result and status, the pose graph state (node poses, edge flags, weights,
residuals), the user's edits with their undo/redo history, and timestamps.

Durability: WAL journal, ``synchronous=FULL``, one transaction per change. A pair result is committed as
soon as it is computed, a stage result when the stage finishes, an edit when it is made. Killing the
process at any moment therefore loses at most the stage that was running; the database is never left
half-written (SQLite's atomic commit). ``PRAGMA integrity_check`` runs on every open.

Schema versions are migrated forward on open (see ``_MIGRATIONS``); a file from a newer engine is refused.

One writer at a time: a project opened for writing holds a lock file beside it (``NAME.wedproj.lock``, naming
the process, host and time). A second Wednesday that tries to open it for writing gets
``ProjectLockedError`` naming the holder, so two programs never record diverging edits into one history.
A lock left by a process that is gone (same host) is taken over with a warning. Inside one process the
lock is shared (reopening the open project works). Readers that change nothing the user made (the edge
listing, the history, exports) open a read-only snapshot (``Project.open(path, read_only=True)``).
"""

from __future__ import annotations

import atexit
import errno
import getpass
import hashlib
import json
import logging
import os
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from engine import __version__
from engine.core.errors import ProjectError, ProjectLockedError
from engine.core.fileio import file_sha256
from engine.matching.result import PairResult

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3

# Version 1: the first release's layout (edge states without the automatic-check columns).
_SCHEMA_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE scans (
    name TEXT PRIMARY KEY, ord INTEGER NOT NULL, path TEXT NOT NULL, rel_path TEXT NOT NULL,
    index_in_file INTEGER NOT NULL, size INTEGER NOT NULL, mtime REAL NOT NULL, sha256 TEXT NOT NULL,
    num_points INTEGER NOT NULL, fingerprint TEXT NOT NULL, prior TEXT
);
CREATE TABLE config (id INTEGER PRIMARY KEY CHECK (id = 1), yaml TEXT NOT NULL, updated REAL NOT NULL);
CREATE TABLE pair_results (key TEXT PRIMARY KEY, source TEXT NOT NULL, target TEXT NOT NULL,
    data BLOB NOT NULL, created REAL NOT NULL);
CREATE TABLE stage_results (stage TEXT PRIMARY KEY, status TEXT NOT NULL, seconds REAL, result TEXT,
    error TEXT, updated REAL NOT NULL);
CREATE TABLE nodes (name TEXT PRIMARY KEY, world_from_scan TEXT NOT NULL, included INTEGER NOT NULL);
CREATE TABLE edges (source TEXT NOT NULL, target TEXT NOT NULL, enabled INTEGER NOT NULL,
    weight REAL NOT NULL, residuals TEXT NOT NULL, metrics TEXT NOT NULL, PRIMARY KEY (source, target));
CREATE TABLE edits (seq INTEGER PRIMARY KEY AUTOINCREMENT, ts REAL NOT NULL, kind TEXT NOT NULL,
    payload TEXT NOT NULL, undone INTEGER NOT NULL DEFAULT 0);
"""


def _migrate_1_to_2(conn: sqlite3.Connection) -> None:
    conn.execute("ALTER TABLE edges ADD COLUMN user_set INTEGER NOT NULL DEFAULT 0")
    conn.execute("ALTER TABLE edges ADD COLUMN auto_disabled INTEGER NOT NULL DEFAULT 0")
    conn.execute("ALTER TABLE edges ADD COLUMN disabled_reason TEXT NOT NULL DEFAULT ''")
    # version 1 recorded every edge decision as the user's
    conn.execute("UPDATE edges SET user_set = 1 WHERE enabled = 0")


def _migrate_2_to_3(conn: sqlite3.Connection) -> None:
    # pairs the user aligned by hand: the alignment record (engine.matching.manual.record_of) per pair
    conn.execute("CREATE TABLE hand_edges (source TEXT NOT NULL, target TEXT NOT NULL, record TEXT NOT NULL, "
                 "PRIMARY KEY (source, target))")


_MIGRATIONS = {1: _migrate_1_to_2, 2: _migrate_2_to_3}


#: the first bytes of every SQLite database file
_SQLITE_MAGIC = b"SQLite format 3\x00"


def _schema_version(conn: sqlite3.Connection, path: Path) -> int:
    """The schema version a project database records; ``ProjectError`` when it is not a Wednesday project
    or from a newer version."""
    try:
        row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    except sqlite3.DatabaseError as exc:
        raise ProjectError(path, f"not a Wednesday project ({exc})") from None
    if row is None:
        raise ProjectError(path, "not a Wednesday project (no schema version)")
    try:
        version = int(row[0])
    except (TypeError, ValueError):
        raise ProjectError(path, f"not a Wednesday project (schema version {row[0]!r})") from None
    if version > SCHEMA_VERSION:
        raise ProjectError(path, f"written by a newer version (schema {version} > {SCHEMA_VERSION})")
    return version


# ----------------------------------------------------------------------------------------- the lock
try:
    import fcntl
except ImportError:  # pragma: no cover - not a POSIX system
    fcntl = None  # type: ignore[assignment]


@dataclass
class _Hold:
    """This process's hold on one project's lock: the open lock file (its ``flock`` is the lock) and how many
    open Project objects share it."""

    fd: int
    lock: Path
    count: int = 1


#: projects this process holds the lock of, by resolved path
_HELD: dict[Path, _Hold] = {}
_HELD_GUARD = threading.Lock()
#: errors of a folder that takes no lock file at all (read-only media, no write permission): the project
#: opens without a lock, with a warning; any other error refuses the project
_NO_LOCK_ERRNOS = (errno.EROFS, errno.EACCES, errno.EPERM)
#: ``flock`` errors of a file system without locks (some FUSE and SMB mounts): opened without a lock, warned
_NO_FLOCK_ERRNOS = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


def lock_path_of(path: str | Path) -> Path:
    """The lock file of a project: beside it, ``NAME.lock``."""
    path = Path(path).resolve()
    return path.with_name(path.name + ".lock")


def _read_lock(lock: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(lock.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _holder_of(lock: Path) -> dict[str, Any]:
    return _read_lock(lock) or {}


def _open_lock_file(lock: Path) -> int | None:
    """The lock file opened for ``flock``: for writing (created if needed), else for reading when it exists
    but belongs to another user (a shared folder). None when the folder takes no lock file at all."""
    try:
        return os.open(lock, os.O_RDWR | os.O_CREAT, 0o664)
    except OSError as exc:
        if exc.errno not in _NO_LOCK_ERRNOS:
            raise
        try:
            return os.open(lock, os.O_RDONLY)  # flock needs no write access
        except OSError:
            return None


def _acquire(path: Path) -> Path | None:
    """Take the project's lock for this process (shared by its Project objects): an exclusive ``flock`` on
    the lock file, which the kernel drops when the holder dies, so a crashed program leaves no lock that
    counts. Returns the resolved key, or None when the folder takes no lock file or its file system no
    locks (the project opens without one, with a warning). ``ProjectLockedError`` names the other process
    that holds it."""
    key = Path(path).resolve()
    lock = lock_path_of(key)
    with _HELD_GUARD:
        hold = _HELD.get(key)
        if hold is not None:
            hold.count += 1
            return key
        if fcntl is None:  # pragma: no cover
            log.warning("project %s: no project lock on this platform", path)
            return None
        for _attempt in range(20):
            try:
                fd = _open_lock_file(lock)
            except OSError as exc:
                raise ProjectError(path, f"cannot create its lock file {lock}: {exc.strerror or exc}") from None
            if fd is None:
                log.warning("project %s: no lock file can be made beside it; another program could open it for "
                            "writing too", path)
                return None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise ProjectLockedError(path, _holder_of(lock), lock) from None
                if exc.errno in _NO_FLOCK_ERRNOS:
                    log.warning("project %s: its file system takes no locks (%s); another program could open it "
                                "for writing too", path, exc.strerror or exc)
                    return None
                raise ProjectError(path, f"cannot lock {lock}: {exc.strerror or exc}") from None
            # the file may have been removed (and re-created) by its last holder between open and flock
            try:
                same = os.fstat(fd).st_ino == os.stat(lock).st_ino
            except OSError as exc:
                if exc.errno != errno.ENOENT:
                    os.close(fd)
                    raise ProjectError(path, f"cannot check its lock file {lock}: {exc.strerror or exc}") from None
                same = False
            if not same:
                os.close(fd)
                continue
            old = _read_lock(lock)
            if old and old.get("host") not in (None, socket.gethostname()):
                log.warning("project %s: its lock file names pid %s on %s. If that program still has it open, this "
                            "file system does not share locks between the two machines", path, old.get("pid"),
                            old.get("host"))
            elif old and old.get("pid") != os.getpid():
                log.info("project %s: lock file of pid %s was left behind; taken over", path, old.get("pid"))
            me = {"pid": os.getpid(), "host": socket.gethostname(), "user": _user(), "since": time.time(),
                  "since_text": time.strftime("%Y-%m-%d %H:%M:%S"), "project": str(key)}
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, json.dumps(me).encode(), 0)
            except OSError as exc:  # the lock holds; only its description is missing
                log.info("project %s: cannot describe the lock in %s: %s", path, lock, exc.strerror or exc)
            _HELD[key] = _Hold(fd, lock)
            return key
        raise ProjectError(path, f"cannot take the lock {lock}: it keeps being replaced")


def _refuse_open_here(path: Path) -> None:
    """``ProjectError`` when this program has ``path`` open for writing (it must not be replaced)."""
    if Path(path).resolve() in _HELD:
        err = ProjectError(path, "is open in this program; it cannot be replaced while it is open")
        err.hint = "Choose another file name."
        raise err


def _release(key: Path) -> None:
    with _HELD_GUARD:
        hold = _HELD.get(key)
        if hold is None:
            return
        hold.count -= 1
        if hold.count > 0:
            return
        del _HELD[key]
        try:
            if os.stat(hold.lock).st_ino == os.fstat(hold.fd).st_ino:  # our file, not one put there since
                hold.lock.unlink()  # while still holding it: a waiting opener re-checks the file (see _acquire)
        except FileNotFoundError:
            pass
        except OSError as exc:
            log.warning("project %s: cannot remove its lock file %s: %s", key, hold.lock, exc.strerror or exc)
        os.close(hold.fd)


@atexit.register
def _release_all() -> None:
    """At interpreter exit, remove the lock files of projects nobody closed (the kernel drops the locks)."""
    for key, hold in list(_HELD.items()):
        hold.count = 1
        _release(key)


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no user name in this environment
        return ""


@dataclass
class ScanRecord:
    name: str
    path: Path
    rel_path: str
    index_in_file: int
    size: int
    mtime: float
    sha256: str
    num_points: int
    fingerprint: str
    prior: np.ndarray | None


@dataclass
class ScanProblem:
    """A scan file that moved or changed since it was added to the project."""

    name: str
    path: Path
    problem: str  # "missing" or "changed"


class Project:
    """An open project file. Use :meth:`create` or :meth:`open`."""

    def __init__(self, path: str | Path, conn: sqlite3.Connection, lock_key: Path | None = None,
                 read_only: bool = False):
        self.path = Path(path)
        self._conn = conn
        #: the resolved path whose lock this object holds a share of (released by :meth:`close`)
        self._lock_key = lock_key
        #: a snapshot in memory (:meth:`open` with ``read_only``): nothing reaches the file
        self.read_only = read_only
        #: for a snapshot: a file (in the work folder) that keeps the scan descriptions and the resolution
        #: survey the snapshot cannot keep, so that the next read-only open of an earlier version's project
        #: does not read the scans again (set by :func:`load_pipeline`; see :meth:`kept`)
        self.kept_path: Path | None = None
        self._closed = False

    @property
    def locked(self) -> bool:
        """This object holds (a share of) the project's lock."""
        return self._lock_key is not None

    # ---------------------------------------------------------------- opening
    @classmethod
    def create(cls, path: str | Path, overwrite: bool = False) -> Project:
        """A new, empty project at ``path`` (``overwrite``: replacing the file there, which must not be open
        for writing in this or another program)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise ProjectError(path, "already exists")
        _refuse_open_here(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        key = _acquire(path)  # before anything is replaced: the old file may be open elsewhere
        try:
            for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
                try:
                    p.unlink(missing_ok=True)
                except OSError as exc:
                    raise ProjectError(path, f"cannot replace the existing file: {exc.strerror or exc}") from None
            try:
                path.touch(exist_ok=False)  # a folder that takes no new file is named as such, not as "damaged"
            except OSError as exc:
                raise ProjectError(path, f"cannot create the project file: {exc.strerror or exc}") from None
            conn = cls._connect(path)
            try:
                with conn:
                    conn.executescript(_SCHEMA_V1)
                    conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
                    for version in range(1, SCHEMA_VERSION):
                        _MIGRATIONS[version](conn)
                    now = str(time.time())
                    conn.executemany(
                        "INSERT OR REPLACE INTO meta VALUES (?, ?)",
                        [("schema_version", str(SCHEMA_VERSION)), ("created", now), ("modified", now),
                         ("engine_version", __version__)],
                    )
            except BaseException:
                conn.close()
                raise
        except BaseException:
            if key is not None:
                _release(key)
            raise
        return cls(path, conn, key)

    @classmethod
    def open(cls, path: str | Path, read_only: bool = False) -> Project:
        """Open a project for writing: it takes the project's lock first (``ProjectLockedError`` when another
        running Wednesday has it open for writing).

        ``read_only``: take a consistent snapshot of the file into memory instead, without the lock, for
        reading while another program may be writing (the edge listing, the history, exports). Everything
        works on the snapshot as usual, but nothing reaches the file (not even a schema migration)."""
        path = Path(path)
        if not path.is_file():
            raise ProjectError(path, "no such project file")
        # what the file is, before anything could write to it: a file that is refused stays as it was
        cls._check_header(path)
        if read_only:
            return cls._finish_open(path, cls._snapshot(path), None, read_only=True)
        key = _acquire(path)
        try:
            checked = cls._check_read_only(path)
            conn = cls._connect(path, wal=False)  # WAL (which writes the file) once it is known to be a project
        except BaseException:
            if key is not None:
                _release(key)
            raise
        return cls._finish_open(path, conn, key, checked=checked)

    @staticmethod
    def _check_header(path: Path) -> None:
        """``ProjectError`` unless ``path`` starts like an SQLite database (reads 16 bytes, writes nothing)."""
        try:
            with open(path, "rb") as fh:
                head = fh.read(len(_SQLITE_MAGIC))
        except OSError as exc:
            raise ProjectError(path, f"cannot read it: {exc.strerror or exc}") from None
        if not head:
            raise ProjectError(path, "not a Wednesday project (an empty file)")
        if head != _SQLITE_MAGIC:
            raise ProjectError(path, "not a Wednesday project (not an SQLite database)")

    @staticmethod
    def _check_read_only(path: Path) -> bool:
        """Check the file through a read-only connection, which never writes it (not even a checkpoint when it
        closes): SQLite's integrity check, then the schema version. ``ProjectError`` when it is damaged, not
        a Wednesday project, or from a newer version. False when it cannot be checked so (a rollback journal
        left by a crash must be rolled back first: SQLite's own recovery, on the connection that opens it)."""
        journal = Path(f"{path}-journal").exists()
        # no journal beside it: the file is read as it is, and SQLite makes no -wal/-shm files beside it
        idle = not journal and not Path(f"{path}-wal").exists()
        try:
            conn = sqlite3.connect(path.resolve().as_uri() + ("?immutable=1" if idle else "?mode=ro"), uri=True,
                                   timeout=30.0)
        except sqlite3.Error as exc:
            raise ProjectError(path, f"not a project file or damaged ({exc})") from None
        try:
            try:
                ok = conn.execute("PRAGMA integrity_check").fetchone()[0]
            except sqlite3.OperationalError as exc:
                if journal:
                    log.info("project %s: a rollback journal is left beside it (%s); it is checked once SQLite has "
                             "rolled it back", path, exc)
                    return False
                raise ProjectError(path, f"not a project file or damaged ({exc})") from None
            except sqlite3.DatabaseError as exc:
                raise ProjectError(path, f"not a project file or damaged ({exc})") from None
            if ok != "ok":
                raise ProjectError(path, f"damaged database: {ok}")
            _schema_version(conn, path)
        finally:
            conn.close()
        return True

    @classmethod
    def _snapshot(cls, path: Path) -> sqlite3.Connection:
        """The project's database copied into memory (SQLite's backup API: a consistent state, even while
        another connection writes)."""
        mem = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
        key = cls._hold_if_idle(path)
        try:
            # nobody writing and no journal left: the file is read as it is, and SQLite makes no -wal/-shm
            # files beside it (a read-only connection cannot remove them after)
            idle = key is not None and not Path(f"{path}-wal").exists()
            src = sqlite3.connect(path.resolve().as_uri() + ("?immutable=1" if idle else "?mode=ro"), uri=True,
                                  timeout=30.0)
            try:
                src.backup(mem)
            finally:
                src.close()
        except sqlite3.DatabaseError as exc:
            mem.close()
            raise ProjectError(path, f"not a project file or damaged ({exc})") from None
        finally:
            if key is not None:
                _release(key)
        mem.execute("PRAGMA foreign_keys=ON")
        mem.isolation_level = ""  # type: ignore[assignment]
        return mem

    @staticmethod
    def _hold_if_idle(path: Path) -> Path | None:
        """The project's lock, taken for a moment when no program (this one included) has the project open
        for writing; None otherwise."""
        with _HELD_GUARD:
            if path.resolve() in _HELD or Path(f"{path}-wal").exists() or not os.access(path.parent, os.W_OK):
                return None
        try:
            return _acquire(path)
        except ProjectError:
            return None

    @classmethod
    def _finish_open(cls, path: Path, conn: sqlite3.Connection, key: Path | None, read_only: bool = False,
                     checked: bool = False) -> Project:
        """Check and migrate an opened database, and (for writing) put it in WAL mode; on any error the
        connection and the lock are let go. ``checked``: its integrity was checked (:meth:`_check_read_only`)."""
        try:
            if not checked:
                try:
                    ok = conn.execute("PRAGMA integrity_check").fetchone()[0]
                except sqlite3.DatabaseError as exc:
                    raise ProjectError(path, f"not a project file or damaged ({exc})") from None
                if ok != "ok":
                    raise ProjectError(path, f"damaged database: {ok}")
            version = _schema_version(conn, path)
            if not read_only:
                try:
                    conn.execute("PRAGMA journal_mode=WAL")
                except sqlite3.DatabaseError as exc:
                    raise ProjectError(path, f"cannot open it for writing ({exc})") from None
            while version < SCHEMA_VERSION:
                log.info("migrating project %s from schema %d to %d%s", path, version, version + 1,
                         " (in the read-only snapshot)" if read_only else "")
                with conn:
                    _MIGRATIONS[version](conn)
                    version += 1
                    conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(version),))
        except BaseException:
            conn.close()
            if key is not None:
                _release(key)
            raise
        return cls(path, conn, key, read_only=read_only)

    @staticmethod
    def _connect(path: Path, wal: bool = True) -> sqlite3.Connection:
        """A connection for writing; ``wal``: put the database in WAL mode now (which writes the file: an
        opened file is put in WAL mode by :meth:`_finish_open`, once it is known to be a project)."""
        try:
            conn = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
            if wal:
                conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
        except sqlite3.DatabaseError as exc:
            raise ProjectError(path, f"not a project file or damaged ({exc})") from None
        # isolation_level=None: we open transactions explicitly (see _tx)
        conn.isolation_level = ""  # type: ignore[assignment]
        return conn

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self.read_only:
            try:
                self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error:
                pass
        self._conn.close()
        if self._lock_key is not None:
            key, self._lock_key = self._lock_key, None
            _release(key)

    def __enter__(self) -> Project:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        try:
            with self._conn:
                yield self._conn
                self._conn.execute("UPDATE meta SET value = ? WHERE key = 'modified'", (str(time.time()),))
        except sqlite3.Error as exc:
            raise ProjectError(self.path, f"database error: {exc}") from exc

    def save_as(self, new_path: str | Path) -> Project:
        """Copy the whole project (consistently, with SQLite's backup API) and return the new one, which holds
        the new path's lock. ``ProjectLockedError`` (nothing written) when another program has that file open,
        ``ProjectError`` when this program has it open."""
        new_path = Path(new_path)
        if new_path.resolve() == self.path.resolve():
            return self
        _refuse_open_here(new_path)
        key = _acquire(new_path)
        try:
            tmp = new_path.with_name(f".{new_path.name}.tmp")
            tmp.unlink(missing_ok=True)
            dst = sqlite3.connect(str(tmp))
            try:
                self._conn.backup(dst)
            finally:
                dst.close()
            for suffix in ("-wal", "-shm", "-journal"):  # the old file's journal must not meet the new file
                Path(f"{new_path}{suffix}").unlink(missing_ok=True)
            os.replace(tmp, new_path)
            conn = self._connect(new_path)
        except OSError as exc:
            if key is not None:
                _release(key)
            raise ProjectError(new_path, f"cannot write the copy: {exc.strerror or exc}") from None
        except BaseException:
            if key is not None:
                _release(key)
            raise
        return Project._finish_open(new_path, conn, key)

    def meta(self) -> dict[str, str]:
        return dict(self._conn.execute("SELECT key, value FROM meta").fetchall())

    def set_meta(self, key: str, value: str | None) -> None:
        """Record (or, with ``None``, forget) one project-level value, such as the georeference file."""
        with self._tx() as c:
            if value is None:
                c.execute("DELETE FROM meta WHERE key = ?", (key,))
            else:
                c.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    def meta_value(self, key: str) -> str | None:
        """One project-level value (None when absent), without reading the others (the scan descriptions
        are large)."""
        row = self._conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def _meta_json(self, key: str) -> Any | None:
        """A project-level JSON value (None when absent, or damaged: with a warning)."""
        text = self.meta_value(key)
        if text is None:
            return None
        try:
            return json.loads(text)
        except ValueError as exc:
            log.warning("project %s: %s unreadable (%s); it is made again", self.path, key, exc)
            return None

    def set_scan_descriptions(self, descriptions: dict[str, dict[str, Any]]) -> None:
        """What is known of each scan beyond its file (``engine.io.scan_source.ScanHandle.describe``): with it,
        and the resolution survey, a reopen knows the scans without reading them."""
        self.set_meta("scan_descriptions", json.dumps(descriptions))
        self._keep("scan_descriptions", descriptions)

    def scan_descriptions(self) -> dict[str, dict[str, Any]]:
        found = self._meta_json("scan_descriptions")
        return found if isinstance(found, dict) else {}

    def save_ran_with(self, digests: dict[str, str]) -> None:
        """Per stage, the digest of the inputs it last finished with (``Pipeline.ran_with``)."""
        self.set_meta("stage_inputs", json.dumps(digests))

    def ran_with(self) -> dict[str, str]:
        found = self._meta_json("stage_inputs")
        return {str(k): str(v) for k, v in found.items()} if isinstance(found, dict) else {}

    def save_survey(self, state: dict[str, Any]) -> None:
        """The resolution survey's state (``engine.matching.resolution.ResolutionSurvey.state``)."""
        self.set_meta("resolution_survey", json.dumps(state))
        self._keep("resolution_survey", state)

    def kept(self) -> dict[str, Any]:
        """What :attr:`kept_path` holds for this project (``scan_descriptions``, ``resolution_survey``); empty
        when there is no such file or it is unreadable or another project's."""
        if self.kept_path is None:
            return {}
        try:
            doc = json.loads(self.kept_path.read_text(encoding="utf-8"))
            if isinstance(doc, dict) and doc.get("project") == str(self.path.resolve()):
                return doc
        except FileNotFoundError:
            pass
        except (OSError, ValueError) as exc:
            log.warning("%s: not used (%s)", self.kept_path, exc)
        return {}

    def _keep(self, key: str, value: Any) -> None:
        """A snapshot's write of ``key`` also goes to :attr:`kept_path` (best effort)."""
        if not self.read_only or self.kept_path is None:
            return
        from engine.core.fileio import atomic_write_json

        doc = self.kept() or {"project": str(self.path.resolve())}
        doc[key] = value
        try:
            self.kept_path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.kept_path, doc)
        except OSError as exc:
            log.warning("could not keep the scan descriptions in %s (%s)", self.kept_path, exc)

    def survey_state(self) -> dict[str, Any] | None:
        found = self._meta_json("resolution_survey")
        return found if isinstance(found, dict) else None

    def work_folder(self) -> Path | None:
        """The work folder recorded for the project (its working copies, previews and pair cache: what lets
        a reopen read no scan), when it still exists and can be written; None otherwise."""
        text = self.meta_value("work_dir")
        if text is None:
            return None
        folder = Path(text)
        return folder if folder.is_dir() and os.access(folder, os.W_OK | os.X_OK) else None

    def georeference_file(self) -> Path | None:
        """The georeference file for this project's scans, if it exists on disk: the one recorded
        (``set_meta("georef_file", ...)``, the GUI's save), else ``NAME.georef.json`` beside the project
        (`wednesday georef`'s default). Exports only offer it: it is applied when asked for."""
        rec = self.meta_value("georef_file")
        found = [Path(rec)] if rec else []
        found.append(self.path.with_name(self.path.stem + ".georef.json"))
        return next((f for f in found if f.is_file()), None)

    # ------------------------------------------------------------------ scans
    def set_scans(self, folder: str | Path, infos: list[Any]) -> None:
        """Record the scans (``engine.app.pipeline.ScanInfo``) with the size, time and hash of their files."""
        folder = Path(folder).resolve()
        rows = []
        hashes: dict[Path, tuple[int, float, str]] = {}
        for i, info in enumerate(infos):
            p = Path(info.source_path).resolve()
            if p not in hashes:
                st = p.stat()
                hashes[p] = (st.st_size, st.st_mtime, file_sha256(p))
            size, mtime, sha = hashes[p]
            try:
                rel = p.relative_to(folder).as_posix()
            except ValueError:
                rel = p.name
            prior = None if info.prior is None else json.dumps(np.asarray(info.prior).tolist())
            rows.append((info.name, i, str(p), rel, info.index_in_file, size, mtime, sha, info.num_points,
                         info.fingerprint, prior))
        with self._tx() as c:
            c.execute("DELETE FROM scans")
            c.executemany("INSERT INTO scans VALUES (?,?,?,?,?,?,?,?,?,?,?)", rows)
            c.execute("INSERT OR REPLACE INTO meta VALUES ('scan_folder', ?)", (str(folder),))

    def scans(self) -> list[ScanRecord]:
        out = []
        for r in self._conn.execute("SELECT * FROM scans ORDER BY ord"):
            out.append(ScanRecord(
                name=r[0], path=Path(r[2]), rel_path=r[3], index_in_file=r[4], size=r[5], mtime=r[6],
                sha256=r[7], num_points=r[8], fingerprint=r[9],
                prior=None if r[10] is None else np.array(json.loads(r[10])),
            ))
        return out

    @property
    def scan_folder(self) -> Path | None:
        v = self.meta_value("scan_folder")
        return Path(v) if v else None

    def check_scans(self) -> list[ScanProblem]:
        """Scans whose file is missing or whose content changed (by size, then hash)."""
        problems = []
        seen: dict[Path, bool] = {}
        for s in self.scans():
            if s.path in seen:
                if not seen[s.path]:
                    problems.append(ScanProblem(s.name, s.path, "changed"))
                continue
            if not s.path.is_file():
                problems.append(ScanProblem(s.name, s.path, "missing"))
                seen[s.path] = False
                continue
            st = s.path.stat()
            same = st.st_size == s.size and (st.st_mtime == s.mtime or file_sha256(s.path) == s.sha256)
            seen[s.path] = same
            if not same:
                problems.append(ScanProblem(s.name, s.path, "changed"))
        return problems

    def relocate(self, new_folder: str | Path) -> list[ScanProblem]:
        """Point the scans at ``new_folder`` (same relative paths), keeping them only if their hashes
        match. Returns the problems that remain (the project is updated for the scans that match).
        ``ProjectError`` when ``new_folder`` is not a folder."""
        new_folder = Path(new_folder).resolve()
        if not new_folder.is_dir():
            raise ProjectError(self.path, f"cannot relocate the scans to {new_folder}: no such folder")
        remaining = []
        with self._tx() as c:
            for s in self.scans():
                cand = new_folder / s.rel_path
                if cand.is_file() and file_sha256(cand) == s.sha256:
                    st = cand.stat()
                    c.execute("UPDATE scans SET path = ?, mtime = ? WHERE name = ?", (str(cand), st.st_mtime, s.name))
                else:
                    remaining.append(ScanProblem(s.name, cand, "missing" if not cand.is_file() else "changed"))
            c.execute("INSERT OR REPLACE INTO meta VALUES ('scan_folder', ?)", (str(new_folder),))
        return remaining

    # ----------------------------------------------------------------- config
    def save_config(self, config: Any) -> None:
        with self._tx() as c:
            c.execute("INSERT OR REPLACE INTO config VALUES (1, ?, ?)", (config.to_yaml(), time.time()))

    def load_config(self) -> Any:
        from engine.core.config import PipelineConfig

        row = self._conn.execute("SELECT yaml FROM config WHERE id = 1").fetchone()
        if row is None:
            return PipelineConfig()
        import yaml

        return PipelineConfig.from_dict(yaml.safe_load(row[0]) or {}, self.path)

    # ----------------------------------------------------------- pair results
    def get(self, key: str) -> PairResult | None:
        """Pair cache protocol (``get``/``put``), so the pairwise stage stores results in the project."""
        row = self._conn.execute("SELECT data FROM pair_results WHERE key = ?", (key,)).fetchone()
        if row is None:
            return None
        import io

        try:
            return PairResult.load(io.BytesIO(row[0]))
        except Exception as exc:  # a damaged entry is recomputed, never fatal
            log.warning("ignoring unreadable pair result %s in %s (%s)", key, self.path, exc)
            return None

    def put(self, key: str, result: PairResult) -> None:
        import io

        buf = io.BytesIO()
        result.save(buf)
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO pair_results VALUES (?, ?, ?, ?, ?)",
                (key, result.source, result.target, buf.getvalue(), time.time()),
            )

    def pair_count(self) -> int:
        return int(self._conn.execute("SELECT COUNT(*) FROM pair_results").fetchone()[0])

    # ----------------------------------------------------- stages and graph
    def save_stage(self, stage: str, status: str, result: Any | None, error: str | None, graph: Any) -> None:
        """A stage's status and result together with the graph state it produced (one transaction)."""
        from engine.app.serialize import encode

        data = None if result is None else json.dumps(encode(result))
        seconds = getattr(result, "seconds", None)
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO stage_results VALUES (?, ?, ?, ?, ?, ?)",
                (stage, status, seconds, data, error, time.time()),
            )
            self._write_graph(c, graph)

    def save_statuses(self, statuses: dict[str, str]) -> None:
        with self._tx() as c:
            for stage, status in statuses.items():
                c.execute(
                    "INSERT INTO stage_results (stage, status, updated) VALUES (?, ?, ?) "
                    "ON CONFLICT(stage) DO UPDATE SET status = excluded.status, updated = excluded.updated",
                    (stage, status, time.time()),
                )

    def stage_records(self) -> dict[str, tuple[str, Any | None, str | None]]:
        """stage -> (status, decoded result or None, error text or None)."""
        from engine.app.serialize import decode

        out = {}
        for stage, status, _secs, data, error, _upd in self._conn.execute("SELECT * FROM stage_results"):
            result = None
            if data:
                try:
                    result = decode(json.loads(data))
                except (ValueError, TypeError) as exc:
                    log.warning("stage %s: stored result unreadable (%s); it will run again", stage, exc)
                    status = "stale"
            out[stage] = (status, result, error)
        return out

    def save_graph(self, graph: Any) -> None:
        with self._tx() as c:
            self._write_graph(c, graph)

    def _write_graph(self, c: sqlite3.Connection, graph: Any) -> None:
        from engine.app.outputs import _clean

        c.execute("DELETE FROM nodes")
        c.executemany(
            "INSERT INTO nodes VALUES (?, ?, ?)",
            [(n, json.dumps(node.world_from_scan.tolist()), int(node.included)) for n, node in graph.nodes.items()],
        )
        c.execute("DELETE FROM edges")
        c.executemany(
            "INSERT INTO edges (source, target, enabled, weight, residuals, metrics, user_set, auto_disabled, "
            "disabled_reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (e.source, e.target, int(e.enabled), float(e.weight), json.dumps(_clean(e.residuals)),
                 json.dumps(_clean(e.metrics)), int(e.user_set), int(e.auto_disabled), e.disabled_reason)
                for e in graph.edges
            ],
        )

    def save_edge(self, edge: Any) -> None:
        self.save_edges([edge])

    def save_edges(self, edges: Any, graph: Any = None) -> None:
        """The enabled states of some edges, in one transaction (what an edit of edges changes), and with
        ``graph`` the nodes' inclusion too (a changed connectivity can leave scans out). The rest of the
        graph table is not rewritten: an edit of a few edges of a large graph stays cheap."""
        with self._tx() as c:
            c.executemany(
                "UPDATE edges SET enabled = ?, user_set = ?, auto_disabled = ?, disabled_reason = ? "
                "WHERE source = ? AND target = ?",
                [(int(e.enabled), int(e.user_set), int(e.auto_disabled), e.disabled_reason, e.source, e.target)
                 for e in edges],
            )
            if graph is not None:
                c.executemany("UPDATE nodes SET included = ? WHERE name = ?",
                              [(int(node.included), n) for n, node in graph.nodes.items()])

    def save_hand(self, key: tuple[str, str], record: dict[str, Any] | None) -> None:
        """Store the hand alignment of a pair (None: the pair has none any more)."""
        with self._tx() as c:
            c.execute("DELETE FROM hand_edges WHERE source = ? AND target = ?", key)
            if record is not None:
                c.execute("INSERT INTO hand_edges VALUES (?, ?, ?)", (*key, json.dumps(record)))

    def hand_records(self) -> dict[tuple[str, str], dict[str, Any]]:
        return {(r[0], r[1]): json.loads(r[2]) for r in self._conn.execute("SELECT * FROM hand_edges")}

    def graph_state(self) -> tuple[dict[str, tuple[np.ndarray, bool]], dict[tuple[str, str], dict[str, Any]]]:
        nodes = {
            r[0]: (np.array(json.loads(r[1])), bool(r[2])) for r in self._conn.execute("SELECT * FROM nodes")
        }
        edges = {}
        for r in self._conn.execute(
            "SELECT source, target, enabled, weight, residuals, metrics, user_set, auto_disabled, disabled_reason "
            "FROM edges"
        ):
            edges[(r[0], r[1])] = {
                "enabled": bool(r[2]), "weight": r[3], "residuals": json.loads(r[4]), "metrics": json.loads(r[5]),
                "user_set": bool(r[6]), "auto_disabled": bool(r[7]), "disabled_reason": r[8],
            }
        return nodes, edges

    # ------------------------------------------------------------------ edits
    def push_edit(self, kind: str, payload: dict[str, Any]) -> int:
        """Record a user edit; edits undone before it can no longer be redone."""
        with self._tx() as c:
            c.execute("DELETE FROM edits WHERE undone = 1")
            cur = c.execute("INSERT INTO edits (ts, kind, payload) VALUES (?, ?, ?)", (time.time(), kind, json.dumps(payload)))
            return int(cur.lastrowid or 0)

    def undo_edit(self) -> tuple[str, dict[str, Any]] | None:
        """Mark the last applied edit undone and return it (the caller reverts it), or None."""
        row = self._conn.execute("SELECT seq, kind, payload FROM edits WHERE undone = 0 ORDER BY seq DESC LIMIT 1").fetchone()
        if row is None:
            return None
        with self._tx() as c:
            c.execute("UPDATE edits SET undone = 1 WHERE seq = ?", (row[0],))
        return row[1], json.loads(row[2])

    def redo_edit(self) -> tuple[str, dict[str, Any]] | None:
        row = self._conn.execute("SELECT seq, kind, payload FROM edits WHERE undone = 1 ORDER BY seq ASC LIMIT 1").fetchone()
        if row is None:
            return None
        with self._tx() as c:
            c.execute("UPDATE edits SET undone = 0 WHERE seq = ?", (row[0],))
        return row[1], json.loads(row[2])

    def edits(self) -> list[tuple[int, float, str, dict[str, Any], bool]]:
        return [
            (r[0], r[1], r[2], json.loads(r[3]), bool(r[4]))
            for r in self._conn.execute("SELECT seq, ts, kind, payload, undone FROM edits ORDER BY seq")
        ]

    def can_undo(self) -> bool:
        return self._conn.execute("SELECT 1 FROM edits WHERE undone = 0 LIMIT 1").fetchone() is not None

    def can_redo(self) -> bool:
        return self._conn.execute("SELECT 1 FROM edits WHERE undone = 1 LIMIT 1").fetchone() is not None


# ------------------------------------------------------------------------------------- pipeline glue
def new_project(path: str | Path, pipeline: Any, folder: str | Path, overwrite: bool = False) -> Project:
    """Create a project for a pipeline built from ``folder`` and attach it (everything is written now)."""
    project = Project.create(path, overwrite=overwrite)
    try:
        project.set_scans(folder, list(pipeline.info.values()))
        pipeline.attach_project(project)
    except BaseException:
        pipeline.project = None
        project.close()  # and its lock
        raise
    return project


def _kept_path(project: Project, work_dir: Path) -> Path:
    """:attr:`Project.kept_path` of a snapshot: a file in the work folder, named by the project's path."""
    key = hashlib.sha256(str(project.path.resolve()).encode()).hexdigest()[:16]
    return work_dir / "cache" / "descriptions" / f"{key}.json"


def _described_scans(project: Project, records: list[ScanRecord], seed: int,
                     kept: dict[str, Any] | None = None) -> Any | None:
    """The project's scans as handles known without their points (a :class:`engine.io.scan_source.ScanSet`
    with its resolution survey, or a list when the survey must be made again), or None when the project
    lacks a description of some scan, or one that fits its record. ``kept``: use the descriptions and
    survey of :meth:`Project.kept` instead of the project's."""
    from engine.io.scan_source import ScanHandle, ScanSet
    from engine.matching.resolution import ResolutionSurvey

    descriptions: Any = project.scan_descriptions() if kept is None else kept.get("scan_descriptions")
    state: Any = project.survey_state() if kept is None else kept.get("resolution_survey")
    if not isinstance(descriptions, dict):
        return None
    state = state if isinstance(state, dict) else None
    handles = []
    for r in records:
        d = descriptions.get(r.name)
        if d is None or d.get("fingerprint") != r.fingerprint:
            return None
        try:
            handles.append(ScanHandle.described(r.name, r.path, r.index_in_file, r.num_points, r.prior, d))
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("project %s: scan %s: description unreadable (%s); reading the scans", project.path,
                        r.name, exc)
            return None
    if state is not None:
        try:
            survey = ResolutionSurvey.from_state(state)
            if survey.size == len(handles) and survey.seed == seed:
                return ScanSet(handles=handles, survey=survey, budget=0)
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("project %s: resolution survey unreadable (%s); it is made again", project.path, exc)
    return handles


def load_pipeline(project: Project, work_dir: str | Path | None = None, progress: Any | None = None,
                  scan_memory: int | None = None) -> Any:
    """Rebuild the pipeline of a project: read the scans (checking their hashes), then restore the pair
    results, the graph state, the stage statuses and results, and the config. Stages that were running
    when the project was last written come back as stale.

    The scans are known from the project (their descriptions and the resolution survey, written with it)
    and none is read here: a scan is read when something needs its points that the work folder does not
    hold (a working copy, a preview). A project written before it kept descriptions reads every scan once:
    ``scan_memory`` bytes of them are held in memory (``engine.io.scan_source``; default its budget).

    ``work_dir``: the pipeline's work folder (default: the one recorded in the project, see
    :meth:`Project.work_folder`, else ``PROJECT.work`` beside it); it is recorded as the project's.

    Raises ``ProjectError`` naming the scans that are missing or changed (relocate with
    :meth:`Project.relocate`).
    """
    from engine.app.pipeline import Pipeline
    from engine.io import iter_scan_file
    from engine.io.scan_source import ScanSet
    from engine.stages.base import StageStatus

    problems = project.check_scans()
    records = project.scans()
    if problems and len(problems) < len(records):
        # some files missing (not the whole folder moved): the project still opens, since each scan is known
        # from the project and its working copy is in the work folder; what needs the points of a missing
        # scan (an export of it, a run that prepares it again) fails naming it. A changed file stops it,
        # unless only looking (read-only): results would mix two versions of the scan
        for p in problems:
            log.warning("project %s: scan %s is %s (%s); relocate the scans if they moved", project.path, p.name,
                        p.problem, p.path)
        problems = [] if project.read_only else [p for p in problems if p.problem != "missing"]
    if problems:
        err = ProjectError(
            project.path,
            "scan files moved or changed: " + ", ".join(f"{p.name} ({p.problem}: {p.path})" for p in problems),
        )
        err.hint = "Relocate the scan folder (File > Relocate scans, or `wednesday resume --relocate FOLDER`)."
        err.problems = problems  # type: ignore[attr-defined]
        raise err
    config = project.load_config()
    wd = Path(work_dir) if work_dir is not None else (
        project.work_folder() or project.path.with_name(project.path.name + ".work"))
    project.set_meta("work_dir", str(wd.resolve()))
    described = _described_scans(project, records, config.seed)
    if project.read_only:
        project.kept_path = _kept_path(project, wd)
        if described is None:  # an earlier version's project: what an earlier read-only open kept, if any
            described = _described_scans(project, records, config.seed, project.kept())
    if described is not None:
        # known from the project: no scan is read here (only later, for what is not cached in the work folder)
        pipe = Pipeline(described, config, work_dir=wd)
        log.info("project %s: %d scans known from the project, none read", project.path, len(records))
    else:  # a project written before it kept descriptions: read the scans once, and keep them from now on
        scans = ScanSet.start(config.seed, scan_memory)
        if progress is not None:
            progress.start("reading scans", len(records))
        for r in records:
            if progress is not None:
                progress.check()
            # one file at a time (a multi-scan file once), each scan held or released within the budget
            found = next(iter(iter_scan_file(r.path, r.rel_path, r.index_in_file)), None)
            if found is None:
                raise ProjectError(project.path, f"scan {r.name!r} not found in {r.path}")
            scans.add(found, r.rel_path)
            del found
            if progress is not None:
                progress.advance()
        if progress is not None:
            progress.finish()
        scans.log_summary(str(project.path))
        pipe = Pipeline(scans, config, work_dir=wd)
    pipe.project = project
    if described is None:
        pipe.store_descriptions()
        pipe.store_previews()
    records_by_stage = project.stage_records()
    nodes, edges = project.graph_state()
    if records_by_stage.get("pairwise", ("pending", None, None))[0] == "done":
        # pair results come from the project itself (no registration runs)
        pipe.run_stage("pairwise", progress)
    for key, record in project.hand_records().items():
        pipe.put_hand_record(key, record, save=False)
    for n, (T, included) in nodes.items():
        if n in pipe.graph.nodes:
            pipe.graph.nodes[n].world_from_scan = T
            # a scan the config leaves out is never included (whatever an interrupted save left in the table)
            pipe.graph.nodes[n].included = included and n not in pipe.graph.excluded
    for key, st in edges.items():
        if pipe.graph.has_edge(*key):
            e = pipe.graph.edge(*key)
            # a rejected pair is enabled only by the user's override of the verification
            e.enabled = st["enabled"] and (e.accepted or st["user_set"])
            e.weight, e.residuals = st["weight"], st["residuals"]
            e.metrics.update(st["metrics"])
            e.user_set, e.auto_disabled, e.disabled_reason = st["user_set"], st["auto_disabled"], st["disabled_reason"]
            e.check_link = bool(e.metrics.get("check_link", False))
    for stage, (status, result, _error) in records_by_stage.items():
        if stage not in pipe.status or stage == "pairwise":
            continue
        status_ = StageStatus(status) if status in StageStatus._value2member_map_ else StageStatus.STALE
        if status_ == StageStatus.RUNNING:
            status_ = StageStatus.STALE  # interrupted: it will run again
        if status_ == StageStatus.DONE and result is None:
            status_ = StageStatus.STALE
        pipe.status[stage] = status_
        if result is not None:
            pipe.results[stage] = result
    pipe.ran_with = {s: d for s, d in project.ran_with().items() if s in pipe.results}
    project.save_graph(pipe.graph)
    project.save_statuses({s: st.value for s, st in pipe.status.items()})
    return pipe
