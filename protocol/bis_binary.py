"""BIS monitor, binary mode ("VISTA binary"): frames, messages, encoder, streaming decoder.

The byte layout is specified in protocol/spec/bis.md. Everything is
little-endian. A frame is

    BA AB | u16 seq | u16 payload length | u16 type | payload | u16 checksum

(10 + payload length bytes), the checksum being the 16-bit sum of every byte
after the start bytes up to the checksum. A DATA payload starts with a 12-byte
header (u32 routing id, u32 message id, u16 sequence, u16 length of the rest).
There is no byte stuffing, so the decoder frames by the length field and, on
any bad frame, resumes the search for `BA AB` one byte after the bad frame's
start: `BA AB` inside a payload costs at most that one frame.

Values: raw fields are kept as sent (names say the unit, e.g. bis_deci is BIS
in 0.1 units, as the public drivers read it). The accessors in engineering
units return None for the invalid sentinel (raw <= -3277, e.g. -32768) and,
for a channel whose bis_bits has bit 15 set (no BIS computed), for every
processed value.
"""
from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import ClassVar

from protocol.common import DecoderStats

BAUD = 57600
PROCESSED_VARS_INTERVAL_S = 1.0     # the monitor sends PROCESSED_VARS once per second
START = b"\xba\xab"                 # 0xABBA little-endian
FRAME_OVERHEAD = 10                 # start, seq, length, type, checksum
PAYLOAD_HEADER_SIZE = 12
MAX_PAYLOAD = 1024                  # the largest known message is 376 bytes (vars + spectra)
INVALID_LIMIT = -3277               # raw values <= this are invalid sentinels
INVALID_RAW = -32768                # the sentinel the encoder writes for None
NO_BIS_FLAG = 0x8000                # bis_bits bit 15: no BIS computed on this channel
IMPEDANCE_INVALID_RAW = 32767       # impedance raw >= this: not measured


class FrameType(enum.IntEnum):
    DATA = 1
    ACK = 2
    NAK = 3


class Routing(enum.IntEnum):
    DATA = 4
    EXTRA_VARS = 5
    REVISION_INFO = 6


class MessageId(enum.IntEnum):
    # host to monitor
    SEND_RAW_EEG = 111
    STOP_RAW_EEG = 112
    SEND_PROCESSED_VARS = 115
    STOP_PROCESSED_VARS = 116
    IMPEDANCE_ON = 1000
    IMPEDANCE_OFF = 1001
    ERRORS_ON = 1002
    ERRORS_OFF = 1003
    SEND_REVISION_INFO = 1004
    # monitor to host
    RAW_EEG = 50
    PROCESSED_VARS = 52
    PROCESSED_VARS_AND_SPECTRA = 53
    IMPEDANCE = 1100
    ERROR = 1101
    REVISION_INFO = 1102


# Data bytes each host request carries (115: 1 = with spectra; 111: u16 samples per second).
HOST_REQUEST_DATA_LENGTH = {
    MessageId.SEND_RAW_EEG: 2, MessageId.STOP_RAW_EEG: 0,
    MessageId.SEND_PROCESSED_VARS: 1, MessageId.STOP_PROCESSED_VARS: 0,
    MessageId.IMPEDANCE_ON: 0, MessageId.IMPEDANCE_OFF: 0,
    MessageId.ERRORS_ON: 0, MessageId.ERRORS_OFF: 0, MessageId.SEND_REVISION_INFO: 0,
}


def checksum(data: bytes) -> int:
    """16-bit sum of the bytes (those after the start bytes, up to the checksum)."""
    return sum(data) & 0xFFFF


def _valid(raw: int, per_unit: int) -> float | None:
    # divide rather than multiply by 0.1: 453 / 10 is exactly the double nearest 45.3
    return None if raw <= INVALID_LIMIT else raw / per_unit


def _raw(value: float | None, per_unit: int, name: str, signed32: bool = False) -> int:
    if value is None:
        return INVALID_RAW
    raw = round(value * per_unit)
    low, high = (-2**31, 2**31 - 1) if signed32 else (-2**15, 2**15 - 1)
    if not low <= raw <= high:
        raise ValueError(f"{name}={value!r} does not fit its field")
    return raw


