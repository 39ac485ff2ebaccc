"""The syringe pump itself: a pure model, no I/O, driven by simulation time.

Both wire faces (the CANopen node and the Asena serial face) sit on one
`SyringePump`. The rig calls `tick(t_s, dt_s)` once per period and feeds the
patient with `PumpTick.mean_rate_ml_h`; the faces call the host operations
(`set_rate`, `start`, `stop`, `acknowledge_alarms`, `clear_volume_infused`,
`host_alive`, `arm_watchdog`/`disarm_watchdog`, `set_occlusion_threshold_mmhg`)
and read the properties or `status()`. A host operation either succeeds or
raises `PumpRefusal(code, message)`; nothing is ever clamped silently, and a
refused operation changes nothing. The faces map the codes to their protocol's
error reply (Asena error reply, SDO abort, EMCY). Fault hooks (`set_occlusion`,
`set_fault`, `set_remaining_ml`, `load_syringe`, `power_loss`/`power_on`) are
for tests, scenarios and fault injection; they raise ValueError on bad values.

Choices (realistic, not any vendor's data; see ../shared/PROTOCOLS.md):

Drug: propofol 1 %, `concentration_mg_ml` = 10 by default;
`mg_min_to_ml_h` / `ml_h_to_mg_min` convert with it.

Syringes and rate limits: the pump's own limit is 0.1 to 1200 ml/h (Alaris
GH). The top plunger speed is fixed, so the top rate scales with the barrel's
cross-section: 5 ml 150, 10 ml 300, 20 ml 600, 30 ml 800, 50 ml 1200 ml/h
(`SYRINGE_RATE_MAX_ML_H`). The effective limit is the smaller of
`rate_max_ml_h` and the syringe's. A setpoint is 0 or within
[rate_min_ml_h, limit]; 0 is a valid setpoint: the pump stays running (and
keeps its watchdog and alarms) and delivers nothing, which is what a controller
commanding 0 mg/min wants; only `stop()` stops. Negative, NaN, infinite,
non-numbers, 0 < rate < min and rate > limit are refused (checked on the value
as sent, before quantization, so 1200.004 is refused rather than rounded down).

Resolution: `rate_step_ml_h` = 0.01 ml/h by default, the wire resolution
(Asena replies with 2 decimals; CAN carries u32 in 0.01 ml/h), which a
micro-stepped drive can realise; 0.1 ml/h can be chosen to mimic pumps with
coarser steps. The setpoint is rounded half-up to the step on its decimal
value (3.555 -> 3.56, not float's 3.55) and the accepted value is returned
and reported as `rate_set_ml_h`. `rate_actual_ml_h` is the plunger's nominal
rate now: the setpoint while running, 0 otherwise.

Exact volume: the plunger advances in integer quanta of 0.01 ml/h for 1 us
(1/3.6e11 ml), time is kept in integer microseconds, and volumes stored in the
line are integers of 1e-4 quantum, so a tick delivers exactly rate * dt and the
infused volume over any number of ticks is the exact product, with no float
drift. `infused_ml` (the VI counter, `clear_volume_infused()` resets it) and
`remaining_ml` follow the plunger, as a real pump reports them;
`total_infused_ml + remaining_ml == loaded_ml` exactly (in quanta). What reaches the
patient (`PumpTick.delivered_ml`, `delivered_ml`) differs from the plunger's
volume only by the accuracy error, the start-up slack and occlusion, all below.
The syringe delivers down to 0 ml (no residual volume is modelled).

Accuracy: `accuracy_pct` (default 0, allowed -5..5 in 0.01 % steps; about
+/-1 % is a realistic mechanical error) scales what leaves the syringe, not
what the pump reports: a pump does not know its own bore error.

Start-up delay (`startup_lag`, off by default): mechanical slack and the
compliance of the stopper must be taken up before the full flow reaches the
line. The slack volume Vc (`compliance_ml`, by default 5 ml 0.03, 10 ml 0.06,
20 ml 0.10, 30 ml 0.14, 50 ml 0.20 ml) fills as the plunger moves: the outlet
gets the fraction S/Vc of the plunger's flow, S rising as
Vc - (Vc - S) exp(-displaced / Vc). That is a first-order lag with time
constant Vc / rate, and the delivered volume settles to lag the plunger's by
Vc, i.e. by Vc / rate in time: 0.06 ml gives the 3.6 min Neff (2007) measured
for a 10 ml syringe at 1 ml/h; at induction rates (50 ml at 1200 ml/h) it is
0.6 s, negligible. The slack is taken up once per syringe: stopping holds the
plunger (no back-off), so a restart or a rate change after it is immediate;
`load_syringe()` makes it slack again. While occluded, the slack is frozen.

Line pressure: P = venous (8 mmHg) + R * outlet flow + trapped / C, with line
resistance R = 0.1 mmHg per ml/h (128 mmHg at 1200 ml/h) and compliance
C = 0.001 ml/mmHg. The line's compliance in normal flow (time constant R*C =
0.36 s) is neglected, so normal delivery stays exact. Under an occlusion
(`set_occlusion(True)`, downstream) nothing reaches the patient, the plunger's
volume is trapped and the pressure climbs by rate / C: from 8 to 500 mmHg in
30 min at 1 ml/h, 18 s at 100 ml/h. At `occlusion_threshold_mmhg` (default 500,
settable 100..900 in 50 mmHg steps, as the Agilia) OCCLUSION is raised and the
pump stops at the very instant of crossing (computed within the tick). The
plunger holds, so the pressure stays up until the occlusion is removed; then
the trapped volume reaches the patient as the post-occlusion bolus with time
constant R*C. A high flow into the resistance alone can also exceed a low
threshold (1200 ml/h against 100 mmHg): that is checked at tick boundaries.

Syringe alarms: EMPTY when nothing remains (the pump stops at the exact
instant, partial last tick); NEAR_EMPTY when remaining <= `near_empty_ml`
(5 ml) or, while delivering, time to empty <= `near_empty_time_min` (5 min).

Communication watchdog (simulation time): it runs only once armed, when a
host has taken control (Asena remote control enabled; CANopen consumer
heartbeat configured and NMT operational): `arm_watchdog(timeout_s)`. The
default, `watchdog_timeout_s` = 4 s, is the pump's own watchdog, the one the
Asena face reports in COMMS_RESPONSE_MAX (a real GH answers 4000 ms); the
CAN face always passes the consumer heartbeat time the host configured
instead. The host's keep-alive calls `host_alive(t_s)` (Asena:
`REMOTE_CTRL^ENABLED`; CANopen: its heartbeat). When timeout_s have passed
since the last one (expiry within (tick start, tick end] is handled in that
tick, at its exact instant) COMMS_LOST is raised and, per `on_host_loss`, the
pump stops ("stop", default) or keeps its last rate ("keep").
`disarm_watchdog()` when the host hands back control properly.

Alarms: `alarms` is the latched set (raised and not yet acknowledged), which
the faces report; `active_alarms` is the set of causes present now. A cause
that appears latches its alarm (reported once in `PumpTick.alarms_raised`);
`acknowledge_alarms()` clears only latched alarms whose cause is gone
(COMMS_LOST once the host is back, OCCLUSION once the pressure is below the
threshold, EMPTY/NEAR_EMPTY after a refill, FAULT once the fault is gone) and
returns them; they are also reported in the next `PumpTick.alarms_cleared`.
OCCLUSION, EMPTY, FAULT and COMMS_LOST are blocking (`BLOCKING_ALARMS`):
while one is latched, `set_rate` and `start` are refused with ALARM_ACTIVE
(the issue: rate changes refused until acknowledged). NEAR_EMPTY is advisory.
OCCLUSION, EMPTY and FAULT always stop the pump; COMMS_LOST per the setting.
`stop()` is never refused while powered.

Power: `power_loss()` stops everything (the faces go silent: check
`powered`; host operations are refused with POWERED_OFF). `power_on()` is a
fresh boot: not running, setpoint 0, watchdog disarmed, latched alarms
cleared (re-raised at the next tick if their cause persists); the syringe,
plunger, slack, trapped volume and the VI counter (non-volatile, as real pumps
keep it) are kept.

Time: `SyringePump(config, t0_s)`; `tick(t_s, dt_s)` advances from t_s (must
be the end of the previous tick, or t0_s) to t_s + dt_s.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal
from fractions import Fraction

SYRINGE_RATE_MAX_ML_H = {5: 150.0, 10: 300.0, 20: 600.0, 30: 800.0, 50: 1200.0}
SYRINGE_COMPLIANCE_ML = {5: 0.03, 10: 0.06, 20: 0.10, 30: 0.14, 50: 0.20}
PUMP_RATE_MAX_ML_H = 1200.0
RATE_STEPS_ML_H = (0.01, 0.1)
OCCLUSION_THRESHOLDS_MMHG = tuple(range(100, 901, 50))
HOST_LOSS_ACTIONS = ("stop", "keep")
ACCURACY_LIMIT_PCT = 5.0

_PQ_PER_ML = 360_000_000_000  # plunger quantum: 0.01 ml/h during 1 us
_GAIN_DEN = 10_000            # accuracy error in 0.01 % steps
_AU_PER_ML = _PQ_PER_ML * _GAIN_DEN  # units of volume stored in the line
_US_PER_S = 1_000_000
_US_PER_MIN = 60_000_000
_US_PER_H = 3_600_000_000


class Alarm(enum.Enum):
    OCCLUSION = "occlusion"
    NEAR_EMPTY = "near_empty"
    EMPTY = "empty"
    COMMS_LOST = "comms_lost"
    FAULT = "fault"  # generic device fault (drive, sensor), from set_fault()


BLOCKING_ALARMS = frozenset({Alarm.OCCLUSION, Alarm.EMPTY, Alarm.COMMS_LOST, Alarm.FAULT})
_ALWAYS_STOPPING = frozenset({Alarm.OCCLUSION, Alarm.EMPTY, Alarm.FAULT})
_STOPPING_BY_HOST_LOSS = {"stop": _ALWAYS_STOPPING | {Alarm.COMMS_LOST}, "keep": _ALWAYS_STOPPING}


class RefusalCode(enum.Enum):
    OUT_OF_RANGE = "out_of_range"      # a number outside the accepted range
    INVALID_VALUE = "invalid_value"    # NaN, infinite, not a number
    ALARM_ACTIVE = "alarm_active"      # a blocking alarm is latched: acknowledge first
    SYRINGE_EMPTY = "syringe_empty"    # start with nothing left
    POWERED_OFF = "powered_off"


class PumpRefusal(Exception):
    """A host operation the pump refuses; the state is unchanged."""

    def __init__(self, code: RefusalCode, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class PumpTick:
    """What one tick did. delivered_ml is what reached the patient."""

    t_s: float                       # simulation time at the end of the tick
    dt_s: float
    delivered_ml: float
    mean_rate_ml_h: float            # delivered_ml over dt_s
    alarms_raised: frozenset         # of Alarm, latched during this tick
    alarms_cleared: frozenset        # of Alarm, cleared since the previous tick


@dataclass(frozen=True)
class PumpStatus:
    """A snapshot for the faces (TPDO, INF reply) and the rig's trend."""

    t_s: float
    powered: bool
    running: bool
    rate_set_ml_h: float
    rate_actual_ml_h: float
    infused_ml: float
    remaining_ml: float
    pressure_mmhg: float
    time_to_empty_s: float | None
    alarms: frozenset
    active_alarms: frozenset
    watchdog_armed: bool


