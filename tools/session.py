"""A closed-loop session end to end: the rig and the controller as separate
processes, talking only through the BIS port and the pump's bus or port.

The session folder (DESIGN.md, "The record of a session"):
  scenario.toml      the scenario as run
  trend.csv          the rig's trend, one row per simulated second
  events.jsonl       faults, alarms, supervisor-relevant events, the session's own
  can.log            the CAN traffic (candump format), with the CAN pump
  bis-serial.bin, pump-serial.bin   raw serial captures
  controller.jsonl   every sample, command, reply and decision of the controller
(lockstep: the same seed gives the same trend.csv and events.jsonl, but for the
per-run fields tools/records.py lists)
  rig.log, controller.stderr.log    the processes' own diagnostics
  metrics.json       per scored phase
  session.png        BIS and infusion rate against time
  report.md          the session's report, from the record (tools/report.py
                     build_session_report: figures of merit, operator alarms)
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from tools.metrics import metrics_from_trend
from tools.scenario import Scenario, scenario_to_toml

# A session whose processes do not finish in this many wall seconds per
# simulated hour is stopped and recorded as such (lockstep runs far faster).
STARTUP_LIMIT_S = 60.0


@dataclass
class SessionResult:
    out_dir: Path
    status: str                     # "completed", "interrupted", "rig failed", "controller failed", ...
    wall_s: float
    metrics: dict = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == "completed"


def session_wall_limit_s(scenario: Scenario) -> float:
    """How long a session may take before it is stopped as hung. Lockstep: the rig's own
    hang guard ends a stall first (and names who stalled); this only catches a rig that
    hangs itself (at 10 simulated s per wall s, a hundredth of the usual speed)."""
    if scenario.clock.mode == "lockstep":
        return STARTUP_LIMIT_S + 2 * scenario.clock.hang_guard_s + scenario.duration_s * 0.1
    return STARTUP_LIMIT_S + scenario.duration_s / scenario.clock.speed


STATE_FILE = "controller-state.json"   # the controller's state, in the session folder


def controller_command(scenario: Scenario, endpoints: Path, log_path: Path,
                       state_path: Path | None = None) -> list[str]:
    command = [sys.executable, "-m", "tools.cli", "controller", "--endpoints", str(endpoints),
               "--algorithm", scenario.algorithm.name, "--pump", scenario.pump.face,
               "--target", repr(scenario.target_bis), "--seed", str(scenario.algorithm.seed),
               "--log", str(log_path), "--wait-endpoints", str(STARTUP_LIMIT_S)]
    if state_path is not None:
        command += ["--state", str(state_path)]
    for key, value in scenario.algorithm.settings:
        command += ["--setting", f"{key}={json.dumps(value)}"]
    return command


def rig_command(scenario: Scenario, scenario_path: Path, out_dir: Path, endpoints: Path,
                run_dir: Path) -> list[str]:
    # The rig opens only the face the controller uses, as a bedside has one pump.
    return [sys.executable, "-m", "tools.cli", "rig", "--scenario", str(scenario_path),
            "--pump", scenario.pump.face, "--record", str(out_dir), "--endpoints", str(endpoints),
            "--run-dir", str(run_dir)]


def _append_event(out_dir: Path, kind: str, **fields) -> None:
    with open(out_dir / "events.jsonl", "a") as f:
        f.write(json.dumps({"t_s": None, "kind": kind, "source": "session", **fields}, sort_keys=True) + "\n")


def _rig_errors(out_dir: Path) -> list[dict]:
    """The events that say why a rig ended with an error (its hang guard)."""
    found = []
    try:
        lines = (out_dir / "events.jsonl").read_text().splitlines()
    except OSError:
        return found
    for line in lines:
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if event.get("kind") == "hang_guard":
            found.append(event)
    return found


def _stop(process: subprocess.Popen, grace_s: float = 5.0) -> int | None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(grace_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


class _Controller:
    """The controller process, which a controller_kill fault kills and restarts."""

    def __init__(self, command: list[str], log, env: dict):
        self.command, self.log, self.env = command, log, env
        self.process: subprocess.Popen | None = None
        self.killed = False
        self.starts = 0

    def start(self) -> None:
        self.process = subprocess.Popen(self.command, stdout=self.log, stderr=subprocess.STDOUT,
                                        env=self.env, start_new_session=True)
        self.killed = False
        self.starts += 1

    def kill(self) -> None:
        """SIGKILL: a crash, not a shutdown (nothing is handed back, no last log line)."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.killed = True

    def failed(self) -> bool:
        return (self.process is not None and not self.killed
                and self.process.poll() is not None and self.process.returncode != 0)


