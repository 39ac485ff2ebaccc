"""The controller's driver for a syringe pump speaking Alaris Asena GH serial
(protocol/spec/asena.md), as a host talks to a real pump: request/reply,
one command at a time, each waiting for its reply.

    pump = AsenaPumpClient("/tmp/hil-rig/pump")
    info = pump.connect()              # serial, key, remote control, limits, concentration
    result = pump.cycle(20.0)          # mg/min -> INF_RATE^120.00^ml/h at 10 mg/ml
    pump.cycle(0.0)                    # INF_STOP (the wire refuses 0 ml/h)
    pump.close()

One control cycle (`cycle(rate_mg_min, t_s)`) is: the keep-alive
`REMOTE_CTRL^ENABLED^<key>` when it is due (first, so a lossy line still feeds
the pump's watchdog), the status `INF`, `INF_START` if the rate
is > 0 and the pump is not infusing, and last the terminal command
`INF_RATE^x.xx^ml/h` (rate > 0) or `INF_STOP` (rate == 0). The terminal command
is always the last frame of the cycle: the rig closes its lockstep window on it.
`begin_cycle(t_s)` sends the cycle's first command (the keep-alive when due,
else INF) ahead, as soon as the caller knows a cycle is coming (a BIS sample
arrived), and returns at once: the pump answers while the caller works out the
rate, and `cycle()` reads that reply. The wire carries the same frames in the
same order either way, one command at a time; any other command in between
makes cycle() send its own.

Time is the clock's (protocol/clock.py; a WallClock unless one is given): the
reply timeout and the keep-alive are deadlines on it, and the port is watched
by it (channel "pump"), so a lockstep run sends the same frames every time.

The keep-alive is due (protocol/spec/asena.md, "Keep-alive rule") when no
REMOTE_CTRL^ENABLED has been answered for 1 s of the clock, as infupy sends it,
or for a quarter of the pump's watchdog if that is shorter (`keepalive_period_s`,
COMMS_RESPONSE_MAX read at connect); `next_keepalive_s` says when. A cycle
sends it first when due; between cycles the caller keeps its own timer on
`next_keepalive_s` and calls `keep_alive()` (the pump's watchdog does not care
whether BIS samples come).

Units: mg/min in, ml/h on the wire, converted with the concentration given to
the constructor (`concentration_mg_ml`, as a host of a real GH must: the
pump cannot tell it), or else read from the pump (`INF_CONC`, a project
extension: a pump that does not know it fails connect(), saying so). Only
the commands a real GH answers are needed (shared/PROTOCOLS.md); with a
concentration given, no extension is sent. `syringe_ml`, if given, must be
the size the pump reports (SYRINGE_STATUS). A rate that converts
to less than the pump's minimum (0.1 ml/h, i.e. 0.0167 mg/min at 10 mg/ml) is
commanded as a stop; nothing is clamped up or down, so a rate above the
syringe's limit comes back as the pump's OUT_OF_RANGE error.

Failures:
- a command with no reply within `reply_timeout_s` (of the clock, default
  0.5 s as the drivers allow; `retries` re-sends, default 0) raises
  `PumpTimeout`: a silent pump is detected within
  (retries + 1) * reply_timeout_s of the command being sent;
- a port that fails (the pty vanished: the rig or the pump restarted) raises
  `PumpPortLost`; `reopen()` waits for the port to come back (the path may now
  lead to a new pts) and runs connect() again;
- the pump's refusals come back as `ErrorReply` in the results (cycle) or as
  `PumpProtocolError` (queries, connect), never silently.
Never imports emulators/.
"""
from __future__ import annotations

from dataclasses import dataclass

import serial

from controller import serial_port
from controller.pump_units import PumpRateUnits
from protocol import asena as a
from protocol.asena import ErrorCode
from protocol.clock import WallClock
from protocol.links import ASENA_BAUD, LinkError, open_serial