def _is_number(value) -> bool:
    return isinstance(value, (int, float, Decimal, Fraction)) and not isinstance(value, bool)


def _decimal(value) -> Decimal:
    """The decimal a host meant: repr of a float (0.1 -> 0.1, not 0.1000...055)."""
    if isinstance(value, Decimal):
        return value
    if isinstance(value, int):
        return Decimal(value)
    return Decimal(repr(float(value)))


def _finite_number(value) -> bool:
    if type(value) is float:      # the usual case (times every tick): one check
        return math.isfinite(value)
    return _is_number(value) and math.isfinite(value)


def _centi(value) -> int | None:
    """value in 0.01 units if it is an exact multiple of 0.01, else None."""
    scaled = _decimal(value) * 100
    return int(scaled) if scaled == scaled.to_integral_value() else None


def _multiple_of(value, step_c: int) -> bool:
    centi = _centi(value)
    return centi is not None and centi % step_c == 0


@dataclass(frozen=True)
class PumpConfig:
    concentration_mg_ml: float = 10.0
    syringe_ml: int = 50
    initial_volume_ml: float | None = None      # None: a full syringe
    rate_min_ml_h: float = 0.1
    rate_max_ml_h: float = PUMP_RATE_MAX_ML_H   # the pump's limit; the syringe's may be lower
    rate_step_ml_h: float = 0.01
    startup_lag: bool = False
    compliance_ml: float | None = None          # None: the syringe's default
    venous_pressure_mmhg: float = 8.0
    line_resistance_mmhg_per_ml_h: float = 0.1
    line_compliance_ml_per_mmhg: float = 0.001
    occlusion_threshold_mmhg: int = 500
    near_empty_ml: float = 5.0
    near_empty_time_min: float = 5.0
    watchdog_timeout_s: float = 4.0             # the pump's own (Asena COMMS_RESPONSE_MAX), as a real GH
    on_host_loss: str = "stop"
    accuracy_pct: float = 0.0

    def __post_init__(self):
        def bad(field, accepted):
            raise ValueError(f"PumpConfig.{field} must be {accepted}, got {getattr(self, field)!r}")

        def positive(field):
            value = getattr(self, field)
            if not (_finite_number(value) and value > 0):
                bad(field, "a positive number")

        def non_negative(field):
            value = getattr(self, field)
            if not (_finite_number(value) and value >= 0):
                bad(field, "a number >= 0")

        positive("concentration_mg_ml")
        if self.syringe_ml not in SYRINGE_RATE_MAX_ML_H or isinstance(self.syringe_ml, bool):
            bad("syringe_ml", f"one of {sorted(SYRINGE_RATE_MAX_ML_H)} (ml)")
        if self.initial_volume_ml is not None and not (
                _finite_number(self.initial_volume_ml) and 0 <= self.initial_volume_ml <= self.syringe_ml):
            bad("initial_volume_ml", f"None (full) or a number in [0, {self.syringe_ml}] ml")
        if not (_finite_number(self.rate_step_ml_h) and self.rate_step_ml_h in RATE_STEPS_ML_H):
            bad("rate_step_ml_h", f"one of {RATE_STEPS_ML_H} ml/h")
        step_c = _centi(self.rate_step_ml_h)
        if not (_finite_number(self.rate_max_ml_h) and 0 < self.rate_max_ml_h <= PUMP_RATE_MAX_ML_H
                and _multiple_of(self.rate_max_ml_h, step_c)):
            bad("rate_max_ml_h", f"a number in (0, {PUMP_RATE_MAX_ML_H}] ml/h, a multiple of "
                                 f"rate_step_ml_h={self.rate_step_ml_h}")
        if not (_finite_number(self.rate_min_ml_h) and 0 < self.rate_min_ml_h < self.rate_limit_ml_h
                and _multiple_of(self.rate_min_ml_h, step_c)):
            bad("rate_min_ml_h", f"a number in (0, {self.rate_limit_ml_h}) ml/h, a multiple of "
                                 f"rate_step_ml_h={self.rate_step_ml_h}")
        if not isinstance(self.startup_lag, bool):
            bad("startup_lag", "True or False")
        if self.compliance_ml is not None:
            positive("compliance_ml")
        non_negative("venous_pressure_mmhg")
        positive("line_resistance_mmhg_per_ml_h")
        positive("line_compliance_ml_per_mmhg")
        if not (_finite_number(self.occlusion_threshold_mmhg)
                and self.occlusion_threshold_mmhg in OCCLUSION_THRESHOLDS_MMHG):
            bad("occlusion_threshold_mmhg", "one of 100, 150, ..., 900 (mmHg)")
        if self.occlusion_threshold_mmhg <= self.venous_pressure_mmhg:
            bad("venous_pressure_mmhg", f"below occlusion_threshold_mmhg={self.occlusion_threshold_mmhg}")
        non_negative("near_empty_ml")
        non_negative("near_empty_time_min")
        positive("watchdog_timeout_s")
        if self.on_host_loss not in HOST_LOSS_ACTIONS:
            bad("on_host_loss", f"one of {HOST_LOSS_ACTIONS}")
        if not (_finite_number(self.accuracy_pct) and abs(self.accuracy_pct) <= ACCURACY_LIMIT_PCT
                and _centi(self.accuracy_pct) is not None):
            bad("accuracy_pct", f"a number in [-{ACCURACY_LIMIT_PCT}, {ACCURACY_LIMIT_PCT}] % in 0.01 % steps")

    @property
    def syringe_rate_max_ml_h(self) -> float:
        return SYRINGE_RATE_MAX_ML_H[self.syringe_ml]

    @property
    def rate_limit_ml_h(self) -> float:
        """The highest setpoint accepted: the pump's limit or the syringe's."""
        return min(self.rate_max_ml_h, self.syringe_rate_max_ml_h)

    @property
    def initial_ml(self) -> float:
        return float(self.syringe_ml) if self.initial_volume_ml is None else float(self.initial_volume_ml)

    @property
    def slack_ml(self) -> float:
        return SYRINGE_COMPLIANCE_ML[self.syringe_ml] if self.compliance_ml is None else self.compliance_ml

    def mg_min_to_ml_h(self, rate_mg_min: float) -> float:
        return rate_mg_min * 60.0 / self.concentration_mg_ml

    def ml_h_to_mg_min(self, rate_ml_h: float) -> float:
        return rate_ml_h * self.concentration_mg_ml / 60.0


