"""Alaris / CareFusion Asena GH syringe-pump serial protocol.

Layers (DESIGN.md, "Layering inside a protocol"):
- framing: `crc16`, `encode_frame`, `AsenaFrame`, the streaming `AsenaDecoder`
  (which also reports bad frames as `AsenaError` items when asked, so a pump can
  answer them);
- messages: one frozen dataclass per command (host -> pump) and per reply
  (pump -> host), units in field names; `encode(message)`,
  `parse_command(frame)` for the pump side (in the project's dialect, or a
  real GH's without the project extensions: `DIALECTS`), `parse_reply(frame)`
  for the host.

Nothing here raises on wire input. The byte layouts, ranges, timing and where
the project chose (the running-state token, the error reply, the alarm texts)
are specified in protocol/spec/asena.md.
"""
from __future__ import annotations

import binascii
import enum
import functools
import re
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal, InvalidOperation
from typing import Callable, ClassVar, Sequence, Union

from protocol.common import DecoderStats

# --- framing constants -------------------------------------------------------
BAUD_RATE = 38400            # 8N1, no flow control
START = b"!"
END = b"\r"
ESC = b"\x1b"                # aborts the frame being received
FIELD_SEP = "^"
CRC_SEP = "|"
MAX_FRAME_BYTES = 256        # '!' to CR inclusive; the longest real frame (INF reply) is ~90

# --- timing (simulation time in the rig) ---------------------------------------
KEEPALIVE_PERIOD_S = 1.0     # hosts re-send REMOTE_CTRL^ENABLED^key about this often
REPLY_TIMEOUT_S = 0.5        # hosts wait this long for a reply, then retry once
COMMS_RESPONSE_MAX_MS = 4000  # remote-control watchdog the pump reports (COMMS_RESPONSE_MAX)

# --- ranges -------------------------------------------------------------------
RATE_MIN_ML_H = 0.1
RATE_MAX_ML_H = 1200.0       # with a 50 ml syringe; see RATE_MAX_BY_SYRINGE_ML
RATE_DECIMALS = 2            # 0.01 ml/h resolution on the wire
VOLUME_DECIMALS = 3
PRESSURE_DECIMALS = 2
# Project's choice (the real per-syringe table is not public): the emulator's
# INF_RATE_MAX_SYRINGE answer for each syringe size it accepts.
RATE_MAX_BY_SYRINGE_ML = {5: 150.0, 10: 300.0, 20: 600.0, 30: 800.0, 50: 1200.0}

PROTOCOL_VERSION = "Asena Rev 2.1.5"   # what a real GH answered to COMMS_PROTOCOL
MASKED_KEY = "****"                     # a real GH echoes the key masked
MAX_ECHOED_NAME = 32                    # longer unknown command names are answered as "?"

# --- dialects: what a pump understands (protocol/spec/asena.md, "Dialects") -------------
DIALECT_HIL = "hil"     # the project's own: the recorded protocol plus the project extensions
DIALECT_GH = "gh"       # a real Alaris Asena GH: the recorded protocol only
DIALECTS = (DIALECT_HIL, DIALECT_GH)
DEFAULT_DIALECT = DIALECT_HIL
DIALECT_HELP = {
    DIALECT_HIL: "the project's own, with its extensions INF_CONC and ALARM_ACK",
    DIALECT_GH: "as a real Alaris Asena GH, no extensions (they get UNKNOWN_COMMAND)",
}


