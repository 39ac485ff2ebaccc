"""BIS monitor, ASCII mode (Aspect / Covidien A-2000, BIS Vista): records, encoder, decoder.

The byte layout is specified in protocol/spec/bis.md. In short: each record the
monitor sends is NUL, a line of `|`-separated fields, CR LF. Fields are padded
to 8 characters (numbers right-aligned, words left-aligned), the time field to
19 and, on the real monitor, the DSC field to 9. A data line has 35 fields: the
time, 7 system fields, then three channel blocks (Ch. 1, Ch. 2, Ch. 12) of 9.

"No value" is None, explicitly:
- a negative number in a channel field (the monitor writes -3276.8, i.e. the
  binary sentinel -32768 / 10, for an invalid value; none of these quantities
  can be negative);
- every processed value of a channel (SR, SEF, BIS, TOTPOW, EMGLOW, SQI) whose
  BISBIT has bit 15 set (0x8000: the monitor computed no BIS on it; with no
  sensor it sends 0.0 there, with ARTF2 06001000);
- an impedance of 3277 kOhm or more (32768 / 10, the "not measured" marker);
- a blank field.
BISBIT, IMPEDNCE and ARTF2 themselves are kept as sent.
"""
from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass
from datetime import datetime

from protocol.common import DecoderStats

BAUD = 9600
DATA_INTERVAL_S = 5.0           # one data line every 5 s on the real monitor
FIELD_WIDTH = 8
TIME_WIDTH = 19                 # MM/DD/YYYY HH:MM:SS
DSC_WIDTH = 9                   # real captures: DSC is one character wider than the rest
N_FIELDS = 35
RECORD_START = b"\x00"          # the monitor starts every record with NUL
LINE_END = b"\r\n"
MAX_LINE_BYTES = 1024           # a real data line is 327 bytes; longer lines are discarded

INVALID_TEXT = "-3276.8"        # what the monitor writes for an invalid value
NO_BIS_FLAG = 0x8000            # BISBIT bit 15: no BIS computed on this channel
IMPEDANCE_INVALID_KOHM = 3277   # 32768 / 10: impedance not measured


class Command(bytes, enum.Enum):
    """Host-to-monitor commands: one ASCII byte each, no terminator."""

    STOP_ALL = b"C"
    VERSION = b"V"
    HEADERS_AND_DATA = b"D"
    UPDATES_ON = b"U"
    ERRORS_ON = b"E"
    ERRORS_OFF = b"e"
    EVENTS_ON = b"N"
    EVENTS_OFF = b"n"
    IMPEDANCE_ON = b"Z"
    IMPEDANCE_OFF = b"z"
    EXTRA_VARS_ON = b"X"
    EXTRA_VARS_OFF = b"x"


def parse_command(byte: int) -> Command | None:
    """The command a received byte stands for, or None (the monitor ignores others)."""
    try:
        return Command(bytes([byte]))
    except ValueError:
        return None


SYSTEM_FIELDS = ("TIME", "DSC", "PIC", "Filters", "Alarm", "Lo-Limit", "Hi-Limit", "Silence")
# (attribute of ChannelValues, name prefix on the wire); BISBIT must be tried before BIS.
CHANNEL_FIELDS = (
    ("sr_pct", "SR"), ("sef_hz", "SEF"), ("bisbits", "BISBIT"), ("bis", "BIS"),
    ("totpow_db", "TOTPOW"), ("emglow_db", "EMGLOW"), ("sqi_pct", "SQI"),
    ("impedance_kohm", "IMPED"), ("artifact_mask", "ARTF"),
)
# One software version's names (PROTOCOLS.md); another (3.21) has SR11, SEF07, TOTPOW07, SQI09.
DEFAULT_CHANNEL_NAMES = ("SR12", "SEF08", "BISBIT00", "BIS", "TOTPOW08", "EMGLOW01", "SQI10",
                         "IMPEDNCE", "ARTF2")
DEFAULT_FIELD_NAMES = SYSTEM_FIELDS + DEFAULT_CHANNEL_NAMES * 3
CHANNEL_LABELS = ("Ch. 1", "Ch. 2", "Ch. 12")


