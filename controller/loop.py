"""The controller process's loop: BIS samples in, supervisor and algorithm, one rate command out.

    loop = ControlLoop(bis_client, pump_client, algorithm, supervisor, ControlLog(path))
    loop.install_signal_handlers()
    reason = loop.run()            # until SIGINT/SIGTERM, or the rig has gone

One cycle (controller/README.md, "Loop"; ../notes on the rig's tick):
- CAN pump: every SYNC is a tick, t_s = the SYNC count (1 s each). The BIS
  port is drained without blocking (the rig writes the sample before SYNC),
  every sample is checked by the supervisor and the valid ones go to the
  algorithm, the supervisor decides, `command_rate` is called exactly once
  (the rig's window waits for that RPDO every tick). The client sends its
  heartbeat on SYNC.
- Asena pump: every wake-up with new BIS samples is a cycle, t_s = the newest
  sample's time (made monotonic by SampleClock), `cycle(rate)` is called
  exactly once (its terminal INF_RATE/INF_STOP closes the rig's window, which
  waits only on ticks where a sample went out). Several samples queued (the
  loop was late) are all checked and fed, but make one cycle. With no
  sample for `keepalive_every_s` of estimated bus time (no bus time exists
  then: see SampleClock and `_estimated_bus_time`) the supervisor decides at
  the estimated time (hold, fallback) and the pump gets a keep-alive, or a
  cycle when the rate must change.
- Lost ports: a BIS port that fails is reopened every `reopen_every_s` (wall
  clock, one attempt each; the supervisor meanwhile sees no samples, in bus
  time); a pump is re-initialised through its driver, at most every
  `reopen_every_s`: CAN when it rebooted (boot-up seen: `pump_rebooted`; a
  silent CAN pump is not re-initialised blind, each SDO attempt would block
  the SYNC loop), Asena when its port failed (before the next cycle), its
  remote control was refused, or the supervisor finds it silent. All of it is
  logged.
- The end: SIGINT/SIGTERM (`stop()`), the endpoints file removed (the rig
  closed), or no sign of the rig for `rig_gone_after_s` of wall clock (CAN:
  no SYNC; Asena: no BIS sample and no pump reply). The log ends with a
  `controller_end` record; the drivers are closed (the Asena one hands
  remote control back; the infusion is not stopped by the controller: the
  pump's own host-loss setting decides, as at a bedside).

The log (ControlLog): one JSON object per line, written after each cycle, with
`kind`, bus time `t_s` (null where there is none) and `wall_s` (time.time(),
for latency studies). Kinds: controller_start, bis_connected, pump_connected,
sample, algorithm, decision, event (each change a decision reports),
pump_status, emcy, command, keep_alive, acknowledge, reinitialise, port_lost,
reconnect, bis_clock_reset, error, controller_end.

Wall clock: only for I/O timeouts, reopen pacing and the rig-gone limit;
decisions use bus time, except the Asena pump with no BIS frames, where bus
time is estimated from the wall clock (see `_estimated_bus_time`).
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import json
import math
import os
import signal
import time
import traceback
from dataclasses import dataclass
from typing import Protocol

import can

from controller.bis_client import BisPortLost
from controller.bis_sample import BisSample
from controller.supervisor import Decision, PumpObservation, Supervisor
from protocol import pump_profile as pp
from protocol.asena import AsenaAlarm, ErrorCode
from protocol.links import LinkError

# Errors of a port or bus that went away (serial.SerialException is an OSError).
LINK_ERRORS = (OSError, LinkError)
BIS_ERRORS = (*LINK_ERRORS, BisPortLost)
REOPEN_ATTEMPT_WAIT_S = 0.0     # one attempt per try: the loop paces the retries itself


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

    def wait_sync(self, timeout_s: float) -> int | None: ...

    @property
    def bus_closed(self) -> bool: ...         # the bus's other end closed (the rig has gone)

    def command_rate(self, rate_mg_min: float) -> float: ...

    @property
    def status(self): ...                     # PumpCanStatus | None (alarm_flags, ...)

    def emergencies(self) -> list: ...        # PumpEmergency(sync, code, error_register, alarm_flags)

    @property
    def last_pump_heartbeat_sync(self) -> int | None: ...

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

    def keep_alive(self, t_s: float | None = None): ...   # REMOTE_CTRL when due by bus time t_s

    def alarm(self): ...                      # AlarmReply

    def acknowledge_alarms(self): ...

    def reopen(self, wait_s: float = 5.0): ...

    def close(self) -> None: ...


# --- settings, log, clock ----------------------------------------------------------

@dataclass(frozen=True)
class LoopSettings:
    sync_timeout_s: float = 1.0        # wall: one wait for a SYNC (then the rig checks run)
    sample_timeout_s: float = 1.0      # wall, divided by the rig's speed: one wait on the BIS port (Asena)
    keepalive_every_s: float = 2.0     # bus s (estimated): Asena keep-alive when samples stop (> the 1 s
                                       # sample period, so jitter is no gap; < a real GH's 4 s watchdog)
    reopen_every_s: float = 1.0        # wall: retry a lost port / re-initialise a pump this often
    reopen_wait_s: float = 0.2         # wall: how long one Asena reopen may wait for the port
    rig_gone_after_s: float = 30.0     # wall: no SYNC (CAN) / no sample and no pump reply (Asena): end
    check_rig_every_s: float = 1.0     # wall: look for the endpoints file this often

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
        last = self.client.last_pump_heartbeat_sync
        observation = PumpObservation(t_s, None if last is None else float(last), alarms,
                                      frozenset(emcy_alarms), tuple(codes))
        return observation, records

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
    if hasattr(client, "wait_sync") and hasattr(client, "command_rate"):
        return "can"
    if hasattr(client, "cycle"):
        return "serial"
    raise ValueError(f"{type(client).__name__} is neither a CAN pump client (wait_sync, command_rate) "
                     "nor an Asena one (cycle)")


# --- the loop ---------------------------------------------------------------------------

class ControlLoop:
    def __init__(self, bis_client: BisClient, pump_client, algorithm, supervisor: Supervisor,
                 log: ControlLog, *, settings: LoopSettings | None = None,
                 endpoints_path: str | os.PathLike | None = None, speed: float = 1.0,
                 max_cycles: int | None = None, monotonic=time.monotonic, sleep=time.sleep):
        self.bis = bis_client
        self.algorithm = algorithm
        self.supervisor = supervisor
        self.log = log
        self.settings = settings or LoopSettings()
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a number > 0, got {speed!r}")
        self.speed = float(speed)
        self.endpoints_path = endpoints_path
        self.max_cycles = max_cycles
        self._mono = monotonic
        self._sleep = sleep
        kind = pump_kind_of(pump_client)
        self.pump = _CanPump(pump_client) if kind == "can" else _AsenaPump(pump_client,
                                                                           self.settings.reopen_wait_s)
        self.pump_kind = kind
        self.clock = SampleClock()
        self.cycles = 0
        self.t_s: float | None = None              # bus time of the last decision
        self.counters = {"samples": 0, "fed": 0, "commands": 0, "command_failures": 0,
                         "keep_alives": 0, "bis_port_lost": 0, "reconnects": 0, "reinitialisations": 0}
        self._stop_reason: str | None = None
        self._last_rate: float | None = None       # last rate commanded
        self._bis_lost = False
        self._bis_failures = 0
        self._bis_next_try_s = 0.0
        self._reinit_next_try_s = 0.0
        self._start_s = 0.0
        self._last_sync_s = 0.0                    # wall (monotonic) of the last SYNC
        self._last_sample_s = 0.0                  # wall (monotonic) of the last BIS sample
        self._bus_anchor: tuple[float, float] | None = None   # (bus t_s, wall) of the last sample
        self._last_pump_t_s: float | None = None   # bus time of the last pump exchange (Asena)
        self._estimated_t_s: float | None = None   # the last decision at an estimated time (Asena)
        self._next_rig_check_s = 0.0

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
        self.log.write("controller_start", None, algorithm=alg.name, target_bis=alg.target_bis,
                       seed=alg.seed, algorithm_settings=getattr(alg, "settings", None),
                       supervisor=self.supervisor.settings, loop=self.settings, pump=self.pump_kind,
                       speed=self.speed)
        now = self._mono()
        self._start_s = self._last_sync_s = self._last_sample_s = now
        try:
            self.bis.connect()
            self.log.write("bis_connected", None)
            info = self.pump.connect()
            self.log.write("pump_connected", None, info=info)
            self.log.flush()                 # the session waits for pump_connected
            if self.pump_kind == "serial":
                self.pump.last_heard_wall_s = self._mono()
            now = self._mono()
            self._start_s = self._last_sync_s = self._last_sample_s = now
            while self._stop_reason is None:
                if self.pump_kind == "can":
                    self._can_cycle()
                else:
                    self._serial_cycle()
                self._check_rig()
                self.log.flush()             # the cycle's command is out: now the records
                if self.max_cycles is not None and self.cycles >= self.max_cycles:
                    self.stop("max_cycles")
        except BaseException as error:
            self.stop(f"error: {error!r}")
            self.log.write("error", None, error=repr(error), traceback=traceback.format_exc())
            raise
        finally:
            self._finish()
        return self._stop_reason

    def _finish(self) -> None:
        self.log.write("controller_end", self._current_t_s(), reason=self._stop_reason, cycles=self.cycles,
                       counters=self.counters, decisions=self.supervisor.counts,
                       samples_rejected=self.supervisor.rejected)
        self.log.flush()
        for name, close in (("bis", self.bis.close), ("pump", self.pump.close)):
            try:
                close()
            except Exception as error:   # closing goes on for the other device
                self.log.write("error", None, device=name, error=f"closing: {error!r}")
        self.log.flush()

    def _current_t_s(self) -> float | None:
        return self.t_s

    # -- CAN: one cycle per SYNC ---------------------------------------------------------
    def _can_cycle(self) -> None:
        client = self.pump.client
        try:
            sync = client.wait_sync(self.settings.sync_timeout_s)
        except (can.CanError, *LINK_ERRORS) as error:
            self.log.write("error", None, device="pump", error=f"waiting for SYNC: {error!r}")
            self._sleep(min(self.settings.sync_timeout_s, 0.1))
            return
        if sync is None:
            if client.bus_closed:
                self.stop("rig gone: CAN bus closed")
            return
        t_s = float(sync)
        self._last_sync_s = self._mono()
        samples = self._read_bis(0.0)
        proposed, _ = self._feed(self._timed(samples, t_s), t_s)
        observation, records = self.pump.observation(t_s)
        for kind, fields in records:
            self.log.write(kind, t_s, **fields)
        decision = self.supervisor.decide(t_s, proposed, observation)
        self._log_decision(decision)
        try:
            rate_ml_h = client.command_rate(decision.rate_mg_min)
            self.log.write("command", t_s, rate_mg_min=decision.rate_mg_min, rate_ml_h=rate_ml_h)
            self.counters["commands"] += 1
            self._last_rate = decision.rate_mg_min
        except (can.CanError, RuntimeError, ValueError, *LINK_ERRORS) as error:
            self.counters["command_failures"] += 1
            self.log.write("command", t_s, rate_mg_min=decision.rate_mg_min, ok=False, error=repr(error))
        self._follow_up(t_s, decision)
        self.cycles += 1

    # -- Asena: one cycle per BIS wake-up ---------------------------------------------------
    def _serial_cycle(self) -> None:
        samples = self._read_bis(self.settings.sample_timeout_s / self.speed)
        now = self._mono()
        if samples:
            self._last_sample_s = now
            timed = self._timed(samples, None)
            # the pump answers the cycle's first command while the rate is worked out
            self.pump.begin_cycle(timed[-1][3])
            proposed, t_s = self._feed(timed, None)
            self._bus_anchor = (t_s, now)
            decision = self.supervisor.decide(t_s, proposed, self.pump.observation(t_s)[0])
            self._log_decision(decision)
            self._serial_command(t_s, decision.rate_mg_min, now)
            self._follow_up(t_s, decision)
            self.cycles += 1
            return
        t_s = self._estimated_bus_time(now)
        if self._last_pump_t_s is not None and t_s - self._last_pump_t_s < self.settings.keepalive_every_s:
            return
        # No sample for a while: decide at the estimated time (hold, fallback)
        # and keep the pump's remote control alive; a rate change needs a cycle.
        self._estimated_t_s = t_s
        decision = self.supervisor.decide(t_s, None, self.pump.observation(t_s)[0])
        self._log_decision(decision, estimated=True)
        rate = decision.rate_mg_min
        if (self._last_rate is None and rate > 0) or (self._last_rate is not None and rate != self._last_rate):
            self._serial_command(t_s, decision.rate_mg_min, now, estimated=True)
        else:
            was_lost = self.pump.port_lost
            record = self.pump.keep_alive(t_s, now)
            self._last_pump_t_s = t_s
            self.counters["keep_alives"] += 1
            self.log.write("keep_alive", t_s, estimated=True, **record)
            if record.get("port_lost") and not was_lost:
                self.log.write("port_lost", t_s, device="pump", error=record.get("error"))
        self._follow_up(t_s, decision)

    def _estimated_bus_time(self, now: float) -> float:
        """Bus time with no BIS frame to tell it (Asena pump only): the last sample's
        time plus the wall clock since, times the rig's speed. In realtime this is
        close; in lockstep the rig does not wait for a controller on ticks without
        a sample, so bus time runs ahead of it and holds/fallbacks come late in
        bus time (no better estimate exists without frames)."""
        if self._bus_anchor is None:
            return (now - self._start_s) * self.speed
        t_s, wall = self._bus_anchor
        return t_s + (now - wall) * self.speed

    def _serial_command(self, t_s: float, rate_mg_min: float, now: float, estimated: bool = False) -> None:
        if self.pump.needs_reinitialise():     # port lost or remote refused: try first
            self._reinitialise(t_s, "port lost or remote control refused")
        was_lost = self.pump.port_lost
        record = self.pump.cycle(t_s, rate_mg_min, now)
        self._last_pump_t_s = t_s
        extra = {"estimated": True} if estimated else {}
        self.log.write("command", t_s, rate_mg_min=rate_mg_min, **extra, **record)
        if record.get("ok"):
            self.counters["commands"] += 1
            self._last_rate = rate_mg_min
        else:
            self.counters["command_failures"] += 1
            if record.get("port_lost") and not was_lost:   # once per loss, not per cycle
                self.log.write("port_lost", t_s, device="pump", error=record.get("error"))

    # -- shared steps ------------------------------------------------------------------------
    def _timed(self, samples: list[BisSample], arrival_t_s: float | None) -> list[tuple]:
        """Each sample with its monotonic time, whether its source's clock went back, and
        the bus time it is checked at (known before the work: a cycle can begin early)."""
        timed = []
        for sample in samples:
            sample_t_s, went_back = self.clock.map(sample.t_s)
            # the supervisor's time never goes back behind an estimated decision
            t_s = arrival_t_s if arrival_t_s is not None else max(sample_t_s, self._estimated_t_s or sample_t_s)
            timed.append((sample, sample_t_s, went_back, t_s))
        return timed

    def _feed(self, timed: list[tuple], arrival_t_s: float | None) -> tuple[float | None, float]:
        """Check every sample (from _timed), feed the valid ones; (the newest output or None, bus time)."""
        proposed = None
        t_s = arrival_t_s
        for sample, sample_t_s, went_back, t_s in timed:
            if went_back:
                self.log.write("bis_clock_reset", arrival_t_s if arrival_t_s is not None else sample_t_s,
                               sample_t_s=sample.t_s, continued_at_s=sample_t_s)
            check = self.supervisor.check_sample(sample, t_s)
            self.counters["samples"] += 1
            self.log.write("sample", t_s, sample_t_s=sample_t_s, sample=sample, fed=check.fed,
                           reasons=check.reasons)
            if not check.fed:
                continue
            self.counters["fed"] += 1
            try:
                proposed = self.algorithm.update(sample.bis, sample_t_s)
            except Exception as error:   # a broken algorithm must not stop the supervisor
                proposed = math.nan
                self.log.write("error", t_s, device="algorithm", error=repr(error))
            self.log.write("algorithm", t_s, rate_mg_min=proposed, sample_t_s=sample_t_s)
        if t_s is None:
            t_s = self.clock.last_s if self.clock.last_s is not None else 0.0
        return proposed, t_s

    def _log_decision(self, decision: Decision, estimated: bool = False) -> None:
        extra = {"estimated": True} if estimated else {}
        fields = decision.record()
        t_s = fields.pop("t_s")
        fields["decision"] = fields.pop("kind")      # the record's own kind is "decision"
        self.t_s = t_s
        self.log.write("decision", t_s, **fields, **extra)
        for change in decision.changes:
            self.log.write("event", t_s, event=change, decision=decision.kind, rate_mg_min=decision.rate_mg_min)

    def _follow_up(self, t_s: float, decision: Decision) -> None:
        if decision.acknowledge:
            try:
                reply = self.pump.acknowledge()
                self.log.write("acknowledge", t_s, alarms=decision.alarms, reply=reply)
            except Exception as error:   # the driver's failure is logged, the loop goes on
                self.log.write("acknowledge", t_s, alarms=decision.alarms, ok=False, error=repr(error))
        if decision.reinitialise and self.pump.reinitialise_when_silent:
            self._reinitialise(t_s, "pump silent")
        elif self.pump.needs_reinitialise():
            self._reinitialise(t_s, "pump rebooted or port lost")

    def _reinitialise(self, t_s: float, why: str) -> None:
        """Reopen / re-initialise the pump through its driver, at most every reopen_every_s."""
        now = self._mono()
        if now < self._reinit_next_try_s:
            return
        self._reinit_next_try_s = now + self.settings.reopen_every_s
        try:
            info = self.pump.reinitialise()
        except Exception as error:   # the driver's failure: retried at the next opportunity
            self.log.write("reinitialise", t_s, reason=why, ok=False, error=repr(error))
            return
        self.counters["reinitialisations"] += 1
        self.log.write("reinitialise", t_s, reason=why, ok=True, info=info)

    def _read_bis(self, timeout_s: float) -> list[BisSample]:
        now = self._mono()
        if self._bis_lost:
            if now >= self._bis_next_try_s:
                self._bis_next_try_s = now + self.settings.reopen_every_s
                try:
                    self.bis.reopen(wait_s=REOPEN_ATTEMPT_WAIT_S)
                except BIS_ERRORS as error:
                    self._bis_failures += 1
                    if self._bis_failures in (1, 10) or self._bis_failures % 100 == 0:
                        self.log.write("reconnect", self._current_t_s(), device="bis", ok=False,
                                       attempts=self._bis_failures, error=repr(error))
                else:
                    self._bis_lost = False
                    self.counters["reconnects"] += 1
                    self.log.write("reconnect", self._current_t_s(), device="bis", ok=True,
                                   attempts=self._bis_failures + 1)
            if self._bis_lost:
                if timeout_s > 0:
                    self._sleep(timeout_s)
                return []
        try:
            return list(self.bis.read_samples(timeout_s))
        except BIS_ERRORS as error:
            self._bis_lost = True
            self._bis_failures = 0
            self._bis_next_try_s = now + self.settings.reopen_every_s
            self.counters["bis_port_lost"] += 1
            self.log.write("port_lost", self._current_t_s(), device="bis", error=repr(error))
            return []

    def _check_rig(self) -> None:
        now = self._mono()
        if now < self._next_rig_check_s:
            return
        self._next_rig_check_s = now + self.settings.check_rig_every_s
        if self.endpoints_path is not None and not os.path.exists(self.endpoints_path):
            self.stop("rig gone: endpoints file removed")
            return
        limit = self.settings.rig_gone_after_s
        if self.pump_kind == "can":
            if now - self._last_sync_s > limit:
                self.stop(f"rig gone: no SYNC for {now - self._last_sync_s:.1f} s (limit {limit:g} s)")
        else:
            heard = self.pump.last_heard_wall_s or self._start_s
            quiet = now - max(self._last_sample_s, heard)
            if quiet > limit:
                self.stop(f"rig gone: no BIS sample and no pump reply for {quiet:.1f} s (limit {limit:g} s)")