# --- CRC and the remote-control key --------------------------------------------
def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    binascii's CRC-CCITT (XMODEM's, in C) is that CRC when started at 0xFFFF;
    a table loop in Python cost ~6 us per INF reply, on every frame both ways."""
    return binascii.crc_hqx(data, 0xFFFF)


def crc_text(text: str) -> str:
    """The CRC of ASCII `text` as the 4 upper-case hex digits the wire carries."""
    return f"{crc16(text.encode('ascii')):04X}"


def remote_key(serial: str) -> str:
    """Remote-control key for a pump: the CRC of its serial-number text
    (`8002-51740` -> `3CC1`), sent as `REMOTE_CTRL^ENABLED^<key>`."""
    return crc_text(serial)


# --- frames -------------------------------------------------------------------
# printable ASCII; '!' starts a frame, '^' and '|' are separators (a regex: every frame
# is checked, and a test of each character costs more than the rest of the encoding)
_FIELD_TEXT = re.compile(r"[\x20\x22-\x5d\x5f-\x7b\x7d\x7e]*")
_FRAME_TEXT = re.compile(rb"[\x20-\x7b\x7d\x7e]*")     # printable ASCII but '|'
_JOINED_TEXT = re.compile(r"[\x20\x22-\x7b\x7d\x7e]*")   # fields joined by '^': no '!', no '|'


def _field_ok(text: str) -> bool:
    return _FIELD_TEXT.fullmatch(text) is not None


@dataclass(frozen=True)
class AsenaFrame:
    """One checked frame: its `^`-separated fields (command name first)."""

    fields: tuple[str, ...]

    @property
    def command(self) -> str:
        return self.fields[0]

    @property
    def args(self) -> tuple[str, ...]:
        return self.fields[1:]


def encode_frame(fields: Sequence[str]) -> bytes:
    """`!` + fields joined by `^` + `|` + CRC (4 upper-case hex) + CR.

    Raises ValueError for fields a frame cannot carry (a programming error,
    never wire input).
    """
    fields = tuple(fields)
    if not fields or not fields[0]:
        raise ValueError("an Asena frame needs a non-empty command name as its first field")
    # One check of the joined text (fields may not hold '^': the count says so) instead of
    # one per field: the INF reply has 14; the message of a bad field names the field.
    try:
        text = FIELD_SEP.join(fields)
    except TypeError:
        text = None
    if (text is None or _JOINED_TEXT.fullmatch(text) is None
            or text.count(FIELD_SEP) != len(fields) - 1):
        for field in fields:
            if not isinstance(field, str) or not _field_ok(field):
                raise ValueError(
                    f"Asena field {field!r}: only printable ASCII without '!', '^', '|' is allowed")
    body = text.encode("ascii")
    frame = b"!%s|%04X\r" % (body, crc16(body))
    if len(frame) > MAX_FRAME_BYTES:
        raise ValueError(f"Asena frame of {len(frame)} bytes exceeds {MAX_FRAME_BYTES}")
    return frame


class FrameFault(str, enum.Enum):
    """Why the decoder refused a frame."""

    BAD_CRC = "bad_crc"        # well formed, CRC does not match
    MALFORMED = "malformed"    # no `|` + 4 upper-case hex digits, bad characters, empty command
    TOO_LONG = "too_long"      # more than MAX_FRAME_BYTES without a CR
    TRUNCATED = "truncated"    # a new `!` arrived before the CR


@dataclass(frozen=True)
class AsenaError:
    """A refused frame, reported in wire order among the frames (when the
    decoder was built with `report_errors=True`) so a pump can answer it."""

    reason: FrameFault
    raw: bytes                 # the frame's bytes as received (capped at MAX_FRAME_BYTES)


_DELIMITERS = re.compile(rb"[!\r\x1b]")
_START_BYTE, _END_BYTE = START[0], END[0]
_CRC_SEP_BYTES = CRC_SEP.encode()
_CRC_DIGITS = re.compile(rb"[0-9A-F]{4}")


class AsenaDecoder:
    """Streaming frame decoder: feed any bytes, get frames back.

    - bytes outside frames (before `!`, after a refused frame) are counted in
      `stats.skipped_bytes`;
    - refused frames (bad CRC, malformed, too long, truncated by a new `!`) are
      counted in `stats.rejected` and, with `report_errors=True`, returned as
      `AsenaError` items in wire order among the frames;
    - ESC abandons the frame being received: counted in `aborted` (its bytes
      in `skipped_bytes`), never reported as an error;
    - a new `!` always starts a new frame, so every intact frame is recovered
      whatever garbage surrounds it.
    The buffer never holds more than MAX_FRAME_BYTES. Never raises.
    """

    def __init__(self, report_errors: bool = False, max_frame_bytes: int = MAX_FRAME_BYTES):
        self.stats = DecoderStats()
        self.aborted = 0
        self.report_errors = report_errors
        self._max_text = max_frame_bytes - 2     # room for '!' and CR
        self._buf = bytearray()
        self._in_frame = False

    @property
    def buffered(self) -> int:
        """Bytes held for a frame not yet complete."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[AsenaFrame | AsenaError]:
        out: list[AsenaFrame | AsenaError] = []
        data = bytes(data)
        i, n = 0, len(data)
        if (not self._in_frame and n >= 2 and data[0] == _START_BYTE and data[-1] == _END_BYTE
                and n - 2 <= self._max_text and data.count(START) == 1 and data.count(END) == 1
                and ESC not in data):
            # One whole frame and nothing else, as a read almost always returns it: what
            # the loop below would do, without its steps (a frame per command, both ends).
            self._buf[:] = data[1:-1]
            self._finish(out)
            return out
        while i < n:
            if not self._in_frame:
                j = data.find(START, i)
                if j < 0:
                    self.stats.skipped_bytes += n - i
                    break
                self.stats.skipped_bytes += j - i
                self._in_frame = True
                self._buf.clear()
                i = j + 1
                continue
            m = _DELIMITERS.search(data, i)
            k = m.start() if m else n
            if len(self._buf) + (k - i) > self._max_text:
                take = self._max_text - len(self._buf) + 1   # one byte past the limit
                self._buf += data[i:i + take]
                self._refuse(out, FrameFault.TOO_LONG)
                i += take
                continue
            self._buf += data[i:k]
            if not m:
                break
            delimiter = data[k:k + 1]
            if delimiter == END:
                self._finish(out)
                i = k + 1
            elif delimiter == START:
                self._refuse(out, FrameFault.TRUNCATED)
                i = k            # the '!' opens the next frame
            else:                # ESC
                self.aborted += 1
                self.stats.skipped_bytes += 1 + len(self._buf) + 1
                self._reset()
                i = k + 1
        return out

    def _reset(self) -> None:
        self._buf.clear()
        self._in_frame = False

    def _refuse(self, out: list, reason: FrameFault, raw: bytes | None = None) -> None:
        self.stats.rejected += 1
        if self.report_errors:
            raw = raw if raw is not None else bytes(START + self._buf)
            out.append(AsenaError(reason, raw[:self._max_text + 2]))
        self._reset()

    def _finish(self, out: list) -> None:
        body = bytes(self._buf)
        text, sep, crc = body.rpartition(_CRC_SEP_BYTES)
        # upper case only: 'a' vs 'A' is one bit, and must not pass as the same digit
        if not sep or _CRC_DIGITS.fullmatch(crc) is None:
            return self._refuse(out, FrameFault.MALFORMED, START + body + END)
        if crc16(text) != int(crc, 16):
            return self._refuse(out, FrameFault.BAD_CRC, START + body + END)
        if _FRAME_TEXT.fullmatch(text) is None:
            return self._refuse(out, FrameFault.MALFORMED, START + body + END)
        fields = tuple(text.decode("ascii").split(FIELD_SEP))
        if not fields[0]:
            return self._refuse(out, FrameFault.MALFORMED, START + body + END)
        self.stats.messages += 1
        self._reset()
        out.append(AsenaFrame(fields))


