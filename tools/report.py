"""The study's report, from its records alone: `build_report(study_dir) -> report.md`.

Reads only what the study left in its folder: each sessions/*/scenario.toml
and trend.csv (the metrics are recomputed from the trends with tools.metrics;
metrics.json is not read), each session's events.jsonl (its end status) and
study.json (start/end time, jobs, machine, per-session status and wall time).
Writes report.md and figures/*.png. The same records give the same report.md,
byte for byte: nothing in it comes from the clock or the machine except what
study.json recorded.

Every number in report.md is computed here from the records, except the
paper's published figures, which are data (PAPER_TABLE2 below, with its
source). The findings are templated sentences whose numbers and comparisons
come from the computed tables.

Operator alarms (the controller's `alarm` records in each session's
controller.jsonl, paired into episodes by tools.records.alarm_episodes) are
reported per session and study-wide (`operator_alarms_section`, which the fault
study's report uses too), and episode by episode in a session's own report.md
(`build_session_report(session_dir)`, written by `hil session` and rebuilt by
`hil report SESSION_DIR`). A study or session without alarm records says "no
operator alarms".
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tools.metrics import METRIC_UNITS, metrics_from_trend, summarize
from tools.records import ALARM_PRIORITIES, AlarmEpisode, Trend, alarm_episodes, read_trend
from tools.scenario import Scenario, ScenarioError, parse_scenario

# --- the paper's published figures ------------------------------------------------
# Source: the paper's Table 2 (seed/amcnfc-anesthesia-paper.tex, Khodaei et al.),
# as transcribed in ../shared/MODEL.md "Figures of merit". The PID column is
# Padula et al. 2017's result and the event-based PID column Merigo et al.
# 2017's, as the paper quotes them: different papers, different setups (their
# own tuning, patients' handling, noise and windows), not runs of the same
# simulation. Mean and standard deviation as (mean, std); the IAE is a single
# case (worst or nominal) as the paper gives it.
PAPER_TABLE2 = {
    "pid": {"source": "Padula et al. 2017, as quoted in the paper's Table 2",
            "IAE": {"worst": 3499.0}, "MDPE": (0.46, 1.16), "MDAPE": (1.21, 1.33),
            "WOBBLE": (1.21, 0.56), "TV": (60.97, 2.53), "Q": (317.71, 51.84)},
    "event-pid": {"source": "Merigo et al. 2017, as quoted in the paper's Table 2",
                  "IAE": {"nominal": 3932.0}, "MDPE": (0.61, 0.51), "MDAPE": (1.44, 0.71),
                  "WOBBLE": (2.34, 0.95), "TV": (4.3, 0.74), "Q": (308.12, 50.25)},
    "amcnfc": {"source": "the paper's own result (Table 2)",
               "IAE": {"worst": 2918.9, "nominal": 2215.9}, "MDPE": (0.3, 0.09),
               "MDAPE": (0.3, 0.09), "WOBBLE": (0.1, 0.05), "TV": (13.8, 3.88),
               "Q": (120.67, 24.38)},
}
# The paper's section IV-A: "the desired DOH is obtained ... in the range of 2-4 minutes".
PAPER_INDUCTION_TIME_S = (120.0, 240.0)
# The paper's Table 1 (MODEL.md): patient 6's EC50, and the public copy's value
# (wahlquisty/seamless-tci-mpc, dataPatients.m) with which the nominal row is the mean.
PAPER_EC50_P6 = 12.1
PUBLIC_EC50_P6 = 12.0

PHASES = ("induction", "maintenance")
NOISE = (False, True)
ALGORITHMS = ("amcnfc", "pid", "event-pid")
ALGORITHM_LABELS = {"amcnfc": "AMCNFC", "pid": "PID", "event-pid": "event-based PID"}
NOMINAL = 13
POPULATION = tuple(range(1, 13))  # the mean and the worst case are over patients 1 to 12
SENSITIVE = 9                      # the paper's most sensitive patient
BAND = (40.0, 60.0)
# A session "stuck" after a refusal: the delivered rate did not change for at least this long after it.
STUCK_MIN_S = 60.0
STUCK_MARK = "*"
STUCK_NOTE = (f"{STUCK_MARK}: a session in which the delivered rate stopped changing after the pump "
              f"refused a setpoint (see \"Faults in completed sessions\").")

TABLE2_METRICS = ("IAE", "MDPE", "MDAPE", "WOBBLE", "TV", "Q")
INDUCTION_METRICS = ("TT", "BIS_NADIR", "ST10", "ST20", "US")
TIME_METRICS = ("TT", "ST10", "ST20")
FORMATS = {"IAE": ".0f", "MDPE": ".2f", "MDAPE": ".2f", "WOBBLE": ".2f", "TV": ".1f", "Q": ".1f",
           "TT": ".0f", "BIS_NADIR": ".1f", "ST10": ".0f", "ST20": ".0f", "US": ".1f",
           "IN_BAND_PCT": ".1f", "BIS_MAX": ".1f"}
# The paper's figures for each (phase, noise): (BIS figure, infusion figure).
PAPER_FIGURES = {("induction", False): (8, 9), ("induction", True): (10, 11),
                 ("maintenance", False): (13, 14), ("maintenance", True): (15, 16)}
PAPER_NOMINAL_FIGURES = (6, 7)
PAPER_PROFILE_FIGURE = 12
DISTURBANCE_LABELS = {"realistic": "Struys 2004 (\"realistic\")", "simple": "Dumont 2009 (\"simple\")",
                      "step": "+10 step", "none": "no"}


# --- reading the records -------------------------------------------------------------

@dataclass
class SessionRecord:
    name: str
    folder: Path | None
    scenario: Scenario | None = None
    status: str = "unknown"
    problems: list[str] = field(default_factory=list)
    wall_s: float | None = None
    trend: Trend | None = None
    metrics: dict | None = None   # the scored phase's metrics, recomputed from the trend
    refusals: list[tuple[float, str, str]] = field(default_factory=list)  # (t_s, kind, reason)
    stuck_from_s: float | None = None   # the delivered rate never changed after this refusal

    @property
    def stuck(self) -> bool:
        return self.stuck_from_s is not None

    @property
    def in_tables(self) -> bool:
        return self.status == "completed" and self.metrics is not None and self.key is not None

    @property
    def key(self) -> tuple[str, bool, str] | None:
        """(phase, noise, algorithm) for a session of the paper's design, else None."""
        s = self.scenario
        if (s is None or s.patient.table is None or s.phase not in PHASES
                or s.algorithm.name not in ALGORITHMS):
            return None
        return (s.phase, s.noise.enabled, s.algorithm.name)

    @property
    def patient(self) -> int | None:
        return None if self.scenario is None else self.scenario.patient.table


def load_study(study_dir: str | Path) -> tuple[dict, list[SessionRecord]]:
    """study.json (or {}) and one SessionRecord per session folder (and per
    session study.json lists without a folder), sorted by name."""
    study_dir = Path(study_dir)
    info_path = study_dir / "study.json"
    info = {}
    if info_path.exists():
        try:
            info = json.loads(info_path.read_text())
        except (OSError, ValueError) as error:
            info = {"error": f"study.json unreadable: {error}"}
    entries = {e.get("name"): e for e in info.get("sessions", []) if isinstance(e, dict)}
    folders = {}
    sessions_dir = study_dir / "sessions"
    if sessions_dir.is_dir():
        folders = {p.name: p for p in sessions_dir.iterdir() if p.is_dir()}
    records = []
    for name in sorted(set(folders) | set(entries)):
        records.append(_load_session(name, folders.get(name), entries.get(name)))
    return info, records


def _load_session(name: str, folder: Path | None, entry: dict | None) -> SessionRecord:
    record = SessionRecord(name, folder)
    if entry is not None:
        record.status = str(entry.get("status", "unknown"))
        record.problems = [str(p) for p in entry.get("problems", [])]
        record.wall_s = entry.get("wall_s")
    if folder is None:
        record.problems = record.problems or ["no session folder"]
        if record.status == "completed":
            record.status = "incomplete record"
        return record
    end, record.refusals = _read_events(folder / "events.jsonl")
    if entry is None:  # no study.json entry: the session's own end event
        if end is not None:
            record.status = str(end.get("status", "unknown"))
            record.problems = [str(p) for p in end.get("problems", [])]
            record.wall_s = end.get("wall_s")
    scenario_path = folder / "scenario.toml"
    try:
        record.scenario = parse_scenario(scenario_path.read_text(encoding="utf-8"),
                                         source=str(scenario_path))
    except (OSError, ScenarioError) as error:
        return _incomplete(record, f"scenario.toml: {error}")
    trend_path = folder / "trend.csv"
    if not trend_path.exists():
        return _incomplete(record, "no trend.csv")
    try:
        record.trend = read_trend(trend_path)
        per_phase = metrics_from_trend(record.trend, target=record.scenario.target_bis)
    except ValueError as error:
        return _incomplete(record, f"trend.csv: {error}")
    rows = len(record.trend.get("t_s", ()))
    if rows < int(record.scenario.duration_s):
        _incomplete(record, f"trend.csv has {rows} of {int(record.scenario.duration_s)} rows")
    scored = record.scenario.phase if record.scenario.phase in PHASES else None
    if scored in per_phase:
        record.metrics = dict(per_phase[scored], **_band_metrics(record.trend, scored))
    record.stuck_from_s = _stuck_from(record.trend, record.refusals)
    return record


