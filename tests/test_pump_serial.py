"""The Asena serial face of the emulated pump (emulators/pump_serial.py) on a
real pseudo-terminal, and the controller's Asena client
(controller/pump_serial_client.py) against it.

A small thread plays the rig: it services the face whenever input may be
there, and advances simulation time (publish, then pump.tick) only when a
test asks, so the watchdog and the delivered volume follow simulation time.
"""
from __future__ import annotations

import select
import threading
import time

import pytest

from controller.pump_serial_client import AsenaPumpClient, PumpPortLost, PumpProtocolError, PumpTimeout
from emulators.pump_model import Alarm, PumpConfig, SyringePump
from emulators.pump_serial import DEFAULT_SERIAL, AsenaPumpFace
from emulators.pty_port import PtyPort
from protocol import asena as a
from protocol.asena import AsenaAlarm, ErrorCode, InfState
from protocol.links import ASENA_BAUD, open_serial

KEY = "3CC1"                        # remote_key("8002-51740"), recorded from a real GH
assert a.remote_key(DEFAULT_SERIAL) == KEY


class RecordingLink:
    """A RigLink that also notes the pump's state and the face's frame count
    at each command_received (to check it comes after the command is applied
    and as the last frame of a cycle)."""

    def __init__(self):
        self.face = None
        self.in_control = False
        self.commands: list[tuple[float, bool, int]] = []   # (rate_set_ml_h, running, frames)
        self.events: list[str] = []

    def command_received(self):
        pump = self.face.pump
        self.commands.append((pump.rate_set_ml_h, pump.running, self.face.counters()["frames"]))

    def host_took_control(self):
        self.in_control = True

    def event(self, kind, **fields):
        self.events.append(kind)


class MiniRig:
    """The rig's role: services the face in a thread; ticks of 1 s on request."""

    def __init__(self, path, config: PumpConfig | None = None, **face_options):
        self.path = path
        self.pump = SyringePump(config or PumpConfig())
        self.t_s = 0.0
        self.paused = False
        self._face_options = face_options
        self._lock = threading.Lock()
        self._stop = False
        self.face = self.link = None
        self.new_face()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def new_face(self):
        """A (re)started device: a new pty behind the same symlink path."""
        with self._lock:
            if self.face is not None:
                self.face.close()
            self.link = RecordingLink()
            self.face = AsenaPumpFace(PtyPort(self.path), self.pump, link=self.link,
                                      **self._face_options)
            self.link.face = self.face

    def close_face(self):
        with self._lock:
            self.face.close()
            self.face = None

    def _loop(self):
        while not self._stop:
            face = self.face
            if face is None or self.paused:
                time.sleep(0.005)
                continue
            try:
                select.select(face.fds(), [], [], 0.01)
            except (OSError, ValueError):    # closed under us
                continue
            with self._lock:
                if self.face is face and not self.paused:
                    face.service(self.t_s)

    def advance(self, seconds: int):
        """Simulation time: publish, then deliver, tick after tick."""
        with self._lock:
            for _ in range(seconds):
                if self.face is not None:
                    self.face.publish(self.t_s)
                self.pump.tick(self.t_s, 1.0)
                self.t_s += 1.0
            if self.face is not None:
                self.face.publish(self.t_s)

    def stop(self):
        self._stop = True
        self._thread.join(2)
        if self.face is not None:
            self.face.close()


@pytest.fixture
def make_rig(tmp_path):
    rigs = []

    def make(config=None, **options):
        rig = MiniRig(tmp_path / f"pump{len(rigs)}", config, **options)
        rigs.append(rig)
        return rig
    yield make
    for rig in rigs:
        rig.stop()


# --- a raw pyserial host, frames written by hand -------------------------------------------
def frame(text: str) -> bytes:
    return b"!" + text.encode() + b"|" + a.crc_text(text).encode() + b"\r"