# --- numbers on the wire -------------------------------------------------------
_DECIMAL = re.compile(r"-?[0-9]{1,9}(\.[0-9]{0,9})?")
_UNSIGNED = re.compile(r"[0-9]{1,9}")
_HMS = re.compile(r"([0-9]{2}):([0-5][0-9]):([0-5][0-9])")
TIME_REMAINING_OVER_24H = "24+"


def parse_decimal(text: str, places: int) -> float | None:
    """A plain decimal (`12`, `12.0`, `3.456`, `-50.00`) rounded half-up to
    `places`; None for anything else (NaN, inf, exponents, signs, spaces...)."""
    match = _DECIMAL.fullmatch(text)
    if not match:
        return None
    decimals = match.group(1)
    if decimals is None or len(decimals) - 1 <= places:
        # nothing to round: float() reads the same decimal value as Decimal would
        return float(text) + 0.0    # + 0.0 turns -0.0 into 0.0
    value = Decimal(text).quantize(Decimal(1).scaleb(-places), rounding=ROUND_HALF_UP)
    return float(value) + 0.0


def format_decimal(value: float, places: int) -> str:
    """`value` with exactly `places` decimals, rounded half-up like parse_decimal."""
    if not isinstance(value, (int, float)) or not abs(value) < 1e9:   # also NaN, inf
        raise ValueError(f"cannot put {value!r} on the wire")
    # Fast path, same result: round the shortest repr's digits half-up as text
    # (Decimal costs ~1.3 us a number, and an INF reply carries three).
    text = repr(float(value))
    if "e" not in text and places > 0:
        sign, digits = ("-", text[1:]) if text[0] == "-" else ("", text)
        whole, _, fraction = digits.partition(".")
        units = int(whole + fraction[:places].ljust(places, "0"))
        if len(fraction) > places and fraction[places] >= "5":   # discarded part >= half: away from 0
            units += 1
        if units == 0:
            sign = ""                                            # no "-0.00"
        digits = str(units).rjust(places + 1, "0")
        return f"{sign}{digits[:-places]}.{digits[-places:]}"
    try:
        exact = Decimal(repr(float(value))).quantize(
            Decimal(1).scaleb(-places), rounding=ROUND_HALF_UP)
    except InvalidOperation as error:
        raise ValueError(f"cannot put {value!r} on the wire") from error
    return f"{abs(exact) if exact == 0 else exact:.{places}f}"


def _parse_uint(text: str) -> int | None:
    return int(text) if _UNSIGNED.fullmatch(text) else None


def _format_time_remaining(time_s: int | None) -> str:
    if time_s is None or time_s >= 24 * 3600:
        return TIME_REMAINING_OVER_24H
    if time_s < 0:
        raise ValueError(f"time remaining {time_s} s is negative")
    return f"{time_s // 3600:02d}:{time_s // 60 % 60:02d}:{time_s % 60:02d}"


def _parse_time_remaining(text: str) -> tuple[bool, int | None]:
    if text == TIME_REMAINING_OVER_24H:
        return True, None
    m = _HMS.fullmatch(text)
    if not m:
        return False, None
    h, mi, s = (int(g) for g in m.groups())
    return True, h * 3600 + mi * 60 + s


# --- states, alarms, error codes -------------------------------------------------
class InfState(str, enum.Enum):
    """Field 3 of the INF reply. SET and HLD occur in public captures; RUN is
    the project's token for "infusing" (no public capture of a running pump)."""

    SETUP = "SET"      # programmed, not started since power-up
    RUNNING = "RUN"    # infusing
    HOLD = "HLD"       # stopped: INF_STOP, an alarm that stops, or remote control lost


class AsenaAlarm(str, enum.Enum):
    """Alarm codes (from a public driver's list of real GH codes; meanings as
    the project reads the names)."""

    NONE = "AL_NOALM"
    OCCLUSION = "AL_OCCLU"
    NEAR_EMPTY = "AL_NEOIN"    # near end of infusion: syringe nearly empty
    EMPTY = "AL_EOIST"         # end of infusion, stopped: syringe empty
    COMMS_LOST = "AL_COMTO"    # communications time-out: remote control interrupted
    LOW_BATTERY = "AL_LWBAT"
    FAULT = "AL_FAULT"


