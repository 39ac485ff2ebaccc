"""The fault study (issue 7): every fault scenario against every controller on a
set of patients, each a lockstep session through the bus; then report.md, built
from the records alone, with the outcome written down for each fault checked.

    scenarios = fault_study_scenarios(quick=False)     # files x controllers x patients
    result = run_fault_study(scenarios, "studies/faults-x", jobs=2)
    result.report                                      # studies/faults-x/report.md
    build_fault_report("studies/faults-x")             # the same report.md, from the records

The fault scenarios are tools/scenarios/faults/*.toml, one fault each, with its
`[events.expect]` and comments on why that is the outcome to expect. They are
not built-ins (`hil scenarios` does not list them); run one alone with
`hil session tools/scenarios/faults/NAME.toml`.

Choices, stated once:
- A file's [patient] and [algorithm] are those of a single run; the study
  replaces them: each file runs with every controller of CONTROLLERS (its
  settings written out in full, the defaults of controller/) on every patient
  of PATIENTS. The algorithm seed is derived from FAULT_STUDY_SEED and the
  patient (tools.scenario.derive_seed), so the three controllers meet the
  same fault on the same patient, and the same study gives the same records.
- BIS-loss faults run on both pump faces (issue 12): a file whose every
  event is a BIS-loss fault (BIS_LOSS_KINDS: bis_unplugged, sensor_off,
  lead_off, bis_monitor_killed; and serial_loss on port "bis" at rate 1.0,
  the BIS line dead) runs on the CAN pump and on the Asena serial pump,
  whatever face the file names; everything else of the file (events,
  expectations, seeds) is the same on both, so the two runs differ only in
  the pump's face. Other faults run on the file's face only.
- Session names: FAULT-ALGORITHM-pNN on the file's own face (FAULT is the
  file's name), e.g. `occlusion-pid-p09`; FAULT-FACE-ALGORITHM-pNN for the
  twin on the other face (FACE `can` or `serial`), e.g.
  `bis-unplugged-serial-amcnfc-p13` for bis-unplugged.toml (a CAN file) on
  the Asena pump. In the report the twin is a fault of its own
  (`## bis-unplugged-serial`), and the section "BIS loss on both pump faces"
  sets each twin beside its file's run: the first `hold_started` and
  `fallback_started` of the controller (controller.jsonl, rig's clock) on
  each face, their differences (serial - CAN) and whether they agree within
  one tick (TICK_S, 1 s; an event absent on both faces agrees, absent on one
  does not). A twin's name that is also a file's is refused (ScenarioError).
- --quick: QUICK_FAULTS on patient 13 with the three controllers, for the
  tests (under a minute with 2 jobs); the expectations are the same files'.
  bis-unplugged is among them, so the quick study runs a BIS-loss fault on
  both faces (hold and fallback) too.
- The study is run by tools/study.py's run_study (parallel sessions, progress
  line, study.json); the report is this module's build_fault_report (it
  replaces the paper study's report.md that run_study writes).
- Exit status of `hil study faults`: 0 when every session ran and left its
  record, whatever the expectations say (a study reports; the tests,
  tests/test_fault_study.py, are what CI fails on); 1 if a session did not
  complete; with --strict, 1 also when an expectation failed.

How each observation is measured is tools/faults_check.py's (detection,
decisions, pump state, recovery, alarms, record complete); this module adds
BIS and rate during the fault and after it (FaultOutcome has neither):
  during: [t0, t1) for a fault with a duration, [t0, t0 + ONE_OFF_SPAN_S) for a
          one-off (syringe_empty, syringe_volume) or a controller_kill's t1;
  after:  [t1, t1 + AFTER_SPAN_S), cut at the session's end;
BIS is the patient's (bis_true: the measured one is missing while the sensor
is off), rate the pump's delivered rate (rate_mg_min).

The patient after the fault (issue: "the fault study judges the patient"):
- Baselines: for every distinct fault-free session of the study (a session's
  scenario without its [[events]], its name and description: the timeline,
  seeds, patient, controller and pump face), one baseline session, the same
  Scenario with events=() (baseline_scenarios). Several fault files share one
  timeline, so the quick study's 12 fault sessions need 6 baselines (3
  controllers x 2 pump faces). Named baseline-TIMELINE-FACE-ALGORITHM-pNN,
  TIMELINE a hash of what the session runs but for the controller, patient and
  face (e.g. `baseline-51a7fc49-can-amcnfc-p13`); the report counts
  them as no fault, and pairs a fault session with its baseline by the full
  key computed from both scenario.toml files, not by name.
- The window: [t0, t0 + PATIENT_WINDOW_S) from the fault's start t0 (600 s),
  cut at the session's end (the report says so: the fault files end 120 s
  after their fault). In it, from trend.csv, the patient's BIS (bis_true):
  seconds outside 40-60 (the band closed, as tools/metrics.py's), nadir and
  peak; the drug delivered in mg (rate_mg_min, zero-order hold: sum of rate x
  dt / 60, as the metrics' Q); and the same window of the baseline: its drug,
  the difference (with - without), its seconds outside 40-60.
- One figure per fault (figures/fault-FAULT.png, tools/plots.py
  plot_fault_comparison): the patient's BIS and the delivered rate with and
  without the fault, for the session of REPRESENTATIVE (AMCNFC on patient 13)
  when the study has it (else its first session), the fault shaded.
- Operator alarms (the controller's `alarm` records in controller.jsonl): per
  session (baselines too) by priority, and study-wide by name
  (tools/report.py operator_alarms_section).
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tools.faults_check import (WINDOW_AFTER_S, CheckResult, FaultOutcome, check_outcome, fault_outcomes,
                                rate_quantum_mg_min)
from tools.metrics import sampling_period_s
from tools.records import read_trend
from tools.scenario import (AlgorithmSpec, PatientSpec, Scenario, ScenarioError, derive_seed,
                            load_scenario, parse_scenario, scenario_to_toml)
from tools.study import default_settings, run_study

FAULTS_DIR = Path(__file__).parent / "scenarios" / "faults"
FAULT_STUDY_SEED = 7
CONTROLLERS = ("amcnfc", "pid", "event-pid")
CONTROLLER_LABELS = {"amcnfc": "AMCNFC", "pid": "PID", "event-pid": "event-PID"}
PATIENTS = (13, 9)                 # the nominal patient and the paper's most sensitive one
QUICK_FAULTS = ("bis-unplugged", "can-frame-loss", "occlusion")
QUICK_PATIENTS = (13,)
QUICK_AFTER_S = 120.0              # the quick study's sessions end this long after a fault begins
ONE_OFF_SPAN_S = 30.0
AFTER_SPAN_S = 60.0
FACES = ("can", "serial")
FACE_LABELS = {"can": "CAN", "serial": "serial"}
# faults that silence the BIS monitor (the pump is untouched), run on both pump faces;
# serial_loss on port "bis" counts at rate 1.0 (the line dead, bis_loss_event)
BIS_LOSS_KINDS = ("bis_unplugged", "sensor_off", "lead_off", "bis_monitor_killed", "bis_stale")
BIS_LOSS_EVENTS = ("hold_started", "fallback_started")   # the controller's, compared between faces
TICK_S = 1.0
BASELINE_PREFIX = "baseline-"      # a fault-free baseline session's name starts so
PATIENT_WINDOW_S = 600.0           # the patient is judged in [fault start, + this)
PATIENT_BAND = (40.0, 60.0)
REPRESENTATIVE = ("amcnfc", 13)    # the session each fault's figure shows, when the study has it
CHECK_ORDER = ("detected_by", "within_s", "decision", "pump_state", "alarms", "operator_alarms",
               "loss_rate_bounded", "recovered_within_s", "record_complete")
CHECK_LABELS = {"detected_by": "detected by", "within_s": "within", "decision": "decision",
                "pump_state": "pump", "alarms": "alarms", "operator_alarms": "operator alarms",
                "loss_rate_bounded": "no more drug", "recovered_within_s": "recovery",
                "record_complete": "record"}


# --- the sessions ---------------------------------------------------------------------

def fault_scenario_files(folder: str | Path | None = None) -> list[Path]:
    """The fault scenarios (*.toml) of a folder, by name (default tools/scenarios/faults)."""
    folder = Path(folder) if folder is not None else FAULTS_DIR
    return sorted(folder.glob("*.toml"))


def load_fault_scenario(path: str | Path) -> Scenario:
    """A fault scenario file: one event or more, each with its `[events.expect]`.
    ScenarioError names the file and what is wrong."""
    scenario = load_scenario(path)
    if not scenario.events:
        raise ScenarioError(f"{path}: a fault scenario needs at least one [[events]]")
    for i, event in enumerate(scenario.events):
        if event.expect is None:
            raise ScenarioError(f"{path}: events[{i}] ({event.kind}) has no [events.expect]: "
                                f"the fault study checks the outcome written down for each fault")
    return scenario


def bis_loss_event(event) -> bool:
    """A fault that silences the BIS monitor and nothing else (see the module docstring)."""
    if event.kind in BIS_LOSS_KINDS:
        return True
    return (event.kind == "serial_loss" and event.param("port") == "bis"
            and (event.param("rate") or 0.0) >= 1.0)


def bis_loss_scenario(scenario: Scenario) -> bool:
    """Every event of the scenario is a BIS-loss fault: it runs on both pump faces."""
    return bool(scenario.events) and all(bis_loss_event(e) for e in scenario.events)


def scenario_faces(scenario: Scenario) -> tuple[str, ...]:
    """The pump faces a fault scenario runs on: its own first, then the other for BIS loss."""
    own = scenario.pump.face
    if not bis_loss_scenario(scenario):
        return (own,)
    return (own,) + tuple(f for f in FACES if f != own)


def study_session(base: Scenario, fault: str, algorithm: str, patient: int,
                  face: str | None = None) -> Scenario:
    """One session: a fault scenario with the study's controller and patient, on the
    file's pump face, or on `face` (the twin: FAULT-FACE-ALGORITHM-pNN)."""
    twin = face is not None and face != base.pump.face
    label = f"{fault}-{face}" if twin else fault
    where = f", {FACE_LABELS[face]} pump" if twin else ""
    return replace(
        base, name=f"{label}-{algorithm}-p{patient:02d}",
        description=f"{base.description} ({CONTROLLER_LABELS[algorithm]}, patient {patient}{where})",
        pump=replace(base.pump, face=face) if twin else base.pump,
        patient=PatientSpec(table=patient),
        algorithm=AlgorithmSpec(name=algorithm,
                                seed=derive_seed(FAULT_STUDY_SEED, f"algorithm/p{patient:02d}"),
                                settings=default_settings(algorithm)),
        source=base.source)


