"""The controller process's loop: BIS samples in, supervisor and algorithm, one rate command out.

    loop = ControlLoop(bis_client, pump_client, algorithm, supervisor, ControlLog(path))
    loop.install_signal_handlers()
    reason = loop.run()            # until SIGINT/SIGTERM, or the rig has gone

Time is the clock's (protocol/clock.py), the same object the drivers use:
"now" and "wait for input until t". The loop never knows whether it runs in
lockstep, beside a realtime rig or in front of real devices, and never takes
time from traffic. Each pass waits until the earliest of its timers (or
input), then:
- a control cycle when its trigger came: CAN, a SYNC (the PDO trigger, from
  whichever node produces it: with `sync_producer` the driver makes one every
  period, `next_sync_s`); Asena, a new BIS sample. Every sample that came
  is checked by the supervisor and the valid ones go to the algorithm, the
  supervisor decides at clock time now, and the rate goes out once (CAN:
  RPDO, with our heartbeat when due; Asena: `cycle(rate)`, its keep-alive first
  when due). Several samples queued (the loop was late) are all fed, one cycle.
- no trigger for `period_s + sample_overdue_s` since the last cycle (BIS lost,
  no SYNC): a cycle on the timer, then every `period_s`: the supervisor decides
  with no sample (hold, fallback). CAN: the rate goes out (an RPDO is the
  pump's setpoint, not a transaction); Asena: a changed rate goes out, an
  unchanged one is left to the keep-alive timer below.
- between cycles, the drivers' own timers: the Asena keep-alive every second
  (`next_keepalive_s`), our CAN heartbeat (`next_heartbeat_s`).
- Lost ports: a BIS port that fails is reopened every `reopen_every_s` (one
  attempt each; the supervisor meanwhile sees no samples); a pump is
  re-initialised through its driver, at most every `reopen_every_s`: CAN when
  it rebooted (boot-up seen: `pump_rebooted`; a silent CAN pump is not
  re-initialised blind), Asena when its port failed (before the next cycle),
  its remote control was refused, or the supervisor finds it silent. All of
  it is logged.
- The end: SIGINT/SIGTERM (`stop()`), the clock channel closed or the
  endpoints file removed (the rig closed), or nothing heard from any device
  for `rig_gone_after_s` of the clock. The log ends with a `controller_end`
  record; the drivers are closed (the Asena one hands remote control back; the
  infusion is not stopped by the controller: the pump's own host-loss setting
  decides, as at a bedside).

The log (ControlLog): one JSON object per line, written after each cycle, with
`kind`, clock time `t_s` (null where there is none) and `wall_s` (time.time(),
for latency studies). Kinds: controller_start, bis_connected, pump_connected,
sample, algorithm, decision, event (each change a decision reports),
pump_status, emcy, command, keep_alive, acknowledge, reinitialise, port_lost,
reconnect, bis_clock_reset, error, controller_end.

Wall clock: only for `wall_s` in the log and the pace of looking for the
endpoints file; every timer of the loop and the drivers is on the clock.
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import json
import math
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from typing import Protocol

import can

from controller.bis_client import BisPortLost
from controller.bis_sample import BisSample
from controller.state_file import StateFile
from controller.supervisor import RATE_TOLERANCE_MG_MIN, Decision, PumpObservation, Supervisor
from protocol import pump_profile as pp
from protocol.asena import AsenaAlarm, ErrorCode
from protocol.clock import ClockLost, WallClock
from protocol.links import LinkError

# Errors of a port or bus that went away (serial.SerialException is an OSError).
LINK_ERRORS = (OSError, LinkError)
BIS_ERRORS = (*LINK_ERRORS, BisPortLost)
REOPEN_ATTEMPT_WAIT_S = 0.0     # one attempt per try: the loop paces the retries itself
# mg/min between what the pump took and the algorithm's output beyond which the algorithm is
# told (anti-windup): above the wire's quantization (0.01 ml/h: 0.0017 mg/min at 10 mg/ml) and
# the pumps' minimum rate (0.1 ml/h: 0.017 mg/min), which are not a cap.
TRACK_TOLERANCE_MG_MIN = RATE_TOLERANCE_MG_MIN
# Clock s between keep-alives while they fail (Asena): a lossy line still feeds the pump's
# 4 s watchdog, without a keep-alive storm.
KEEPALIVE_RETRY_S = 0.25


# --- what the loop needs from the drivers ------------------------------------------

class BisClient(Protocol):
    """What controller/bis_client.py must offer.

    `BisClient(port, mode="binary" | "ascii")`; `connect()` opens the port and
    starts the output (binary: SEND_PROCESSED_VARS; ASCII: the start command);
    `read_samples(timeout_s)` returns every complete sample decoded so far,
    waiting up to timeout_s (wall clock) for the first one (0: never blocks),
    [] if none; `reopen(wait_s)` closes, reopens and restarts the output (a
    monitor restart), trying for up to wait_s (0: one attempt). A port that is
    gone raises BisPortLost (or OSError / LinkError) from read_samples, reopen
    and connect; wire garbage never raises. Sample times never go back
    (SampleClock copes if they do).
    """

    def connect(self) -> None: ...

    def read_samples(self, timeout_s: float) -> list[BisSample]: ...

    def reopen(self, wait_s: float) -> None: ...

    def close(self) -> None: ...


class CanPumpClient(Protocol):
    """The part of controller.pump_can_client.CanopenPumpClient the loop uses."""

    def connect(self): ...

    def take_sync(self) -> bool: ...          # a SYNC came since the last call

    def begin_cycle(self, t_s: float) -> None: ...   # a due heartbeat goes with the RPDO

    def send_heartbeat_if_due(self, t_s: float) -> bool: ...

    @property
    def next_heartbeat_s(self) -> float: ...

    @property
    def bus_closed(self) -> bool: ...         # the bus's other end closed (the rig has gone)

    def command_rate(self, rate_mg_min: float) -> float: ...

    @property
    def status(self): ...                     # PumpCanStatus | None (alarm_flags, ...)

    def emergencies(self) -> list: ...        # PumpEmergency(sync, code, error_register, alarm_flags)

    @property
    def last_pump_heartbeat_t_s(self) -> float | None: ...

    @property
    def pump_rebooted(self) -> bool: ...

    def reinitialise(self): ...

    def acknowledge_alarms(self) -> None: ...

    def close(self) -> None: ...


class AsenaPumpClient(Protocol):
    """The part of controller.pump_serial_client.AsenaPumpClient the loop uses."""

    def connect(self): ...

    def begin_cycle(self, t_s: float | None = None) -> bool: ...  # the cycle's first command, sent ahead

    def cycle(self, rate_mg_min: float, t_s: float | None = None): ...  # CycleResult; PumpTimeout / PumpPortLost

    def keep_alive(self, t_s: float | None = None): ...   # REMOTE_CTRL (its own timer: next_keepalive_s)

    @property
    def next_keepalive_s(self) -> float: ...

    def alarm(self): ...                      # AlarmReply

    def acknowledge_alarms(self): ...

    def reopen(self, wait_s: float = 5.0): ...

    def close(self) -> None: ...


# --- settings, log, clock ----------------------------------------------------------

@dataclass(frozen=True)
class LoopSettings:
    period_s: float = 1.0              # clock s: the control period (the BIS sample period, Ts)
    sample_overdue_s: float = 0.5      # clock s: no trigger for period_s + this: a cycle on the timer
    reopen_every_s: float = 1.0        # clock s: retry a lost port / re-initialise a pump this often
    reopen_wait_s: float = 0.2         # clock s: how long one Asena reopen may wait for the port
    rig_gone_after_s: float = 30.0     # clock s: nothing heard from any device: end
    check_rig_every_s: float = 1.0     # wall: look for the endpoints file this often
    state_every_s: float = 1.0         # clock s: write the state file at most this often
    state_max_age_s: float = 600.0     # a state file older than this is not taken over

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"loop setting {f.name} must be a number > 0, got {value!r}")


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}   # a dataclass type -> its field names (fields() is slow)


def _jsonable(value):
    # What a record's value is written as (objects the C encoder does not know, and
    # whole records holding a non-finite float, come here; see _encode): the common
    # types first, by exact type (an Enum, a subclass or anything else takes the
    # general path below).
    kind = type(value)
    if kind is str or kind is int or kind is bool or value is None:
        return value
    if kind is float:
        return value if math.isfinite(value) else str(value)
    if kind is dict:
        return {str(k): _jsonable(v) for k, v in value.items()}
    names = _FIELD_NAMES.get(kind)
    if names is None and dataclasses.is_dataclass(value) and not isinstance(value, type):
        names = _FIELD_NAMES[kind] = tuple(f.name for f in dataclasses.fields(value))
    if names is not None:
        return {name: _jsonable(getattr(value, name)) for name in names}
    if isinstance(value, enum.Enum):
        return _jsonable(value.value)
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (set, frozenset)):
        return sorted(_jsonable(v) for v in value)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return str(value)


# json.dumps(allow_nan=False, separators=(",", ":")) without building an encoder per record
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def _json_default(value):
    """For the C encoder, what it does not know: a dataclass seen before field by field
    (the values go back to the encoder), a set sorted, anything else as _jsonable makes it."""
    kind = type(value)
    names = _FIELD_NAMES.get(kind)
    if names is not None:
        return {name: getattr(value, name) for name in names}
    if kind is frozenset or kind is set:      # the alarm names of every pump_status record
        return sorted(_jsonable(v) for v in value)
    return _jsonable(value)


# json's C encoder, made once (JSONEncoder.encode makes one per call: a third of a
# small record's cost), taking the plain values itself (str, int, finite float, bool,
# None, lists, tuples, dicts) and asking _json_default only for the others: five
# records a CAN tick, which cost a sixth of the controller's CPU when every value went
# through _jsonable. No circular check: the loop's records are trees.
_C_MAKE_ENCODER = getattr(json.encoder, "c_make_encoder", None)
if _C_MAKE_ENCODER is not None:
    _fast_chunks = _C_MAKE_ENCODER(None, _json_default, json.encoder.encode_basestring_ascii, None,
                                   ":", ",", False, False, False)

    def _fast_encode(record: dict) -> str:
        return "".join(_fast_chunks(record, 0))
else:   # a Python without json's C accelerator
    _fast_encode = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_json_default).encode


def _encode(record: dict) -> str:
    """The record's JSON text, as _ENCODER.encode(_jsonable(record)) gives it as long as
    the dicts it holds have no bool or None keys, as the loop's have not (_jsonable
    writes keys with str(), the encoder those as true, false, null)."""
    try:
        return _fast_encode(record)
    except (ValueError, TypeError):   # a non-finite float, a key of another type: as _jsonable says
        return _ENCODER.encode(_jsonable(record))


class ControlLog:
    """JSON lines. `target`: a path, a text file, or None (stdout).

    `write` stamps a record and keeps it; `flush` encodes and writes what was
    kept. The loop flushes after every cycle, once the cycle's command is on
    the wire, so encoding never delays a command (hil bench: it was a tenth
    of a lockstep tick), and after start-up and at the end. A process killed
    outright loses at most the records of the cycle it was in."""

    def __init__(self, target=None, wall_clock=time.time):
        self._wall = wall_clock
        if target is None or target == "-":
            import sys
            self._file, self._own = sys.stdout, False
        elif hasattr(target, "write"):
            self._file, self._own = target, False
        else:
            self._file, self._own = open(target, "a", encoding="utf-8"), True
        self._pending: list[tuple[str, float | None, float, dict]] = []   # (kind, t_s, wall, fields)
        self.records = 0

    def write(self, kind: str, t_s: float | None, **fields) -> None:
        # the wall clock now; rounding (a microsecond each) waits for flush
        self._pending.append((kind, t_s, self._wall(), fields))
        self.records += 1

    def flush(self) -> None:
        if not self._pending:
            return
        # encoded only now: what the loop logs is immutable or made fresh for the record
        lines = [_encode({"kind": kind, "t_s": t_s, "wall_s": round(wall, 6), **fields}) + "\n"
                 for kind, t_s, wall, fields in self._pending]
        self._pending.clear()
        self._file.write("".join(lines))
        self._file.flush()

    def close(self) -> None:
        self.flush()
        if self._own and not self._file.closed:
            self._file.close()


class SampleClock:
    """Sample times made monotonic, as the algorithm and supervisor need them:
    a source that restarts its count (a BIS monitor restart) continues one
    `restart_step_s` after the last time."""

    def __init__(self, restart_step_s: float = 1.0):
        self.restart_step_s = restart_step_s
        self.offset_s = 0.0
        self.last_s: float | None = None

    def map(self, t_s) -> tuple[float, bool]:
        """(monotonic time, whether the source's clock went back)."""
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s)):
            return (self.last_s if self.last_s is not None else 0.0), False
        mapped = t_s + self.offset_s
        went_back = False
        if self.last_s is not None and mapped < self.last_s:
            self.offset_s += self.last_s + self.restart_step_s - mapped
            mapped = self.last_s + self.restart_step_s
            went_back = True
        self.last_s = mapped
        return mapped, went_back