ALARM_TEXTS = {
    AsenaAlarm.NONE: " ",
    AsenaAlarm.OCCLUSION: "OCCLUSION",
    AsenaAlarm.NEAR_EMPTY: "NEAR END OF INFUSION",
    AsenaAlarm.EMPTY: "END OF INFUSION",
    AsenaAlarm.COMMS_LOST: "COMMS TIMEOUT",
    AsenaAlarm.LOW_BATTERY: "LOW BATTERY",
    AsenaAlarm.FAULT: "PUMP FAULT",
}


class ErrorCode(str, enum.Enum):
    """Third field of the project's error reply `!ERROR^<command or ?>^<code>^<text>`."""

    UNKNOWN_COMMAND = "UNKNOWN_COMMAND"
    BAD_CRC = "BAD_CRC"
    BAD_FRAME = "BAD_FRAME"          # malformed or too long
    BAD_ARGUMENT = "BAD_ARGUMENT"    # wrong number of fields, not a number, wrong unit
    OUT_OF_RANGE = "OUT_OF_RANGE"
    NOT_REMOTE = "NOT_REMOTE"        # needs remote control, which is not enabled
    BAD_KEY = "BAD_KEY"              # REMOTE_CTRL/REMOTE_CFG key is not remote_key(serial)
    ALARM_ACTIVE = "ALARM_ACTIVE"    # INF_START while an alarm that stops the pump is active
    NO_SYRINGE = "NO_SYRINGE"        # INF_START with no syringe confirmed


_ERROR_TEXTS = {
    ErrorCode.UNKNOWN_COMMAND: "unknown command",
    ErrorCode.BAD_CRC: "bad CRC",
    ErrorCode.BAD_FRAME: "malformed frame",
    ErrorCode.BAD_ARGUMENT: "bad argument",
    ErrorCode.OUT_OF_RANGE: "value out of range",
    ErrorCode.NOT_REMOTE: "remote control not enabled",
    ErrorCode.BAD_KEY: "wrong remote control key",
    ErrorCode.ALARM_ACTIVE: "alarm active",
    ErrorCode.NO_SYRINGE: "no syringe confirmed",
}


def _token(value) -> str:
    # enum members go on the wire as their value (str() of a str-Enum is its name)
    return value.value if isinstance(value, enum.Enum) else value


def _known(enum_type, token: str):
    # known tokens become enum members (equal to their text), others stay text
    try:
        return enum_type(token)
    except ValueError:
        return token


# --- messages: commands (host -> pump) ---------------------------------------------
class AsenaCommand:
    NAME: ClassVar[str]
    NEEDS_REMOTE: ClassVar[bool] = False   # refused with NOT_REMOTE outside remote control

    def fields(self) -> tuple[str, ...]:
        return (self.NAME,)


@dataclass(frozen=True)
class InstSerialNoQuery(AsenaCommand):
    NAME: ClassVar[str] = "INST_SERIALNO"


@dataclass(frozen=True)
class CommsProtocolQuery(AsenaCommand):
    NAME: ClassVar[str] = "COMMS_PROTOCOL"


@dataclass(frozen=True)
class CommsResponseMaxQuery(AsenaCommand):
    NAME: ClassVar[str] = "COMMS_RESPONSE_MAX"


@dataclass(frozen=True)
class _RemoteCommand(AsenaCommand):
    enabled: bool
    key: str = ""        # remote_key(serial) when enabling; empty when disabling

    def __post_init__(self):
        if self.enabled != bool(self.key):
            raise ValueError(f"{self.NAME}: a key is needed to enable, and only then")

    def fields(self) -> tuple[str, ...]:
        return (self.NAME, "ENABLED", self.key) if self.enabled else (self.NAME, "DISABLED")


@dataclass(frozen=True)
class RemoteCtrl(_RemoteCommand):
    """Take (and keep: re-send every KEEPALIVE_PERIOD_S) or release remote control."""

    NAME: ClassVar[str] = "REMOTE_CTRL"


@dataclass(frozen=True)
class RemoteCfg(_RemoteCommand):
    """Allow or forbid remote configuration (hosts send it along with REMOTE_CTRL)."""

    NAME: ClassVar[str] = "REMOTE_CFG"


@dataclass(frozen=True)
class StatusQuery(AsenaCommand):
    NAME: ClassVar[str] = "INF"


@dataclass(frozen=True)
class RateQuery(AsenaCommand):
    NAME: ClassVar[str] = "INF_RATE"


@dataclass(frozen=True)
class RateSet(AsenaCommand):
    """Program the rate. Not 0: a stop is INF_STOP."""

    NAME: ClassVar[str] = "INF_RATE"
    NEEDS_REMOTE: ClassVar[bool] = True
    rate_ml_h: float

    def fields(self) -> tuple[str, ...]:
        return (self.NAME, format_decimal(self.rate_ml_h, RATE_DECIMALS), "ml/h")


@dataclass(frozen=True)
class InfStart(AsenaCommand):
    NAME: ClassVar[str] = "INF_START"
    NEEDS_REMOTE: ClassVar[bool] = True


@dataclass(frozen=True)
class InfStop(AsenaCommand):
    NAME: ClassVar[str] = "INF_STOP"
    NEEDS_REMOTE: ClassVar[bool] = True


@dataclass(frozen=True)
class VolumeInfusedQuery(AsenaCommand):
    NAME: ClassVar[str] = "INF_VI"


