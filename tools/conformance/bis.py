"""Conformance clauses for a BIS monitor's serial face (protocol/spec/bis.md), binary or ASCII mode.

The tester is a host on the monitor's serial line and nothing else: it sends
bytes and reads bytes. It frames what it reads with its own small splitter
(so a frame the project's decoder would silently skip is evidence here) and
uses protocol/ only for constants, the checksum, encoders for its requests,
and the fixed layouts of message bodies. It never imports emulators/, so the
same suite runs against `hil bis-monitor`, the rig, or a real monitor.

Clause ids follow the spec's `##` sections: 1 ASCII mode (1.1 Physical
layer, 1.2 Host commands, 1.3 Records, 1.4 Timing), 2 Binary mode (2.1
Physical layer, 2.2 Frame, 2.3 DATA payload, 2.4 Host to monitor, 2.5
Monitor to host, 2.6 Timing and error behaviour, 2.7 Receiving), 3 Status
bits and artifact masks, 4 The emulated monitor's project choices. A monitor
speaks one mode: the other mode's clauses are n/a.

Which mode: `Target.options["bis_mode"]` (`--bis-mode`), else the endpoints'
`bis_mode`; the port: `Target.port`, else the endpoints' `bis`.

Time: the monitor's clock is simulation time on the rig. Every wait is
`device seconds / speed` (`target_speed`: --speed, else the endpoints, else
1) plus a wall-clock allowance. Options (`Target.options`):
- `wall_jitter_s` (default 0.1): wall-clock allowance added to waits and to
  timing tolerances (scheduling, the line);
- `reply_timeout_s` (default 0.5, + jitter): how long a reply (ACK/NAK,
  REVISION_INFO, VERSION, headers) may take;
- `ascii_period_s`: the data period the ASCII device is set to (5, or the
  project's 1). Without it the tester learns it at start-up from two data
  lines, and BIS-1.13 accepts 5 or 1.
Periodic timing is checked as the mean interval over a run of samples long
enough to span about a wall second: within 10 % of period / speed, plus
2 x jitter / (samples - 1).
"""
from __future__ import annotations

import math
import random
import re
import struct
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime

from protocol import bis_ascii as ba
from protocol import bis_binary as bb
from protocol.bis_binary import FrameType, MessageId
from protocol.links import BIS_ASCII_BAUD, BIS_BINARY_BAUD, open_serial
from tools.conformance import (
    Checks, ClauseContext, ClauseFailed, Suite, Target, TargetError, not_applicable, target_speed,
)

MODES = ("binary", "ascii")
DEFAULT_WALL_JITTER_S = 0.1
REPLY_TIMEOUT_S = 0.5            # ACK/NAK, REVISION_INFO, VERSION, headers: wall seconds (+ jitter)
READ_SLICE_S = 0.005
STUCK_S = 0.3                    # a frame candidate waiting this long for its bytes is given up
TIMING_TOLERANCE = 0.10          # relative, on the mean interval
SPEC_ASCII_PERIODS_S = (5, 1)    # 5 s (drivers), 1 s (project)
SEQ_MODULO = 65536
FIRST_HOST_SEQ = 0x1201          # host frame seqs with two different bytes: byte order shows
UNKNOWN_MESSAGE_ID = 4242
ASCII_COMMANDS = b"CVDUEeNnZzXx"
NUL, CRLF = b"\x00", b"\r\n"
TIME_RE = re.compile(r"\d\d/\d\d/\d{4} \d\d:\d\d:\d\d")
DECIMAL1_RE = re.compile(r"-?\d+\.\d")
INT_RE = re.compile(r"-?\d+")
REVISION_RE = re.compile(r"\d+(\.\d+)?")

# Binary trend block: (raw field, name, unit divisor, high limit in raw units); low limit 0.
TREND_RANGES = (("sr_deci_pct", "SR", 10, 1000), ("sef95_centi_hz", "SEF", 100, 3000),
                ("bis_deci", "BIS", 10, 1000), ("bis_alt_deci", "BIS alt", 10, 1000),
                ("bis_alt2_deci", "BIS alt2", 10, 1000), ("totpow_centi_db", "TOTPOW", 100, 10000),
                ("emglow_centi_db", "EMGLOW", 100, 10000), ("sqi_deci_pct", "SQI", 10, 1000))
# ASCII channel fields, in block order: (wire prefix, kind, high limit); low limit 0.
ASCII_CHANNEL = (("SR", "value", 100), ("SEF", "value", 30), ("BISBIT", "hex4", None), ("BIS", "value", 100),
                 ("TOTPOW", "value", 100), ("EMGLOW", "value", 100), ("SQI", "value", 100),
                 ("IMPED", "int", ba.IMPEDANCE_INVALID_KOHM), ("ARTF", "hex8", None))
CHANNEL_LABELS = ("Ch. 1", "Ch. 2", "Ch. 12")
NO_SENSOR_MASK = 0x06001000


def hexdump(data: bytes, limit: int = 40) -> str:
    text = data[:limit].hex(" ")
    return text + (f" ... ({len(data)} bytes)" if len(data) > limit else "")


def show(data: bytes, limit: int = 60) -> str:
    """ASCII bytes readably: NUL as <NUL>, CR <CR>, LF <LF>, others <xNN>."""
    names = {0: "<NUL>", 13: "<CR>", 10: "<LF>"}
    text = "".join(names.get(b, chr(b) if 0x20 <= b <= 0x7E else f"<x{b:02X}>") for b in data)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def message_name(message_id: int) -> str:
    try:
        return MessageId(message_id).name
    except ValueError:
        return str(message_id)


# ===== binary frames as received ====================================================================
@dataclass(frozen=True)
class Frame:
    """One frame from the monitor whose checksum matched, as received, and when (monotonic s)."""

    raw: bytes
    t: float

    def _u16(self, offset: int) -> int:
        return struct.unpack_from("<H", self.raw, offset)[0]

    @property
    def seq(self) -> int:
        return self._u16(2)

    @property
    def length(self) -> int:
        return self._u16(4)

    @property
    def ftype(self) -> int:
        return self._u16(6)

    @property
    def payload(self) -> bytes:
        return self.raw[8:-2]

    @property
    def is_reply(self) -> bool:
        return self.ftype in (FrameType.ACK, FrameType.NAK)

    @property
    def is_data(self) -> bool:
        return self.ftype == FrameType.DATA and len(self.payload) >= bb.PAYLOAD_HEADER_SIZE

    @property
    def header(self) -> tuple[int, int, int, int]:
        """(routing id, message id, message sequence, data length); zeros if no DATA header."""
        return struct.unpack_from("<IIHH", self.payload) if self.is_data else (0, 0, 0, 0)

    @property
    def routing(self) -> int:
        return self.header[0]

    @property
    def message_id(self) -> int:
        return self.header[1]

    @property
    def msg_seq(self) -> int:
        return self.header[2]

    @property
    def data_length(self) -> int:
        return self.header[3]

    @property
    def data(self) -> bytes:
        return self.payload[bb.PAYLOAD_HEADER_SIZE:]

    def is_message(self, message_id: int) -> bool:
        return self.is_data and self.message_id == message_id

    def problems(self) -> list[str]:
        out = []
        if self.ftype not in (FrameType.DATA, FrameType.ACK, FrameType.NAK):
            out.append(f"type field {self.ftype} (bytes {self.raw[6]:02x} {self.raw[7]:02x}) is not "
                       f"1 DATA, 2 ACK or 3 NAK as a little-endian u16")
        if self.is_reply and self.length:
            out.append(f"{FrameType(self.ftype).name} carries {self.length} payload bytes (expected none)")
        if self.ftype == FrameType.DATA and self.length < bb.PAYLOAD_HEADER_SIZE:
            out.append(f"DATA payload of {self.length} bytes, shorter than its 12-byte header")
        return out

    def __str__(self) -> str:
        if self.is_reply:
            return f"{FrameType(self.ftype).name} seq 0x{self.seq:04x}"
        if self.is_data:
            return (f"DATA seq {self.seq} {message_name(self.message_id)} (routing {self.routing}, "
                    f"msg seq {self.msg_seq}, {self.data_length} data bytes)")
        return f"type {self.ftype} seq {self.seq} ({self.length} payload bytes)"


@dataclass(frozen=True)
class BadCandidate:
    raw: bytes
    why: str

    def __str__(self) -> str:
        return f"{self.why}: {hexdump(self.raw, 24)}"


def checksum_diagnosis(buf: bytes, n: int) -> str:
    """Why a candidate's checksum failed; names a nearby extent that would fit (a wrong length)."""
    sent = struct.unpack_from("<H", buf, 8 + n)[0]
    text = f"checksum {sent:04x} in the frame, the 16-bit sum gives {bb.checksum(buf[2:8 + n]):04x}"
    for m in sorted(range(max(0, n - 8), n + 9), key=lambda m: abs(m - n)):
        if m != n and 10 + m <= len(buf) and bb.checksum(buf[2:8 + m]) == struct.unpack_from("<H", buf, 8 + m)[0]:
            return text + f" (the length field says {n}; the checksum fits a {m}-byte payload)"
    return text


