"""The Asena face's dialects (protocol/spec/asena.md, "Dialects").

Two faces, one per dialect, each on its own pump with the same configuration,
are fed the same bytes and driven through the same simulation time:
- every frame that is not a project extension (good, bad, refused, unknown,
  broken frames, across remote control, watchdog expiry, an occlusion and its
  acknowledgement at the pump) gets the same bytes from both, and leaves both
  pumps in the same state;
- the "gh" dialect answers each project extension exactly as a pump answers a
  name it does not know (`!ERROR^<name>^UNKNOWN_COMMAND^unknown command|CRC`),
  whatever its fields and whether remote control is held, and changes nothing;
  the "hil" dialect answers it as the extension.
In memory (no pty): the face's port is an object with read/write.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from emulators.patient import NOMINAL_PATIENT, table_patient
from emulators.pump_model import Alarm, PumpConfig, SyringePump
from emulators.pump_serial import DEFAULT_SERIAL, AsenaPumpFace
from emulators.rig import RigConfig
from protocol import asena as a
from protocol.asena import ErrorCode

KEY = a.remote_key(DEFAULT_SERIAL)
ESC = b"\x1b"


def frame(text: str) -> bytes:
    return b"!" + text.encode("latin-1") + b"|" + a.crc_text(text).encode() + b"\r"


def unknown_command_reply(name: str) -> bytes:
    """What a pump answers to a command name it does not know, written out by hand."""
    return frame(f"ERROR^{name}^UNKNOWN_COMMAND^unknown command")


class MemoryPort:
    """The face's port: bytes in (`inbox`), bytes out (`take()`)."""

    def __init__(self):
        self.inbox = bytearray()
        self.sent = bytearray()

    def fileno(self) -> int:
        return -1

    def read(self) -> bytes:
        data = bytes(self.inbox)
        self.inbox.clear()
        return data

    def write(self, data: bytes) -> int:
        self.sent += data
        return len(data)

    def service(self) -> None:
        pass

    def close(self) -> None:
        pass

    def take(self) -> bytes:
        data = bytes(self.sent)
        self.sent.clear()
        return data


class Twins:
    """One pump and face per dialect, the same configuration, the same clock."""

    def __init__(self, config: PumpConfig | None = None, dialects=a.DIALECTS):
        self.t_s = 0.0
        self.sides = {}
        for dialect in dialects:
            pump = SyringePump(config or PumpConfig())
            port = MemoryPort()
            self.sides[dialect] = (pump, port, AsenaPumpFace(port, pump, dialect=dialect))

    def pump(self, dialect: str) -> SyringePump:
        return self.sides[dialect][0]

    def face(self, dialect: str) -> AsenaPumpFace:
        return self.sides[dialect][2]

    def send(self, data: bytes, only: str | None = None) -> dict[str, bytes]:
        """Feed the bytes to each face (or to `only`); what each answered."""
        out = {}
        for dialect, (_, port, face) in self.sides.items():
            if only is None or dialect == only:
                port.inbox += data
                face.service(self.t_s)
                out[dialect] = port.take()
        return out

    def ask(self, text: str, only: str | None = None) -> dict[str, bytes]:
        return self.send(frame(text), only)

    def advance(self, seconds: int) -> None:
        """Simulation time, as the rig: publish, then deliver, tick after tick."""
        for _ in range(seconds):
            for pump, _, face in self.sides.values():
                face.publish(self.t_s)
                pump.tick(self.t_s, 1.0)
            self.t_s += 1.0
        for _, _, face in self.sides.values():
            face.publish(self.t_s)

    def on_pumps(self, action) -> None:
        for pump, _, _ in self.sides.values():
            action(pump)

    def state(self, dialect: str) -> tuple:
        pump, _, face = self.sides[dialect]
        return (pump.running, pump.rate_set_ml_h, pump.infused_ml, frozenset(pump.alarms),
                pump.watchdog_armed, face.remote, face.remote_cfg, face.log_id, face.counters())