# --- PROCESSED_VARS (52), 120 bytes -----------------------------------------

@dataclass(frozen=True)
class DscInfo:
    """Digital signal converter (sensor front end) info, 24 bytes."""

    STRUCT: ClassVar[struct.Struct] = struct.Struct("<BBBBHHiiii")

    dsc_id: int = 0
    dsc_id_legal: int = 1
    pic_id: int = 0
    pic_id_legal: int = 1
    channel_count: int = 2
    quick_test_result: int = 0
    gain_num: int = 1            # raw EEG sample -> uV: gain_num/gain_div * (sample - offset)
    gain_div: int = 20
    offset_num: int = 0
    offset_div: int = 1


@dataclass(frozen=True)
class ImpedanceBlock:
    """One electrode impedance, 4 bytes. The unit of the raw value is not published;
    the project reads it as 0.1 kOhm (the ASCII column, in kOhm, shows 3277 where
    this field would hold the 32768 marker)."""

    STRUCT: ClassVar[struct.Struct] = struct.Struct("<HH")
    HIGH_IMPEDANCE: ClassVar[int] = 0x1
    NOISE: ClassVar[int] = 0x2
    LEAD_OFF: ClassVar[int] = 0x4

    value_deci_kohm: int = 0
    test_result: int = 0          # bits HIGH_IMPEDANCE, NOISE, LEAD_OFF

    @property
    def impedance_kohm(self) -> float | None:
        return None if self.value_deci_kohm >= IMPEDANCE_INVALID_RAW else self.value_deci_kohm / 10


@dataclass(frozen=True)
class TrendBlock:
    """One channel's processed variables, 24 bytes; raw values as sent."""

    STRUCT: ClassVar[struct.Struct] = struct.Struct("<hhHhhhhhiI")

    sr_deci_pct: int = INVALID_RAW        # burst suppression ratio, 0.1 %
    sef95_centi_hz: int = INVALID_RAW     # spectral edge 95 %, 0.01 Hz
    bis_bits: int = 0
    bis_deci: int = INVALID_RAW           # BIS, 0.1 units
    bis_alt_deci: int = INVALID_RAW
    bis_alt2_deci: int = INVALID_RAW
    totpow_centi_db: int = INVALID_RAW    # total power, 0.01 dB
    emglow_centi_db: int = INVALID_RAW    # EMG low, 0.01 dB
    sqi_deci_pct: int = INVALID_RAW       # signal quality index, 0.1 %, int32
    artifact_mask: int = 0                # 32 bits

    @classmethod
    def from_values(cls, *, sr_pct: float | None = None, sef_hz: float | None = None,
                    bis: float | None = None, bis_alt: float | None = None,
                    bis_alt2: float | None = None, totpow_db: float | None = None,
                    emglow_db: float | None = None, sqi_pct: float | None = None,
                    bis_bits: int = 0, artifact_mask: int = 0) -> TrendBlock:
        """Build from engineering units (rounded to the field's resolution; None -> sentinel)."""
        return cls(*cls.fields_from_values(sr_pct=sr_pct, sef_hz=sef_hz, bis=bis, bis_alt=bis_alt,
                                           bis_alt2=bis_alt2, totpow_db=totpow_db, emglow_db=emglow_db,
                                           sqi_pct=sqi_pct, bis_bits=bis_bits, artifact_mask=artifact_mask))

    @staticmethod
    def fields_from_values(*, sr_pct: float | None = None, sef_hz: float | None = None,
                           bis: float | None = None, bis_alt: float | None = None,
                           bis_alt2: float | None = None, totpow_db: float | None = None,
                           emglow_db: float | None = None, sqi_pct: float | None = None,
                           bis_bits: int = 0, artifact_mask: int = 0) -> tuple:
        """from_values' raw fields, in wire order (the artifact mask last), with no block built."""
        return (_raw(sr_pct, 10, "sr_pct"), _raw(sef_hz, 100, "sef_hz"), bis_bits,
                _raw(bis, 10, "bis"), _raw(bis_alt, 10, "bis_alt"), _raw(bis_alt2, 10, "bis_alt2"),
                _raw(totpow_db, 100, "totpow_db"), _raw(emglow_db, 100, "emglow_db"),
                _raw(sqi_pct, 10, "sqi_pct", signed32=True), artifact_mask)

    def fields(self) -> tuple:
        """The raw fields in wire order."""
        return (self.sr_deci_pct, self.sef95_centi_hz, self.bis_bits, self.bis_deci, self.bis_alt_deci,
                self.bis_alt2_deci, self.totpow_centi_db, self.emglow_centi_db, self.sqi_deci_pct,
                self.artifact_mask)

    @property
    def no_bis(self) -> bool:
        return bool(self.bis_bits & NO_BIS_FLAG)

    def _processed(self, raw: int, per_unit: int) -> float | None:
        return None if self.no_bis else _valid(raw, per_unit)

    @property
    def sr_pct(self) -> float | None:
        return self._processed(self.sr_deci_pct, 10)

    @property
    def sef_hz(self) -> float | None:
        return self._processed(self.sef95_centi_hz, 100)

    @property
    def bis(self) -> float | None:
        return self._processed(self.bis_deci, 10)

    @property
    def bis_alt(self) -> float | None:
        return self._processed(self.bis_alt_deci, 10)

    @property
    def bis_alt2(self) -> float | None:
        return self._processed(self.bis_alt2_deci, 10)

    @property
    def totpow_db(self) -> float | None:
        return self._processed(self.totpow_centi_db, 100)

    @property
    def emglow_db(self) -> float | None:
        return self._processed(self.emglow_centi_db, 100)

    @property
    def sqi_pct(self) -> float | None:
        return self._processed(self.sqi_deci_pct, 10)