# ===== ASCII records as received =====================================================================
@dataclass(frozen=True)
class Record:
    """One line from the monitor (up to and including LF), as received, and when."""

    raw: bytes          # from its NUL (or its first byte when there is none) to LF
    t: float
    stray: bytes = b""  # bytes before the NUL

    @property
    def text(self) -> str:
        body = self.raw[1:] if self.raw.startswith(NUL) else self.raw
        return body.rstrip(b"\n").rstrip(b"\r").decode("latin-1")

    @property
    def trailing_bar(self) -> bool:
        return self.text.endswith("|")

    @property
    def fields(self) -> list[str]:
        parts = self.text.split("|")
        if parts and parts[-1] == "":
            parts.pop()
        return parts

    @property
    def kind(self) -> str:
        head = self.fields[0].strip() if self.fields else ""
        return "data" if TIME_RE.fullmatch(head) else head

    def problems(self) -> list[str]:
        out = []
        if self.stray:
            out.append(f"{len(self.stray)} bytes before the NUL ({show(self.stray, 30)})")
        if not self.raw.startswith(NUL):
            out.append("does not start with NUL")
        if NUL in self.raw[1:]:
            out.append("a NUL inside the record")
        if not self.raw.endswith(CRLF):
            out.append("does not end with CR LF")
        body = self.raw[1:-2] if self.raw.startswith(NUL) and self.raw.endswith(CRLF) else self.raw
        bad = sorted({b for b in body if b >= 0x80 or (b < 0x20 and b != 0)})
        if bad:
            out.append("bytes outside printable ASCII: " + " ".join(f"0x{b:02X}" for b in bad[:8]))
        if len(self.raw) > ba.MAX_LINE_BYTES:
            out.append(f"{len(self.raw)} bytes, longer than {ba.MAX_LINE_BYTES}")
        if not self.trailing_bar and self.kind != "VERSION":     # VERSION: MDDT writes none (spec 1.3)
            out.append("the last field is not followed by '|'")
        return out

    def time(self) -> datetime | None:
        head = self.fields[0] if self.fields else ""
        try:
            return datetime.strptime(head.strip(), "%m/%d/%Y %H:%M:%S") if TIME_RE.fullmatch(head.strip()) else None
        except ValueError:
            return None

    def __str__(self) -> str:
        return show(self.raw)