# The same bytes to both dialects, step by step: (what to send or do, whether a reply is due).
def _steps():
    ask = lambda text: ("send", frame(text))   # noqa: E731
    raw = lambda data: ("send", data)          # noqa: E731
    steps = [
        # start-up queries, as the drivers send them
        ask("INST_SERIALNO"), ask("COMMS_RESPONSE_MAX"), ask("COMMS_PROTOCOL"), ask("INF"),
        ask("INF_RATE"), ask("INF_VI"), ask("SYRINGE_STATUS"), ask("INF_RATE_MAX_SYRINGE"), ask("ALARM"),
        # remote commands without remote control, wrong keys, REMOTE_CFG
        ask("INF_RATE^2^ml/h"), ask("INF_START"), ask("INF_STOP"), ask("INF_VI_CLEAR"),
        ask("REMOTE_CTRL^ENABLED^0000"), ask(f"REMOTE_CFG^ENABLED^{KEY}"), ask("REMOTE_CFG^ENABLED^0000"),
        ask("REMOTE_CFG^DISABLED"), ask(f"REMOTE_CTRL^ENABLED^{KEY}"),
        # rates: decimals, range, numbers, fields
        *(ask(f"INF_RATE^{r}^ml/h") for r in ("12", "12.0", "3.456", "0.095", "7.5", "1200.00", "1200.01",
                                              "5000", "0", "0.00", "-1", "+5", "5e1", "nan", "abc", "")),
        ask("INF_RATE^5"), ask("INF_RATE^5^ml/min"), ask("INF_RATE^5^ml/h^x"), ask("INF_RATE"),
        # extra fields, unknown commands, other drivers' commands
        *(ask(f"{name}^1") for name in ("INST_SERIALNO", "INF", "INF_VI", "ALARM", "INF_START", "INF_STOP")),
        ask("FOO"), ask("INF_VTBI"), ask("INF_BOLUS^1"), ask("REMQUERY^DEACT"), ask("X" * 40),
        ask("inf_conc"), ask("INF_CONCX"), ask("ALARM_ACKS"),
        # broken frames: bad CRC, malformed, lower-case CRC, ESC, cut by '!', garbage, too long
        raw(b"!INF|0000\r"), raw(b"!INF\r"), raw(b"!INF|496\r"), raw(b"!INST_SERIALNO|457c\r"),
        raw(b"!INF" + ESC + b"|4961\r"), raw(b"!INF_RA!INF|4961\r"), raw(b"\x00garbage\xff" + frame("ALARM")),
        raw(b"!" + b"A" * 300 + b"|0000\r"), raw(frame("INF_CONC")[:-1] + b"X\r"),
        # infusing, with keep-alives
        ask("INF_RATE^300^ml/h"), ask("INF_START"), ("advance", 2), ask(f"REMOTE_CTRL^ENABLED^{KEY}"),
        ask("INF"), ask("INF_VI"), ask("INF_RATE^3.00^ml/h"), ("advance", 2), ask(f"REMOTE_CTRL^ENABLED^{KEY}"),
        ask("INF"), ask("INF_STOP"), ask("INF_STOP"), ask("INF"), ask("INF_VI_CLEAR"), ask("INF_VI"),
        # the watchdog: no keep-alive for 5 s, AL_COMTO, retaking remote control acknowledges it
        ask("INF_RATE^2.00^ml/h"), ask("INF_START"), ("advance", 5), ask("ALARM"), ask("INF"),
        ask("INF_RATE^3.00^ml/h"), ask(f"REMOTE_CTRL^ENABLED^{KEY}"), ask("ALARM"), ask("INF"),
        ask("INF_START"),
        # an occlusion: AL_OCCLU stops the pump; its end waits for an acknowledgement at the pump
        ask("INF_RATE^1200^ml/h"),                         # 8 -> 500 mmHg in under 2 s when occluded
        ("pumps", lambda p: p.set_occlusion(True)), ("advance", 2), ask(f"REMOTE_CTRL^ENABLED^{KEY}"),
        ("advance", 2), ask(f"REMOTE_CTRL^ENABLED^{KEY}"), ask("ALARM"), ask("INF"), ask("INF_START"),
        ask("INF_RATE^4.00^ml/h"), ("pumps", lambda p: p.set_occlusion(False)), ("advance", 2),
        ask(f"REMOTE_CTRL^ENABLED^{KEY}"), ("advance", 2), ask(f"REMOTE_CTRL^ENABLED^{KEY}"),
        ask("ALARM"), ask("INF_START"),
        ("pumps", lambda p: p.acknowledge_alarms()),      # the nurse, at the keypad
        ask("ALARM"), ask("INF_START"), ask("INF"), ask("INF_STOP"),
        # releasing remote control
        ask("REMOTE_CTRL^DISABLED"), ask("REMOTE_CTRL^DISABLED"), ask("INF_RATE^2^ml/h"), ("advance", 6),
        ask("ALARM"), ask("INF"),
    ]
    return steps


