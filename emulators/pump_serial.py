"""The emulated syringe pump's Asena GH serial face (protocol/spec/asena.md).

The face sits on a pseudo-terminal (emulators/pty_port.py `PtyPort`) or an
existing serial device (emulators/serial_device.py `SerialDevicePort`), paced
at 38400 baud in realtime, and on the shared pump model (emulators/pump_model.py `SyringePump`). It follows the
rig's face interface (emulators/faces.py): `fds()`, `service(t_s)`,
`publish(t_s)`, `close()`; it never starts a thread and never sleeps.

What it does, in the spec's terms:
- answers every command at once with exactly one reply (or the error reply),
  and answers refused frames (bad CRC, malformed) as `error_reply_for` says;
  garbage bytes and bad frames are counted (`counters()`);
- remote control only after `REMOTE_CTRL^ENABLED^<remote_key(serial)>`; the
  first one arms the pump model's communication watchdog (simulation time)
  and tells the rig `link.host_took_control()`; every later one feeds it
  (`host_alive`). `REMOTE_CFG` does not feed it (spec);
- the watchdog: `watchdog_timeout_s` of simulation time, by default the pump
  model's `config.watchdog_timeout_s`, 4 s as a real GH (scenario key
  `pump.watchdog_ms`, `hil pump --watchdog-ms`); fed by the host's
  REMOTE_CTRL keep-alive only, as on the real pump. COMMS_RESPONSE_MAX
  reports the value in force (`4000^ms` by default), which a host reads at
  start-up to pace its keep-alive;
- when it expires the model raises COMMS_LOST (AL_COMTO) and stops (or keeps
  the rate, its `on_host_loss`); the face leaves remote control, so rate
  commands get NOT_REMOTE until the host takes remote control again, which
  acknowledges AL_COMTO (spec) unless an occlusion, empty or fault alarm
  that has ended is also waiting for acknowledgement: then ALARM_ACK (project
  extension; in the "gh" dialect the pump's keypad) acknowledges them all;
- `INF_RATE^x^ml/h` sets the model's rate on receipt, `INF_STOP` stops it (the
  wire refuses 0 ml/h, so that is how a host commands 0): after either, and
  before its reply is written, `link.command_received()` tells the rig (its
  tick log: when the cycle's command came), whether the pump accepted the
  command or refused it;
- `publish(t_s)` sends nothing (a real GH never speaks unprompted); it is
  where the face notices a watchdog expiry, new alarms and a power cycle;
- `dialect` (`protocol.asena.DIALECTS`): "hil", the default, answers the
  project extensions (INF_CONC, ALARM_ACK); "gh" answers as a real GH, which
  does not know them: UNKNOWN_COMMAND, whatever their fields, with or without
  remote control, and nothing changes. Every other frame gets the same bytes
  in both. Without ALARM_ACK an ended occlusion, empty or fault alarm is
  acknowledged at the pump, as on a real GH's keypad (the rig's nurse:
  emulators/faults.py, the syringe swap in emulators/rig.py).
Nothing is clamped: out-of-range values get OUT_OF_RANGE, and a refusal by
the model (PumpRefusal) is mapped to the matching error code.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from emulators.faces import NullLink
from emulators.pump_model import Alarm, PumpRefusal, RefusalCode, SyringePump
from protocol import asena as a
from protocol.asena import AsenaAlarm, ErrorCode, InfState

DEFAULT_SERIAL = "8002-51740"          # a real GH's serial number (key 3CC1)
DEFAULT_DRUG = "PROPOFOL 1%"           # INF field 6: the drug library entry's name
DEFAULT_SYRINGE_BRAND = "BD PLASTIPAK"  # as recorded from a real GH

# Model alarm -> Asena code, in the spec's priority order (highest first).
ALARM_CODES = (
    (Alarm.EMPTY, AsenaAlarm.EMPTY),
    (Alarm.OCCLUSION, AsenaAlarm.OCCLUSION),
    (Alarm.FAULT, AsenaAlarm.FAULT),
    (Alarm.COMMS_LOST, AsenaAlarm.COMMS_LOST),
    (Alarm.NEAR_EMPTY, AsenaAlarm.NEAR_EMPTY),
)
# Alarms that retaking remote control must not acknowledge in passing.
_NEEDS_DELIBERATE_ACK = frozenset({Alarm.OCCLUSION, Alarm.EMPTY, Alarm.FAULT})

_REFUSAL_CODES = {
    RefusalCode.OUT_OF_RANGE: ErrorCode.OUT_OF_RANGE,
    RefusalCode.INVALID_VALUE: ErrorCode.BAD_ARGUMENT,
    RefusalCode.ALARM_ACTIVE: ErrorCode.ALARM_ACTIVE,
    RefusalCode.SYRINGE_EMPTY: ErrorCode.ALARM_ACTIVE,   # end of infusion
    RefusalCode.POWERED_OFF: ErrorCode.ALARM_ACTIVE,     # not reached: a pump off is silent
}
# Commands that end a controller's cycle (the rig's lockstep window).
_TERMINAL = ("INF_RATE", "INF_STOP")


@dataclass
class FaceCounters:
    frames: int = 0                    # valid frames received
    replies: int = 0                   # replies written (errors included)
    errors: dict = field(default_factory=dict)   # ErrorCode value -> error replies sent
    ignored_powered_off: int = 0       # bytes dropped while the pump was off


class AsenaPumpFace:
    def __init__(self, port, pump: SyringePump, link=None, serial_number: str = DEFAULT_SERIAL,
                 watchdog_timeout_s: float | None = None, drug_name: str = DEFAULT_DRUG,
                 syringe_brand: str = DEFAULT_SYRINGE_BRAND, dialect: str = a.DEFAULT_DIALECT):
        if dialect not in a.DIALECTS:
            raise ValueError(f"AsenaPumpFace dialect must be one of {', '.join(a.DIALECTS)}, got {dialect!r}")
        if watchdog_timeout_s is None:   # the pump's setting, so the rig configures it through PumpConfig
            watchdog_timeout_s = pump.config.watchdog_timeout_s
        if not (isinstance(watchdog_timeout_s, (int, float)) and not isinstance(watchdog_timeout_s, bool)
                and 0 < watchdog_timeout_s < 1e6):
            raise ValueError(f"AsenaPumpFace watchdog_timeout_s must be a number of seconds > 0 and < 1e6, "
                             f"got {watchdog_timeout_s!r}")
        if not serial_number:
            raise ValueError("AsenaPumpFace serial_number must be a non-empty text")
        a.encode_frame(["INST_SERIALNO", serial_number, drug_name, syringe_brand])  # raises if unsendable
        self.port = port
        self.pump = pump
        self.link = link if link is not None else NullLink()
        self.serial_number = serial_number
        self.key = a.remote_key(serial_number)
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        self.drug_name = drug_name
        self.syringe_brand = syringe_brand
        self.dialect = dialect
        self.decoder = a.AsenaDecoder(report_errors=True)
        self.counters_ = FaceCounters()
        self.remote = False                # remote control enabled
        self.remote_cfg = False
        self.log_id = 1                    # INF field 13: latest event-log entry
        self._started = False              # INF_START since power-up (SET vs HLD)
        self._was_powered = pump.powered
        self._alarms_seen = frozenset(pump.alarms)
        self._closed = False

    # -- the rig's face interface ------------------------------------------------------
    def fds(self) -> list[int]:
        return [self.port.fileno()]

    def service(self, t_s: float) -> None:
        """Read everything available, answer every frame."""
        data = self.port.read()
        if not self._check_power():
            self.counters_.ignored_powered_off += len(data or b"")
            return
        self._check_host_loss()
        if not data:
            return
        for item in self.decoder.feed(data):
            if isinstance(item, a.AsenaError):
                reply = a.error_reply_for(item)
                if reply is not None:
                    self._send(reply)
                continue
            self.counters_.frames += 1
            reply = self._answer(item, t_s)
            if item.command in _TERMINAL and (item.command == "INF_STOP" or item.args):
                # applied: this closes the rig's window (signalled before the reply goes
                # out, so a host that has the reply knows the rig has the command)
                self.link.command_received()
            self._send(reply)

    def publish(self, t_s: float) -> None:
        """Tick boundary: a real GH sends nothing unprompted; keep the state in step."""
        if self._check_power():
            self._check_host_loss()
            self._note_alarms()
        self.port.service()       # let the port push what a slow reader has not taken yet
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.port.close()

    # -- counters ------------------------------------------------------------------------
    def counters(self) -> dict:
        """Garbage and bad frames (the decoder's), frames and replies (the face's)."""
        s = self.decoder.stats
        return {"frames": self.counters_.frames, "replies": self.counters_.replies,
                "garbage_bytes": s.skipped_bytes, "bad_frames": s.rejected,
                "aborted_frames": self.decoder.aborted, "errors": dict(self.counters_.errors),
                "ignored_powered_off": self.counters_.ignored_powered_off}

    # -- state kept in step with the model -------------------------------------------------
    def _check_power(self) -> bool:
        powered = self.pump.powered
        if powered and not self._was_powered:      # a fresh boot: the host starts over
            self.remote = self.remote_cfg = False
            self._started = False
            self.decoder = a.AsenaDecoder(report_errors=True)
            self.link.event("asena_power_on")
        self._was_powered = powered
        return powered

    def _check_host_loss(self) -> None:
        # The model counts the watchdog in simulation time and raises COMMS_LOST
        # at the exact instant; the face then leaves remote control. The model
        # latches every cause at its tick, so the cheap latched set goes first
        # (this runs for every frame; active_alarms works out every cause).
        pump = self.pump
        if self.remote and Alarm.COMMS_LOST in pump.alarms and Alarm.COMMS_LOST in pump.active_alarms:
            self.remote = self.remote_cfg = False
            self.pump.disarm_watchdog()
            self.log_id += 1
            self.link.event("asena_remote_lost", timeout_s=self.watchdog_timeout_s,
                            running=self.pump.running)

    def _note_alarms(self) -> None:
        alarms = frozenset(self.pump.alarms)
        if alarms - self._alarms_seen:
            self.log_id += 1
        self._alarms_seen = alarms
        if self.pump.running:
            self._started = True          # started by the other face counts too

    # -- answers ---------------------------------------------------------------------------
    def _send(self, reply: a.AsenaReply) -> None:
        if isinstance(reply, a.ErrorReply):
            code = getattr(reply.code, "value", reply.code)
            self.counters_.errors[code] = self.counters_.errors.get(code, 0) + 1
            # the text is free; make sure it can always go out (wire input never raises)
            reply = a.ErrorReply(reply.command, reply.code, _wire_text(reply.text))
        self.counters_.replies += 1
        self.port.write(a.encode_reply(reply))

    def _answer(self, frame: a.AsenaFrame, t_s: float) -> a.AsenaReply:
        command = a.parse_command(frame, self.pump.rate_limit_ml_h, self.dialect)
        if isinstance(command, a.ErrorReply):
            return command
        if command.NEEDS_REMOTE and not self.remote:
            return a.error_reply(command.NAME, ErrorCode.NOT_REMOTE)
        handler = self._HANDLERS[type(command)]
        try:
            return handler(self, command, t_s)
        except PumpRefusal as refusal:
            return a.error_reply(command.NAME, _REFUSAL_CODES[refusal.code], _wire_text(refusal.message))

    def _serial(self, _cmd, _t_s):
        return a.SerialNoReply(self.serial_number)

    def _protocol(self, _cmd, _t_s):
        return a.CommsProtocolReply()

    def _response_max(self, _cmd, _t_s):
        return a.CommsResponseMaxReply(round(self.watchdog_timeout_s * 1000))

    def _remote_ctrl(self, cmd: a.RemoteCtrl, t_s):
        if not cmd.enabled:
            if self.remote:
                self.remote = False
                self.pump.disarm_watchdog()   # a proper hand-back: no alarm
                self.link.event("asena_remote_released")
            return a.RemoteCtrlReply(False)
        if cmd.key != self.key:
            return a.error_reply(cmd.NAME, ErrorCode.BAD_KEY)
        if self.remote:
            self.pump.host_alive(t_s)
        else:
            self.remote = True
            self.pump.arm_watchdog(self.watchdog_timeout_s, t_s)
            self._acknowledge_host_loss()
            self.link.host_took_control()
            self.link.event("asena_remote_enabled", watchdog_s=self.watchdog_timeout_s)
        return a.RemoteCtrlReply(True)

    def _acknowledge_host_loss(self) -> None:
        """Retaking remote control acknowledges AL_COMTO (spec), but never an
        occlusion, empty or fault alarm in passing: those wait for ALARM_ACK
        (or, in the "gh" dialect, the keypad)."""
        latched = self.pump.alarms
        if Alarm.COMMS_LOST not in latched:
            return
        ended = latched - self.pump.active_alarms
        if not ended & _NEEDS_DELIBERATE_ACK:
            self.pump.acknowledge_alarms()

    def _remote_cfg(self, cmd: a.RemoteCfg, _t_s):
        if cmd.enabled and cmd.key != self.key:
            return a.error_reply(cmd.NAME, ErrorCode.BAD_KEY)
        self.remote_cfg = cmd.enabled
        return a.RemoteCfgReply(cmd.enabled)

    def _status(self, _cmd, _t_s):
        pump = self.pump
        if pump.running:
            state = InfState.RUNNING
        else:
            state = InfState.HOLD if self._started else InfState.SETUP
        rate_set = pump.rate_set_ml_h
        time_left = int(pump.remaining_ml * 3600 / rate_set) if rate_set > 0 else None
        return a.StatusReply(
            serial=self.serial_number, alarm_active=bool(self._alarm_set()), state=state,
            rate_ml_h=pump.rate_actual_ml_h, volume_infused_ml=pump.infused_ml,
            pressure_mmhg=pump.pressure_mmhg, time_remaining_s=time_left,
            log_id=self.log_id, drug=self.drug_name)

    def _rate_query(self, _cmd, _t_s):
        return a.RateReply(self.pump.rate_set_ml_h)

    def _rate_set(self, cmd: a.RateSet, _t_s):
        taken = self.pump.set_rate(cmd.rate_ml_h)
        self.log_id += 1
        return a.RateReply(taken)

    def _start(self, _cmd, _t_s):
        self.pump.start()
        self._started = True
        self.log_id += 1
        return a.InfStartReply()

    def _stop(self, _cmd, _t_s):
        if self.pump.running:
            self.log_id += 1
        self.pump.stop()
        return a.InfStopReply()

    def _vi(self, _cmd, _t_s):
        return a.VolumeInfusedReply(self.pump.infused_ml)

    def _vi_clear(self, _cmd, _t_s):
        self.pump.clear_volume_infused()
        return a.VolumeInfusedClearReply()

    def _syringe(self, _cmd, _t_s):
        return a.SyringeStatusReply(self.syringe_brand, self.pump.config.syringe_ml, a.SYRINGE_CONFIRMED)

    def _rate_max(self, _cmd, _t_s):
        return a.RateMaxSyringeReply(self.pump.rate_limit_ml_h)

    def _alarm_set(self) -> frozenset:
        return frozenset(self.pump.alarms) | frozenset(self.pump.active_alarms)

    def _alarm(self, _cmd, _t_s):
        present = self._alarm_set()
        for alarm, code in ALARM_CODES:
            if alarm in present:
                return a.AlarmReply.for_alarm(code)
        return a.AlarmReply()

    def _concentration(self, _cmd, _t_s):
        return a.ConcentrationReply(self.pump.config.concentration_mg_ml)

    def _alarm_ack(self, _cmd, _t_s):
        cleared = self.pump.acknowledge_alarms()
        if cleared:
            self.link.event("asena_alarms_acknowledged", alarms=sorted(x.name for x in cleared))
        return a.AlarmAckReply()

    _HANDLERS = {
        a.InstSerialNoQuery: _serial, a.CommsProtocolQuery: _protocol,
        a.CommsResponseMaxQuery: _response_max, a.RemoteCtrl: _remote_ctrl,
        a.RemoteCfg: _remote_cfg, a.StatusQuery: _status, a.RateQuery: _rate_query,
        a.RateSet: _rate_set, a.InfStart: _start, a.InfStop: _stop,
        a.VolumeInfusedQuery: _vi, a.VolumeInfusedClear: _vi_clear,
        a.SyringeStatusQuery: _syringe, a.RateMaxSyringeQuery: _rate_max, a.AlarmQuery: _alarm,
        a.ConcentrationQuery: _concentration, a.AlarmAck: _alarm_ack,
    }


def _wire_text(text: str, max_chars: int = 120) -> str:
    """A model's message as an error reply's text field: printable, no separators, short."""
    cleaned = "".join(ch if " " <= ch <= "~" and ch not in "!^|" else " " for ch in text)
    return cleaned[:max_chars]