def _spoil_state(path: Path, how: str) -> None:
    """What a controller_kill fault does to the state file before the restart."""
    if how == "deleted":
        path.unlink(missing_ok=True)
    elif how == "truncated":      # a disk or a copy that lost the end of it
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return
        path.write_bytes(data[:len(data) // 2])


class _ControllerKills:
    """The session's part of the controller_kill fault (emulators/faults.py).

    The rig owns simulation time: at the fault's start it writes `fault_start`
    (fault controller_kill) to events.jsonl and holds its clock; the session,
    following that file, kills the controller (SIGKILL) and tells the rig to
    go on (`continue` on its control endpoint). At `restart_after_s` of
    simulation time the rig writes `fault_end` and holds again; the session
    starts a new controller. In lockstep the rig itself goes on once the new
    controller has joined its clock and waits for time (the barrier then
    holds every instant until the newcomer is done with it); in realtime the
    session says `continue` once it has connected (`pump_connected` in
    controller.jsonl). Either way the record does not depend on how long a
    process takes to start.
    """

    def __init__(self, out_dir: Path, endpoints: Path, controller: _Controller, problems: list[str]):
        self.events_path = out_dir / "events.jsonl"
        self.log_path = out_dir / "controller.jsonl"
        self.endpoints = endpoints
        self.controller = controller
        self.problems = problems
        self._offset = 0
        self._partial = b""
        self._restart: dict | None = None     # waiting for the new controller to connect

    def _new_events(self) -> list[dict]:
        try:
            with open(self.events_path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self._offset += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()           # an incomplete last line waits for the rest
        events = []
        for line in lines:
            try:
                events.append(json.loads(line))
            except ValueError:
                continue
        return events

    def _connections(self) -> int:
        try:
            return self.log_path.read_bytes().count(b'"kind":"pump_connected"')
        except FileNotFoundError:
            return 0

    def _continue(self, why: str) -> None:
        from emulators.faults import send_control
        try:
            address = json.loads(self.endpoints.read_text())["control"]
            send_control(address, {"command": "continue"})
        except (OSError, ValueError, KeyError) as error:
            self.problems.append(f"could not tell the rig to go on after {why}: {error}")

    def follow(self) -> None:
        for event in self._new_events():
            if event.get("fault") != "controller_kill":
                continue
            if event.get("kind") == "fault_start":
                self.controller.kill()
                state_file = (event.get("params") or {}).get("state_file", "kept")
                _spoil_state(self.events_path.parent / STATE_FILE, state_file)
                _append_event(self.events_path.parent, "controller_killed", t_s=event.get("t_s"),
                              id=event.get("id"), state_file=state_file)
                self._continue("the controller kill")
            elif event.get("kind") == "fault_end" and "ended_by" not in event:
                before = self._connections()
                self.controller.start()
                self._restart = {"t_s": event.get("t_s"), "id": event.get("id"), "before": before,
                                 "deadline": time.monotonic() + STARTUP_LIMIT_S}
        restart = self._restart
        if restart is None:
            return
        connected = self._connections() > restart["before"]
        exited = self.controller.process.poll() is not None
        late = time.monotonic() > restart["deadline"]
        if connected or exited or late:
            self._restart = None
            if not connected:
                self.problems.append(f"the restarted controller did not connect ("
                                     f"{'it exited' if exited else 'time limit'}); see controller.stderr.log")
            _append_event(self.events_path.parent, "controller_restarted", t_s=restart["t_s"],
                          id=restart["id"], connected=connected)
            self._continue("the controller restart")


def run_session(scenario: Scenario, out_dir: Path, wall_limit_s: float | None = None,
                plots: bool = True) -> SessionResult:
    """Run one scenario through the processes; always leave a readable record."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("trend.csv", "events.jsonl", "controller.jsonl", "can.log", "metrics.json", "report.md",
                  STATE_FILE):
        (out_dir / stale).unlink(missing_ok=True)
    scenario_path = out_dir / "scenario.toml"
    scenario_path.write_text(scenario_to_toml(scenario))
    if wall_limit_s is None:
        wall_limit_s = session_wall_limit_s(scenario)
    run_dir = Path(tempfile.mkdtemp(prefix="hil-session-"))
    endpoints = run_dir / "endpoints.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    problems: list[str] = []
    status = "completed"
    start = time.monotonic()
    with open(out_dir / "rig.log", "w") as rig_log, open(out_dir / "controller.stderr.log", "w") as ctl_log:
        rig = subprocess.Popen(rig_command(scenario, scenario_path, out_dir, endpoints, run_dir), stdout=rig_log,
                               stderr=subprocess.STDOUT, env=env, start_new_session=True)
        controller = _Controller(controller_command(scenario, endpoints, out_dir / "controller.jsonl",
                                                    out_dir / STATE_FILE),
                                 ctl_log, env)
        controller.start()
        kills = _ControllerKills(out_dir, endpoints, controller, problems)
        try:
            while rig.poll() is None:
                if controller.failed():
                    status = "controller failed"
                    problems.append(f"the controller exited with status {controller.process.returncode} "
                                    f"(see controller.stderr.log)")
                    break
                if time.monotonic() - start > wall_limit_s:
                    status = "timed out"
                    problems.append(f"the session did not end within {wall_limit_s:.0f} s of wall time")
                    break
                kills.follow()
                time.sleep(0.05)
        except KeyboardInterrupt:
            status = "interrupted"
            problems.append("interrupted by the user (Ctrl-C); the record holds what was done until then")
        rig_status = _stop(rig)
        if status == "completed" and rig_status != 0:
            status = "rig failed"
            problems.append(f"the rig exited with status {rig_status} (see rig.log)")
            problems += [f"the rig's {event['kind'].replace('_', ' ')}: {event['error']}"
                         for event in _rig_errors(out_dir)]
        # The controller notices the rig has gone; give it a moment to log that.
        if controller.process is not None:
            try:
                controller.process.wait(3.0)
            except subprocess.TimeoutExpired:
                pass
            _stop(controller.process)
    wall_s = time.monotonic() - start
    _append_event(out_dir, "session_end", status=status, wall_s=round(wall_s, 3), problems=problems)
    result = SessionResult(out_dir, status, wall_s, problems=problems)
    result.metrics = write_metrics(scenario, out_dir)
    if plots:
        draw_plots(scenario, out_dir)
    write_session_report(out_dir)
    return result


def write_session_report(out_dir: Path) -> Path | None:
    """report.md of the session (a report that cannot be written loses nothing of the record)."""
    from tools.report import build_session_report
    try:
        return build_session_report(out_dir)
    except (OSError, ValueError):
        return None


def write_metrics(scenario: Scenario, out_dir: Path) -> dict:
    """metrics.json: one object per scored phase (from the trend alone)."""
    trend_path = out_dir / "trend.csv"
    metrics = {}
    if trend_path.exists():
        try:
            per_phase = metrics_from_trend(trend_path, target=scenario.target_bis)
        except ValueError as error:  # an empty or unreadable trend
            per_phase = {"error": str(error)}
        scored = {w.name for w in scenario.windows() if w.scored}
        metrics = {k: v for k, v in per_phase.items() if k in scored or k == "error"}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=1, sort_keys=True) + "\n")
    return metrics


def draw_plots(scenario: Scenario, out_dir: Path) -> list[Path]:
    from tools.plots import plot_session
    trend_path = out_dir / "trend.csv"
    if not trend_path.exists():
        return []
    out = out_dir / "session.png"
    try:
        plot_session(trend_path, out, title=f"{scenario.name}: {scenario.algorithm.name}, "
                                          f"{scenario.pump.face} pump, {scenario.bis.mode} BIS",
                     target=scenario.target_bis)
    except ValueError:
        return []
    return [out]


def summary_lines(scenario: Scenario, result: SessionResult) -> list[str]:
    lines = [f"session {scenario.name}: {result.status} in {result.wall_s:.1f} s wall "
             f"({scenario.duration_s:g} s simulated); record in {result.out_dir}"]
    lines += [f"  problem: {p}" for p in result.problems]
    keys = ("IAE", "MDPE", "MDAPE", "WOBBLE", "TV", "Q", "TT", "BIS_NADIR", "ST20")
    for phase, values in result.metrics.items():
        if not isinstance(values, dict):
            continue
        cells = []
        for key in keys:
            value = values.get(key)
            cells.append(f"{key} {'-' if value is None else format(value, '.4g')}")
        lines.append(f"  {phase:>11}: " + ", ".join(cells))
    return lines