def test_every_frame_but_the_extensions_gets_the_same_bytes_in_both_dialects():
    twins = Twins()
    replies = 0
    for kind, what in _steps():
        if kind == "advance":
            twins.advance(what)
        elif kind == "pumps":
            twins.on_pumps(what)
        else:
            out = twins.send(what)
            assert out[a.DIALECT_GH] == out[a.DIALECT_HIL], f"{what!r}: {out}"
            replies += out[a.DIALECT_HIL].count(b"\r")
        assert twins.state(a.DIALECT_GH) == twins.state(a.DIALECT_HIL), f"after {kind} {what!r}"
    assert replies > 100
    hil = twins.face(a.DIALECT_HIL).counters()
    # the script went through what it meant to: every error code and both alarms
    assert set(hil["errors"]) >= {"BAD_CRC", "BAD_FRAME", "UNKNOWN_COMMAND", "BAD_ARGUMENT", "OUT_OF_RANGE",
                                  "NOT_REMOTE", "BAD_KEY", "ALARM_ACTIVE"}
    assert twins.face(a.DIALECT_HIL).log_id > 5


EXTENSION_FRAMES = [
    # (frame text, needs remote control held first)
    ("INF_CONC", False), ("INF_CONC", True), ("INF_CONC^1", False), ("INF_CONC^10.000^mg/ml", True),
    ("ALARM_ACK", False), ("ALARM_ACK", True), ("ALARM_ACK^1", True), ("ALARM_ACK^ALL^NOW", False),
]


@pytest.mark.parametrize("text, remote", EXTENSION_FRAMES, ids=[f"{t}-{'remote' if r else 'local'}"
                                                                  for t, r in EXTENSION_FRAMES])
def test_gh_answers_each_extension_as_an_unknown_command(text, remote):
    twins = Twins()
    if remote:
        twins.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    before = twins.state(a.DIALECT_GH)
    name = text.split("^")[0]
    out = twins.ask(text)
    assert out[a.DIALECT_GH] == unknown_command_reply(name)
    # exactly what it answers to a name no dialect knows
    assert twins.ask("NO_SUCH_COMMAND", only=a.DIALECT_GH)[a.DIALECT_GH] == unknown_command_reply("NO_SUCH_COMMAND")
    # as the host reads it: the error the controller's driver falls back on
    reply = a.parse_reply(a.AsenaDecoder().feed(out[a.DIALECT_GH])[0])
    assert reply == a.ErrorReply(name, ErrorCode.UNKNOWN_COMMAND, "unknown command")
    after = twins.state(a.DIALECT_GH)
    errors = dict(before[-1]["errors"])
    errors["UNKNOWN_COMMAND"] = errors.get("UNKNOWN_COMMAND", 0) + 2
    assert after[:-1] == before[:-1]                                  # nothing changed ...
    assert after[-1]["errors"] == errors                              # ... but the count of refusals
    # the default dialect does know it
    assert a.parse_reply(a.AsenaDecoder().feed(out[a.DIALECT_HIL])[0]) != reply


