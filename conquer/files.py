"""Files written whole or not at all, and file hashes.

Every writer of the project goes through here: the data is written to a hidden temp file
beside the target (``.<name>.@<host>.<pid>.tmp``, so one glob ``.*.tmp`` finds the leftovers
of a killed process and no two processes share one, on one machine or several writing one
shared folder) and renamed over the target only once it is complete, so a reader never
sees half a file and an interrupted run loses nothing that was already there. A leftover is
removed only when it is provably stale (:func:`stale_temp`): written on this host by a
process that is gone; another host's are left alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

TEMP_GLOB = ".*.tmp"  # what temp_path names look like, for cleaning up after a killed run
#: ``.<name>.@<host>.<pid>.tmp`` (and ``.<name>.<pid>.tmp`` of versions before the host).
_TEMP_NAME = re.compile(r"^\..+?(?:\.@(?P<host>[A-Za-z0-9_-]+))?\.(?P<pid>\d+)\.tmp$")


def _host() -> str:
    """This machine's name as it goes into temp names (dots would make them ambiguous)."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "host"


def temp_path(path: str | Path) -> Path:
    """The hidden temp file beside ``path`` that this process writes before renaming."""
    path = Path(path)
    return path.with_name(f".{path.name}.@{_host()}.{os.getpid()}.tmp")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def stale_temp(path: Path) -> bool:
    """Whether a temp file is a leftover of a process that is gone: written on this host (or
    named without a host, as earlier versions did) by a pid that no longer runs. Another
    host's temp files, and names this module does not write, are never stale."""
    m = _TEMP_NAME.match(Path(path).name)
    if m is None:
        return False
    host = m.group("host")
    if host is not None and host != _host():
        return False
    pid = int(m.group("pid"))
    return pid != os.getpid() and not _alive(pid)


def commit(tmp: Path, path: str | Path, fsync: bool = False) -> Path:
    """Rename a finished temp file over ``path`` (after an fsync when asked)."""
    if fsync:
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    return Path(path)


@contextmanager
def atomic_path(path: str | Path, fsync: bool = False) -> Iterator[Path]:
    """Yield a temp path to write ``path``'s content to; renamed over ``path`` when the block
    succeeds, removed when it raises. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        commit(tmp, path, fsync)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class AtomicFile:
    """A binary file streamed to a temp path: :meth:`commit` renames it over the target,
    :meth:`abort` removes it. As a context manager it commits unless the block raises."""

    def __init__(self, path: str | Path, fsync: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = temp_path(self.path)
        self.fsync = fsync
        self.file: BinaryIO | None = open(self.tmp, "wb")

    def write(self, data: bytes) -> None:
        assert self.file is not None, "file is closed"
        self.file.write(data)

    def commit(self) -> Path:
        if self.file is not None:
            self.file.flush()
            if self.fsync:
                os.fsync(self.file.fileno())
            self.file.close()
            self.file = None
            os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> AtomicFile:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | Path, data: Any, sort_keys: bool = True) -> Path:
    """Write ``data`` as indented JSON (one trailing newline) to ``path`` atomically."""
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=sort_keys) + "\n")


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_text(text: str | bytes) -> str:
    """Hex sha256 of a string (UTF-8) or bytes."""
    return hashlib.sha256(text.encode() if isinstance(text, str) else text).hexdigest()


def sha256_json(data: Any) -> str:
    """Hex sha256 of ``data`` as key-sorted JSON: the same for equal dicts in any key order."""
    return sha256_text(json.dumps(data, sort_keys=True))