class RawHost:
    def __init__(self, path):
        self.ser = open_serial(str(path), ASENA_BAUD, timeout_s=1.0)
        self.decoder = a.AsenaDecoder()

    def send(self, data: bytes):
        self.ser.write(data)

    def reply(self):
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            frames = self.decoder.feed(self.ser.read(self.ser.in_waiting or 1))
            if frames:
                assert len(frames) == 1, frames
                return a.parse_reply(frames[0])
        raise AssertionError("no reply within 2 s")

    def ask(self, text: str):
        self.send(frame(text))
        return self.reply()

    def close(self):
        self.ser.close()


@pytest.fixture
def host_on():
    hosts = []

    def connect(rig):
        host = RawHost(rig.path)
        hosts.append(host)
        return host
    yield connect
    for host in hosts:
        host.close()


def assert_error(reply, code, command):
    assert isinstance(reply, a.ErrorReply), reply
    assert (reply.code, reply.command) == (code, command)


# --- (a) the face, by hand ------------------------------------------------------------------
def test_remote_control_needs_the_right_key_then_rate_is_set_and_delivered(make_rig, host_on):
    rig = make_rig()
    host = host_on(rig)
    assert host.ask("INST_SERIALNO") == a.SerialNoReply(DEFAULT_SERIAL)
    assert_error(host.ask("INF_RATE^12.5^ml/h"), ErrorCode.NOT_REMOTE, "INF_RATE")
    assert_error(host.ask("INF_START"), ErrorCode.NOT_REMOTE, "INF_START")
    assert_error(host.ask("REMOTE_CTRL^ENABLED^3CC2"), ErrorCode.BAD_KEY, "REMOTE_CTRL")
    assert not rig.link.in_control and not rig.pump.watchdog_armed
    assert_error(host.ask("INF_RATE^12.5^ml/h"), ErrorCode.NOT_REMOTE, "INF_RATE")
    assert rig.pump.rate_set_ml_h == 0

    assert host.ask(f"REMOTE_CTRL^ENABLED^{KEY}") == a.RemoteCtrlReply(True)
    assert rig.link.in_control and rig.pump.watchdog_armed
    status = host.ask("INF")
    assert status.state == InfState.SETUP and status.serial == DEFAULT_SERIAL
    assert host.ask("INF_RATE^12.5^ml/h") == a.RateReply(12.5)
    # the lockstep window closes only once the rate is in the model
    assert rig.link.commands[-1][0] == 12.5
    assert host.ask("INF_RATE") == a.RateReply(12.5)
    assert host.ask("INF_START") == a.InfStartReply()
    for _ in range(12):                                           # keep-alive every 3 s (< 4 s)
        rig.advance(3)
        assert host.ask(f"REMOTE_CTRL^ENABLED^{KEY}") == a.RemoteCtrlReply(True)
    assert host.ask("INF_VI") == a.VolumeInfusedReply(0.125)    # 12.5 ml/h for 36 s
    status = host.ask("INF")
    assert (status.state, status.rate_ml_h, status.volume_infused_ml) == (InfState.RUNNING, 12.5, 0.125)
    assert not status.alarm_active and status.drug
    assert host.ask("ALARM") == a.AlarmReply()
    assert host.ask("INF_STOP") == a.InfStopReply()
    assert rig.link.commands[-1][1] is False                    # stopped before the window closed
    assert host.ask("INF").state == InfState.HOLD
    assert host.ask("INF_VI_CLEAR") == a.VolumeInfusedClearReply()
    assert host.ask("INF_VI") == a.VolumeInfusedReply(0.0)


def test_start_up_queries(make_rig, host_on):
    rig = make_rig(PumpConfig(syringe_ml=20, concentration_mg_ml=20.0))
    host = host_on(rig)
    assert host.ask("COMMS_PROTOCOL") == a.CommsProtocolReply("Asena Rev 2.1.5")
    assert host.ask("COMMS_RESPONSE_MAX") == a.CommsResponseMaxReply(4000)    # as a real GH
    assert host.ask("SYRINGE_STATUS") == a.SyringeStatusReply("BD PLASTIPAK", 20, "CONF")
    assert host.ask("INF_RATE_MAX_SYRINGE") == a.RateMaxSyringeReply(600.0)
    assert host.ask("INF_CONC") == a.ConcentrationReply(20.0)
    assert host.ask(f"REMOTE_CFG^ENABLED^{KEY}") == a.RemoteCfgReply(True)
    assert not rig.link.in_control          # REMOTE_CFG is not remote control