@dataclass(frozen=True)
class VolumeInfusedClear(AsenaCommand):
    NAME: ClassVar[str] = "INF_VI_CLEAR"
    NEEDS_REMOTE: ClassVar[bool] = True


@dataclass(frozen=True)
class SyringeStatusQuery(AsenaCommand):
    NAME: ClassVar[str] = "SYRINGE_STATUS"


@dataclass(frozen=True)
class RateMaxSyringeQuery(AsenaCommand):
    NAME: ClassVar[str] = "INF_RATE_MAX_SYRINGE"


@dataclass(frozen=True)
class AlarmQuery(AsenaCommand):
    NAME: ClassVar[str] = "ALARM"


Command = Union[
    InstSerialNoQuery, CommsProtocolQuery, CommsResponseMaxQuery, RemoteCtrl, RemoteCfg,
    StatusQuery, RateQuery, RateSet, InfStart, InfStop, VolumeInfusedQuery,
    VolumeInfusedClear, SyringeStatusQuery, RateMaxSyringeQuery, AlarmQuery,
]
COMMAND_TYPES: tuple[type, ...] = Command.__args__


# --- messages: replies (pump -> host); every reply echoes the command name ---------
class AsenaReply:
    NAME: ClassVar[str]

    def fields(self) -> tuple[str, ...]:
        return (self.NAME,)


@dataclass(frozen=True)
class SerialNoReply(AsenaReply):
    NAME: ClassVar[str] = "INST_SERIALNO"
    serial: str

    def fields(self):
        return (self.NAME, self.serial)


@dataclass(frozen=True)
class CommsProtocolReply(AsenaReply):
    NAME: ClassVar[str] = "COMMS_PROTOCOL"
    version: str = PROTOCOL_VERSION

    def fields(self):
        return (self.NAME, self.version)


@dataclass(frozen=True)
class CommsResponseMaxReply(AsenaReply):
    NAME: ClassVar[str] = "COMMS_RESPONSE_MAX"
    response_max_ms: int = COMMS_RESPONSE_MAX_MS

    def fields(self):
        return (self.NAME, str(self.response_max_ms), "ms")


@dataclass(frozen=True)
class _RemoteReply(AsenaReply):
    enabled: bool
    # Of `ENABLED^****^PERMIT^0^ms` only ENABLED is understood; the rest is
    # carried as recorded (meaning not public). Ignored when disabled.
    permission: str = "PERMIT"
    time_ms: int = 0

    def fields(self):
        if not self.enabled:
            return (self.NAME, "DISABLED")
        return (self.NAME, "ENABLED", MASKED_KEY, self.permission, str(self.time_ms), "ms")


@dataclass(frozen=True)
class RemoteCtrlReply(_RemoteReply):
    NAME: ClassVar[str] = "REMOTE_CTRL"


@dataclass(frozen=True)
class RemoteCfgReply(_RemoteReply):
    NAME: ClassVar[str] = "REMOTE_CFG"


@dataclass(frozen=True)
class StatusReply(AsenaReply):
    """Reply to INF:
    `INF^serial^alarm flag^state^rate^ml/h^drug^volume^ml^pressure^mmHg^time left^log type^log id`."""

    NAME: ClassVar[str] = "INF"
    serial: str
    alarm_active: bool               # wire "A" / "-"
    state: InfState | str            # InfState member, or an unknown token from a real pump
    rate_ml_h: float                 # being delivered now: 0.00 unless running
    volume_infused_ml: float
    pressure_mmhg: float             # line pressure
    time_remaining_s: int | None     # until the syringe is empty at the set rate; None = "24+" (24 h or more, or unknown)
    log_id: int                      # id of the latest event-log entry
    drug: str = ""
    log_type: str = "EVENT"

    def fields(self):
        return (
            self.NAME, self.serial, "A" if self.alarm_active else "-", _token(self.state),
            format_decimal(self.rate_ml_h, RATE_DECIMALS), "ml/h", self.drug,
            format_decimal(self.volume_infused_ml, VOLUME_DECIMALS), "ml",
            format_decimal(self.pressure_mmhg, PRESSURE_DECIMALS), "mmHg",
            _format_time_remaining(self.time_remaining_s), self.log_type, str(self.log_id),
        )

    @property
    def running(self) -> bool:
        return self.state == InfState.RUNNING


@dataclass(frozen=True)
class RateReply(AsenaReply):
    """Reply to INF_RATE (query or set): the programmed rate."""

    NAME: ClassVar[str] = "INF_RATE"
    rate_ml_h: float

    def fields(self):
        return (self.NAME, format_decimal(self.rate_ml_h, RATE_DECIMALS), "ml/h")


@dataclass(frozen=True)
class InfStartReply(AsenaReply):
    NAME: ClassVar[str] = "INF_START"


@dataclass(frozen=True)
class InfStopReply(AsenaReply):
    NAME: ClassVar[str] = "INF_STOP"


@dataclass(frozen=True)
class VolumeInfusedReply(AsenaReply):
    """Reply to INF_VI (project's layout: not in public captures)."""

    NAME: ClassVar[str] = "INF_VI"
    volume_infused_ml: float

    def fields(self):
        return (self.NAME, format_decimal(self.volume_infused_ml, VOLUME_DECIMALS), "ml")


@dataclass(frozen=True)
class VolumeInfusedClearReply(AsenaReply):
    NAME: ClassVar[str] = "INF_VI_CLEAR"


