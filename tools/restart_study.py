"""The controller killed and restarted: does the patient notice? (issue 13)

    .venv/bin/python -m tools.restart_study [--out DIR] [--jobs 2] [--quick]

Each session: 420 s induction, 900 s maintenance (`phase = "surgery"`), the
controller killed (SIGKILL) at 450 s and restarted 10 s later, through the bus
in lockstep. The matrix: CAN and Asena pump, AMCNFC and PID, patients 13 and
9, the state file kept or deleted before the restart, the pump keeping its
rate while the controller is gone (`on_host_loss = "keep"`), no disturbance;
then the Struys profile, each with the same session without the kill; then
`on_host_loss = "stop"` with the state file kept and deleted. For each: BIS
(the patient's) in the 10 minutes after the restart, the first rate the new
process commands against the rate delivered before the kill and against the
pump's rate at its start, and for the Struys pairs the time outside 40-60
against the session without the kill. Writes DIR/report.md and prints it.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from tools.scenario import Scenario, parse_scenario

KILL_T_S = 450.0
RESTART_AFTER_S = 10.0
WINDOW_S = 600.0
INDUCTION_S = 420
MAINTENANCE_S = 900


def restart_scenario(face: str, algorithm: str, patient: int, state_file: str = "kept",
                     on_host_loss: str = "keep", disturbance: str = "none", kill: bool = True,
                     maintenance_s: int = MAINTENANCE_S) -> Scenario:
    state = {"kept": "state", "deleted": "nostate"}.get(state_file, state_file)
    name = (f"restart-{face}-{algorithm}-p{patient:02d}-{state}-{on_host_loss}-{disturbance}"
            + ("" if kill else "-nokill"))
    events = "" if not kill else f"""
[[events]]
t_s = {KILL_T_S:g}
kind = "controller_kill"
restart_after_s = {RESTART_AFTER_S:g}
state_file = "{state_file}"
"""
    text = f"""name = "{name}"
seed = 7
phase = "surgery"
induction_s = {INDUCTION_S}
maintenance_s = {maintenance_s}
disturbance = "{disturbance}"

[patient]
table = {patient}

[algorithm]
name = "{algorithm}"