# --- pump adapters: one normalised view of either driver ---------------------------

_EMCY_ALARMS = {code: alarm for alarm, code in pp.EMCY_CODES.items()}
_ASENA_ALARM_NAMES = {AsenaAlarm.OCCLUSION: "occlusion", AsenaAlarm.EMPTY: "empty",
                      AsenaAlarm.NEAR_EMPTY: "near_empty", AsenaAlarm.COMMS_LOST: "comms_lost",
                      AsenaAlarm.LOW_BATTERY: "battery_low", AsenaAlarm.FAULT: "fault"}


@functools.lru_cache(maxsize=256)    # the flags seldom change: one look-up a tick, not a scan of pp.Alarm
def can_alarm_names(flags: int | None) -> frozenset[str]:
    """Alarm flags (0x2115) as the supervisor's lower-case names."""
    flags = flags or 0
    names = {alarm.name.lower() for alarm in pp.Alarm if flags & alarm}
    unknown = flags & ~sum(int(a) for a in pp.Alarm)
    if unknown:
        names.add(f"alarm_bits_0x{unknown:08X}")
    return frozenset(names)


def asena_alarm_name(code) -> str | None:
    """An ALARM reply's code as a supervisor name (None: no alarm)."""
    if code == AsenaAlarm.NONE:
        return None
    if code in _ASENA_ALARM_NAMES:
        return _ASENA_ALARM_NAMES[code]
    return str(getattr(code, "value", code)).lower()   # a real pump's unknown code


