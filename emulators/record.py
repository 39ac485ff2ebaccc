"""The rig's part of a session record, flushed as it goes (DESIGN.md).

A process that dies leaves every row written so far readable: each row and
event is flushed when written, so at worst the last line is incomplete.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

TREND_COLUMNS = (
    "t_s", "phase", "bis_true", "bis_measured", "sqi_pct", "ce_ug_ml", "cp_ug_ml",
    "disturbance_bis", "rate_cmd_mg_min", "rate_mg_min", "infused_ml", "remaining_ml",
    "pressure_mmhg", "alarms",
)


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else ""
    return "" if value is None else str(value)


class TrendWriter:
    """trend.csv: one row per simulated second."""

    def __init__(self, path: Path, columns=TREND_COLUMNS):
        self.columns = tuple(columns)
        self._file = open(path, "w", newline="")
        self._writer = csv.writer(self._file, lineterminator="\n")
        self._writer.writerow(self.columns)
        self._file.flush()

    def write(self, **row) -> None:
        self._writer.writerow(map(_cell, map(row.get, self.columns)))
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


class EventLog:
    """events.jsonl: one JSON object a line, with the simulation time."""

    def __init__(self, path: Path | None):
        self._file = open(path, "a") if path is not None else None
        self.count = 0

    def write(self, t_s: float, kind: str, source: str, **fields) -> None:
        self.count += 1
        if self._file is None:
            return
        entry = {"t_s": t_s, "kind": kind, "source": source, **fields}
        self._file.write(json.dumps(entry, sort_keys=True, default=str) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()