def quick_timeline(scenario: Scenario) -> Scenario:
    """The quick study's session: the fault file's, ended QUICK_AFTER_S after its last fault
    begins (or WINDOW_AFTER_S after it ends, if later), not the 10 minutes the full study judges
    the patient over (the report says the window is shorter)."""
    ends = [max(e.t_s + QUICK_AFTER_S, (e.end_s or e.t_s) + WINDOW_AFTER_S) for e in scenario.events]
    end_s = math.ceil(max(ends)) if ends else scenario.duration_s
    maintenance_s = end_s - scenario.induction_s
    if scenario.phase == "induction" or not 0 < maintenance_s < scenario.maintenance_s:
        return scenario
    return replace(scenario, maintenance_s=maintenance_s)


def fault_study_scenarios(quick: bool = False, folder: str | Path | None = None,
                          controllers=CONTROLLERS, patients=None) -> list[Scenario]:
    """Every fault scenario x face x controller x patient, in report order (fault, face:
    the file's first, controller, patient); a BIS-loss fault on both pump faces, any
    other on the file's. quick: QUICK_FAULTS on QUICK_PATIENTS (those of the folder's
    files; all its files when it holds none of them)."""
    files = fault_scenario_files(folder)
    if not files:
        raise ScenarioError(f"{folder or FAULTS_DIR}: no fault scenarios (*.toml)")
    if quick:
        chosen = [p for p in files if p.stem in QUICK_FAULTS]
        files = chosen or files
    patients = patients if patients is not None else (QUICK_PATIENTS if quick else PATIENTS)
    out = []
    stems = {p.stem for p in files}
    for path in files:
        if path.stem.startswith(BASELINE_PREFIX):
            raise ScenarioError(f"{path}: a fault scenario's name may not start with "
                                f"{BASELINE_PREFIX!r}, the study's fault-free baselines' prefix")
        base = load_fault_scenario(path)
        if quick:
            base = quick_timeline(base)
        for face in scenario_faces(base):
            if face != base.pump.face and f"{path.stem}-{face}" in stems:
                raise ScenarioError(f"{path}: a BIS-loss fault also runs on the {face} pump face as "
                                    f"{path.stem}-{face}, which is also the name of "
                                    f"{path.stem}-{face}.toml: rename one of them")
            for algorithm in controllers:
                for patient in patients:
                    out.append(study_session(base, path.stem, algorithm, patient, face))
    return out


def _neutral(scenario: Scenario, keep_run: bool = True) -> Scenario:
    """The scenario without what does not change the run (name, description, events);
    keep_run=False also without the controller, patient and pump face."""
    out = replace(scenario, name="baseline", description="", events=())
    if not keep_run:
        out = replace(out, algorithm=AlgorithmSpec(), patient=PatientSpec(table=13),
                      pump=replace(out.pump, face="can"))
    return out


def _digest(scenario: Scenario) -> str:
    # through the writer and the parser once, so an in-memory scenario and the one read
    # back from a session's scenario.toml give the same text
    text = scenario_to_toml(parse_scenario(scenario_to_toml(scenario)))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def baseline_key(scenario: Scenario) -> str:
    """What a fault-free run of the scenario is: equal keys, the same baseline session."""
    return _digest(_neutral(scenario))


def is_baseline(scenario_or_name) -> bool:
    """A baseline session (by its name, or a Scenario: named so and without events)."""
    if isinstance(scenario_or_name, Scenario):
        return scenario_or_name.name.startswith(BASELINE_PREFIX) and not scenario_or_name.events
    return str(scenario_or_name).startswith(BASELINE_PREFIX)


