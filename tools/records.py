"""Reading the records of a session (DESIGN.md, "The record of a session").

The trend is `trend.csv`: a header line, then one row per simulated second.
Columns the metrics and plots rely on (TREND_COLUMNS); the rig may write more,
which are read too.

`read_trend(path)` returns the trend as columns: `{name: numpy array}`.
- numeric columns become float arrays; an empty cell (the sensor was off, the
  pump did not answer) becomes NaN;
- `phase` and `alarms` are always string arrays (empty cell -> "");
- any other column with a cell that is not a number is kept as strings, so a
  column the rig adds later never makes a record unreadable.

A session that crashed mid-write leaves a last line without its newline. The
writer ends every row with one, so an unterminated last line is incomplete by
definition and is dropped (a truncated number cannot be told from a whole one).
A row in the middle with the wrong number of fields is a damaged file: that
raises ValueError naming the line.

What differs run to run. A lockstep session (the clock channel's barrier,
protocol/spec/clock.md) gives the same trend.csv, byte for byte, whatever the
machine's load, and the same events.jsonl except the fields of PER_RUN_FIELDS:
`endpoints` (rig_open: the run's temporary paths and ports), `wall_s` (rig_end,
session_end: wall-clock durations) and `waited_s` (session_continue: how long a
controller kill's hold waited for the session). controller.jsonl carries
`wall_s` on every record (time.time(), for latency studies), and its
controller_start the settings as given.

Operator alarms. The controller writes its alarms to controller.jsonl, one
record per change: {"kind": "alarm", "name": "bis_lost", "priority": "high",
"state": "raised" | "cleared", "t_s": 512.0, "wall_s": ..., "text": "..."}.
`alarm_episodes(path)` pairs them into AlarmEpisode (name, priority, raised,
cleared or None, the raise's text), in the order raised:
- an alarm is one episode from its raise to its next clear, by name (any name:
  bis_lost, pump_lost, sqi_low, ... are not listed here);
- a raise of an alarm already active is part of that episode (ignored);
- a clear of an alarm that is not active is ignored;
- a raise never cleared is an episode still active at the end (cleared None);
- the same rule as the trend for a crashed writer: an unterminated last line is
  dropped; so is any line that is not a JSON object with a numeric t_s.
"""
from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# What the rig writes (issue 6, DESIGN.md): t_s first, `rate_mg_min` is the
# rate the pump delivered, `rate_cmd_mg_min` the one the controller commanded.
TREND_COLUMNS = (
    "t_s", "bis_true", "bis_measured", "ce_ug_ml", "cp_ug_ml",
    "rate_cmd_mg_min", "rate_mg_min", "infused_ml", "alarms", "phase",
)
STRING_COLUMNS = frozenset({"phase", "alarms"})

Trend = dict[str, np.ndarray]
# events.jsonl fields that name per-run paths, ports and wall-clock times (see the docstring)
PER_RUN_FIELDS = ("endpoints", "wall_s", "waited_s")


def read_trend(path: str | Path) -> Trend:
    """Read a trend CSV into columns (see the module's docstring)."""
    path = Path(path)
    with open(path, newline="", encoding="utf-8") as handle:
        text = handle.read()
    return parse_trend(text, source=str(path))


def parse_trend(text: str, source: str = "trend") -> Trend:
    """The same as read_trend, from the file's text."""
    if text and not text.endswith(("\n", "\r")):
        # Incomplete last line of a crashed writer: drop it.
        cut = max(text.rfind("\n"), text.rfind("\r"))
        text = text[: cut + 1]
    rows = list(csv.reader(io.StringIO(text, newline="")))
    if not rows or not rows[0]:
        raise ValueError(f"{source}: no header line (empty trend)")
    header = [name.strip() for name in rows[0]]
    body = [row for row in rows[1:] if row]  # tolerate blank lines
    for number, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise ValueError(
                f"{source}: line {number} has {len(row)} fields, the header has {len(header)}"
            )
    cells = {name: [row[i] for row in body] for i, name in enumerate(header)}
    return {name: _column(name, values) for name, values in cells.items()}


def columns_from_rows(rows: Iterable[Mapping[str, object]] | Mapping[str, object]) -> Trend:
    """Columns from rows in memory (dicts as csv.DictReader or a rig gives them),
    or from a mapping of column -> sequence. Same typing rules as read_trend;
    None counts as an empty cell."""
    if isinstance(rows, Mapping):
        return {name: _column(name, list(values)) for name, values in rows.items()}
    rows = list(rows)
    names: list[str] = []
    for row in rows:
        for name in row:
            if name not in names:
                names.append(name)
    return {name: _column(name, [row.get(name) for row in rows]) for name in names}


def _column(name: str, values: list) -> np.ndarray:
    if name in STRING_COLUMNS:
        return np.array(["" if v is None else str(v) for v in values], dtype=str)
    try:
        return np.array([_to_float(v) for v in values], dtype=float)
    except ValueError:
        return np.array(["" if v is None else str(v) for v in values], dtype=str)


def _to_float(value) -> float:
    if value is None:
        return math.nan
    if isinstance(value, str):
        value = value.strip()
        if value == "":
            return math.nan
    return float(value)


# --- operator alarms (controller.jsonl) -------------------------------------------

ALARM_PRIORITIES = ("high", "medium", "low")    # the controller's; any other is kept as given


@dataclass(frozen=True)
class AlarmEpisode:
    """One operator alarm from its raise to its clear (rig's clock, s)."""

    name: str
    priority: str
    raised_t_s: float
    cleared_t_s: float | None      # None: still active at the end of the log
    text: str = ""                 # the raise's

    @property
    def active_at_end(self) -> bool:
        return self.cleared_t_s is None

    def duration_s(self, end_s: float | None = None) -> float | None:
        """cleared - raised; for an episode still active, end_s - raised (None without end_s)."""
        if self.cleared_t_s is not None:
            return self.cleared_t_s - self.raised_t_s
        return None if end_s is None else max(0.0, end_s - self.raised_t_s)


def alarm_episodes(controller_log: str | Path) -> list[AlarmEpisode]:
    """The operator alarm episodes of a controller.jsonl (see the module's docstring).
    OSError if the file cannot be read; [] when it has no alarm records."""
    with open(controller_log, "rb") as handle:
        data = handle.read()
    return parse_alarm_episodes(data.decode("utf-8", errors="replace"))


def parse_alarm_episodes(text: str) -> list[AlarmEpisode]:
    """The same as alarm_episodes, from the log's text."""
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]      # a crashed writer's last line
    episodes: list[AlarmEpisode] = []
    active: dict[str, int] = {}                   # name -> index in episodes
    for line in text.splitlines():
        if '"alarm"' not in line:
            continue
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if not isinstance(record, dict) or record.get("kind") != "alarm":
            continue
        t_s, name, state = record.get("t_s"), record.get("name"), record.get("state")
        if (not isinstance(t_s, (int, float)) or isinstance(t_s, bool) or not math.isfinite(t_s)
                or not isinstance(name, str) or not name):
            continue
        if state == "raised":
            if name not in active:
                active[name] = len(episodes)
                episodes.append(AlarmEpisode(name, str(record.get("priority") or "?"), float(t_s),
                                             None, str(record.get("text") or "")))
        elif state == "cleared" and name in active:
            index = active.pop(name)
            e = episodes[index]
            episodes[index] = AlarmEpisode(e.name, e.priority, e.raised_t_s, float(t_s), e.text)
    return episodes
