"""The paper's study through the bus: every patient x phase x noise x controller.

    scenarios = paper_study_scenarios(quick=False)   # 13 x 2 x 2 x 3 = 156 sessions
    result = run_study(scenarios, "studies/paper-x", jobs=2)
    result.report                                    # studies/paper-x/report.md

The study folder:
  study.json           what ran, where and how long: start/end time, jobs,
                       machine, runner, per-session status and wall time
                       (rewritten after every session, so an interrupted study
                       still says how far it got)
  sessions/NAME/       one session record each (tools/session.py)
  report.md, figures/  built from the records by tools/report.py

Choices, stated once:
- Names: PHASE-NOISE-ALGORITHM-pNN, NOISE "noise" or "clean", e.g.
  `induction-noise-amcnfc-p09`, `maintenance-clean-pid-p13`.
- Seeds are derived from STUDY_SEED (tools.scenario.derive_seed) by patient
  only: a patient's noise realisation is the same for the three controllers
  and both phases, and AMCNFC's random initial alpha is the same in all of
  that patient's sessions, so the controllers are compared on equal terms and
  the same study gives the same records.
- Induction: 900 s from awake, no stimulation.
- Maintenance: the same controller inducts during a 900 s unscored lead-in,
  then 3600 s are scored with the Struys 2004 profile from the start of the
  window. The profile lasts 56.5 min (3390 s); 3600 s scores all of it,
  including the last withdrawal of stimulation (H at 56.5 min: BIS rises and
  the controller has to cut the drug), plus 3.5 min of the response to it.
  A shorter window would leave out H; a longer one would add only quiet
  steady state, which dilutes the medians (MDPE, MDAPE, WOBBLE).
- The algorithm settings are written out in full in each scenario (the
  defaults of controller/ at the time of the study), so the record says what
  ran even if the defaults change later.
- The pump: CAN face, 50 ml syringes of 1 % propofol, a nurse swaps a full
  one in below 5 ml (a 75 min session needs more than one syringe).
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from tools.scenario import (AlgorithmSpec, BisSpec, ClockSpec, NoiseSpec, PatientSpec, PumpSpec,
                            Scenario, derive_seed, scenario_to_toml)

STUDY_SEED = 2021                  # the master seed of the paper study (the paper's year)
TABLE_PATIENTS = tuple(range(1, 14))  # 1 to 12 and the nominal 13
QUICK_PATIENTS = (9, 13)           # the most sensitive one and the nominal one
PHASES = ("induction", "maintenance")
NOISE_SETTINGS = (False, True)
ALGORITHMS = ("amcnfc", "pid", "event-pid")

INDUCTION_S = 900.0
LEAD_IN_S = 900.0
MAINTENANCE_S = 3600.0             # the Struys profile's 56.5 min and 3.5 min after it
# --quick: short windows, to test the plumbing end to end in well under a
# minute with 2 jobs (a bus session costs about 2.5 s to start and stop and
# 2.5 ms a tick here). The maintenance window ends before the profile's first
# stimulus (9.9 min): its numbers are not the study's.
QUICK_INDUCTION_S = 120.0
QUICK_LEAD_IN_S = 120.0
QUICK_MAINTENANCE_S = 180.0
SWAP_BELOW_ML = 5.0


def session_name(phase: str, noise: bool, algorithm: str, patient: int) -> str:
    return f"{phase}-{'noise' if noise else 'clean'}-{algorithm}-p{patient:02d}"


def default_settings(algorithm: str) -> tuple[tuple[str, object], ...]:
    """The algorithm's settings dataclass defaults, those a scenario can hold (no None)."""
    from controller.algorithms import ALGORITHMS as REGISTRY
    settings = REGISTRY[algorithm][1]()
    return tuple((f.name, getattr(settings, f.name)) for f in dataclasses.fields(settings)
                 if getattr(settings, f.name) is not None)