def baseline_session(scenario: Scenario, faults=()) -> Scenario:
    """The fault-free baseline of a fault session: the same Scenario, events=(), named
    baseline-TIMELINE-FACE-ALGORITHM-pNN."""
    timeline = _digest(_neutral(scenario, keep_run=False))[:8]
    algorithm, patient = scenario.algorithm.name, scenario.patient.table
    who = f"-p{patient:02d}" if patient is not None else ""
    of = f" of {', '.join(faults)}" if faults else ""
    return replace(
        scenario, name=f"{BASELINE_PREFIX}{timeline}-{scenario.pump.face}-{algorithm}{who}",
        description=(f"Fault-free baseline{of}: the same timeline and seeds without the fault "
                     f"({CONTROLLER_LABELS.get(algorithm, algorithm)}, patient "
                     f"{'-' if patient is None else patient}, {FACE_LABELS.get(scenario.pump.face, scenario.pump.face)} pump)"),
        events=())


def baseline_scenarios(scenarios: list[Scenario]) -> list[Scenario]:
    """One baseline per distinct baseline_key of the fault sessions, in their order."""
    groups: dict[str, list[Scenario]] = {}
    for scenario in scenarios:
        if scenario.events and not is_baseline(scenario):
            groups.setdefault(baseline_key(scenario), []).append(scenario)
    out, names = [], set()
    for key, group in groups.items():
        faults = list(dict.fromkeys(_split_name(s.name, s)[0] for s in group))
        baseline = baseline_session(group[0], faults)
        if baseline.name in names:    # the same timeline, controller, patient and face, but
            baseline = replace(baseline, name=f"{baseline.name}-{key[:8]}")  # not the same run
        names.add(baseline.name)
        out.append(baseline)
    return out


@dataclass
class FaultStudyResult:
    out_dir: Path
    report: Path
    wall_s: float
    sessions: list[dict]           # study.json's entries
    summary: "Summary"

    @property
    def failed_sessions(self) -> list[dict]:
        return [s for s in self.sessions if s["status"] != "completed"]


def run_fault_study(scenarios: list[Scenario], out_dir: str | Path, jobs: int | None = None,
                    progress: bool = True, quick: bool = False, stream=None,
                    baselines: bool = True) -> FaultStudyResult:
    """Run the sessions, and (baselines) their fault-free baselines, with tools/study.py's
    runner (parallel, progress, study.json), then write report.md from the records.
    Ctrl-C: the report of what ran, then KeyboardInterrupt again (run_study records the
    sessions not run)."""
    out_dir = Path(out_dir)
    if baselines:
        scenarios = list(scenarios) + baseline_scenarios(scenarios)
    try:
        result = run_study(scenarios, out_dir, jobs=jobs, progress=progress, runner="bus",
                           session_plots=False, study="faults", quick=quick, stream=stream)
    finally:
        # run_study wrote the paper study's report and figures: this study's report replaces them.
        shutil.rmtree(out_dir / "figures", ignore_errors=True)
        info, rows = load_fault_study(out_dir)
        report = write_fault_report(out_dir, info, rows)
    return FaultStudyResult(out_dir, report, result.wall_s, result.sessions, summarize_study(rows))


# --- reading a study's records --------------------------------------------------------

@dataclass
class Window:
    start_s: float
    end_s: float
    bis_min: float | None = None
    bis_max: float | None = None
    rate_mean_mg_min: float | None = None
    rate_min_mg_min: float | None = None
    rate_max_mg_min: float | None = None


@dataclass
class WindowNumbers:
    """The patient in one window of one session's trend (None: no sample in it)."""

    covered_s: float = 0.0             # seconds of trend rows in the window
    outside_s: float | None = None     # patient's BIS outside PATIENT_BAND (closed)
    bis_nadir: float | None = None
    bis_peak: float | None = None
    drug_mg: float | None = None       # delivered: sum of rate_mg_min x dt / 60


def window_numbers(trend: dict, start_s: float, end_s: float) -> WindowNumbers:
    """The patient's BIS (bis_true) and the drug delivered (rate_mg_min) in [start_s, end_s);
    each row stands for dt s (the record's median step), as in tools/metrics.py."""
    t = trend.get("t_s")
    if t is None or not len(t) or end_s <= start_s:
        return WindowNumbers()
    t = np.asarray(t, dtype=float)
    dt = sampling_period_s(t)
    rows = (t >= start_s) & (t < end_s)
    out = WindowNumbers(covered_s=float(rows.sum() * dt))
    bis = trend.get("bis_true")
    if bis is not None:
        values = np.asarray(bis, dtype=float)[rows]
        values = values[np.isfinite(values)]
        if values.size:
            low, high = PATIENT_BAND
            out.outside_s = float(np.count_nonzero((values < low) | (values > high)) * dt)
            out.bis_nadir, out.bis_peak = float(values.min()), float(values.max())
    rate = trend.get("rate_mg_min")
    if rate is not None:
        values = np.asarray(rate, dtype=float)[rows]
        values = values[np.isfinite(values)]
        if values.size:
            out.drug_mg = float(values.sum() * dt / 60.0)
    return out


@dataclass
class PatientWindow:
    """[start_s, end_s): PATIENT_WINDOW_S from the fault's start, cut at the session's end."""

    start_s: float
    end_s: float
    fault: WindowNumbers
    baseline_session: str | None = None     # None: the study has no baseline for this session
    baseline_status: str | None = None
    baseline: WindowNumbers | None = None

    @property
    def clipped(self) -> bool:
        return self.end_s - self.start_s < PATIENT_WINDOW_S - 1e-9

    @property
    def drug_difference_mg(self) -> float | None:
        if self.baseline is None or self.baseline.drug_mg is None or self.fault.drug_mg is None:
            return None
        return self.fault.drug_mg - self.baseline.drug_mg


@dataclass
class Baseline:
    """A baseline session's record, as the report reads it."""

    session: str
    status: str
    trend: dict
    problems: list[str]


@dataclass
class FaultRow:
    """One fault of one session: what happened and what was checked."""

    session: str
    fault: str                     # the scenario file's name (FAULT of FAULT-ALGORITHM-pNN)
    algorithm: str
    patient: int | None
    status: str                    # the session's: completed, failed, ...
    event_index: int
    event_kind: str
    outcome: FaultOutcome | None
    during: Window | None
    after: Window | None
    checks: list[CheckResult]
    problems: list[str]
    face: str | None = None        # the pump's face in the session's scenario.toml (can, serial)
    twin_of: str | None = None     # a BIS-loss fault on the other face: the file's name (FAULT)
    # a BIS-loss fault: the controller's first hold_started / fallback_started in the fault's
    # window (rig's clock, s; None: not in the record); None for other faults
    bis_events: dict | None = None
    # the patient in the PATIENT_WINDOW_S after the fault's start, with and without the fault
    patient_window: "PatientWindow | None" = None

    @property
    def passed(self) -> int:
        return sum(c.passed for c in self.checks)

    @property
    def failed(self) -> list[CheckResult]:
        return [c for c in self.checks if not c.passed]


def _session_status(folder: Path, entry: dict | None) -> tuple[str, list[str]]:
    if entry is not None:
        return str(entry.get("status", "unknown")), [str(p) for p in entry.get("problems", [])]
    end = None
    try:
        for line in (folder / "events.jsonl").read_text().splitlines():
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if record.get("kind") == "session_end":
                end = record
    except OSError:
        pass
    if end is None:
        return "unknown", ["no session_end in events.jsonl"]
    return str(end.get("status", "unknown")), [str(p) for p in end.get("problems", [])]