def test_the_watchdog_is_the_pumps_setting_unless_the_face_is_given_one(make_rig, host_on, tmp_path):
    configured = make_rig(PumpConfig(watchdog_timeout_s=2.5))          # what the rig and a scenario set
    assert host_on(configured).ask("COMMS_RESPONSE_MAX") == a.CommsResponseMaxReply(2500)
    given = make_rig(PumpConfig(watchdog_timeout_s=2.5), watchdog_timeout_s=6.0)   # the face's own wins
    assert host_on(given).ask("COMMS_RESPONSE_MAX") == a.CommsResponseMaxReply(6000)
    port = PtyPort(tmp_path / "bad")
    for bad in (0, -1.0, True, "4"):
        with pytest.raises(ValueError, match="AsenaPumpFace watchdog_timeout_s must be"):
            AsenaPumpFace(port, SyringePump(), watchdog_timeout_s=bad)
    port.close()
    with pytest.raises(ValueError, match="PumpConfig.watchdog_timeout_s must be"):
        PumpConfig(watchdog_timeout_s=0)


def test_refusals_are_answered_never_clamped_and_the_next_frame_still_served(make_rig, host_on):
    rig = make_rig()
    host = host_on(rig)
    host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    assert host.ask("INF_RATE^50^ml/h") == a.RateReply(50.0)
    assert_error(host.ask("INF_RATE^1300^ml/h"), ErrorCode.OUT_OF_RANGE, "INF_RATE")
    assert_error(host.ask("INF_RATE^0^ml/h"), ErrorCode.OUT_OF_RANGE, "INF_RATE")
    assert_error(host.ask("INF_RATE^fast^ml/h"), ErrorCode.BAD_ARGUMENT, "INF_RATE")
    assert_error(host.ask("INF_RATE^5"), ErrorCode.BAD_ARGUMENT, "INF_RATE")
    assert_error(host.ask("REMOTE_CTRL"), ErrorCode.BAD_ARGUMENT, "REMOTE_CTRL")
    assert rig.pump.rate_set_ml_h == 50.0                         # unchanged, not clamped
    commands = len(rig.link.commands)

    corrupted = bytearray(frame("INF_RATE^99.00^ml/h"))
    corrupted[11] ^= 0x01                                         # one bit in the rate
    host.send(bytes(corrupted))
    assert_error(host.reply(), ErrorCode.BAD_CRC, "?")
    assert rig.pump.rate_set_ml_h == 50.0
    assert len(rig.link.commands) == commands                     # unreadable: not a command
    assert_error(host.ask("INF_BOLUS^ENABLED"), ErrorCode.UNKNOWN_COMMAND, "INF_BOLUS")
    garbage = b"\x00\xffnoise\r\n"
    host.send(garbage)
    assert host.ask("INF_RATE") == a.RateReply(50.0)              # still served
    counters = rig.face.counters()
    assert counters["garbage_bytes"] == len(garbage)
    assert counters["bad_frames"] == 1
    assert counters["errors"] == {"OUT_OF_RANGE": 2, "BAD_ARGUMENT": 3, "BAD_CRC": 1,
                                  "UNKNOWN_COMMAND": 1}


