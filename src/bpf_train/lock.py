"""One training process per run folder: ``<run folder>/run.lock`` names the process that trains there.

The lock is an ``flock`` on that file, so it ends with its process: a killed process leaves the file (its
PID, host, start time and command) but no lock, and the next run takes it. Training commands take it before
they change anything in the folder (before ``--overwrite`` deletes it); a second one is refused at once with
:class:`FolderLocked`, which names the holder. Read-only commands (``eval``, ``export``, ``plot``, the study's
reading of finished arms) take none. A process that holds a folder's lock may take it again (the study holds
an arm's lock around the run, which takes it too); the file is removed when the outermost holder lets go.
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

LOCK = "run.lock"
"""The lock file of a run folder (the folder's other files are the run's)."""

_held: dict[Path, int] = {}
"""Folders whose lock this process holds -> how many times it took it."""


class FolderLocked(ValueError):
    """Another live process trains in the run folder."""


def _holder(path: Path) -> str:
    try:
        record = json.loads(path.read_text())
        return (
            f"PID {record['pid']} on {record['host']}, started {record['started']}: {record['command']}"
        )
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not written its record yet"


@contextlib.contextmanager
def run_lock(folder: str | Path) -> Iterator[Path]:
    """Hold ``folder``'s lock (creating the folder) while the block runs; yields the folder.

    Raises :class:`FolderLocked`, naming the holder, when another process holds it.
    """
    folder = Path(folder).resolve()
    if folder in _held:
        _held[folder] += 1
        try:
            yield folder
        finally:
            _held[folder] -= 1
        return
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK
    while True:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(descriptor)
            raise FolderLocked(
                f"{folder} is in use by another training process ({_holder(path)}); wait for it to end or "
                "stop it, or choose another --run-dir"
            ) from None
        try:
            if os.stat(path).st_ino == os.fstat(descriptor).st_ino:
                break  # the file locked is still the folder's (its last holder did not remove it meanwhile)
        except FileNotFoundError:
            pass
        os.close(descriptor)
    record = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": " ".join(sys.argv),
    }
    os.ftruncate(descriptor, 0)
    os.write(descriptor, json.dumps(record).encode())
    _held[folder] = 1
    try:
        yield folder
    finally:
        del _held[folder]
        path.unlink(missing_ok=True)  # while still locked: a process waiting on this file takes a new one
        os.close(descriptor)
