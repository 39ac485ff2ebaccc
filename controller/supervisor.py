"""The safety supervisor: between the algorithm and the pump, no I/O, no clock.

Per control cycle the loop asks it three things:

    checks = supervisor.check_samples(samples, t_s)    # the cycle's BIS samples
    # the loop feeds the algorithm the samples whose check.fed (starting it from
    # check.start_from_mg_min when that is set: bumpless)
    decision = supervisor.decide(t_s, algorithm_rate_mg_min, pump_observation)
    # the loop commands decision.rate_mg_min once, then tells what the pump took:
    supervisor.delivered(t_s, rate_mg_min)

Before the first cycle `start(t_s, pump_rate_mg_min, ...)` says what the pump
is doing (bumpless start) and hands over a saved state (`state()` /
`restore()`, the state file of `hil controller --state`).

Time is the loop's clock time in s. The rules, with their settings
(SupervisorSettings; controller/README.md, "Supervisor", says why each
default):

1. A sample reaches the algorithm only if BIS is a number in [0, 100], the
   sensor is on (BIS computed), no lead is off, no artifact is flagged
   (`reject_artifact`), SQI >= `min_sqi_pct`, and it is fresh: no older than
   `max_sample_age_s` (by its arrival time, and by its own stamp against the
   newest sample of the cycle: a backlog is old), its stamp and sequence
   advance ("repeated": a frozen monitor resending its last frame), and its
   BIS, SQI and EMG are not all unchanged for `frozen_after_s` ("frozen").
2. No valid BIS since the last one: up to `hold_s` the rate is kept ("keep");
   from `hold_s` it is still kept and said ("hold", alarm bis_lost); from
   `fallback_after_s` the rate is the time-weighted mean of what was delivered
   in the `fallback_lookback_s` before the loss, never above
   `fallback_max_mg_min` (`fallback="rate"`), or 0 (`fallback="stop"`)
   ("fallback"); from `manual_after_s` no new rate is set, the last one is
   kept and a high alarm asks for manual control ("manual"). The loss is
   counted from the last valid sample (from the start when there was none).
   A return after a fallback or manual control is used only after
   `resume_after_s` of valid samples ("resuming"), and the algorithm starts
   again from the delivered rate (bumpless). Before the first valid sample
   the rate is the one the pump was delivering at start ("wait_bis": 0 for a
   new anaesthetic: none is started without a monitor).
3. A pump alarm (or an EMCY) stops rate increases: while one is active the
   rate is capped at the last accepted rate (the rate decided at the newest
   tick with no alarm active that is no later than the pump was last heard),
   or at 0 for `zero_rate_alarms` ("alarm_cap"): the pump has stopped itself,
   and while it is stopped the samples are not fed (the algorithm keeps its
   state and goes on from it when the pump can run again). `advisory_alarms`
   (near empty, battery low) are told to the operator and change no rate.
4. A pump not heard for `pump_silent_after_s` is silent: rates are capped at
   the last accepted rate and the loop is asked to re-initialise it, at once
   and every `reinitialise_every_s` ("pump_silent", alarm pump_lost).
5. The algorithm's output is bounded again: a non-finite value is ignored
   (the rate is kept), anything else clipped to [0, rate_max_mg_min], and to
   the pump's own maximum when it told one at start (`pump_rate_max_mg_min`)
   ("bounded").

`decide` returns one Decision per cycle: `kind` names the rule that set the
rate (priority as in KINDS), `conditions` all the rules in force, `changes`
what changed, `operator_alarms` the alarm transitions (OperatorAlarm records
for the log: IEC 60601-1-8 priorities).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from controller.bis_sample import BisSample

FALLBACKS = ("rate", "stop")
# Decision kinds, highest priority first (the kind is the first that applies).
KINDS = ("pump_silent", "alarm_cap", "bounded", "manual", "fallback", "hold", "resuming", "restarting",
         "feed", "keep", "wait_bis")
# mg/min: what the pump took is taken as the rate asked for within this (its quantization and
# minimum rate, not a cap)
RATE_TOLERANCE_MG_MIN = 0.02
# Alarm names the drivers report (lower case), as the loop's adapters normalise them.
ZERO_RATE_ALARMS = ("occlusion", "empty", "air_in_line", "fault")
ADVISORY_ALARMS = ("near_empty", "battery_low")
# The default sample age limit by BIS mode: 5 frames (binary, 1 s) or 2 lines (ASCII, 5 s).
MAX_SAMPLE_AGE_S = {"binary": 5.0, "ascii": 10.0}
STATE_FORMAT = "tiva-hil-supervisor-state"
STATE_VERSION = 1
# Operator alarms (name -> priority), IEC 60601-1-8: high = act now, medium = act soon,
# low = be aware.
ALARM_PRIORITIES = {"bis_lost": "high", "pump_lost": "high", "manual_control": "high",
                    "bis_stale": "medium", "sqi_low": "medium", "infusion_restarted": "medium",
                    "syringe_near_empty": "low", "pump_battery_low": "low"}
_PUMP_ALARM_NAMES = {"near_empty": "syringe_near_empty", "battery_low": "pump_battery_low"}


@dataclass(frozen=True)
class SupervisorSettings:
    """Thresholds of the supervisor; times are clock s, rates mg/min."""

    rate_max_mg_min: float = 50.0          # the paper's pump range [0, 50]
    min_sqi_pct: float = 50.0              # below: the reading is not used (BIS Vista shows BIS greyed below 50)
    reject_artifact: bool = True           # a sample flagged with an artifact is not used
    max_sample_age_s: float | None = None  # None: by BIS mode, 5 s binary, 10 s ASCII (MAX_SAMPLE_AGE_S)
    frozen_after_s: float = 30.0           # BIS, SQI and EMG unchanged this long: a frozen monitor
    hold_s: float = 15.0                   # 3 ASCII lines (5 s) or 15 binary frames missed: say so
    fallback_after_s: float = 60.0         # no valid BIS for a minute: fall back
    fallback: str = "rate"                 # "rate": the recent delivered rate, capped; "stop": 0
    fallback_max_mg_min: float = 30.0      # above the maintenance rates of the paper's patients (20-27 at BIS 50), below induction rates
    fallback_lookback_s: float = 60.0      # the fallback rate is the mean delivered in this window before the loss
    manual_after_s: float = 300.0          # no valid BIS for 5 min: hand over to a person
    resume_after_s: float = 15.0           # valid BIS this long after a fallback before control resumes
    pump_silent_after_s: float = 3.0       # 3 heartbeats (1 s) missed; the pump's own watch of us is 3 s too
    reinitialise_every_s: float = 5.0      # while silent, ask for a re-initialisation this often
    zero_rate_alarms: tuple[str, ...] = ZERO_RATE_ALARMS
    advisory_alarms: tuple[str, ...] = ADVISORY_ALARMS   # told to the operator, no rate change
    acknowledge_alarms: tuple[str, ...] = ("comms_lost",)  # alarms the controller clears itself (its own link)
    acknowledge_every_s: float = 5.0       # at most one acknowledgement request this often

    def __post_init__(self):
        def number(name, low=None, low_inclusive=True, high=None):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"supervisor setting {name} must be a finite number, got {value!r}")
            if low is not None and (value < low if low_inclusive else value <= low):
                raise ValueError(f"supervisor setting {name} must be {'>=' if low_inclusive else '>'} "
                                 f"{low}, got {value!r}")
            if high is not None and value > high:
                raise ValueError(f"supervisor setting {name} must be <= {high}, got {value!r}")

        def not_before(name, earlier):
            if getattr(self, name) < getattr(self, earlier):
                raise ValueError(f"supervisor setting {name} ({getattr(self, name)!r}) must be "
                                 f">= {earlier} ({getattr(self, earlier)!r})")

        number("rate_max_mg_min", 0, low_inclusive=False)
        number("min_sqi_pct", 0, high=100)
        if self.max_sample_age_s is not None:
            number("max_sample_age_s", 0, low_inclusive=False)
        number("frozen_after_s", 0, low_inclusive=False)
        number("hold_s", 0, low_inclusive=False)
        number("fallback_after_s", 0, low_inclusive=False)
        not_before("fallback_after_s", "hold_s")
        number("manual_after_s", 0, low_inclusive=False)
        not_before("manual_after_s", "fallback_after_s")
        number("resume_after_s", 0)
        if self.fallback not in FALLBACKS:
            raise ValueError(f"supervisor setting fallback must be one of {', '.join(FALLBACKS)}, "
                             f"got {self.fallback!r}")
        number("fallback_max_mg_min", 0, high=self.rate_max_mg_min)
        number("fallback_lookback_s", 0, low_inclusive=False)
        number("pump_silent_after_s", 0, low_inclusive=False)
        number("reinitialise_every_s", 0, low_inclusive=False)
        number("acknowledge_every_s", 0, low_inclusive=False)
        if not isinstance(self.reject_artifact, bool):
            raise ValueError(f"supervisor setting reject_artifact must be true or false, "
                             f"got {self.reject_artifact!r}")
        for name in ("zero_rate_alarms", "advisory_alarms", "acknowledge_alarms"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(v, str) for v in value):
                raise ValueError(f"supervisor setting {name} must be a list of alarm names, got {value!r}")
            object.__setattr__(self, name, tuple(value))


def supervisor_settings_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(SupervisorSettings)]


@dataclass(frozen=True)
class SampleCheck:
    """Whether a sample may reach the algorithm, and why not."""

    t_s: float
    fed: bool
    reasons: tuple[str, ...] = ()      # bis_invalid, time_invalid, sensor_off, lead_off, artifact, sqi_low,
    #                                    stale, repeated, frozen; resuming, manual (valid, not used yet)
    age_s: float = 0.0                 # how old the reading is at t_s
    start_from_mg_min: float | None = None   # fed, and the algorithm starts from this rate (bumpless)


@dataclass(frozen=True)
class PumpObservation:
    """What the pump driver knows at a tick, normalised by the loop.

    t_s: clock time of the last exchange attempted with the pump (CAN: this
    SYNC; Asena: the last cycle); last_heard_t_s: clock time the pump was last
    heard (heartbeat, reply), None if never since start-up.
    """

    t_s: float
    last_heard_t_s: float | None
    alarms: frozenset[str] = frozenset()         # active alarms, lower-case names
    emcy_alarms: frozenset[str] = frozenset()    # alarms implied by EMCYs received since the last tick
    emcy_codes: tuple[int, ...] = ()             # their codes, for the report


@dataclass(frozen=True)
class OperatorAlarm:
    """An alarm raised or cleared for the person at the bedside (a log record of kind "alarm")."""

    name: str
    priority: str                      # high, medium, low (IEC 60601-1-8)
    state: str                         # raised, cleared
    t_s: float
    text: str

    def record(self) -> dict:
        return {"name": self.name, "priority": self.priority, "state": self.state, "text": self.text}


@dataclass(frozen=True)
class Decision:
    t_s: float
    kind: str                          # one of KINDS
    rate_mg_min: float                 # what the loop commands now
    reason: str
    algorithm_rate_mg_min: float | None = None   # the algorithm's output this tick, as it came
    conditions: tuple[str, ...] = ()   # every rule in force
    changes: tuple[str, ...] = ()      # transitions this tick
    alarms: tuple[str, ...] = ()       # active pump alarms
    reinitialise: bool = False         # the loop should re-initialise the pump now
    acknowledge: bool = False          # the loop should acknowledge the pump's alarms now
    operator_alarms: tuple[OperatorAlarm, ...] = ()   # raised / cleared this tick

    def record(self) -> dict:
        # field by field, not dataclasses.asdict (a deep copy, a tick's largest log
        # cost); the alarms have their own records
        return {name: getattr(self, name) for name in _DECISION_FIELDS}


_DECISION_FIELDS = tuple(f.name for f in dataclasses.fields(Decision) if f.name != "operator_alarms")
_TIME_FIELDS = ("_start_t_s", "_last_valid_t_s", "_valid_since_t_s", "_last_reinit_t_s",
                "_last_ack_t_s", "_frozen_since_t_s")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _valid_bis(value) -> bool:
    return _number(value) and 0.0 <= value <= 100.0


def mean_rate(history: list[tuple[float, float]], start_s: float, end_s: float) -> float:
    """Time-weighted mean of a piecewise-constant rate (change points (t, rate), oldest
    first) over [start_s, end_s]; the rate at end_s when the window is empty."""
    if not history:
        return 0.0
    first_t = max(start_s, history[0][0])
    if end_s <= first_t:
        return next((r for t, r in reversed(history) if t <= end_s), history[0][1])
    total = 0.0
    for i, (t, rate) in enumerate(history):
        t_next = history[i + 1][0] if i + 1 < len(history) else math.inf
        lo, hi = max(t, start_s), min(t_next, end_s)
        if hi > lo:
            total += rate * (hi - lo)
    return total / (end_s - first_t)


class Supervisor:
    def __init__(self, settings: SupervisorSettings | None = None, bis_mode: str = "binary"):
        self.settings = settings or SupervisorSettings()
        if bis_mode not in MAX_SAMPLE_AGE_S:
            raise ValueError(f"bis_mode must be one of {', '.join(MAX_SAMPLE_AGE_S)}, got {bis_mode!r}")
        self.bis_mode = bis_mode
        s = self.settings
        self.max_sample_age_s = (s.max_sample_age_s if s.max_sample_age_s is not None
                                 else MAX_SAMPLE_AGE_S[bis_mode])
        self.rate_max_mg_min = s.rate_max_mg_min      # lowered to the pump's own maximum at start()
        self.reset()

    def reset(self) -> None:
        self._t_prev_s: float | None = None       # last time seen
        self._start_t_s: float | None = None
        self._last_valid_t_s: float | None = None  # arrival time of the last valid sample
        self._valid_since_t_s: float | None = None  # the current run of valid samples began then
        self._last_reject: tuple[str, ...] = ()
        # wait_bis, ok, hold, fallback, manual, resuming (BIS back, not used yet), manual_start (a
        # stopped pump, no rate known), restarting (a stopped pump being restarted)
        self._bis_state = "wait_bis"
        self._loss_state = "fallback"              # what "resuming" goes back to if BIS is lost again
        self._bis_rate = 0.0                       # the rate from the BIS side, before pump caps
        self._bumpless = False                     # the next fed sample starts the algorithm from the rate
        self.rate_mg_min = 0.0                     # the last rate decided
        self.delivered_mg_min = 0.0                # the last rate the pump took
        self._delivered: list[tuple[float, float]] = []   # change points of the delivered rate
        # freshness
        self._prev_stamp: float | None = None
        self._prev_seq: int | None = None
        self._frozen_key: tuple | None = None
        self._frozen_since_t_s: float | None = None
        # pump side: (t_s, rate) decided with no alarm active, oldest first: the rate the pump
        # last accepted is the newest one decided no later than it was last heard.
        self._alarm_free: list[tuple[float, float]] = []
        self._accepted_rate = 0.0
        self._alarms: frozenset[str] = frozenset()
        self._silent = False
        self._last_reinit_t_s: float | None = None
        self._last_ack_t_s: float | None = None
        self._pending_changes: list[str] = []
        self._operator: dict[str, OperatorAlarm] = {}     # raised now, by name
        self._pending_alarms: list[OperatorAlarm] = []
        self.counts = {kind: 0 for kind in KINDS}
        self.rejected = 0

    # -- start ------------------------------------------------------------------------
    def start(self, t_s: float, pump_rate_mg_min: float = 0.0, pump_infusing: bool = False,
              pump_stopped_by_alarm: bool = False, resume_rate_mg_min: float | None = None,
              pump_rate_max_mg_min: float | None = None) -> list[str]:
        """What the pump does as the controller starts (after restore() if there was a
        state): the rate to start from. Returns what was decided, for the log.

        Bumpless (the algorithm starts from the rate at its first sample) when the pump
        is infusing, a state was taken over, or a stopped pump is restarted; a pump idle
        at 0 with no alarm and no state is a new anaesthetic, and the algorithm starts
        as designed (its first output is the induction's first rate)."""
        self._rebase(t_s)
        self._start_t_s = t_s
        notes = []
        if _number(pump_rate_max_mg_min) and 0 < pump_rate_max_mg_min < self.rate_max_mg_min:
            self.rate_max_mg_min = float(pump_rate_max_mg_min)
            notes.append(f"rates capped at the pump's maximum {self.rate_max_mg_min:g} mg/min")
        restored = bool(self._delivered)
        restored_rate = self.delivered_mg_min if restored else None
        if pump_stopped_by_alarm and resume_rate_mg_min is None and not restored_rate:
            rate = 0.0
            self._bis_state = "manual_start"
            self._raise("manual_control", t_s, "the pump stopped itself while the controller was away "
                        "and no state says at what rate: start the infusion by hand, or restart the "
                        "controller with --resume-rate MG_MIN")
            notes.append("pump stopped, no state: manual control")
        elif pump_stopped_by_alarm:
            rate = resume_rate_mg_min if resume_rate_mg_min is not None else restored_rate
            source = "--resume-rate" if resume_rate_mg_min is not None else "the saved state"
            self._raise("infusion_restarted", t_s, f"the pump had stopped itself; infusion restarted at "
                        f"{rate:g} mg/min ({source})")
            notes.append(f"pump stopped: restarting at {rate:g} mg/min from {source}")
            self._bis_state = "restarting"       # until the pump takes that rate
        else:
            rate = pump_rate_mg_min if pump_infusing else 0.0
            if pump_infusing or restored:
                notes.append(f"bumpless start from the pump's rate {rate:g} mg/min")
            else:
                notes.append("the pump is idle: a new anaesthetic")
        rate = min(self.rate_max_mg_min, max(0.0, float(rate)))
        self._bis_rate = self.rate_mg_min = rate
        # the rate the pump holds (or is told at once) is the accepted one: no bump under a cap
        self._accepted_rate = rate if not pump_stopped_by_alarm else 0.0
        self._record_delivered(t_s, rate)
        self._bumpless = pump_infusing or restored
        return notes

    # -- rule 1 -----------------------------------------------------------------------
    def check_sample(self, sample: BisSample, t_s: float | None = None) -> SampleCheck:
        """One sample (see check_samples); t_s: clock time now (default: the sample's own)."""
        return self.check_samples([sample], sample.t_s if t_s is None else t_s)[0]

    def check_samples(self, samples: list[BisSample], t_s: float) -> list[SampleCheck]:
        """May these samples (one cycle's, oldest first) reach the algorithm at clock time t_s?"""
        self._rebase(t_s)
        newest = samples[-1] if samples else None
        return [self._check(sample, t_s, newest) for sample in samples]

    def _check(self, sample: BisSample, t_s: float, newest: BisSample) -> SampleCheck:
        s = self.settings
        reasons = []
        if not _valid_bis(sample.bis):
            reasons.append("bis_invalid")
        if not _number(sample.t_s):
            reasons.append("time_invalid")
        if not sample.sensor_ok:
            reasons.append("sensor_off")
        if sample.lead_off:
            reasons.append("lead_off")
        if s.reject_artifact and sample.artifact:
            reasons.append("artifact")
        sqi = sample.sqi_pct
        if not (_number(sqi) and sqi >= s.min_sqi_pct):
            reasons.append("sqi_low")
        # freshness: arrival age, and the age its stamp gives against the cycle's newest
        arrival = sample.arrival_t_s if _number(sample.arrival_t_s) else t_s
        age = t_s - arrival
        if newest is not sample and _number(newest.t_s) and _number(sample.t_s):
            newest_arrival = newest.arrival_t_s if _number(newest.arrival_t_s) else t_s
            behind = newest.t_s - sample.t_s
            if behind > 0:
                age = max(age, behind + t_s - newest_arrival)
        if age > self.max_sample_age_s:
            reasons.append("stale")
        if _number(sample.t_s) and (sample.t_s == self._prev_stamp or (
                sample.source_seq is not None and sample.source_seq == self._prev_seq)):
            reasons.append("repeated")
        key = (sample.bis, sample.sqi_pct, sample.emg_db)
        if sample.bis is not None and key == self._frozen_key:
            if arrival - self._frozen_since_t_s >= s.frozen_after_s:
                reasons.append("frozen")
        else:
            self._frozen_key, self._frozen_since_t_s = key, arrival
        if _number(sample.t_s):
            self._prev_stamp = sample.t_s
        self._prev_seq = sample.source_seq

        self._sample_alarms(reasons, sqi, t_s)
        if reasons:
            self._last_reject = tuple(reasons)
            self.rejected += 1
            self._valid_since_t_s = None
            return SampleCheck(t_s, False, tuple(reasons), age)
        # valid: a run of valid samples starts here if the last one was a loss ago
        if (self._valid_since_t_s is None or self._last_valid_t_s is None
                or t_s - self._last_valid_t_s >= s.hold_s):
            self._valid_since_t_s = t_s
        self._last_valid_t_s = t_s
        self._clear("bis_lost", t_s)
        if self._bis_state in ("manual_start", "restarting"):
            return SampleCheck(t_s, False, ("manual" if self._bis_state == "manual_start" else "restarting",), age)
        if self._pump_stopped:
            # the pump stopped itself (occlusion, empty, ...): not a cap to learn from; the
            # algorithm is kept as it was and goes on from there when the pump can run again
            return SampleCheck(t_s, False, ("pump_stopped",), age)
        if self._bis_state in ("fallback", "manual", "resuming"):
            if self._bis_state != "resuming":
                self._pending_changes.append("bis_returned")
                self._loss_state, self._bis_state = self._bis_state, "resuming"
            if t_s - self._valid_since_t_s < s.resume_after_s:
                return SampleCheck(t_s, False, ("resuming",), age)
            self._bumpless = True
        start_from = None
        if self._bumpless:
            start_from, self._bumpless = self.delivered_mg_min, False
        return SampleCheck(t_s, True, (), age, start_from)

    def _sample_alarms(self, reasons: list[str], sqi, t_s: float) -> None:
        stale = [r for r in reasons if r in ("stale", "repeated", "frozen")]
        if stale:
            self._raise("bis_stale", t_s, f"the monitor's samples are {', '.join(stale)}: not used")
        elif not reasons:
            self._clear("bis_stale", t_s)
        if "sqi_low" in reasons:
            self._raise("sqi_low", t_s, f"signal quality below {self.settings.min_sqi_pct:g} %: BIS not used")
        elif _number(sqi):
            self._clear("sqi_low", t_s)

    # -- rules 2 to 5 -----------------------------------------------------------------
    def decide(self, t_s: float, algorithm_rate_mg_min: float | None = None,
               pump: PumpObservation | None = None) -> Decision:
        """The rate to command at clock time t_s.

        algorithm_rate_mg_min: the algorithm's output for the newest sample fed
        since the last decision, or None if none was fed. pump: what the pump
        driver reports (None: no news, e.g. a unit test of the BIS rules; the
        pump is then taken as heard and without alarm).
        """
        s = self.settings
        self._rebase(t_s)
        if self._start_t_s is None:
            self.start(t_s)
        changes, self._pending_changes = self._pending_changes, []
        conditions: list[str] = []
        reasons: list[str] = []

        # BIS side (rules 2 and 5)
        bounded = False
        if algorithm_rate_mg_min is not None:
            proposed = algorithm_rate_mg_min
            if not _number(proposed):
                bounded = True
                reasons.append(f"algorithm output {proposed!r} is not a finite number: rate kept")
            else:
                clipped = min(self.rate_max_mg_min, max(0.0, float(proposed)))
                if clipped != proposed:
                    bounded = True
                    reasons.append(f"algorithm output {proposed:g} mg/min bounded to {clipped:g}")
                self._bis_rate = clipped
            if self._bis_state in ("hold", "fallback", "manual", "resuming"):
                changes.append("bis_recovered")
                self._clear("manual_control", t_s)
            self._clear("infusion_restarted", t_s)
            self._bis_state = "ok"
            base_kind = "feed"
        elif self._bis_state == "manual_start":
            base_kind = "manual"
            reasons.append("the pump stopped itself while the controller was away and no rate is "
                           "known: manual control")
        elif self._bis_state == "restarting":
            base_kind = "restarting"
            reasons.append(f"restarting the infusion the pump stopped at {self._bis_rate:g} mg/min")
        else:
            base_kind = self._bis_loss(t_s, changes, reasons)
        rate = self._bis_rate
        if base_kind in ("hold", "fallback", "manual"):
            conditions.append(base_kind)
        if bounded:
            conditions.append("bounded")

        # pump side (rules 3 and 4)
        alarms = frozenset()
        reinitialise = acknowledge = False
        heard = True
        last_heard_t_s = t_s
        if pump is not None:
            alarms = frozenset(pump.alarms) | frozenset(pump.emcy_alarms)
            for code in pump.emcy_codes:
                changes.append(f"emcy:0x{code:04X}")
            last_heard_t_s = pump.last_heard_t_s
            reference = last_heard_t_s if last_heard_t_s is not None else self._start_t_s
            silence_s = max(0.0, pump.t_s - reference)
            heard = silence_s < s.pump_silent_after_s
        self._update_accepted(last_heard_t_s)
        if alarms != self._alarms:
            for name in sorted(alarms - self._alarms):
                changes.append(f"alarm_raised:{name}")
                self._raise_pump_alarm(name, t_s)
            for name in sorted(self._alarms - alarms):
                changes.append(f"alarm_cleared:{name}")
                self._clear(self._pump_alarm_name(name), t_s)
        self._alarms = alarms
        capping = alarms - set(s.advisory_alarms)
        if capping:
            zero = sorted(capping & set(s.zero_rate_alarms))
            cap = 0.0 if zero else self._accepted_rate
            conditions.append("alarm_cap")
            reasons.append(f"pump alarm {', '.join(sorted(capping))}: rate capped at {cap:g} mg/min"
                           + (" (stopping alarm)" if zero else " (last accepted rate)"))
            rate = min(rate, cap)
        if alarms and heard and set(s.acknowledge_alarms) & alarms and (
                self._last_ack_t_s is None or t_s - self._last_ack_t_s >= s.acknowledge_every_s):
            acknowledge = True
            self._last_ack_t_s = t_s
        if not heard:
            if not self._silent:
                changes.append("pump_silent")
                self._raise("pump_lost", t_s, f"pump not heard for {silence_s:g} s: rate held at "
                            f"{self._accepted_rate:g} mg/min, reconnecting")
            conditions.append("pump_silent")
            reasons.append(f"pump not heard for {silence_s:g} s (>= {s.pump_silent_after_s:g}): "
                           f"rate capped at {self._accepted_rate:g} mg/min")
            rate = min(rate, self._accepted_rate)
            if not self._silent or t_s - self._last_reinit_t_s >= s.reinitialise_every_s:
                reinitialise = True
                self._last_reinit_t_s = t_s
        elif self._silent:
            changes.append("pump_heard_again")
            self._clear("pump_lost", t_s)
        self._silent = not heard

        # last bound: whatever happened above, the rate leaving is in range
        rate = min(self.rate_max_mg_min, max(0.0, rate))
        if not capping:
            self._alarm_free.append((t_s, rate))
            if len(self._alarm_free) > 4096:   # a pump silent for over an hour: thin out the middle
                del self._alarm_free[1:2048]
        kind = next(k for k in KINDS if k in conditions or k == base_kind)
        self.rate_mg_min = rate
        self.counts[kind] += 1
        operator, self._pending_alarms = tuple(self._pending_alarms), []
        return Decision(t_s, kind, rate, "; ".join(reasons), algorithm_rate_mg_min, tuple(conditions),
                        tuple(changes), tuple(sorted(alarms)), reinitialise, acknowledge, operator)

    def _bis_loss(self, t_s: float, changes: list[str], reasons: list[str]) -> str:
        """No sample fed this cycle: keep, hold, fallback, manual (rule 2). The kind."""
        s = self.settings
        since = self._last_valid_t_s if self._last_valid_t_s is not None else self._start_t_s
        gap = t_s - since
        note = self._reject_note()
        if self._bis_state == "resuming":
            if gap < s.hold_s:
                reasons.append(f"valid BIS back: control resumes after {s.resume_after_s:g} s of it; "
                               f"{self._bis_rate:g} mg/min kept")
                return "resuming"
            self._bis_state = self._loss_state       # the return did not last: as before it
            changes.append("bis_lost_again")
        if gap >= s.hold_s:
            self._raise("bis_lost", t_s, f"no valid BIS for {gap:g} s: rate held at {self._bis_rate:g} mg/min")
        if gap >= s.manual_after_s or self._bis_state == "manual":
            if self._bis_state != "manual":
                changes.append("manual_started")
                self._bis_state = self._loss_state = "manual"
                self._raise("manual_control", t_s, f"no valid BIS for {gap:g} s: the controller sets no "
                            f"new rate ({self._bis_rate:g} mg/min kept); take manual control")
            reasons.append(f"no valid BIS for {gap:g} s: manual control, {self._bis_rate:g} mg/min kept"
                           + note)
            return "manual"
        if gap >= s.fallback_after_s or self._bis_state == "fallback":
            if self._bis_state != "fallback":
                changes.append("fallback_started")
                self._bis_state = self._loss_state = "fallback"
                if s.fallback == "stop":
                    self._bis_rate = 0.0
                else:
                    recent = mean_rate(self._delivered, since - s.fallback_lookback_s, since)
                    self._bis_rate = min(recent, s.fallback_max_mg_min)
            reasons.append(f"no valid BIS for {gap:g} s (>= {s.fallback_after_s:g}): fallback "
                           f"{s.fallback} {self._bis_rate:g} mg/min" + note)
            return "fallback"
        if gap >= s.hold_s:
            if self._bis_state != "hold":
                changes.append("hold_started")
                self._bis_state = "hold"
            reasons.append(f"no valid BIS for {gap:g} s (>= {s.hold_s:g}): last safe rate kept" + note)
            return "hold"
        if self._last_valid_t_s is None:
            reasons.append("no valid BIS yet" + note)
            return "wait_bis"
        return "keep"

    # -- what the pump took (anti-windup, the fallback's look-back) --------------------
    def delivered(self, t_s: float, rate_mg_min: float) -> None:
        """The rate the pump took at t_s (after every cap and its quantization)."""
        if _number(rate_mg_min):
            self._record_delivered(t_s, float(rate_mg_min))
            if (self._bis_state == "restarting" and rate_mg_min > 0
                    and abs(rate_mg_min - self._bis_rate) <= RATE_TOLERANCE_MG_MIN):
                self._bis_state, self._bumpless = "ok", True     # restarted: the algorithm goes on from it
                self._pending_changes.append("infusion_restarted")

    def _record_delivered(self, t_s: float, rate: float) -> None:
        self.delivered_mg_min = rate
        if not self._delivered or self._delivered[-1][1] != rate:
            self._delivered.append((t_s, rate))
        # what the look-back can still need: from the last valid sample (or now) back
        reference = self._last_valid_t_s if self._last_valid_t_s is not None else t_s
        keep_from = reference - self.settings.fallback_lookback_s
        while len(self._delivered) > 1 and self._delivered[1][0] <= keep_from:
            del self._delivered[0]

    # -- operator alarms ---------------------------------------------------------------
    def _raise(self, name: str, t_s: float, text: str) -> None:
        if name in self._operator:
            return
        alarm = OperatorAlarm(name, ALARM_PRIORITIES.get(name, "medium"), "raised", t_s, text)
        self._operator[name] = alarm
        self._pending_alarms.append(alarm)

    def _clear(self, name: str, t_s: float) -> None:
        alarm = self._operator.pop(name, None)
        if alarm is not None:
            self._pending_alarms.append(OperatorAlarm(name, alarm.priority, "cleared", t_s,
                                                      f"cleared: {alarm.text}"))

    def _pump_alarm_name(self, name: str) -> str:
        return _PUMP_ALARM_NAMES.get(name, f"pump_{name}")

    def _raise_pump_alarm(self, name: str, t_s: float) -> None:
        s = self.settings
        if name in s.zero_rate_alarms:
            priority, text = "high", f"the pump reports {name}: it has stopped; see to the pump"
        elif name in s.advisory_alarms:
            priority, text = "low", f"the pump reports {name} (advisory: no rate changed)"
        elif name in s.acknowledge_alarms:
            priority, text = "medium", f"the pump reports {name}: the controller acknowledges it"
        else:
            priority, text = "medium", f"the pump reports {name}: rate increases stopped"
        alarm_name = self._pump_alarm_name(name)
        if alarm_name not in self._operator:
            alarm = OperatorAlarm(alarm_name, ALARM_PRIORITIES.get(alarm_name, priority), "raised", t_s, text)
            self._operator[alarm_name] = alarm
            self._pending_alarms.append(alarm)

    @property
    def _pump_stopped(self) -> bool:
        return bool(self._alarms & set(self.settings.zero_rate_alarms))

    @property
    def algorithm_in_control(self) -> bool:
        """The algorithm's output is what goes out (not a hold, fallback, manual, resume wait,
        nor a pump that stopped itself)."""
        return self._bis_state == "ok" and not self._pump_stopped

    @property
    def active_alarms(self) -> dict[str, OperatorAlarm]:
        return dict(self._operator)

    # -- state that survives the process ----------------------------------------------
    def state(self, t_s: float) -> dict:
        """What a restarted controller needs, JSON-able; times as ages at t_s."""
        def age(value):
            return None if value is None else t_s - value
        return {"format": STATE_FORMAT, "version": STATE_VERSION, "bis_state": self._bis_state,
                "loss_state": self._loss_state,
                "bis_rate_mg_min": self._bis_rate, "rate_mg_min": self.rate_mg_min,
                "delivered_mg_min": self.delivered_mg_min,
                "delivered": [[t_s - t, rate] for t, rate in self._delivered],
                "last_valid_age_s": age(self._last_valid_t_s),
                "valid_since_age_s": age(self._valid_since_t_s)}

    def restore(self, state: dict, t_s: float, elapsed_s: float) -> None:
        """Take a saved state (state() at a time elapsed_s before t_s). Raises ValueError
        (nothing changed) if it is not one."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError("not a supervisor state")
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"supervisor state version {state.get('version')!r}, expected {STATE_VERSION}")
        if not (_number(elapsed_s) and elapsed_s >= 0):
            raise ValueError(f"saved {elapsed_s!r} s before now")
        bis_state = state.get("bis_state")
        if bis_state not in ("wait_bis", "ok", "hold", "fallback", "manual", "resuming", "manual_start",
                             "restarting"):
            raise ValueError(f"supervisor state bis_state {bis_state!r}")
        rates = [state.get(k) for k in ("bis_rate_mg_min", "rate_mg_min", "delivered_mg_min")]
        delivered = state.get("delivered")
        if not all(_number(r) and 0 <= r <= self.settings.rate_max_mg_min for r in rates) or not (
                isinstance(delivered, list) and all(
                    isinstance(p, list) and len(p) == 2 and all(_number(v) for v in p) for p in delivered)):
            raise ValueError("supervisor state rates are not numbers in range")
        times = {}
        for key in ("last_valid_age_s", "valid_since_age_s"):
            value = state.get(key)
            if value is not None and not _number(value):
                raise ValueError(f"supervisor state {key} {value!r}")
            times[key] = None if value is None else t_s - elapsed_s - value
        self._rebase(t_s)
        self._bis_state = "ok" if bis_state in ("wait_bis", "manual_start", "restarting") else bis_state
        self._loss_state = "manual" if state.get("loss_state") == "manual" else "fallback"
        self._bis_rate, self.rate_mg_min, self.delivered_mg_min = (float(r) for r in rates)
        self._delivered = [(t_s - elapsed_s - age, float(rate)) for age, rate in delivered]
        self._last_valid_t_s = times["last_valid_age_s"]
        self._valid_since_t_s = times["valid_since_age_s"]

    # -- helpers -------------------------------------------------------------------------
    def _update_accepted(self, last_heard_t_s: float | None) -> None:
        if last_heard_t_s is None:
            return
        newest = None
        for i, (t, _rate) in enumerate(self._alarm_free):
            if t <= last_heard_t_s:
                newest = i
        if newest is not None:
            self._accepted_rate = self._alarm_free[newest][1]
            del self._alarm_free[:newest]   # older entries can no longer be the newest

    def _reject_note(self) -> str:
        return f" (last sample: {', '.join(self._last_reject)})" if self._last_reject else ""

    def _rebase(self, t_s: float) -> None:
        # A clock that goes back (a device clock restarted) shifts every stored time by
        # the same amount, so gaps keep their meaning.
        if not _number(t_s):
            return
        if self._t_prev_s is not None and t_s < self._t_prev_s:
            shift = t_s - self._t_prev_s
            self._pending_changes.append(f"clock_went_back:{shift:g}")
            for name in _TIME_FIELDS:
                value = getattr(self, name)
                if value is not None:
                    setattr(self, name, value + shift)
            self._alarm_free = [(t + shift, rate) for t, rate in self._alarm_free]
            self._delivered = [(t + shift, rate) for t, rate in self._delivered]
        self._t_prev_s = t_s