# --- messages ---------------------------------------------------------------

@dataclass(frozen=True)
class VersionLine:
    """`VERSION |time|rev|...|serial|`, the reply to `V`.

    Layout from the one public emulator (MDDT): six revision fields then the
    serial number; only the first is known to be the system revision.
    """

    time: datetime
    revisions: tuple[str, ...]
    serial_number: str

    @property
    def system_rev(self) -> str:
        return self.revisions[0] if self.revisions else ""


@dataclass(frozen=True)
class HeaderLine:
    """`S_HDR3 |SYS 3.21|...|Ch. 1|...`: software version and the channel block labels."""

    software_version: str
    channel_labels: tuple[str, ...] = CHANNEL_LABELS


@dataclass(frozen=True)
class FieldNamesLine:
    """`TIME |DSC |...`: the name of every data field; suffixes vary by software version."""

    names: tuple[str, ...] = DEFAULT_FIELD_NAMES


@dataclass(frozen=True)
class ChannelValues:
    """One channel block of a data line; None where the monitor sent no value."""

    sr_pct: float | None = None          # burst suppression ratio
    sef_hz: float | None = None          # spectral edge frequency 95 %
    bisbits: int | None = None           # status bits, 4 hex digits
    bis: float | None = None
    totpow_db: float | None = None       # total power
    emglow_db: float | None = None       # EMG (70-110 Hz) power
    sqi_pct: float | None = None         # signal quality index
    impedance_kohm: int | None = None
    artifact_mask: int | None = None     # ARTF2, 8 hex digits

    @property
    def no_bis(self) -> bool:
        return self.bisbits is not None and bool(self.bisbits & NO_BIS_FLAG)


@dataclass(frozen=True)
class DataLine:
    time: datetime
    dsc: int | None
    pic: int | None
    filters_on: bool
    alarm: str                       # "None", "Low", "High" as sent
    lo_limit: int | None             # None: "Off"
    hi_limit: int | None             # None: "Off"
    silence: bool
    ch1: ChannelValues
    ch2: ChannelValues
    ch12: ChannelValues

    @property
    def channels(self) -> tuple[ChannelValues, ChannelValues, ChannelValues]:
        return (self.ch1, self.ch2, self.ch12)


@dataclass(frozen=True)
class ErrorLine:
    """`ERROR |...|`: fields as sent (the real layout is not public)."""

    fields: tuple[str, ...]


@dataclass(frozen=True)
class ImpedanceLine:
    """`IMPED |...|`: fields as sent (the real layout is not public)."""

    fields: tuple[str, ...]


Message = VersionLine | HeaderLine | FieldNamesLine | DataLine | ErrorLine | ImpedanceLine


# --- encoder ----------------------------------------------------------------

def _fit(text: str, width: int, right: bool) -> str:
    if len(text) > width or "|" in text or "\r" in text or "\n" in text or "\x00" in text:
        raise ValueError(f"field {text!r} does not fit {width} characters without '|', CR, LF, NUL")
    return text.rjust(width) if right else text.ljust(width)


def _number(text: str, width: int = FIELD_WIDTH) -> str:
    return _fit(text, width, right=True)


def _word(text: str, width: int = FIELD_WIDTH) -> str:
    return _fit(text, width, right=False)


def format_time(time: datetime) -> str:
    """MM/DD/YYYY HH:MM:SS (fractions of a second are dropped)."""
    return (f"{time.month:02d}/{time.day:02d}/{time.year:04d} "
            f"{time.hour:02d}:{time.minute:02d}:{time.second:02d}")


def _value(value: float | None, no_bis: bool) -> str:
    if value is None:
        # the real monitor writes 0.0 on a channel without BIS, -3276.8 for an invalid value
        return _number("0.0" if no_bis else INVALID_TEXT)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"channel value {value!r} must be finite and >= 0 (None for no value)")
    return _number(f"{value + 0.0:.1f}")


def _int(value: int | None) -> str:
    return _number("" if value is None else str(value))


