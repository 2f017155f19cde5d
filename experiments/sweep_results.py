"""A sweep's output folder: the spec it ran (``sweep.json``) and its results (``results.jsonl``).

Apart from :mod:`experiments.sweep`, which writes them, so that the analysis of a finished sweep
(:mod:`experiments.tracking`) reads them without importing the driver, and the driver can call
the analysis without an import cycle.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ivrom.errors import InputError

__all__ = ["RESULTS_FILE", "SPEC_FILE", "ResultsLog", "read_results"]

#: One JSON record per line, appended as points finish; a point's last record is its result.
RESULTS_FILE = "results.jsonl"
#: The sweep as it ran: its spec and every point's id and parameters.
SPEC_FILE = "sweep.json"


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