_MASKS = struct.Struct("<IIII")


@dataclass(frozen=True)
class ProcessedVars:
    """PROCESSED_VARS (message 52), 120 bytes, once per second."""

    MESSAGE_ID: ClassVar[int] = MessageId.PROCESSED_VARS
    SIZE: ClassVar[int] = 120

    dsc: DscInfo = DscInfo()
    impedance: tuple[ImpedanceBlock, ImpedanceBlock] = (ImpedanceBlock(), ImpedanceBlock())
    filter_setting: int = 0
    smoothing_setting: int = 0
    spectral_artifact_mask: int = 0
    bispectral_artifact_mask: int = 0
    channels: tuple[TrendBlock, TrendBlock, TrendBlock] = (TrendBlock(), TrendBlock(), TrendBlock())

    @property
    def message_id(self) -> int:
        return self.MESSAGE_ID

    @property
    def ch1(self) -> TrendBlock:
        return self.channels[0]

    @property
    def ch2(self) -> TrendBlock:
        return self.channels[1]

    @property
    def ch12(self) -> TrendBlock:
        return self.channels[2]

    def encode_body(self) -> bytes:
        return _PROCESSED_VARS_BODY.pack(*_processed_vars_fields(
            self.dsc, [(b.value_deci_kohm, b.test_result) for b in self.impedance],
            (self.filter_setting, self.smoothing_setting, self.spectral_artifact_mask,
             self.bispectral_artifact_mask),
            [t.fields() for t in self.channels]))

    @classmethod
    def decode_body(cls, data: bytes) -> ProcessedVars:
        if len(data) != cls.SIZE:
            raise ValueError(f"PROCESSED_VARS is {cls.SIZE} bytes, got {len(data)}")
        dsc = DscInfo(*DscInfo.STRUCT.unpack_from(data, 0))
        impedance = tuple(ImpedanceBlock(*ImpedanceBlock.STRUCT.unpack_from(data, 24 + 4 * i))
                          for i in range(2))
        masks = _MASKS.unpack_from(data, 32)
        channels = tuple(TrendBlock(*TrendBlock.STRUCT.unpack_from(data, 48 + 24 * i))
                         for i in range(3))
        return cls(dsc, impedance, *masks, channels)


# The 120-byte body in one struct: DscInfo, two ImpedanceBlocks, settings and masks, three TrendBlocks.
_PROCESSED_VARS_BODY_FORMAT = "".join(s.format.lstrip("<") for s in (
    DscInfo.STRUCT, ImpedanceBlock.STRUCT, ImpedanceBlock.STRUCT, _MASKS,
    TrendBlock.STRUCT, TrendBlock.STRUCT, TrendBlock.STRUCT))
