"""`hil decode FORMAT FILE`: decode a raw byte capture to CSV on standard output.

One row per decoded message. For the BIS formats the columns are the same:
`index, record, seq, time`, then channel 1 (`bis, sqi, emg, sr, sef, totpow,
bisbits, impedance, artifact`), the same nine for Ch. 2 and Ch. 12 prefixed
`ch2_` / `ch12_`, and `detail`. A value the monitor did not send (invalid,
no sensor) is empty, and so are the values of records that are not data.
- bis-ascii: `time` is the monitor's clock (ISO 8601); `seq` is empty.
- bis-binary: binary frames carry no clock, so `time` is empty; `seq` is the
  payload header's sequence number (the frame's for ACK/NAK). `index` counts
  decoded messages from 0; PROCESSED_VARS come once per second.
- asena: columns `index, command, fields`, the frame's fields joined by `^`.
A summary of messages, rejected frames and skipped bytes goes to standard error.
"""
from __future__ import annotations

import csv
import sys

from protocol import bis_ascii, bis_binary
from tools.cli import UsageError

FORMATS = ("bis-ascii", "bis-binary", "asena")
CHANNEL_COLUMNS = ("bis", "sqi", "emg", "sr", "sef", "totpow", "bisbits", "impedance", "artifact")
BIS_COLUMNS = (("index", "record", "seq", "time") + CHANNEL_COLUMNS
               + tuple(f"ch2_{c}" for c in CHANNEL_COLUMNS)
               + tuple(f"ch12_{c}" for c in CHANNEL_COLUMNS) + ("detail",))
ASENA_COLUMNS = ("index", "command", "fields")
CHUNK_BYTES = 4096


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "decode", help="decode a raw serial capture to CSV",
        description="Decode a raw byte capture (bis-ascii, bis-binary, asena) to CSV on "
                    "standard output; a summary of rejected frames and skipped bytes goes "
                    "to standard error.")
    parser.add_argument("format", metavar="FORMAT", help=", ".join(FORMATS))
    parser.add_argument("file", metavar="FILE", help="raw bytes as read from the serial port")
    parser.set_defaults(func=run)


def _text(value) -> str:
    return "" if value is None else str(value)


def _hex(value, digits: int) -> str:
    return "" if value is None else f"{value:0{digits}x}"


def _ascii_channel(ch: bis_ascii.ChannelValues) -> list[str]:
    return [_text(ch.bis), _text(ch.sqi_pct), _text(ch.emglow_db), _text(ch.sr_pct),
            _text(ch.sef_hz), _text(ch.totpow_db), _hex(ch.bisbits, 4),
            _text(ch.impedance_kohm), _hex(ch.artifact_mask, 8)]


def _binary_channel(t: bis_binary.TrendBlock, impedance_kohm) -> list[str]:
    return [_text(t.bis), _text(t.sqi_pct), _text(t.emglow_db), _text(t.sr_pct),
            _text(t.sef_hz), _text(t.totpow_db), _hex(t.bis_bits, 4),
            _text(impedance_kohm), _hex(t.artifact_mask, 8)]


_EMPTY_CHANNELS = [""] * (3 * len(CHANNEL_COLUMNS))


def ascii_row(index: int, m: bis_ascii.Message) -> list[str]:
    if isinstance(m, bis_ascii.DataLine):
        values = []
        for ch in m.channels:
            values += _ascii_channel(ch)
        return [str(index), "data", "", m.time.isoformat()] + values + [""]
    if isinstance(m, bis_ascii.VersionLine):
        record, detail = "version", " ".join(m.revisions + (m.serial_number,))
        return [str(index), record, "", m.time.isoformat()] + _EMPTY_CHANNELS + [detail]
    if isinstance(m, bis_ascii.HeaderLine):
        record, detail = "header", f"SYS {m.software_version}"
    elif isinstance(m, bis_ascii.FieldNamesLine):
        record, detail = "field_names", " ".join(m.names)
    elif isinstance(m, bis_ascii.ErrorLine):
        record, detail = "error", " ".join(m.fields)
    else:
        record, detail = "impedance", " ".join(m.fields)
    return [str(index), record, "", ""] + _EMPTY_CHANNELS + [detail]


def binary_row(index: int, p: bis_binary.Packet) -> list[str]:
    if isinstance(p, bis_binary.Ack):
        return [str(index), "ack", str(p.seq), ""] + _EMPTY_CHANNELS + [""]
    if isinstance(p, bis_binary.Nak):
        return [str(index), "nak", str(p.seq), ""] + _EMPTY_CHANNELS + [""]
    m = p.message
    head = [str(index), "", str(p.msg_seq), ""]
    if isinstance(m, bis_binary.ProcessedVars):
        head[1] = "processed_vars"
        imp = [block.impedance_kohm for block in m.impedance] + [None]
        values = []
        for t, impedance in zip(m.channels, imp):
            values += _binary_channel(t, impedance)
        return head + values + [""]
    if isinstance(m, bis_binary.RevisionInfo):
        head[1] = "revision_info"
        revs = (m.system_rev, m.host_rev, m.bis_engine_rev, m.fpga_rev, m.boot_rev, m.hardware_rev)
        detail = " ".join(bis_binary.revision_text(r) for r in revs) + f" serial {m.serial_number}"
        return head + _EMPTY_CHANNELS + [detail]
    if isinstance(m, bis_binary.HostRequest):
        try:
            name = bis_binary.MessageId(m.message_id).name
        except ValueError:
            name = str(m.message_id)
        head[1] = f"request:{name}"
        return head + _EMPTY_CHANNELS + [m.data.hex()]
    head[1] = f"message:{m.message_id}"
    return head + _EMPTY_CHANNELS + [f"{len(m.data)} bytes"]


def _asena_decoder():
    try:
        from protocol.asena import AsenaDecoder
    except ImportError as error:
        raise UsageError(f"format asena is not available: {error}") from None
    return AsenaDecoder()


def _decode(decoder, data: bytes) -> list:
    messages = []
    for i in range(0, len(data), CHUNK_BYTES):   # in chunks, as a port delivers them
        messages += decoder.feed(data[i:i + CHUNK_BYTES])
    finish = getattr(decoder, "finish", None)
    if finish is not None:
        messages += finish()
    return messages


def run(args) -> int:
    if args.format not in FORMATS:
        raise UsageError(f"unknown FORMAT {args.format!r}; accepted: {', '.join(FORMATS)}")
    try:
        with open(args.file, "rb") as f:
            data = f.read()
    except OSError as error:
        raise UsageError(f"cannot read {args.file}: {error.strerror}") from None

    if args.format == "bis-ascii":
        decoder, columns, row = bis_ascii.BisAsciiDecoder(), BIS_COLUMNS, ascii_row
    elif args.format == "bis-binary":
        decoder, columns, row = bis_binary.BisBinaryDecoder(), BIS_COLUMNS, binary_row
    else:
        decoder, columns = _asena_decoder(), ASENA_COLUMNS
        row = lambda i, frame: [str(i), frame.command, "^".join(frame.fields)]  # noqa: E731

    messages = _decode(decoder, data)
    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow(columns)
    for index, message in enumerate(messages):
        writer.writerow(row(index, message))
    sys.stdout.flush()

    stats = decoder.stats
    print(f"hil decode: {args.format} {args.file}: {len(data)} bytes, {len(messages)} messages, "
          f"{stats.rejected} rejected frames, {stats.skipped_bytes} skipped bytes",
          file=sys.stderr)
    return 0