class _CanPump:
    kind = "can"
    # A silent CAN pump is not re-initialised blind (each SDO attempt would
    # block the SYNC loop for its timeout): a restarted pump announces itself
    # with a boot-up, and then `pump_rebooted` asks for it.
    reinitialise_when_silent = False

    def __init__(self, client):
        self.client = client

    def connect(self):
        return self.client.connect()

    def observation(self, t_s: float) -> tuple[PumpObservation, list[tuple[str, dict]]]:
        records = []
        status = self.client.status
        alarms = can_alarm_names(status.alarm_flags) if status is not None else frozenset()
        if status is not None:
            records.append(("pump_status", {"status": status, "alarms": alarms}))
        emcy_alarms, codes = set(), []
        for emergency in self.client.emergencies():
            records.append(("emcy", {"emcy": emergency, "code_hex": f"0x{emergency.code:04X}",
                                     "alarms": can_alarm_names(emergency.alarm_flags)}))
            if emergency.code == pp.EMCY_ERROR_RESET:
                continue          # an alarm cleared: the flags say which remain
            codes.append(emergency.code)
            emcy_alarms |= can_alarm_names(emergency.alarm_flags)
            alarm = _EMCY_ALARMS.get(emergency.code)
            emcy_alarms.add(alarm.name.lower() if alarm is not None else f"emcy_0x{emergency.code:04X}")
        observation = PumpObservation(t_s, self.client.last_pump_heartbeat_t_s, alarms,
                                      frozenset(emcy_alarms), tuple(codes))
        return observation, records

    def delivery(self) -> tuple[float, bool, frozenset[str]]:
        """What the pump was doing at connect: (rate mg/min, infusing, alarms)."""
        info = self.client.info
        return info.ml_h_to_mg_min(info.rate_actual_ml_h), info.infusing, can_alarm_names(info.alarm_flags)

    def taken_mg_min(self, rate_ml_h: float) -> float:
        return self.client.info.ml_h_to_mg_min(rate_ml_h)

    def needs_reinitialise(self) -> bool:
        return bool(self.client.pump_rebooted)

    def reinitialise(self):
        return self.client.reinitialise()

    def acknowledge(self):
        self.client.acknowledge_alarms()

    def close(self):
        self.client.close()


