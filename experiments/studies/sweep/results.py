"""A sweep's output folder: the spec it ran (``sweep.json``) and its results (``results.jsonl``).

Apart from :mod:`experiments.studies.sweep.driver`, which writes them, so that the analysis of a
finished sweep (:mod:`experiments.studies.tracking`) reads them without importing the driver, and
the driver can call the analysis without an import cycle.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ivrom.errors import InputError

__all__ = [
    "LOCK_FILE",
    "RESULTS_FILE",
    "SPEC_FILE",
    "ResultsLog",
    "lock_sweep_folder",
    "read_results",
]

#: One JSON record per line, appended as points finish; a point's last record is its result.
RESULTS_FILE = "results.jsonl"
#: The sweep as it ran: its spec and every point's id and parameters.
SPEC_FILE = "sweep.json"
#: Held (``flock``) by the sweep that runs in the folder; it holds that sweep's pid and host.
LOCK_FILE = ".sweep.lock"


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode(errors="replace").split()
    except OSError:
        text = []
    return f"pid {text[0]} on {text[1]}" if len(text) >= 2 else "pid unknown"


@contextlib.contextmanager
def lock_sweep_folder(out: str | Path) -> Iterator[Path]:
    """Hold an exclusive lock on a sweep's output folder while the block runs.

    The lock is ``fcntl.flock`` on ``out/.sweep.lock``, which records the holder's pid and host;
    the kernel releases it when the holder exits, however it ends, so a killed sweep leaves no
    stale lock (at most the file, which the next sweep takes over). The file is removed when
    the block ends.

    Raises
    ------
    InputError
        Another sweep holds the folder (naming its pid), or the lock file cannot be opened.
    """
    import fcntl

    path = Path(out) / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            raise InputError(f"sweep folder {out}: cannot open {path}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise InputError(f"sweep folder {out} is in use by another sweep ({holder})") from None
        # The previous holder removes the file when it ends: a lock on a removed file is no lock.
        try:
            current = os.stat(path, follow_symlinks=False).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)


def read_results(path: str | Path, *, repair: bool = False) -> dict[str, dict[str, Any]]:
    """The last record of each point id in a ``results.jsonl``.

    Lines that are not whole JSON objects with an ``id`` are ignored: only the last line can be
    one (a write cut off by a kill). With ``repair`` such a tail is cut off the file, so that the
    next appended record starts on a line of its own.
    """
    path = Path(path)
    if not path.is_file():
        return {}
    data = path.read_bytes()
    if repair and data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        with open(path, "r+b") as f:
            f.truncate(cut)
            f.flush()
            os.fsync(f.fileno())
        data = data[:cut]
    out: dict[str, dict[str, Any]] = {}
    for line in data.splitlines():
        try:
            rec = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            continue
        if isinstance(rec, dict) and isinstance(rec.get("id"), str):
            out[rec["id"]] = rec
    return out


class ResultsLog:
    """Appends records to ``results.jsonl``, each flushed and fsynced: a line is whole or, cut
    off by a kill, is the last line, which the next run removes."""

    def __init__(self, path: Path) -> None:
        try:
            self._file = open(path, "a", encoding="utf-8")
        except OSError as e:
            raise InputError(f"cannot write {path}: {e.strerror or e}") from None

    def append(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()
