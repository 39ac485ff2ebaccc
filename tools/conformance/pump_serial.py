"""Conformance clauses for a syringe pump speaking Asena GH serial (protocol/spec/asena.md).

The tester is a host on the pump's serial line and nothing else: it sends
bytes and reads bytes (protocol/asena.py gives it the CRC and frame encoder;
it checks replies against the spec with its own patterns, not with the
project's reply parser). It never imports emulators/, so the same suite runs
against the rig's pseudo-terminal and a real pump on a real port.

Clause ids follow the spec's `##` sections: 1 Physical layer, 2 Frame
(2.1 Receiving, 2.2 Single-bit errors), 3 Conversation and timing,
4 Commands (4.1 Rates, 4.2 Numbers on the wire), 5 Replies (5.1 Status
reply, 5.2 Alarms), 6 Errors, 7 Project extensions. Nothing requires the
extensions: a pump that answers them ERROR^<name>^UNKNOWN_COMMAND (`hil pump
--dialect gh`, as the spec expects of a real GH, whose error replies are not
public) gets n/a for the clauses of section 7, with a note; every other clause
sends only the recorded commands (and deliberately unknown or broken ones).

Time: the pump's watchdog counts the device's clock (simulation time on the
rig). The tester works in wall time scaled by the device's speed (from the
endpoints file, or `Target.speed`): every wait is `simulated seconds / speed`.
Options (`Target.options`):
- `max_wait_s` (default 60): a clause whose wait would be longer (the
  keep-alive watchdog: COMMS_RESPONSE_MAX / speed) is not applicable;
- `timing_tolerance_s` (default 1.0, device seconds): how far from
  COMMS_RESPONSE_MAX the watchdog may fire (the rig counts whole ticks),
  plus 0.15 s of wall-clock jitter.

While it holds remote control the tester keeps the pump alive with
`REMOTE_CTRL^ENABLED^<key>` before any request once
min(KEEPALIVE_PERIOD_S, watchdog / 4) of device time has passed.
"""
from __future__ import annotations

import random
import re
import statistics
import time
from contextlib import contextmanager
from dataclasses import dataclass

from protocol import asena as a
from protocol.links import ASENA_BAUD, open_serial
from tools.conformance import (
    Checks, ClauseContext, ClauseFailed, NotApplicable, Suite, Target, TargetError, not_applicable,
    passed, target_speed,
)

DEFAULT_MAX_WAIT_S = 60.0
DEFAULT_TIMING_TOLERANCE_S = 1.0
WALL_JITTER_S = 0.15
REQUEST_TIMEOUT_S = 1.5     # longer than the 0.5 s allowance: a slow pump fails ASENA-3.1 only
READ_SLICE_S = 0.005
ESC = b"\x1b"
CR = b"\r"

RATE_2DP = re.compile(r"[0-9]+\.[0-9]{2}")
VOLUME_3DP = re.compile(r"[0-9]+\.[0-9]{3}")
PRESSURE_2DP = re.compile(r"-?[0-9]+\.[0-9]{2}")
TIME_LEFT = re.compile(r"[0-9]{2}:[0-5][0-9]:[0-5][0-9]|24\+")
UINT = re.compile(r"[0-9]+")
HEX4_UPPER = re.compile(rb"[0-9A-F]{4}")
HEX4_ANY = re.compile(rb"[0-9A-Fa-f]{4}")

QUERIES = ("INST_SERIALNO", "COMMS_PROTOCOL", "COMMS_RESPONSE_MAX", "INF", "INF_RATE", "INF_VI",
           "SYRINGE_STATUS", "INF_RATE_MAX_SYRINGE", "ALARM")
STATES = ("SET", "RUN", "HLD")
STOPPING_ALARM_CODES = ("AL_EOIST", "AL_OCCLU", "AL_FAULT")
ALARM_TEXTS = {alarm.value: text for alarm, text in a.ALARM_TEXTS.items()}


def show(data: bytes, limit: int = 70) -> str:
    """Bytes as readable text: printable ASCII as is, CR as <CR>, others as <xNN>."""
    out = []
    for byte in data:
        if byte == 0x0D:
            out.append("<CR>")
        elif byte == 0x1B:
            out.append("<ESC>")
        elif 0x20 <= byte <= 0x7E:
            out.append(chr(byte))
        else:
            out.append(f"<x{byte:02X}>")
    text = "".join(out)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def frame(*fields: str) -> bytes:
    return a.encode_frame(fields)


def with_crc(text: str, crc: str | None = None) -> bytes:
    """A frame from raw text and a CRC given as text (default: the right one)."""
    return b"!" + text.encode("latin-1") + b"|" + (crc or a.crc_text(text)).encode("ascii") + CR


@dataclass(frozen=True)
class Reply:
    """One frame from the pump, as received ('!' to CR), and how long it took."""

    raw: bytes
    latency_s: float
    stray: bytes = b""        # bytes that came before its '!'

    @property
    def fields(self) -> tuple[str, ...]:
        """Lenient: the fields even if the framing is wrong (framing is ASENA-2.1's business)."""
        body = self.raw[1:] if self.raw.startswith(b"!") else self.raw
        body = body[:-1] if body.endswith(CR) else body
        text, sep, _crc = body.rpartition(b"|")
        return tuple((text if sep else body).decode("ascii", "replace").split("^"))

    @property
    def name(self) -> str:
        return self.fields[0]

    def framing_problems(self) -> list[str]:
        raw, problems = self.raw, []
        if self.stray:
            problems.append(f"{len(self.stray)} bytes before the '!' ({show(self.stray, 30)})")
        if not raw.startswith(b"!"):
            problems.append("does not start with '!'")
        if not raw.endswith(CR):
            problems.append("not ended by CR")
        if b"\n" in raw:
            problems.append("contains LF")
        if len(raw) > a.MAX_FRAME_BYTES:
            problems.append(f"{len(raw)} bytes, more than {a.MAX_FRAME_BYTES}")
        body = raw[1:-1] if raw.startswith(b"!") and raw.endswith(CR) else raw.strip(b"!\r")
        text, sep, crc = body.rpartition(b"|")
        if not sep:
            problems.append("no '|' before a CRC")
            return problems
        if not HEX4_ANY.fullmatch(crc):
            problems.append(f"CRC {show(crc)} is not 4 hexadecimal digits")
        else:
            if not HEX4_UPPER.fullmatch(crc):
                problems.append(f"CRC {crc.decode()} is not upper case")
            if int(crc, 16) != a.crc16(text):
                problems.append(f"CRC {crc.decode()} does not match the text (CRC-16/CCITT-FALSE "
                                f"gives {a.crc16(text):04X})")
        bad = sorted({b for b in text if not 0x20 <= b <= 0x7E or b in b"!|"})
        if bad:
            problems.append("illegal bytes in the text: " + " ".join(f"0x{b:02X}" for b in bad))
        if not text.split(b"^")[0]:
            problems.append("empty command name")
        return problems

    def __str__(self) -> str:
        return show(self.raw)


def answers(reply: "Reply", name: str) -> bool:
    """Does this frame answer command `name`? Replies carry the command's name; an error
    reply names it (or '?' when the pump could not read it, or the name was too long)."""
    fields = reply.fields
    if fields[0] == name:
        return True
    return fields[0] == "ERROR" and len(fields) > 1 and (
        fields[1] in (name, "?") or len(name) > a.MAX_ECHOED_NAME)