@pytest.mark.parametrize("on_host_loss, watchdog_s, watchdog_ms, quiet_s", [
    ("stop", None, 4000, 3),      # the default, as a real GH: 3 s is short of it, 4 s is not
    ("keep", None, 4000, 3),
    ("stop", 2.5, 2500, 2),       # configured in the pump model: expires inside the third 1 s tick
])
def test_keep_alive_watchdog_runs_in_simulation_time(make_rig, host_on, on_host_loss, watchdog_s, watchdog_ms,
                                                     quiet_s):
    """The watchdog COMMS_RESPONSE_MAX reports is the one that fires, counted in simulation
    time from the last REMOTE_CTRL keep-alive (queries do not feed it)."""
    config = PumpConfig(on_host_loss=on_host_loss)
    if watchdog_s is not None:
        config = PumpConfig(on_host_loss=on_host_loss, watchdog_timeout_s=watchdog_s)
    rig = make_rig(config)
    host = host_on(rig)
    assert host.ask("COMMS_RESPONSE_MAX") == a.CommsResponseMaxReply(watchdog_ms)
    host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    host.ask("INF_RATE^60^ml/h")
    host.ask("INF_START")
    rig.advance(quiet_s)
    assert host.ask(f"REMOTE_CTRL^ENABLED^{KEY}") == a.RemoteCtrlReply(True)   # fed at t = quiet_s
    for _ in range(quiet_s):
        rig.advance(1)
        assert host.ask("ALARM") == a.AlarmReply()                # still short of the watchdog
    time.sleep(0.3)                                               # wall-clock time does not count
    assert host.ask("ALARM") == a.AlarmReply()
    rig.advance(1)                                                # past the watchdog: expired
    assert host.ask("ALARM") == a.AlarmReply.for_alarm(AsenaAlarm.COMMS_LOST)
    status = host.ask("INF")
    assert status.alarm_active
    if on_host_loss == "stop":
        assert (status.state, status.rate_ml_h) == (InfState.HOLD, 0.0)
    else:
        assert (status.state, status.rate_ml_h) == (InfState.RUNNING, 60.0)
    # the pump left remote control; the model refuses rate changes until acknowledged
    assert_error(host.ask("INF_RATE^30^ml/h"), ErrorCode.NOT_REMOTE, "INF_RATE")
    assert Alarm.COMMS_LOST in rig.pump.alarms
    assert rig.pump.rate_set_ml_h == 60.0
    # taking remote control again acknowledges AL_COMTO; a stopped pump stays stopped
    assert host.ask(f"REMOTE_CTRL^ENABLED^{KEY}") == a.RemoteCtrlReply(True)
    assert host.ask("ALARM") == a.AlarmReply()
    assert host.ask("INF_RATE^30^ml/h") == a.RateReply(30.0)
    assert rig.pump.running is (on_host_loss == "keep")


def test_occlusion_alarm_is_seen_and_blocks_until_acknowledged(make_rig, host_on):
    rig = make_rig()
    host = host_on(rig)
    host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    host.ask("INF_RATE^100^ml/h")
    host.ask("INF_START")
    rig.pump.set_occlusion(True)
    for _ in range(25):                      # 8 -> 500 mmHg takes about 18 s at 100 ml/h
        rig.advance(1)
        host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    assert host.ask("ALARM") == a.AlarmReply.for_alarm(AsenaAlarm.OCCLUSION)
    status = host.ask("INF")
    assert status.alarm_active and status.state == InfState.HOLD and status.pressure_mmhg >= 500
    assert_error(host.ask("INF_START"), ErrorCode.ALARM_ACTIVE, "INF_START")
    assert_error(host.ask("INF_RATE^10^ml/h"), ErrorCode.ALARM_ACTIVE, "INF_RATE")
    assert host.ask("ALARM_ACK") == a.AlarmAckReply()             # cause still there: stays
    assert host.ask("ALARM").code == AsenaAlarm.OCCLUSION
    rig.pump.set_occlusion(False)
    rig.advance(2)                                                # the trapped bolus goes
    assert host.ask("ALARM").code == AsenaAlarm.OCCLUSION        # latched until acknowledged
    assert host.ask("ALARM_ACK") == a.AlarmAckReply()
    assert host.ask("ALARM") == a.AlarmReply()
    assert host.ask("INF_START") == a.InfStartReply()


def test_retaking_remote_control_does_not_acknowledge_an_ended_occlusion(make_rig, host_on):
    rig = make_rig()
    host = host_on(rig)
    host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    host.ask("INF_RATE^100^ml/h")
    host.ask("INF_START")
    rig.pump.set_occlusion(True)
    for _ in range(25):                      # occlusion (about 18 s at 100 ml/h), host alive
        rig.advance(1)
        host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    rig.advance(10)                          # then the host goes quiet: AL_COMTO
    rig.pump.set_occlusion(False)            # and the occlusion ends
    rig.advance(2)
    assert rig.pump.alarms == {Alarm.OCCLUSION, Alarm.COMMS_LOST}
    host.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    assert host.ask("ALARM").code == AsenaAlarm.OCCLUSION         # still waits for ALARM_ACK
    host.ask("ALARM_ACK")
    assert host.ask("ALARM") == a.AlarmReply() and not rig.pump.alarms