def test_the_hil_dialect_answers_the_extensions():
    twins = Twins(PumpConfig(concentration_mg_ml=20.0))
    hil = a.DIALECT_HIL
    assert twins.ask("INF_CONC", only=hil)[hil] == frame("INF_CONC^20.000^mg/ml")
    assert twins.ask("INF_CONC^1", only=hil)[hil] == frame("ERROR^INF_CONC^BAD_ARGUMENT^takes no arguments")
    assert twins.ask("ALARM_ACK", only=hil)[hil] == frame("ERROR^ALARM_ACK^NOT_REMOTE^remote control not enabled")
    twins.ask(f"REMOTE_CTRL^ENABLED^{KEY}", only=hil)
    assert twins.ask("ALARM_ACK", only=hil)[hil] == frame("ALARM_ACK")
    assert twins.ask("ALARM_ACK^1", only=hil)[hil] == frame("ERROR^ALARM_ACK^BAD_ARGUMENT^takes no arguments")


def test_gh_alarm_ack_acknowledges_nothing_the_keypad_does():
    """An ended occlusion: ALARM_ACK clears it in the hil dialect; in gh it is an unknown
    command and the alarm stays until it is acknowledged at the pump."""
    twins = Twins()
    twins.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    twins.ask("INF_RATE^1200^ml/h")                                  # 8 -> 500 mmHg in under 2 s
    twins.ask("INF_START")
    twins.on_pumps(lambda p: p.set_occlusion(True))
    for _ in range(3):
        twins.advance(1)
        twins.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    twins.on_pumps(lambda p: p.set_occlusion(False))
    for _ in range(3):
        twins.advance(1)
        twins.ask(f"REMOTE_CTRL^ENABLED^{KEY}")
    for dialect in a.DIALECTS:
        pump = twins.pump(dialect)
        assert Alarm.OCCLUSION in pump.alarms and Alarm.OCCLUSION not in pump.active_alarms
    assert twins.ask("ALARM")[a.DIALECT_GH] == frame("ALARM^AL_OCCLU^OCCLUSION^ ")
    out = twins.ask("ALARM_ACK")
    assert out[a.DIALECT_HIL] == frame("ALARM_ACK")
    assert out[a.DIALECT_GH] == unknown_command_reply("ALARM_ACK")
    assert twins.ask("ALARM") == {a.DIALECT_HIL: frame("ALARM^AL_NOALM^ ^ "),
                                  a.DIALECT_GH: frame("ALARM^AL_OCCLU^OCCLUSION^ ")}
    gh = a.DIALECT_GH
    assert twins.ask("INF_START", only=gh)[gh].startswith(b"!ERROR^INF_START^ALARM_ACTIVE^")
    twins.pump(gh).acknowledge_alarms()                               # the nurse, at the keypad
    assert twins.ask("ALARM", only=gh)[gh] == frame("ALARM^AL_NOALM^ ^ ")
    assert twins.ask("INF_START", only=gh)[gh] == frame("INF_START")


def test_a_dialect_is_one_of_the_known_ones():
    port = MemoryPort()
    with pytest.raises(ValueError, match="AsenaPumpFace dialect must be one of hil, gh, got 'GH'"):
        AsenaPumpFace(port, SyringePump(), dialect="GH")
    with pytest.raises(ValueError, match="Asena dialect must be one of hil, gh"):
        a.parse_command(a.AsenaFrame(("INF",)), dialect="nonsense")
    with pytest.raises(ValueError, match="Asena dialect must be one of hil, gh, got 'x'"):
        RigConfig(patient=table_patient(NOMINAL_PATIENT), duration_s=10, pump_serial_dialect="x")
    assert AsenaPumpFace(port, SyringePump()).dialect == a.DEFAULT_DIALECT == a.DIALECT_HIL
    assert a.DIALECTS == ("hil", "gh")