class AsenaTester(ClauseContext):
    """The tester's end of the pump's serial line (see the module docstring)."""

    def __init__(self, path: str, speed: float = 1.0, options: dict | None = None):
        super().__init__()
        options = options or {}
        self.path = path
        self.speed = float(speed)
        self.max_wait_s = float(options.get("max_wait_s", DEFAULT_MAX_WAIT_S))
        self.tolerance_s = float(options.get("timing_tolerance_s", DEFAULT_TIMING_TOLERANCE_S))
        self.port = open_serial(path, ASENA_BAUD, timeout_s=READ_SLICE_S)
        self._buf = bytearray()
        self.remote = False               # remote control held, as far as the tester knows
        self.keepalive_enabled = True
        self._last_keepalive = 0.0
        self.unexpected: list[bytes] = []  # bytes that arrived while nothing was asked
        self.serial: str | None = None
        self.key: str | None = None
        self.watchdog_ms: int | None = None
        self.initial_rate: str | None = None
        self.description = f"Asena pump on {path} (device speed {self.speed:g})"

    # ----- time --------------------------------------------------------------------
    def wall(self, device_s: float) -> float:
        """Wall-clock seconds for `device_s` of the device's clock."""
        return device_s / self.speed

    @property
    def keepalive_interval_s(self) -> float:
        watchdog_s = (self.watchdog_ms or a.COMMS_RESPONSE_MAX_MS) / 1000
        return self.wall(min(a.KEEPALIVE_PERIOD_S, watchdog_s / 4))

    def sleep(self, seconds: float) -> None:
        """Wait, keeping remote control alive if it is held (and keep-alives are on)."""
        end = time.monotonic() + seconds
        while True:
            self.check_time()
            self.keep_alive_if_due()
            left = end - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(left, self.keepalive_interval_s / 2, 0.05))

    # ----- bytes -------------------------------------------------------------------
    def _read_some(self) -> None:
        data = self.port.read(1)          # returns as soon as a byte is there (or after READ_SLICE_S)
        if data:
            self._buf += data + self.port.read(self.port.in_waiting)

    def drain(self, quiet_s: float = 0.0) -> bytes:
        """Everything that arrives until `quiet_s` passes with nothing new."""
        got = bytearray()
        end = time.monotonic() + quiet_s
        while True:
            self._read_some()
            if self._buf:
                got += self._buf
                self._buf.clear()
                end = time.monotonic() + quiet_s
            if time.monotonic() >= end:
                return bytes(got)

    def _note_unexpected(self) -> None:
        self._read_some()
        if self._buf:
            self.unexpected.append(bytes(self._buf))
            self._buf.clear()

    def read_frame(self, t0: float, timeout_s: float) -> Reply | None:
        """The next frame ('!' .. CR) within timeout_s of t0; None if none came."""
        while True:
            cr = self._buf.find(CR)
            if cr >= 0:
                chunk = bytes(self._buf[:cr + 1])
                del self._buf[:cr + 1]
                start = chunk.find(b"!")
                stray, raw = (chunk[:start], chunk[start:]) if start >= 0 else (b"", chunk)
                return Reply(raw, time.monotonic() - t0, stray)
            self.check_time()
            if time.monotonic() - t0 > timeout_s:
                return None
            self._read_some()

    def send(self, data: bytes) -> float:
        self.port.write(data)
        self.port.flush()
        return time.monotonic()

    def request(self, payload, timeout_s: float = REQUEST_TIMEOUT_S, keepalive: bool = True) -> Reply:
        """Send one frame (fields tuple or raw bytes) and return the one reply."""
        if keepalive:
            self.keep_alive_if_due()
        self._note_unexpected()
        data = payload if isinstance(payload, bytes) else a.encode_frame(payload)
        name = None if isinstance(payload, bytes) else payload[0]
        t0 = self.send(data)
        other = None
        while True:
            reply = self.read_frame(t0, timeout_s)
            if reply is None or name is None or answers(reply, name):
                break
            # A frame that does not answer this command (a pump speaking unprompted, which
            # is ASENA-3.2's business): kept as unexpected, and the answer awaited. If none
            # comes, that frame is the evidence.
            self.unexpected.append(reply.raw)
            other = other or reply
        reply = reply or other
        if reply is None:
            raise ClauseFailed(f"no reply to {show(data)} within {timeout_s:g} s")
        return reply

    def q(self, *fields: str) -> Reply:
        return self.request(tuple(fields))

    def replies_before_marker(self, data: bytes, marker: str = "INST_SERIALNO",
                              timeout_s: float = REQUEST_TIMEOUT_S) -> tuple[list[Reply], Reply]:
        """Send `data` then a marker query; return the replies that came before the marker's.

        The pump answers in order, so this is exactly what `data` caused, without
        waiting out the host's timeout for frames that get no answer.
        """
        self.keep_alive_if_due()
        self._note_unexpected()
        t0 = self.send(data + frame(marker))
        replies = []
        while True:
            reply = self.read_frame(t0, timeout_s)
            if reply is None:
                raise ClauseFailed(f"no reply to the marker {marker} sent after {show(data)} "
                                   f"within {timeout_s:g} s (got {[str(r) for r in replies]})")
            if reply.name == marker:
                return replies, reply
            replies.append(reply)

    # ----- remote control ------------------------------------------------------------
    def need_key(self) -> str:
        if not self.key:
            raise ClauseFailed("the pump's serial number (INST_SERIALNO) is unknown: no key")
        return self.key

    def keep_alive_if_due(self) -> None:
        if (self.remote and self.keepalive_enabled
                and time.monotonic() - self._last_keepalive >= self.keepalive_interval_s):
            self.keep_alive()

    def keep_alive(self) -> Reply:
        reply = self.request(("REMOTE_CTRL", "ENABLED", self.need_key()), keepalive=False)
        self.remote = reply.fields[:2] == ("REMOTE_CTRL", "ENABLED")
        if self.remote:
            self._last_keepalive = time.monotonic()
        return reply

    def take_remote(self) -> Reply:
        reply = self.keep_alive()
        if not self.remote:
            raise ClauseFailed(f"REMOTE_CTRL^ENABLED^<key> -> {reply}: could not take remote control")
        return reply

    def release_remote(self) -> Reply:
        reply = self.request(("REMOTE_CTRL", "DISABLED"), keepalive=False)
        self.remote = False
        return reply

    # ----- pump state ------------------------------------------------------------------
    def rate(self) -> str:
        """The programmed rate as the pump writes it (INF_RATE query)."""
        reply = self.q("INF_RATE")
        if len(reply.fields) != 3 or reply.name != "INF_RATE":
            raise ClauseFailed(f"INF_RATE -> {reply}: not INF_RATE^<rate>^ml/h")
        return reply.fields[1]

    def status(self) -> tuple[str, ...]:
        reply = self.q("INF")
        if reply.name != "INF" or len(reply.fields) != 14:
            raise ClauseFailed(f"INF -> {reply}: not a 14-field status reply")
        return reply.fields

    def state(self) -> str:
        return self.status()[3]

    def alarm(self) -> str:
        reply = self.q("ALARM")
        if reply.name != "ALARM" or len(reply.fields) < 2:
            raise ClauseFailed(f"ALARM -> {reply}: not ALARM^<code>^...")
        return reply.fields[1]

    def set_rate(self, rate: str) -> Reply:
        return self.q("INF_RATE", rate, "ml/h")

    def stop_pump(self) -> None:
        """Remote control and INF_STOP (leaves remote control held)."""
        self.take_remote()
        self.q("INF_STOP")

    # ----- life cycle ----------------------------------------------------------------
    def start(self) -> None:
        """Learn serial number, key and watchdog, as a host does at start-up."""
        self.drain(0.05)
        try:
            reply = self.q("INST_SERIALNO")
            if reply.name == "INST_SERIALNO" and len(reply.fields) == 2 and reply.fields[1]:
                self.serial = reply.fields[1]
                self.key = a.remote_key(self.serial)
            reply = self.q("COMMS_RESPONSE_MAX")
            if reply.name == "COMMS_RESPONSE_MAX" and len(reply.fields) == 3 and UINT.fullmatch(reply.fields[1]):
                self.watchdog_ms = int(reply.fields[1])
            reply = self.q("INF_RATE")
            if len(reply.fields) == 3 and RATE_2DP.fullmatch(reply.fields[1]):
                self.initial_rate = reply.fields[1]
        except ClauseFailed:
            pass    # a silent pump: every clause will say so

    def end_clause(self, clause) -> None:
        self.keepalive_enabled = True
        self.drain(0.0)

    def close(self) -> None:
        """Leave the pump stopped, at its first rate, released."""
        self.deadline = None
        try:
            if self.key:
                self.take_remote()
                self.q("INF_STOP")
                if self.initial_rate and float(self.initial_rate) >= a.RATE_MIN_ML_H:
                    self.set_rate(self.initial_rate)
                self.release_remote()
        except Exception:     # closing must not hide the report (the port may be gone)
            pass
        finally:
            try:
                self.port.close()
            except Exception:
                pass