def _stuck_from(trend: Trend, refusals: list) -> float | None:
    """The time of the first refusal after which the delivered rate never changed
    again, if the session ran on for at least STUCK_MIN_S after it."""
    t_s = np.asarray(trend["t_s"], dtype=float)
    rate = np.asarray(trend["rate_mg_min"], dtype=float)
    for t0, _kind, _reason in refusals:
        after = rate[t_s >= t0]
        after = after[np.isfinite(after)]
        if t_s.size and t_s[-1] - t0 >= STUCK_MIN_S and after.size and np.all(after == after[0]):
            return float(t0)
    return None


def _incomplete(record: SessionRecord, problem: str) -> SessionRecord:
    record.problems.append(problem)
    if record.status == "completed":
        record.status = "incomplete record"
    return record


def _read_events(events_path: Path) -> tuple[dict | None, list[tuple[float, str, str]]]:
    """The session's last session_end event, and every refusal by a device (a kind
    ending in "_refused", e.g. the CAN pump's can_setpoint_refused) with its time."""
    end, refusals = None, []
    try:
        lines = events_path.read_text().splitlines()
    except OSError:
        return None, []
    for line in lines:
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if not isinstance(event, dict):
            continue
        kind = str(event.get("kind", ""))
        if kind == "session_end":
            end = event
        elif kind.endswith("_refused") and isinstance(event.get("t_s"), (int, float)):
            refusals.append((float(event["t_s"]), kind, str(event.get("reason", ""))))
    return end, sorted(refusals)


def _band_metrics(trend: Trend, phase: str) -> dict:
    """Time in the 40-60 band (% of the samples with a BIS) and the highest BIS, in the phase."""
    rows = np.char.strip(np.asarray(trend["phase"], dtype=str)) == phase
    bis = np.asarray(trend["bis_measured"], dtype=float)[rows]
    bis = bis[np.isfinite(bis)]
    if not bis.size:
        return {"IN_BAND_PCT": None, "BIS_MAX": None}
    inside = (bis >= BAND[0]) & (bis <= BAND[1])
    return {"IN_BAND_PCT": float(100.0 * np.mean(inside)), "BIS_MAX": float(np.max(bis))}


# --- statistics over patients ------------------------------------------------------------

@dataclass
class Group:
    """One (phase, noise, algorithm): its sessions by patient and their summary."""

    phase: str
    noise: bool
    algorithm: str
    records: dict[int, SessionRecord]

    def __post_init__(self):
        self.population = [p for p in POPULATION if p in self.records]
        self.summary = summarize([self.records[p].metrics for p in self.population]) if self.population else {}

    def value(self, patient: int, metric: str):
        record = self.records.get(patient)
        return None if record is None else record.metrics.get(metric)

    def nominal(self, metric: str):
        return self.value(NOMINAL, metric)

    def mean(self, metric: str):
        return self.summary.get(metric, {}).get("mean")

    def std(self, metric: str):
        return self.summary.get(metric, {}).get("std")

    def worst(self, metric: str) -> tuple[object, int | None]:
        """(worst value, patient) over patients 1-12; (None, p) for a time that never came."""
        entry = self.summary.get(metric, {})
        index = entry.get("worst_index")
        return entry.get("worst"), (None if index is None else self.population[index])

    def lowest(self, metric: str) -> tuple[float | None, int | None]:
        values = [(self.value(p, metric), p) for p in self.population]
        values = [(v, p) for v, p in values if v is not None]
        return min(values) if values else (None, None)

    def count(self, predicate, metric: str) -> int:
        return sum(1 for p in self.population
                   if self.value(p, metric) is not None and predicate(self.value(p, metric)))

    def never(self, metric: str) -> int:
        return sum(1 for p in self.population if self.value(p, metric) is None)


def group_records(records: list[SessionRecord]) -> dict[tuple, Group]:
    buckets: dict[tuple, dict[int, SessionRecord]] = {}
    for record in records:
        if record.in_tables:
            buckets.setdefault(record.key, {})[record.patient] = record
    return {key: Group(*key, buckets[key]) for key in sorted(buckets, key=_key_order)}


def _key_order(key):
    phase, noise, algorithm = key
    return (PHASES.index(phase), NOISE.index(noise), ALGORITHMS.index(algorithm))


# --- formatting -----------------------------------------------------------------------

def fmt(value, metric: str) -> str:
    if value is None:
        return "never" if metric in TIME_METRICS else "n/a"
    return format(float(value), FORMATS.get(metric, ".4g"))


def fmt_mean(group: Group, metric: str) -> str:
    mean, std = group.mean(metric), group.std(metric)
    if mean is None:
        text = "n/a"
    elif std is None:
        text = fmt(mean, metric)
    else:
        text = f"{fmt(mean, metric)} ± {fmt(std, metric)}"
    never = group.never(metric) if metric in TIME_METRICS else 0
    return text + (f" (never: {never})" if never else "")


def fmt_worst(group: Group, metric: str) -> str:
    value, patient = group.worst(metric)
    if patient is None:
        return "n/a"
    return f"{fmt(value, metric)} (p{patient}{STUCK_MARK if group.records[patient].stuck else ''})"


def fmt_n(group: Group) -> str:
    stuck = [p for p in group.population if group.records[p].stuck]
    return f"n = {len(group.population)}" + (f"; {len(stuck)} stuck{STUCK_MARK}" if stuck else "")


def fmt_nominal(group: Group, metric: str) -> str:
    if NOMINAL not in group.records:
        return "n/a"
    return fmt(group.nominal(metric), metric) + (STUCK_MARK if group.records[NOMINAL].stuck else "")


def fmt_paper(algorithm: str, metric: str) -> str:
    paper = PAPER_TABLE2[algorithm][metric]
    if isinstance(paper, dict):
        return ", ".join(f"{v:g} ({k})" for k, v in paper.items())
    return f"{paper[0]:g} ± {paper[1]:g}"


def pct_diff(ours: float, theirs: float) -> str:
    """'34 % more' / '12 % less' / 'the same'."""
    if theirs == 0:
        return "n/a"
    change = 100.0 * (ours - theirs) / abs(theirs)
    if abs(change) < 0.5:
        return "about the same"
    return f"{abs(change):.0f} % {'more' if change > 0 else 'less'}"


def ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or b == 0:
        return "n/a"
    return f"{a / b:.1f}"


def _noise_label(noise: bool) -> str:
    return "with noise" if noise else "without noise"


def _title(phase: str, noise: bool) -> str:
    return f"{phase.capitalize()}, {_noise_label(noise)}"


def _units(metric: str) -> str:
    unit = METRIC_UNITS.get(metric, "")
    return f"{metric} ({unit.replace('*', '·')})" if unit else metric


# --- the physical limit of induction under the rate cap -----------------------------------

@dataclass(frozen=True)
class CapLimit:
    """The patient given the maximum rate from t = 0 (no noise, no stimulation): no
    controller within the cap brings BIS down sooner (the PK is linear with a
    non-negative response and BIS falls with Ce), so these bound the times to
    reach 60, 55 and the target, and the IAE, from below."""

    patient: int
    ec50_ug_ml: float
    rate_max_mg_min: float
    t_reach_60_s: float | None
    t_below_55_s: float | None
    t_reach_target_s: float | None
    iae_min: float   # sum of max(0, BIS - target) * 1 s over the window


def cap_limit(scenario: Scenario, window_s: float) -> CapLimit:
    from emulators.patient import PatientModel
    patient = scenario.patient.build()
    model = PatientModel(patient, 1.0)
    rate = float(scenario.algorithm.settings_dict().get("rate_max_mg_min", 50.0))
    target = scenario.target_bis
    reach_60 = below = reach = None
    iae_min = 0.0
    for k in range(int(window_s)):
        bis = model.bis
        if reach_60 is None and bis <= BAND[1]:
            reach_60 = float(k)
        if below is None and bis < 55.0:
            below = float(k)
        if reach is None and bis <= target:
            reach = float(k)
        iae_min += max(0.0, bis - target)
        model.step(rate)
    return CapLimit(scenario.patient.table, patient.ec50_ug_ml, rate, reach_60, below, reach, iae_min)


# --- the report ---------------------------------------------------------------------------