_TWIN_SUFFIX = re.compile(r", (" + "|".join(FACE_LABELS.values()) + r") pump\)$")


def _twin_of(fault: str, scenario: Scenario) -> str | None:
    """The fault file a twin session ran (study_session's name and description say so)."""
    face = scenario.pump.face
    if _TWIN_SUFFIX.search(scenario.description) and fault.endswith(f"-{face}"):
        return fault[:-len(face) - 1]
    return None


def _controller_event_times(folder: Path) -> list[tuple[float, str]]:
    """(t_s, event) of every supervisor change in controller.jsonl, in the log's order."""
    out = []
    try:
        text = (folder / "controller.jsonl").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        if '"event"' not in line:
            continue
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if (isinstance(record, dict) and record.get("kind") == "event"
                and isinstance(record.get("t_s"), (int, float))):
            out.append((float(record["t_s"]), str(record.get("event"))))
    return out


def first_bis_loss_events(changes: list[tuple[float, str]], start_s: float,
                          end_s: float = math.inf) -> dict[str, float | None]:
    """The first hold_started and fallback_started in [start_s, end_s) (None: none)."""
    first: dict[str, float | None] = {name: None for name in BIS_LOSS_EVENTS}
    for t_s, event in changes:
        if event in first and first[event] is None and start_s <= t_s < end_s:
            first[event] = t_s
    return first


def _split_name(name: str, scenario: Scenario | None) -> tuple[str, str, int | None]:
    if scenario is not None:
        algorithm = scenario.algorithm.name
        patient = scenario.patient.table
        suffix = f"-{algorithm}-p{patient:02d}" if patient is not None else f"-{algorithm}"
        fault = name[:-len(suffix)] if name.endswith(suffix) else name
        return fault, algorithm, patient
    return name, "?", None


def _window(trend: dict, start_s: float, end_s: float) -> Window:
    w = Window(start_s, end_s)
    t = trend.get("t_s")
    if t is None or end_s <= start_s:
        return w
    mask = (t >= start_s) & (t < end_s)
    bis = trend.get("bis_true")
    rate = trend.get("rate_mg_min")
    if bis is not None:
        values = bis[mask]
        values = values[np.isfinite(values)]
        if values.size:
            w.bis_min, w.bis_max = float(values.min()), float(values.max())
    if rate is not None:
        values = rate[mask]
        values = values[np.isfinite(values)]
        if values.size:
            w.rate_mean_mg_min = float(values.mean())
            w.rate_min_mg_min, w.rate_max_mg_min = float(values.min()), float(values.max())
    return w


def _fault_span(scenario: Scenario, outcome: FaultOutcome) -> tuple[float, float]:
    event = scenario.events[outcome.index]
    t0 = outcome.started_t_s if outcome.started_t_s is not None else event.t_s
    t1 = outcome.ended_t_s
    if t1 is None:
        t1 = event.end_s if event.end_s is not None else t0
    if t1 <= t0:
        t1 = t0 + ONE_OFF_SPAN_S
    return t0, t1


def load_baselines(folders: dict[str, Path], entries: dict[str, dict]) -> dict[str, Baseline]:
    """The baseline sessions of a study, by baseline_key of their scenario.toml."""
    out = {}
    for name in sorted(set(folders) | set(entries)):
        if not is_baseline(name) or name not in folders:
            continue
        folder = folders[name]
        try:
            scenario = parse_scenario((folder / "scenario.toml").read_text(encoding="utf-8"),
                                      source=str(folder / "scenario.toml"))
        except (OSError, ScenarioError):
            continue
        if scenario.events:
            continue
        status, problems = _session_status(folder, entries.get(name))
        try:
            trend = read_trend(folder / "trend.csv")
        except (OSError, ValueError) as error:
            trend, problems = {}, problems + [f"trend.csv: {error}"]
        out[baseline_key(scenario)] = Baseline(name, status, trend, problems)
    return out


def patient_window(scenario: Scenario, trend: dict, start_s: float,
                   baselines: dict[str, Baseline] | None) -> PatientWindow:
    """The patient from a fault's start: PATIENT_WINDOW_S, cut at the session's end."""
    end_s = min(start_s + PATIENT_WINDOW_S, scenario.duration_s)
    window = PatientWindow(start_s, end_s, window_numbers(trend, start_s, end_s))
    baseline = (baselines or {}).get(baseline_key(scenario))
    if baseline is not None:
        window.baseline_session, window.baseline_status = baseline.session, baseline.status
        window.baseline = window_numbers(baseline.trend, start_s, end_s)
    return window


def load_session_rows(name: str, folder: Path | None, entry: dict | None,
                      baselines: dict[str, Baseline] | None = None) -> list[FaultRow]:
    """One FaultRow per fault event of a session's record (one row saying what is
    missing when the record cannot be read); `baselines` (load_baselines's) give each
    row the patient's window without the fault."""
    scenario, problems = None, []
    if folder is not None:
        try:
            scenario = parse_scenario((folder / "scenario.toml").read_text(encoding="utf-8"),
                                      source=str(folder / "scenario.toml"))
        except (OSError, ScenarioError) as error:
            problems.append(f"scenario.toml: {error}")
    status, session_problems = _session_status(folder, entry) if folder is not None else (
        str((entry or {}).get("status", "unknown")), ["no session folder"])
    problems = session_problems + problems
    fault, algorithm, patient = _split_name(name, scenario)
    if scenario is None or not scenario.events:
        return [FaultRow(name, fault, algorithm, patient, status, 0, "?", None, None, None, [],
                         problems or ["the scenario has no fault"])]
    outcomes = fault_outcomes(scenario, folder)
    try:
        trend = read_trend(folder / "trend.csv")
    except (OSError, ValueError):
        trend = {}      # the outcomes say the record is incomplete
    twin_of = _twin_of(fault, scenario)
    changes = (_controller_event_times(folder)
               if any(bis_loss_event(e) for e in scenario.events) else [])
    rows = []
    for outcome in outcomes:
        event = scenario.events[outcome.index]
        t0, t1 = _fault_span(scenario, outcome)
        during = _window(trend, t0, t1)
        after = _window(trend, t1, min(t1 + AFTER_SPAN_S, scenario.duration_s))
        checks = check_outcome(event, outcome, rate_quantum_mg_min(scenario)) if event.expect is not None else []
        bis_events = None
        if bis_loss_event(event):
            later = [e.t_s for e in scenario.events[outcome.index + 1:] if e.t_s > event.t_s]
            bis_events = first_bis_loss_events(changes, t0, min(later, default=math.inf))
        rows.append(FaultRow(name, fault, algorithm, patient, status, outcome.index, event.kind,
                             outcome, during, after, checks, list(problems), scenario.pump.face,
                             twin_of, bis_events, patient_window(scenario, trend, t0, baselines)))
    return rows