@contextmanager
def connect(target: Target):
    path = target.port or (target.endpoints or {}).get("pump_serial")
    if not path:
        raise TargetError("pump-serial needs --port PATH, or an endpoints file with 'pump_serial' "
                          "(hil pump --face serial|both --endpoints FILE)")
    tester = AsenaTester(path, target_speed(target), target.options)
    try:
        tester.start()
        yield tester
    finally:
        tester.close()


SUITE = Suite("pump-serial", "syringe pump, Asena GH serial protocol", "protocol/spec/asena.md", connect)
clause = SUITE.clause


# ----- helpers for the clauses -------------------------------------------------------------
def expect_error(c: Checks, sent: str, reply: Reply, command: str, code: str) -> bool:
    f = reply.fields
    ok = len(f) == 4 and f[0] == "ERROR" and f[1] == command and f[2] == code
    return c.expect(ok, f"{sent} -> {reply}", f"ERROR^{command}^{code}^<text>")


def expect_fields(c: Checks, sent: str, reply: Reply, expected: tuple) -> bool:
    return c.expect(reply.fields == tuple(expected), f"{sent} -> {reply}", "^".join(expected))


def expect_one_error(c: Checks, data: bytes, replies: list[Reply], command: str, code: str) -> bool:
    """`data` got exactly one reply, the error named."""
    if len(replies) != 1:
        return c.expect(False, f"{show(data)} -> {len(replies)} replies {[str(r) for r in replies]}",
                        f"one ERROR^{command}^{code}")
    return expect_error(c, show(data), replies[0], command, code)


def expect_rate_unchanged(c: Checks, ctx: AsenaTester, before: str, after_what: str) -> None:
    now = ctx.rate()
    c.expect(now == before, f"rate read back {now} after {after_what}"
             + ("" if now == before else f" (was {before}: changed)"))


def error_kind(reply: Reply) -> str | None:
    f = reply.fields
    return f[2] if len(f) == 4 and f[0] == "ERROR" else None


# ===== 1 Physical layer ==========================================================================
@clause("ASENA-1.1", "Answers a well-formed query on the line (38400 baud 8N1)", "1")
def answers_query(ctx: AsenaTester):
    reply = ctx.q("INST_SERIALNO")
    c = Checks()
    c.require(reply.name == "INST_SERIALNO", f"INST_SERIALNO -> {reply}")
    c.note(f"in {reply.latency_s * 1000:.0f} ms on {ctx.path} opened 38400 8N1, no flow control")
    return c.verdict()


# ===== 2 Frame =====================================================================================
@clause("ASENA-2.1", "Replies are framed '!' text '|' CRC CR: CRC-16/CCITT-FALSE in 4 upper-case hex "
        "digits, CR without LF, printable text", "2")
def reply_framing(ctx: AsenaTester):
    c = Checks()
    sent = [(name,) for name in QUERIES] + [("NO_SUCH_COMMAND",), ("INF", "X")]
    for fields in sent:
        reply = ctx.request(fields)
        problems = reply.framing_problems()
        c.expect(not problems, f"{'^'.join(fields)} -> {reply}" + (f": {', '.join(problems)}" if problems else ""))
    if not c.failures:
        return passed(f"{len(sent)} replies (every query and two error replies) framed as specified; "
                      f"e.g. {c.lines[0]}")
    return c.verdict()


@clause("ASENA-2.2", "Every reply echoes the name of the command it answers (errors: ERROR^<name>)", "2")
def reply_echoes_name(ctx: AsenaTester):
    c = Checks()
    for name in QUERIES:
        reply = ctx.q(name)
        c.expect(reply.name == name, f"{name} -> {reply.name}")
    reply = ctx.q("INF_VI", "1")
    c.expect(reply.fields[:2] == ("ERROR", "INF_VI"), f"INF_VI^1 -> {reply}")
    return c.verdict()


@clause("ASENA-2.3", "The spec's CRC check values are accepted (INF|4961, INF_RATE^3.50^ml/h|3885)", "2")
def spec_check_values(ctx: AsenaTester):
    c = Checks()
    ctx.release_remote()      # so the rate frame cannot change anything
    reply = ctx.request(b"!INF|4961\r")
    c.expect(reply.name == "INF", f"!INF|4961<CR> -> {reply}")
    reply = ctx.request(b"!INF_RATE^3.50^ml/h|3885\r")
    code = error_kind(reply)
    c.expect(code not in ("BAD_CRC", "BAD_FRAME") and reply.name in ("INF_RATE", "ERROR"),
             f"!INF_RATE^3.50^ml/h|3885<CR> (not in remote control) -> {reply}: the frame was read")
    return c.verdict()


def _query_with_letter_crc() -> str:
    for name in QUERIES:
        if any(ch in "ABCDEF" for ch in a.crc_text(name)):
            return name
    raise AssertionError("no query has a CRC with a letter")


@clause("ASENA-2.4", "Lower-case CRC digits are refused with ERROR^?^BAD_FRAME", "2.1")
def lower_case_crc_refused(ctx: AsenaTester):
    name = _query_with_letter_crc()
    data = with_crc(name, a.crc_text(name).lower())
    replies, _ = ctx.replies_before_marker(data, marker="COMMS_PROTOCOL")
    c = Checks()
    expect_one_error(c, data, replies, "?", "BAD_FRAME")
    return c.verdict()


@clause("ASENA-2.5", "ESC abandons the frame being received: no reply to it, the next frame is answered", "2.1")
def esc_abandons(ctx: AsenaTester):
    c = Checks()
    data = b"!INF" + ESC + b"|4961\r"
    replies, marker = ctx.replies_before_marker(data)
    c.expect(not replies, f"{show(data)} -> {len(replies)} replies {[str(r) for r in replies]}", "none")
    data = b"!INF_RATE^5" + ESC + b"!INF|4961\r"
    replies, _ = ctx.replies_before_marker(data)
    names = [r.name for r in replies]
    c.expect(names == ["INF"], f"{show(data)} -> replies {names}", "the INF reply only")
    return c.verdict()