def test_the_extensions_gh_refuses_are_the_project_extensions_and_the_spec_lists_them():
    assert a.EXTENSION_COMMAND_NAMES == {cls.NAME for cls in a.EXTENSION_COMMAND_TYPES} == {"INF_CONC", "ALARM_ACK"}
    assert not a.EXTENSION_COMMAND_NAMES & {cls.NAME for cls in a.COMMAND_TYPES}
    for cls in a.COMMAND_TYPES:                                       # gh knows every recorded command
        command = cls(True, KEY) if cls in (a.RemoteCtrl, a.RemoteCfg) else (
            cls(2.0) if cls is a.RateSet else cls())
        parsed = a.parse_command(a.AsenaFrame(command.fields()), dialect=a.DIALECT_GH)
        assert parsed == command
    spec = (Path(__file__).resolve().parents[1] / "protocol/spec/asena.md").read_text()
    dialects = spec[spec.index("### Dialects"):spec.index("## Python API")]
    for name in a.EXTENSION_COMMAND_NAMES:
        assert f"| `{name}`" in dialects and f"`ERROR^{name}^UNKNOWN_COMMAND^unknown command`" in dialects


# (what the host sends, the reply recorded from a real GH: ../shared/PROTOCOLS.md, Asena GH)
RECORDED_EXCHANGES = [
    ("INST_SERIALNO", b"!INST_SERIALNO^8002-51740|050B\r"),
    ("COMMS_PROTOCOL", b"!COMMS_PROTOCOL^Asena Rev 2.1.5|661A\r"),
    ("COMMS_RESPONSE_MAX", b"!COMMS_RESPONSE_MAX^4000^ms|DFDF\r"),
    ("SYRINGE_STATUS", b"!SYRINGE_STATUS^BD PLASTIPAK^ 50^CONF|1CF8\r"),
    ("INF_RATE_MAX_SYRINGE", b"!INF_RATE_MAX_SYRINGE^1200.00^ml/h|8575\r"),
    ("ALARM", b"!ALARM^AL_NOALM^ ^ |C73B\r"),
    (f"REMOTE_CTRL^ENABLED^{KEY}", b"!REMOTE_CTRL^ENABLED^****^PERMIT^0^ms|7BB0\r"),
    ("INF_RATE^0.1^ml/h", b"!INF_RATE^0.10^ml/h|D407\r"),
    ("INF_START", b"!INF_START|38F3\r"),
    ("INF_STOP", b"!INF_STOP|CD57\r"),
    ("INF_VI_CLEAR", b"!INF_VI_CLEAR|A706\r"),
    ("REMOTE_CTRL^DISABLED", b"!REMOTE_CTRL^DISABLED|EF95\r"),
]


def test_gh_gives_the_replies_recorded_from_a_real_gh():
    twins = Twins(dialects=(a.DIALECT_GH,))
    gh = a.DIALECT_GH
    for sent, recorded in RECORDED_EXCHANGES:
        assert twins.ask(sent)[gh] == recorded, sent
    # the status reply in the recorded layout (a GH without a drug-library entry: drug field empty)
    port = MemoryPort()
    face = AsenaPumpFace(port, SyringePump(), dialect=gh, drug_name="")
    port.inbox += frame("INF")
    face.service(0.0)
    fields = a.AsenaDecoder().feed(port.take())[0].fields
    assert fields[:8] == ("INF", DEFAULT_SERIAL, "-", "SET", "0.00", "ml/h", "", "0.000")
    assert fields[8:] == ("ml", "8.00", "mmHg", "24+", "EVENT", "1")
