"""One writer per run folder: an exclusive ``fcntl.flock`` on ``FOLDER/.lock``, held while a process writes.

The lock belongs to the open file, so the kernel drops it when the process ends in any way (``kill -9``
included): a killed run never leaves a folder locked. The file itself stays (removing it would race with a
process that has just opened it) and holds who took the lock last (pid, host, command, start time), which is
what a refused second writer is told. Locks are advisory and per open file: a second ``hold`` of the same
folder is refused even in the same process.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

LOCK_NAME = ".lock"


class FolderLocked(ValueError):
    """The folder is being written by another live process."""


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        info = json.loads(os.read(fd, 65536).decode("utf-8"))
        return (f"pid {info['pid']} on host {info['host']}, started {info['started']}: "
                f"{info['command']}")
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not written its name yet"


@contextlib.contextmanager
def hold(folder: str | Path, what: str = "run folder") -> Iterator[Path]:
    """Hold the write lock of ``folder`` (created if missing) for the ``with`` block; raises
    :class:`FolderLocked` naming the holder (pid, host, command) when another process holds it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderLocked(f"{what} {folder} is being written by another process ({_holder(fd)}); wait for it "
                               f"to finish, or use another out") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv) or sys.executable,
                "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode("utf-8"), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock
