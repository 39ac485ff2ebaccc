"""What a fault did, read from a session's record, and whether that is the outcome
written down for it (a scenario event's `[events.expect]`).

    outcomes = fault_outcomes(scenario, session_dir)      # one FaultOutcome per scenario event
    results = check_expectations(scenario, session_dir)   # one CheckResult per expected item
    failed = [r for r in results if not r.passed]

Used by tests/test_faults.py and by the fault study. Everything comes from
the record alone (trend.csv, events.jsonl, controller.jsonl), so a study can
be re-checked without running it again.

## How each expectation is measured (times in s of simulation time)

A fault's start `t0` and end `t1` are those the rig logged (`fault_start`,
`fault_end` with the event's id e0, e1, ...); a one-off fault (syringe_empty,
syringe_volume) has t1 = t0; a controller_kill ends when the controller is
restarted. The fault's window runs from t0 up to the next event's start, or
t1 + 30 s at most (WINDOW_AFTER_S), that end excluded.

- `detected_by`, `within_s`: each detector's first sign in the window:
  "controller" (controller.jsonl: a BIS sample not fed, a supervisor change
  such as hold_started, alarm_raised:*, pump_silent, emcy:*, a decision other
  than feed/keep/wait_bis, a pump exchange that failed, a port lost, a
  re-initialisation) or "pump" (events.jsonl: an alarm the pump raised).
  `detected_by` passes if that detector gave a sign (FaultOutcome.first_detector
  says who was first); detection time = its first sign's time - t0, and
  `within_s` passes if it (or anyone, when detected_by is not given) noticed
  no later than that.
- `decision`: a supervisor decision kind (controller/supervisor.py KINDS)
  that appears among the non-routine decisions (not feed, keep, wait_bis) from
  t0 to t1 + max(within_s, 5 s) (excluded; within the window); "none": no non-routine
  decision at all (the controller rides through).
- `pump_state`: "infusing" (rate_mg_min > 0 on every trend row) or
  "stopped" (0 on every row) over the settled part of the fault: from
  t0 + within_s (t0 without within_s) to t1, or the 10 s from there for a
  fault shorter than that or a one-off.
- `alarms`: every alarm named was raised by the pump in the window (pump
  alarm names in lower case: occlusion, empty, near_empty, comms_lost,
  fault); `[]`: none was.
- `recovered_within_s`: from t1, the first tick at which the supervisor fed
  the algorithm and the pump delivered the rate it decided (within
  0.05 mg/min + 2 %), no later than this.
- `operator_alarms`: every alarm named was raised by the controller (its
  `alarm` records: bis_lost, bis_stale, manual_control, ...) in the window;
  `manual_control` no later than manual_after_s (300 s) after t0.
- `loss_rate_bounded`: a BIS loss never raises the dose: the delivered rate
  strictly between t0 and t1 (at t1 the fault is over and BIS may be back) is
  never above the highest rate delivered from t0 - 60 s to t0 (the rate in
  force as the loss began included), plus one step of the pump's rate
  resolution.
- `record_complete`: trend.csv has one row per second from 0 to the end,
  events.jsonl and controller.jsonl parse line by line, the rig logged its
  end and the fault's start (and end, for a fault with a duration).

Controller times: the controller's log is on the rig's clock (the clock
channel, protocol/spec/clock.md), a restarted controller's too, so every time
here is the rig's; the entries of each run after a `controller_kill` restart
carry `run` (1, 2, ...).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from controller.supervisor import KINDS, SupervisorSettings
from tools.records import read_trend
from tools.scenario import Event, Scenario

ROUTINE_DECISIONS = ("feed", "keep", "wait_bis")
DECISION_KINDS = KINDS
LOOKBACK_S = SupervisorSettings().fallback_lookback_s
MANUAL_AFTER_S = SupervisorSettings().manual_after_s
DETECTORS = ("controller", "pump")
PUMP_STATES = ("infusing", "stopped")
WINDOW_AFTER_S = 30.0
SETTLED_SPAN_S = 10.0
DECISION_GRACE_S = 5.0
RATE_TOLERANCE_MG_MIN = 0.05
RATE_TOLERANCE_REL = 0.02
# supervisor changes that are a return to normal, not a sign of the fault
_RECOVERY_CHANGES = ("bis_recovered", "pump_heard_again")


@dataclass(frozen=True)
class CheckResult:
    index: int              # the event's index in scenario.events (its rig id is e<index>)
    kind: str
    t_s: float
    check: str              # detected_by, within_s, decision, pump_state, alarms, recovered_within_s, ...
    expected: object
    observed: object
    passed: bool
    detail: str = ""

    def line(self) -> str:
        mark = "pass" if self.passed else "FAIL"
        text = f"{mark} e{self.index} {self.kind} at {self.t_s:g} s: {self.check} expected {self.expected!r}, " \
               f"observed {self.observed!r}"
        return text + (f" ({self.detail})" if self.detail else "")


@dataclass(frozen=True)
class FaultOutcome:
    index: int
    kind: str
    t_s: float                        # scheduled
    started_t_s: float | None         # as the rig logged it
    ended_t_s: float | None
    detections: dict = field(default_factory=dict)   # detector -> (delay_s, what)
    first_detector: str | None = None
    decisions: tuple[str, ...] = ()   # non-routine decision kinds, in order of first appearance
    decision_times: dict = field(default_factory=dict)   # kind -> first time after t0, s
    alarms: tuple[str, ...] = ()      # raised by the pump in the window
    pump_rates: tuple[float, ...] = ()   # delivered rate over the settled part
    pump_state: str | None = None     # infusing, stopped, mixed (None: no rows)
    recovered_s: float | None = None  # after t1
    fault_counts: dict = field(default_factory=dict)  # what the fault did (its fault_end)
    operator_alarms: dict = field(default_factory=dict)   # controller alarm -> first raised, s after t0
    loss_rate_max: float | None = None     # highest delivered rate in (t0, t1)
    before_rate_max: float | None = None   # highest delivered rate in [t0 - LOOKBACK_S, t0]
    record_complete: bool = False
    record_problems: tuple[str, ...] = ()

    def detection_s(self, detector: str | None = None) -> float | None:
        if detector is None:
            delays = [d for d, _ in self.detections.values()]
            return min(delays) if delays else None
        found = self.detections.get(detector)
        return None if found is None else found[0]


# --- reading the record -----------------------------------------------------------------

@dataclass
class Record:
    trend: dict
    events: list[dict]
    controller: list[dict]        # on the rig's clock (see the module docstring)
    problems: list[str]


def _json_lines(path: Path, problems: list[str]) -> list[dict]:
    if not path.exists():
        problems.append(f"{path.name} is missing")
        return []
    records = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except ValueError:
            problems.append(f"{path.name} line {number} is not JSON")
    return records


def read_record(session_dir: Path) -> Record:
    session_dir = Path(session_dir)
    problems: list[str] = []
    try:
        trend = read_trend(session_dir / "trend.csv")
    except (OSError, ValueError) as error:
        problems.append(f"trend.csv: {error}")
        trend = {}
    events = _json_lines(session_dir / "events.jsonl", problems)
    controller = _json_lines(session_dir / "controller.jsonl", problems)
    runs = -1
    for entry in controller:
        if entry.get("kind") == "controller_start":
            runs += 1
        if runs > 0:
            entry["run"] = runs
    return Record(trend, events, controller, problems)


# --- measuring -------------------------------------------------------------------------

def _in(t, low, high) -> bool:
    return isinstance(t, (int, float)) and low <= t < high


def _controller_sign(entry: dict) -> str | None:
    kind = entry.get("kind")
    if kind == "sample" and entry.get("fed") is False:
        return "sample not fed (" + ", ".join(entry.get("reasons") or ()) + ")"
    if kind == "event":
        change = str(entry.get("event"))
        if change in _RECOVERY_CHANGES or change.startswith("alarm_cleared"):
            return None
        return f"supervisor: {change}"
    if kind == "decision" and entry.get("decision") not in ROUTINE_DECISIONS:
        return f"decision {entry.get('decision')}"
    if kind in ("command", "keep_alive") and entry.get("ok") is False:
        return f"{kind} failed"
    if kind in ("port_lost", "reinitialise", "bis_clock_reset"):
        return kind
    return None


def _pump_state(rates: list[float]) -> str | None:
    if not rates:
        return None
    if all(r > 0 for r in rates):
        return "infusing"
    if all(r == 0 for r in rates):
        return "stopped"
    return "mixed"


def _fault_events(events: list[dict], fault_id: str) -> tuple[dict | None, dict | None]:
    start = next((e for e in events if e.get("kind") == "fault_start" and e.get("id") == fault_id), None)
    end = next((e for e in events if e.get("kind") == "fault_end" and e.get("id") == fault_id), None)
    return start, end


def _record_complete(scenario: Scenario, record: Record, event: Event, start, end) -> list[str]:
    problems = list(record.problems)
    t = record.trend.get("t_s")
    if t is not None:
        wanted = int(scenario.duration_s)
        rows = [float(x) for x in t]
        if rows != [float(k) for k in range(wanted)]:
            missing = wanted - len(rows)
            problems.append(f"trend.csv has {len(rows)} rows for {wanted} s"
                            + (f" ({missing} missing)" if missing > 0 else " (not one per second)"))
    if not any(e.get("kind") == "rig_end" for e in record.events):
        problems.append("the rig did not log its end")
    if start is None:
        problems.append(f"no fault_start for e{scenario.events.index(event)}")
    if event.end_s is not None and end is None:
        problems.append(f"no fault_end for e{scenario.events.index(event)}")
    return problems


def fault_outcomes(scenario: Scenario, session_dir: Path) -> list[FaultOutcome]:
    record = read_record(session_dir)
    return [_outcome(scenario, record, i) for i in range(len(scenario.events))]


def _outcome(scenario: Scenario, record: Record, index: int) -> FaultOutcome:
    event = scenario.events[index]
    expect = event.expect
    start, end = _fault_events(record.events, f"e{index}")
    t0 = start["t_s"] if start else event.t_s
    if end is not None:
        t1 = end["t_s"]
    elif event.kind == "controller_kill" and event.param("restart_after_s") is not None:
        t1 = t0 + event.param("restart_after_s")
    else:
        t1 = event.end_s if event.end_s is not None else t0
    later = [e.t_s for e in scenario.events[index + 1:] if e.t_s > event.t_s]
    window_end = min([t1 + WINDOW_AFTER_S, *later])
    within = expect.within_s if expect and expect.within_s else None

    detections: dict = {}
    for entry in record.controller:
        if "controller" in detections:
            break
        if _in(entry.get("t_s"), t0, window_end):
            what = _controller_sign(entry)
            if what:
                detections["controller"] = (entry["t_s"] - t0, what)
    alarms = []
    for entry in record.events:
        if entry.get("kind") == "alarm_raised" and _in(entry.get("t_s"), t0, window_end):
            name = str(entry.get("alarm", "")).lower()
            if "pump" not in detections:
                detections["pump"] = (entry["t_s"] - t0, f"alarm {name}")
            if name not in alarms:
                alarms.append(name)
    first = min(detections, key=lambda k: detections[k][0]) if detections else None
    operator = {}
    for entry in record.controller:
        if (entry.get("kind") == "alarm" and entry.get("state") == "raised"
                and _in(entry.get("t_s"), t0, window_end) and entry.get("name") not in operator):
            operator[entry.get("name")] = entry["t_s"] - t0

    decision_end = min(window_end, t1 + max(within or 0.0, DECISION_GRACE_S))
    decisions, decision_times = [], {}
    by_tick: dict[int, dict] = {}
    for entry in record.controller:
        if entry.get("kind") != "decision" or not isinstance(entry.get("t_s"), (int, float)):
            continue
        by_tick[int(math.floor(entry["t_s"] + 1e-9))] = entry
        kind = entry.get("decision")
        if _in(entry["t_s"], t0, decision_end) and kind not in ROUTINE_DECISIONS and kind not in decisions:
            decisions.append(kind)
            decision_times[kind] = entry["t_s"] - t0

    settled_from = t0 + (within or 0.0)
    settled_to = t1 if t1 - settled_from >= 1.0 else settled_from + SETTLED_SPAN_S
    rates = []
    t_col, rate_col = record.trend.get("t_s"), record.trend.get("rate_mg_min")
    rate_at = {}
    if t_col is not None and rate_col is not None:
        rate_at = {int(t): float(r) for t, r in zip(t_col, rate_col)}
        rates = [rate_at[t] for t in sorted(rate_at) if settled_from <= t < settled_to]
    during = [r for t, r in rate_at.items() if t0 < t < t1]
    before = [r for t, r in rate_at.items() if t0 - LOOKBACK_S <= t <= t0]

    recovered = None
    for tick in sorted(k for k in by_tick if k >= t1):
        decision = by_tick[tick]
        rate = rate_at.get(tick)
        if decision.get("decision") != "feed" or rate is None:
            continue
        decided = float(decision.get("rate_mg_min", math.nan))
        if abs(rate - decided) <= RATE_TOLERANCE_MG_MIN + RATE_TOLERANCE_REL * abs(decided):
            recovered = tick - t1
            break

    problems = _record_complete(scenario, record, event, start, end)
    return FaultOutcome(
        index=index, kind=event.kind, t_s=event.t_s, started_t_s=start["t_s"] if start else None,
        ended_t_s=end["t_s"] if end else None, detections=detections, first_detector=first,
        decisions=tuple(decisions), decision_times=decision_times, alarms=tuple(alarms),
        pump_rates=tuple(rates), pump_state=_pump_state(rates), recovered_s=recovered,
        fault_counts=dict(end.get("counts", {})) if end else {},
        operator_alarms=operator, loss_rate_max=max(during) if during else None,
        before_rate_max=max(before) if before else None,
        record_complete=not problems, record_problems=tuple(problems))


# --- checking ---------------------------------------------------------------------------

def rate_quantum_mg_min(scenario: Scenario) -> float:
    """One step of the scenario's pump rate resolution, in mg/min."""
    return scenario.pump.rate_resolution_ml_h * scenario.pump.concentration_mg_ml / 60.0


def check_expectations(scenario: Scenario, session_dir: Path) -> list[CheckResult]:
    """One CheckResult per expected item of every scenario event with an `expect`."""
    record = read_record(session_dir)
    results = []
    for index, event in enumerate(scenario.events):
        if event.expect is not None:
            results += check_outcome(event, _outcome(scenario, record, index), rate_quantum_mg_min(scenario))
    return results


def check_outcome(event: Event, outcome: FaultOutcome, rate_quantum_mg_min: float = 0.0) -> list[CheckResult]:
    x = event.expect
    out = []

    def add(check, expected, observed, passed, detail=""):
        out.append(CheckResult(outcome.index, event.kind, event.t_s, check, expected, observed,
                               bool(passed), detail))

    if x.detected_by is not None:
        if x.detected_by not in DETECTORS:
            add("detected_by", x.detected_by, outcome.first_detector, False,
                f"unknown detector; accepted: {', '.join(DETECTORS)}")
        else:
            found = outcome.detections.get(x.detected_by)
            add("detected_by", x.detected_by, outcome.first_detector, found is not None,
                f"{x.detected_by}: {found[1]} after {found[0]:g} s" if found else
                f"no sign from the {x.detected_by}; signs: {_signs(outcome)}")
    if x.within_s is not None:
        delay = outcome.detection_s(x.detected_by if x.detected_by in DETECTORS else None)
        add("within_s", x.within_s, delay, delay is not None and delay <= x.within_s + 1e-9,
            _signs(outcome))
    if x.decision is not None:
        if x.decision == "none":
            add("decision", "none", list(outcome.decisions), not outcome.decisions)
        elif x.decision not in DECISION_KINDS:
            add("decision", x.decision, list(outcome.decisions), False,
                f"unknown decision; accepted: {', '.join(DECISION_KINDS)}, none")
        else:
            t = outcome.decision_times.get(x.decision)
            add("decision", x.decision, list(outcome.decisions), x.decision in outcome.decisions,
                f"first at +{t:g} s" if t is not None else "")
    if x.pump_state is not None:
        if x.pump_state not in PUMP_STATES:
            add("pump_state", x.pump_state, outcome.pump_state, False,
                f"unknown state; accepted: {', '.join(PUMP_STATES)}")
        else:
            rates = outcome.pump_rates
            span = f"{len(rates)} rows, rate {min(rates):.3g}..{max(rates):.3g} mg/min" if rates else "no rows"
            add("pump_state", x.pump_state, outcome.pump_state, outcome.pump_state == x.pump_state, span)
    if x.alarms is not None:
        wanted = [_alarm_name(a) for a in x.alarms]
        if not wanted:
            add("alarms", [], list(outcome.alarms), not outcome.alarms)
        else:
            missing = [a for a in wanted if a not in outcome.alarms]
            add("alarms", wanted, list(outcome.alarms), not missing,
                f"missing {', '.join(missing)}" if missing else "")
    if x.recovered_within_s is not None:
        r = outcome.recovered_s
        add("recovered_within_s", x.recovered_within_s, r, r is not None and r <= x.recovered_within_s + 1e-9)
    if x.operator_alarms is not None:
        raised = outcome.operator_alarms
        missing = [a for a in x.operator_alarms if a not in raised]
        late = [a for a in x.operator_alarms if a == "manual_control" and a in raised
                and raised[a] > MANUAL_AFTER_S + 1.0]
        notes = [f"missing {', '.join(missing)}"] if missing else []
        if late:
            notes.append(f"manual_control at +{raised['manual_control']:g} s (> {MANUAL_AFTER_S:g})")
        notes.append(", ".join(f"{a} +{d:g} s" for a, d in raised.items()))
        add("operator_alarms", list(x.operator_alarms), sorted(raised), not missing and not late,
            "; ".join(notes))
    if x.loss_rate_bounded is not None:
        during, before = outcome.loss_rate_max, outcome.before_rate_max
        bounded = during is None or (before is not None and during <= before + rate_quantum_mg_min + 1e-9)
        add("loss_rate_bounded", x.loss_rate_bounded, bounded, bounded == x.loss_rate_bounded,
            f"highest {during} mg/min during the loss, {before} in the {LOOKBACK_S:g} s before")
    if x.record_complete is not None:
        add("record_complete", x.record_complete, outcome.record_complete,
            outcome.record_complete == x.record_complete, "; ".join(outcome.record_problems))
    return out


def _alarm_name(name: str) -> str:
    return name.strip().lower()


def _signs(outcome: FaultOutcome) -> str:
    if not outcome.detections:
        return "nobody noticed"
    return "; ".join(f"{who}: {what} after {delay:g} s" for who, (delay, what) in outcome.detections.items())