def load_fault_study(study_dir: str | Path) -> tuple[dict, list[FaultRow]]:
    """study.json (or {}) and the rows of every fault session (folders and study.json
    entries; not the baselines, which give each row its patient window), in report
    order: fault, controller (CONTROLLERS order), patient."""
    study_dir = Path(study_dir)
    info = {}
    try:
        info = json.loads((study_dir / "study.json").read_text())
    except FileNotFoundError:
        pass
    except (OSError, ValueError) as error:
        info = {"error": f"study.json unreadable: {error}"}
    entries = {e.get("name"): e for e in info.get("sessions", []) if isinstance(e, dict)}
    sessions = study_dir / "sessions"
    folders = {p.name: p for p in sessions.iterdir() if p.is_dir()} if sessions.is_dir() else {}
    baselines = load_baselines(folders, entries)
    rows = []
    for name in sorted(set(folders) | set(entries)):
        if is_baseline(name):
            continue
        rows += load_session_rows(name, folders.get(name), entries.get(name), baselines)
    order = {a: i for i, a in enumerate(CONTROLLERS)}
    patient_order = {p: i for i, p in enumerate(PATIENTS)}
    rows.sort(key=lambda r: (r.fault, order.get(r.algorithm, len(order)), r.algorithm,
                             patient_order.get(r.patient, len(patient_order)), r.patient or 0,
                             r.event_index))
    return info, rows


# --- the summary ----------------------------------------------------------------------

@dataclass
class Summary:
    sessions: int
    incomplete_sessions: list[str]
    checks: int
    passed: int
    failed: list[tuple[FaultRow, CheckResult]]

    @property
    def ok(self) -> bool:
        return not self.failed and not self.incomplete_sessions


def summarize_study(rows: list[FaultRow]) -> Summary:
    sessions = sorted({r.session for r in rows})
    incomplete = sorted({r.session for r in rows if r.status != "completed" or r.outcome is None})
    checks = [c for r in rows for c in r.checks]
    failed = [(r, c) for r in rows for c in r.failed]
    return Summary(len(sessions), incomplete, len(checks), len(checks) - len(failed), failed)


# --- the report -----------------------------------------------------------------------

def build_fault_report(study_dir: str | Path, draw: bool = True) -> Path:
    """Write study_dir/report.md (and, draw, figures/fault-*.png) from the records alone
    (sessions/*/scenario.toml, trend.csv, events.jsonl, controller.jsonl, and study.json);
    return its path. The same records give the same report, byte for byte."""
    study_dir = Path(study_dir)
    info, rows = load_fault_study(study_dir)
    return write_fault_report(study_dir, info, rows, draw=draw)


def _study_sessions(study_dir: Path, info: dict) -> list[str]:
    """Every session of the study: its folders and study.json's entries, by name."""
    names = {e.get("name") for e in info.get("sessions", []) if isinstance(e, dict) and e.get("name")}
    sessions = study_dir / "sessions"
    if sessions.is_dir():
        names |= {p.name for p in sessions.iterdir() if p.is_dir()}
    return sorted(names)


def representative_row(rows: list[FaultRow]) -> FaultRow | None:
    """The session a fault's figure shows: REPRESENTATIVE's if it has a baseline, else the
    first with one (first event only)."""
    candidates = [r for r in rows if r.event_index == 0 and r.patient_window is not None
                  and r.patient_window.baseline_session is not None and r.outcome is not None]
    for row in candidates:
        if (row.algorithm, row.patient) == REPRESENTATIVE:
            return row
    return candidates[0] if candidates else None


def draw_fault_figure(study_dir: Path, fault: str, rows: list[FaultRow]) -> str | None:
    """figures/fault-FAULT.png: the representative session with and without the fault;
    its path relative to study_dir (None: no session with a baseline to draw)."""
    from tools.plots import plot_fault_comparison
    row = representative_row(rows)
    if row is None:
        return None
    sessions = study_dir / "sessions"
    try:
        with_fault = read_trend(sessions / row.session / "trend.csv")
        without = read_trend(sessions / row.patient_window.baseline_session / "trend.csv")
    except (OSError, ValueError):
        return None
    spans = [(r.during.start_s, r.during.end_s) for r in rows
             if r.session == row.session and r.during is not None]
    w = row.patient_window
    relative = f"figures/fault-{fault}.png"
    plot_fault_comparison(with_fault, without, study_dir / relative, fault_spans=spans,
                          window=(w.start_s, w.end_s),
                          title=f"{fault}: {CONTROLLER_LABELS.get(row.algorithm, row.algorithm)}, patient "
                                f"{row.patient}, {FACE_LABELS.get(row.face, row.face)} pump: the patient's "
                                f"BIS with and without the fault")
    return relative


def write_fault_report(study_dir: Path, info: dict, rows: list[FaultRow], draw: bool = True) -> Path:
    """report.md (and, draw, the figures) from what load_fault_study read."""
    from tools.report import operator_alarms_section, session_alarms
    summary = summarize_study(rows)
    names = _study_sessions(study_dir, info)
    baselines = [n for n in names if is_baseline(n)]
    lines = ["# Fault study: each fault against each controller", "",
             "Each fault of tools/scenarios/faults/ (one file each, with the outcome expected of it "
             "and why) is injected into a lockstep session through the bus, once per controller and "
             "patient (a BIS-loss fault on both pump faces, CAN and Asena serial). Everything below is computed from the study's records alone by "
             "tools/fault_study.py (`build_fault_report`): each session's `scenario.toml` (the fault "
             "and its `[events.expect]`), `trend.csv`, `events.jsonl`, `controller.jsonl`, and "
             "`study.json`; how each observation is measured is tools/faults_check.py's.", ""]
    if info.get("quick"):
        lines += ["**Quick study** (`--quick`): a few faults on one patient, for the tests.", ""]
    lines += _summary_section(rows, summary, len(baselines))
    lines += bis_loss_section(rows)
    lines += _reading_section()
    by_fault: dict[str, list[FaultRow]] = {}
    for row in rows:
        by_fault.setdefault(row.fault, []).append(row)
    figures = study_dir / "figures"
    if draw and figures.is_dir():
        for stale in figures.glob("fault-*.png"):
            stale.unlink()
    for fault, fault_rows in by_fault.items():
        if draw:
            figure = draw_fault_figure(study_dir, fault, fault_rows)
        else:
            figure = f"figures/fault-{fault}.png" if (study_dir / f"figures/fault-{fault}.png").exists() else None
        lines += _fault_section(study_dir, fault, fault_rows, figure)
    ordered = list(dict.fromkeys(r.session for r in rows)) + baselines
    folders = study_dir / "sessions"
    lines += operator_alarms_section(
        [(n, session_alarms(folders / n if (folders / n).is_dir() else None), is_baseline(n))
         for n in ordered])
    lines += _run_section(info, len(baselines))
    out = study_dir / "report.md"
    out.write_text("\n".join(lines).rstrip("\n") + "\n", encoding="utf-8")
    return out


def _label(row: FaultRow) -> str:
    return f"{CONTROLLER_LABELS.get(row.algorithm, row.algorithm)} p{'-' if row.patient is None else row.patient}"