READ_SLICE_S = 0.02     # pyserial's read timeout on the port (reads never wait: the clock does)
WRITE_WAIT_S = 1.0      # wall: how long a write may wait for room in the port (an I/O guard)
RETRY_EVERY_S = 0.05    # reopen(): one attempt this often (of the clock)
KEEPALIVE_PERIOD_S = 1.0    # keep-alive every 1 s of bus time (as infupy) ...
KEEPALIVE_FRACTION = 0.25   # ... or every quarter of the pump's watchdog, if that is shorter


class PumpCommError(Exception):
    """Base of the client's failures."""


class PumpTimeout(PumpCommError):
    def __init__(self, command: str, timeout_s: float, attempts: int):
        super().__init__(f"Asena pump: no reply to {command} within {timeout_s:g} s "
                         f"({attempts} attempt{'s' if attempts > 1 else ''})")
        self.command = command
        self.timeout_s = timeout_s


class PumpPortLost(PumpCommError):
    def __init__(self, port: str, reason: str):
        super().__init__(f"Asena pump port {port}: {reason}")
        self.port = port


class PumpProtocolError(PumpCommError):
    """The pump answered, but not what the operation needs (an error reply, an unreadable one)."""

    def __init__(self, command: str, reply):
        super().__init__(f"Asena pump answered {command} with {reply}")
        self.command = command
        self.reply = reply


@dataclass(frozen=True)
class PumpInfo(PumpRateUnits):
    """What connect() learned."""

    serial: str
    key: str
    protocol_version: str
    response_max_ms: int            # the pump's keep-alive watchdog
    rate_max_ml_h: float            # the syringe's limit
    syringe: a.SyringeStatusReply
    concentration_mg_ml: float
    concentration_source: str       # "pump" (INF_CONC) or "configured"
    rate_min_ml_h: float = a.RATE_MIN_ML_H


@dataclass(frozen=True)
class CycleResult:
    """What the pump answered to one cycle."""

    rate_cmd_mg_min: float          # what the caller asked for
    command: str                    # the terminal command sent: INF_RATE or INF_STOP
    rate_ml_h: float | None         # what the pump took (0.0 after INF_STOP); None if refused
    rate_mg_min: float | None
    started: bool                   # INF_START was sent (and accepted) in this cycle
    status: a.StatusReply | None    # INF before the terminal command (None if unreadable)
    errors: tuple = ()              # every ErrorReply / UnparsedReply of the cycle, in order
    kept_alive: bool = True         # REMOTE_CTRL^ENABLED was sent in this cycle (it was due)

    @property
    def ok(self) -> bool:
        return self.rate_ml_h is not None

    @property
    def error(self):
        """The refusal of the terminal command, else the first refusal of the cycle, else None."""
        return self.errors[-1] if self.errors else None