SYRINGE_CONFIRMED = "CONF"
SYRINGE_NONE = "NONE"     # project's token: no syringe loaded


@dataclass(frozen=True)
class SyringeStatusReply(AsenaReply):
    NAME: ClassVar[str] = "SYRINGE_STATUS"
    brand: str                  # e.g. "BD PLASTIPAK"
    size_ml: int                # nominal size, on the wire right-aligned in 3 characters
    status: str = SYRINGE_CONFIRMED

    def fields(self):
        if not 0 <= self.size_ml <= 999:
            raise ValueError(f"syringe size {self.size_ml} ml not in 0..999")
        return (self.NAME, self.brand, f"{self.size_ml:3d}", self.status)


@dataclass(frozen=True)
class RateMaxSyringeReply(AsenaReply):
    NAME: ClassVar[str] = "INF_RATE_MAX_SYRINGE"
    rate_max_ml_h: float

    def fields(self):
        return (self.NAME, format_decimal(self.rate_max_ml_h, RATE_DECIMALS), "ml/h")


@dataclass(frozen=True)
class AlarmReply(AsenaReply):
    """Reply to ALARM: the highest-priority active alarm, `AL_NOALM` if none."""

    NAME: ClassVar[str] = "ALARM"
    code: AsenaAlarm | str = AsenaAlarm.NONE   # unknown codes from a real pump stay text
    text: str = " "
    extra: str = " "      # fourth field, " " in the recorded reply; meaning not public

    @classmethod
    def for_alarm(cls, alarm: AsenaAlarm) -> "AlarmReply":
        return cls(alarm, ALARM_TEXTS[alarm])

    @property
    def active(self) -> bool:
        return self.code != AsenaAlarm.NONE

    def fields(self):
        return (self.NAME, _token(self.code), self.text, self.extra)


@dataclass(frozen=True)
class ErrorReply(AsenaReply):
    """Project's error reply: `ERROR^<command name, or ? if unreadable>^<code>^<text>`."""

    NAME: ClassVar[str] = "ERROR"
    command: str
    code: ErrorCode | str
    text: str = ""

    def fields(self):
        return (self.NAME, self.command or "?", _token(self.code), self.text)


Reply = Union[
    SerialNoReply, CommsProtocolReply, CommsResponseMaxReply, RemoteCtrlReply, RemoteCfgReply,
    StatusReply, RateReply, InfStartReply, InfStopReply, VolumeInfusedReply,
    VolumeInfusedClearReply, SyringeStatusReply, RateMaxSyringeReply, AlarmReply, ErrorReply,
]
REPLY_TYPES: tuple[type, ...] = Reply.__args__


@dataclass(frozen=True)
class UnparsedReply:
    """A checked frame the host side could not read as a reply (not an exception)."""

    fields: tuple[str, ...]
    reason: str


def encode(message: AsenaCommand | AsenaReply) -> bytes:
    """Any command or reply as a frame."""
    return encode_frame(message.fields())


def encode_command(command: AsenaCommand) -> bytes:
    if not isinstance(command, AsenaCommand):
        raise TypeError(f"{command!r} is not an Asena command")
    return _encoded_command(command)


# Commands are frozen (hashable) and a host repeats a few of them every cycle (the
# keep-alive, INF): their frames are built once.
_encoded_command = functools.lru_cache(maxsize=64)(encode)


def encode_reply(reply: AsenaReply) -> bytes:
    if not isinstance(reply, AsenaReply):
        raise TypeError(f"{reply!r} is not an Asena reply")
    return encode(reply)


def error_reply(command: str, code: ErrorCode, text: str = "") -> ErrorReply:
    return ErrorReply(command, code, text or _ERROR_TEXTS[code])


def error_reply_for(error: AsenaError) -> ErrorReply | None:
    """What a pump answers to a refused frame; None for a truncated frame
    (found only when the next frame starts, which gets its own reply)."""
    if error.reason == FrameFault.BAD_CRC:
        return error_reply("?", ErrorCode.BAD_CRC)
    if error.reason in (FrameFault.MALFORMED, FrameFault.TOO_LONG):
        return error_reply("?", ErrorCode.BAD_FRAME)
    return None


# --- parsing commands (pump side) ---------------------------------------------------
def _parse_rate_set(args, rate_max_ml_h):
    if len(args) != 2 or args[1] != "ml/h":
        return error_reply("INF_RATE", ErrorCode.BAD_ARGUMENT, "expected fields INF_RATE, <rate>, ml/h")
    rate = parse_decimal(args[0], RATE_DECIMALS)
    if rate is None:
        return error_reply("INF_RATE", ErrorCode.BAD_ARGUMENT, "rate is not a number")
    if not RATE_MIN_ML_H <= rate <= rate_max_ml_h:
        return error_reply(
            "INF_RATE", ErrorCode.OUT_OF_RANGE,
            f"rate {args[0]} not in {RATE_MIN_ML_H:.2f}..{rate_max_ml_h:.2f} ml/h")
    return RateSet(rate)


def _remote_parser(cls):
    def parse(args, _rate_max):
        if args == ("DISABLED",):
            return cls(False)
        if len(args) == 2 and args[0] == "ENABLED" and args[1]:
            return cls(True, args[1])
        return error_reply(cls.NAME, ErrorCode.BAD_ARGUMENT,
                           "expected fields ENABLED, <key> or DISABLED")
    return parse