def _summary_section(rows: list[FaultRow], summary: Summary, baselines: int = 0) -> list[str]:
    faults = list(dict.fromkeys(r.fault for r in rows))
    files = list(dict.fromkeys(r.fault for r in rows if r.twin_of is None))
    twins = list(dict.fromkeys(r.fault for r in rows if r.twin_of is not None))
    controllers = [c for c in CONTROLLERS if any(r.algorithm == c for r in rows)]
    patients = sorted({r.patient for r in rows if r.patient is not None},
                      key=lambda p: (PATIENTS.index(p) if p in PATIENTS else len(PATIENTS), p))
    text = (f"{summary.sessions} sessions: {len(files)} faults x {len(controllers)} controllers "
            f"({', '.join(CONTROLLER_LABELS.get(c, c) for c in controllers)}) x patients "
            f"{', '.join(str(p) for p in patients) or '-'}"
            + (f", and {len(twins)} BIS-loss fault{'s' if len(twins) != 1 else ''} on the other pump "
               f"face too" if twins else "")
            + f". **{summary.passed} of {summary.checks} expectations passed, "
              f"{len(summary.failed)} failed.**"
            + (f" Beside them, {baselines} fault-free baseline session{'s' if baselines != 1 else ''} "
               f"(`{BASELINE_PREFIX}...`: the same timelines and seeds without the fault, one per "
               f"controller, patient, pump face and timeline), which are no fault and count in no "
               f"table but the patient's." if baselines else
               " No fault-free baselines: the patient tables have no \"without the fault\" numbers."))
    if summary.incomplete_sessions:
        text += (f" {len(summary.incomplete_sessions)} sessions did not complete: "
                 + ", ".join(summary.incomplete_sessions) + ".")
    lines = ["## Summary", "", text, "",
             "| fault | kind | sessions | expectations | passed | failed | failed in |",
             "|---|---|---|---|---|---|---|"]
    for fault in faults:
        fr = [r for r in rows if r.fault == fault]
        checks = [c for r in fr for c in r.checks]
        failed = [(r, c) for r in fr for c in r.failed]
        where: dict[str, list[str]] = {}
        for r, c in failed:
            where.setdefault(CHECK_LABELS.get(c.check, c.check), []).append(_label(r))
        kinds = ", ".join(dict.fromkeys(r.event_kind for r in fr))
        lines.append(f"| [{fault}](#{fault}) | {kinds} | {len({r.session for r in fr})} | {len(checks)} | "
                     f"{len(checks) - len(failed)} | {len(failed)} | "
                     + ("; ".join(f"{k}: {', '.join(v)}" for k, v in where.items()) or "-") + " |")
    lines += ["", "### Failed expectations", ""]
    if not summary.failed:
        lines += ["None.", ""]
    else:
        lines += [f"- {r.session}: {_fail_text(c)}" for r, c in summary.failed] + [""]
    if summary.incomplete_sessions:
        lines += ["### Sessions that did not complete", ""]
        seen = set()
        for r in rows:
            if r.session in summary.incomplete_sessions and r.session not in seen:
                seen.add(r.session)
                lines.append(f"- {r.session}: {r.status}" + (f" ({'; '.join(r.problems)})" if r.problems else ""))
        lines.append("")
    return lines


def _time(t_s: float | None) -> str:
    return "-" if t_s is None else f"{t_s:g}"


def _agreement(pair: dict[str, FaultRow]) -> tuple[bool, list[str], dict[str, float | None]]:
    """Whether the faces agree on every BIS-loss event, what differs, and serial - CAN."""
    differences: dict[str, float | None] = {}
    problems = []
    missing = [f for f in FACES if f not in pair or pair[f].bis_events is None
               or pair[f].status != "completed"]
    for face in missing:
        problems.append(f"no completed {FACE_LABELS[face]} run")
    for event in BIS_LOSS_EVENTS:
        times = {f: (pair[f].bis_events or {}).get(event) if f in pair else None for f in FACES}
        differences[event] = None
        name = event.removesuffix("_started")
        if missing:
            continue
        if times["can"] is not None and times["serial"] is not None:
            differences[event] = times["serial"] - times["can"]
            if abs(differences[event]) > TICK_S + 1e-9:
                problems.append(f"{name} {abs(differences[event]):g} s apart")
        elif (times["can"] is None) != (times["serial"] is None):
            only = "can" if times["can"] is not None else "serial"
            problems.append(f"{name} on {FACE_LABELS[only]} only")
    return not problems, problems, differences


def bis_loss_pairs(rows: list[FaultRow]) -> dict[tuple, dict[str, FaultRow]]:
    """The BIS-loss fault rows by (fault file, controller, patient, event), face -> row."""
    pairs: dict[tuple, dict[str, FaultRow]] = {}
    for row in rows:
        if row.bis_events is None or row.face is None:
            continue
        key = (row.twin_of or row.fault, row.algorithm, row.patient, row.event_index)
        pairs.setdefault(key, {})[row.face] = row
    return dict(sorted(pairs.items(), key=lambda kv: _pair_order(kv[0])))


def _pair_order(key: tuple) -> tuple:
    fault, algorithm, patient, index = key
    order = {a: i for i, a in enumerate(CONTROLLERS)}
    patient_order = {p: i for i, p in enumerate(PATIENTS)}
    return (fault, order.get(algorithm, len(order)), algorithm,
            patient_order.get(patient, len(patient_order)), patient or 0, index)