class _AsenaPump:
    kind = "serial"
    reinitialise_when_silent = True

    def __init__(self, client, reopen_wait_s: float):
        from controller.pump_serial_client import PumpCommError, PumpPortLost, PumpTimeout
        self._errors = (PumpCommError, PumpPortLost, PumpTimeout)
        self.client = client
        self.reopen_wait_s = reopen_wait_s
        self.last_t_s: float | None = None        # bus time of the last exchange attempted
        self.last_heard_t_s: float | None = None
        self.last_heard_wall_s: float | None = None
        self.alarms: frozenset[str] = frozenset()
        self.port_lost = False
        self.needs_reconnect = False               # remote control refused: take it again

    def connect(self):
        info = self.client.connect()
        self.port_lost = self.needs_reconnect = False
        return info

    def delivery(self) -> tuple[float, bool, frozenset[str]]:
        """What the pump was doing at connect, before remote control was taken (INF,
        ALARM): (rate mg/min, infusing, alarms). Raises if it did not answer."""
        status = getattr(self.client, "status_at_connect", None)
        if status is None:
            raise RuntimeError("the pump did not answer INF at connect")
        alarms = frozenset()
        if status.alarm_active:
            reply = getattr(self.client, "alarm_at_connect", None)
            alarms = frozenset({(asena_alarm_name(reply.code) if reply is not None else None)
                                or "unknown_alarm"})
        return self.client.ml_h_to_mg_min(status.rate_ml_h), bool(status.running), alarms

    def observation(self, t_s: float) -> tuple[PumpObservation, list]:
        attempted = self.last_t_s if self.last_t_s is not None else t_s
        return PumpObservation(attempted, self.last_heard_t_s, self.alarms), []

    def _exchange(self, t_s: float, call, wall_s: float) -> tuple[object | None, dict]:
        PumpCommError, PumpPortLost, PumpTimeout = self._errors
        self.last_t_s = t_s
        try:
            result = call()
        except PumpPortLost as error:
            self.port_lost = True
            return None, {"ok": False, "error": str(error), "port_lost": True}
        except PumpTimeout as error:
            return None, {"ok": False, "error": str(error), "timeout": True}
        except PumpCommError as error:
            return None, {"ok": False, "error": str(error)}
        self.last_heard_t_s, self.last_heard_wall_s = t_s, wall_s
        return result, {"ok": True}

    def begin_cycle(self, t_s: float) -> None:
        """The cycle at bus time t_s is coming: its first command goes out now (a failure
        shows in cycle())."""
        self.client.begin_cycle(t_s)

    def cycle(self, t_s: float, rate_mg_min: float, wall_s: float) -> dict:
        # the bus time: the driver sends REMOTE_CTRL only when due by the pump's watchdog
        # (protocol/spec/asena.md, "Keep-alive rule")
        result, record = self._exchange(t_s, lambda: self.client.cycle(rate_mg_min, t_s=t_s), wall_s)
        if result is None:
            return record
        record.update(result=result, ok=result.ok)
        alarms = set(self.alarms)
        status = result.status
        if status is not None:
            alarms = set()
            if status.alarm_active:
                alarms.add(self._alarm_name())
        for error in result.errors:
            code = getattr(error, "code", None)
            if code == ErrorCode.OUT_OF_RANGE:
                alarms.add("setpoint_refused")
            elif code in (ErrorCode.NOT_REMOTE, ErrorCode.BAD_KEY):
                alarms.add("remote_refused")
                self.needs_reconnect = True
        self.alarms = frozenset(alarms)
        record["alarms"] = self.alarms
        return record

    def _alarm_name(self) -> str:
        PumpCommError = self._errors[0]
        try:
            reply = self.client.alarm()
        except PumpCommError:
            return "unknown_alarm"
        return asena_alarm_name(reply.code) or "unknown_alarm"

    def keep_alive(self, t_s: float, wall_s: float) -> dict:
        reply, record = self._exchange(t_s, lambda: self.client.keep_alive(t_s=t_s), wall_s)
        if reply is not None:
            record["reply"] = reply
            if getattr(reply, "code", None) in (ErrorCode.NOT_REMOTE, ErrorCode.BAD_KEY):
                self.needs_reconnect = True
        return record

    def needs_reinitialise(self) -> bool:
        return self.port_lost or self.needs_reconnect

    def reinitialise(self):
        if self.port_lost:
            info = self.client.reopen(wait_s=self.reopen_wait_s)
        else:
            info = self.client.connect()
        self.port_lost = self.needs_reconnect = False
        return info

    def acknowledge(self):
        return self.client.acknowledge_alarms()

    def close(self):
        self.client.close()