_PROCESSED_VARS_BODY = struct.Struct("<" + _PROCESSED_VARS_BODY_FORMAT)


def _processed_vars_fields(dsc: DscInfo, impedance, settings, channels) -> tuple:
    """PROCESSED_VARS's fields in wire order, from impedance as two (value_deci_kohm,
    test_result) pairs, settings as (filter, smoothing, spectral and bispectral artifact
    masks) and channels as three TrendBlock field tuples (TrendBlock.fields)."""
    (value_1, test_1), (value_2, test_2) = impedance
    ch1, ch2, ch12 = channels
    return (dsc.dsc_id, dsc.dsc_id_legal, dsc.pic_id, dsc.pic_id_legal, dsc.channel_count,
            dsc.quick_test_result, dsc.gain_num, dsc.gain_div, dsc.offset_num, dsc.offset_div,
            value_1, test_1, value_2, test_2, *settings, *ch1, *ch2, *ch12)


# --- REVISION_INFO (1102), 28 bytes -----------------------------------------

def revision_bytes(text: str) -> bytes:
    """"3.30" -> digits 3, 3, 0, 0 (one byte each, as the public driver packs them)."""
    digits = [int(c) for c in text if c.isdigit()][:4]
    return bytes(digits + [0] * (4 - len(digits)))


def revision_text(rev: bytes) -> str:
    return f"{rev[0]}.{rev[1]}{rev[2]}"


@dataclass(frozen=True)
class RevisionInfo:
    """Reply to SEND_REVISION_INFO: six 4-byte revisions (digits) and a u32 serial number.

    Layout from one public driver's struct (MDDT BisMonitor); the serial number
    as a u32 is the project's reading.
    """

    MESSAGE_ID: ClassVar[int] = MessageId.REVISION_INFO
    SIZE: ClassVar[int] = 28

    system_rev: bytes = revision_bytes("3.30")
    host_rev: bytes = revision_bytes("3.30")
    bis_engine_rev: bytes = revision_bytes("1.25")
    fpga_rev: bytes = revision_bytes("1.08")
    boot_rev: bytes = revision_bytes("3.15")
    hardware_rev: bytes = revision_bytes("3.00")
    serial_number: int = 0

    @property
    def message_id(self) -> int:
        return self.MESSAGE_ID

    def _revs(self) -> tuple[bytes, ...]:
        return (self.system_rev, self.host_rev, self.bis_engine_rev, self.fpga_rev,
                self.boot_rev, self.hardware_rev)

    def encode_body(self) -> bytes:
        revs = self._revs()
        if any(len(r) != 4 for r in revs):
            raise ValueError("each revision is 4 bytes")
        return b"".join(revs) + struct.pack("<I", self.serial_number)

    @classmethod
    def decode_body(cls, data: bytes) -> RevisionInfo:
        if len(data) != cls.SIZE:
            raise ValueError(f"REVISION_INFO is {cls.SIZE} bytes, got {len(data)}")
        revs = [bytes(data[i:i + 4]) for i in range(0, 24, 4)]
        return cls(*revs, struct.unpack_from("<I", data, 24)[0])


# --- host requests and everything else --------------------------------------

@dataclass(frozen=True)
class HostRequest:
    """A host-to-monitor request: its message id and data bytes."""

    message_id: int
    data: bytes = b""

    @classmethod
    def send_processed_vars(cls, with_spectra: bool = False) -> HostRequest:
        return cls(MessageId.SEND_PROCESSED_VARS, bytes([1 if with_spectra else 0]))

    @classmethod
    def stop_processed_vars(cls) -> HostRequest:
        return cls(MessageId.STOP_PROCESSED_VARS)

    @classmethod
    def send_raw_eeg(cls, samples_per_s: int = 128) -> HostRequest:
        return cls(MessageId.SEND_RAW_EEG, struct.pack("<H", samples_per_s))

    @classmethod
    def stop_raw_eeg(cls) -> HostRequest:
        return cls(MessageId.STOP_RAW_EEG)

    @classmethod
    def impedance(cls, on: bool) -> HostRequest:
        return cls(MessageId.IMPEDANCE_ON if on else MessageId.IMPEDANCE_OFF)

    @classmethod
    def errors(cls, on: bool) -> HostRequest:
        return cls(MessageId.ERRORS_ON if on else MessageId.ERRORS_OFF)

    @classmethod
    def send_revision_info(cls) -> HostRequest:
        return cls(MessageId.SEND_REVISION_INFO)

    @property
    def with_spectra(self) -> bool:
        return self.message_id == MessageId.SEND_PROCESSED_VARS and self.data[:1] == b"\x01"

    def encode_body(self) -> bytes:
        return bytes(self.data)


