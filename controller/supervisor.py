"""The safety supervisor: between the algorithm and the pump, no I/O, no clock.

Per control tick the loop asks it two things:

    check = supervisor.check_sample(sample, t_s)       # for every BIS sample
    # the loop feeds the algorithm only when check.fed
    decision = supervisor.decide(t_s, algorithm_rate_mg_min, pump_observation)
    # the loop commands decision.rate_mg_min, exactly once

Time is always bus time in s (SYNC count with the CAN pump; BIS sample times
with the Asena pump), passed in by the loop. The rules, with their settings
(SupervisorSettings; controller/README.md, "Supervisor"):

1. A sample reaches the algorithm only if BIS is a number in [0, 100], the
   sensor is on (BIS computed), no lead is off, no artifact is flagged
   (`reject_artifact`), and SQI >= `min_sqi_pct`.
2. No valid BIS since the last one: up to `hold_s` the rate is kept ("keep",
   the normal state between samples); from `hold_s` on it is still kept but
   the supervisor says so ("hold"); from `fallback_after_s` on the rate is
   `fallback_rate_mg_min` (`fallback="rate"`) or 0 (`fallback="stop"`),
   until a valid sample comes back ("fallback"). Before the first valid sample
   ever, the rate is 0 and there is no fallback ("wait_bis"): the controller
   does not start an anaesthetic without a monitor.
3. A pump alarm (or an EMCY) stops rate increases: while one is active the
   rate is capped at "the last accepted rate" (the rate decided at the newest
   tick with no alarm active that is no later than the time the pump was last
   heard: what the pump is known to have received), or at 0 for the alarms in `zero_rate_alarms` (occlusion,
   empty, air in line, fault: the pump has stopped; commanding flow into
   them would restart it once acknowledged) ("alarm_cap"). The cap lifts when
   the pump reports no alarm.
4. A pump not heard (CAN heartbeat, Asena reply) for `pump_silent_after_s`
   (measured up to the time of the last observation) is silent: rates are
   capped at the last accepted rate and the loop is asked to re-initialise
   it, at once and every `reinitialise_every_s` while it stays silent
   ("pump_silent").
5. The algorithm's output is bounded again: a non-finite value is ignored
   (the rate is kept), anything else clipped to [0, rate_max_mg_min]
   ("bounded").

`decide` returns one Decision per tick: `kind` names the rule that set the
rate (priority pump_silent > alarm_cap > bounded > fallback > hold > feed >
keep > wait_bis), `conditions` all the rules in force, `changes` what changed
this tick (e.g. "hold_started", "alarm_raised:occlusion"), so the log says so.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from controller.bis_sample import BisSample

FALLBACKS = ("rate", "stop")
# Decision kinds, highest priority first (the kind is the first that applies).
KINDS = ("pump_silent", "alarm_cap", "bounded", "fallback", "hold", "feed", "keep", "wait_bis")
# Alarm names the drivers report (lower case), as the loop's adapters normalise them.
ZERO_RATE_ALARMS = ("occlusion", "empty", "air_in_line", "fault")


@dataclass(frozen=True)
class SupervisorSettings:
    """Thresholds of the supervisor; times are bus time in s, rates mg/min."""

    rate_max_mg_min: float = 50.0          # the paper's pump range [0, 50]
    min_sqi_pct: float = 50.0              # below: the reading is not used (BIS Vista shows BIS greyed below 50)
    reject_artifact: bool = True           # a sample flagged with an artifact is not used
    hold_s: float = 15.0                   # 3 ASCII lines (5 s) or 15 binary frames missed: say so
    fallback_after_s: float = 60.0         # no valid BIS for a minute: fall back
    fallback: str = "rate"                 # "rate": fallback_rate_mg_min; "stop": 0
    fallback_rate_mg_min: float = 10.0     # about half the maintenance rate the paper's patients need at BIS 50
    pump_silent_after_s: float = 3.0       # 3 heartbeats (1 s) missed; the pump's own watch of us is 3 s too
    reinitialise_every_s: float = 5.0      # while silent, ask for a re-initialisation this often
    zero_rate_alarms: tuple[str, ...] = ZERO_RATE_ALARMS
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

        number("rate_max_mg_min", 0, low_inclusive=False)
        number("min_sqi_pct", 0, high=100)
        number("hold_s", 0, low_inclusive=False)
        number("fallback_after_s", 0, low_inclusive=False)
        if self.fallback_after_s < self.hold_s:
            raise ValueError(f"supervisor setting fallback_after_s ({self.fallback_after_s!r}) must be "
                             f">= hold_s ({self.hold_s!r})")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"supervisor setting fallback must be one of {', '.join(FALLBACKS)}, "
                             f"got {self.fallback!r}")
        number("fallback_rate_mg_min", 0, high=self.rate_max_mg_min)
        number("pump_silent_after_s", 0, low_inclusive=False)
        number("reinitialise_every_s", 0, low_inclusive=False)
        number("acknowledge_every_s", 0, low_inclusive=False)
        if not isinstance(self.reject_artifact, bool):
            raise ValueError(f"supervisor setting reject_artifact must be true or false, "
                             f"got {self.reject_artifact!r}")
        for name in ("zero_rate_alarms", "acknowledge_alarms"):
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
    reasons: tuple[str, ...] = ()      # bis_invalid, time_invalid, sensor_off, lead_off, artifact, sqi_low


@dataclass(frozen=True)
class PumpObservation:
    """What the pump driver knows at a tick, normalised by the loop.

    t_s: bus time of the last exchange attempted with the pump (CAN: this
    SYNC; Asena: the last cycle); last_heard_t_s: bus time the pump was last
    heard (heartbeat, reply), None if never since start-up.
    """

    t_s: float
    last_heard_t_s: float | None
    alarms: frozenset[str] = frozenset()         # active alarms, lower-case names
    emcy_alarms: frozenset[str] = frozenset()    # alarms implied by EMCYs received since the last tick
    emcy_codes: tuple[int, ...] = ()             # their codes, for the report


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

    def record(self) -> dict:
        # field by field, not dataclasses.asdict (a deep copy, a tick's largest log
        # cost): every field is immutable
        return {name: getattr(self, name) for name in _DECISION_FIELDS}


_DECISION_FIELDS = tuple(f.name for f in dataclasses.fields(Decision))


def _valid_bis(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and 0.0 <= value <= 100.0)


class Supervisor:
    def __init__(self, settings: SupervisorSettings | None = None):
        self.settings = settings or SupervisorSettings()
        self.reset()

    def reset(self) -> None:
        self._t_prev_s: float | None = None       # last decide time
        self._start_t_s: float | None = None
        self._last_valid_t_s: float | None = None  # arrival time of the last fed sample
        self._last_reject: tuple[str, ...] = ()
        self._bis_state = "wait_bis"               # wait_bis, ok, hold, fallback
        self._bis_rate = 0.0                       # the rate from the BIS side, before pump caps
        self.rate_mg_min = 0.0                     # the last rate decided
        # (t_s, rate) decided with no alarm active, oldest first: the rate the pump
        # last accepted is the newest one decided no later than it was last heard.
        self._alarm_free: list[tuple[float, float]] = []
        self._accepted_rate = 0.0
        self._alarms: frozenset[str] = frozenset()
        self._silent = False
        self._last_reinit_t_s: float | None = None
        self._last_ack_t_s: float | None = None
        self._pending_changes: list[str] = []
        self.counts = {kind: 0 for kind in KINDS}
        self.rejected = 0

    # -- rule 1 -----------------------------------------------------------------------
    def check_sample(self, sample: BisSample, t_s: float | None = None) -> SampleCheck:
        """May this sample reach the algorithm? t_s: bus time it arrived (default: its own)."""
        s = self.settings
        t = sample.t_s if t_s is None else t_s
        self._rebase(t)
        reasons = []
        if not _valid_bis(sample.bis):
            reasons.append("bis_invalid")
        if not (isinstance(sample.t_s, (int, float)) and math.isfinite(sample.t_s)):
            reasons.append("time_invalid")
        if not sample.sensor_ok:
            reasons.append("sensor_off")
        if sample.lead_off:
            reasons.append("lead_off")
        if s.reject_artifact and sample.artifact:
            reasons.append("artifact")
        sqi = sample.sqi_pct
        if not (isinstance(sqi, (int, float)) and math.isfinite(sqi) and sqi >= s.min_sqi_pct):
            reasons.append("sqi_low")
        fed = not reasons
        if fed:
            self._last_valid_t_s = t
        else:
            self._last_reject = tuple(reasons)
            self.rejected += 1
        return SampleCheck(t, fed, tuple(reasons))

    # -- rules 2 to 5 -----------------------------------------------------------------
    def decide(self, t_s: float, algorithm_rate_mg_min: float | None = None,
               pump: PumpObservation | None = None) -> Decision:
        """The rate to command at bus time t_s.

        algorithm_rate_mg_min: the algorithm's output for the newest sample fed
        since the last decision, or None if none was fed. pump: what the pump
        driver reports (None: no news, e.g. a unit test of the BIS rules; the
        pump is then taken as heard and without alarm).
        """
        s = self.settings
        self._rebase(t_s)
        changes, self._pending_changes = self._pending_changes, []
        conditions: list[str] = []
        reasons: list[str] = []
        if self._start_t_s is None:
            self._start_t_s = t_s

        # BIS side (rules 2 and 5)
        bounded = False
        fed = algorithm_rate_mg_min is not None
        if fed:
            proposed = algorithm_rate_mg_min
            if not (isinstance(proposed, (int, float)) and math.isfinite(proposed)):
                bounded = True
                reasons.append(f"algorithm output {proposed!r} is not a finite number: rate kept")
            else:
                clipped = min(s.rate_max_mg_min, max(0.0, float(proposed)))
                if clipped != proposed:
                    bounded = True
                    reasons.append(f"algorithm output {proposed:g} mg/min bounded to {clipped:g}")
                self._bis_rate = clipped
            if self._bis_state in ("hold", "fallback"):
                changes.append("bis_recovered")
            self._bis_state = "ok"
            base_kind = "feed"
        elif self._last_valid_t_s is None:
            self._bis_rate = 0.0
            base_kind = "wait_bis"
            reasons.append("no valid BIS yet" + self._reject_note())
        else:
            gap = t_s - self._last_valid_t_s
            if gap >= s.fallback_after_s:
                if self._bis_state != "fallback":
                    changes.append("fallback_started")
                self._bis_state = "fallback"
                self._bis_rate = s.fallback_rate_mg_min if s.fallback == "rate" else 0.0
                base_kind = "fallback"
                reasons.append(f"no valid BIS for {gap:g} s (>= {s.fallback_after_s:g}): "
                               f"fallback {s.fallback} {self._bis_rate:g} mg/min" + self._reject_note())
            elif gap >= s.hold_s:
                if self._bis_state != "hold":
                    changes.append("hold_started")
                self._bis_state = "hold"
                base_kind = "hold"
                reasons.append(f"no valid BIS for {gap:g} s (>= {s.hold_s:g}): last safe rate kept"
                               + self._reject_note())
            else:
                base_kind = "keep"
        rate = self._bis_rate
        if base_kind in ("hold", "fallback"):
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
            for name in sorted(self._alarms - alarms):
                changes.append(f"alarm_cleared:{name}")
        self._alarms = alarms
        if alarms:
            zero = sorted(alarms & set(s.zero_rate_alarms))
            cap = 0.0 if zero else self._accepted_rate
            conditions.append("alarm_cap")
            reasons.append(f"pump alarm {', '.join(sorted(alarms))}: rate capped at {cap:g} mg/min"
                           + (" (stopping alarm)" if zero else " (last accepted rate)"))
            rate = min(rate, cap)
            if heard and set(s.acknowledge_alarms) & alarms and (
                    self._last_ack_t_s is None or t_s - self._last_ack_t_s >= s.acknowledge_every_s):
                acknowledge = True
                self._last_ack_t_s = t_s
        if not heard:
            if not self._silent:
                changes.append("pump_silent")
            conditions.append("pump_silent")
            reasons.append(f"pump not heard for {silence_s:g} s (>= {s.pump_silent_after_s:g}): "
                           f"rate capped at {self._accepted_rate:g} mg/min")
            rate = min(rate, self._accepted_rate)
            if not self._silent or t_s - self._last_reinit_t_s >= s.reinitialise_every_s:
                reinitialise = True
                self._last_reinit_t_s = t_s
        elif self._silent:
            changes.append("pump_heard_again")
        self._silent = not heard

        # last bound: whatever happened above, the rate leaving is in range
        rate = min(s.rate_max_mg_min, max(0.0, rate))
        if not alarms:
            self._alarm_free.append((t_s, rate))
            if len(self._alarm_free) > 4096:   # a pump silent for over an hour: thin out the middle
                del self._alarm_free[1:2048]
        kind = next(k for k in KINDS if k in conditions or k == base_kind)
        self.rate_mg_min = rate
        self.counts[kind] += 1
        return Decision(t_s, kind, rate, "; ".join(reasons), algorithm_rate_mg_min, tuple(conditions),
                        tuple(changes), tuple(sorted(alarms)), reinitialise, acknowledge)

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
        # Bus time that goes back (a device clock restarted) shifts every stored
        # time by the same amount, so gaps keep their meaning.
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s)):
            return
        if self._t_prev_s is not None and t_s < self._t_prev_s:
            shift = t_s - self._t_prev_s
            self._pending_changes.append(f"clock_went_back:{shift:g}")
            for name in ("_start_t_s", "_last_valid_t_s", "_last_reinit_t_s", "_last_ack_t_s"):
                value = getattr(self, name)
                if value is not None:
                    setattr(self, name, value + shift)
            self._alarm_free = [(t + shift, rate) for t, rate in self._alarm_free]
        self._t_prev_s = t_s