@clause("ASENA-2.6", "A new '!' cuts a partial frame: no reply to the cut frame, the new frame is answered", "2.1")
def truncated_frame(ctx: AsenaTester):
    data = b"!INF_RA" + b"!INF|4961\r"
    replies, _ = ctx.replies_before_marker(data)
    c = Checks()
    c.expect([r.name for r in replies] == ["INF"], f"{show(data)} -> {[str(r) for r in replies]}",
             "the INF reply only")
    return c.verdict()


@clause("ASENA-2.7", "Frames up to 256 bytes are read; a longer one is refused once (BAD_FRAME) and the "
        "pump stays in step", "2.1")
def frame_length_limit(ctx: AsenaTester):
    c = Checks()
    # exactly MAX_FRAME_BYTES: '!' + text + '|' + 4 + CR
    text = "INF^" + "X" * (a.MAX_FRAME_BYTES - 7 - 4)
    data = with_crc(text)
    c.require(len(data) == a.MAX_FRAME_BYTES, f"built a {len(data)}-byte frame")
    replies, _ = ctx.replies_before_marker(data)
    c.expect(len(replies) == 1 and replies[0].fields[:3] == ("ERROR", "INF", "BAD_ARGUMENT"),
             f"a {len(data)}-byte INF^XXX... frame -> {[str(r) for r in replies]}",
             "read whole: ERROR^INF^BAD_ARGUMENT")
    data = b"!" + b"A" * 300 + b"|0000\r"
    replies, marker = ctx.replies_before_marker(data)
    expect_one_error(c, data, replies, "?", "BAD_FRAME")
    c.expect(marker.name == "INST_SERIALNO", f"the next frame answered: {marker}")
    return c.verdict()


@clause("ASENA-2.8", "Garbage is skipped: intact frames are recovered, and after 4 KiB of random bytes "
        "the pump answers the next request correctly", "2.1")
def garbage_skipped(ctx: AsenaTester):
    c = Checks()
    serial_reply = ctx.q("INST_SERIALNO")
    junk = bytes(b for b in random.Random(7).randbytes(600) if b not in (0x21, 0x1B))
    replies, marker = ctx.replies_before_marker(junk + frame("INF"))
    c.expect([r.name for r in replies] == ["INF"],
             f"{len(junk)} bytes without '!' then INF -> replies {[r.name for r in replies]}", "INF only")
    noise = random.Random(11).randbytes(4096)
    replies, marker = ctx.replies_before_marker(noise + ESC, timeout_s=3.0)
    kinds = {error_kind(r) for r in replies}
    c.expect(kinds <= {"BAD_CRC", "BAD_FRAME"},
             f"4096 random bytes ({noise.count(b'!')} of them '!') -> {len(replies)} error replies, "
             f"codes {sorted(k or 'not an error' for k in kinds)}")
    c.expect(len(replies) <= noise.count(b"!"), "at most one reply per '!'")
    c.expect(marker.raw == serial_reply.raw, f"then INST_SERIALNO -> {marker}")
    return c.verdict()


@clause("ASENA-2.9", "Every single-bit error in a frame is refused: at most one error reply, never an "
        "answer to the damaged frame", "2.2")