@dataclass(frozen=True)
class OtherMessage:
    """A well-framed message this module does not interpret (raw EEG, spectra, errors...)."""

    message_id: int
    data: bytes = b""

    def encode_body(self) -> bytes:
        return bytes(self.data)


Body = ProcessedVars | RevisionInfo | HostRequest | OtherMessage


def default_routing(message_id: int) -> int:
    if message_id in (MessageId.SEND_REVISION_INFO, MessageId.REVISION_INFO):
        return Routing.REVISION_INFO
    return Routing.DATA


@dataclass(frozen=True)
class DataPacket:
    """A DATA frame: frame sequence, payload header fields and the message."""

    frame_seq: int
    routing_id: int
    msg_seq: int
    message: Body

    @property
    def message_id(self) -> int:
        return self.message.message_id


@dataclass(frozen=True)
class Ack:
    seq: int       # the frame sequence being acknowledged


@dataclass(frozen=True)
class Nak:
    seq: int


Packet = DataPacket | Ack | Nak


def packet(message: Body, *, frame_seq: int = 0, msg_seq: int = 0,
           routing_id: int | None = None) -> DataPacket:
    """A DataPacket with the routing id the message normally travels on."""
    if routing_id is None:
        routing_id = default_routing(message.message_id)
    return DataPacket(frame_seq, routing_id, msg_seq, message)


# --- encoder ----------------------------------------------------------------

_L1 = struct.Struct("<HHH")
_PAYLOAD_HEADER = struct.Struct("<IIHH")


def encode_frame(seq: int, frame_type: int, payload: bytes = b"") -> bytes:
    body = _L1.pack(seq, len(payload), frame_type) + payload
    return START + body + struct.pack("<H", checksum(body))


def encode(message: Packet) -> bytes:
    if isinstance(message, Ack):
        return encode_frame(message.seq, FrameType.ACK)
    if isinstance(message, Nak):
        return encode_frame(message.seq, FrameType.NAK)
    if isinstance(message, DataPacket):
        body = message.message.encode_body()
        header = _PAYLOAD_HEADER.pack(message.routing_id, message.message_id, message.msg_seq,
                                      len(body))
        return encode_frame(message.frame_seq, FrameType.DATA, header + body)
    raise TypeError(f"not a BIS binary message: {message!r}")


# A whole PROCESSED_VARS frame but its checksum: start, seq, length, type, payload header, body.
_PROCESSED_VARS_FRAME = struct.Struct("<2sHHHIIHH" + _PROCESSED_VARS_BODY_FORMAT)
_CHECKSUM = struct.Struct("<H")


def encode_processed_vars(frame_seq: int, msg_seq: int, *, dsc: DscInfo, impedance, settings,
                          channels) -> bytes:
    """encode(packet(ProcessedVars(...), frame_seq=frame_seq, msg_seq=msg_seq)) in one
    struct.pack, from the fields as _processed_vars_fields takes them: a monitor sends one
    every second, and building the message, its seven blocks and the packet cost more than
    the packing."""
    frame = _PROCESSED_VARS_FRAME.pack(
        START, frame_seq, PAYLOAD_HEADER_SIZE + ProcessedVars.SIZE, FrameType.DATA, Routing.DATA,
        MessageId.PROCESSED_VARS, msg_seq, ProcessedVars.SIZE,
        *_processed_vars_fields(dsc, impedance, settings, channels))
    return frame + _CHECKSUM.pack(checksum(frame[2:]))