# --- (b) the controller's client ----------------------------------------------------------------
def test_client_connects_cycles_and_reads(make_rig):
    rig = make_rig()
    client = AsenaPumpClient(str(rig.path))
    info = client.connect()
    assert (info.serial, info.key, info.concentration_mg_ml, info.concentration_source) == (
        DEFAULT_SERIAL, KEY, 10.0, "pump")
    assert (info.rate_max_ml_h, info.syringe.size_ml, info.response_max_ms) == (1200.0, 50, 4000)
    assert rig.link.in_control and not rig.link.commands        # no rate command yet

    result = client.cycle(20.0)
    assert result.ok and result.started and result.command == "INF_RATE"
    assert (result.rate_ml_h, result.rate_mg_min) == (120.0, 20.0)
    assert rig.pump.running and rig.pump.rate_set_ml_h == 120.0
    rate, running, frames = rig.link.commands[-1]
    assert (rate, running) == (120.0, True)
    assert frames == rig.face.counters()["frames"]                # the rate command came last
    assert client.cycle(20.0).started is False                    # already infusing

    for _ in range(30):                                           # a cycle per 1 s BIS sample
        rig.advance(1)
        assert client.cycle(20.0, t_s=rig.t_s).ok                 # its bus time paces the keep-alive
    assert client.volume_infused_ml() == 1.0                      # 120 ml/h for 30 s
    status = client.status()
    assert status.running and status.rate_ml_h == 120.0
    assert client.alarm() == a.AlarmReply()

    stopped = client.cycle(0.0)
    assert stopped.ok and stopped.command == "INF_STOP" and stopped.rate_ml_h == 0.0
    assert not rig.pump.running and rig.link.commands[-1][1] is False
    assert client.status().state == InfState.HOLD
    client.close()
    assert not rig.face.remote and not rig.pump.watchdog_armed   # handed back, no alarm


def test_client_uses_the_pumps_concentration(make_rig):
    rig = make_rig(PumpConfig(concentration_mg_ml=20.0))
    client = AsenaPumpClient(str(rig.path))
    assert client.connect().concentration_mg_ml == 20.0
    result = client.cycle(20.0)
    assert (result.rate_ml_h, rig.pump.rate_set_ml_h) == (60.0, 60.0)
    client.close()


def test_client_of_a_gh_dialect_pump_needs_a_configured_concentration(make_rig):
    """A pump in the gh dialect, as a real GH, does not know INF_CONC: the driver then
    converts with the concentration it was given (not the pump's, which it cannot
    learn), and without one refuses to connect, naming INF_CONC. ALARM_ACK is unknown
    too (tests/test_asena_dialects.py has the face's side)."""
    rig = make_rig(PumpConfig(concentration_mg_ml=20.0), dialect="gh")
    client = AsenaPumpClient(str(rig.path))
    with pytest.raises(PumpProtocolError, match="INF_CONC.*UNKNOWN_COMMAND.*--concentration"):
        client.connect()
    client.close()
    client = AsenaPumpClient(str(rig.path), concentration_mg_ml=10.0)
    sent = []                        # every command the driver sends, by type
    transact = client._transact
    client._transact = lambda command: (sent.append(type(command).__name__), transact(command))[1]
    info = client.connect()
    assert (info.concentration_mg_ml, info.concentration_source) == (10.0, "configured")
    result = client.cycle(20.0)
    assert result.ok and (result.rate_ml_h, rig.pump.rate_set_ml_h) == (120.0, 120.0)
    # no extension is sent to it: the host-loss alarm is acknowledged as on a real GH,
    # by taking remote control again, then ALARM
    before = len(sent)
    assert isinstance(client.acknowledge_alarms(), a.AlarmReply)
    assert sent[before:] == ["RemoteCtrl", "AlarmQuery"]
    assert "ConcentrationQuery" not in sent and "AlarmAck" not in sent
    assert client.cycle(20.0).ok
    client.close()