def _hex(value: int | None, digits: int) -> str:
    if value is None:
        return _number("")
    if value < 0:
        raise ValueError(f"hex field {value!r} must be >= 0")
    return _number(f"{value:0{digits}x}")


def _limit(value: int | None) -> str:
    return _word("Off") if value is None else _number(str(value))


def _channel_fields(ch: ChannelValues) -> list[str]:
    no_bis = ch.no_bis
    impedance = IMPEDANCE_INVALID_KOHM if ch.impedance_kohm is None else ch.impedance_kohm
    return [_value(ch.sr_pct, no_bis), _value(ch.sef_hz, no_bis), _hex(ch.bisbits, 4),
            _value(ch.bis, no_bis), _value(ch.totpow_db, no_bis), _value(ch.emglow_db, no_bis),
            _value(ch.sqi_pct, no_bis), _int(impedance), _hex(ch.artifact_mask, 8)]


def _join(fields: list[str]) -> str:
    return "|".join(fields) + "|"


def encode_line(message: Message) -> str:
    """The record's text, without the leading NUL and the CR LF."""
    if isinstance(message, DataLine):
        dsc = "" if message.dsc is None else str(message.dsc)
        fields = [format_time(message.time), _number(dsc, DSC_WIDTH), _int(message.pic),
                  _word("On" if message.filters_on else "Off"), _word(message.alarm),
                  _limit(message.lo_limit), _limit(message.hi_limit),
                  _word("Yes" if message.silence else "No")]
        for ch in message.channels:
            fields += _channel_fields(ch)
        return _join(fields)
    if isinstance(message, FieldNamesLine):
        names = list(message.names)
        return _join([_word(names[0], TIME_WIDTH)] + [_word(n) for n in names[1:]])
    if isinstance(message, HeaderLine):
        if len(message.channel_labels) != 3:
            raise ValueError("S_HDR3 needs exactly three channel labels")
        fields = [_word("S_HDR3", TIME_WIDTH), _word(f"SYS {message.software_version}")]
        fields += [_word("")] * 6
        for label in message.channel_labels:   # above the first field of each channel block
            fields += [_word(label)] + [_word("")] * 8
        return _join(fields)
    if isinstance(message, VersionLine):
        fields = [_word("VERSION"), format_time(message.time)]
        fields += [_number(r) for r in message.revisions] + [_word(message.serial_number)]
        return _join(fields)
    if isinstance(message, ErrorLine):
        return _join([_word("ERROR")] + [_word(f) for f in message.fields])
    if isinstance(message, ImpedanceLine):
        return _join([_word("IMPED")] + [_word(f) for f in message.fields])
    raise TypeError(f"not a BIS ASCII message: {message!r}")


def encode(message: Message) -> bytes:
    """One record as the monitor sends it: NUL, the line, CR LF."""
    return RECORD_START + encode_line(message).encode("ascii") + LINE_END


def encode_command(command: Command) -> bytes:
    return command.value


# --- decoder ----------------------------------------------------------------

_TIME_RE = re.compile(r"(\d\d)/(\d\d)/(\d{4}) (\d\d):(\d\d):(\d\d)")
_NUMBER_RE = re.compile(r"-?\d+(?:\.\d+)?")
_INT_RE = re.compile(r"-?\d+")
_HEX_RE = re.compile(r"[0-9A-Fa-f]+")
_DELIMITER_RE = re.compile(rb"[\n\x00]")


def _parse_time(text: str) -> datetime:
    m = _TIME_RE.fullmatch(text.strip())
    if not m:
        raise ValueError(f"bad time {text!r}")
    month, day, year, hour, minute, second = map(int, m.groups())
    return datetime(year, month, day, hour, minute, second)


def _parse_value(text: str) -> float | None:
    s = text.strip()
    if not s:
        return None
    if not _NUMBER_RE.fullmatch(s):
        raise ValueError(f"bad number {text!r}")
    value = float(s)
    if not math.isfinite(value):          # hundreds of digits overflow to inf
        raise ValueError(f"number out of range {text!r}")
    return None if value < 0 else value   # negative: the monitor's invalid sentinel


