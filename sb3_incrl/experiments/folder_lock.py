"""One run at a time per results folder: a lock file naming its owner (pid, host, command).

The lock is an advisory ``flock`` on ``<folder>/.lock``, which the kernel releases when its
owner ends in any way (``kill -9`` included), so a lock left by a dead run is recognised and
taken over without a guess; the owner's pid, host and start are written in the file for the
error message, and checked as well (a live owner on this host keeps its folder even where
the file system ignores ``flock``).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: the lock's file name inside a results folder
LOCK_NAME = ".lock"


class FolderLocked(RuntimeError):
    """Another run holds the results folder; the message names the folder and its owner."""


def _owner(command: str) -> dict[str, Any]:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": command,
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }


def _read_owner(fd: int) -> dict[str, Any] | None:
    """The owner written in an open lock file, or None (empty, or a write cut short)."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 1 << 16)
    try:
        owner = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    return owner if isinstance(owner, dict) and isinstance(owner.get("pid"), int) else None


def _alive_here(owner: dict[str, Any]) -> bool:
    """Whether the owner is a running process of this host (another host's processes cannot be seen: False)."""
    if owner.get("host") != socket.gethostname() or owner["pid"] == os.getpid():
        return False
    try:
        os.kill(owner["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def describe(owner: dict[str, Any] | None) -> str:
    if owner is None:
        return "an unknown run (its lock file is empty)"
    return f"pid {owner['pid']} on {owner.get('host', '?')} ({owner.get('command', '?')}, started {owner.get('started', '?')})"


def _refuse(folder: Path, owner: dict[str, Any] | None) -> FolderLocked:
    return FolderLocked(
        f"{folder} is in use by {describe(owner)}: two runs on one results folder would interleave their files; "
        f"wait for it to end, or use another --out (if that run is gone, delete {folder / LOCK_NAME})"
    )


def _open_locked(path: Path) -> int:
    """An open descriptor of ``path`` holding its exclusive ``flock``; FolderLocked if another process holds it."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            owner = _read_owner(fd) if err.errno in (errno.EAGAIN, errno.EACCES) else None
            os.close(fd)
            if err.errno in (errno.EAGAIN, errno.EACCES):
                raise _refuse(path.parent, owner) from None
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # the owner released (deleted) it between our open and our lock: try the new file


@contextmanager
def folder_lock(folder: Path, command: str) -> Iterator[dict[str, Any] | None]:
    """Hold ``folder``'s lock while the block runs (the folder is created); yields the owner of a stale lock
    taken over (a run that ended without releasing it), else None. FolderLocked if a live run holds it."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = _open_locked(path)
    stale = _read_owner(fd)
    if stale is not None and _alive_here(stale):
        os.close(fd)
        raise _refuse(folder, stale)
    try:
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(_owner(command)).encode())
        os.fsync(fd)
        yield stale
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)