def build_report(study_dir: str | Path, draw: bool = True) -> Path:
    """Write study_dir/report.md and study_dir/figures/*.png from the records; return the path.
    draw=False writes report.md only (the same text; the figures are left as they are)."""
    study_dir = Path(study_dir)
    info, records = load_study(study_dir)
    groups = group_records(records)
    figures = study_dir / "figures"
    if draw:
        figures.mkdir(parents=True, exist_ok=True)
        for stale in figures.glob("*.png"):
            stale.unlink()
    figure_links = draw_figures(groups, records, figures, draw=draw)

    lines: list[str] = []
    lines += _header(info, records, groups)
    lines += _failures(records)
    lines += _faults_section(records)
    lines += _table2_section(groups)
    lines += _induction_section(groups)
    lines += _findings_section(groups, records)
    lines += _figures_section(groups, figure_links)
    lines += _differences_section(records)
    lines += operator_alarms_section([(r.name, session_alarms(r.folder), False) for r in records])
    lines += _run_section(info, records)
    out = study_dir / "report.md"
    out.write_text("\n".join(lines).rstrip("\n") + "\n", encoding="utf-8")
    return out


def _header(info: dict, records: list[SessionRecord], groups: dict) -> list[str]:
    scenarios = [r.scenario for r in records if r.scenario is not None]
    induction = sorted({s.induction_s for s in scenarios if s.phase == "induction"})
    lead_in = sorted({s.induction_s for s in scenarios if s.phase == "maintenance"})
    maintenance = sorted({s.maintenance_s for s in scenarios if s.phase == "maintenance"})
    disturbances = sorted({DISTURBANCE_LABELS.get(s.disturbance, s.disturbance)
                           for s in scenarios if s.phase == "maintenance"})
    faces = sorted({f"{s.pump.face} pump, {s.bis.mode} BIS, {s.clock.mode} clock" for s in scenarios})
    patients = sorted({s.patient.table for s in scenarios if s.patient.table is not None})
    runner = info.get("runner", "unknown")
    completed = sum(1 for r in records if r.status == "completed")
    lines = ["# The paper's study: AMCNFC, PID and event-based PID on the table patients", "",
             "Built by `hil report` (tools/report.py) from the records in this folder alone: "
             "each session's `scenario.toml` and `trend.csv` (metrics recomputed from the trends), "
             "its end status, and `study.json`. Rebuild with `hil report DIR`.", ""]
    if info.get("quick"):
        lines += ["**Quick study** (`--quick`): a few patients and short windows, to test the "
                  "plumbing; its numbers are not the study's.", ""]
    how = {"bus": "each a full session through the processes and the wire protocols",
           "inprocess": "**in process** (tools/inprocess.py: no processes, no bus), not through "
                        "the wire protocols"}.get(runner, f"runner {runner!r}")
    lines.append(f"- Sessions: {len(records)} ({completed} completed), {how}; "
                 f"{'; '.join(faces) if faces else 'no readable scenario'}.")
    lines.append(f"- Patients (table 1 of the paper): {_ranges(patients)}; the mean and the worst case "
                 f"are over patients {POPULATION[0]} to {POPULATION[-1]}, the nominal patient "
                 f"{NOMINAL} is shown apart, as in the paper's Table 2.")
    if induction:
        lines.append(f"- Induction: {_list_s(induction)} from awake, no stimulation, scored whole.")
    if maintenance:
        lines.append(f"- Maintenance: an unscored induction lead-in of {_list_s(lead_in)} by the same "
                     f"controller, then {_list_s(maintenance)} scored, with the "
                     f"{', '.join(disturbances)} stimulation profile from the window's start"
                     + _profile_coverage(scenarios) + ".")
    lines.append("- BIS in the indices is the measured BIS (the monitor's value; the controller "
                 "reads it at the wire format's resolution); rates are what the pump delivered; IAE in "
                 "BIS·s, TV in mg/min, Q in mg.")
    lines.append("")
    return lines


def _profile_coverage(scenarios: list[Scenario]) -> str:
    """Whether the scored window holds the whole stimulation profile."""
    from emulators.disturbance import PROFILES
    profiles = {s.disturbance for s in scenarios if s.phase == "maintenance"}
    windows = [s.maintenance_s for s in scenarios if s.phase == "maintenance"]
    if len(profiles) != 1 or not windows:
        return ""
    end_min = max(t for t, _ in PROFILES[profiles.pop()])
    if end_min <= 0:
        return ""
    if min(windows) >= end_min * 60.0:
        return (f" (the profile lasts {end_min:g} min: the window holds all of it, including the "
                f"last withdrawal of stimulation, and {min(windows) / 60.0 - end_min:g} min of the "
                f"response to it)")
    return f" (the profile lasts {end_min:g} min: the window holds only its first {min(windows) / 60.0:g} min)"


def _ranges(numbers: list[int]) -> str:
    if not numbers:
        return "none"
    parts, start, prev = [], numbers[0], numbers[0]
    for n in numbers[1:] + [None]:
        if n is not None and n == prev + 1:
            prev = n
            continue
        parts.append(str(start) if start == prev else f"{start} to {prev}")
        if n is not None:
            start = prev = n
    return ", ".join(parts)


def _list_s(values: list[float]) -> str:
    return " / ".join(f"{v:g} s" for v in values)


def _failures(records: list[SessionRecord]) -> list[str]:
    failed = [r for r in records if r.status != "completed"]
    if not failed:
        return []
    lines = [f"**{len(failed)} session(s) did not complete** and are left out of the tables and "
             f"figures (each with its status in \"The run\" below; what was recorded is in sessions/):", ""]
    for r in failed:
        why = "; ".join(r.problems) if r.problems else "no details recorded"
        lines.append(f"- `{r.name}`: {r.status} ({why})")
    lines.append("")
    return lines


def _faults_section(records: list[SessionRecord]) -> list[str]:
    refused = [r for r in records if r.status == "completed" and r.refusals]
    if not refused:
        return []
    stuck = [r for r in refused if r.stuck]
    completed = sum(1 for r in records if r.status == "completed")
    lines = ["## Faults in completed sessions", "",
             f"In {len(refused)} of the {completed} completed sessions a device refused a command "
             f"(events.jsonl). In {len(stuck)} of them the delivered rate never changed again after "
             f"the refusal, to the end of the session (trend.csv): the closed loop was broken from "
             f"then on, and those sessions' indices measure that fault, not the algorithm. They are "
             f"kept in the tables and figures as recorded, marked {STUCK_MARK}.", "",
             "| session | refusals | first at s | what was refused | delivered rate afterwards |",
             "|---|---|---|---|---|"]
    for r in refused:
        t0, kind, reason = r.refusals[0]
        if r.stuck:
            rows = np.asarray(r.trend["t_s"], dtype=float) >= r.stuck_from_s
            rate = np.asarray(r.trend["rate_mg_min"], dtype=float)[rows]
            after = (f"stuck at {rate[np.isfinite(rate)][0]:.2f} mg/min for the last "
                     f"{r.trend['t_s'][-1] - r.stuck_from_s + 1:.0f} s{STUCK_MARK}")
        else:
            after = "kept changing (the loop went on)"
        what = f"{kind}: {reason}".replace("|", "/")
        lines.append(f"| {r.name} | {len(r.refusals)} | {t0:.0f} | {what} | {after} |")
    lines.append("")
    return lines


def _stuck_note(groups: dict) -> str:
    """The footnote for the * mark, only where some session is marked."""
    stuck = any(r.stuck for g in groups.values() for r in g.records.values())
    return " " + STUCK_NOTE if stuck else ""


def _table2_section(groups: dict) -> list[str]:
    lines = ["## Table 2: the figures of merit beside the paper's", "",
             "Per phase and noise setting, for each controller: mean ± standard deviation over "
             "patients 1 to 12, the worst case (with its patient), the nominal patient 13, and the "
             "paper's published figure for that controller. The paper gives one Table 2 without "
             "saying which phase or noise setting it summarises (it stands in its induction "
             "section), and its PID and event-based PID columns are other papers' results on their "
             "own setups (Padula 2017, Merigo 2017), so the same published row is repeated beside "
             "each of our tables for reference only." + _stuck_note(groups), ""]
    header = "| controller | statistic | " + " | ".join(_units(m) for m in TABLE2_METRICS) + " |"
    rule = "|---|---|" + "---|" * len(TABLE2_METRICS)
    for phase in PHASES:
        for noise in NOISE:
            present = [a for a in ALGORITHMS if (phase, noise, a) in groups]
            if not present:
                continue
            lines += [f"### {_title(phase, noise)}", "", header, rule]
            for algorithm in present:
                g = groups[(phase, noise, algorithm)]
                label = ALGORITHM_LABELS[algorithm]
                lines.append(f"| {label} | mean ± std, patients 1-12 ({fmt_n(g)}) | "
                             + " | ".join(fmt_mean(g, m) for m in TABLE2_METRICS) + " |")
                lines.append(f"| {label} | worst case | "
                             + " | ".join(fmt_worst(g, m) for m in TABLE2_METRICS) + " |")
                lines.append(f"| {label} | nominal patient {NOMINAL} | "
                             + " | ".join(fmt_nominal(g, m) for m in TABLE2_METRICS) + " |")
                lines.append(f"| {label} | *published: {PAPER_TABLE2[algorithm]['source']}* | "
                             + " | ".join(fmt_paper(algorithm, m) for m in TABLE2_METRICS) + " |")
            lines.append("")
    return lines