def _parse_int(text: str) -> int | None:
    s = text.strip()
    if not s:
        return None
    if not _INT_RE.fullmatch(s):
        raise ValueError(f"bad integer {text!r}")
    return int(s)


def _parse_hex(text: str) -> int | None:
    s = text.strip()
    if not s:
        return None
    if not _HEX_RE.fullmatch(s):
        raise ValueError(f"bad hex {text!r}")
    return int(s, 16)


def _parse_choice(text: str, true: str, false: str) -> bool:
    s = text.strip().lower()
    if s == true.lower():
        return True
    if s == false.lower():
        return False
    raise ValueError(f"expected {true} or {false}, got {text!r}")


def _parse_limit(text: str) -> int | None:
    if text.strip().lower() == "off":
        return None
    value = _parse_int(text)
    if value is None:
        raise ValueError("blank alarm limit")
    return value


def _channel_attribute(name: str) -> str | None:
    upper = name.strip().upper()
    for attribute, prefix in CHANNEL_FIELDS:
        if upper.startswith(prefix):
            return attribute
    return None


class _Layout:
    """Column of every field, from a field-name line (names matched by prefix)."""

    def __init__(self, names: tuple[str, ...]):
        self.names = names
        self.n_fields = len(names)
        self.system: dict[str, int] = {}
        self.channels: list[dict[str, int]] = [{}, {}, {}]
        if not names or names[0].strip().upper() != "TIME":
            raise ValueError("field names must start with TIME")
        system_names = {n.upper() for n in SYSTEM_FIELDS[1:]}
        for column, name in enumerate(names[1:], start=1):
            upper = name.strip().upper()
            if upper in system_names:
                self.system.setdefault(upper, column)
                continue
            attribute = _channel_attribute(name)
            if attribute is None:
                continue                      # an extra variable: ignored
            for block in self.channels:       # 1st occurrence Ch. 1, 2nd Ch. 2, 3rd Ch. 12
                if attribute not in block:
                    block[attribute] = column
                    break
        if len(self.system) != len(system_names) or any(
                len(block) != len(CHANNEL_FIELDS) for block in self.channels):
            raise ValueError("field names lack a system or channel field")


def _decode_channel(fields: list[str], columns: dict[str, int]) -> ChannelValues:
    values = {}
    for attribute, _ in CHANNEL_FIELDS:
        text = fields[columns[attribute]]
        if attribute in ("bisbits", "artifact_mask"):
            values[attribute] = _parse_hex(text)
        elif attribute == "impedance_kohm":
            impedance = _parse_int(text)
            values[attribute] = None if impedance is None or not (
                0 <= impedance < IMPEDANCE_INVALID_KOHM) else impedance
        else:
            values[attribute] = _parse_value(text)
    bisbits = values["bisbits"]
    if bisbits is not None and bisbits & NO_BIS_FLAG:
        for attribute in ("sr_pct", "sef_hz", "bis", "totpow_db", "emglow_db", "sqi_pct"):
            values[attribute] = None
    return ChannelValues(**values)


def _decode_data(fields: list[str], layout: _Layout) -> DataLine:
    if len(fields) != layout.n_fields:
        raise ValueError(f"{len(fields)} fields, the field names say {layout.n_fields}")
    col = layout.system
    channels = [_decode_channel(fields, block) for block in layout.channels]
    return DataLine(
        time=_parse_time(fields[0]),
        dsc=_parse_int(fields[col["DSC"]]),
        pic=_parse_int(fields[col["PIC"]]),
        filters_on=_parse_choice(fields[col["FILTERS"]], "On", "Off"),
        alarm=fields[col["ALARM"]].strip(),
        lo_limit=_parse_limit(fields[col["LO-LIMIT"]]),
        hi_limit=_parse_limit(fields[col["HI-LIMIT"]]),
        silence=_parse_choice(fields[col["SILENCE"]], "Yes", "No"),
        ch1=channels[0], ch2=channels[1], ch12=channels[2],
    )