def pump_kind_of(client) -> str:
    """"can" or "serial", from the driver's methods."""
    if hasattr(client, "take_sync") and hasattr(client, "command_rate"):
        return "can"
    if hasattr(client, "cycle"):
        return "serial"
    raise ValueError(f"{type(client).__name__} is neither a CAN pump client (take_sync, command_rate) "
                     "nor an Asena one (cycle)")


# --- the loop ---------------------------------------------------------------------------

class ControlLoop:
    def __init__(self, bis_client: BisClient, pump_client, algorithm, supervisor: Supervisor,
                 log: ControlLog, *, settings: LoopSettings | None = None,
                 endpoints_path: str | os.PathLike | None = None, clock=None,
                 max_cycles: int | None = None, wall_monotonic=time.monotonic,
                 state_file: StateFile | None = None, resume_rate_mg_min: float | None = None,
                 alarm_stream=None):
        self.bis = bis_client
        self.state_file = state_file
        self.resume_rate_mg_min = resume_rate_mg_min
        self.alarm_stream = alarm_stream if alarm_stream is not None else sys.stderr
        self.algorithm = algorithm
        self.supervisor = supervisor
        self.log = log
        self.settings = settings or LoopSettings()
        # one clock for the loop and both drivers (they were given it; a WallClock else)
        self.clock = clock if clock is not None else getattr(bis_client, "clock", None) or WallClock()
        self.endpoints_path = endpoints_path
        self.max_cycles = max_cycles
        self._wall = wall_monotonic
        kind = pump_kind_of(pump_client)
        self.pump = _CanPump(pump_client) if kind == "can" else _AsenaPump(pump_client,
                                                                           self.settings.reopen_wait_s)
        self.pump_kind = kind
        self.sample_clock = SampleClock()
        self.cycles = 0
        self.t_s: float | None = None              # clock time of the last decision
        self.counters = {"samples": 0, "fed": 0, "commands": 0, "command_failures": 0,
                         "keep_alives": 0, "heartbeats": 0, "timer_cycles": 0, "bis_port_lost": 0,
                         "reconnects": 0, "reinitialisations": 0, "tracked": 0, "alarms": 0,
                         "state_saves": 0}
        self._stop_reason: str | None = None
        self._last_rate: float | None = None       # last rate commanded
        self._samples: list[BisSample] = []        # read, waiting for the cycle (CAN: its SYNC)
        self._bis_lost = False
        self._bis_failures = 0
        self._bis_next_try_s = 0.0
        self._reinit_next_try_s = -math.inf
        self._next_cycle_s = math.inf              # a cycle on the timer (no trigger came)
        self._keepalive_retry_s = -math.inf        # Asena: a failed keep-alive is tried again then
        self._last_heard_s = 0.0                   # clock time anything came from a device
        self._heard_counts = 0
        self._next_rig_check_wall = 0.0

    # -- control ---------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        if self._stop_reason is None:
            self._stop_reason = reason

    def install_signal_handlers(self) -> None:
        def handler(signum, frame):
            self.stop(f"signal {signal.Signals(signum).name}")
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def run(self) -> str:
        """Connect both devices, run until stopped; returns why it ended."""
        alg = self.algorithm
        clock = self.clock
        self.log.write("controller_start", clock.now(), algorithm=alg.name, target_bis=alg.target_bis,
                       seed=alg.seed, algorithm_settings=getattr(alg, "settings", None),
                       supervisor=self.supervisor.settings, loop=self.settings, pump=self.pump_kind,
                       clock=clock.mode, speed=clock.speed)
        try:
            self.bis.connect()
            self.log.write("bis_connected", clock.now())
            info = self.pump.connect()
            self.log.write("pump_connected", clock.now(), info=info)
            self._start(clock.now())
            self.log.flush()                 # the session waits for pump_connected
            now = clock.now()
            self._last_heard_s = now
            self._next_cycle_s = now + self.settings.period_s + self.settings.sample_overdue_s
            while self._stop_reason is None:
                self._pass()                 # the records are written in its wait (idle_work)
                self._check_rig()
                if self.max_cycles is not None and self.cycles >= self.max_cycles:
                    self.stop("max_cycles")
        except ClockLost as error:
            self.stop(f"rig gone: {error}")
        except BaseException as error:
            self.stop(f"error: {error!r}")
            self.log.write("error", None, error=repr(error), traceback=traceback.format_exc())
            raise
        finally:
            self._finish()
        return self._stop_reason

    def _start(self, now: float) -> None:
        """Take over the saved state, if any, and start from what the pump is doing (bumpless)."""
        if self.state_file is not None:
            loaded, message = self.state_file.load(self.algorithm.name, self.algorithm.target_bis, self.clock)
            if loaded is not None:
                try:
                    self.algorithm.restore(loaded.algorithm_state)
                    self.supervisor.restore(loaded.supervisor_state, now, loaded.elapsed_s)
                except (ValueError, TypeError, KeyError) as error:
                    self.algorithm.reset()
                    self.supervisor.reset()
                    loaded, message = None, f"state file {self.state_file.path} does not fit ({error}): ignored"
            self.log.write("state", now, path=str(self.state_file.path), taken=loaded is not None,
                           message=message, saved_delivered_mg_min=self.supervisor.delivered_mg_min
                           if loaded is not None else None)
            print(f"hil controller: {message}", file=self.alarm_stream, flush=True)
        try:
            rate, infusing, alarms = self.pump.delivery()
        except ClockLost:
            raise
        except Exception as error:   # unknown: taken as stopped, and said
            self.log.write("error", now, device="pump", error=f"reading what the pump delivers: {error!r}")
            rate, infusing, alarms = 0.0, False, frozenset()
        stopped_by_alarm = not infusing and bool(alarms - set(self.supervisor.settings.advisory_alarms))
        info = getattr(self.pump.client, "info", None)
        rate_max = getattr(info, "rate_max_mg_min", None)     # the pump's own limit (syringe, EDS)
        notes = self.supervisor.start(now, rate, infusing, stopped_by_alarm, self.resume_rate_mg_min,
                                      rate_max if isinstance(rate_max, (int, float)) else None)
        self.log.write("start", now, pump_rate_mg_min=rate, pump_infusing=infusing, pump_alarms=alarms,
                       resume_rate_mg_min=self.resume_rate_mg_min, start_rate_mg_min=self.supervisor.rate_mg_min,
                       notes=notes)

    def _save_state(self, t_s: float) -> None:
        """The state file, when due: right after a cycle's command, before this end says it
        is idle (so a kill finds the state of the last cycle, whatever the timing)."""
        if self.state_file is None or not self.state_file.due(t_s):
            return
        error_before = self.state_file.error
        if self.state_file.save(t_s, self.clock.mode, self.algorithm, self.supervisor):
            self.counters["state_saves"] += 1
        elif self.state_file.error != error_before:     # said once, tried again each second
            self.log.write("error", t_s, device="state", error=self.state_file.error)
            print(f"hil controller: {self.state_file.error}", file=self.alarm_stream, flush=True)

    def _finish(self) -> None:
        self.log.write("controller_end", self.t_s, reason=self._stop_reason, cycles=self.cycles,
                       counters=self.counters, decisions=self.supervisor.counts,
                       samples_rejected=self.supervisor.rejected)
        self.log.flush()
        for name, close in (("bis", self.bis.close), ("pump", self.pump.close)):
            try:
                close()
            except Exception as error:   # closing goes on for the other device
                self.log.write("error", None, device=name, error=f"closing: {error!r}")
        self.log.flush()

    # -- one pass: wait, then what is due ------------------------------------------------
    def _wake_s(self) -> float:
        """The earliest timer: a cycle on the timer, the pump driver's keep-alive or
        heartbeat, a port to retry."""
        wake = self._next_cycle_s
        if self.pump_kind == "can":
            wake = min(wake, self.pump.client.next_heartbeat_s, getattr(self.pump.client, "next_sync_s", math.inf))
        else:
            wake = min(wake, max(self.pump.client.next_keepalive_s, self._keepalive_retry_s))
        if self._bis_lost:
            wake = min(wake, self._bis_next_try_s)
        return wake

    def _pass(self) -> None:
        clock = self.clock
        self._samples += self._read_bis()      # what the last pass's own waits drained
        if not self._trigger_pending():
            # the records are written while the clock knows this end waits: in lockstep the
            # rig's next instant is not held up by them
            clock.wait(self._wake_s(), idle_work=self.log.flush)
            self._samples += self._read_bis()
        now = clock.now()
        if self.pump_kind == "can":
            client = self.pump.client
            if now >= getattr(client, "next_sync_s", math.inf):
                client.produce_sync(now)          # --sync-producer: no other node makes SYNC
            triggered = client.take_sync()
            if not triggered and client.bus_closed:
                self.stop("rig gone: CAN bus closed")
                return
        else:
            triggered = bool(self._samples)
        self._heard(now)
        if triggered:
            self._cycle(now)
            self._next_cycle_s = now + self.settings.period_s + self.settings.sample_overdue_s
            self._save_state(now)
        elif now >= self._next_cycle_s:
            self.counters["timer_cycles"] += 1
            self._cycle(now, on_timer=True)
            self._next_cycle_s = now + self.settings.period_s
            self._save_state(now)
        else:
            self._driver_timers(now)

    def _trigger_pending(self) -> bool:
        if self.pump_kind == "can":
            return self.pump.client.sync_pending
        return bool(self._samples)

    def _heard(self, now: float) -> None:
        """Anything read on any channel counts as a sign of the devices (rig_gone_after_s)."""
        total = sum(ch.read for ch in (getattr(self.bis, "_counts", None),
                                       getattr(self.pump.client, "_counts", None)) if ch is not None)
        if total != self._heard_counts:
            self._heard_counts = total
            self._last_heard_s = now

    def _driver_timers(self, now: float) -> None:
        if self.pump_kind == "can":
            if self.pump.client.send_heartbeat_if_due(now):
                self.counters["heartbeats"] += 1
            return
        if now >= max(self.pump.client.next_keepalive_s, self._keepalive_retry_s):
            was_lost = self.pump.port_lost
            record = self.pump.keep_alive(now, self._wall())
            if not record.get("ok"):     # the pump may not have it: again soon, not at once
                self._keepalive_retry_s = self.clock.now() + KEEPALIVE_RETRY_S
            self.counters["keep_alives"] += 1
            self.log.write("keep_alive", now, **record)
            if record.get("port_lost") and not was_lost:
                self.log.write("port_lost", now, device="pump", error=record.get("error"))
            self._follow_up_pump(now)

    def _cycle(self, now: float, on_timer: bool = False) -> None:
        samples, self._samples = self._samples, []
        if self.pump_kind == "serial" and samples:
            self.pump.begin_cycle(now)      # the pump answers while the rate is worked out
        proposed = self._feed(samples, now)
        observation, records = self.pump.observation(now)
        for kind, fields in records:
            self.log.write(kind, now, **fields)
        decision = self.supervisor.decide(now, proposed, observation)
        self._log_decision(decision, on_timer)
        rate = decision.rate_mg_min
        if self.pump_kind == "can":
            self._can_command(now, rate, on_timer)
        elif not on_timer or (self._last_rate is None and rate > 0) or (
                self._last_rate is not None and rate != self._last_rate):
            self._serial_command(now, rate, on_timer)
        self._follow_up(now, decision)
        self.cycles += 1

    def _can_command(self, t_s: float, rate_mg_min: float, on_timer: bool = False) -> None:
        client = self.pump.client
        client.begin_cycle(t_s)
        extra = {"on_timer": True} if on_timer else {}
        try:
            rate_ml_h = client.command_rate(rate_mg_min)
            self.log.write("command", t_s, rate_mg_min=rate_mg_min, rate_ml_h=rate_ml_h, **extra)
            self.counters["commands"] += 1
            self._last_rate = rate_mg_min
            self._delivered(t_s, self.pump.taken_mg_min(rate_ml_h))
        except (can.CanError, RuntimeError, ValueError, *LINK_ERRORS) as error:
            self.counters["command_failures"] += 1
            self.log.write("command", t_s, rate_mg_min=rate_mg_min, ok=False, error=repr(error), **extra)

    def _serial_command(self, t_s: float, rate_mg_min: float, on_timer: bool = False) -> None:
        if self.pump.needs_reinitialise():     # port lost or remote refused: try first
            self._reinitialise(t_s, "port lost or remote control refused")
        was_lost = self.pump.port_lost
        record = self.pump.cycle(t_s, rate_mg_min, self._wall())
        extra = {"on_timer": True} if on_timer else {}
        self.log.write("command", t_s, rate_mg_min=rate_mg_min, **extra, **record)
        if record.get("ok"):
            self.counters["commands"] += 1
            self._last_rate = rate_mg_min
            self._delivered(t_s, record["result"].rate_mg_min)
        else:
            self.counters["command_failures"] += 1
            if record.get("port_lost") and not was_lost:   # once per loss, not per cycle
                self.log.write("port_lost", t_s, device="pump", error=record.get("error"))

    def _delivered(self, t_s: float, taken_mg_min: float | None) -> None:
        """What the pump took (after every cap and its quantization): the supervisor's
        look-back, and the algorithm's anti-windup while it is in control."""
        if taken_mg_min is None:
            return
        self.supervisor.delivered(t_s, taken_mg_min)
        alg = self.algorithm
        if self.supervisor.algorithm_in_control and abs(taken_mg_min - alg.rate_mg_min) > TRACK_TOLERANCE_MG_MIN:
            before = alg.rate_mg_min
            alg.track(taken_mg_min)
            self.counters["tracked"] += 1
            self.log.write("track", t_s, reason="delivered", algorithm_rate_mg_min=before,
                           delivered_mg_min=taken_mg_min)

    # -- shared steps ------------------------------------------------------------------------
    def _feed(self, samples: list[BisSample], t_s: float) -> float | None:
        """Check every sample at clock time t_s, feed the valid ones; the newest output or None.
        The algorithm gets the device's own sample times (made monotonic by SampleClock); a
        check that says start_from (after a start or a resume) starts it from that rate."""
        proposed = None
        checks = self.supervisor.check_samples(samples, t_s) if samples else ()
        for sample, check in zip(samples, checks):
            sample_t_s, went_back = self.sample_clock.map(sample.t_s)
            if went_back:
                self.log.write("bis_clock_reset", t_s, sample_t_s=sample.t_s, continued_at_s=sample_t_s)
            self.counters["samples"] += 1
            self.log.write("sample", t_s, sample_t_s=sample_t_s, sample=sample, fed=check.fed,
                           reasons=check.reasons)
            if not check.fed:
                continue
            self.counters["fed"] += 1
            try:
                proposed = self.algorithm.update(sample.bis, sample_t_s)
                if check.start_from_mg_min is not None:
                    self.algorithm.track(check.start_from_mg_min)
                    self.log.write("track", t_s, reason="bumpless", algorithm_rate_mg_min=proposed,
                                   delivered_mg_min=check.start_from_mg_min)
                    proposed = self.algorithm.rate_mg_min
                    self.counters["tracked"] += 1
            except Exception as error:   # a broken algorithm must not stop the supervisor
                proposed = math.nan
                self.log.write("error", t_s, device="algorithm", error=repr(error))
            self.log.write("algorithm", t_s, rate_mg_min=proposed, sample_t_s=sample_t_s)
        return proposed

    def _log_decision(self, decision: Decision, on_timer: bool = False) -> None:
        extra = {"on_timer": True} if on_timer else {}
        fields = decision.record()
        t_s = fields.pop("t_s")
        fields["decision"] = fields.pop("kind")      # the record's own kind is "decision"
        self.t_s = t_s
        self.log.write("decision", t_s, **fields, **extra)
        for change in decision.changes:
            self.log.write("event", t_s, event=change, decision=decision.kind, rate_mg_min=decision.rate_mg_min)
        for alarm in decision.operator_alarms:
            self.counters["alarms"] += 1
            self.log.write("alarm", alarm.t_s, **alarm.record())
            print(f"hil controller: alarm {alarm.priority} {alarm.name} {alarm.state} at t = {alarm.t_s:.1f} s: "
                  f"{alarm.text}", file=self.alarm_stream, flush=True)

    def _follow_up(self, t_s: float, decision: Decision) -> None:
        if decision.acknowledge:
            try:
                reply = self.pump.acknowledge()
                self.log.write("acknowledge", t_s, alarms=decision.alarms, reply=reply)
            except ClockLost:
                raise
            except Exception as error:   # the driver's failure is logged, the loop goes on
                self.log.write("acknowledge", t_s, alarms=decision.alarms, ok=False, error=repr(error))
        if decision.reinitialise and self.pump.reinitialise_when_silent:
            self._reinitialise(t_s, "pump silent")
        else:
            self._follow_up_pump(t_s)

    def _follow_up_pump(self, t_s: float) -> None:
        if self.pump.needs_reinitialise():
            self._reinitialise(t_s, "pump rebooted, port lost or remote control refused")

    def _reinitialise(self, t_s: float, why: str) -> None:
        """Reopen / re-initialise the pump through its driver, at most every reopen_every_s."""
        now = self.clock.now()
        if now < self._reinit_next_try_s:
            return
        self._reinit_next_try_s = now + self.settings.reopen_every_s
        try:
            info = self.pump.reinitialise()
        except ClockLost:
            raise
        except Exception as error:   # the driver's failure: retried at the next opportunity
            self.log.write("reinitialise", t_s, reason=why, ok=False, error=repr(error))
            return
        self.counters["reinitialisations"] += 1
        self.log.write("reinitialise", t_s, reason=why, ok=True, info=info)

    def _read_bis(self) -> list[BisSample]:
        now = self.clock.now()
        if self._bis_lost:
            if now < self._bis_next_try_s:
                return []
            self._bis_next_try_s = now + self.settings.reopen_every_s
            try:
                self.bis.reopen(wait_s=REOPEN_ATTEMPT_WAIT_S)
            except BIS_ERRORS as error:
                self._bis_failures += 1
                if self._bis_failures in (1, 10) or self._bis_failures % 100 == 0:
                    self.log.write("reconnect", now, device="bis", ok=False,
                                   attempts=self._bis_failures, error=repr(error))
                return []
            self._bis_lost = False
            self.counters["reconnects"] += 1
            self.log.write("reconnect", now, device="bis", ok=True, attempts=self._bis_failures + 1)
        try:
            return list(self.bis.read_samples(0))
        except BIS_ERRORS as error:
            self._bis_lost = True
            self._bis_failures = 0
            self._bis_next_try_s = now + self.settings.reopen_every_s
            self.counters["bis_port_lost"] += 1
            self.log.write("port_lost", now, device="bis", error=repr(error))
            return []

    def _check_rig(self) -> None:
        now = self.clock.now()
        self._heard(now)             # what the pass's own exchanges read
        limit = self.settings.rig_gone_after_s
        if now - self._last_heard_s > limit:
            self.stop(f"rig gone: nothing from any device for {now - self._last_heard_s:.1f} s "
                      f"(limit {limit:g} s)")
            return
        wall = self._wall()
        if wall < self._next_rig_check_wall:
            return
        self._next_rig_check_wall = wall + self.settings.check_rig_every_s
        if self.endpoints_path is not None and not os.path.exists(self.endpoints_path):
            self.stop("rig gone: endpoints file removed")