def _induction_section(groups: dict) -> list[str]:
    present = [(n, a) for n in NOISE for a in ALGORITHMS if ("induction", n, a) in groups]
    if not present:
        return []
    lines = ["## The induction set", "",
             "TT: first BIS below 55; BIS_NADIR: the lowest BIS; ST10 and ST20: from when BIS "
             "enters and stays in 45-55 and 40-60 to the window's end; US: undershoot below 45 "
             "(45 - nadir, or 0). Times in s from the start of the induction; \"never\" counts "
             "the patients for whom it did not happen within the window (the mean is over the "
             "others; the worst case is then \"never\")." + _stuck_note(groups), ""]
    header = "| controller | statistic | " + " | ".join(_units(m) for m in INDUCTION_METRICS) + " |"
    rule = "|---|---|" + "---|" * len(INDUCTION_METRICS)
    for noise in NOISE:
        algorithms = [a for n, a in present if n == noise]
        if not algorithms:
            continue
        lines += [f"### {_title('induction', noise)}", "", header, rule]
        for algorithm in algorithms:
            g = groups[("induction", noise, algorithm)]
            label = ALGORITHM_LABELS[algorithm]
            lines.append(f"| {label} | mean ± std, patients 1-12 ({fmt_n(g)}) | "
                         + " | ".join(fmt_mean(g, m) for m in INDUCTION_METRICS) + " |")
            lines.append(f"| {label} | worst case | "
                         + " | ".join(fmt_worst(g, m) for m in INDUCTION_METRICS) + " |")
            lines.append(f"| {label} | nominal patient {NOMINAL} | "
                         + " | ".join(fmt_nominal(g, m) for m in INDUCTION_METRICS) + " |")
        lines.append("")
    return lines


# --- findings: templated sentences over the computed tables --------------------------------

@dataclass(frozen=True)
class Finding:
    topic: str           # a few words, for the summary line
    verdict: str | None  # "agrees", "differs", "partly", or None (no claim of the paper to check)
    text: str


# Our reading of the paper's "robust against the noises": the time in 40-60
# changes by less than this many percentage points when the noise is on.
ROBUST_IN_BAND_POINTS = 5.0
# A published figure is "matched" when ours is within this fraction of it.
MATCH_FRACTION = 0.25
# Two controllers' Q closer than this fraction count as "differing little".
SIMILAR_Q = 0.15


def _close(ours: float | None, theirs: float) -> bool:
    return ours is not None and abs(ours - theirs) <= MATCH_FRACTION * abs(theirs)


def _findings_section(groups: dict, records: list[SessionRecord]) -> list[str]:
    lines = ["## Where the results agree with the paper, and where they do not", "",
             "Generated from the tables above: every number below is computed from the records, "
             "or is the paper's (its Table 2 and text, as data in tools/report.py). The closest "
             "match to the paper's setting is the induction without noise: its Table 2 stands in "
             "its induction section, and its Q is an induction's. \"Matches\" means within "
             f"{MATCH_FRACTION * 100:.0f} % of the published figure.", ""]
    limits = _cap_limits(records)
    findings: list[Finding] = []
    for finding in (_faults, _speed, _iae, _iae_ranking, _drug, _mdpe, _mdape, _maintenance, _tv, _noise,
                    _sensitive):
        findings += finding(groups, limits)
    if not findings:
        return lines + ["No completed session of patients 1 to 12 in the paper's design: nothing to "
                        "compare.", ""]
    agree = [f.topic for f in findings if f.verdict == "agrees"]
    partly = [f.topic for f in findings if f.verdict == "partly"]
    differ = [f.topic for f in findings if f.verdict == "differs"]
    summary = "**In short.** The results agree with the paper on " + (", ".join(agree) or "nothing checked")
    if partly:
        summary += "; partly on " + ", ".join(partly)
    summary += "; they do not on " + (", ".join(differ) or "anything checked") + "."
    return lines + [summary, ""] + [f"- {f.text}" for f in findings] + [""]


def _cap_limits(records: list[SessionRecord]) -> dict[int, CapLimit]:
    """Per patient, from one induction scenario of the records (the patient and the cap)."""
    limits = {}
    for r in records:
        s = r.scenario
        if s is not None and s.phase == "induction" and s.patient.table is not None \
                and s.patient.table not in limits:
            limits[s.patient.table] = cap_limit(s, s.induction_s)
    return dict(sorted(limits.items()))


def _g(groups, phase, noise, algorithm) -> Group | None:
    g = groups.get((phase, noise, algorithm))
    return g if g is not None and g.population else None