# --- decoder ----------------------------------------------------------------

def _decode_body(message_id: int, data: bytes) -> Body:
    if message_id == MessageId.PROCESSED_VARS:
        return ProcessedVars.decode_body(data)
    if message_id == MessageId.REVISION_INFO:
        return RevisionInfo.decode_body(data)
    if message_id in HOST_REQUEST_DATA_LENGTH:
        if len(data) != HOST_REQUEST_DATA_LENGTH[message_id]:
            raise ValueError(f"request {message_id} carries {len(data)} data bytes")
        return HostRequest(message_id, data)
    return OtherMessage(message_id, data)


class _BadFrame(Exception):
    """Framing is wrong: search again one byte after this frame's start."""


class _BadMessage(Exception):
    """The frame is sound but its message is not: drop the whole frame."""


def _decode_frame(frame: bytes) -> Packet:
    body = frame[2:-2]
    if checksum(body) != struct.unpack_from("<H", frame, len(frame) - 2)[0]:
        raise _BadFrame("checksum")
    seq, length, frame_type = _L1.unpack_from(frame, 2)
    payload = frame[8:-2]
    if frame_type in (FrameType.ACK, FrameType.NAK):
        if length:
            raise _BadFrame("ACK/NAK carry no payload")
        return Ack(seq) if frame_type == FrameType.ACK else Nak(seq)
    if frame_type != FrameType.DATA:
        raise _BadFrame("unknown frame type")
    if length < PAYLOAD_HEADER_SIZE:
        raise _BadFrame("DATA payload shorter than its header")
    routing_id, message_id, msg_seq, data_length = _PAYLOAD_HEADER.unpack_from(payload, 0)
    if data_length != length - PAYLOAD_HEADER_SIZE:
        raise _BadFrame("frame and payload lengths disagree")
    try:
        message = _decode_body(message_id, payload[PAYLOAD_HEADER_SIZE:])
    except (ValueError, struct.error) as error:
        raise _BadMessage(str(error)) from None
    return DataPacket(seq, routing_id, msg_seq, message)


class BisBinaryDecoder:
    """Streaming decoder: feed it any bytes, get the Ack, Nak and DataPacket it completed.

    Frames by the length field; a frame with a bad checksum, an absurd length
    (> max_payload), an unknown type or inconsistent lengths is counted in
    stats.rejected and the search for `BA AB` resumes one byte after its start.
    A frame that checks out but holds a malformed message (e.g. PROCESSED_VARS
    that is not 120 bytes) is counted and dropped whole. Bytes that end up in
    no decoded frame are counted in stats.skipped_bytes. The buffer never holds
    more than FRAME_OVERHEAD + max_payload bytes between calls. Never raises on
    wire input.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD):
        self.stats = DecoderStats()
        self.max_payload = max_payload
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        return self._drain(final=False)

    def finish(self) -> list[Packet]:
        """End of input: a frame still waiting for bytes is rejected and the rest searched."""
        return self._drain(final=True)

    def _skip(self, n: int) -> None:
        del self._buf[:n]
        self.stats.skipped_bytes += n

    def _reject(self, n: int = 1) -> None:
        self.stats.rejected += 1
        self._skip(n)

    def _drain(self, final: bool) -> list[Packet]:
        out: list[Packet] = []
        buf = self._buf
        while buf:
            start = buf.find(START)
            if start < 0:
                # keep a trailing BA: it may be the first half of the next start
                keep = 1 if buf[-1] == START[0] and not final else 0
                self._skip(len(buf) - keep)
                break
            if start:
                self._skip(start)
            if len(buf) < 8:
                if final:
                    self._reject()
                    continue
                break
            length = struct.unpack_from("<H", buf, 4)[0]
            if length > self.max_payload:
                self._reject()
                continue
            size = FRAME_OVERHEAD + length
            if len(buf) < size:
                if final:
                    self._reject()
                    continue
                break
            try:
                message = _decode_frame(bytes(buf[:size]))
            except _BadFrame:
                self._reject()
                continue
            except _BadMessage:
                self._reject(size)
                continue
            del buf[:size]
            self.stats.messages += 1
            out.append(message)
        return out