[pump]
face = "{face}"
on_host_loss = "{on_host_loss}"
{events}"""
    return parse_scenario(text, source=f"<{name}>")


@dataclass(frozen=True)
class RestartOutcome:
    rate_before_kill_mg_min: float       # delivered in the last second before the kill
    pump_rate_at_start_mg_min: float     # what the new process found the pump delivering
    first_rate_mg_min: float | None      # the new process's first command
    state_taken: bool | None
    restart_log_t_s: float | None        # the new process's first log time
    bis_min: float
    bis_max: float
    outside_s: int                       # seconds outside 40-60 in the window
    alarms: tuple[str, ...]              # "priority name" raised by the new process


def trend_rows(folder: Path) -> list[dict]:
    with open(folder / "trend.csv", newline="") as f:
        return list(csv.DictReader(f))


def outside_band_s(rows: list[dict], start_s: float, end_s: float) -> tuple[int, float, float]:
    """(seconds of the patient's BIS outside 40-60, min, max) in [start_s, end_s)."""
    bis = [float(r["bis_true"]) for r in rows if start_s <= float(r["t_s"]) < end_s]
    return sum(1 for b in bis if not 40.0 <= b <= 60.0), min(bis), max(bis)


def restart_outcome(folder: Path, kill_t_s: float = KILL_T_S,
                    restart_t_s: float = KILL_T_S + RESTART_AFTER_S) -> RestartOutcome:
    rows = trend_rows(folder)
    before = [float(r["rate_mg_min"]) for r in rows if float(r["t_s"]) == kill_t_s - 1]
    starts = 0
    first = taken = log_t = None
    pump_rate = float("nan")
    alarms = []
    with open(folder / "controller.jsonl", encoding="utf-8") as f:
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:
                continue        # a line cut by the kill
            if r["kind"] == "controller_start":
                starts += 1
                if starts == 2:
                    log_t = r["t_s"]
            if starts < 2:
                continue
            if r["kind"] == "state":
                taken = r["taken"]
            elif r["kind"] == "start":
                pump_rate = r["pump_rate_mg_min"] if r["pump_infusing"] else 0.0
            elif r["kind"] == "command" and first is None and r.get("ok", True):
                first = r["rate_mg_min"]
            elif r["kind"] == "alarm" and r["state"] == "raised":
                alarms.append(f"{r['priority']} {r['name']}")
    outside, low, high = outside_band_s(rows, restart_t_s, restart_t_s + WINDOW_S)
    return RestartOutcome(before[0] if before else float("nan"), pump_rate, first, taken, log_t, low, high,
                          outside, tuple(alarms))


def study_scenarios(quick: bool = False) -> list[tuple[Scenario, Scenario | None]]:
    """(the session, its session without the kill or None)."""
    out = []
    faces, algorithms, patients = (("can", "serial"), ("amcnfc", "pid"), (13, 9))
    for face in faces:
        for algorithm in algorithms:
            for patient in patients if not quick else (13,):
                for state in ("kept", "deleted"):
                    out.append((restart_scenario(face, algorithm, patient, state), None))
                out.append((restart_scenario(face, algorithm, patient, "kept", disturbance="realistic"),
                            restart_scenario(face, algorithm, patient, disturbance="realistic", kill=False)))
            for state in ("kept", "deleted"):
                out.append((restart_scenario(face, algorithm, 13, state, on_host_loss="stop"), None))
    return out


def report(study_dir: Path, pairs: list[tuple[Scenario, Scenario | None]]) -> str:
    lines = ["# Controller restarts", "",
             f"Killed (SIGKILL) at {KILL_T_S:g} s, restarted {RESTART_AFTER_S:g} s later; window: the "
             f"{WINDOW_S / 60:g} minutes after the restart; BIS is the patient's (bis_true). "
             "`python -m tools.restart_study` (tools/restart_study.py).", "",
             "| session | state taken | rate before kill | pump at start | first command | first / before | "
             "log starts at | BIS min | BIS max | s outside 40-60 | without kill | new process's alarms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scenario, twin in pairs:
        folder = study_dir / "sessions" / scenario.name
        try:
            o = restart_outcome(folder)
        except (OSError, ValueError, KeyError, IndexError) as error:
            lines.append(f"| {scenario.name} | record unreadable: {error} |" + " |" * 10)
            continue
        base = ""
        if twin is not None:
            try:
                base = str(outside_band_s(trend_rows(study_dir / "sessions" / twin.name),
                                          KILL_T_S + RESTART_AFTER_S,
                                          KILL_T_S + RESTART_AFTER_S + WINDOW_S)[0])
            except (OSError, ValueError, KeyError) as error:
                base = f"unreadable: {error}"
        ratio = ("" if o.first_rate_mg_min is None or not o.rate_before_kill_mg_min
                 else f"{o.first_rate_mg_min / o.rate_before_kill_mg_min:.3f}")
        lines.append(f"| {scenario.name} | {o.state_taken} | {o.rate_before_kill_mg_min:.2f} | "
                     f"{o.pump_rate_at_start_mg_min:.2f} | "
                     f"{'none' if o.first_rate_mg_min is None else f'{o.first_rate_mg_min:.2f}'} | {ratio} | "
                     f"{o.restart_log_t_s} | {o.bis_min:.1f} | {o.bis_max:.1f} | {o.outside_s} | {base} | "
                     f"{', '.join(o.alarms) or 'none'} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from tools.study import run_study
    parser = argparse.ArgumentParser(prog="python -m tools.restart_study", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/restart-study", help="study folder (default runs/restart-study)")
    parser.add_argument("--jobs", type=int, default=2, help="sessions at once (default 2)")
    parser.add_argument("--quick", action="store_true", help="patient 13 only")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    pairs = study_scenarios(args.quick)
    scenarios = [s for pair in pairs for s in pair if s is not None]
    out = Path(args.out)
    run_study(scenarios, out, jobs=args.jobs, study="restart", quick=args.quick, session_plots=False)
    text = report(out, pairs)
    (out / "report.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