def _span(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "never"
    low, high = min(values), max(values)
    return f"{low:.0f} s" if round(low) == round(high) else f"{low:.0f} to {high:.0f} s"


def _faults(groups, limits) -> list[Finding]:
    counts = []
    for key, g in groups.items():
        stuck = [p for p in g.records if g.records[p].stuck]
        if stuck:
            phase, noise, algorithm = key
            counts.append(f"{ALGORITHM_LABELS[algorithm]} in {phase} {_noise_label(noise)}: "
                          f"patient{'s' if len(stuck) > 1 else ''} {', '.join(str(p) for p in stuck)}")
    if not counts:
        return []
    total = sum(1 for g in groups.values() for r in g.records.values() if r.stuck)
    return [Finding("", None,
                    f"**Read this first: {total} session(s) ran with a broken loop** (the pump "
                    f"refused a setpoint and the delivered rate never changed again; see \"Faults in "
                    f"completed sessions\"): " + "; ".join(counts) + ". The means, standard "
                    f"deviations and worst cases of those groups include them, so the comparisons "
                    f"below speak for the rig and controller process as they ran, not for the "
                    f"algorithms alone.")]


def _speed(groups, limits) -> list[Finding]:
    lo_s, hi_s = PAPER_INDUCTION_TIME_S
    parts = []
    verdict = None
    for algorithm in ALGORITHMS:
        g = _g(groups, "induction", False, algorithm)
        if g is None:
            continue
        label = ALGORITHM_LABELS[algorithm]
        n = len(g.population)
        never = g.never("ST20")
        slow = g.count(lambda v: v > hi_s, "ST20") + never
        if g.mean("ST20") is None:
            window = g.records[g.population[0]].scenario.induction_s
            text = f"{label} does not settle in 40-60 within the {window:g} s window ({never} of {n} patients)"
        else:
            worst, patient = g.worst("ST20")
            mean = fmt(g.mean("ST20"), "ST20") + ("" if g.std("ST20") is None else
                                                  f" ± {fmt(g.std('ST20'), 'ST20')}")
            if never:
                text = (f"{label} settles in 40-60 after {mean} s on average for {n - never} of {n} "
                        f"patients, and never within the window for {never} (patient {patient} among "
                        f"them; {slow} of {n} after {hi_s / 60:g} min or never)")
            else:
                text = (f"{label} settles in 40-60 after {mean} s (worst {fmt(worst, 'ST20')} s, "
                        f"patient {patient}; {slow} of {n} patients after {hi_s / 60:g} min)")
        if g.mean("TT") is None:
            text += " and never goes below 55"
        else:
            text += f" and first goes below 55 after {fmt(g.mean('TT'), 'TT')} s on average"
            if g.never("TT"):
                text += f" (never for {g.never('TT')})"
        parts.append(text)
        if algorithm == "amcnfc":
            mean = g.mean("ST20")
            verdict = ("agrees" if slow == 0 else
                       "partly" if mean is not None and mean <= hi_s else "differs")
    if not parts:
        return []
    text = (f"**Induction speed.** The paper reaches the target in {lo_s / 60:g} to {hi_s / 60:g} "
            f"minutes. Here, without noise, " + "; ".join(parts) + ".")
    pop = [limits[p] for p in POPULATION if p in limits]
    if pop:
        rate = pop[0].rate_max_mg_min
        text += (f" At the pump's cap of {rate:g} mg/min from the first second, these patients' BIS "
                 f"would reach 60 after {_span(c.t_reach_60_s for c in pop)}, fall below 55 after "
                 f"{_span(c.t_below_55_s for c in pop)} and reach 50 after "
                 f"{_span(c.t_reach_target_s for c in pop)}: no controller within the cap is faster, "
                 f"so the induction time is bounded by the cap and the patients' PK/PD, whatever the "
                 f"controller" + _slowest(pop) + ".")
        reach_60 = [c.t_reach_60_s for c in pop if c.t_reach_60_s is not None]
        if len(reach_60) == len(pop) and max(reach_60) <= hi_s:
            text += (f" The cap allows {hi_s / 60:g} min for every patient, so where ours take longer "
                     f"it is the controller's approach to the target (slowing down early to avoid "
                     f"undershoot), not the cap.")
        else:
            text += f" For some patients even the cap-limited induction needs more than {hi_s / 60:g} min."
    return [Finding("induction speed", verdict, text)]


def _slowest(pop: list[CapLimit]) -> str:
    timed = [c for c in pop if c.t_reach_target_s is not None]
    if len(timed) < 2:
        return ""
    slow = max(timed, key=lambda c: c.t_reach_target_s)
    fast = min(timed, key=lambda c: c.t_reach_target_s)
    return (f" (slowest to 50: patient {slow.patient}, EC50 {slow.ec50_ug_ml:g} ug/ml; fastest: "
            f"patient {fast.patient}, EC50 {fast.ec50_ug_ml:g} ug/ml)")


def _iae(groups, limits) -> list[Finding]:
    out = []
    g = _g(groups, "induction", False, "amcnfc")
    paper = PAPER_TABLE2["amcnfc"]["IAE"]
    if g is not None:
        worst, patient = g.worst("IAE")
        nominal = g.nominal("IAE")
        text = (f"**IAE.** AMCNFC's worst-case induction IAE is {fmt(worst, 'IAE')} BIS·s (patient "
                f"{patient}) against the paper's {paper['worst']:g} ({ratio(worst, paper['worst'])}×)")
        if nominal is not None:
            text += (f", and {fmt(nominal, 'IAE')} for the nominal patient against "
                     f"{paper['nominal']:g} ({ratio(nominal, paper['nominal'])}×)")
        text += "."
        bound = limits.get(NOMINAL)
        if bound is not None:
            text += (f" Even the fastest possible induction of the nominal patient (the cap of "
                     f"{bound.rate_max_mg_min:g} mg/min from t = 0) accumulates {bound.iae_min:.0f} "
                     f"BIS·s before BIS first reaches 50")
            if bound.iae_min > paper["nominal"]:
                text += (f", {ratio(bound.iae_min, paper['nominal'])}× the paper's nominal "
                         f"{paper['nominal']:g}: with this model and this cap no controller can reach "
                         f"the paper's IAE, which must come from another window, model or rate limit "
                         f"(the paper does not say).")
            else:
                text += f", less than the paper's nominal {paper['nominal']:g}, so it is reachable in principle."
        matched = _close(worst, paper["worst"]) and (nominal is None or _close(nominal, paper["nominal"]))
        out.append(Finding("IAE values", "agrees" if matched else "differs", text))
    extra = []
    p = _g(groups, "induction", False, "pid")
    if p is not None:
        worst, patient = p.worst("IAE")
        extra.append(f"the PID's worst case is {fmt(worst, 'IAE')} (patient {patient}) against "
                     f"Padula's {PAPER_TABLE2['pid']['IAE']['worst']:g}")
    e = _g(groups, "induction", False, "event-pid")
    if e is not None and e.nominal("IAE") is not None:
        extra.append(f"the event-based PID's nominal {fmt(e.nominal('IAE'), 'IAE')} against "
                     f"Merigo's {PAPER_TABLE2['event-pid']['IAE']['nominal']:g}")
    if extra:
        out.append(Finding("", None, "For the baselines, " + "; ".join(extra) + " (their own setups: "
                           "the bound above holds for our runs, not necessarily for theirs)."))
    return out


def _iae_ranking(groups, limits) -> list[Finding]:
    parts, lower = [], []
    for phase in PHASES:
        a, p = _g(groups, phase, False, "amcnfc"), _g(groups, phase, False, "pid")
        if a is None or p is None or a.mean("IAE") is None or p.mean("IAE") is None:
            continue
        lower.append(a.mean("IAE") < p.mean("IAE"))
        parts.append(f"in {phase} without noise AMCNFC's mean IAE is {fmt(a.mean('IAE'), 'IAE')} "
                     f"against the PID's {fmt(p.mean('IAE'), 'IAE')} ({pct_diff(a.mean('IAE'), p.mean('IAE'))})")
    if not parts:
        return []
    verdict = "agrees" if all(lower) else ("differs" if not any(lower) else "partly")
    return [Finding("AMCNFC's IAE against the PID's", verdict,
                    "**AMCNFC against the PID.** The paper finds AMCNFC's IAE lower than both PIDs'; "
                    + "; ".join(parts) + ". The paper compares with figures from other papers' "
                    "setups; here the PID runs the same patients, pump and cap, with public gains "
                    "retuned for this model (controller/README.md), and the AMCNFC's k and K are "
                    "tuned to keep a margin above BIS 40 rather than for speed.")]


def _drug(groups, limits) -> list[Finding]:
    a, p = _g(groups, "induction", False, "amcnfc"), _g(groups, "induction", False, "pid")
    if a is None:
        return []
    out = []
    paper_a, paper_p = PAPER_TABLE2["amcnfc"]["Q"][0], PAPER_TABLE2["pid"]["Q"][0]
    window = a.records[a.population[0]].scenario.induction_s
    text = (f"**Drug (Q).** AMCNFC gives {fmt_mean(a, 'Q')} mg over the {window:g} s induction "
            f"(paper {fmt_paper('amcnfc', 'Q')} mg)")
    if p is not None:
        text += (f"; the PID {fmt_mean(p, 'Q')} mg (Padula {fmt_paper('pid', 'Q')} mg). The paper's "
                 f"AMCNFC uses {pct_diff(paper_a, paper_p)} drug than Padula's PID; ours uses "
                 f"{pct_diff(a.mean('Q'), p.mean('Q'))} than our PID")
    text += "."
    limit = next(iter(limits.values()), None)
    if limit is not None:
        at_cap_s = paper_a / limit.rate_max_mg_min * 60.0
        reach = [c.t_reach_target_s for c in limits.values() if c.t_reach_target_s is not None]
        text += (f" The paper's {paper_a:g} mg is {at_cap_s:.0f} s at the {limit.rate_max_mg_min:g} "
                 f"mg/min cap")
        if reach:
            where = ("within the range" if min(reach) <= at_cap_s <= max(reach) else
                     "less than" if at_cap_s < min(reach) else "more than")
            text += (f", {where} of what these patients need just to reach BIS 50 at the cap "
                     f"({_span(reach)})")
            if at_cap_s <= max(reach):
                text += (", which leaves little or nothing for the infusion that holds BIS at 50 "
                         "afterwards")
        text += "; our Q counts the whole window."
    if p is not None and a.mean("Q") and p.mean("Q") and abs(a.mean("Q") / p.mean("Q") - 1.0) < SIMILAR_Q:
        text += (" A controller that holds BIS at the target must give what the patient clears, so "
                 "over a whole window Q differs little between controllers.")
    out.append(Finding("the amount of drug", "agrees" if _close(a.mean("Q"), paper_a) else "differs", text))
    if p is not None and a.mean("Q") is not None and p.mean("Q") is not None:
        less = a.mean("Q") < p.mean("Q")
        out.append(Finding("AMCNFC using less drug than the PID", "agrees" if less else "differs",
                           f"So AMCNFC uses {'less' if less else 'more'} drug than the PID "
                           f"({'as in' if less else 'unlike'} the paper), by "
                           f"{abs(100.0 * (a.mean('Q') - p.mean('Q')) / p.mean('Q')):.0f} % rather than "
                           f"the paper's {abs(100.0 * (paper_a - paper_p) / paper_p):.0f} %."))
    return out


def _mdpe(groups, limits) -> list[Finding]:
    paper = PAPER_TABLE2["amcnfc"]["MDPE"][0]
    parts, same = [], []
    for phase in PHASES:
        g = _g(groups, phase, False, "amcnfc")
        if g is None or g.mean("MDPE") is None:
            continue
        same.append((g.mean("MDPE") > 0) == (paper > 0))
        parts.append(f"{fmt(g.mean('MDPE'), 'MDPE')} % in {phase} ({g.count(lambda v: v > 0, 'MDPE')} "
                     f"of {len(g.population)} patients positive; {ratio(abs(g.mean('MDPE')), abs(paper))}× "
                     f"the paper's in size)")
    if not parts:
        return []
    text = (f"**MDPE.** AMCNFC's mean MDPE without noise is " + " and ".join(parts)
            + f", against the paper's {paper:+g} %: "
            + ("the same sign" if all(same) else "not always the same sign") + ".")
    g = _g(groups, "maintenance", False, "amcnfc") or _g(groups, "induction", False, "amcnfc")
    settings = g.records[g.population[0]].scenario.algorithm.settings_dict() if g else {}
    k, K, scale = settings.get("k"), settings.get("K"), settings.get("rate_scale_mg_min", 1.0)
    if g is not None and k and K is not None and g.mean("Q") is not None and g.mean("DURATION_S"):
        rate = g.mean("Q") * 60.0 / g.mean("DURATION_S")
        offset = 100.0 * K * rate / (k * scale)
        text += (f" A positive MDPE (BIS above the target on the median) is what the cost's drug "
                 f"term predicts: at rest k r + K u = 0, so with k = {k:g}, K = {K:g} and the mean "
                 f"{g.phase} rate of {rate:.1f} mg/min BIS settles {offset:.2f} above the target "
                 f"(PE {offset / 50.0 * 100.0:+.2f} %); in induction the median also holds some of "
                 f"the descent from the awake BIS.")
    verdict = "agrees" if all(same) else ("differs" if not any(same) else "partly")
    return [Finding("the sign of MDPE", verdict, text)]


def _mdape(groups, limits) -> list[Finding]:
    g = _g(groups, "induction", False, "amcnfc")
    if g is None or g.mean("MDAPE") is None:
        return []
    target = g.records[g.population[0]].scenario.target_bis
    below = g.count(lambda v: v < target, "BIS_NADIR")
    under = g.count(lambda v: v > 0, "US")
    equal = abs(g.mean("MDAPE") - abs(g.mean("MDPE"))) < 0.005
    deepest, patient = g.lowest("BIS_NADIR")
    text = (f"**MDAPE and undershoot.** The paper says AMCNFC's MDAPE equals its MDPE because BIS "
            f"never goes below the target. Here, in induction without noise, MDAPE is "
            f"{fmt(g.mean('MDAPE'), 'MDAPE')} % against an MDPE of {fmt(g.mean('MDPE'), 'MDPE')} % "
            f"({'equal' if equal else 'not equal'}); BIS went below {target:g} for {below} of "
            f"{len(g.population)} patients and below 45 for {under} (deepest "
            f"{fmt(deepest, 'BIS_NADIR')}, patient {patient}).")
    return [Finding("MDAPE = MDPE (no undershoot)", "agrees" if equal and below == 0 else "differs", text)]


def _maintenance(groups, limits) -> list[Finding]:
    g = _g(groups, "maintenance", False, "amcnfc")
    if g is None or g.mean("MDAPE") is None:
        return []
    paper = PAPER_TABLE2["amcnfc"]["MDAPE"][0]
    scenario = g.records[g.population[0]].scenario
    from emulators.disturbance import PROFILES
    points = PROFILES.get(scenario.disturbance, ((0, 0),))
    window_min = scenario.maintenance_s / 60.0
    peak = max(v for t, v in points if t <= window_min)
    lowest, patient = g.lowest("IN_BAND_PCT")
    text = (f"**Maintenance.** AMCNFC's mean maintenance MDAPE is {fmt(g.mean('MDAPE'), 'MDAPE')} % "
            f"against the paper's {paper:g} % (WOBBLE {fmt(g.mean('WOBBLE'), 'WOBBLE')} % against "
            f"{PAPER_TABLE2['amcnfc']['WOBBLE'][0]:g} %); BIS stays in 40-60 for "
            f"{fmt(g.mean('IN_BAND_PCT'), 'IN_BAND_PCT')} % of the window on average (least "
            f"{fmt(lowest, 'IN_BAND_PCT')} %, patient {patient}), and its highest value averages "
            f"{fmt(g.mean('BIS_MAX'), 'BIS_MAX')} over the patients.")
    if peak > 0:
        ke0 = scenario.patient.build().pk_params.ke0_per_min
        text += (f" The stimulation profile adds up to +{peak:g} BIS for minutes at a time, and the "
                 f"drug acts through the effect site (time constant 1/ke0 = {1.0 / ke0:.1f} min), so "
                 f"no feedback controller cancels a stimulus at once; an MDAPE of {paper:g} % would "
                 f"need BIS within {paper / 100.0 * 50.0:.2f} of 50 for half of the window.")
    for algorithm in ("pid", "event-pid"):
        b = _g(groups, "maintenance", False, algorithm)
        if b is not None and b.mean("IN_BAND_PCT") is not None:
            text += (f" The {ALGORITHM_LABELS[algorithm]}: MDAPE {fmt(b.mean('MDAPE'), 'MDAPE')} %, "
                     f"{fmt(b.mean('IN_BAND_PCT'), 'IN_BAND_PCT')} % in band.")
    return [Finding("maintenance MDAPE and WOBBLE",
                    "agrees" if _close(g.mean("MDAPE"), paper) else "differs", text)]


def _tv(groups, limits) -> list[Finding]:
    paper_order = sorted(ALGORITHMS, key=lambda a: PAPER_TABLE2[a]["TV"][0])
    parts, primary = [], None
    for phase in PHASES:
        for noise in NOISE:
            present = [a for a in ALGORITHMS if _g(groups, phase, noise, a) is not None
                       and _g(groups, phase, noise, a).mean("TV") is not None]
            if len(present) < 2:
                continue
            ours = sorted(present, key=lambda a: _g(groups, phase, noise, a).mean("TV"))
            same = ours == [a for a in paper_order if a in present]
            if (phase, noise) == ("induction", False):
                primary = same
            parts.append(f"{phase} {_noise_label(noise)}: "
                         + " < ".join(f"{ALGORITHM_LABELS[a]} ({fmt(_g(groups, phase, noise, a).mean('TV'), 'TV')})"
                                      for a in ours)
                         + f" ({'the paper' + chr(39) + 's order' if same else 'not the paper' + chr(39) + 's order'})")
    if not parts:
        return []
    text = ("**Total variation.** The paper's order, smallest TV first: "
            + " < ".join(f"{ALGORITHM_LABELS[a]} ({PAPER_TABLE2[a]['TV'][0]:g})" for a in paper_order)
            + ". Ours (mean TV of the delivered rate, mg/min): " + "; ".join(parts)
            + ". TV adds up every change of the delivered rate, so it grows with the window's length "
            "and with every noisy sample a controller passes on to the pump.")
    verdict = None if primary is None else ("agrees" if primary else "differs")
    return [Finding("the order of TV (induction, no noise)", verdict, text)]


def _noise(groups, limits) -> list[Finding]:
    parts, growth, shift = [], {}, {}
    for algorithm in ALGORITHMS:
        clean = _g(groups, "maintenance", False, algorithm)
        noisy = _g(groups, "maintenance", True, algorithm)
        if clean is None or noisy is None or not clean.mean("TV") or noisy.mean("TV") is None:
            continue
        growth[algorithm] = noisy.mean("TV") / clean.mean("TV")
        if clean.mean("IN_BAND_PCT") is not None and noisy.mean("IN_BAND_PCT") is not None:
            shift[algorithm] = noisy.mean("IN_BAND_PCT") - clean.mean("IN_BAND_PCT")
        parts.append(f"{ALGORITHM_LABELS[algorithm]}'s TV rises from {fmt(clean.mean('TV'), 'TV')} to "
                     f"{fmt(noisy.mean('TV'), 'TV')} ({ratio(noisy.mean('TV'), clean.mean('TV'))}×), its "
                     f"MDAPE goes from {fmt(clean.mean('MDAPE'), 'MDAPE')} to {fmt(noisy.mean('MDAPE'), 'MDAPE')} % "
                     f"and its time in band from {fmt(clean.mean('IN_BAND_PCT'), 'IN_BAND_PCT')} to "
                     f"{fmt(noisy.mean('IN_BAND_PCT'), 'IN_BAND_PCT')} %")
    if not parts:
        return []
    least, most = min(growth, key=growth.get), max(growth, key=growth.get)
    text = ("**Noise.** In maintenance, with the BIS noise on, " + "; ".join(parts) + ". "
            f"The {ALGORITHM_LABELS[most]} passes the most noise on to the pump and the "
            f"{ALGORITHM_LABELS[least]} the least. The paper calls AMCNFC robust against noise, "
            f"without numbers or the noise's power (ours: see below)")
    verdict = None
    if "amcnfc" in shift:
        robust = abs(shift["amcnfc"]) < ROBUST_IN_BAND_POINTS
        verdict = "agrees" if robust else "differs"
        text += (f"; read as a change of less than {ROBUST_IN_BAND_POINTS:g} points of time in band, "
                 f"AMCNFC {'is' if robust else 'is not'} robust here ({shift['amcnfc']:+.1f} points)")
    return [Finding("robustness to noise", verdict, text + ".")]


def _sensitive(groups, limits) -> list[Finding]:
    parts, amcnfc_us = [], None
    for algorithm in ALGORITHMS:
        g = groups.get(("induction", False, algorithm))
        if g is None or SENSITIVE not in g.records:
            continue
        if algorithm == "amcnfc":
            amcnfc_us = g.value(SENSITIVE, "US")
        parts.append(f"{ALGORITHM_LABELS[algorithm]} {fmt(g.value(SENSITIVE, 'BIS_NADIR'), 'BIS_NADIR')} "
                     f"(undershoot below 45: {fmt(g.value(SENSITIVE, 'US'), 'US')})")
    if not parts:
        return []
    verdict = None if amcnfc_us is None else ("agrees" if amcnfc_us == 0 else "differs")
    return [Finding(f"patient {SENSITIVE} without undershoot", verdict,
                    f"**Patient {SENSITIVE}**, the most sensitive: induction nadir without noise "
                    + ", ".join(parts) + "; the paper shows no undershoot for any patient.")]


# --- figures ------------------------------------------------------------------------------------

def draw_figures(groups: dict, records: list[SessionRecord], figures: Path, draw: bool = True) -> dict:
    """{(phase, noise, algorithm, quantity): relative link} and {"profile": link}; with
    draw=False the links only."""
    from tools.plots import plot_overlay, plot_stimulation_profile
    links = {}
    for (phase, noise, algorithm), g in groups.items():
        trends = {p: r.trend for p, r in sorted(g.records.items())}
        bis_fig, rate_fig = PAPER_FIGURES[(phase, noise)]
        for quantity, number in (("bis", bis_fig), ("rate", rate_fig)):
            name = f"{phase}-{'noise' if noise else 'clean'}-{algorithm}-{quantity}.png"
            what = "BIS" if quantity == "bis" else "Propofol infusion"
            title = (f"{ALGORITHM_LABELS[algorithm]}: {what}, {phase}, {_noise_label(noise)} "
                     f"(patient {SENSITIVE} dashed; cf. paper fig. {number})")
            if draw:
                plot_overlay(trends, figures / name, quantity=quantity, title=title, phase=phase,
                             target=g.records[next(iter(g.records))].scenario.target_bis)
            links[(phase, noise, algorithm, quantity)] = f"figures/{name}"
    disturbances = sorted({r.scenario.disturbance for r in records
                           if r.scenario is not None and r.scenario.phase == "maintenance"})
    if disturbances:
        from emulators.disturbance import PROFILES
        name = disturbances[0]
        if draw:
            plot_stimulation_profile(PROFILES[name], figures / "stimulation-profile.png",
                                     labels=None if name != "realistic" else _struys_labels())
        links["profile"] = "figures/stimulation-profile.png"
    return links


def _struys_labels():
    from tools.plots import STRUYS_LABELS
    return STRUYS_LABELS


def _figures_section(groups: dict, links: dict) -> list[str]:
    if not links:
        return []
    lines = ["## Figures (the paper's figures 6 to 16)", "",
             f"All patients in one figure, patient {SENSITIVE} dashed and the nominal patient "
             f"{NOMINAL} in black (the paper's figures {PAPER_NOMINAL_FIGURES[0]} and "
             f"{PAPER_NOMINAL_FIGURES[1]} show the nominal patient alone); time from the start of "
             f"the phase's window. The paper shows AMCNFC only; here each controller has its own "
             f"figures.", ""]
    if "profile" in links:
        lines += [f"![The surgical stimulation profile added to BIS in maintenance (paper fig. "
                  f"{PAPER_PROFILE_FIGURE})]({links['profile']})", ""]
    for phase in PHASES:
        for noise in NOISE:
            present = [a for a in ALGORITHMS if (phase, noise, a, "bis") in links]
            if not present:
                continue
            bis_fig, rate_fig = PAPER_FIGURES[(phase, noise)]
            lines += [f"### {_title(phase, noise)} (paper figs. {bis_fig} and {rate_fig})", ""]
            for algorithm in present:
                label = ALGORITHM_LABELS[algorithm]
                lines += [f"{label}:", "",
                          f"![{label}, BIS, {phase}, {_noise_label(noise)}]"
                          f"({links[(phase, noise, algorithm, 'bis')]})",
                          f"![{label}, infusion rate, {phase}, {_noise_label(noise)}]"
                          f"({links[(phase, noise, algorithm, 'rate')]})", ""]
    return lines


# --- fixed sections -------------------------------------------------------------------------------

def _differences_section(records: list[SessionRecord]) -> list[str]:
    settings = {}
    for r in records:
        s = r.scenario
        if s is not None and s.algorithm.name in ALGORITHMS and s.algorithm.name not in settings:
            settings[s.algorithm.name] = s.algorithm.settings_dict()
    noise_on = any(r.scenario is not None and r.scenario.noise.enabled for r in records)
    p6 = next((r.scenario.patient.build().ec50_ug_ml for r in records
               if r.scenario is not None and r.scenario.patient.table == 6), None)
    lines = ["## Known differences of setup", "",
             f"- Patient 6's EC50: the paper's Table 1 gives {PAPER_EC50_P6:g}; a public copy of the "
             f"same data set gives {PUBLIC_EC50_P6:.2f}, with which the nominal row is the mean. These "
             f"runs use {'%g' % p6 if p6 is not None else 'the table value'} (the paper's table; "
             f"MODEL.md).",
             "- The paper's measurement noise is \"band-limited white noise\" of unstated power. "
             + (_noise_text(records) if noise_on else "No session here has noise on."),
             "- The paper's Table 2 PID and event-based PID figures are Padula's and Merigo's on "
             "their own setups; ours run the same rig, patients and cap as the AMCNFC.",
             "- The paper leaves AMCNFC's k, K and the scaling of u open; the gradient's sign is "
             "derived for a BIS-lowering plant (the paper's eq. 23 has it the other way). Choices "
             "and their trade-off: controller/README.md. The settings as run (from the records):"]
    for algorithm in ALGORITHMS:
        if algorithm in settings:
            text = ", ".join(f"{k} = {_setting(v)}" for k, v in settings[algorithm].items())
            lines.append(f"  - {ALGORITHM_LABELS[algorithm]}: {text or 'the defaults of controller/'}")
    lines += ["- Rates go to the pump as the drivers put them on the wire (ml/h, 1 % propofol); the "
              "pump quantizes them and a nurse swaps the syringe when it runs low.", ""]
    return lines


def _noise_text(records: list[SessionRecord]) -> str:
    from emulators.noise import NOISE_W_RAD_S, NOISE_WHITE_STD, NOISE_XI
    stds = []
    for r in records:
        if r.trend is not None and r.scenario is not None and r.scenario.noise.enabled:
            added = np.asarray(r.trend["bis_measured"], dtype=float) - np.asarray(r.trend["bis_true"], dtype=float)
            added = added[np.isfinite(added)]
            if added.size > 1:
                stds.append(float(np.std(added)))
    peak_hz = NOISE_W_RAD_S * math.sqrt(1.0 - 2.0 * NOISE_XI**2) / (2.0 * math.pi)
    text = (f"Ours (MODEL.md, after the Python Anesthesia Simulator): white Gaussian noise of std "
            f"{NOISE_WHITE_STD:g} through a second-order filter (damping {NOISE_XI:g}, resonance near "
            f"{peak_hz:g} Hz), seeded per patient so the three controllers see the same noise")
    if stds:
        text += (f"; in these records the noise added to the measured BIS has a standard deviation of "
                 f"{np.mean(stds):.2f} BIS on average ({min(stds):.2f} to {max(stds):.2f} over "
                 f"{len(stds)} sessions)")
    return text + "."


def _setting(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return json.dumps(value) if not isinstance(value, (int, str)) else str(value)


def _run_section(info: dict, records: list[SessionRecord]) -> list[str]:
    lines = ["## The run", ""]
    if not info or "error" in info:
        lines += [info.get("error", "No study.json: start, end, jobs and machine are not recorded."), ""]
    else:
        machine = info.get("machine", {})
        wall = info.get("wall_s")
        end = info.get("end") or "(not recorded: interrupted or still running)"
        lines.append(f"- Started {info.get('start')}, ended {end}; wall time "
                     f"{_hms(wall) if wall is not None else 'unknown'}"
                     + (" (interrupted)" if info.get("interrupted") else "") + ".")
        lines.append(f"- {info.get('jobs')} parallel jobs on {machine.get('node', '?')}: "
                     f"{machine.get('processor', '?')}, {machine.get('cpus', '?')} CPUs, "
                     f"{machine.get('system', '?')}, Python {machine.get('python', '?')}; "
                     f"runner: {info.get('runner', '?')}.")
    walls = [r.wall_s for r in records if r.wall_s is not None]
    if walls:
        by_phase = {}
        for r in records:
            if r.wall_s is not None and r.scenario is not None:
                by_phase.setdefault(r.scenario.phase, []).append(r.wall_s)
        lines.append(f"- Session wall times sum to {_hms(sum(walls))}; per session "
                     + ", ".join(f"{phase} {np.mean(v):.1f} s on average ({len(v)})"
                                 for phase, v in sorted(by_phase.items())) + ".")
    statuses = {}
    for r in records:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    lines.append("- Status: " + ", ".join(f"{n} {s}" for s, n in sorted(statuses.items())) + ".")
    lines += ["", "| session | status | wall s | simulated s | problems |", "|---|---|---|---|---|"]
    for r in records:
        simulated = f"{r.scenario.duration_s:g}" if r.scenario is not None else "?"
        wall = f"{r.wall_s:.1f}" if r.wall_s is not None else "?"
        problems = "; ".join(r.problems).replace("|", "/")
        lines.append(f"| {r.name} | {r.status} | {wall} | {simulated} | {problems} |")
    lines.append("")
    return lines


def _hms(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours} h {minutes:02d} min {secs:02d} s" if hours else f"{minutes} min {secs:02d} s"


# --- operator alarms ------------------------------------------------------------------

NO_ALARMS = "no operator alarms"


def session_alarms(folder: Path | None) -> list[AlarmEpisode] | None:
    """The alarm episodes of a session folder's controller.jsonl (None: no readable log)."""
    if folder is None:
        return None
    try:
        return alarm_episodes(Path(folder) / "controller.jsonl")
    except OSError:
        return None


def _priorities(episodes: list[AlarmEpisode]) -> list[str]:
    """The controller's priorities, then any other seen, in the order seen."""
    others = [e.priority for e in episodes if e.priority not in ALARM_PRIORITIES]
    return list(ALARM_PRIORITIES) + list(dict.fromkeys(others))


def _cell(text: str) -> str:
    return str(text).replace("|", "/").replace("\n", " ")


def alarm_episode_table(episodes: list[AlarmEpisode] | None, end_s: float | None = None) -> list[str]:
    """One row per alarm episode: name, priority, raised at, cleared at (or still active
    at end), duration (to end_s, the session's end, for one still active), the raise's text."""
    if episodes is None:
        return ["No controller.jsonl: the operator alarms are not recorded.", ""]
    if not episodes:
        return ["No operator alarms (controller.jsonl has no `alarm` record).", ""]
    lines = ["| alarm | priority | raised at s | cleared at s | duration s | text |",
             "|---|---|---|---|---|---|"]
    for e in episodes:
        duration = e.duration_s(end_s)
        if e.active_at_end:
            cleared = "still active at end"
            duration_text = "-" if duration is None else f"≥ {duration:g} (to the end)"
        else:
            cleared, duration_text = f"{e.cleared_t_s:g}", f"{duration:g}"
        lines.append(f"| {_cell(e.name)} | {_cell(e.priority)} | {e.raised_t_s:g} | {cleared} | "
                     f"{duration_text} | {_cell(e.text) or '-'} |")
    return lines + [""]


def operator_alarms_section(sessions: list[tuple[str, list[AlarmEpisode] | None, bool]],
                            heading: str = "## Operator alarms") -> list[str]:
    """Per session (name, episodes or None for no controller.jsonl, whether it is a
    fault-free baseline), the alarms raised by priority; and study-wide, each alarm's
    count. A study without any says so."""
    lines = [heading, "",
             "The controller's operator alarms: the `alarm` records of each session's "
             "controller.jsonl, an episode from a raise to its clear (tools/records.py "
             "`alarm_episodes`); each session's own report.md lists them one by one. The pump's "
             "own alarms (events.jsonl) are not counted here.", ""]
    known = [(n, e, b) for n, e, b in sessions if e is not None]
    missing = [n for n, e, _ in sessions if e is None]
    every = [x for _, e, _ in known for x in e]
    if not every:
        lines.append(f"**No operator alarms** in any of the {len(known)} sessions with a "
                     f"controller.jsonl (none has an `alarm` record)"
                     + (f"; {len(missing)} without one: {', '.join(missing)}" if missing else "") + ".")
        return lines + [""]
    baselines = any(b for _, _, b in sessions)
    priorities = _priorities(every)
    with_alarms = sum(1 for _, e, _ in known if e)
    lines += [f"{len(every)} alarms raised in {with_alarms} of {len(known)} sessions"
              + (f" ({len(missing)} without a controller.jsonl)" if missing else "") + ".", "",
              "Alarms by session:", "",
              "| session | " + " | ".join(priorities) + " | raised | still active at end |",
              "|---|" + "---|" * (len(priorities) + 2)]
    for name, episodes, baseline in sessions:
        label = name + (" (baseline)" if baseline else "")
        if episodes is None:
            lines.append(f"| {label} | " + " | ".join("-" for _ in priorities)
                         + " | no controller.jsonl | - |")
            continue
        counts = [sum(1 for e in episodes if e.priority == p) for p in priorities]
        active = sum(e.active_at_end for e in episodes)
        lines.append(f"| {label} | " + " | ".join(str(c) for c in counts) + " | "
                     + (str(len(episodes)) if episodes else NO_ALARMS) + f" | {active} |")
    lines += ["", "Alarms study-wide:", ""]
    header = ["alarm", "priority", "raised", "sessions", "still active at end"]
    if baselines:
        header[2:3] = ["raised in fault sessions", "raised in baselines"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    names = sorted({e.name for e in every})
    for alarm in names:
        these = [(e, b) for _, episodes, b in known for e in episodes if e.name == alarm]
        seen = ", ".join(p for p in priorities if any(e.priority == p for e, _ in these))
        sessions_with = sum(1 for _, episodes, _ in known if any(e.name == alarm for e in episodes))
        counts = ([str(sum(1 for _, b in these if not b)), str(sum(1 for _, b in these if b))]
                  if baselines else [str(len(these))])
        lines.append(f"| {_cell(alarm)} | {seen} | " + " | ".join(counts)
                     + f" | {sessions_with} | {sum(e.active_at_end for e, _ in these)} |")
    return lines + [""]


# --- a session's own report -----------------------------------------------------------

SESSION_METRICS = ("IAE", "MDPE", "MDAPE", "WOBBLE", "TV", "Q", "TT", "BIS_NADIR", "ST20")


def _session_end(folder: Path) -> dict | None:
    end, _ = _read_events(folder / "events.jsonl")
    return end


def build_session_report(session_dir: str | Path) -> Path:
    """Write session_dir/report.md from the session's record alone (scenario.toml,
    trend.csv, events.jsonl, controller.jsonl); return its path. What cannot be read
    is said, never a reason to fail."""
    folder = Path(session_dir)
    scenario, problems = None, []
    try:
        scenario = parse_scenario((folder / "scenario.toml").read_text(encoding="utf-8"),
                                  source=str(folder / "scenario.toml"))
    except (OSError, ScenarioError) as error:
        problems.append(f"scenario.toml: {error}")
    end = _session_end(folder)
    name = scenario.name if scenario is not None else folder.name
    lines = [f"# Session {name}", ""]
    if scenario is not None and scenario.description:
        lines += [scenario.description + ".", ""]
    if end is None:
        lines.append("- Status: unknown (no session_end in events.jsonl: interrupted or still running).")
    else:
        wall = end.get("wall_s")
        lines.append(f"- Status: {end.get('status', 'unknown')}"
                     + (f", {wall:.1f} s wall" if isinstance(wall, (int, float)) else "") + ".")
        problems += [str(p) for p in end.get("problems", [])]
    if scenario is not None:
        s = scenario
        patient = f"table patient {s.patient.table}" if s.patient.table is not None else s.patient.kind
        lines.append(f"- {s.duration_s:g} s simulated ({s.phase}); {s.algorithm.name} on {patient}; "
                     f"{s.pump.face} pump, {s.bis.mode} BIS, {s.clock.mode} clock; seed {s.seed}.")
        for i, event in enumerate(s.events):
            params = ", ".join(f"{k} = {v}" for k, v in event.params)
            lines.append(f"- Fault e{i}: `{event.kind}` at {event.t_s:g} s" + (f" ({params})" if params else "")
                         + ".")
    lines += [f"- Problem: {p}" for p in problems]
    lines.append("")

    lines += ["## Figures of merit", "",
              "Recomputed from trend.csv (tools/metrics.py): the measured BIS, the delivered rate; "
              "IAE in BIS·s, TV in mg/min, Q in mg, times in s from the phase's start.", ""]
    try:
        per_phase = metrics_from_trend(folder / "trend.csv",
                                       target=scenario.target_bis if scenario is not None else 50.0)
    except (OSError, ValueError) as error:
        per_phase = {}
        lines += [f"No figures of merit: trend.csv: {error}.", ""]
    if per_phase:
        lines += ["| phase | " + " | ".join(SESSION_METRICS) + " |",
                  "|---|" + "---|" * len(SESSION_METRICS)]
        for phase, values in per_phase.items():
            lines.append(f"| {phase} | " + " | ".join(fmt(values.get(m), m) for m in SESSION_METRICS) + " |")
        lines.append("")

    lines += ["## Operator alarms", "",
              "The controller's `alarm` records in controller.jsonl (rig's clock, s), one row per "
              "episode from its raise to its clear.", ""]
    lines += alarm_episode_table(session_alarms(folder),
                                 scenario.duration_s if scenario is not None else None)
    if (folder / "session.png").exists():
        lines += ["## BIS and infusion", "", "![BIS and infusion rate](session.png)", ""]
    out = folder / "report.md"
    out.write_text("\n".join(lines).rstrip("\n") + "\n", encoding="utf-8")
    return out
