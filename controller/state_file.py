"""The controller's state file (`hil controller --state FILE`): what a restarted
process takes over, so a restart (the commonest fault of a closed-loop
controller) is not a new anaesthetic.

    saver = StateFile(path)
    loaded = saver.load(algorithm_name, clock)   # LoadedState or None; .message says why
    saver.save(clock_t_s, algorithm, supervisor)  # at most once per `every_s` of the clock

One JSON object: format, version, the algorithm's name and target, the clock
time and wall time it was written, the algorithm's state (`state()`) and the
supervisor's (`Supervisor.state`). Written atomically: a temporary file in the
same folder, written, then renamed over the old one (a process killed at any
point leaves the old file or the new one, never half of one); fsync at most
once a wall second (a power cut loses at most that; the kill does not need it,
and an fsync every simulated second would cost a lockstep run most of its
speed).

Reading never fails the controller: a missing file, bytes that are not JSON, a
truncated file, another format or another algorithm's state, a state from the
future or older than `max_age_s` are each said (the message goes to stderr
and the log) and the controller starts without it (bumpless from the pump's
rate all the same).
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

FORMAT = "tiva-hil-controller-state"
VERSION = 1
FSYNC_EVERY_WALL_S = 1.0


@dataclass(frozen=True)
class LoadedState:
    algorithm_state: dict
    supervisor_state: dict
    elapsed_s: float           # how long ago it was written (clock s, or wall s across clocks)


class StateFile:
    def __init__(self, path: str | os.PathLike, every_s: float = 1.0, max_age_s: float = 600.0,
                 wall=time.time, wall_monotonic=time.monotonic):
        self.path = Path(path)
        self.every_s = every_s
        self.max_age_s = max_age_s
        self._wall = wall
        self._wall_mono = wall_monotonic
        self._next_save_s = -math.inf
        self._last_fsync_wall = -math.inf
        self.saves = 0
        self.error: str | None = None      # the last write failure (said once, retried)

    # -- reading ---------------------------------------------------------------------------
    def load(self, algorithm_name: str, target_bis: float, clock) -> tuple[LoadedState | None, str]:
        """(the state, or None; what happened, one line)."""
        path = self.path
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None, f"no state file {path}: starting from the pump's rate"
        except (OSError, UnicodeDecodeError) as error:
            return None, f"state file {path} unreadable ({error}): ignored"
        try:
            data = json.loads(text)
        except ValueError as error:
            return None, f"state file {path} is not JSON ({error}; truncated or corrupt): ignored"
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            return None, f"state file {path} is not a controller state (format {FORMAT!r}): ignored"
        if data.get("version") != VERSION:
            return None, f"state file {path} has version {data.get('version')!r}, this controller reads " \
                         f"{VERSION}: ignored"
        if data.get("algorithm") != algorithm_name:
            return None, f"state file {path} holds the state of algorithm {data.get('algorithm')!r}, " \
                         f"not {algorithm_name!r}: ignored"
        if data.get("target_bis") != target_bis:
            return None, f"state file {path} was written for target BIS {data.get('target_bis')!r}, " \
                         f"not {target_bis!r}: ignored"
        elapsed = self._elapsed(data, clock)
        if elapsed is None:
            return None, f"state file {path} has no usable time stamp: ignored"
        if elapsed < 0:
            return None, f"state file {path} was written {-elapsed:.1f} s in the future of this clock " \
                         "(another session?): ignored"
        if elapsed > self.max_age_s:
            return None, f"state file {path} is {elapsed:.0f} s old (limit {self.max_age_s:g} s): ignored"
        alg, sup = data.get("algorithm_state"), data.get("supervisor_state")
        if not isinstance(alg, dict) or not isinstance(sup, dict):
            return None, f"state file {path} lacks the algorithm's or the supervisor's state: ignored"
        return LoadedState(alg, sup, elapsed), f"state file {path} taken over ({elapsed:.1f} s old)"

    def _elapsed(self, data: dict, clock) -> float | None:
        saved_t, saved_wall = data.get("t_s"), data.get("wall_s")
        same_clock = (data.get("clock") == clock.mode and clock.mode != "wall"
                      and _finite(saved_t))
        if same_clock:           # the rig's clock goes on across the restart
            return clock.now() - saved_t
        if _finite(saved_wall):
            return self._wall() - saved_wall
        return None

    # -- writing ---------------------------------------------------------------------------
    def due(self, t_s: float) -> bool:
        return t_s >= self._next_save_s

    def save(self, t_s: float, clock_mode: str, algorithm, supervisor) -> bool:
        """Write the state if due at clock time t_s; whether it was written."""
        if not self.due(t_s):
            return False
        self._next_save_s = t_s + self.every_s
        data = {"format": FORMAT, "version": VERSION, "algorithm": algorithm.name,
                "target_bis": algorithm.target_bis, "t_s": t_s, "wall_s": self._wall(),
                "clock": clock_mode, "algorithm_state": algorithm.state(),
                "supervisor_state": supervisor.state(t_s)}
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(json.dumps(data, allow_nan=False, separators=(",", ":")))
                f.flush()
                wall = self._wall_mono()
                if wall - self._last_fsync_wall >= FSYNC_EVERY_WALL_S:
                    os.fsync(f.fileno())
                    self._last_fsync_wall = wall
            os.replace(tmp, self.path)
        except (OSError, ValueError) as error:
            self.error = f"cannot write the state file {self.path}: {error}"
            return False
        self.error = None
        self.saves += 1
        return True


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