def single_bit_errors(ctx: AsenaTester):
    c = Checks()
    base = b"!INF|4961\r"
    counts = {"no reply": 0, "BAD_CRC": 0, "BAD_FRAME": 0}
    for i in range(len(base)):
        for bit in range(8):
            damaged = bytearray(base)
            damaged[i] ^= 1 << bit
            replies, _ = ctx.replies_before_marker(bytes(damaged))
            what = f"{show(bytes(damaged))} (byte {i} bit {bit})"
            if len(replies) > 1 or any(error_kind(r) not in ("BAD_CRC", "BAD_FRAME") for r in replies):
                c.expect(False, f"{what} -> {[str(r) for r in replies]}")
            else:
                counts[error_kind(replies[0]) if replies else "no reply"] += 1
    c.note(f"{len(base) * 8} damaged copies of {show(base)}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return c.verdict()


# ===== 3 Conversation and timing ===================================================================
@clause("ASENA-3.1", "Each reply arrives within the host's 0.5 s allowance (REPLY_TIMEOUT_S)", "3")
def reply_time(ctx: AsenaTester):
    latencies = []
    for i in range(20):
        latencies.append(ctx.q(QUERIES[i % len(QUERIES)]).latency_s)
    c = Checks()
    worst = max(latencies)
    c.expect(worst <= a.REPLY_TIMEOUT_S,
             f"20 requests: median {statistics.median(latencies) * 1000:.1f} ms, max {worst * 1000:.1f} ms "
             f"(allowance {a.REPLY_TIMEOUT_S * 1000:.0f} ms)")
    return c.verdict()


@clause("ASENA-3.2", "The pump never speaks unprompted", "3")
def never_unprompted(ctx: AsenaTester):
    ctx.release_remote()         # no keep-alives needed while listening
    listen_s = max(0.5, ctx.wall(2.0))
    got = ctx.drain(0.0)
    ctx.sleep(listen_s)
    got += ctx.drain(0.0)
    c = Checks()
    c.expect(not got, f"listened {listen_s:.2f} s ({listen_s * ctx.speed:.1f} s of device time): "
             f"{len(got)} bytes {show(got) if got else ''}")
    return c.verdict()


@clause("ASENA-3.3", "Exactly one reply per command, in order (five commands in one write)", "3")
def one_reply_each(ctx: AsenaTester):
    names = ["COMMS_PROTOCOL", "INF_RATE", "NO_SUCH_COMMAND", "ALARM", "INF"]
    data = b"".join(frame(n) for n in names)
    replies, _ = ctx.replies_before_marker(data)
    got = [r.fields[1] if r.name == "ERROR" else r.name for r in replies]
    c = Checks()
    c.expect(got == names, f"sent {names} at once -> replies for {got}")
    return c.verdict()


@clause("ASENA-3.4", "REMOTE_CTRL^ENABLED^<CRC of the serial number> takes remote control", "3")
def remote_key(ctx: AsenaTester):
    c = Checks()
    key = ctx.need_key()
    c.note(f"serial {ctx.serial} -> key {key}")
    ctx.release_remote()
    reply = ctx.take_remote()
    c.expect(reply.fields[:2] == ("REMOTE_CTRL", "ENABLED"), f"REMOTE_CTRL^ENABLED^{key} -> {reply}")
    reply = ctx.set_rate("2.00")
    c.expect(reply.name == "INF_RATE", f"then a remote command INF_RATE^2.00^ml/h -> {reply}")
    return c.verdict()


@clause("ASENA-3.5", "Keep-alive watchdog: without REMOTE_CTRL keep-alives for COMMS_RESPONSE_MAX the pump "
        "leaves remote control, raises AL_COMTO and stops; queries and REMOTE_CFG do not feed it; "
        "retaking remote control acknowledges AL_COMTO", "3", timeout_s=120)
def keepalive_watchdog(ctx: AsenaTester):
    c = Checks()
    if not ctx.watchdog_ms:
        raise ClauseFailed("COMMS_RESPONSE_MAX gave no watchdog time")
    watchdog_s = ctx.watchdog_ms / 1000
    wall_s = ctx.wall(watchdog_s)
    if wall_s > ctx.max_wait_s:
        raise NotApplicable(f"the watchdog ({ctx.watchdog_ms} ms) would take {wall_s:.0f} s here, more than "
                            f"the {ctx.max_wait_s:g} s allowed (max_wait_s)")
    key = ctx.need_key()
    ctx.take_remote()
    c.require(ctx.alarm() == "AL_NOALM", "no alarm before the test")
    ctx.set_rate("2.00")
    c.require(ctx.q("INF_START").name == "INF_START", "INF_START at 2.00 ml/h")
    try:
        ctx.keep_alive()
        t0 = time.monotonic()                    # the last keep-alive
        ctx.keepalive_enabled = False
        slack_wall_s = ctx.wall(ctx.tolerance_s) + WALL_JITTER_S
        poll_s = max(0.01, wall_s / 100)
        lost_at, cfg_sent = None, False
        give_up_s = wall_s + slack_wall_s + 0.2 * wall_s + 0.2     # a little past the latest accepted
        while time.monotonic() - t0 < give_up_s:
            if not cfg_sent and time.monotonic() - t0 > wall_s / 2:
                ctx.q("REMOTE_CFG", "ENABLED", key)   # must not feed the watchdog
                cfg_sent = True
            if ctx.alarm() == "AL_COMTO":
                lost_at = time.monotonic() - t0
                break
            ctx.sleep(poll_s)
        c.require(lost_at is not None, f"AL_COMTO within {give_up_s:.2f} s of the last "
                  f"keep-alive (watchdog {ctx.watchdog_ms} ms, speed {ctx.speed:g})")
        elapsed_device_s = lost_at * ctx.speed
        c.expect(lost_at >= wall_s - slack_wall_s - poll_s,
                 f"AL_COMTO {elapsed_device_s:.2f} s of device time after the last keep-alive "
                 f"(not before {watchdog_s - ctx.tolerance_s:.2f})")
        c.expect(lost_at <= wall_s + slack_wall_s + poll_s,
                 f"AL_COMTO no later than {watchdog_s + ctx.tolerance_s:.2f} s of device time "
                 f"(COMMS_RESPONSE_MAX {ctx.watchdog_ms} ms + tolerance)")
        fields = ctx.status()
        if fields[3] == "RUN":
            c.note("kept infusing after the loss (the pump's host-loss setting)")
        else:
            c.expect(fields[3] == "HLD" and fields[4] == "0.00", f"stopped: INF state {fields[3]} rate {fields[4]}")
        c.expect(fields[2] == "A", f"INF alarm flag {fields[2]}", "A")
        reply = ctx.set_rate("3.00")
        expect_error(c, "INF_RATE^3.00^ml/h after the loss", reply, "INF_RATE", "NOT_REMOTE")
        # retaking remote control acknowledges AL_COMTO
        ctx.keepalive_enabled = True
        ctx.take_remote()
        code = ctx.alarm()
        c.expect(code == "AL_NOALM", f"after REMOTE_CTRL^ENABLED^key ALARM -> {code}")
        if fields[3] != "RUN":
            state = ctx.state()
            c.expect(state == "HLD", f"still stopped until INF_START: state {state}")
        reply = ctx.set_rate("3.00")
        c.expect(reply.name == "INF_RATE", f"INF_RATE^3.00^ml/h accepted again -> {reply}")
    finally:
        ctx.keepalive_enabled = True
        ctx.stop_pump()
    return c.verdict()


@clause("ASENA-3.6", "REMOTE_CTRL^DISABLED releases remote control: no alarm, the pump keeps its state", "3",
        timeout_s=120)
def release_remote(ctx: AsenaTester):
    c = Checks()
    ctx.take_remote()
    ctx.set_rate("2.00")
    c.require(ctx.q("INF_START").name == "INF_START", "INF_START at 2.00 ml/h")
    try:
        reply = ctx.release_remote()
        expect_fields(c, "REMOTE_CTRL^DISABLED", reply, ("REMOTE_CTRL", "DISABLED"))
        state = ctx.state()
        c.expect(state == "RUN", f"keeps infusing: state {state}")
        expect_error(c, "INF_RATE^3.00^ml/h released", ctx.set_rate("3.00"), "INF_RATE", "NOT_REMOTE")
        wait_s = ctx.wall(ctx.watchdog_ms / 1000 + ctx.tolerance_s) + WALL_JITTER_S if ctx.watchdog_ms else None
        if wait_s is not None and wait_s <= ctx.max_wait_s:
            ctx.sleep(wait_s)
            code = ctx.alarm()
            c.expect(code == "AL_NOALM", f"{wait_s:.2f} s later (past the watchdog) ALARM -> {code}")
        else:
            c.note("no wait past the watchdog (longer than max_wait_s)")
    finally:
        ctx.stop_pump()
    return c.verdict()


# ===== 4 Commands ==================================================================================
@clause("ASENA-4.1", "INST_SERIALNO -> INST_SERIALNO^<serial>", "4")
def cmd_serial(ctx: AsenaTester):
    reply = ctx.q("INST_SERIALNO")
    c = Checks()
    f = reply.fields
    c.expect(len(f) == 2 and f[0] == "INST_SERIALNO" and f[1].strip() != "", f"INST_SERIALNO -> {reply}")
    return c.verdict()


@clause("ASENA-4.2", "COMMS_PROTOCOL -> COMMS_PROTOCOL^Asena Rev 2.1.5", "4")
def cmd_protocol(ctx: AsenaTester):
    c = Checks()
    expect_fields(c, "COMMS_PROTOCOL", ctx.q("COMMS_PROTOCOL"), ("COMMS_PROTOCOL", a.PROTOCOL_VERSION))
    return c.verdict()


@clause("ASENA-4.3", "COMMS_RESPONSE_MAX -> COMMS_RESPONSE_MAX^<watchdog ms>^ms", "4")
def cmd_response_max(ctx: AsenaTester):
    reply = ctx.q("COMMS_RESPONSE_MAX")
    f = reply.fields
    c = Checks()
    ok = len(f) == 3 and f[0] == "COMMS_RESPONSE_MAX" and bool(UINT.fullmatch(f[1])) and f[2] == "ms"
    c.expect(ok, f"COMMS_RESPONSE_MAX -> {reply}")
    if ok:
        c.expect(int(f[1]) > 0, f"watchdog {f[1]} ms > 0 (a real GH reports 4000, so does the rig by default)")
    return c.verdict()


@clause("ASENA-4.4", "REMOTE_CTRL replies: ENABLED^****^PERMIT^0^ms (key masked) and DISABLED", "4")
def cmd_remote_ctrl(ctx: AsenaTester):
    c = Checks()
    reply = ctx.take_remote()
    f = reply.fields
    c.expect(len(f) == 6 and f[1:3] == ("ENABLED", "****") and bool(UINT.fullmatch(f[4])) and f[5] == "ms",
             f"REMOTE_CTRL^ENABLED^<key> -> {reply} (expected REMOTE_CTRL^ENABLED^****^<permission>^<n>^ms)")
    c.expect(f[3:4] == ("PERMIT",), f"permission field {f[3] if len(f) > 3 else None!r} (recorded PERMIT)")
    expect_fields(c, "REMOTE_CTRL^DISABLED", ctx.release_remote(), ("REMOTE_CTRL", "DISABLED"))
    ctx.take_remote()
    return c.verdict()


@clause("ASENA-4.5", "REMOTE_CFG replies have REMOTE_CTRL's layout; a wrong key gets BAD_KEY", "4")
def cmd_remote_cfg(ctx: AsenaTester):
    c = Checks()
    key = ctx.need_key()
    reply = ctx.q("REMOTE_CFG", "ENABLED", key)
    f = reply.fields
    c.expect(len(f) == 6 and f[:3] == ("REMOTE_CFG", "ENABLED", "****") and f[5] == "ms",
             f"REMOTE_CFG^ENABLED^{key} -> {reply}")
    expect_fields(c, "REMOTE_CFG^DISABLED", ctx.q("REMOTE_CFG", "DISABLED"), ("REMOTE_CFG", "DISABLED"))
    wrong = f"{int(key, 16) ^ 0x0101:04X}"
    expect_error(c, f"REMOTE_CFG^ENABLED^{wrong}", ctx.q("REMOTE_CFG", "ENABLED", wrong), "REMOTE_CFG", "BAD_KEY")
    return c.verdict()


@clause("ASENA-4.6", "INF_RATE (query) -> INF_RATE^<rate, 2 decimals>^ml/h", "4")
def cmd_rate_query(ctx: AsenaTester):
    reply = ctx.q("INF_RATE")
    f = reply.fields
    c = Checks()
    c.expect(len(f) == 3 and f[0] == "INF_RATE" and bool(RATE_2DP.fullmatch(f[1])) and f[2] == "ml/h",
             f"INF_RATE -> {reply}")
    return c.verdict()


@clause("ASENA-4.7", "INF_RATE set: any number of decimals accepted (12, 12.0), rounded half-up to 0.01, "
        "the reply and the read-back carry the rate taken with 2 decimals", "4.1")
def cmd_rate_set(ctx: AsenaTester):
    c = Checks()
    ctx.take_remote()
    for sent, taken in (("12", "12.00"), ("12.0", "12.00"), ("3.456", "3.46"), ("0.095", "0.10"),
                        ("7.5", "7.50"), ("3.50", "3.50")):
        expect_fields(c, f"INF_RATE^{sent}^ml/h", ctx.set_rate(sent), ("INF_RATE", taken, "ml/h"))
        now = ctx.rate()
        c.expect(now == taken, f"read back {now}")
    return c.verdict()


@clause("ASENA-4.8", "The accepted range is 0.1 ml/h to INF_RATE_MAX_SYRINGE, both ends included", "4.1")
def cmd_rate_range(ctx: AsenaTester):
    c = Checks()
    reply = ctx.q("INF_RATE_MAX_SYRINGE")
    c.require(len(reply.fields) == 3 and RATE_2DP.fullmatch(reply.fields[1]) is not None,
              f"INF_RATE_MAX_SYRINGE -> {reply}")
    top = reply.fields[1]
    ctx.take_remote()
    expect_fields(c, "INF_RATE^0.1^ml/h", ctx.set_rate("0.1"), ("INF_RATE", "0.10", "ml/h"))
    expect_fields(c, f"INF_RATE^{top}^ml/h", ctx.set_rate(top), ("INF_RATE", top, "ml/h"))
    ctx.set_rate("2.00")
    return c.verdict()


@clause("ASENA-4.9", "INF_START / INF_STOP: echo replies; INF shows RUN at the programmed rate, a rate set "
        "while running acts at once, then HLD at 0.00; INF_STOP is idempotent", "4")
def cmd_start_stop(ctx: AsenaTester):
    c = Checks()
    ctx.take_remote()
    ctx.set_rate("2.00")
    try:
        expect_fields(c, "INF_START", ctx.q("INF_START"), ("INF_START",))
        f = ctx.status()
        c.expect(f[3] == "RUN" and f[4] == "2.00", f"INF state {f[3]} rate {f[4]}", "RUN 2.00")
        ctx.set_rate("3.00")
        f = ctx.status()
        c.expect(f[3] == "RUN" and f[4] == "3.00", f"after INF_RATE^3.00^ml/h: state {f[3]} rate {f[4]}")
        log_id = f[13]
        expect_fields(c, "INF_STOP", ctx.q("INF_STOP"), ("INF_STOP",))
        f = ctx.status()
        c.expect(f[3] == "HLD" and f[4] == "0.00", f"INF state {f[3]} rate {f[4]}", "HLD 0.00")
        c.note(f"log id {log_id} -> {f[13]}")
        expect_fields(c, "INF_STOP again", ctx.q("INF_STOP"), ("INF_STOP",))
        state = ctx.state()
        c.expect(state == "HLD", f"state {state}")
    finally:
        ctx.stop_pump()
    return c.verdict()


@clause("ASENA-4.10", "INF_VI -> INF_VI^<ml, 3 decimals>^ml, growing while infusing and equal to the INF "
        "volume field; INF_VI_CLEAR -> INF_VI_CLEAR, volume back to 0.000", "4", timeout_s=90)
def cmd_volume(ctx: AsenaTester):
    c = Checks()
    reply = ctx.q("INF_VI")
    f = reply.fields
    c.expect(len(f) == 3 and f[0] == "INF_VI" and bool(VOLUME_3DP.fullmatch(f[1])) and f[2] == "ml",
             f"INF_VI -> {reply}")
    ctx.take_remote()
    ctx.q("INF_STOP")
    expect_fields(c, "INF_VI_CLEAR", ctx.q("INF_VI_CLEAR"), ("INF_VI_CLEAR",))
    expect_fields(c, "INF_VI", ctx.q("INF_VI"), ("INF_VI", "0.000", "ml"))
    ctx.set_rate("300")      # 0.083 ml/s, well away from the near-empty warning
    try:
        ctx.q("INF_START")
        ctx.sleep(ctx.wall(3.0))
    finally:
        ctx.q("INF_STOP")
    vi = ctx.q("INF_VI").fields
    status = ctx.status()
    grew = len(vi) == 3 and VOLUME_3DP.fullmatch(vi[1]) is not None and float(vi[1]) > 0
    c.expect(grew, f"after 3 s of device time at 300 ml/h: INF_VI {vi[1:2]}")
    c.expect(grew and status[7] == vi[1], f"INF volume field {status[7]} = INF_VI")
    expect_fields(c, "INF_VI_CLEAR", ctx.q("INF_VI_CLEAR"), ("INF_VI_CLEAR",))
    expect_fields(c, "INF_VI", ctx.q("INF_VI"), ("INF_VI", "0.000", "ml"))
    ctx.set_rate("2.00")
    return c.verdict()


@clause("ASENA-4.11", "SYRINGE_STATUS -> SYRINGE_STATUS^<brand>^<size, 3 characters>^<CONF|NONE>", "4")
def cmd_syringe(ctx: AsenaTester):
    reply = ctx.q("SYRINGE_STATUS")
    f = reply.fields
    c = Checks()
    ok = len(f) == 4 and f[0] == "SYRINGE_STATUS" and re.fullmatch(r"[ 0-9]{2}[0-9]", f[2]) is not None \
        and f[3] in ("CONF", "NONE") and f[2].strip() == f[2].lstrip()
    c.expect(ok, f"SYRINGE_STATUS -> {reply}")
    if ok and f[3] == "NONE":
        c.expect(f[1] == "" and int(f[2]) == 0, "no syringe: empty brand and size 0")
    return c.verdict()


@clause("ASENA-4.12", "INF_RATE_MAX_SYRINGE -> INF_RATE_MAX_SYRINGE^<ml/h, 2 decimals>^ml/h, the limit "
        "for the syringe in place", "4.1")
def cmd_rate_max(ctx: AsenaTester):
    reply = ctx.q("INF_RATE_MAX_SYRINGE")
    f = reply.fields
    c = Checks()
    ok = len(f) == 3 and f[0] == "INF_RATE_MAX_SYRINGE" and bool(RATE_2DP.fullmatch(f[1])) and f[2] == "ml/h"
    c.expect(ok, f"INF_RATE_MAX_SYRINGE -> {reply}")
    syringe = ctx.q("SYRINGE_STATUS").fields
    if ok and len(syringe) == 4 and syringe[2].strip().isdigit():
        size = int(syringe[2])
        limit = a.RATE_MAX_BY_SYRINGE_ML.get(size)
        if limit is not None:
            c.expect(float(f[1]) == limit, f"{size} ml syringe: limit {f[1]} (spec table {limit:.2f})")
    return c.verdict()


@clause("ASENA-4.13", "Commands that take no arguments refuse extra fields with BAD_ARGUMENT (and do nothing)",
        "4")
def no_arg_commands(ctx: AsenaTester):
    c = Checks()
    for name in ("INST_SERIALNO", "COMMS_PROTOCOL", "COMMS_RESPONSE_MAX", "INF", "INF_VI",
                 "SYRINGE_STATUS", "INF_RATE_MAX_SYRINGE", "ALARM"):
        expect_error(c, f"{name}^1", ctx.q(name, "1"), name, "BAD_ARGUMENT")
    ctx.take_remote()
    ctx.q("INF_STOP")
    for name in ("INF_START", "INF_STOP", "INF_VI_CLEAR"):
        expect_error(c, f"{name}^1", ctx.q(name, "1"), name, "BAD_ARGUMENT")
    state = ctx.state()
    c.expect(state != "RUN", f"state {state} (INF_START^1 did not start)")
    return c.verdict()


@clause("ASENA-4.14", "Commands of other drivers (INF_VTBI, INF_BOLUS, REMQUERY) get UNKNOWN_COMMAND", "4")
def unimplemented_commands(ctx: AsenaTester):
    c = Checks()
    for name in ("INF_VTBI", "INF_BOLUS", "REMQUERY"):
        expect_error(c, name, ctx.q(name), name, "UNKNOWN_COMMAND")
    return c.verdict()


@clause("ASENA-4.15", "Numbers on the wire: plain decimals only (+5, 5e1, nan, ' 5', 1,5 ... are "
        "BAD_ARGUMENT); a sign is read, so -1 is OUT_OF_RANGE", "4.2")
def wire_numbers(ctx: AsenaTester):
    c = Checks()
    ctx.take_remote()
    ctx.set_rate("2.00")
    for text in ("+5", "5e1", "nan", "inf", " 5", "5 ", "1,5", "0x10", "", "1.2.3", "1234567890", "5..5"):
        expect_error(c, f"INF_RATE^{text}^ml/h", ctx.set_rate(text), "INF_RATE", "BAD_ARGUMENT")
    for text in ("-1", "-0.5"):
        expect_error(c, f"INF_RATE^{text}^ml/h", ctx.set_rate(text), "INF_RATE", "OUT_OF_RANGE")
    expect_rate_unchanged(c, ctx, "2.00", "the refused numbers")
    return c.verdict()


# ===== 5 Replies ====================================================================================
@clause("ASENA-5.1", "INF status reply: 14 fields serial^A|-^SET|RUN|HLD^rate^ml/h^drug^volume^ml^"
        "pressure^mmHg^HH:MM:SS|24+^EVENT^log id, consistent with ALARM", "5.1")
def status_reply(ctx: AsenaTester):
    reply = ctx.q("INF")
    f = reply.fields
    c = Checks()
    c.require(f[0] == "INF" and len(f) == 14, f"INF -> {reply} ({len(f)} fields)")
    c.expect(f[1] == ctx.serial, f"serial {f[1]!r} (INST_SERIALNO {ctx.serial!r})")
    c.expect(f[2] in ("A", "-"), f"alarm flag {f[2]!r}")
    c.expect(f[3] in STATES, f"state {f[3]!r}")
    c.expect(bool(RATE_2DP.fullmatch(f[4])) and f[5] == "ml/h", f"rate {f[4]!r} {f[5]!r}")
    c.expect(f[3] == "RUN" or f[4] == "0.00", f"rate {f[4]} while {f[3]}", "0.00 unless RUN")
    c.expect(bool(VOLUME_3DP.fullmatch(f[7])) and f[8] == "ml", f"volume {f[7]!r} {f[8]!r}")
    c.expect(bool(PRESSURE_2DP.fullmatch(f[9])) and f[10] == "mmHg", f"pressure {f[9]!r} {f[10]!r}")
    c.expect(bool(TIME_LEFT.fullmatch(f[11])), f"time left {f[11]!r}")
    c.expect(f[12] == "EVENT" and bool(UINT.fullmatch(f[13])), f"log {f[12]!r} {f[13]!r}")
    code = ctx.alarm()
    c.expect((f[2] == "A") == (code != "AL_NOALM"), f"flag {f[2]} with ALARM {code}")
    c.note(f"drug {f[6]!r}")
    return c.verdict()


@clause("ASENA-5.2", "ALARM -> ALARM^<code>^<text>^<extra> with the spec's code and text; no alarm: "
        "ALARM^AL_NOALM^ ^ ", "5.2")
def alarm_reply(ctx: AsenaTester):
    reply = ctx.q("ALARM")
    f = reply.fields
    c = Checks()
    c.require(len(f) == 4 and f[0] == "ALARM", f"ALARM -> {reply}")
    c.expect(f[1] in ALARM_TEXTS, f"code {f[1]!r}")
    if f[1] in ALARM_TEXTS:
        c.expect(f[2] == ALARM_TEXTS[f[1]], f"text {f[2]!r} (spec {ALARM_TEXTS[f[1]]!r})")
    if f[1] == "AL_NOALM":
        c.expect(f[3] == " ", f"extra {f[3]!r}")
    return c.verdict()


# ===== 6 Errors ======================================================================================
@clause("ASENA-6.1", "A frame whose CRC does not match gets ERROR^?^BAD_CRC^<text>", "6")
def error_bad_crc(ctx: AsenaTester):
    c = Checks()
    for data in (with_crc("INF", "0000"), with_crc("INST_SERIALNO", f"{a.crc16(b'INST_SERIALNO') ^ 1:04X}"),
                 with_crc("ALARM", "FFFF")):
        replies, _ = ctx.replies_before_marker(data, marker="COMMS_PROTOCOL")
        expect_one_error(c, data, replies, "?", "BAD_CRC")
    return c.verdict()


@clause("ASENA-6.2", "A malformed frame (no '|', 3 or 5 CRC digits, a control byte, an empty name) gets "
        "ERROR^?^BAD_FRAME^<text>", "6")
def error_bad_frame(ctx: AsenaTester):
    c = Checks()
    cases = (b"!INF\r", b"!INF|496\r", b"!INF|49610\r", with_crc("IN\x7fF"), with_crc("IN\x01F"),
             with_crc(""), with_crc("^INF"))
    for data in cases:
        replies, _ = ctx.replies_before_marker(data, marker="COMMS_PROTOCOL")
        expect_one_error(c, data, replies, "?", "BAD_FRAME")
    return c.verdict()


@clause("ASENA-6.3", "An unknown command gets ERROR^<name>^UNKNOWN_COMMAND (names over 32 characters: ?)", "6")
def error_unknown(ctx: AsenaTester):
    c = Checks()
    expect_error(c, "FOO", ctx.q("FOO"), "FOO", "UNKNOWN_COMMAND")
    long_name = "X" * 40
    expect_error(c, "a 40-character name", ctx.q(long_name), "?", "UNKNOWN_COMMAND")
    return c.verdict()


@clause("ASENA-6.4", "Wrong fields, not a number, a wrong unit or a missing key get "
        "ERROR^<name>^BAD_ARGUMENT, and change nothing", "6")
def error_bad_argument(ctx: AsenaTester):
    c = Checks()
    ctx.take_remote()
    ctx.set_rate("2.00")
    for fields in (("INF_RATE", "5"), ("INF_RATE", "5", "ml/min"), ("INF_RATE", "abc", "ml/h"),
                   ("INF_RATE", "5", "ml/h", "x"), ("REMOTE_CTRL", "ENABLED"), ("REMOTE_CTRL", "FOO", "3CC1"),
                   ("REMOTE_CFG", "ENABLED")):
        expect_error(c, "^".join(fields), ctx.request(fields), fields[0], "BAD_ARGUMENT")
    expect_rate_unchanged(c, ctx, "2.00", "the refused commands")
    return c.verdict()


@clause("ASENA-6.5", "A rate outside 0.1..INF_RATE_MAX_SYRINGE gets ERROR^INF_RATE^OUT_OF_RANGE and is not "
        "clamped: the rate read back is unchanged", "6")
def error_out_of_range(ctx: AsenaTester):
    c = Checks()
    top = ctx.q("INF_RATE_MAX_SYRINGE").fields
    c.require(len(top) == 3 and RATE_2DP.fullmatch(top[1]) is not None, f"INF_RATE_MAX_SYRINGE -> {top}")
    above = f"{float(top[1]) + 0.01:.2f}"
    ctx.take_remote()
    ctx.set_rate("2.00")
    for text in ("5000", above, "0", "0.00", "0.04", "0.094"):
        expect_error(c, f"INF_RATE^{text}^ml/h", ctx.set_rate(text), "INF_RATE", "OUT_OF_RANGE")
        expect_rate_unchanged(c, ctx, "2.00", f"INF_RATE^{text}")
    return c.verdict()


@clause("ASENA-6.6", "Without remote control, remote commands get ERROR^<name>^NOT_REMOTE and change "
        "nothing; queries are answered", "6")
def error_not_remote(ctx: AsenaTester):
    c = Checks()
    ctx.take_remote()
    ctx.q("INF_STOP")
    ctx.set_rate("2.00")
    ctx.release_remote()
    for fields in (("INF_RATE", "2.50", "ml/h"), ("INF_START",), ("INF_STOP",), ("INF_VI_CLEAR",)):
        expect_error(c, "^".join(fields), ctx.request(fields), fields[0], "NOT_REMOTE")
    expect_rate_unchanged(c, ctx, "2.00", "the refused commands")
    state = ctx.state()
    c.expect(state != "RUN", f"state {state} (not started)")
    c.expect(ctx.q("ALARM").name == "ALARM", "ALARM answered")
    return c.verdict()


@clause("ASENA-6.7", "A wrong remote-control key gets ERROR^REMOTE_CTRL^BAD_KEY and leaves the remote state "
        "unchanged", "6")
def error_bad_key(ctx: AsenaTester):
    c = Checks()
    key = ctx.need_key()
    wrong = f"{int(key, 16) ^ 0x0101:04X}"
    ctx.release_remote()
    expect_error(c, f"REMOTE_CTRL^ENABLED^{wrong}", ctx.q("REMOTE_CTRL", "ENABLED", wrong), "REMOTE_CTRL", "BAD_KEY")
    expect_error(c, "then INF_START", ctx.q("INF_START"), "INF_START", "NOT_REMOTE")
    ctx.take_remote()
    expect_error(c, f"in remote control: REMOTE_CTRL^ENABLED^{wrong}", ctx.q("REMOTE_CTRL", "ENABLED", wrong),
                 "REMOTE_CTRL", "BAD_KEY")
    reply = ctx.set_rate("2.00")
    c.expect(reply.name == "INF_RATE", f"still in remote control: INF_RATE^2.00^ml/h -> {reply}")
    return c.verdict()


@clause("ASENA-6.8", "INF_START while a stopping alarm is active gets ERROR^INF_START^ALARM_ACTIVE", "6")
def error_alarm_active(ctx: AsenaTester):
    code = ctx.alarm()
    if code not in STOPPING_ALARM_CODES:
        return not_applicable(f"needs a stopping alarm (occlusion, empty, fault), which the wire cannot "
                              f"cause; ALARM -> {code}")
    c = Checks()
    ctx.take_remote()
    expect_error(c, f"INF_START with {code}", ctx.q("INF_START"), "INF_START", "ALARM_ACTIVE")
    return c.verdict()


@clause("ASENA-6.9", "INF_START without a confirmed syringe gets ERROR^INF_START^NO_SYRINGE", "6")
def error_no_syringe(ctx: AsenaTester):
    f = ctx.q("SYRINGE_STATUS").fields
    if len(f) != 4 or f[3] != "NONE":
        return not_applicable(f"needs a pump without a syringe; SYRINGE_STATUS -> {'^'.join(f)}")
    c = Checks()
    ctx.take_remote()
    expect_error(c, "INF_START without a syringe", ctx.q("INF_START"), "INF_START", "NO_SYRINGE")
    return c.verdict()


# ===== 7 Project extensions ============================================================================
@clause("ASENA-7.1", "INF_CONC -> INF_CONC^<mg/ml, 3 decimals>^mg/ml, > 0 (a pump without the extension: n/a)",
        "7")
def ext_concentration(ctx: AsenaTester):
    reply = ctx.q("INF_CONC")
    if error_kind(reply) == "UNKNOWN_COMMAND":
        return not_applicable(f"INF_CONC -> {reply}: the pump does not have the project's extension "
                              f"(as a real GH, or the rig's gh dialect); a host takes the concentration "
                              f"from its configuration")
    f = reply.fields
    c = Checks()
    ok = len(f) == 3 and f[0] == "INF_CONC" and VOLUME_3DP.fullmatch(f[1]) is not None and f[2] == "mg/ml"
    c.expect(ok and float(f[1]) > 0, f"INF_CONC -> {reply}")
    return c.verdict()


@clause("ASENA-7.2", "ALARM_ACK needs remote control and answers ALARM_ACK (a pump without the extension: n/a)",
        "7")
def ext_alarm_ack(ctx: AsenaTester):
    ctx.release_remote()
    reply = ctx.q("ALARM_ACK")
    if error_kind(reply) == "UNKNOWN_COMMAND":
        return not_applicable(f"ALARM_ACK -> {reply}: the pump does not have the project's extension "
                              f"(as a real GH, or the rig's gh dialect); alarms are acknowledged at the pump")
    c = Checks()
    expect_error(c, "ALARM_ACK released", reply, "ALARM_ACK", "NOT_REMOTE")
    ctx.take_remote()
    expect_fields(c, "ALARM_ACK", ctx.q("ALARM_ACK"), ("ALARM_ACK",))
    c.expect(ctx.q("ALARM").name == "ALARM", "ALARM answered after it")
    return c.verdict()