class BisAsciiDecoder:
    """Streaming decoder: feed it any bytes, get the records it completed.

    A record ends at LF (a CR before it is dropped); a NUL starts a new record,
    so a record cut short by a lost CR LF is counted and dropped rather than
    glued to the next one. Data lines are read with the most recent accepted
    field-name line (DEFAULT_FIELD_NAMES until one arrives). Broken records
    (wrong field count, unparsable field, unknown record, line longer than
    MAX_LINE_BYTES) are counted in stats.rejected and their bytes in
    stats.skipped_bytes; blank lines are ignored. Never raises on wire input.
    """

    def __init__(self, field_names: tuple[str, ...] = DEFAULT_FIELD_NAMES,
                 max_line_bytes: int = MAX_LINE_BYTES):
        self.stats = DecoderStats()
        self.max_line_bytes = max_line_bytes
        self._layout = _Layout(tuple(field_names))
        self._line = bytearray()
        self._discarding = False     # inside an over-long line, until the next LF or NUL

    @property
    def field_names(self) -> tuple[str, ...]:
        return self._layout.names

    def feed(self, data: bytes) -> list[Message]:
        out: list[Message] = []
        data = bytes(data)
        i = 0
        while i < len(data):
            m = _DELIMITER_RE.search(data, i)
            end = m.start() if m else len(data)
            self._append(data[i:end])
            if m is None:
                break
            if data[end] == 0x0A:
                self._end_line(out)
            else:
                self._start_record()
            i = end + 1
        return out

    def finish(self) -> list[Message]:
        """End of input: a record without its CR LF is broken."""
        self._start_record()
        self._discarding = False
        return []

    def _append(self, chunk: bytes) -> None:
        if self._discarding:
            self.stats.skipped_bytes += len(chunk)
        elif len(self._line) + len(chunk) > self.max_line_bytes:
            self.stats.rejected += 1
            self.stats.skipped_bytes += len(self._line) + len(chunk)
            self._line.clear()
            self._discarding = True
        else:
            self._line += chunk

    def _start_record(self) -> None:
        if self._line.strip():
            self._reject(len(self._line))
        self._line.clear()
        self._discarding = False

    def _end_line(self, out: list[Message]) -> None:
        line = bytes(self._line).rstrip(b"\r")
        self._line.clear()
        if self._discarding:
            self._discarding = False
            return
        if not line.strip():
            return
        try:
            message = self._decode(line)
        except (ValueError, KeyError, IndexError, TypeError):
            self._reject(len(line))
            return
        self.stats.messages += 1
        out.append(message)

    def _reject(self, n_bytes: int) -> None:
        self.stats.rejected += 1
        self.stats.skipped_bytes += n_bytes

    def _decode(self, line: bytes) -> Message:
        text = line.decode("ascii")
        fields = text.split("|")
        trailing_bar = fields[-1] == ""
        if trailing_bar:
            fields.pop()
        head = fields[0].strip()
        if head == "VERSION":
            rest = [f.strip() for f in fields[2:]]
            if len(rest) < 2:
                raise ValueError("VERSION needs revisions and a serial number")
            return VersionLine(_parse_time(fields[1]), tuple(rest[:-1]), rest[-1])
        if head == "ERROR":
            return ErrorLine(tuple(f.strip() for f in fields[1:]))
        if head.startswith("IMPED"):
            return ImpedanceLine(tuple(f.strip() for f in fields[1:]))
        if not trailing_bar:
            raise ValueError("record does not end with '|'")
        if head == "S_HDR3":
            system = fields[1].strip()
            if not system.startswith("SYS"):
                raise ValueError("S_HDR3 without SYS")
            labels = tuple(f.strip() for f in fields[2:] if f.strip())
            return HeaderLine(system[3:].strip(), labels)
        if head == "TIME":
            names = tuple(f.strip() for f in fields)
            self._layout = _Layout(names)       # raises if incomplete: the old layout stays
            return FieldNamesLine(names)
        if _TIME_RE.fullmatch(head):
            return _decode_data(fields, self._layout)
        raise ValueError(f"unknown record {head[:20]!r}")