def _to_us(t_s: float) -> int:
    return round(t_s * _US_PER_S)


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


class SyringePump:
    def __init__(self, config: PumpConfig | None = None, t0_s: float = 0.0):
        self.config = config if config is not None else PumpConfig()
        cfg = self.config
        if not _finite_number(t0_s):
            raise ValueError(f"t0_s must be a finite number, got {t0_s!r}")
        self._now_us = _to_us(t0_s)
        self._gain = _GAIN_DEN + int(_decimal(cfg.accuracy_pct) * 100)
        self._step_c = _centi(cfg.rate_step_ml_h)
        self._min_c = _centi(cfg.rate_min_ml_h)
        self._limit_c = int(_decimal(cfg.rate_limit_ml_h) * 100)
        self._slack_au = round(cfg.slack_ml * _AU_PER_ML) if cfg.startup_lag else 0
        self._tau_line_us = cfg.line_resistance_mmhg_per_ml_h * cfg.line_compliance_ml_per_mmhg * _US_PER_H
        self._threshold_mmhg = cfg.occlusion_threshold_mmhg
        # The plunger, in quanta (exact integers)
        self._loaded_pq = round(cfg.initial_ml * _PQ_PER_ML)
        self._plunger_pq = 0
        self._vi_offset_pq = 0
        # Volumes held between plunger and patient, in line units (1e-4 quantum)
        self._slack_filled_au = 0
        self._trapped_au = 0
        self._delivered_au = 0
        # Host-side state
        self._powered = True
        self._running = False
        self._rate_c = 0
        self._wd_timeout_us: int | None = None
        self._last_alive_us = self._now_us
        # Alarms and fault hooks
        self._latched: set[Alarm] = set()
        self._cleared_since_tick: set[Alarm] = set()
        self._occluded = False
        self._fault = False

    # ----- conversions -----
    def mg_min_to_ml_h(self, rate_mg_min: float) -> float:
        return self.config.mg_min_to_ml_h(rate_mg_min)

    def ml_h_to_mg_min(self, rate_ml_h: float) -> float:
        return self.config.ml_h_to_mg_min(rate_ml_h)

    # ----- properties -----
    @property
    def t_s(self) -> float:
        return self._now_us / _US_PER_S

    @property
    def powered(self) -> bool:
        return self._powered

    @property
    def running(self) -> bool:
        return self._running

    @property
    def rate_set_ml_h(self) -> float:
        return self._rate_c / 100

    @property
    def rate_actual_ml_h(self) -> float:
        return self._rate_c / 100 if self._running else 0.0

    @property
    def rate_limit_ml_h(self) -> float:
        return self.config.rate_limit_ml_h

    @property
    def infused_ml(self) -> float:
        """The VI counter (plunger-based, as the pump reports it)."""
        return (self._plunger_pq - self._vi_offset_pq) / _PQ_PER_ML

    @property
    def total_infused_ml(self) -> float:
        """Plunger travel since this syringe was loaded (never cleared)."""
        return self._plunger_pq / _PQ_PER_ML

    @property
    def remaining_ml(self) -> float:
        return (self._loaded_pq - self._plunger_pq) / _PQ_PER_ML

    @property
    def loaded_ml(self) -> float:
        return self._loaded_pq / _PQ_PER_ML

    @property
    def delivered_ml(self) -> float:
        """What has reached the patient since the pump was created."""
        return self._delivered_au / _AU_PER_ML

    @property
    def occlusion_threshold_mmhg(self) -> int:
        return self._threshold_mmhg

    @property
    def outlet_flow_ml_h(self) -> float:
        """Instantaneous flow from the plunger into the line (excluding a bolus release)."""
        if not (self._running and self._rate_c) or self._occluded:
            return 0.0
        flow = self._rate_c / 100 * self._gain / _GAIN_DEN
        if self._slack_au:
            flow *= self._slack_filled_au / self._slack_au
        return flow

    @property
    def pressure_mmhg(self) -> float:
        cfg = self.config
        return (cfg.venous_pressure_mmhg + cfg.line_resistance_mmhg_per_ml_h * self.outlet_flow_ml_h
                + self._trapped_au / _AU_PER_ML / cfg.line_compliance_ml_per_mmhg)

    @property
    def time_to_empty_s(self) -> float | None:
        if not (self._running and self._rate_c):
            return None
        return (self._loaded_pq - self._plunger_pq) / self._rate_c / _US_PER_S

    @property
    def alarms(self) -> frozenset:
        """Latched alarms: raised and not yet acknowledged."""
        return frozenset(self._latched)

    @property
    def active_alarms(self) -> frozenset:
        """Alarms whose cause is present now."""
        return frozenset(self._causes()) if self._powered else frozenset()

    @property
    def host_lost(self) -> bool:
        """COMMS_LOST's cause is present now (`Alarm.COMMS_LOST in active_alarms`, without
        working out the other causes: the CAN face asks on every tick)."""
        return self._powered and self._watchdog_expired()

    @property
    def watchdog_armed(self) -> bool:
        return self._wd_timeout_us is not None

    @property
    def watchdog_timeout_s(self) -> float | None:
        return None if self._wd_timeout_us is None else self._wd_timeout_us / _US_PER_S

    def status(self) -> PumpStatus:
        return PumpStatus(self.t_s, self._powered, self._running, self.rate_set_ml_h,
                          self.rate_actual_ml_h, self.infused_ml, self.remaining_ml,
                          self.pressure_mmhg, self.time_to_empty_s, self.alarms,
                          self.active_alarms, self.watchdog_armed)

    # ----- host operations -----
    def _require_power(self):
        if not self._powered:
            raise PumpRefusal(RefusalCode.POWERED_OFF, "the pump is powered off")

    def _require_no_blocking_alarm(self, what: str):
        blocking = self._latched & BLOCKING_ALARMS
        if blocking:
            names = ", ".join(sorted(a.name for a in blocking))
            raise PumpRefusal(RefusalCode.ALARM_ACTIVE, f"{what} refused: alarm {names} not acknowledged")

    def set_rate(self, rate_ml_h) -> float:
        """Accept a setpoint (0 or [min, limit] ml/h); return it as quantized."""
        self._require_power()
        if not _finite_number(rate_ml_h):
            raise PumpRefusal(RefusalCode.INVALID_VALUE, f"rate must be a finite number, got {rate_ml_h!r}")
        value = _decimal(rate_ml_h)
        cfg = self.config
        if value < 0:
            raise PumpRefusal(RefusalCode.OUT_OF_RANGE, f"rate {rate_ml_h} ml/h is negative")
        if 0 < value < _decimal(cfg.rate_min_ml_h):
            raise PumpRefusal(RefusalCode.OUT_OF_RANGE,
                              f"rate {rate_ml_h} ml/h is below the minimum {cfg.rate_min_ml_h} ml/h (0 is accepted)")
        if value > _decimal(cfg.rate_max_ml_h):
            raise PumpRefusal(RefusalCode.OUT_OF_RANGE,
                              f"rate {rate_ml_h} ml/h is above the pump's maximum {cfg.rate_max_ml_h} ml/h")
        if value > _decimal(cfg.syringe_rate_max_ml_h):
            raise PumpRefusal(RefusalCode.OUT_OF_RANGE,
                              f"rate {rate_ml_h} ml/h is above the {cfg.syringe_ml} ml syringe's "
                              f"maximum {cfg.syringe_rate_max_ml_h} ml/h")
        self._require_no_blocking_alarm("rate change")
        steps = (value * 100 / self._step_c).quantize(Decimal(1), rounding=ROUND_HALF_UP)
        self._rate_c = int(steps) * self._step_c
        return self.rate_set_ml_h

    def start(self) -> None:
        self._require_power()
        self._require_no_blocking_alarm("start")
        if self._loaded_pq == self._plunger_pq:
            raise PumpRefusal(RefusalCode.SYRINGE_EMPTY, "start refused: the syringe is empty")
        self._running = True

    def stop(self) -> None:
        self._require_power()
        self._running = False

    def acknowledge_alarms(self) -> frozenset:
        """Clear the latched alarms whose cause is gone; return them."""
        self._require_power()
        cleared = frozenset(self._latched - self._causes())
        self._latched -= cleared
        self._cleared_since_tick |= cleared
        return cleared

    def clear_volume_infused(self) -> None:
        self._require_power()
        self._vi_offset_pq = self._plunger_pq

    def set_occlusion_threshold_mmhg(self, threshold_mmhg) -> int:
        self._require_power()
        if not _finite_number(threshold_mmhg):
            raise PumpRefusal(RefusalCode.INVALID_VALUE, f"threshold must be a number, got {threshold_mmhg!r}")
        if threshold_mmhg not in OCCLUSION_THRESHOLDS_MMHG:
            raise PumpRefusal(RefusalCode.OUT_OF_RANGE,
                              f"occlusion threshold {threshold_mmhg} mmHg is not one of 100, 150, ..., 900")
        self._threshold_mmhg = int(threshold_mmhg)
        return self._threshold_mmhg

    def host_alive(self, t_s: float | None = None) -> None:
        """A valid frame from the host at t_s (default: the pump's time now)."""
        self._require_power()
        t_us = self._now_us if t_s is None else self._time_arg(t_s)
        self._last_alive_us = max(self._last_alive_us, t_us)

    def arm_watchdog(self, timeout_s: float | None = None, t_s: float | None = None) -> None:
        """A host has taken control: start counting from t_s (default now)."""
        self._require_power()
        timeout_s = self.config.watchdog_timeout_s if timeout_s is None else timeout_s
        if not _finite_number(timeout_s):
            raise PumpRefusal(RefusalCode.INVALID_VALUE, f"watchdog timeout must be a number, got {timeout_s!r}")
        timeout_us = _to_us(timeout_s)
        if timeout_us <= 0:
            raise PumpRefusal(RefusalCode.OUT_OF_RANGE, f"watchdog timeout must be > 0 s, got {timeout_s!r}")
        self._wd_timeout_us = timeout_us
        self._last_alive_us = self._now_us if t_s is None else self._time_arg(t_s)

    def disarm_watchdog(self) -> None:
        self._require_power()
        self._wd_timeout_us = None

    def _time_arg(self, t_s) -> int:
        if not _finite_number(t_s):
            raise PumpRefusal(RefusalCode.INVALID_VALUE, f"time must be a finite number, got {t_s!r}")
        return _to_us(t_s)

    # ----- fault hooks (tests, scenarios) -----
    def set_occlusion(self, occluded: bool) -> None:
        self._occluded = bool(occluded)

    def set_fault(self, fault: bool) -> None:
        self._fault = bool(fault)

    def set_remaining_ml(self, remaining_ml: float) -> None:
        """Move the plunger so that remaining_ml are left (loaded_ml adjusts)."""
        if not (_finite_number(remaining_ml) and 0 <= remaining_ml <= self.config.syringe_ml):
            raise ValueError(f"remaining_ml must be in [0, {self.config.syringe_ml}] ml, got {remaining_ml!r}")
        self._loaded_pq = self._plunger_pq + round(remaining_ml * _PQ_PER_ML)

    def load_syringe(self, volume_ml: float) -> None:
        """A new syringe of the configured size holding volume_ml; stops the pump.

        The slack is to be taken up again; the VI counter carries on.
        """
        if not (_finite_number(volume_ml) and 0 <= volume_ml <= self.config.syringe_ml):
            raise ValueError(f"volume_ml must be in [0, {self.config.syringe_ml}] ml, got {volume_ml!r}")
        self._running = False
        self._vi_offset_pq -= self._plunger_pq
        self._plunger_pq = 0
        self._loaded_pq = round(volume_ml * _PQ_PER_ML)
        self._slack_filled_au = 0

    def power_loss(self) -> None:
        self._powered = False
        self._running = False
        self._wd_timeout_us = None

    def power_on(self) -> None:
        """A fresh boot; the syringe and the VI counter are kept."""
        if self._powered:
            return
        self._powered = True
        self._rate_c = 0
        self._cleared_since_tick |= self._latched
        self._latched = set()

    # ----- simulation -----
    def tick(self, t_s: float, dt_s: float) -> PumpTick:
        """Advance from t_s to t_s + dt_s."""
        if not (_finite_number(t_s) and _finite_number(dt_s)):
            raise ValueError(f"tick needs finite t_s and dt_s, got {t_s!r}, {dt_s!r}")
        start_us, dt_us = _to_us(t_s), _to_us(dt_s)
        if dt_us <= 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        if start_us != self._now_us:
            raise ValueError(f"tick t_s={t_s!r} does not start where the pump's time is ({self.t_s} s)")
        end_us = start_us + dt_us
        out_before = self._out_au()
        raised: set[Alarm] = set()
        while True:
            if self._powered:
                self._update_alarms(raised)
            if self._now_us >= end_us:
                break
            next_us = min(end_us, self._next_event_us())
            self._advance(next_us - self._now_us)
            self._now_us = next_us
        delivered_au = self._out_au() - out_before
        self._delivered_au += delivered_au
        delivered_ml = delivered_au / _AU_PER_ML
        cleared = frozenset(self._cleared_since_tick)
        self._cleared_since_tick = set()
        return PumpTick(end_us / _US_PER_S, dt_us / _US_PER_S, delivered_ml,
                        delivered_au * _US_PER_H / dt_us / _AU_PER_ML,
                        frozenset(raised), cleared)

    def _out_au(self) -> int:
        """Volume that has left syringe and line, in line units (up to a constant)."""
        return self._plunger_pq * self._gain - self._slack_filled_au - self._trapped_au

    def _delivering(self) -> bool:
        return self._powered and self._running and self._rate_c > 0

    def _causes(self) -> set:
        causes = set()
        cfg = self.config
        remaining_pq = self._loaded_pq - self._plunger_pq
        if self._fault:
            causes.add(Alarm.FAULT)
        if remaining_pq <= 0:
            causes.add(Alarm.EMPTY)
        if (remaining_pq <= cfg.near_empty_ml * _PQ_PER_ML
                or (self._delivering()
                    and remaining_pq <= self._rate_c * cfg.near_empty_time_min * _US_PER_MIN)):
            causes.add(Alarm.NEAR_EMPTY)
        if self.pressure_mmhg >= self._threshold_mmhg - 1e-9:
            causes.add(Alarm.OCCLUSION)
        if self._watchdog_expired():
            causes.add(Alarm.COMMS_LOST)
        return causes

    def _watchdog_expired(self) -> bool:
        return self._wd_timeout_us is not None and self._now_us - self._last_alive_us >= self._wd_timeout_us

    def _update_alarms(self, raised: set) -> None:
        causes = self._causes()
        new = causes - self._latched
        if new:
            self._latched |= new
            raised |= new
        if self._running and causes & _STOPPING_BY_HOST_LOSS[self.config.on_host_loss]:
            self._running = False

    def _next_event_us(self) -> int:
        """The earliest instant after now at which an alarm cause may appear."""
        now = self._now_us
        nxt = math.inf
        if self._wd_timeout_us is not None and self._powered:
            expiry = self._last_alive_us + self._wd_timeout_us
            if expiry > now:
                nxt = expiry
        if self._delivering():
            remaining_pq = self._loaded_pq - self._plunger_pq
            nxt = min(nxt, now + max(1, _ceil_div(remaining_pq, self._rate_c)))
            if self._occluded:
                cfg = self.config
                threshold_au = math.ceil((self._threshold_mmhg - cfg.venous_pressure_mmhg)
                                         * cfg.line_compliance_ml_per_mmhg * _AU_PER_ML)
                missing_au = threshold_au - self._trapped_au
                if missing_au > 0:
                    nxt = min(nxt, now + _ceil_div(missing_au, self._rate_c * self._gain))
        return nxt

    def _advance(self, dt_us: int) -> None:
        if self._delivering():
            moved_pq = min(self._rate_c * dt_us, self._loaded_pq - self._plunger_pq)
            self._plunger_pq += moved_pq
            moved_au = moved_pq * self._gain
            if self._occluded:
                self._trapped_au += moved_au
            elif self._slack_filled_au < self._slack_au:
                gap_au = self._slack_au - self._slack_filled_au
                filled_au = self._slack_au - round(gap_au * math.exp(-moved_au / self._slack_au))
                # never take more than moved (rounding), never give back
                self._slack_filled_au = max(self._slack_filled_au,
                                            min(filled_au, self._slack_filled_au + moved_au))
        if self._trapped_au and not self._occluded:
            # release of the trapped volume (the post-occlusion bolus)
            self._trapped_au = round(self._trapped_au * math.exp(-dt_us / self._tau_line_us))