def paper_scenario(phase: str, noise: bool, algorithm: str, patient: int,
                   quick: bool = False) -> Scenario:
    """One session of the study (see the module's docstring for the choices)."""
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {', '.join(PHASES)}, got {phase!r}")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    if patient not in TABLE_PATIENTS:
        raise ValueError(f"patient must be a table patient 1 to 13, got {patient!r}")
    label = f"p{patient:02d}"
    if phase == "induction":
        induction_s = QUICK_INDUCTION_S if quick else INDUCTION_S
        maintenance_s, disturbance = 0.0, "none"
    else:
        induction_s = QUICK_LEAD_IN_S if quick else LEAD_IN_S
        maintenance_s = QUICK_MAINTENANCE_S if quick else MAINTENANCE_S
        disturbance = "realistic"
    what = "induction" if phase == "induction" else "maintenance (Struys 2004 profile)"
    return Scenario(
        name=session_name(phase, noise, algorithm, patient),
        description=(f"Paper study{' (quick)' if quick else ''}: {what} of table patient {patient}, "
                     f"BIS noise {'on' if noise else 'off'}, {algorithm}"),
        seed=STUDY_SEED, target_bis=50.0, phase=phase, induction_s=induction_s,
        maintenance_s=maintenance_s, disturbance=disturbance,
        events_seed=derive_seed(STUDY_SEED, "events"),
        patient=PatientSpec(table=patient),
        noise=NoiseSpec(enabled=noise, seed=derive_seed(STUDY_SEED, f"noise/{label}")),
        algorithm=AlgorithmSpec(name=algorithm, seed=derive_seed(STUDY_SEED, f"algorithm/{label}"),
                                settings=default_settings(algorithm)),
        pump=PumpSpec(face="can", swap_below_ml=SWAP_BELOW_ML),
        bis=BisSpec(mode="binary"),
        clock=ClockSpec(mode="lockstep"),
        source="tools/study.py")


def paper_study_scenarios(quick: bool = False) -> list[Scenario]:
    """Every combination, in report order: phase, noise, algorithm, patient.
    quick: patients 9 and 13 only, short windows (24 sessions)."""
    patients = QUICK_PATIENTS if quick else TABLE_PATIENTS
    return [paper_scenario(phase, noise, algorithm, patient, quick)
            for phase in PHASES for noise in NOISE_SETTINGS for algorithm in ALGORITHMS
            for patient in patients]


# --- running ---------------------------------------------------------------------

@dataclass
class StudyResult:
    out_dir: Path
    report: Path | None
    wall_s: float
    sessions: list[dict] = field(default_factory=list)  # study.json's entries

    @property
    def failed(self) -> list[dict]:
        return [s for s in self.sessions if s["status"] != "completed"]


def machine_description() -> dict:
    return {"node": platform.node(), "system": platform.platform(),
            "processor": _cpu_model() or platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def _now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def run_inprocess_session(scenario: Scenario, out_dir: Path, wall_limit_s: float | None = None,
                          plots: bool = True):
    """The same record layout as run_session, from tools.inprocess (no processes, no
    bus): scenario.toml, trend.csv, events.jsonl, metrics.json, session.png. For
    developing and checking the study's plumbing fast; the report names the runner."""
    from emulators.record import TrendWriter
    from tools.inprocess import run_inprocess
    from tools.session import SessionResult, _append_event, draw_plots, write_metrics

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("trend.csv", "events.jsonl", "metrics.json"):
        (out_dir / stale).unlink(missing_ok=True)
    (out_dir / "scenario.toml").write_text(scenario_to_toml(scenario))
    start = time.monotonic()
    status, problems = "completed", []
    writer = TrendWriter(out_dir / "trend.csv")
    try:
        for row in run_inprocess(scenario):
            writer.write(**row)
    except Exception as error:  # recorded, as a crashed process would be
        status, problems = "failed", [f"in-process run raised {type(error).__name__}: {error}"]
    finally:
        writer.close()
    wall_s = time.monotonic() - start
    _append_event(out_dir, "session_end", status=status, wall_s=round(wall_s, 3), problems=problems,
                  runner="inprocess")
    result = SessionResult(out_dir, status, wall_s, problems=problems)
    result.metrics = write_metrics(scenario, out_dir)
    if plots:
        draw_plots(scenario, out_dir)
    return result


RUNNERS = ("bus", "inprocess")


def _runner(name: str) -> Callable:
    if name == "bus":
        from tools.session import run_session
        return run_session
    if name == "inprocess":
        return run_inprocess_session
    raise ValueError(f"runner must be one of {', '.join(RUNNERS)}, got {name!r}")


def run_study(scenarios: list[Scenario], out_dir: str | Path, jobs: int | None = None,
              progress: bool = True, runner: str = "bus", session_plots: bool = True,
              study: str = "paper", quick: bool = False, stream=None) -> StudyResult:
    """Run the sessions in parallel (`jobs` worker threads, each driving one
    run_session into out_dir/sessions/NAME), then build the report.

    A session that fails (or raises) is recorded as such in study.json and the
    report; it is never dropped. Ctrl-C: the sessions not started are recorded
    as "not run", the running ones finish, and the report is built from what
    is there; then KeyboardInterrupt is raised again."""
    out_dir = Path(out_dir)
    jobs = jobs or os.cpu_count() or 1
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise ValueError("scenario names must be unique: each names its session folder")
    run_one = _runner(runner)
    stream = stream if stream is not None else sys.stderr
    (out_dir / "sessions").mkdir(parents=True, exist_ok=True)

    entries = {s.name: {"name": s.name, "status": "pending", "wall_s": None,
                        "simulated_s": s.duration_s, "problems": []} for s in scenarios}
    info = {"study": study, "quick": quick, "runner": runner, "jobs": jobs,
            "start": _now_iso(), "end": None, "wall_s": None, "machine": machine_description(),
            "sessions": [entries[n] for n in names]}
    lock = threading.Lock()

    def save():
        # Under the lock: two workers finishing at once must not share the temporary file.
        with lock:
            tmp = out_dir / "study.json.tmp"
            tmp.write_text(json.dumps(info, indent=1) + "\n")
            tmp.replace(out_dir / "study.json")

    def one(scenario: Scenario):
        with lock:
            entries[scenario.name]["status"] = "running"
        try:
            result = run_one(scenario, out_dir / "sessions" / scenario.name, plots=session_plots)
            status, wall_s, problems = result.status, result.wall_s, list(result.problems)
        except Exception as error:  # a broken session must not stop the study
            status, wall_s = "failed", None
            problems = [f"the session raised {type(error).__name__}: {error}"]
        with lock:
            entries[scenario.name].update(status=status, wall_s=None if wall_s is None else round(wall_s, 3),
                                          problems=problems)
        save()
        return scenario

    save()
    bar = Progress(len(scenarios), sum(s.duration_s for s in scenarios), stream, enabled=progress)
    bar.start(f"study {study}: {len(scenarios)} sessions, {jobs} jobs, runner {runner}, in {out_dir}")
    start = time.monotonic()
    interrupted = False
    # Longest first, so the last sessions running are short ones (a shorter tail).
    order = sorted(scenarios, key=lambda s: -s.duration_s)
    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="study")
    try:
        pending = {pool.submit(one, s) for s in order}
        while pending:
            finished, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in finished:
                scenario = future.result()
                bar.done(scenario, entries[scenario.name]["status"])
            bar.tick()
    except KeyboardInterrupt:
        interrupted = True
        stream.write("\nstudy: interrupted; waiting for the running sessions to end\n")
        pool.shutdown(wait=True, cancel_futures=True)
        with lock:
            for entry in entries.values():
                if entry["status"] == "pending":
                    entry.update(status="not run", problems=["the study was interrupted before it started"])
    finally:
        pool.shutdown(wait=True)
    wall_s = time.monotonic() - start
    bar.finish()
    with lock:
        info.update(end=_now_iso(), wall_s=round(wall_s, 3), interrupted=interrupted)
    save()

    from tools.report import build_report
    report = build_report(out_dir)
    result = StudyResult(out_dir, report, wall_s, [dict(e) for e in info["sessions"]])
    if interrupted:
        raise KeyboardInterrupt
    return result