def bis_loss_section(rows: list[FaultRow]) -> list[str]:
    """BIS loss on both pump faces: for each BIS-loss fault x controller x patient, the
    controller's first hold_started and fallback_started on the CAN and on the serial
    pump, serial - CAN, and whether they agree within one tick. [] without BIS loss."""
    pairs = bis_loss_pairs(rows)
    if not pairs:
        return []
    verdicts = {key: _agreement(pair) for key, pair in pairs.items()}
    agree = sum(ok for ok, _, _ in verdicts.values())
    lines = ["## BIS loss on both pump faces", "",
             "Each BIS-loss fault (the BIS monitor silenced, the pump untouched) runs on the CAN pump "
             "and on the Asena serial pump, the same fault file otherwise (the twin on the other "
             "face is the session named FAULT-FACE-ALGORITHM-pNN). The controller's hold and "
             "fallback policy counts from the last valid BIS sample on the one simulation clock, so "
             "its first `hold_started` and `fallback_started` (controller.jsonl, rig's clock, s) "
             "should come at the same times on both faces. **Δ**: serial - CAN; the faces agree "
             f"when every Δ is within one tick ({TICK_S:g} s) and an event absent on one face is "
             "absent on the other (a fault shorter than fallback_after_s has no fallback).", "",
             f"**{agree} of {len(pairs)} agree within one tick ({TICK_S:g} s)"
             + (".**" if agree == len(pairs) else
                f"; {len(pairs) - agree} do not:** "
                + "; ".join(f"{fault} {CONTROLLER_LABELS.get(a, a)} p{'-' if p is None else p}"
                            for (fault, a, p, _), (ok, _, _) in verdicts.items() if not ok) + "."), "",
             "Hold and fallback:", ""]
    header = ["fault", "controller", "patient", "fault at s", "hold CAN s", "hold serial s", "Δ hold s",
              "fallback CAN s", "fallback serial s", "Δ fallback s", "within one tick"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    multi = {k[0] for k in pairs if k[3] != 0}
    for key, pair in pairs.items():
        fault, algorithm, patient, index = key
        ok, problems, differences = verdicts[key]
        times = {f: pair[f].bis_events if f in pair else None for f in FACES}
        first = pair.get("can") or pair.get("serial")
        start = first.outcome.started_t_s if first.outcome is not None else None
        cells = [fault + (f" (e{index})" if fault in multi else ""),
                 CONTROLLER_LABELS.get(algorithm, algorithm), "-" if patient is None else str(patient),
                 _time(start)]
        for event in BIS_LOSS_EVENTS:
            cells += [_time((times["can"] or {}).get(event)), _time((times["serial"] or {}).get(event)),
                      "-" if differences[event] is None else f"{differences[event]:+g}"]
        cells.append("yes" if ok else "**no**: " + "; ".join(problems))
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def _reading_section() -> list[str]:
    return ["## How to read the tables", "",
            "- **detected by**: who gave the first sign of the fault and what it was (the controller: "
            "a sample not fed, a supervisor change, a non-routine decision, a failed exchange; the "
            "pump: an alarm it raised), with the other detector's delay after it; **after s**: the "
            "first sign's delay from the fault's start.",
            "- **decisions**: the supervisor's non-routine decisions during the fault, in order "
            "(none: it fed the algorithm and rode through).",
            "- **BIS**: the patient's (the measured one is missing while the sensor is off), min–max; "
            "**rate**: delivered, mean (min–max) in mg/min. **during**: the fault's span (a one-off "
            f"fault: its first {ONE_OFF_SPAN_S:g} s); **after**: the {AFTER_SPAN_S:g} s after it.",
            "- **recovered s**: from the fault's end to the first tick at which the supervisor fed the "
            "algorithm and the pump delivered the rate decided (not: not within the session).",
            "- **alarms**: raised by the pump from the start of the fault to 30 s after its end "
            "(the controller's operator alarms are in \"Operator alarms\", at the end).",
            f"- **Patient** (the third table): the patient's BIS (`bis_true`, not the monitor's "
            f"`bis_measured`, which is missing while the sensor is off) in the {PATIENT_WINDOW_S:g} s "
            f"from the fault's start, [t0, t0 + {PATIENT_WINDOW_S:g} s), cut at the session's end "
            f"(**window s** gives the window; the section says when it is shorter): **outside "
            f"{PATIENT_BAND[0]:g}-{PATIENT_BAND[1]:g} s**, the seconds outside the band (closed: "
            f"{PATIENT_BAND[0]:g} and {PATIENT_BAND[1]:g} are inside), **nadir** and **peak**; "
            f"**drug**: propofol delivered in the window (the pump's delivered rate, each second's "
            f"rate x 1 s, in mg); **without the fault**: the same window of the fault-free baseline "
            f"session (the same timeline, seeds, controller, patient and pump face), and **Δ drug**: "
            f"with - without.",
            "- The second table checks each expectation written in the scenario: PASS, or FAIL with "
            "what was observed.", ""]


def _fail_text(c: CheckResult) -> str:
    text = (f"{c.check} expected {_value(c.expected)}, observed {_value(c.observed)}"
            + (f" ({c.detail})" if c.detail else ""))
    return f"e{c.index} {c.kind}: {text}"


def _value(value) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(str(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    return "none" if value is None else str(value)


def _num(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:g}"


def _span(low: float | None, high: float | None, fmt: str = ".0f") -> str:
    if low is None or high is None:
        return "-"
    return f"{low:{fmt}}–{high:{fmt}}"


def _rate(w: Window | None) -> str:
    if w is None or w.rate_mean_mg_min is None:
        return "-"
    return f"{w.rate_mean_mg_min:.1f} ({_span(w.rate_min_mg_min, w.rate_max_mg_min, '.1f')})"


def _bis(w: Window | None) -> str:
    return "-" if w is None else _span(w.bis_min, w.bis_max)


def expect_text(event) -> str:
    """The expectation of a scenario event, in words."""
    x = event.expect
    if x is None:
        return "nothing written down"
    parts = []
    if x.detected_by is not None:
        parts.append(f"detected by the {x.detected_by}"
                     + (f" within {x.within_s:g} s" if x.within_s is not None else ""))
    elif x.within_s is not None:
        parts.append(f"detected within {x.within_s:g} s")
    if x.decision is not None:
        parts.append("no decision but the routine ones" if x.decision == "none"
                     else f"supervisor decision `{x.decision}`")
    if x.pump_state is not None:
        parts.append(f"pump {x.pump_state}")
    if x.alarms is not None:
        parts.append("pump alarms: " + (", ".join(x.alarms) if x.alarms else "none"))
    if x.operator_alarms is not None:
        parts.append("operator alarms: " + (", ".join(x.operator_alarms) if x.operator_alarms else "none"))
    if x.loss_rate_bounded:
        parts.append("never more drug than in the minute before")
    if x.recovered_within_s is not None:
        parts.append(f"normal control within {x.recovered_within_s:g} s of the end")
    if x.record_complete is not None:
        parts.append("record complete" if x.record_complete else "record incomplete")
    return "; ".join(parts)


def _fault_text(event) -> str:
    params = ", ".join(f"{k} = {_value(v)}" for k, v in event.params)
    return f"`{event.kind}` at {event.t_s:g} s" + (f" ({params})" if params else "")


def _detected(outcome: FaultOutcome) -> tuple[str, str]:
    if outcome.first_detector is None:
        return "nobody", "-"
    delay, what = outcome.detections[outcome.first_detector]
    text = f"{outcome.first_detector}: {what}"
    for other, (other_delay, other_what) in outcome.detections.items():
        if other != outcome.first_detector:
            text += f"; {other} +{other_delay - delay:g} s: {other_what}"
    return text, f"{delay:g}"


def _observed_line(row: FaultRow) -> str:
    o = row.outcome
    if o is None:
        return (f"| {CONTROLLER_LABELS.get(row.algorithm, row.algorithm)} | {row.patient or '-'} | "
                f"session {row.status}: {'; '.join(row.problems) or 'no record'} |" + " |" * 9)
    detected, after = _detected(o)
    record = "complete" if o.record_complete else "incomplete: " + "; ".join(o.record_problems)
    if row.status != "completed":
        record = f"session {row.status}; {record}"
    cells = [CONTROLLER_LABELS.get(row.algorithm, row.algorithm), str(row.patient or "-"), detected, after,
             ", ".join(o.decisions) or "none", _bis(row.during), _bis(row.after), _rate(row.during),
             _rate(row.after), "not" if o.recovered_s is None else _num(o.recovered_s),
             ", ".join(o.alarms) or "none", record]
    return "| " + " | ".join(cells) + " |"


def _checked_line(row: FaultRow, checks: list[str]) -> str:
    cells = [CONTROLLER_LABELS.get(row.algorithm, row.algorithm), str(row.patient or "-")]
    for check in checks:
        found = [c for c in row.checks if c.check == check]
        if not found:
            cells.append("-" if row.outcome is None else "")
        elif all(c.passed for c in found):
            cells.append("PASS")
        else:
            bad = next(c for c in found if not c.passed)
            cells.append(f"**FAIL**: observed {_value(bad.observed)}" + (f" ({bad.detail})" if bad.detail else ""))
    return "| " + " | ".join(cells) + " |"


def _one(value: float | None, fmt: str = ".1f", signed: bool = False) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return format(value, ("+" if signed else "") + fmt)


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:g}"


def _patient_line(row: FaultRow) -> str:
    who = [CONTROLLER_LABELS.get(row.algorithm, row.algorithm), str(row.patient or "-")]
    w = row.patient_window
    if w is None:
        return "| " + " | ".join(who + ["-"] * 8) + " |"
    f, b = w.fault, w.baseline
    window = f"{w.start_s:g}–{w.end_s:g}"
    if f.covered_s < w.end_s - w.start_s - 1e-9:
        window += f" ({f.covered_s:g} s recorded)"
    if b is None:
        without = ["no baseline"] + ["-"] * 2
    else:
        without = [_one(b.drug_mg), _one(w.drug_difference_mg, signed=True), _seconds(b.outside_s)]
        if w.baseline_status != "completed":
            without[0] += f" (baseline {w.baseline_status})"
    cells = who + [window, _seconds(f.outside_s), _one(f.bis_nadir), _one(f.bis_peak), _one(f.drug_mg)]
    return "| " + " | ".join(cells + without) + " |"


PATIENT_HEADER = ["controller", "patient", "window s",
                  f"outside {PATIENT_BAND[0]:g}-{PATIENT_BAND[1]:g} s", "BIS nadir", "BIS peak",
                  "drug mg", "drug without the fault mg", "Δ drug mg",
                  f"outside {PATIENT_BAND[0]:g}-{PATIENT_BAND[1]:g} without the fault s"]


def _window_note(rows: list[FaultRow]) -> str:
    windows = [r.patient_window for r in rows if r.patient_window is not None]
    if not windows:
        return ""
    spans = sorted({(w.start_s, w.end_s) for w in windows})
    text = ("The patient's BIS (`bis_true`) and the drug in "
            + ", ".join(f"[{a:g} s, {b:g} s)" for a, b in spans) + ": ")
    if any(w.clipped for w in windows):
        shortest = min(w.end_s - w.start_s for w in windows)
        text += (f"**the session ends {shortest:g} s after the fault's start, so the window is "
                 f"{shortest:g} s of the {PATIENT_WINDOW_S:g} s**")
    else:
        text += f"the {PATIENT_WINDOW_S:g} s from the fault's start"
    bases = sorted({w.baseline_session for w in windows if w.baseline_session})
    missing = sum(1 for w in windows if w.baseline_session is None)
    if bases:
        text += "; without the fault: " + ", ".join(f"`{b}`" for b in bases)
    if missing:
        text += f"; {missing} session{'s' if missing != 1 else ''} without a baseline in the study"
    return text + "."


def _fault_section(study_dir: Path, fault: str, rows: list[FaultRow],
                   figure: str | None = None) -> list[str]:
    lines = [f"## {fault}", ""]
    first = next((r for r in rows if r.outcome is not None), None)
    scenario = None
    if first is not None:
        try:
            scenario = parse_scenario((study_dir / "sessions" / first.session / "scenario.toml")
                                      .read_text(encoding="utf-8"))
        except (OSError, ScenarioError):
            scenario = None
    if scenario is not None:
        what = re.sub(r" \([^()]*, patient \d+(, \w+ pump)?\)$", "",
                      scenario.description)  # study_session's suffix
        lines += [f"{what}. {scenario.pump.face.upper() if scenario.pump.face == 'can' else 'Asena'} "
                  f"pump, {scenario.bis.mode} BIS, lockstep; {scenario.induction_s:g} s lead-in, "
                  f"{scenario.duration_s:g} s in all.", ""]
        if first.twin_of is not None:
            lines += [f"The twin of [{first.twin_of}](#{first.twin_of}) on the "
                      f"{'Asena serial' if first.face == 'serial' else first.face.upper()} pump: a "
                      f"BIS-loss fault runs on both pump faces (see \"BIS loss on both pump faces\").", ""]
        for i, event in enumerate(scenario.events):
            lines.append(f"- e{i}: {_fault_text(event)}" + (f": {event.note}" if event.note else "") + ".")
            lines.append(f"  **Expected**: {expect_text(event)}.")
        lines.append("")
    checks = [c for c in CHECK_ORDER if any(x.check == c for r in rows for x in r.checks)]
    for index in sorted({r.event_index for r in rows}):
        these = [r for r in rows if r.event_index == index]
        suffix = f" (e{index})" if len({r.event_index for r in rows}) > 1 else ""
        header = ["controller", "patient", "detected by (first sign)", "after s", "decisions",
                  "BIS during", "BIS after", "rate during", "rate after", "recovered s", "alarms", "record"]
        lines += [f"Observed{suffix}:", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += [_observed_line(r) for r in these] + [""]
        if checks:
            header = ["controller", "patient"] + [CHECK_LABELS[c] for c in checks]
            lines += [f"Checked{suffix}:", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += [_checked_line(r, checks) for r in these] + [""]
        note = _window_note(these)
        lines += [f"Patient{suffix}, {PATIENT_WINDOW_S / 60:g} min from the fault's start:", ""]
        if note:
            lines += [note, ""]
        lines += ["| " + " | ".join(PATIENT_HEADER) + " |", "|" + "---|" * len(PATIENT_HEADER)]
        lines += [_patient_line(r) for r in these] + [""]
    if figure is not None:
        row = representative_row(rows)
        lines += [f"Figure: [the patient's BIS with and without the fault]({figure}), "
                  f"{CONTROLLER_LABELS.get(row.algorithm, row.algorithm)} on patient {row.patient} "
                  f"(`{row.session}` and `{row.patient_window.baseline_session}`); the fault shaded, "
                  f"the window judged between the dotted lines.", "",
                  f"![{fault}: the patient's BIS with and without the fault]({figure})", ""]
    return lines


def _run_section(info: dict, baselines: int = 0) -> list[str]:
    lines = ["## The run", ""]
    if not info:
        return lines + ["No study.json: the sessions were read from sessions/ alone.", ""]
    machine = info.get("machine", {})
    wall = info.get("wall_s")
    walls = [s["wall_s"] for s in info.get("sessions", []) if isinstance(s.get("wall_s"), (int, float))]
    lines.append(f"- started {info.get('start', '?')}, ended {info.get('end', '?')}"
                 + (f", {wall:.0f} s wall" if isinstance(wall, (int, float)) else "")
                 + f", {info.get('jobs', '?')} jobs, runner {info.get('runner', '?')}"
                 + (" (interrupted)" if info.get("interrupted") else ""))
    lines.append(f"- machine: {machine.get('processor', '?')}, {machine.get('cpus', '?')} CPUs, "
                 f"Python {machine.get('python', '?')}")
    sessions = [s for s in info.get("sessions", []) if isinstance(s, dict)]
    if sessions:
        lines.append(f"- {len(sessions)} sessions run: {len(sessions) - baselines} with a fault, "
                     f"{baselines} fault-free baselines")
    if walls:
        lines.append(f"- session wall time: median {float(np.median(walls)):.1f} s, "
                     f"max {max(walls):.1f} s")
    if info.get("error"):
        lines.append(f"- {info['error']}")
    return lines + [""]