def _no_args(cls):
    def parse(args, _rate_max):
        if args:
            return error_reply(cls.NAME, ErrorCode.BAD_ARGUMENT, "takes no arguments")
        return cls()
    return parse


_COMMAND_PARSERS: dict[str, Callable] = {
    cls.NAME: _no_args(cls) for cls in (
        InstSerialNoQuery, CommsProtocolQuery, CommsResponseMaxQuery, StatusQuery,
        InfStart, InfStop, VolumeInfusedQuery, VolumeInfusedClear, SyringeStatusQuery,
        RateMaxSyringeQuery, AlarmQuery)
}
_COMMAND_PARSERS["REMOTE_CTRL"] = _remote_parser(RemoteCtrl)
_COMMAND_PARSERS["REMOTE_CFG"] = _remote_parser(RemoteCfg)
_COMMAND_PARSERS["INF_RATE"] = (
    lambda args, rate_max: RateQuery() if not args else _parse_rate_set(args, rate_max))


def parse_command(frame: AsenaFrame, rate_max_ml_h: float = RATE_MAX_ML_H,
                  dialect: str = DEFAULT_DIALECT) -> Command | ErrorReply:
    """A frame from the host as a typed command, or the ErrorReply the pump
    should send (unknown command, bad argument, rate outside
    RATE_MIN_ML_H..rate_max_ml_h, which a pump sets to its syringe's limit).
    Remote-control and alarm checks are the pump's (see NEEDS_REMOTE).

    `dialect` (DIALECTS): "hil" reads the project extensions too; "gh" does
    not know them, as a real GH: their names get UNKNOWN_COMMAND like any other
    unknown name, whatever their fields. Raises ValueError for an unknown
    dialect (a programming error, never wire input)."""
    if dialect not in DIALECTS:
        raise ValueError(f"Asena dialect must be one of {', '.join(DIALECTS)}, got {dialect!r}")
    parser = _COMMAND_PARSERS.get(frame.command)
    if parser is None or (dialect != DIALECT_HIL and frame.command in EXTENSION_COMMAND_NAMES):
        # echo the name only while the reply stays well inside MAX_FRAME_BYTES
        name = frame.command if len(frame.command) <= MAX_ECHOED_NAME else "?"
        return error_reply(name, ErrorCode.UNKNOWN_COMMAND)
    return parser(frame.args, rate_max_ml_h)


# --- parsing replies (host side) ---------------------------------------------------
class _Bad(Exception):
    """Internal: a reply field did not parse (never escapes parse_reply)."""


def _need(value, what: str):
    if value is None:
        raise _Bad(what)
    return value


def _expect(args, count: int, units: dict[int, str] | None = None):
    if len(args) != count:
        raise _Bad(f"expected {count} fields after the name, got {len(args)}")
    for index, unit in (units or {}).items():
        if args[index] != unit:
            raise _Bad(f"field {index + 1}: expected unit {unit!r}, got {args[index]!r}")


def _reply_serial(args):
    _expect(args, 1)
    return SerialNoReply(_need(args[0] or None, "empty serial number"))


def _reply_protocol(args):
    _expect(args, 1)
    return CommsProtocolReply(args[0])


def _reply_response_max(args):
    _expect(args, 2, {1: "ms"})
    return CommsResponseMaxReply(_need(_parse_uint(args[0]), "response max is not a number"))


def _remote_reply(cls):
    def parse(args):
        if not args or args[0] not in ("ENABLED", "DISABLED") or len(args) not in (1, 5):
            raise _Bad("expected ENABLED^****^<permission>^<n>^ms or DISABLED")
        if args[0] == "DISABLED":
            return cls(False)
        if len(args) == 1:
            return cls(True)
        if args[4] != "ms":
            raise _Bad("expected unit 'ms'")
        return cls(True, args[2], _need(_parse_uint(args[3]), "time is not a number"))
    return parse


def _reply_status(args):
    _expect(args, 13, {4: "ml/h", 7: "ml", 9: "mmHg"})
    flags = {"A": True, "-": False}
    if args[1] not in flags:
        raise _Bad(f"alarm flag {args[1]!r} is not 'A' or '-'")
    if not args[2]:
        raise _Bad("empty state")
    ok, time_s = _parse_time_remaining(args[10])
    if not ok:
        raise _Bad(f"time remaining {args[10]!r} is not HH:MM:SS or 24+")
    return StatusReply(
        serial=args[0], alarm_active=flags[args[1]], state=_known(InfState, args[2]),
        rate_ml_h=_need(parse_decimal(args[3], RATE_DECIMALS), "rate is not a number"),
        drug=args[5],
        volume_infused_ml=_need(parse_decimal(args[6], VOLUME_DECIMALS), "volume is not a number"),
        pressure_mmhg=_need(parse_decimal(args[8], PRESSURE_DECIMALS), "pressure is not a number"),
        time_remaining_s=time_s, log_type=args[11],
        log_id=_need(_parse_uint(args[12]), "log id is not a number"),
    )


def _rate_reply(cls):
    def parse(args):
        _expect(args, 2, {1: "ml/h"})
        return cls(_need(parse_decimal(args[0], RATE_DECIMALS), "rate is not a number"))
    return parse