# ===== the tester ======================================================================================
def seconds_option(options: dict, name: str, default: float | None) -> float | None:
    """A suite option in seconds (>= 0); TargetError naming it otherwise."""
    value = options.get(name, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise TargetError(f"{name} must be a number of seconds >= 0, got {value!r}")
    return float(value)


class BisTester(ClauseContext):
    """The host's end of the monitor's line: the log of what came in this clause, and waits on it."""

    mode = ""
    baud = 0

    def __init__(self, path: str, speed: float = 1.0, options: dict | None = None):
        super().__init__()
        options = options or {}
        self.path = path
        self.speed = float(speed)
        self.jitter_s = seconds_option(options, "wall_jitter_s", DEFAULT_WALL_JITTER_S)
        self.reply_wait_s = seconds_option(options, "reply_timeout_s", REPLY_TIMEOUT_S)
        self.port = open_serial(path, self.baud, timeout_s=READ_SLICE_S)
        self._buf = bytearray()
        self.items: list = []           # Frames or Records received in this clause, in order
        self.sent_in_clause = False
        self.description = f"BIS monitor, {self.mode} mode, on {path} (device speed {self.speed:g})"

    # ----- time -------------------------------------------------------------------------
    def wall(self, device_s: float) -> float:
        return device_s / self.speed

    @property
    def reply_timeout_s(self) -> float:
        return self.reply_wait_s + self.jitter_s

    # ----- bytes ------------------------------------------------------------------------
    def send(self, data: bytes) -> float:
        self.sent_in_clause = True
        self.port.write(data)
        self.port.flush()
        return time.monotonic()

    def _read_once(self) -> None:
        data = self.port.read(1)
        if data:
            data += self.port.read(self.port.in_waiting)
            self._buf += data
        self._split(time.monotonic())

    def _split(self, t: float) -> None:
        raise NotImplementedError

    def mark(self) -> int:
        """The index the next item received will have (read what is there first)."""
        self._read_once()
        return len(self.items)

    def since(self, index: int) -> list:
        return self.items[index:]

    def read_for(self, wall_s: float) -> None:
        end = time.monotonic() + wall_s
        while True:
            self.check_time()
            self._read_once()
            if time.monotonic() >= end:
                return

    def wait_for(self, predicate, timeout_s: float, since: int):
        """The first item from index `since` on that satisfies predicate, reading up to timeout_s; None."""
        end = time.monotonic() + timeout_s
        i = since
        while True:
            while i < len(self.items):
                if predicate(self.items[i]):
                    return self.items[i]
                i += 1
            self.check_time()
            if time.monotonic() >= end:
                return None
            self._read_once()

    def wait_count(self, predicate, n: int, timeout_s: float, since: int) -> list:
        """Read until n items from `since` on satisfy predicate (or timeout); those items."""
        end = time.monotonic() + timeout_s
        while True:
            got = [x for x in self.items[since:] if predicate(x)]
            if len(got) >= n:
                return got[:n]
            self.check_time()
            if time.monotonic() >= end:
                return got
            self._read_once()

    def drain(self, quiet_s: float = 0.05, max_s: float = 0.5) -> None:
        """Read until quiet_s passes with nothing new (max_s at most: a device that never stops)."""
        end = time.monotonic() + quiet_s
        stop = time.monotonic() + max_s
        count = len(self.items) + len(self._buf)
        while time.monotonic() < min(end, stop):
            self._read_once()
            now = len(self.items) + len(self._buf)
            if now != count:
                count, end = now, time.monotonic() + quiet_s

    def reopen(self) -> None:
        try:
            self.port.close()
        finally:
            self._buf.clear()
            self.port = open_serial(self.path, self.baud, timeout_s=READ_SLICE_S)

    # ----- life cycle -------------------------------------------------------------------
    def reset_log(self) -> None:
        self.items = []

    def begin_clause(self, clause, deadline: float) -> None:
        super().begin_clause(clause, deadline)
        self.reset_log()
        self.sent_in_clause = False

    def stop_output(self) -> None:
        raise NotImplementedError

    def end_clause(self, clause) -> None:
        self.deadline = None
        if not self.sent_in_clause:       # e.g. the other mode's clause: nothing to undo
            return
        if not self.port.is_open:
            self.reopen()
        self.stop_output()
        self.drain(0.05)

    def close(self) -> None:
        self.deadline = None
        try:
            if self.port.is_open:
                self.stop_output()
        except Exception:     # closing must not hide the report (the port may be gone)
            pass
        finally:
            try:
                self.port.close()
            except Exception:
                pass


class BinaryTester(BisTester):
    mode = "binary"
    baud = BIS_BINARY_BAUD

    def __init__(self, path: str, speed: float = 1.0, options: dict | None = None):
        super().__init__(path, speed, options)
        self._seq = FIRST_HOST_SEQ - 1
        self.bad: list[BadCandidate] = []
        self.stray: list[bytes] = []
        self._waiting_since: float | None = None
        self.acknowledges = False       # the device answered a request with ACK or NAK at start-up
        self.sent_seqs: list[int] = []  # the frame seqs the tester sent in this clause

    def reset_log(self) -> None:
        super().reset_log()
        self.bad, self.stray, self.sent_seqs = [], [], []

    @property
    def frames(self) -> list[Frame]:
        return self.items

    # ----- splitting what comes in ----------------------------------------------------------
    def _split(self, t: float) -> None:
        buf = self._buf
        while buf:
            start = buf.find(bb.START)
            if start < 0:
                keep = 1 if buf[-1] == bb.START[0] else 0      # maybe the first half of a start
                if len(buf) > keep:
                    self.stray.append(bytes(buf[:len(buf) - keep]))
                    del buf[:len(buf) - keep]
                return
            if start:
                self.stray.append(bytes(buf[:start]))
                del buf[:start]
            if len(buf) < 8:
                return
            n = struct.unpack_from("<H", buf, 4)[0]
            if n > bb.MAX_PAYLOAD:
                self.bad.append(BadCandidate(bytes(buf[:8]), f"length field {n} > {bb.MAX_PAYLOAD}"))
                del buf[:1]
                continue
            if len(buf) < 10 + n:
                if self._waiting_since is None:
                    self._waiting_since = t
                if t - self._waiting_since < STUCK_S:
                    return
                self.bad.append(BadCandidate(bytes(buf), f"length field {n}, but only {len(buf) - 10} "
                                                         f"payload bytes came"))
                del buf[:1]
                self._waiting_since = None
                continue
            self._waiting_since = None
            raw = bytes(buf[:10 + n])
            if bb.checksum(raw[2:-2]) != struct.unpack_from("<H", raw, 8 + n)[0]:
                self.bad.append(BadCandidate(raw, checksum_diagnosis(bytes(buf), n)))
                del buf[:1]           # search again one byte on, as the spec's receiver does
                continue
            del buf[:10 + n]
            self.items.append(Frame(raw, t))

    def junk(self) -> str:
        """What came that was no frame: for evidence."""
        parts = []
        if self.bad:
            parts.append(f"{len(self.bad)} bad frame candidates, first: {self.bad[0]}")
        if self.stray:
            total = sum(len(s) for s in self.stray)
            parts.append(f"{total} stray bytes, first: {hexdump(self.stray[0], 16)}")
        return "; ".join(parts)

    # ----- requests --------------------------------------------------------------------------
    def next_seq(self) -> int:
        while True:
            self._seq = (self._seq + 1) % SEQ_MODULO
            if self._seq & 0xFF != self._seq >> 8:
                self.sent_seqs.append(self._seq)
                return self._seq

    def request(self, message_id: int, data: bytes = b"", routing: int | None = None) -> int:
        """Send one well-formed DATA frame carrying message_id; its frame seq."""
        seq = self.next_seq()
        message = bb.OtherMessage(message_id, bytes(data))
        routing = bb.default_routing(message_id) if routing is None else routing
        self.send(bb.encode(bb.DataPacket(seq, routing, 0, message)))
        return seq

    def reply(self, seq: int, since: int, timeout_s: float | None = None) -> Frame | None:
        """The ACK or NAK carrying seq (from index since on)."""
        timeout_s = self.reply_timeout_s if timeout_s is None else timeout_s
        return self.wait_for(lambda f: f.is_reply and f.seq == seq, timeout_s, since)

    def pvs(self, since: int) -> list[Frame]:
        return [f for f in self.items[since:] if f.is_message(MessageId.PROCESSED_VARS)]

    def wait_pvs(self, n: int, since: int, extra_s: float = 2.0) -> list[Frame]:
        """n PROCESSED_VARS from index since on (n + extra_s device seconds at most); fails if fewer."""
        timeout_s = self.wall(n + extra_s) + self.jitter_s
        got = self.wait_count(lambda f: f.is_message(MessageId.PROCESSED_VARS), n, timeout_s, since)
        if len(got) < n:
            raise ClauseFailed(f"{len(got)} PROCESSED_VARS within {timeout_s:.2f} s, expected {n}"
                               + self.evidence_tail(since))
        return got

    def evidence_tail(self, since: int) -> str:
        frames = self.items[since:]
        text = f" (received: {', '.join(str(f) for f in frames[:4])}" if frames else " (received no frame"
        junk = self.junk()
        return text + (f"; {junk})" if junk else ")")

    def start_output(self) -> Frame:
        """SEND_PROCESSED_VARS and its first PROCESSED_VARS (within 2 device seconds); fails if none."""
        i = self.mark()
        self.request(MessageId.SEND_PROCESSED_VARS, b"\x00")
        timeout_s = self.wall(2.0) + self.jitter_s
        first = self.wait_for(lambda f: f.is_message(MessageId.PROCESSED_VARS), timeout_s, i)
        if first is None:
            raise ClauseFailed(f"SEND_PROCESSED_VARS: no PROCESSED_VARS within {timeout_s:.2f} s"
                               + self.evidence_tail(i))
        return first

    def stop_output(self) -> None:
        i = self.mark()
        seq = self.request(MessageId.STOP_PROCESSED_VARS)
        if self.acknowledges:
            self.reply(seq, i)

    def start(self) -> None:
        """Output off, and learn whether the device acknowledges requests."""
        self.drain(0.05)
        i = self.mark()
        seq = self.request(MessageId.STOP_PROCESSED_VARS)
        self.acknowledges = self.reply(seq, i) is not None
        self.drain(0.05)


class AsciiTester(BisTester):
    mode = "ascii"
    baud = BIS_ASCII_BAUD

    def __init__(self, path: str, speed: float = 1.0, options: dict | None = None):
        given = seconds_option(options or {}, "ascii_period_s", None)
        if given == 0:
            raise TargetError("ascii_period_s must be > 0 seconds, got 0")
        super().__init__(path, speed, options)
        self.given_period_s = given
        self.period_s = float(given or SPEC_ASCII_PERIODS_S[0])

    def _split(self, t: float) -> None:
        buf = self._buf
        while True:
            lf = buf.find(b"\n")
            if lf < 0:
                if len(buf) > 4 * ba.MAX_LINE_BYTES:        # no LF at all: a broken record
                    self.items.append(Record(bytes(buf), t))
                    buf.clear()
                return
            chunk = bytes(buf[:lf + 1])
            del buf[:lf + 1]
            nul = chunk.find(NUL)
            if nul > 0:
                self.items.append(Record(chunk[nul:], t, chunk[:nul]))
            else:
                self.items.append(Record(chunk, t))

    def data_lines(self, since: int) -> list[Record]:
        return [r for r in self.items[since:] if r.kind == "data"]

    def wait_lines(self, n: int, since: int, extra_periods: float = 1.0) -> list[Record]:
        """n data lines from index since on; fails if fewer come in (n + extra) periods."""
        timeout_s = self.wall((n + extra_periods) * self.period_s) + self.jitter_s
        got = self.wait_count(lambda r: r.kind == "data", n, timeout_s, since)
        if len(got) < n:
            raise ClauseFailed(f"{len(got)} data lines within {timeout_s:.2f} s, expected {n}"
                               + self.evidence_tail(since))
        return got

    def evidence_tail(self, since: int) -> str:
        records = self.items[since:]
        if not records:
            return f" (received nothing{'; unframed: ' + show(bytes(self._buf), 40) if self._buf else ''})"
        return f" (received {len(records)} records, first: {records[0]})"

    def start_updates(self, command: bytes = b"U") -> int:
        """Send U (or D); the index from which the records it caused are logged."""
        i = self.mark()
        self.send(command)
        return i

    def wait_record(self, kind: str, since: int) -> Record | None:
        return self.wait_for(lambda r: r.kind == kind, self.reply_timeout_s, since)

    def stop_output(self) -> None:
        self.send(b"C")

    def start(self) -> None:
        """Output off; learn the data period from two data lines unless ascii_period_s is given."""
        self.send(b"C")
        self.drain(0.1)
        if self.given_period_s is not None:
            return
        i = self.start_updates()
        timeout_s = self.wall(2 * max(SPEC_ASCII_PERIODS_S) + 1) + self.jitter_s
        lines = self.wait_count(lambda r: r.kind == "data", 2, timeout_s, i)
        times = [r.time() for r in lines]
        if len(times) == 2 and None not in times:
            step = (times[1] - times[0]).total_seconds()
            if 0 < step <= 60:
                self.period_s = step
                self.description += f", data period {step:g} s"
        self.send(b"C")
        self.drain(0.1)
        self.reset_log()


@contextmanager
def connect(target: Target):
    endpoints = target.endpoints or {}
    path = target.port or endpoints.get("bis")
    if not path:
        raise TargetError("bis needs --port PATH, or an endpoints file with 'bis' "
                          "(hil bis-monitor --endpoints FILE, or hil rig)")
    option_mode, endpoint_mode = target.options.get("bis_mode"), endpoints.get("bis_mode")
    if option_mode and endpoint_mode and option_mode != endpoint_mode:
        raise TargetError(f"--bis-mode {option_mode}, but the endpoints say the monitor speaks {endpoint_mode}")
    mode = option_mode or endpoint_mode
    if mode is None:
        raise TargetError("bis: name the monitor's mode with --bis-mode binary|ascii "
                          "(the endpoints file has no 'bis_mode')")
    if mode not in MODES:
        raise TargetError(f"bis mode must be one of {', '.join(MODES)}, got {mode!r}")
    tester = (BinaryTester if mode == "binary" else AsciiTester)(path, target_speed(target), target.options)
    try:
        tester.start()
        yield tester
    finally:
        tester.close()


SUITE = Suite("bis", "BIS monitor, serial (binary or ASCII mode)", "protocol/spec/bis.md", connect)
clause = SUITE.clause


def mode_clause(mode: str, clause_id: str, title: str, spec: str, timeout_s: float | None = None):
    """A clause of one mode only: n/a (with the reason) when the device speaks the other."""
    def register(run):
        def guarded(ctx):
            if ctx.mode != mode:
                return not_applicable(f"{mode} mode only; the device speaks {ctx.mode} mode")
            return run(ctx)
        SUITE.add(clause_id, title, spec, guarded, timeout_s)
        return run
    return register


def ascii_clause(*args, **kwargs):
    return mode_clause("ascii", *args, **kwargs)


def binary_clause(*args, **kwargs):
    return mode_clause("binary", *args, **kwargs)


def need(value, failure: str):
    """`value`, or the clause fails here with `failure` as its evidence."""
    if not value:
        raise ClauseFailed(failure)
    return value


def expect_all(c: Checks, problems: list[str], ok_text: str, limit: int = 4) -> bool:
    """One check for a list of problems: the first few are the evidence."""
    if problems:
        more = f" (and {len(problems) - limit} more)" if len(problems) > limit else ""
        return c.expect(False, "; ".join(problems[:limit]) + more)
    return c.expect(True, ok_text)


# ===== 1 ASCII mode ================================================================================
def ascii_version_problems(r: Record) -> list[str]:
    f, out = r.fields, []
    if not f or f[0] != "VERSION ":
        return [f"first field {f[0] if f else ''!r} (expected 'VERSION ', 8 wide)"]
    if len(f) != 9:
        out.append(f"{len(f)} fields (expected VERSION, the time, six revisions, the serial number)")
    if len(f) > 1 and not valid_time(f[1]):
        out.append(f"time {f[1]!r} is not MM/DD/YYYY HH:MM:SS")
    for rev in f[2:8]:
        if len(rev) != 8 or rev != rev.rjust(8) or not REVISION_RE.fullmatch(rev.strip()):
            out.append(f"revision {rev!r} is not a number right-aligned in 8")
    if len(f) >= 9:
        serial = f[8]
        if not serial.strip() or serial != serial.ljust(len(serial)) or serial.startswith(" "):
            out.append(f"serial number {serial!r} is not left-aligned text")
    return out


def valid_time(text: str) -> bool:
    if len(text) != 19 or not TIME_RE.fullmatch(text):
        return False
    try:
        datetime.strptime(text, "%m/%d/%Y %H:%M:%S")
        return True
    except ValueError:
        return False


@ascii_clause("BIS-1.1", "Answers V on the line (9600 baud 8N1) with a VERSION record", "1.1")
def a_answers(ctx: AsciiTester):
    c = Checks()
    i = ctx.mark()
    t0 = ctx.send(b"V")
    # Data lines already on their way (output left on) may come first: the answer is the VERSION
    # record among them; BIS-1.2 is the clause that wants nothing else.
    r = ctx.wait_record("VERSION", i)
    what = "no VERSION record" if ctx.since(i) else "nothing"
    need(r, f"V -> {what} within {ctx.reply_timeout_s:.2f} s" + ctx.evidence_tail(i))
    c.expect(True, f"V -> {r}")
    c.note(f"in {(r.t - t0) * 1000:.0f} ms on {ctx.path} opened {BIS_ASCII_BAUD} 8N1, no flow control")
    return c.verdict()


@ascii_clause("BIS-1.2", "V -> exactly one VERSION record: 'VERSION ' (8 wide), the time (19), six revisions "
              "right-aligned in 8, the serial number left-aligned", "1.2")
def a_version(ctx: AsciiTester):
    c = Checks()
    i = ctx.mark()
    ctx.send(b"V")
    r = ctx.wait_record("VERSION", i)
    need(r, "V -> no VERSION record" + ctx.evidence_tail(i))
    ctx.read_for(ctx.jitter_s + 0.1)
    count = sum(x.kind == "VERSION" for x in ctx.since(i))
    c.expect(count == 1, f"{count} VERSION records for one V", "exactly one")
    expect_all(c, ascii_version_problems(r), f"layout as specified: {r.text}")
    if not r.trailing_bar:
        c.note("no '|' after the serial number (as MDDT; the spec accepts both)")
    others = [x for x in ctx.since(i) if x.kind != "VERSION"]
    c.expect(not others, f"{len(others)} other records after V" + (f", first {others[0]}" if others else ""),
             "none (output is off)")
    return c.verdict()


@ascii_clause("BIS-1.3", "D -> S_HDR3 then TIME header records, then data lines (headers once, before the "
              "first data line)", "1.2")
def a_headers_then_data(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"D")
    ctx.wait_lines(2, i, extra_periods=1.0)
    kinds = [r.kind for r in ctx.since(i)]
    c.expect(kinds[:2] == ["S_HDR3", "TIME"], f"first records after D: {kinds[:2]}", "['S_HDR3', 'TIME']")
    late = [k for k in kinds[2:] if k != "data"]
    c.expect(not late, f"after the headers: {len(kinds) - 2} records" + (f", not data: {late[:3]}" if late else
                                                                          ", all data lines"))
    return c.verdict()


@ascii_clause("BIS-1.4", "U -> data lines without header records", "1.2")
def a_updates(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"U")
    ctx.wait_lines(2, i)
    kinds = [r.kind for r in ctx.since(i)]
    c.expect(all(k == "data" for k in kinds), f"after U: {kinds[:5]}", "data lines only")
    return c.verdict()


@ascii_clause("BIS-1.5", "C stops all output: no data line after it", "1.2")
def a_stop(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"U")
    ctx.wait_lines(2, i)
    t_stop = ctx.send(b"C")
    window_s = max(ctx.wall(2 * ctx.period_s), 0.3)
    ctx.read_for(ctx.jitter_s + window_s)
    after = [r for r in ctx.data_lines(i) if r.t > t_stop + ctx.jitter_s]
    c.expect(not after, f"{len(after)} data lines from {ctx.jitter_s:g} s to {ctx.jitter_s + window_s:.2f} s "
                        f"after C (two periods)", "none")
    return c.verdict()


@ascii_clause("BIS-1.6", "E/e N/n Z/z X/x are accepted: no data lines, only well-formed records, V still "
              "answered", "1.2")
def a_switches(ctx: AsciiTester):
    c = Checks()
    window_s = max(ctx.wall(ctx.period_s), 0.2)
    i = ctx.mark()
    ctx.send(b"ENZX")
    ctx.read_for(window_s)
    ctx.send(b"enzx")
    ctx.read_for(window_s)
    records = ctx.since(i)
    c.expect(not ctx.data_lines(i), f"{len(ctx.data_lines(i))} data lines after ENZX enzx", "none (output off)")
    problems = [f"{r}: {', '.join(r.problems())}" for r in records if r.problems()]
    expect_all(c, problems, f"{len(records)} records in reply (ERROR/IMPED/extra records are optional)")
    j = ctx.mark()
    ctx.send(b"V")
    c.expect(ctx.wait_record("VERSION", j) is not None, "then V answered with VERSION")
    return c.verdict()


def ascii_garbage(seed: int, n: int = 256) -> bytes:
    rng = random.Random(seed)
    allowed = [b for b in range(256) if b not in ASCII_COMMANDS]
    return bytes(rng.choice(allowed) for _ in range(n))


@ascii_clause("BIS-1.7", "Other bytes are ignored: garbage starts nothing, does not stop output, and V is "
              "answered after it", "1.2")
def a_garbage(ctx: AsciiTester):
    c = Checks()
    garbage = ascii_garbage(7)
    window_s = max(ctx.wall(2 * ctx.period_s), 0.3)
    i = ctx.mark()
    ctx.send(garbage)
    ctx.read_for(window_s)
    c.expect(not ctx.since(i), f"{len(garbage)} non-command bytes with output off: {len(ctx.since(i))} records",
             "none")
    j = ctx.start_updates(b"U")
    ctx.wait_lines(1, j)
    k = ctx.mark()
    t_garbage = ctx.send(garbage)
    timeout_s = ctx.wall(3 * ctx.period_s) + ctx.jitter_s
    later = ctx.wait_count(lambda r: r.kind == "data" and r.t > t_garbage + ctx.jitter_s, 2, timeout_s, k)
    c.expect(len(later) >= 2, f"output on, {len(garbage)} non-command bytes: {len(later)} data lines in the "
                              f"next {timeout_s:.2f} s", "data lines keep coming")
    m = ctx.mark()
    ctx.send(b"V")
    c.expect(ctx.wait_record("VERSION", m) is not None, "then V answered with VERSION")
    return c.verdict()


@ascii_clause("BIS-1.8", "Every record is NUL, '|'-separated fields with a trailing '|', CR LF, in printable "
              "ASCII", "1.3")
def a_record_framing(ctx: AsciiTester):
    c = Checks()
    i = ctx.mark()
    ctx.send(b"V")
    ctx.wait_record("VERSION", i)
    j = ctx.start_updates(b"D")
    ctx.wait_lines(3, j)
    records = ctx.since(i)
    problems = [f"{r.kind or '?'} record {r}: {', '.join(r.problems())}" for r in records if r.problems()]
    kinds = sorted({r.kind for r in records})
    expect_all(c, problems, f"{len(records)} records ({', '.join(kinds)}) framed as specified")
    if ctx._buf:
        c.note(f"{len(ctx._buf)} bytes without LF yet: {show(bytes(ctx._buf), 30)}")
    return c.verdict()


def field_width_problems(fields: list[str], widths: list[int], what: str) -> list[str]:
    return [f"{what} field {k} {f!r} is {len(f)} wide (expected {w})"
            for k, (f, w) in enumerate(zip(fields, widths)) if len(f) != w]


def line_widths(n_fields: int) -> list[int]:
    return [ba.TIME_WIDTH] + [ba.FIELD_WIDTH] * (n_fields - 1)


@ascii_clause("BIS-1.9", "S_HDR3: 35 fields, 'S_HDR3' in 19, 'SYS <version>', the labels Ch. 1 / Ch. 2 / "
              "Ch. 12 above each channel block, the rest blank, 8 wide", "1.3")
def a_s_hdr3(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"D")
    r = ctx.wait_record("S_HDR3", i)
    need(r, "D -> no S_HDR3 record" + ctx.evidence_tail(i))
    f = r.fields
    c.require(len(f) == ba.N_FIELDS, f"S_HDR3 has {len(f)} fields", f"{ba.N_FIELDS}")
    c.expect(f[0] == "S_HDR3".ljust(ba.TIME_WIDTH), f"field 0 {f[0]!r}", "'S_HDR3' left-aligned in 19")
    c.expect(f[1].startswith("SYS ") and f[1] == f[1].ljust(8), f"field 1 {f[1]!r}", "'SYS <version>'")
    labels = {8: "Ch. 1", 17: "Ch. 2", 26: "Ch. 12"}
    for k, label in labels.items():
        c.expect(f[k] == label.ljust(8), f"field {k} {f[k]!r}", f"{label!r} left-aligned")
    filled = [k for k in range(2, ba.N_FIELDS) if k not in labels and f[k].strip()]
    c.expect(not filled, "other fields blank" if not filled else f"fields {filled[:5]} not blank")
    expect_all(c, field_width_problems(f, line_widths(ba.N_FIELDS), "S_HDR3"), "widths 19 then 8")
    return c.verdict()


def name_problems(names: list[str]) -> list[str]:
    """The TIME record's names against the spec's order: system names, then three blocks by prefix."""
    out = []
    if len(names) != ba.N_FIELDS:
        return [f"{len(names)} field names (expected {ba.N_FIELDS})"]
    for k, want in enumerate(ba.SYSTEM_FIELDS):
        if names[k].strip().upper() != want.upper():
            out.append(f"field {k} {names[k].strip()!r} (expected {want})")
    for block, label in enumerate(CHANNEL_LABELS):
        for j, (prefix, _, _) in enumerate(ASCII_CHANNEL):
            name = names[8 + 9 * block + j].strip().upper()
            ok = name.startswith(prefix) and not (prefix == "BIS" and name.startswith("BISBIT"))
            if not ok:
                out.append(f"{label} field {j} {name!r} does not start with {prefix}")
    return out


@ascii_clause("BIS-1.10", "TIME record: 35 field names, TIME in 19 and the rest in 8, the system names then "
              "three channel blocks whose names start with SR SEF BISBIT BIS TOTPOW EMGLOW SQI IMPED ARTF", "1.3")
def a_field_names(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"D")
    r = ctx.wait_record("TIME", i)
    need(r, "D -> no TIME record" + ctx.evidence_tail(i))
    f = r.fields
    expect_all(c, name_problems(f), f"{len(f)} names in the spec's order: "
                                    f"{' '.join(x.strip() for x in f[8:17])} x3")
    c.expect(all(x == x.lstrip() for x in f), "names left-aligned")
    expect_all(c, field_width_problems(f, line_widths(len(f)), "TIME"), "widths 19 then 8")
    return c.verdict()


def data_width_problems(r: Record) -> list[str]:
    f = r.fields
    if len(f) != ba.N_FIELDS:
        return [f"{len(f)} fields (expected {ba.N_FIELDS}): {r}"]
    out = []
    if not valid_time(f[0]):
        out.append(f"TIME {f[0]!r} is not MM/DD/YYYY HH:MM:SS in 19")
    widths = [ba.TIME_WIDTH, ba.DSC_WIDTH] + [ba.FIELD_WIDTH] * (ba.N_FIELDS - 2)
    out += field_width_problems(f, widths, "data")
    for k in range(1, ba.N_FIELDS):
        text, word = f[k], k in (3, 4, 7) or (k in (5, 6) and f[k].strip() == "Off")
        if not text.strip():
            continue
        if word and text.startswith(" "):
            out.append(f"field {k} {text!r}: a word, not left-aligned")
        if not word and text.endswith(" "):
            out.append(f"field {k} {text!r}: a number, not right-aligned")
    return out


@ascii_clause("BIS-1.11", "Data lines: 35 fields, TIME MM/DD/YYYY HH:MM:SS in 19, DSC in 9, the rest in 8; "
              "numbers right-aligned, words left-aligned", "1.3")
def a_data_widths(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"U")
    lines = ctx.wait_lines(3, i)
    problems = [p for r in lines for p in data_width_problems(r)]
    expect_all(c, problems, f"{len(lines)} data lines of {len(lines[0].raw)} bytes laid out as specified, "
                            f"e.g. {lines[0].text[:60]}...")
    return c.verdict()


def data_value_problems(r: Record) -> list[str]:
    f = [x.strip() for x in r.fields]
    if len(f) != ba.N_FIELDS:
        return [f"{len(f)} fields"]
    out = []
    for k, name in ((1, "DSC"), (2, "PIC")):
        if f[k] and not INT_RE.fullmatch(f[k]):
            out.append(f"{name} {f[k]!r} is not an integer")
    if f[3] not in ("On", "Off"):
        out.append(f"Filters {f[3]!r} (expected On or Off)")
    if not f[4]:
        out.append("Alarm blank")
    for k, name in ((5, "Lo-Limit"), (6, "Hi-Limit")):
        if f[k] != "Off" and not INT_RE.fullmatch(f[k]):
            out.append(f"{name} {f[k]!r} (expected a number or Off)")
    if f[7] not in ("Yes", "No"):
        out.append(f"Silence {f[7]!r} (expected Yes or No)")
    for block, label in enumerate(CHANNEL_LABELS):
        for j, (prefix, kind, high) in enumerate(ASCII_CHANNEL):
            text = f[8 + 9 * block + j]
            where = f"{label} {prefix} {text!r}"
            if not text:
                continue                       # blank: no value (project)
            if kind == "value":
                if not DECIMAL1_RE.fullmatch(text):
                    out.append(f"{where} is not a number with one decimal")
                elif not float(text) < 0 and not 0 <= float(text) <= high:   # negative: the no-value marker
                    out.append(f"{where} outside 0-{high}")
            elif kind == "int":
                if not INT_RE.fullmatch(text):
                    out.append(f"{where} is not an integer")
            elif not re.fullmatch(r"[0-9a-f]{4}" if kind == "hex4" else r"[0-9a-fA-F]{8}", text):
                out.append(f"{where} is not {4 if kind == 'hex4' else 8} hex digits"
                           + (" (lower case)" if kind == "hex4" else ""))
    return out


@ascii_clause("BIS-1.12", "Data line values: On/Off, Yes/No, limits, one-decimal numbers within their ranges "
              "(SR 0-100, SEF 0-30, BIS 0-100, TOTPOW 0-100, EMGLOW 0-100, SQI 0-100) or the no-value marker, "
              "BISBIT 4 hex digits, IMPED integer, ARTF 8 hex digits", "1.3")
def a_data_values(ctx: AsciiTester):
    c = Checks()
    i = ctx.start_updates(b"U")
    lines = ctx.wait_lines(3, i)
    problems = [p for r in lines for p in data_value_problems(r)]
    f = [x.strip() for x in lines[-1].fields]
    sample = (f"Ch. 12 BIS {f[29]} SQI {f[32]} SR {f[26]} EMGLOW {f[31]}" if len(f) == ba.N_FIELDS else "")
    expect_all(c, problems, f"{len(lines)} data lines with valid values; last: {sample}")
    return c.verdict()


@ascii_clause("BIS-1.13", "Data lines every 5 s (or the project's 1 s) of the device's clock, measured against "
              "its speed; TIME advances by the period", "1.4", timeout_s=90)
def a_period(ctx: AsciiTester):
    c = Checks()
    period = ctx.period_s
    n = int(min(30, max(4, math.ceil(ctx.speed / period) + 1)))
    i = ctx.start_updates(b"U")
    lines = ctx.wait_lines(n, i, extra_periods=2.0)
    times = [r.time() for r in lines]
    need(None not in times, f"unreadable TIME in {[r.fields[0] for r in lines]}")
    steps = sorted({(b - a).total_seconds() for a, b in zip(times, times[1:])})
    allowed = (ctx.given_period_s,) if ctx.given_period_s is not None else SPEC_ASCII_PERIODS_S
    c.expect(len(steps) == 1 and steps[0] in allowed,
             f"TIME advances by {', '.join(f'{s:g}' for s in steps)} s over {n} lines",
             " or ".join(f"{p:g} s" for p in allowed) + " every time")
    step = steps[0] if steps else period
    mean = (lines[-1].t - lines[0].t) / (n - 1)
    expected = step / ctx.speed
    tol = TIMING_TOLERANCE * expected + 2 * ctx.jitter_s / (n - 1)
    c.expect(abs(mean - expected) <= tol,
             f"mean interval {mean * 1000:.1f} ms (expected {expected * 1000:.1f} ms = {step:g} s / speed "
             f"{ctx.speed:g}, +-{tol * 1000:.1f} ms)")
    gaps = [b.t - a.t for a, b in zip(lines, lines[1:])]
    c.note(f"intervals {min(gaps) * 1000:.0f}-{max(gaps) * 1000:.0f} ms")
    return c.verdict()


# ===== 2 Binary mode ===============================================================================
@binary_clause("BIS-2.1", "Answers a request on the line (57600 baud 8N1): SEND_REVISION_INFO gets a frame "
               "back", "2.1")
def b_answers(ctx: BinaryTester):
    c = Checks()
    i = ctx.mark()
    t0 = time.monotonic()
    ctx.request(MessageId.SEND_REVISION_INFO)
    f = ctx.wait_for(lambda f: True, ctx.reply_timeout_s, i)
    need(f, f"SEND_REVISION_INFO -> no frame within {ctx.reply_timeout_s:.2f} s"
              + ctx.evidence_tail(i))
    c.note(f"-> {f} in {(f.t - t0) * 1000:.0f} ms on {ctx.path} opened {BIS_BINARY_BAUD} 8N1, no flow control")
    return c.verdict()


def some_traffic(ctx: BinaryTester, pvs: int = 4) -> None:
    """PROCESSED_VARS, then REVISION_INFO, an unknown request (NAK), STOP: frames of every kind."""
    ctx.start_output()
    ctx.wait_pvs(pvs - 1, ctx.mark())
    i = ctx.mark()
    ctx.request(MessageId.SEND_REVISION_INFO)
    ctx.wait_for(lambda f: f.is_message(MessageId.REVISION_INFO), ctx.reply_timeout_s, i)
    for message_id in (UNKNOWN_MESSAGE_ID, MessageId.STOP_PROCESSED_VARS):
        i = ctx.mark()
        seq = ctx.request(message_id)
        if ctx.acknowledges:
            ctx.reply(seq, i)
    ctx.drain(0.05)


@binary_clause("BIS-2.2", "Every frame received: BA AB, a little-endian header (seq, length, type 1-3), "
               "length = payload bytes (the checksum and the next frame follow), 16-bit sum checksum right; "
               "ACK/NAK without payload; no stray bytes", "2.2")
def b_framing(ctx: BinaryTester):
    c = Checks()
    try:
        some_traffic(ctx)
    except ClauseFailed as failure:      # e.g. every PROCESSED_VARS unreadable: the checks below say why
        c.note(f"traffic cut short: {failure}")
    sent = set(ctx.sent_seqs)
    frames = ctx.frames
    problems = [f"{f}: {p}" for f in frames for p in f.problems()]
    expect_all(c, problems, f"{len(frames)} frames well formed")
    c.expect(not ctx.bad, f"{len(ctx.bad)} frames failed the checksum or the length"
             + (f"; first: {ctx.bad[0]}" if ctx.bad else ""), "none")
    stray = sum(len(s) for s in ctx.stray)
    c.expect(not stray, f"{stray} bytes outside frames" + (f": {hexdump(ctx.stray[0], 16)}" if stray else ""),
             "none")
    replies = [f for f in frames if f.is_reply]
    swapped = [f for f in replies if f.seq not in sent and ((f.seq & 0xFF) << 8 | f.seq >> 8) in sent]
    c.expect(not swapped, f"ACK/NAK seqs read little-endian: {[hex(f.seq) for f in replies]} for requests "
                          f"{[hex(s) for s in sent]}" + (" (byte-swapped)" if swapped else ""))
    kinds = {}
    for f in frames:
        name = FrameType(f.ftype).name if f.ftype in (1, 2, 3) else str(f.ftype)
        kinds[name] = kinds.get(name, 0) + 1
    c.note("frames: " + ", ".join(f"{v} {k}" for k, v in kinds.items()))
    return c.verdict()


@binary_clause("BIS-2.3", "DATA payload header: frame length = 12 + data length; PROCESSED_VARS on routing 4, "
               "REVISION_INFO on routing 6", "2.3")
def b_payload_header(ctx: BinaryTester):
    c = Checks()
    some_traffic(ctx, pvs=3)
    data = [f for f in ctx.frames if f.is_data]
    need(data, "no DATA frame" + ctx.evidence_tail(0))
    problems = [f"{f}: frame length {f.length} != 12 + {f.data_length}" for f in data
                if f.length != bb.PAYLOAD_HEADER_SIZE + f.data_length]
    expect_all(c, problems, f"{len(data)} DATA frames: n = 12 + m")
    if ctx.bad and not data:
        c.note(ctx.junk())
    wrong = [f"{f}: routing {f.routing} (expected {bb.default_routing(f.message_id)})" for f in data
             if f.routing != bb.default_routing(f.message_id)]
    expect_all(c, wrong, "routing 4 for data, 6 for revision info")
    c.expect(any(f.is_message(MessageId.REVISION_INFO) for f in data), "REVISION_INFO among them")
    return c.verdict()


@binary_clause("BIS-2.4", "SEND_PROCESSED_VARS starts PROCESSED_VARS (52) within 2 s; sent again while on, "
               "the stream stays one a second", "2.4")
def b_start(ctx: BinaryTester):
    c = Checks()
    t0 = time.monotonic()
    first = ctx.start_output()
    c.note(f"first {first} {(first.t - t0) * 1000:.0f} ms after the request")
    ctx.request(MessageId.SEND_PROCESSED_VARS, b"\x00")
    ctx.read_for(0.02)
    i = ctx.mark()
    window_s = max(ctx.wall(4), 0.5)
    ctx.read_for(window_s)
    count = len(ctx.pvs(i))
    expected = window_s * ctx.speed
    tol = 1.5 + 2 * ctx.jitter_s * ctx.speed
    c.expect(abs(count - expected) <= tol, f"after a second SEND_PROCESSED_VARS: {count} PROCESSED_VARS in "
                                           f"{window_s:.2f} s", f"{expected:.1f} +- {tol:.1f}")
    return c.verdict()


@binary_clause("BIS-2.5", "STOP_PROCESSED_VARS stops them: no PROCESSED_VARS after its ACK (or, without "
               "ACKs, after the request) for 3 s", "2.4")
def b_stop(ctx: BinaryTester):
    c = Checks()
    ctx.start_output()
    ctx.wait_pvs(1, ctx.mark())
    i = ctx.mark()
    t_stop = time.monotonic()
    seq = ctx.request(MessageId.STOP_PROCESSED_VARS)
    cut = ctx.reply(seq, i) if ctx.acknowledges else None
    window_s = max(ctx.wall(3), 0.3)
    ctx.read_for(window_s + (0 if cut else ctx.jitter_s))
    if cut is not None:
        after = [f for f in ctx.pvs(ctx.frames.index(cut, i))]
        c.note(f"{cut} in {(cut.t - t_stop) * 1000:.0f} ms")
    else:
        after = [f for f in ctx.pvs(i) if f.t > t_stop + ctx.jitter_s]
    c.expect(not after, f"{len(after)} PROCESSED_VARS in the {window_s:.2f} s after STOP_PROCESSED_VARS"
             + (f" (msg seqs {[f.msg_seq for f in after[:5]]})" if after else ""), "none")
    return c.verdict()


SERVED_REQUESTS = (
    ("SEND_REVISION_INFO", MessageId.SEND_REVISION_INFO, b""),
    ("IMPEDANCE_ON", MessageId.IMPEDANCE_ON, b""), ("IMPEDANCE_OFF", MessageId.IMPEDANCE_OFF, b""),
    ("ERRORS_ON", MessageId.ERRORS_ON, b""), ("ERRORS_OFF", MessageId.ERRORS_OFF, b""),
    ("STOP_RAW_EEG", MessageId.STOP_RAW_EEG, b""),
    ("SEND_PROCESSED_VARS with spectra", MessageId.SEND_PROCESSED_VARS, b"\x01"),
    ("STOP_PROCESSED_VARS", MessageId.STOP_PROCESSED_VARS, b""),
)
REFUSED_REQUESTS = (
    (f"unknown message {UNKNOWN_MESSAGE_ID}", UNKNOWN_MESSAGE_ID, b""),
    ("PROCESSED_VARS (a monitor message) from the host", MessageId.PROCESSED_VARS, bytes(bb.ProcessedVars.SIZE)),
    ("REVISION_INFO (a monitor message) from the host", MessageId.REVISION_INFO, bytes(bb.RevisionInfo.SIZE)),
)


@binary_clause("BIS-2.6", "ACK (with the request's seq) for every request served, NAK for unknown ids and "
               "monitor messages; the host's ACK/NAK get no reply (n/a: a device that never ACKs)", "2.4")
def b_ack_nak(ctx: BinaryTester):
    if not ctx.acknowledges:
        return not_applicable("the device answered STOP_PROCESSED_VARS at start-up with no ACK or NAK: "
                              "ACK/NAK are optional (spec 2.6)")
    c = Checks()
    for expected, requests in ((FrameType.ACK, SERVED_REQUESTS), (FrameType.NAK, REFUSED_REQUESTS)):
        for name, mid, data in requests:
            i = ctx.mark()
            seq = ctx.request(mid, data)
            r = ctx.reply(seq, i)
            others = [f for f in ctx.since(i) if f.is_reply and f.seq != seq]
            c.expect(r is not None and r.ftype == expected and not others,
                     f"{name} (seq 0x{seq:04x}) -> {r or 'no reply'}"
                     + (f", and {others[0]}" if others else ""), f"{expected.name} seq 0x{seq:04x}")
            if mid == MessageId.SEND_PROCESSED_VARS:
                pv = ctx.wait_for(lambda f: f.is_message(MessageId.PROCESSED_VARS)
                                  or f.is_message(MessageId.PROCESSED_VARS_AND_SPECTRA),
                                  ctx.wall(2) + ctx.jitter_s, i)
                c.expect(pv is not None, f"then {pv or 'no message 52 or 53'}")
    i = ctx.mark()
    seq = ctx.next_seq()
    ctx.send(bb.encode(bb.Ack(seq)) + bb.encode(bb.Nak(seq)))
    ctx.read_for(ctx.reply_timeout_s)
    answers = [f for f in ctx.since(i) if f.is_reply]
    c.expect(not answers, f"the host's ACK and NAK (seq 0x{seq:04x}): {len(answers)} replies", "none")
    return c.verdict()


@binary_clause("BIS-2.7", "SEND_RAW_EEG is served (ACK, message 50 8 times a second, STOP_RAW_EEG stops it) "
               "or refused with NAK", "2.4")
def b_raw_eeg(ctx: BinaryTester):
    c = Checks()
    i = ctx.mark()
    seq = ctx.request(MessageId.SEND_RAW_EEG, struct.pack("<H", 128))
    r = ctx.reply(seq, i) if ctx.acknowledges else None
    if r is not None and r.ftype == FrameType.NAK:
        ctx.read_for(max(ctx.wall(1), 0.1))
        eeg = [f for f in ctx.since(i) if f.is_message(MessageId.RAW_EEG)]
        c.expect(not eeg, f"refused with {r}" + (f", yet {len(eeg)} raw EEG messages" if eeg else
                                                 " (the device sends no raw EEG)"))
        return c.verdict()
    window_s = max(ctx.wall(2), 0.3)
    j = ctx.mark()
    ctx.read_for(window_s)
    eeg = [f for f in ctx.since(j) if f.is_message(MessageId.RAW_EEG)]
    if r is None and not eeg:
        if not ctx.acknowledges:
            return not_applicable("no raw EEG and no ACK/NAK (the device does not acknowledge): cannot tell "
                                  "a refusal from a fault")
        c.expect(False, f"SEND_RAW_EEG (seq 0x{seq:04x}): no ACK/NAK and no raw EEG in {window_s:.2f} s",
                 "ACK and message 50, or NAK")
        return c.verdict()
    expected = 8 * window_s * ctx.speed
    tol = 3 + 16 * ctx.jitter_s * ctx.speed
    c.expect(abs(len(eeg) - expected) <= tol, f"{len(eeg)} raw EEG messages in {window_s:.2f} s",
             f"{expected:.0f} +- {tol:.0f}")
    k = ctx.mark()
    t_stop = time.monotonic()
    seq = ctx.request(MessageId.STOP_RAW_EEG)
    cut = ctx.reply(seq, k) if ctx.acknowledges else None
    ctx.read_for(window_s)
    if cut is not None:
        late = [f for f in ctx.since(ctx.frames.index(cut, k)) if f.is_message(MessageId.RAW_EEG)]
    else:
        late = [f for f in ctx.since(k) if f.is_message(MessageId.RAW_EEG) and f.t > t_stop + ctx.jitter_s]
    c.expect(not late, f"{len(late)} raw EEG messages after STOP_RAW_EEG", "none")
    return c.verdict()


def pv_problems(f: Frame) -> list[str]:
    if f.data_length != bb.ProcessedVars.SIZE or len(f.data) != bb.ProcessedVars.SIZE:
        return [f"{f}: {len(f.data)} data bytes (expected {bb.ProcessedVars.SIZE})"]
    pv = bb.ProcessedVars.decode_body(f.data)
    out = []
    if f.routing != bb.Routing.DATA:
        out.append(f"msg seq {f.msg_seq}: routing {f.routing} (expected 4)")
    for label, block in zip(CHANNEL_LABELS, pv.channels):
        if block.no_bis:
            continue                          # status bit 15: the values are not read (spec 2.5)
        for field, name, per_unit, high in TREND_RANGES:
            raw = getattr(block, field)
            if not (0 <= raw <= high or raw <= bb.INVALID_LIMIT):
                out.append(f"msg seq {f.msg_seq} {label} {name} raw {raw} outside 0-{high} "
                           f"(0-{high / per_unit:g}) and not the invalid sentinel (<= {bb.INVALID_LIMIT})")
    return out


def describe_pv(f: Frame) -> str:
    pv = bb.ProcessedVars.decode_body(f.data)
    b = pv.ch12

    def v(x):
        return "invalid" if x is None else f"{x:g}"
    return (f"Ch. 12 BIS {v(b.bis)} SQI {v(b.sqi_pct)} % SR {v(b.sr_pct)} % EMGLOW {v(b.emglow_db)} dB "
            f"SEF {v(b.sef_hz)} Hz; DSC {pv.dsc.dsc_id} PIC {pv.dsc.pic_id}, {pv.dsc.channel_count} channels")


@binary_clause("BIS-2.8", "PROCESSED_VARS: 120 data bytes on routing 4; SR, SEF, BIS, TOTPOW, EMGLOW, SQI within "
               "their ranges (0-100 %, 0-30 Hz, 0-100, 0-100 dB, 0-100 dB, 0-100 %) or the invalid sentinel", "2.5")
def b_processed_vars(ctx: BinaryTester):
    c = Checks()
    i = ctx.mark()
    ctx.start_output()
    pvs = ctx.wait_pvs(5, i)
    problems = [p for f in pvs for p in pv_problems(f)]
    expect_all(c, problems, f"{len(pvs)} PROCESSED_VARS laid out and in range")
    if not problems:
        c.note(f"last: {describe_pv(pvs[-1])}")
    return c.verdict()


@binary_clause("BIS-2.9", "SEND_REVISION_INFO -> REVISION_INFO (1102) on routing 6: 28 data bytes, six "
               "revisions as digit bytes, a u32 serial number", "2.5")
def b_revision(ctx: BinaryTester):
    c = Checks()
    i = ctx.mark()
    ctx.request(MessageId.SEND_REVISION_INFO)
    f = ctx.wait_for(lambda f: f.is_message(MessageId.REVISION_INFO), ctx.reply_timeout_s, i)
    need(f, "SEND_REVISION_INFO -> no REVISION_INFO" + ctx.evidence_tail(i))
    c.expect(f.routing == bb.Routing.REVISION_INFO, f"routing {f.routing}", "6")
    c.require(f.data_length == bb.RevisionInfo.SIZE == len(f.data), f"{f.data_length} data bytes", "28")
    revs = [f.data[k:k + 4] for k in range(0, 24, 4)]
    c.expect(all(b <= 9 for rev in revs for b in rev), "revisions are digit bytes: "
             + " ".join(rev.hex() for rev in revs), "each byte 0-9")
    serial = struct.unpack_from("<I", f.data, 24)[0]
    c.note("revisions " + ", ".join(bb.revision_text(rev) for rev in revs) + f"; serial number {serial}")
    return c.verdict()


def sample_count(speed: float, period_s: float = 1.0) -> int:
    """Samples to time: enough to span about a wall second, 8 to 40."""
    return int(min(40, max(8, math.ceil(speed / period_s) + 1)))


@binary_clause("BIS-2.10", "PROCESSED_VARS once per second of the device's clock, measured against its "
               "speed", "2.6", timeout_s=90)
def b_period(ctx: BinaryTester):
    c = Checks()
    n = sample_count(ctx.speed)
    i = ctx.mark()
    ctx.start_output()
    pvs = ctx.wait_pvs(n, i, extra_s=n + 2)
    mean = (pvs[-1].t - pvs[0].t) / (n - 1)
    expected = bb.PROCESSED_VARS_INTERVAL_S / ctx.speed
    tol = TIMING_TOLERANCE * expected + 2 * ctx.jitter_s / (n - 1)
    c.expect(abs(mean - expected) <= tol, f"mean interval {mean * 1000:.1f} ms over {n} PROCESSED_VARS "
             f"(expected {expected * 1000:.1f} ms = 1 s / speed {ctx.speed:g}, +-{tol * 1000:.1f} ms)")
    gaps = [b.t - a.t for a, b in zip(pvs, pvs[1:])]
    c.note(f"intervals {min(gaps) * 1000:.0f}-{max(gaps) * 1000:.0f} ms")
    return c.verdict()


@binary_clause("BIS-2.11", "Sequence numbers: PROCESSED_VARS message sequence +1 each message, the frame "
               "sequence +1 each DATA frame the monitor sends (both wrap at 65536)", "2.3")
def b_sequences(ctx: BinaryTester):
    c = Checks()
    i = ctx.mark()
    ctx.start_output()
    ctx.wait_pvs(3, i)
    j = ctx.mark()
    ctx.request(MessageId.SEND_REVISION_INFO)
    ctx.wait_for(lambda f: f.is_message(MessageId.REVISION_INFO), ctx.reply_timeout_s, j)
    ctx.wait_pvs(3, ctx.mark())
    pvs = ctx.pvs(i)
    steps = [(b.msg_seq - a.msg_seq) % SEQ_MODULO for a, b in zip(pvs, pvs[1:])]
    c.expect(all(s == 1 for s in steps), f"PROCESSED_VARS msg seqs {[f.msg_seq for f in pvs]}", "+1 each")
    data = [f for f in ctx.since(i) if f.is_data]
    fsteps = [(b.seq - a.seq) % SEQ_MODULO for a, b in zip(data, data[1:])]
    c.expect(all(s == 1 for s in fsteps), f"DATA frame seqs {[f.seq for f in data]} (with REVISION_INFO)",
             "+1 each")
    return c.verdict()


def binary_garbage(seed: int, n: int = 512) -> bytes:
    data = bytearray(random.Random(seed).randbytes(n))
    while (k := data.find(bb.START)) >= 0:        # a start in the garbage would make the device wait
        data[k + 1] = 0
    return bytes(data)


def bad_requests(ctx: BinaryTester) -> list[tuple[str, int, bytes]]:
    """(what, its seq, the bytes) for frames the device must not serve."""
    out = []
    seq = ctx.next_seq()
    good = bb.encode(bb.DataPacket(seq, bb.Routing.DATA, 0, bb.HostRequest.send_processed_vars()))
    out.append(("SEND_PROCESSED_VARS with its checksum + 1", seq,
                good[:-2] + struct.pack("<H", (struct.unpack("<H", good[-2:])[0] + 1) & 0xFFFF)))
    seq = ctx.next_seq()
    payload = struct.pack("<IIHH", bb.Routing.DATA, MessageId.SEND_PROCESSED_VARS, 0, 0) + b"\x00"
    out.append(("SEND_PROCESSED_VARS whose frame length 13 disagrees with 12 + data length 0", seq,
                bb.encode_frame(seq, FrameType.DATA, payload)))
    seq = ctx.next_seq()
    payload = struct.pack("<IIHH", bb.Routing.DATA, MessageId.SEND_PROCESSED_VARS, 0, 0)
    out.append(("SEND_PROCESSED_VARS without its data byte (a known request, wrong data length)", seq,
                bb.encode_frame(seq, FrameType.DATA, payload)))
    seq = ctx.next_seq()
    good = bb.encode(bb.DataPacket(seq, bb.Routing.DATA, 0, bb.HostRequest.send_processed_vars()))
    out.append(("the first 9 bytes of a SEND_PROCESSED_VARS", seq, good[:9]))
    seq = ctx.next_seq()
    out.append(("a length field of 65535", seq, bb.START + struct.pack("<HHH", seq, 0xFFFF, FrameType.DATA)))
    out.append(("512 random bytes (no BA AB)", -1, binary_garbage(11)))
    return out


@binary_clause("BIS-2.12", "Bad frames from the host (checksum, lengths, wrong data length, truncated, oversize, "
               "garbage) are not served nor ACKed, and the valid request right behind each is served", "2.7")
def b_bad_input(ctx: BinaryTester):
    c = Checks()
    start = ctx.mark()
    for what, bad_seq, data in bad_requests(ctx):
        i = ctx.mark()
        seq = ctx.next_seq()
        valid = bb.encode(bb.DataPacket(seq, bb.Routing.REVISION_INFO, 0, bb.HostRequest.send_revision_info()))
        ctx.send(data + valid)
        rev = ctx.wait_for(lambda f: f.is_message(MessageId.REVISION_INFO), ctx.reply_timeout_s, i)
        if ctx.acknowledges and rev is not None:
            ctx.reply(seq, i)
        replies = [f for f in ctx.since(i) if f.is_reply and f.seq == bad_seq]
        acked = [f for f in replies if f.ftype == FrameType.ACK]
        c.expect(rev is not None and not acked,
                 f"{what}, then SEND_REVISION_INFO: " + ("answered" if rev else "NOT answered")
                 + (f"; the bad frame got {acked[0]}" if acked else ""),
                 "the bad frame ignored, the request behind it answered")
        if replies and not acked:
            c.note(f"{what}: {replies[0]} (the spec's monitor ignores it; tolerated)")
    ctx.read_for(ctx.wall(2) + ctx.jitter_s)
    served = ctx.pvs(start)
    c.expect(not served, f"{len(served)} PROCESSED_VARS after the refused SEND_PROCESSED_VARS", "none")
    try:
        c.note(f"a valid SEND_PROCESSED_VARS then: {ctx.start_output()}")
    except ClauseFailed as failure:
        c.expect(False, f"then a valid one: {failure}")
    return c.verdict()


# ===== 3 Status bits and artifact masks ===============================================================
def channel_status(ctx: BisTester) -> list[list[tuple[int, int]]]:
    """(status word, artifact mask) of the three channels, for three samples."""
    if ctx.mode == "binary":
        i = ctx.mark()
        ctx.start_output()
        samples = []
        for f in ctx.wait_pvs(3, i):
            if len(f.data) == bb.ProcessedVars.SIZE:
                pv = bb.ProcessedVars.decode_body(f.data)
                samples.append([(b.bis_bits, b.artifact_mask) for b in pv.channels])
        return samples
    i = ctx.start_updates(b"U")
    samples = []
    for r in ctx.wait_lines(3, i):
        f = [x.strip() for x in r.fields]
        try:
            samples.append([(int(f[10 + 9 * k], 16), int(f[16 + 9 * k], 16)) for k in range(3)])
        except (IndexError, ValueError):
            raise ClauseFailed(f"cannot read BISBIT/ARTF2 of {r} (BIS-1.11, BIS-1.12)") from None
    return samples


@clause("BIS-3.1", "No sensor: status bit 15 (8000) on every channel comes with the mask 06001000 on every "
        "channel (n/a while a sensor is on)", "3")
def status_no_sensor(ctx: BisTester):
    samples = channel_status(ctx)
    off = [s for s in samples if all(bits & ba.NO_BIS_FLAG for bits, _ in s)]
    if not off:
        seen = sorted({f"{bits:04x}/{mask:08x}" for s in samples for bits, mask in s})
        return not_applicable(f"the device is not in the no-sensor state (status/mask seen: {', '.join(seen)}); "
                              f"unplug the sensor to test")
    c = Checks()
    for s in off:
        masks = [mask for _, mask in s]
        c.expect(all(m == NO_SENSOR_MASK for m in masks), f"status {[f'{b:04x}' for b, _ in s]} masks "
                 f"{[f'{m:08x}' for m in masks]}", f"{NO_SENSOR_MASK:08x} each")
    return c.verdict()


# ===== 4 Project choices ==============================================================================
@clause("BIS-4.1", "Cadence: binary, the PROCESSED_VARS sequence number is the monitor's second count (after "
        "a stop it has advanced by the time elapsed) and the first sample comes at the next second; ASCII, "
        "data lines at multiples of the period", "4", timeout_s=90)
def cadence(ctx: BisTester):
    c = Checks()
    if ctx.mode == "binary":
        i = ctx.mark()
        ctx.start_output()
        last = ctx.wait_pvs(2, i)[-1]
        ctx.stop_output()
        ctx.sleep(max(ctx.wall(4), 0.6))
        j = ctx.mark()
        t_req = time.monotonic()
        ctx.request(MessageId.SEND_PROCESSED_VARS, b"\x00")
        first = ctx.wait_for(lambda f: f.is_message(MessageId.PROCESSED_VARS), ctx.wall(2) + ctx.jitter_s, j)
        need(first, "SEND_PROCESSED_VARS again: no PROCESSED_VARS" + ctx.evidence_tail(j))
        jump = (first.msg_seq - last.msg_seq) % SEQ_MODULO
        elapsed = (first.t - last.t) * ctx.speed
        tol = 1.5 + 2 * ctx.jitter_s * ctx.speed
        c.expect(abs(jump - elapsed) <= tol, f"msg seq {last.msg_seq} -> {first.msg_seq} (+{jump}) across "
                 f"{elapsed:.1f} device seconds", f"+{elapsed:.1f} +- {tol:.1f}")
        latency = first.t - t_req
        c.expect(latency <= ctx.wall(1) + ctx.jitter_s, f"first PROCESSED_VARS {latency * 1000:.0f} ms after "
                 f"the request", f"within a device second ({ctx.wall(1) * 1000:.0f} ms) + jitter")
        return c.verdict()
    i = ctx.start_updates(b"U")
    lines = ctx.wait_lines(3, i)
    times = [r.time() for r in lines]
    need(None not in times, f"unreadable TIME in {[r.fields[0] for r in lines]}")
    step = (times[1] - times[0]).total_seconds()
    need(step > 0, f"TIME does not advance ({times[0]} -> {times[1]})")
    offsets = [(t.hour * 3600 + t.minute * 60 + t.second) % step for t in times]
    c.expect(all(o == 0 for o in offsets), f"TIME {', '.join(t.strftime('%H:%M:%S') for t in times)}: "
             f"seconds of the day mod {step:g} = {offsets}", "0 (multiples of the period)")
    return c.verdict()


def _reopen_binary(ctx: BinaryTester, c: Checks) -> None:
    i = ctx.mark()
    ctx.start_output()
    last = ctx.wait_pvs(2, i)[-1]
    ctx.port.close()
    gap_s = max(ctx.wall(5), 0.5)
    ctx.sleep(gap_s)
    ctx.reopen()
    ctx.reset_log()
    t_open = time.monotonic()
    first = ctx.wait_for(lambda f: True, ctx.wall(2) + ctx.jitter_s, 0)
    need(first, f"reopened without a request: nothing within {ctx.wall(2) + ctx.jitter_s:.2f} s "
              f"(output stays on until STOP)" + ctx.evidence_tail(0))
    c.expect(not ctx.stray and not ctx.bad, "the stream starts with a whole frame" if not (ctx.stray or ctx.bad)
             else f"partial or stale bytes first: {ctx.junk()}")
    pv = ctx.wait_for(lambda f: f.is_message(MessageId.PROCESSED_VARS), ctx.wall(2) + ctx.jitter_s, 0)
    need(pv, "no PROCESSED_VARS after reopening" + ctx.evidence_tail(0))
    jump = (pv.msg_seq - last.msg_seq) % SEQ_MODULO
    gap_device = (pv.t - last.t) * ctx.speed
    least = gap_device - 1.5 - 2 * ctx.jitter_s * ctx.speed
    c.expect(jump >= least, f"first msg seq after reopening {pv.msg_seq} (+{jump} on the last one read, "
             f"{gap_device:.1f} device seconds before), {(pv.t - t_open) * 1000:.0f} ms after opening",
             f"fresh: +{least:.1f} or more, not what was sent while the port was closed")
    j = ctx.mark()
    seq = ctx.request(MessageId.SEND_PROCESSED_VARS, b"\x00")
    if ctx.acknowledges:
        r = ctx.reply(seq, j)
        c.expect(r is not None and r.ftype == FrameType.ACK, f"SEND_PROCESSED_VARS again -> {r or 'no reply'}",
                 "ACK")
    more = ctx.wait_pvs(2, j)
    c.note(f"and the stream goes on (msg seq {more[-1].msg_seq})")


def _reopen_ascii(ctx: AsciiTester, c: Checks) -> None:
    i = ctx.start_updates(b"D")
    last = ctx.wait_lines(2, i)[-1]
    ctx.port.close()
    gap_s = max(ctx.wall(max(5.0, 2 * ctx.period_s)), 0.5)
    ctx.sleep(gap_s)
    ctx.reopen()
    ctx.reset_log()
    t_open = time.monotonic()
    first = ctx.wait_for(lambda r: True, ctx.wall(ctx.period_s + 1) + ctx.jitter_s, 0)
    need(first, "reopened without a command: no record (output stays on until C)"
              + ctx.evidence_tail(0))
    c.expect(not first.problems() and first.kind == "data", f"first record after reopening: {first}"
             + (f" ({', '.join(first.problems())})" if first.problems() else ""), "a whole data line")
    t_last, t_first = last.time(), first.time()
    if t_last and t_first:
        advanced = (t_first - t_last).total_seconds()
        gap_device = (first.t - last.t) * ctx.speed
        least = gap_device - ctx.period_s - 1 - 2 * ctx.jitter_s * ctx.speed
        c.expect(advanced >= least, f"TIME {t_last:%H:%M:%S} -> {t_first:%H:%M:%S} (+{advanced:g} s) across "
                 f"{gap_device:.1f} device seconds, {(first.t - t_open) * 1000:.0f} ms after opening",
                 f"fresh: +{least:.1f} s or more")
    j = ctx.start_updates(b"D")
    ctx.wait_lines(1, j)
    kinds = [r.kind for r in ctx.since(j)]
    c.expect(kinds[:2] == ["S_HDR3", "TIME"], f"D again: {kinds[:3]}", "S_HDR3, TIME again, then data")


@clause("BIS-4.2", "Readers coming and going: output stays on while the port is closed; a reader that reopens "
        "it gets a fresh stream from the next sample on (no partial or stale bytes); asking again is answered",
        "4", timeout_s=90)
def readers(ctx: BisTester):
    c = Checks()
    if ctx.mode == "binary":
        _reopen_binary(ctx, c)
    else:
        _reopen_ascii(ctx, c)
    return c.verdict()


def ascii_no_value_problems(r: Record) -> tuple[list[str], list[str]]:
    """(problems, no-value fields seen) of one data line against spec 1.3 and section 4."""
    f = [x.strip() for x in r.fields]
    problems, seen = [], []
    if len(f) != ba.N_FIELDS:
        return [f"{len(f)} fields"], seen
    values = (0, 1, 3, 4, 5, 6)     # SR SEF BIS TOTPOW EMGLOW SQI within a block
    for k, label in enumerate(CHANNEL_LABELS):
        block = f[8 + 9 * k: 17 + 9 * k]
        try:
            bits = int(block[2], 16)
        except ValueError:
            continue
        if bits & ba.NO_BIS_FLAG:
            seen.append(f"{label} BISBIT {block[2]}")
            wrong = [block[j] for j in values if block[j] != "0.0"]
            if wrong:
                problems.append(f"{label} BISBIT {block[2]} (no BIS) with values {wrong} (expected 0.0)")
        elif block[6] == "0.0":
            seen.append(f"{label} SQI 0.0")
            wrong = [block[j] for j in values if block[j].startswith("-")]
            if wrong:
                problems.append(f"{label} SQI 0.0 (no EEG) with {wrong} (expected 0.0)")
        for j in values:
            if block[j].startswith("-"):
                seen.append(f"{label} {ASCII_CHANNEL[j][0]} {block[j]}")
                if block[j] != ba.INVALID_TEXT:
                    problems.append(f"{label} {ASCII_CHANNEL[j][0]} {block[j]} (expected {ba.INVALID_TEXT})")
        if INT_RE.fullmatch(block[7]) and (int(block[7]) >= ba.IMPEDANCE_INVALID_KOHM or int(block[7]) < 0):
            seen.append(f"{label} IMPED {block[7]}")
            if int(block[7]) != ba.IMPEDANCE_INVALID_KOHM:
                problems.append(f"{label} IMPED {block[7]} (not measured: expected {ba.IMPEDANCE_INVALID_KOHM})")
    return problems, seen


def binary_no_value_problems(f: Frame) -> tuple[list[str], list[str]]:
    if len(f.data) != bb.ProcessedVars.SIZE:
        return [], []
    pv = bb.ProcessedVars.decode_body(f.data)
    problems, seen = [], []
    for label, block in zip(CHANNEL_LABELS, pv.channels):
        for field, name, _, _ in TREND_RANGES:
            raw = getattr(block, field)
            if raw <= bb.INVALID_LIMIT:
                seen.append(f"{label} {name} {raw}")
                if raw != bb.INVALID_RAW:
                    problems.append(f"{label} {name} raw {raw} (expected the sentinel {bb.INVALID_RAW})")
    return problems, seen


@clause("BIS-4.3", "No value on the wire: binary -32768; ASCII 0.0 on a channel without BIS or without EEG "
        "(SQI 0), -3276.8 for a value blanked with a signal present, impedance 3277 when not measured "
        "(n/a while every value is valid)", "4")
def no_value(ctx: BisTester):
    if ctx.mode == "binary":
        i = ctx.mark()
        ctx.start_output()
        results = [binary_no_value_problems(f) for f in ctx.wait_pvs(3, i)]
    else:
        i = ctx.start_updates(b"U")
        results = [ascii_no_value_problems(r) for r in ctx.wait_lines(3, i)]
    problems = [p for ps, _ in results for p in ps]
    seen = sorted({s for _, ss in results for s in ss})
    if not seen and not problems:
        return not_applicable("every value in 3 samples is valid (sensor on, good signal); put the device in "
                              "the sensor-off, lead-off or artifact state to test")
    c = Checks()
    expect_all(c, problems, f"no-value fields as specified: {', '.join(seen[:6])}")
    return c.verdict()