class AsenaPumpClient:
    def __init__(self, port: str, baudrate: int = ASENA_BAUD,
                 reply_timeout_s: float = a.REPLY_TIMEOUT_S, retries: int = 0,
                 concentration_mg_ml: float | None = None, syringe_ml: float | None = None, clock=None):
        if not (isinstance(reply_timeout_s, (int, float)) and reply_timeout_s > 0):
            raise ValueError(f"AsenaPumpClient reply_timeout_s must be > 0 s, got {reply_timeout_s!r}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"AsenaPumpClient retries must be an integer >= 0, got {retries!r}")
        if concentration_mg_ml is not None and not (
                isinstance(concentration_mg_ml, (int, float)) and concentration_mg_ml > 0):
            raise ValueError(f"AsenaPumpClient concentration_mg_ml must be > 0 or None, "
                             f"got {concentration_mg_ml!r}")
        self.port = port
        self.baudrate = baudrate
        self.reply_timeout_s = float(reply_timeout_s)
        self.retries = retries
        if syringe_ml is not None and not (isinstance(syringe_ml, (int, float)) and syringe_ml > 0):
            raise ValueError(f"AsenaPumpClient syringe_ml must be > 0 or None, got {syringe_ml!r}")
        self.configured_concentration_mg_ml = concentration_mg_ml
        self.configured_syringe_ml = syringe_ml
        self.info: PumpInfo | None = None
        self.last_status: a.StatusReply | None = None
        self.stale_replies = 0          # replies that came too late or unasked, discarded
        self.timeouts = 0
        self.keepalive_t_s: float | None = None   # clock time of the last keep-alive answered
        self.connected_t_s = 0.0                  # clock time of the last connect()
        self.clock = clock if clock is not None else WallClock()
        self._counts = self.clock.channel("pump")
        self._frames: list = []         # decoded by the clock's drain, not yet taken
        self._ser = None
        self._port = None               # controller.serial_port: FdPort or PyserialPort over self._ser
        self._decoder = a.AsenaDecoder()
        self._early = None              # (command, reply deadline): begin_cycle() sent it

    # -- port ---------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        if self._ser is None:
            try:
                self._ser = open_serial(self.port, self.baudrate, timeout_s=READ_SLICE_S)
            except LinkError as error:
                raise PumpPortLost(self.port, str(error)) from error
            self._port = serial_port.wrap(self._ser, self._counts)
            self._decoder = a.AsenaDecoder()
            self._frames = []
            self.clock.watch(self._counts, serial_port.fileno(self._ser), self._drain)

    def _drop_port(self) -> None:
        if self._ser is not None:
            self.clock.unwatch(self._counts)
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
            self._ser = self._port = None
        self._early = None

    def close(self, release: bool = True) -> None:
        """Hand remote control back (REMOTE_CTRL^DISABLED, best effort), close the port."""
        if self._ser is not None and release and self.info is not None:
            try:
                self._transact(a.RemoteCtrl(False))
            except PumpCommError:
                pass
        self._drop_port()

    def reopen(self, wait_s: float = 5.0) -> PumpInfo:
        """The port vanished (device restart): wait up to wait_s for it, then connect() again."""
        self._drop_port()
        deadline = self.clock.now() + wait_s
        while True:
            try:
                return self.connect()
            except (PumpPortLost, PumpTimeout):
                self._drop_port()
                now = self.clock.now()
                if now >= deadline:
                    raise
                self.clock.wait(min(now + RETRY_EVERY_S, deadline))

    def reinitialise(self, wait_s: float = 5.0) -> PumpInfo:
        """The supervisor's "re-initialise the pump" (same name as the CAN client's)."""
        return self.reopen(wait_s)

    # -- start-up -------------------------------------------------------------------------------
    def connect(self) -> PumpInfo:
        """Open the port, learn the serial number and key, what the pump is doing
        (`status_at_connect`, `alarm_at_connect`: INF and ALARM, None if unanswered), take
        remote control, read the protocol version, watchdog, rate limit, syringe and
        concentration."""
        self.open()
        serial_no = self._expect(a.InstSerialNoQuery(), a.SerialNoReply).serial
        key = a.remote_key(serial_no)
        # What the pump is doing before remote control is taken (taking it acknowledges a
        # host-loss alarm): a restarted controller starts from it
        status = self._transact(a.StatusQuery())
        self.status_at_connect = status if isinstance(status, a.StatusReply) else None
        self.alarm_at_connect = None
        if self.status_at_connect is not None and self.status_at_connect.alarm_active:
            alarm = self._transact(a.AlarmQuery())
            self.alarm_at_connect = alarm if isinstance(alarm, a.AlarmReply) else None
        self._expect(a.RemoteCtrl(True, key), a.RemoteCtrlReply)
        version = self._expect(a.CommsProtocolQuery(), a.CommsProtocolReply).version
        response_max = self._expect(a.CommsResponseMaxQuery(), a.CommsResponseMaxReply).response_max_ms
        rate_max = self._expect(a.RateMaxSyringeQuery(), a.RateMaxSyringeReply).rate_max_ml_h
        syringe = self._expect(a.SyringeStatusQuery(), a.SyringeStatusReply)
        if self.configured_syringe_ml is not None and syringe.size_ml != self.configured_syringe_ml:
            raise PumpProtocolError("SYRINGE_STATUS", f"the pump holds a {syringe.size_ml} ml syringe "
                                    f"({syringe.brand.strip()}), not the {self.configured_syringe_ml:g} ml "
                                    "configured: check the syringe")
        if self.configured_concentration_mg_ml is not None:
            # given by the user, as a real GH cannot tell it: INF_CONC (a project extension)
            # is not sent at all, so a pump that ignores unknown commands costs nothing
            concentration, source = float(self.configured_concentration_mg_ml), "configured"
        else:
            reply = self._transact(a.ConcentrationQuery())
            if not isinstance(reply, a.ConcentrationReply):
                raise PumpProtocolError(
                    "INF_CONC", f"{reply} (the pump cannot tell its concentration, as a real Asena GH "
                                f"cannot: give it, hil controller --concentration MG_ML)")
            concentration, source = reply.concentration_mg_ml, "pump"
        self.info = PumpInfo(serial_no, key, version, response_max, rate_max, syringe,
                             concentration, source)
        self.last_status = None
        self.keepalive_t_s = None       # due at the next cycle (as it always was) ...
        self.connected_t_s = self.clock.now()   # ... and connect's REMOTE_CTRL fed the watchdog now
        return self.info

    # -- conversions ------------------------------------------------------------------------------
    @property
    def concentration_mg_ml(self) -> float:
        return self._info().concentration_mg_ml

    def mg_min_to_ml_h(self, rate_mg_min: float) -> float:
        return self._info().mg_min_to_ml_h(rate_mg_min)

    def ml_h_to_mg_min(self, rate_ml_h: float) -> float:
        return self._info().ml_h_to_mg_min(rate_ml_h)

    # -- the control cycle --------------------------------------------------------------------------
    @property
    def keepalive_period_s(self) -> float:
        """Longest bus time between keep-alives: 1 s, or a quarter of the pump's watchdog.
        (2.5 s in the rig saved a round trip in two cycles of three, but a lossy line then
        starved the watchdog: the fault study's serial-loss sessions lost remote control.)"""
        return min(KEEPALIVE_PERIOD_S, self._info().response_max_ms / 1000.0 * KEEPALIVE_FRACTION)

    def keep_alive_due(self, t_s: float | None = None) -> bool:
        """Is a REMOTE_CTRL^ENABLED due at clock time t_s (default now)?"""
        last = self.keepalive_t_s
        if t_s is None:
            t_s = self.clock.now()
        if last is None or t_s < last:
            return True
        return t_s - last >= self.keepalive_period_s

    @property
    def next_keepalive_s(self) -> float:
        """When the next keep-alive is due, on the clock (now, if it is due already)."""
        if self.info is None:
            return self.clock.now()
        last = self.keepalive_t_s if self.keepalive_t_s is not None else self.connected_t_s
        return last + self.keepalive_period_s

    def begin_cycle(self, t_s: float | None = None) -> bool:
        """Send the first command of the cycle at bus time t_s now (the keep-alive if
        due, else INF) without waiting: cycle(rate, t_s) reads its reply. False if
        nothing was sent (not connected, one already on its way, or the port failed:
        cycle() then meets the failure)."""
        if self._port is None or self.info is None or self._early is not None:
            return False
        command = a.RemoteCtrl(True, self.info.key) if self.keep_alive_due(t_s) else a.StatusQuery()
        deadline = self.clock.now() + self.reply_timeout_s
        try:
            self._discard_stale()
            if not self._port.write(a.encode_command(command), WRITE_WAIT_S):
                return False
        except (serial.SerialException, OSError):
            return False
        self._early = (command, deadline)
        return True

    def cycle(self, rate_mg_min: float, t_s: float | None = None) -> CycleResult:
        """Keep-alive if due at bus time t_s, status (INF), INF_START if needed, then
        INF_RATE or INF_STOP (last). The first may have gone out in begin_cycle()."""
        if not (isinstance(rate_mg_min, (int, float)) and rate_mg_min >= 0
                and rate_mg_min < float("inf")):
            raise ValueError(f"rate_mg_min must be a finite number >= 0, got {rate_mg_min!r}")
        self._info()                        # connect() first
        errors = []
        kept_alive = self.keep_alive_due(t_s)
        if kept_alive:
            # First on the wire: the pump is fed on receipt, even when a later exchange of
            # the cycle fails (on a lossy line INF's long reply rarely comes back whole).
            keep = self.keep_alive(t_s)
            if not isinstance(keep, a.RemoteCtrlReply):
                errors.append(keep)
        status = self._transact(a.StatusQuery())
        if isinstance(status, a.StatusReply):
            self.last_status = status
        else:
            errors.append(status)
            status = None
        rate_ml_h = self.mg_min_to_ml_h(rate_mg_min)
        # What the wire would carry (2 dp, half-up); below the minimum it is a stop.
        wire_ml_h = a.parse_decimal(a.format_decimal(rate_ml_h, a.RATE_DECIMALS), a.RATE_DECIMALS)
        started = False
        if wire_ml_h >= a.RATE_MIN_ML_H:
            if status is None or not status.running:
                reply = self._transact(a.InfStart())
                started = isinstance(reply, a.InfStartReply)
                if not started:
                    errors.append(reply)
            reply = self._transact(a.RateSet(rate_ml_h))
            command = "INF_RATE"
            taken = reply.rate_ml_h if isinstance(reply, a.RateReply) else None
        else:
            reply = self._transact(a.InfStop())
            command = "INF_STOP"
            taken = 0.0 if isinstance(reply, a.InfStopReply) else None
        if taken is None:
            errors.append(reply)
        if any(getattr(e, "code", None) == ErrorCode.NOT_REMOTE for e in errors):
            self.keepalive_t_s = None       # remote control was lost: take it again next cycle
        return CycleResult(rate_mg_min, command, taken,
                           None if taken is None else self.ml_h_to_mg_min(taken),
                           started, status, tuple(errors), kept_alive)

    def keep_alive(self, t_s: float | None = None):
        """REMOTE_CTRL^ENABLED^key alone (at bus time t_s, if known): RemoteCtrlReply,
        or the ErrorReply (then the next cycle sends it again)."""
        if t_s is None:
            t_s = self.clock.now()
        reply = self._transact(a.RemoteCtrl(True, self._info().key))
        self.keepalive_t_s = t_s if isinstance(reply, a.RemoteCtrlReply) else None
        return reply

    # -- queries and single operations ---------------------------------------------------------------
    def status(self) -> a.StatusReply:
        self.last_status = self._expect(a.StatusQuery(), a.StatusReply)
        return self.last_status

    def rate_ml_h(self) -> float:
        """The programmed rate (INF_RATE query)."""
        return self._expect(a.RateQuery(), a.RateReply).rate_ml_h

    def volume_infused_ml(self) -> float:
        return self._expect(a.VolumeInfusedQuery(), a.VolumeInfusedReply).volume_infused_ml

    def alarm(self) -> a.AlarmReply:
        return self._expect(a.AlarmQuery(), a.AlarmReply)

    def acknowledge_alarms(self) -> a.AlarmReply:
        """Acknowledge the host-loss alarm (AL_COMTO) as a real GH takes it: remote control
        taken again (REMOTE_CTRL^ENABLED^key; the pump's other alarms are for the person at
        the pump), then ALARM: what is still latched. ALARM_ACK, a project extension, is
        sent only to a pump that answered the extensions (its concentration)."""
        info = self._info()
        if info.concentration_source == "pump":
            self._expect(a.AlarmAck(), a.AlarmAckReply)
        else:
            self.keep_alive()
        return self.alarm()

    def stop(self) -> None:
        self._expect(a.InfStop(), a.InfStopReply)

    def clear_volume_infused(self) -> None:
        self._expect(a.VolumeInfusedClear(), a.VolumeInfusedClearReply)

    # -- request/reply -------------------------------------------------------------------------------
    def _info(self) -> PumpInfo:
        if self.info is None:
            raise PumpCommError("Asena pump: connect() first")
        return self.info

    def _expect(self, command, reply_type):
        reply = self._transact(command)
        if not isinstance(reply, reply_type):
            raise PumpProtocolError(command.NAME, reply)
        return reply

    def transact(self, command):
        """Send one command, return its reply (typed, ErrorReply or UnparsedReply)."""
        return self._transact(command)

    def _transact(self, command):
        if self._port is None:
            raise PumpPortLost(self.port, "not open (connect() or reopen())")
        frame = a.encode_command(command)
        early, self._early = self._early, None     # another command first: its reply is stale
        for attempt in range(self.retries + 1):
            try:
                if attempt == 0 and early is not None and early[0] == command:
                    deadline, sent = early[1], True  # begin_cycle() sent it
                else:
                    deadline = self.clock.now() + self.reply_timeout_s
                    self._discard_stale()
                    sent = self._port.write(frame, WRITE_WAIT_S)
                reply = self._await_reply(command.NAME, deadline) if sent else None
            except (serial.SerialException, OSError) as error:
                self._lost(error)
            if reply is not None:
                if isinstance(reply, a.ErrorReply) and reply.code == ErrorCode.NOT_REMOTE:
                    self.keepalive_t_s = None      # remote control is gone: take it again first
                return reply
        self.timeouts += 1
        raise PumpTimeout(command.NAME, self.reply_timeout_s, self.retries + 1)

    def _drain(self) -> bool:
        """The clock's drain for this port: what is there, decoded into frames; whether
        any byte came. A failing port is left for the next exchange to report."""
        if self._port is None:
            return False
        try:
            data = self._port.read()
        except (serial.SerialException, OSError):
            self._frames.append(None)        # the next exchange raises PumpPortLost
            self.clock.unwatch(self._counts)
            return True
        if data:
            self._frames.extend(self._decoder.feed(data))
        return bool(data)

    def _take_frames(self) -> list:
        self._drain()
        frames, self._frames = self._frames, []
        if None in frames:
            raise serial.SerialException("the pump's port failed (device disconnected?)")
        return frames

    def _discard_stale(self) -> None:
        # what came before our command is late or unasked: never its reply
        self.stale_replies += len(self._take_frames())

    def _await_reply(self, name: str, deadline: float):
        """The reply to `name`, waiting until `deadline` (clock time); None if none came."""
        while True:
            found = None
            for frame in self._take_frames():
                reply = a.parse_reply(frame)
                if found is None and _answers(reply, frame, name):
                    found = reply
                else:
                    self.stale_replies += 1   # the pump replies once; anything else is late or unasked
            if found is not None:
                return found
            if self.clock.now() >= deadline:
                return None
            self.clock.wait(deadline, reply_expected=True)

    def _lost(self, error) -> None:
        self._drop_port()
        raise PumpPortLost(self.port, f"{error} (device restarted? use reopen())") from error


def _answers(reply, frame: a.AsenaFrame, name: str) -> bool:
    """Is this the reply to command `name`? Replies echo the name; an error reply
    names it, or `?` when the pump could not read our frame."""
    if isinstance(reply, a.ErrorReply):
        return reply.command in (name, "?")
    return frame.command == name
