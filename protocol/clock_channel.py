"""The clock channel's wire format (protocol/spec/clock.md): messages, encoder and a
streaming decoder.

    data = encode(Idle(t_wake_s=12.0, counts=(ChannelCounts("bis", 0, 568),)))
    decoder = ClockDecoder()
    for message in decoder.feed(data):      # any split, garbage between frames
        ...                                 # a message, or Invalid(reason, data) for garbage

A frame is MAGIC, the message type, the payload length (u16, little-endian) and
the payload. The channel is a local stream socket (reliable, ordered), so there
is no checksum; every field is checked instead, and what does not parse comes
out of the decoder as `Invalid` (the server answers it with an Error naming the
sender) while the decoder resynchronises on the next MAGIC.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

MAGIC = 0xC7
VERSION = 1
HEADER = struct.Struct("<BBH")
MAX_PAYLOAD = 4096
MAX_NAME = 64
MAX_CHANNELS = 16
MODES = ("lockstep", "realtime")

# message types: participant -> clock below 0x80, clock -> participant from 0x80
HELLO, IDLE, OPEN, CLOSE = 0x01, 0x02, 0x03, 0x04
WELCOME, TIME, OUTPUTS, ERROR = 0x81, 0x82, 0x83, 0x8F

# Error codes (Error.code)
BAD_FRAME = 1          # garbage, an unknown type, a payload that does not parse
BAD_TIME = 2           # a wake-up time not after the current instant, or not a number
UNKNOWN_CHANNEL = 3    # a channel the clock does not know
NOT_JOINED = 4         # a message before Hello
BAD_VERSION = 5
ERROR_NAMES = {BAD_FRAME: "bad frame", BAD_TIME: "bad time", UNKNOWN_CHANNEL: "unknown channel",
               NOT_JOINED: "not joined", BAD_VERSION: "bad version"}

_F64 = struct.Struct("<d")
_U16 = struct.Struct("<H")
_U64X2 = struct.Struct("<QQ")
_U64 = struct.Struct("<Q")
_WELCOME = struct.Struct("<BdddH")


class ClockProtocolError(ValueError):
    """A payload that does not parse (the decoder turns it into Invalid)."""


@dataclass(frozen=True)
class ChannelCounts:
    """What one end has written to and read from a device channel (bytes on a serial
    line, frames on a CAN bus), since it opened the channel."""
    channel: str
    written: int
    read: int


@dataclass(frozen=True)
class Hello:
    name: str                 # who is joining ("controller", "conformance", ...): errors name it
    version: int = VERSION


@dataclass(frozen=True)
class Idle:
    """Nothing left to do before t_wake_s (inf: no timer) unless input arrives; the counts
    say what this end has written and read on each channel it has open."""
    t_wake_s: float
    counts: tuple = ()        # ChannelCounts


@dataclass(frozen=True)
class Open:
    """The participant opens (or reopens) a device channel: its counts start again at 0."""
    channel: str


@dataclass(frozen=True)
class Close:
    """The participant closed a device channel: it no longer counts in the barrier."""
    channel: str


@dataclass(frozen=True)
class Welcome:
    mode: str                 # "lockstep" | "realtime"
    speed: float              # simulated seconds per wall second (realtime)
    now_s: float              # the current instant
    tick_s: float             # the rig's tick (Ts)
    participant_id: int
    channels: tuple = ()      # the device channels the clock counts (names)


@dataclass(frozen=True)
class Time:
    """The clock is at now_s. Lockstep: the instant's device outputs follow, then Outputs."""
    now_s: float


@dataclass(frozen=True)
class Outputs:
    """Lockstep: what the clock's side has written to this participant on each channel it
    opened, counted from its Open; the instant's outputs are all out."""
    counts: tuple = ()        # (channel, written) pairs


@dataclass(frozen=True)
class Error:
    code: int
    text: str


@dataclass(frozen=True)
class Invalid:
    """Not a message: what the decoder skipped, and why."""
    reason: str
    data: bytes


# --- encoding ---------------------------------------------------------------------------

def _name(text: str) -> bytes:
    raw = text.encode("utf-8")
    if not raw or len(raw) > MAX_NAME:
        raise ValueError(f"a clock channel name must be 1..{MAX_NAME} bytes of UTF-8, got {text!r}")
    return bytes((len(raw),)) + raw


def _time(value: float, what: str, allow_inf: bool = False) -> bytes:
    if not isinstance(value, (int, float)) or math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ValueError(f"{what} must be a finite number of seconds, got {value!r}")
    return _F64.pack(value)


def _frame(kind: int, payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"clock message payload of {len(payload)} bytes (at most {MAX_PAYLOAD})")
    return HEADER.pack(MAGIC, kind, len(payload)) + payload