def _reply_vi(args):
    _expect(args, 2, {1: "ml"})
    return VolumeInfusedReply(_need(parse_decimal(args[0], VOLUME_DECIMALS), "volume is not a number"))


def _reply_syringe(args):
    _expect(args, 3)
    size = _need(_parse_uint(args[1].lstrip(" ")), "syringe size is not a number")
    return SyringeStatusReply(args[0], size, args[2])


def _reply_alarm(args):
    if not 1 <= len(args) <= 3 or not args[0]:
        raise _Bad("expected ALARM^<code>^<text>^<extra>")
    rest = tuple(args[1:]) + ("",) * (3 - len(args))
    return AlarmReply(_known(AsenaAlarm, args[0]), *rest)


def _reply_error(args):
    _expect(args, 3)
    return ErrorReply(args[0], _known(ErrorCode, args[1]), args[2])


def _echo(cls):
    def parse(args):
        _expect(args, 0)
        return cls()
    return parse


_REPLY_PARSERS: dict[str, Callable] = {
    "INST_SERIALNO": _reply_serial,
    "COMMS_PROTOCOL": _reply_protocol,
    "COMMS_RESPONSE_MAX": _reply_response_max,
    "REMOTE_CTRL": _remote_reply(RemoteCtrlReply),
    "REMOTE_CFG": _remote_reply(RemoteCfgReply),
    "INF": _reply_status,
    "INF_RATE": _rate_reply(RateReply),
    "INF_START": _echo(InfStartReply),
    "INF_STOP": _echo(InfStopReply),
    "INF_VI": _reply_vi,
    "INF_VI_CLEAR": _echo(VolumeInfusedClearReply),
    "SYRINGE_STATUS": _reply_syringe,
    "INF_RATE_MAX_SYRINGE": _rate_reply(RateMaxSyringeReply),
    "ALARM": _reply_alarm,
    "ERROR": _reply_error,
}


def parse_reply(frame: AsenaFrame) -> Reply | UnparsedReply:
    """A frame from the pump as a typed reply, or UnparsedReply saying why not."""
    parser = _REPLY_PARSERS.get(frame.command)
    if parser is None:
        return UnparsedReply(frame.fields, f"unknown reply {frame.command!r}")
    try:
        return parser(frame.args)
    except _Bad as bad:
        return UnparsedReply(frame.fields, f"{frame.command}: {bad}")


# --- project extensions (not in any public capture of a real GH) ----------------------
# A real GH's drug library shows the drug's name (INF field 6) but no public
# driver reads a concentration from the pump, and no public command
# acknowledges an alarm. The project adds two commands, clearly outside the
# recorded protocol (EXTENSION_COMMAND_TYPES, EXTENSION_REPLY_TYPES; see
# protocol/spec/asena.md, "Project extensions"). A real GH answers them with
# its own error; a host then falls back to a configured concentration. The
# "gh" dialect of parse_command does not know them (UNKNOWN_COMMAND).
CONCENTRATION_DECIMALS = 3


@dataclass(frozen=True)
class ConcentrationQuery(AsenaCommand):
    """`INF_CONC`: the drug concentration the pump was programmed with (project)."""

    NAME: ClassVar[str] = "INF_CONC"


@dataclass(frozen=True)
class AlarmAck(AsenaCommand):
    """`ALARM_ACK`: acknowledge the latched alarms whose cause is gone (project)."""

    NAME: ClassVar[str] = "ALARM_ACK"
    NEEDS_REMOTE: ClassVar[bool] = True


@dataclass(frozen=True)
class ConcentrationReply(AsenaReply):
    """`INF_CONC^<mg/ml, 3 dp>^mg/ml` (project)."""

    NAME: ClassVar[str] = "INF_CONC"
    concentration_mg_ml: float

    def fields(self):
        return (self.NAME, format_decimal(self.concentration_mg_ml, CONCENTRATION_DECIMALS), "mg/ml")


@dataclass(frozen=True)
class AlarmAckReply(AsenaReply):
    """`ALARM_ACK`: done; ALARM tells what is still latched (project)."""

    NAME: ClassVar[str] = "ALARM_ACK"


EXTENSION_COMMAND_TYPES: tuple[type, ...] = (ConcentrationQuery, AlarmAck)
EXTENSION_REPLY_TYPES: tuple[type, ...] = (ConcentrationReply, AlarmAckReply)
# what the "gh" dialect does not know (parse_command answers UNKNOWN_COMMAND)
EXTENSION_COMMAND_NAMES: frozenset[str] = frozenset(cls.NAME for cls in EXTENSION_COMMAND_TYPES)


def _reply_concentration(args):
    _expect(args, 2, {1: "mg/ml"})
    value = _need(parse_decimal(args[0], CONCENTRATION_DECIMALS), "concentration is not a number")
    if not value > 0:
        raise _Bad("concentration must be > 0")
    return ConcentrationReply(value)


_COMMAND_PARSERS["INF_CONC"] = _no_args(ConcentrationQuery)
_COMMAND_PARSERS["ALARM_ACK"] = _no_args(AlarmAck)
_REPLY_PARSERS["INF_CONC"] = _reply_concentration
_REPLY_PARSERS["ALARM_ACK"] = _echo(AlarmAckReply)