def test_client_refuses_a_pump_whose_syringe_is_not_the_one_configured(make_rig):
    rig = make_rig(PumpConfig(syringe_ml=20))
    client = AsenaPumpClient(str(rig.path), concentration_mg_ml=10.0, syringe_ml=50)
    with pytest.raises(PumpProtocolError, match="20 ml syringe.*not the 50 ml configured"):
        client.connect()
    client.close()
    client = AsenaPumpClient(str(rig.path), concentration_mg_ml=10.0, syringe_ml=20)
    assert client.connect().syringe.size_ml == 20
    client.close()


def test_client_reports_refusals(make_rig):
    rig = make_rig(PumpConfig(syringe_ml=5))                      # 150 ml/h at most
    client = AsenaPumpClient(str(rig.path))
    client.connect()
    result = client.cycle(30.0)                                   # 180 ml/h: out of range
    assert not result.ok and result.error.code == ErrorCode.OUT_OF_RANGE
    assert rig.pump.rate_set_ml_h == 0.0
    assert len(rig.link.commands) == 1                            # the refused command still ends the cycle
    client.close()


def test_client_detects_a_silent_pump_within_the_reply_timeout(make_rig):
    rig = make_rig()
    client = AsenaPumpClient(str(rig.path), reply_timeout_s=0.3)
    client.connect()
    rig.paused = True                                             # the pump stops answering
    started = time.monotonic()
    with pytest.raises(PumpTimeout, match="INF"):
        client.status()
    assert 0.3 <= time.monotonic() - started < 0.9                # the timeout, plus scheduling slack
    rig.paused = False
    assert client.volume_infused_ml() == 0.0                      # the late INF reply is skipped
    assert client.stale_replies == 1 and client.timeouts == 1
    client.close()


def test_client_reopens_after_the_device_restarts(make_rig):
    rig = make_rig()
    client = AsenaPumpClient(str(rig.path), reply_timeout_s=0.3)
    client.connect()
    assert client.cycle(10.0).ok
    rig.close_face()                                              # the pty and its symlink vanish
    with pytest.raises(PumpPortLost):
        client.cycle(10.0)                                        # seen at once, not after a timeout
    with pytest.raises(PumpPortLost):
        client.reopen(wait_s=0.2)                                 # nothing there yet
    rig.new_face()                                                # back, on a new pts
    info = client.reopen(wait_s=2.0)
    assert info.serial == DEFAULT_SERIAL and rig.link.in_control
    assert client.cycle(10.0).ok
    client.close()


def test_a_pump_without_power_is_silent_and_boots_out_of_remote_control(make_rig):
    rig = make_rig()
    client = AsenaPumpClient(str(rig.path), reply_timeout_s=0.2)
    client.connect()
    assert client.cycle(10.0).ok
    rig.pump.power_loss()
    with pytest.raises(PumpTimeout):
        client.status()
    rig.pump.power_on()
    assert not client.rate_ml_h()                                 # a fresh boot: setpoint 0
    assert client.transact(a.InfStart()).code == ErrorCode.NOT_REMOTE   # remote control is gone
    result = client.cycle(10.0)                                   # the keep-alive takes it again
    assert result.ok and result.started and result.status.state == InfState.SETUP
    client.close()


# --- the project's protocol extensions ----------------------------------------------------------
def test_extension_messages_round_trip():
    for command in (a.ConcentrationQuery(), a.AlarmAck()):
        raw = a.encode(command)
        assert a.parse_command(a.AsenaDecoder().feed(raw)[0]) == command
    for reply in (a.ConcentrationReply(10.0), a.ConcentrationReply(0.5), a.AlarmAckReply()):
        raw = a.encode(reply)
        assert a.parse_reply(a.AsenaDecoder().feed(raw)[0]) == reply
    assert a.encode(a.ConcentrationReply(10.0)) == frame("INF_CONC^10.000^mg/ml")
    bad = a.parse_reply(a.AsenaFrame(("INF_CONC", "0", "mg/ml")))
    assert isinstance(bad, a.UnparsedReply)
    assert a.AlarmAck.NEEDS_REMOTE and not a.ConcentrationQuery.NEEDS_REMOTE