class Progress:
    """One updating line on a terminal (done/total, failures, elapsed, ETA); on a
    file or pipe, one plain line per finished session. ETA is weighted by
    simulated time, since a maintenance session is five times an induction."""

    WIDTH = 24

    def __init__(self, total: int, total_sim_s: float, stream, enabled: bool = True):
        self.total, self.total_sim_s = total, total_sim_s
        self.stream, self.enabled = stream, enabled
        self.tty = enabled and hasattr(stream, "isatty") and stream.isatty()
        self.count = self.failed = 0
        self.sim_done_s = 0.0
        self.t0 = time.monotonic()
        self._last_len = 0

    def start(self, header: str) -> None:
        self.t0 = time.monotonic()
        if self.enabled:
            self.stream.write(header + "\n")
            self.stream.flush()
        self.tick()

    def done(self, scenario: Scenario, status: str) -> None:
        self.count += 1
        self.sim_done_s += scenario.duration_s
        if status != "completed":
            self.failed += 1
        if self.enabled and not self.tty:
            self.stream.write(f"study: {self.line()}: {scenario.name} {status}\n")
            self.stream.flush()
        self.tick()

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        if self.sim_done_s > 0 and self.count < self.total:
            eta = _duration(elapsed * (self.total_sim_s - self.sim_done_s) / self.sim_done_s)
        else:
            eta = "-" if self.count < self.total else "0s"
        return (f"{self.count}/{self.total} done, {self.failed} failed, "
                f"elapsed {_duration(elapsed)}, ETA {eta}")

    def tick(self) -> None:
        if not self.tty:
            return
        filled = int(self.WIDTH * self.count / self.total) if self.total else self.WIDTH
        text = f"[{'#' * filled}{'.' * (self.WIDTH - filled)}] {self.line()}"
        self.stream.write("\r" + text + " " * max(0, self._last_len - len(text)))
        self.stream.flush()
        self._last_len = len(text)

    def finish(self) -> None:
        if self.tty:
            self.tick()
            self.stream.write("\n")
            self.stream.flush()


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{seconds:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"