def encode(message) -> bytes:
    kind = type(message)
    if kind is Idle:
        counts = message.counts
        if len(counts) > MAX_CHANNELS:
            raise ValueError(f"at most {MAX_CHANNELS} channels, got {len(counts)}")
        parts = [_time(message.t_wake_s, "t_wake_s", allow_inf=True), bytes((len(counts),))]
        for c in counts:
            parts += (_name(c.channel), _U64X2.pack(c.written, c.read))
        return _frame(IDLE, b"".join(parts))
    if kind is Time:
        return _frame(TIME, _time(message.now_s, "now_s"))
    if kind is Outputs:
        parts = [bytes((len(message.counts),))]
        for channel, written in message.counts:
            parts += (_name(channel), _U64.pack(written))
        return _frame(OUTPUTS, b"".join(parts))
    if kind is Hello:
        return _frame(HELLO, _U16.pack(message.version) + _name(message.name))
    if kind is Open:
        return _frame(OPEN, _name(message.channel))
    if kind is Close:
        return _frame(CLOSE, _name(message.channel))
    if kind is Welcome:
        if message.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {message.mode!r}")
        if not (message.speed > 0 and math.isfinite(message.speed)):
            raise ValueError(f"speed must be a finite number > 0, got {message.speed!r}")
        _time(message.now_s, "now_s")
        return _frame(WELCOME, _WELCOME.pack(MODES.index(message.mode), message.speed, message.now_s,
                                             message.tick_s, message.participant_id)
                      + bytes((len(message.channels),)) + b"".join(_name(c) for c in message.channels))
    if kind is Error:
        text = message.text.encode("utf-8")[:MAX_PAYLOAD - 4]
        return _frame(ERROR, _U16.pack(message.code) + _U16.pack(len(text)) + text)
    raise TypeError(f"not a clock message: {message!r}")


# --- decoding ---------------------------------------------------------------------------

class _Reader:
    __slots__ = ("data", "at")

    def __init__(self, data: bytes):
        self.data, self.at = data, 0

    def take(self, n: int) -> bytes:
        if self.at + n > len(self.data):
            raise ClockProtocolError("payload too short")
        out = self.data[self.at:self.at + n]
        self.at += n
        return out

    def u8(self) -> int:
        return self.take(1)[0]

    def f64(self, what: str, allow_inf: bool = False) -> float:
        value = _F64.unpack(self.take(8))[0]
        if math.isnan(value) or (math.isinf(value) and not allow_inf):
            raise ClockProtocolError(f"{what} is {value}")
        return value

    def name(self) -> str:
        n = self.u8()
        if not 1 <= n <= MAX_NAME:
            raise ClockProtocolError(f"a name of {n} bytes")
        try:
            return self.take(n).decode("utf-8")
        except UnicodeDecodeError:
            raise ClockProtocolError("a name that is not UTF-8") from None

    def end(self) -> None:
        if self.at != len(self.data):
            raise ClockProtocolError(f"{len(self.data) - self.at} bytes after the payload")


def decode_payload(kind: int, payload: bytes):
    """The message of one frame; ClockProtocolError if the payload does not parse."""
    r = _Reader(payload)
    if kind == IDLE:
        t_wake = r.f64("t_wake_s", allow_inf=True)
        n = r.u8()
        if n > MAX_CHANNELS:
            raise ClockProtocolError(f"{n} channels (at most {MAX_CHANNELS})")
        counts = []
        for _ in range(n):
            name = r.name()
            written, read = _U64X2.unpack(r.take(16))
            counts.append(ChannelCounts(name, written, read))
        message = Idle(t_wake, tuple(counts))
    elif kind == TIME:
        message = Time(r.f64("now_s"))
    elif kind == OUTPUTS:
        n = r.u8()
        message = Outputs(tuple((r.name(), _U64.unpack(r.take(8))[0]) for _ in range(n)))
    elif kind == HELLO:
        version = _U16.unpack(r.take(2))[0]
        message = Hello(r.name(), version)
    elif kind == OPEN:
        message = Open(r.name())
    elif kind == CLOSE:
        message = Close(r.name())
    elif kind == WELCOME:
        mode, speed, now_s, tick_s, pid = _WELCOME.unpack(r.take(_WELCOME.size))
        if mode >= len(MODES):
            raise ClockProtocolError(f"mode {mode}")
        n = r.u8()
        message = Welcome(MODES[mode], speed, now_s, tick_s, pid, tuple(r.name() for _ in range(n)))
    elif kind == ERROR:
        code = _U16.unpack(r.take(2))[0]
        n = _U16.unpack(r.take(2))[0]
        message = Error(code, r.take(n).decode("utf-8", "replace"))
    else:
        raise ClockProtocolError(f"unknown message type 0x{kind:02X}")
    r.end()
    return message


class ClockDecoder:
    """Fed any bytes, yields messages and Invalid items; never raises on wire input."""

    def __init__(self):
        self._buf = bytearray()
        self.messages = 0
        self.invalid = 0

    def feed(self, data: bytes) -> list:
        buf = self._buf
        buf += data
        out = []
        while buf:
            if buf[0] != MAGIC:
                at = buf.find(MAGIC)
                junk = bytes(buf[:at if at >= 0 else len(buf)])
                del buf[:len(junk)]
                self.invalid += 1
                out.append(Invalid(f"{len(junk)} bytes that are not a frame", junk))
                continue
            if len(buf) < HEADER.size:
                break
            _, kind, length = HEADER.unpack_from(buf)
            if length > MAX_PAYLOAD:
                junk = bytes(buf[:1])
                del buf[:1]
                self.invalid += 1
                out.append(Invalid(f"a payload length of {length} (at most {MAX_PAYLOAD})", junk))
                continue
            if len(buf) < HEADER.size + length:
                break
            frame = bytes(buf[:HEADER.size + length])
            del buf[:HEADER.size + length]
            try:
                out.append(decode_payload(kind, frame[HEADER.size:]))
                self.messages += 1
            except (ClockProtocolError, struct.error) as error:
                self.invalid += 1
                out.append(Invalid(f"message type 0x{kind:02X}: {error}", frame))
        return out

    @property
    def pending(self) -> int:
        return len(self._buf)
