"""BIS monitor ASCII mode: layout of real lines, encode/decode, streaming robustness."""
import re
from datetime import datetime
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.bis_ascii import (
    DEFAULT_FIELD_NAMES, MAX_LINE_BYTES, BisAsciiDecoder, ChannelValues, Command, DataLine,
    ErrorLine, FieldNamesLine, HeaderLine, ImpedanceLine, VersionLine, encode, encode_command,
    encode_line, parse_command,
)

FIXTURES = Path(__file__).parent / "fixtures" / "bis-vista-ascii"
CAPTURES = sorted(FIXTURES.glob("*.txt"))
# An intact record as the monitor sends it: NUL, 35 fields each followed by '|', CR LF.
INTACT_RE = re.compile(rb"\x00(\d\d/\d\d/\d{4} \d\d:\d\d:\d\d(?:\|[^|\r\n\x00]*){34}\|)\r\n")

# The real data line PROTOCOLS.md quotes (the first 17 fields) ...
QUOTED = ("07/03/2015 13:39:45|       10|      27|On      |None    |Off     |Off     |Yes     "
          "|     0.0|    10.1|    0000|    36.2|    60.9|    26.9|   100.0|      10|00000000|")
# ... and the rest of that record, Ch. 2 and Ch. 12, from the same public sample
# (domenkogler/SerialCOM BisVista.cs, with the logger's line breaks removed).
REST = ("     0.0|     0.1|    0000|    32.8|    60.9|    26.9|   100.0|       7|00000000|"
        "     0.0|    10.1|    0000|    36.2|    60.9|    26.9|   100.0|       0|00000000|")
REAL_LINE = QUOTED + REST

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def decode_all(data: bytes, decoder=None):
    decoder = decoder or BisAsciiDecoder()
    return decoder.feed(data) + decoder.finish()


# --- strategies -------------------------------------------------------------

times = st.datetimes(min_value=datetime(1990, 1, 1), max_value=datetime(2099, 12, 31)).map(
    lambda t: t.replace(microsecond=0))
tenths = st.integers(0, 99999).map(lambda n: n / 10)         # one decimal, fits 8 characters
maybe_tenths = st.none() | tenths
words = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E, blacklist_characters="|"),
                max_size=8)


@st.composite
def channels(draw):
    bisbits = draw(st.none() | st.integers(0, 0xFFFF))
    no_bis = bisbits is not None and bisbits & 0x8000
    value = st.none() if no_bis else maybe_tenths      # no BIS: processed values are None
    return ChannelValues(
        sr_pct=draw(value), sef_hz=draw(value), bisbits=bisbits, bis=draw(value),
        totpow_db=draw(value), emglow_db=draw(value), sqi_pct=draw(value),
        impedance_kohm=draw(st.none() | st.integers(0, 3276)),
        artifact_mask=draw(st.none() | st.integers(0, 0xFFFFFFFF)))


data_lines = st.builds(
    DataLine, time=times, dsc=st.none() | st.integers(0, 10**8), pic=st.none() | st.integers(0, 10**7),
    filters_on=st.booleans(), alarm=words, lo_limit=st.none() | st.integers(0, 100),
    hi_limit=st.none() | st.integers(0, 100), silence=st.booleans(),
    ch1=channels(), ch2=channels(), ch12=channels())

def suffix(prefix):
    return st.text("0123456789", max_size=min(2, 8 - len(prefix)))    # names fit 8 characters


@st.composite
def field_names_lines(draw):
    # each software version has its own suffixes (SR11/SR12, SQI09/SQI10 ...), order as real
    prefixes = ("SR", "SEF", "BISBIT", "BIS", "TOTPOW", "EMGLOW", "SQI", "IMPEDNCE", "ARTF")
    block = tuple(p + draw(suffix(p)) for p in prefixes)
    return FieldNamesLine(DEFAULT_FIELD_NAMES[:8] + block * 3)


header_lines = st.builds(HeaderLine, software_version=st.from_regex(r"[0-9]\.[0-9][0-9]", fullmatch=True),
                         channel_labels=st.tuples(*[words.filter(lambda w: w != "")] * 3))
version_lines = st.builds(VersionLine, time=times,
                          revisions=st.lists(words, min_size=1, max_size=6).map(tuple),
                          serial_number=words)
error_lines = st.builds(ErrorLine, st.lists(words, max_size=5).map(tuple))
imped_lines = st.builds(ImpedanceLine, st.lists(words, max_size=5).map(tuple))
any_message = (data_lines | field_names_lines() | header_lines | version_lines | error_lines
               | imped_lines)
streams = st.lists(any_message, min_size=1, max_size=5)


# --- the real layout --------------------------------------------------------

def test_reads_the_real_data_line_quoted_in_protocols_md():
    [m] = decode_all(b"\x00" + REAL_LINE.encode() + b"\r\n")
    assert m.time == datetime(2015, 7, 3, 13, 39, 45)
    assert (m.dsc, m.pic, m.filters_on, m.alarm, m.lo_limit, m.hi_limit, m.silence) == (
        10, 27, True, "None", None, None, True)
    assert m.ch1 == ChannelValues(sr_pct=0.0, sef_hz=10.1, bisbits=0, bis=36.2, totpow_db=60.9,
                                  emglow_db=26.9, sqi_pct=100.0, impedance_kohm=10,
                                  artifact_mask=0)
    assert (m.ch2.bis, m.ch2.sef_hz, m.ch2.impedance_kohm) == (32.8, 0.1, 7)
    assert (m.ch12.bis, m.ch12.impedance_kohm) == (36.2, 0)


def test_encoder_writes_exactly_the_real_widths_and_separators():
    [m] = decode_all(b"\x00" + REAL_LINE.encode() + b"\r\n")
    line = encode_line(m)
    assert line == REAL_LINE                      # byte for byte what the monitor sent
    fields = line.split("|")
    assert fields[-1] == "" and len(fields) == 36   # 35 fields, each closed by '|'
    assert [len(f) for f in fields[:-1]] == [19, 9] + [8] * 33
    assert encode(m) == b"\x00" + REAL_LINE.encode("ascii") + b"\r\n"


def test_words_left_aligned_numbers_right_aligned():
    line = encode_line(DataLine(datetime(2024, 1, 2, 3, 4, 5), 10, 27, False, "High", 40, None,
                                False, ChannelValues(bis=45.0), ChannelValues(), ChannelValues()))
    fields = line.split("|")
    assert fields[0] == "01/02/2024 03:04:05"
    assert fields[3:8] == ["Off     ", "High    ", "      40", "Off     ", "No      "]
    assert fields[11] == "    45.0"


def test_field_name_and_header_lines_match_the_capture():
    raw = (FIXTURES / "COM1_02.07.2015_12.08.53.txt").read_bytes()
    lines = raw.split(b"\r\n")
    time_line = next(l for l in lines if l.startswith(b"TIME")).decode()
    names = tuple(f.strip() for f in time_line.split("|")[:-1])
    assert encode_line(FieldNamesLine(names)) == time_line
    # the logging program lost the first byte of S_HDR3; the rest must match ours
    hdr_line = next(l for l in lines if l.startswith(b"_HDR3")).decode()
    assert encode_line(HeaderLine("3.21")) == "S" + hdr_line


@pytest.mark.parametrize("path", CAPTURES, ids=lambda p: p.name)
def test_every_intact_record_of_the_captures_decodes_and_re_encodes_identically(path):
    raw = path.read_bytes()
    intact = [m.group(0) for m in INTACT_RE.finditer(raw)]
    decoder = BisAsciiDecoder()
    data = [m for m in decode_all(raw, decoder) if isinstance(m, DataLine)]
    assert [encode(m) for m in data] == intact
    assert decoder.stats.rejected > 0            # the broken records are counted, not decoded


def test_field_names_of_the_other_software_version_are_matched_by_prefix():
    raw = (FIXTURES / "COM1_02.07.2015_12.08.53.txt").read_bytes()
    decoder = BisAsciiDecoder()
    decode_all(raw, decoder)
    assert "SQI09" in decoder.field_names and "SR11" in decoder.field_names


def test_data_fields_are_found_by_name_not_by_position():
    names = list(DEFAULT_FIELD_NAMES)
    names[11], names[14] = names[14], names[11]        # Ch. 1 BIS and SQI columns swapped
    fields = REAL_LINE.split("|")
    fields[11], fields[14] = fields[14], fields[11]
    header = encode(FieldNamesLine(tuple(names)))
    _, m = decode_all(header + b"\x00" + "|".join(fields).encode() + b"\r\n")
    assert (m.ch1.bis, m.ch1.sqi_pct) == (36.2, 100.0)


def test_incomplete_field_names_are_rejected_and_the_previous_layout_kept():
    names = list(DEFAULT_FIELD_NAMES)
    names[14] = "XYZ"                                  # no SQI for Ch. 1
    decoder = BisAsciiDecoder()
    out = decode_all(encode(FieldNamesLine(tuple(names))) + b"\x00" + REAL_LINE.encode() + b"\r\n",
                     decoder)
    assert [type(m) for m in out] == [DataLine] and decoder.stats.rejected == 1
    assert out[0].ch1.sqi_pct == 100.0


# --- no value ---------------------------------------------------------------

NO_SENSOR_BLOCK = "     0.0|     0.0|    8000|     0.0|     0.0|     0.0|     0.0|       1|06001000|"


def test_no_sensor_pattern_gives_no_values_but_keeps_the_status_fields():
    line = QUOTED[:QUOTED.index("|     0.0|    10.1")] + "|" + NO_SENSOR_BLOCK * 3
    [m] = decode_all(b"\x00" + line.encode() + b"\r\n")
    for ch in m.channels:
        assert (ch.bis, ch.sqi_pct, ch.sr_pct, ch.sef_hz, ch.totpow_db, ch.emglow_db) == (None,) * 6
        assert (ch.bisbits, ch.artifact_mask, ch.impedance_kohm) == (0x8000, 0x06001000, 1)
    assert encode_line(m) == line     # and the encoder writes the monitor's 0.0 back


def test_invalid_sentinels_and_unmeasured_impedance_are_none():
    fields = REAL_LINE.split("|")
    fields[11] = " -3276.8"           # Ch. 1 BIS
    fields[13] = " -3276.7"           # Ch. 1 EMGLOW
    fields[15] = "    3277"           # Ch. 1 IMPEDNCE
    [m] = decode_all(b"\x00" + "|".join(fields).encode() + b"\r\n")
    assert (m.ch1.bis, m.ch1.emglow_db, m.ch1.impedance_kohm) == (None, None, None)
    assert m.ch1.sqi_pct == 100.0 and m.ch2.bis == 32.8
    assert encode_line(m).split("|")[11] == " -3276.8"


def test_encoder_refuses_values_that_cannot_be_sent():
    with pytest.raises(ValueError):
        encode(DataLine(datetime(2024, 1, 1), 1, 1, True, "None", None, None, False,
                        ChannelValues(bis=-1.0), ChannelValues(), ChannelValues()))
    with pytest.raises(ValueError):
        encode(DataLine(datetime(2024, 1, 1), 1, 1, True, "a|b", None, None, False,
                        ChannelValues(), ChannelValues(), ChannelValues()))


# --- other records and commands ---------------------------------------------

def test_version_line_of_the_public_emulator_without_trailing_bar():
    line = b"VERSION |07/02/2015 12:23:53|    3.30|    3.30|    1.25|    1.08|    3.15|    3.00|C008800\r\n"
    [m] = decode_all(line)
    assert m == VersionLine(datetime(2015, 7, 2, 12, 23, 53),
                            ("3.30", "3.30", "1.25", "1.08", "3.15", "3.00"), "C008800")
    assert m.system_rev == "3.30"


def test_host_commands_are_single_bytes():
    assert encode_command(Command.HEADERS_AND_DATA) == b"D"
    assert parse_command(ord("C")) is Command.STOP_ALL
    assert parse_command(ord("z")) is Command.IMPEDANCE_OFF
    assert parse_command(ord("q")) is None


# --- properties -------------------------------------------------------------

@SETTINGS
@given(any_message)
def test_round_trip_every_message_type(message):
    decoder = BisAsciiDecoder()
    assert decode_all(encode(message), decoder) == [message]
    assert decoder.stats.rejected == 0


@SETTINGS
@given(data_lines, field_names_lines())
def test_data_lines_round_trip_under_either_software_versions_names(line, names):
    assert decode_all(encode(names) + encode(line)) == [names, line]


@settings(max_examples=15, deadline=None)
@given(st.lists(any_message, min_size=1, max_size=3))
def test_a_stream_split_at_every_byte_boundary_decodes_the_same(messages):
    data = b"".join(encode(m) for m in messages)
    for i in range(len(data) + 1):
        decoder = BisAsciiDecoder()
        assert decoder.feed(data[:i]) + decoder.feed(data[i:]) + decoder.finish() == messages


@SETTINGS
@given(streams, st.data())
def test_garbage_between_records_loses_nothing(messages, data):
    parts = []
    for m in messages:
        parts += [data.draw(st.binary(max_size=40)), encode(m)]
    assert decode_all(b"".join(parts)) == messages


@SETTINGS
@given(streams, st.data())
def test_garbage_inside_a_record_loses_only_that_record(messages, data):
    k = data.draw(st.integers(0, len(messages) - 1))
    record = encode(messages[k])
    at = data.draw(st.integers(1, len(record) - 2))     # after the NUL, before the LF
    garbage = data.draw(st.binary(min_size=1, max_size=40))
    broken = record[:at] + garbage + record[at:]
    out = decode_all(b"".join(encode(m) for m in messages[:k]) + broken
                     + b"".join(encode(m) for m in messages[k + 1:]))
    others = messages[:k] + messages[k + 1:]
    # the touched record is gone, or (garbage that only widened a padded field) still read
    assert out == others or (out[:k] == messages[:k] and out[k + 1:] == messages[k + 1:]
                             and len(out) == len(messages))


@SETTINGS
@given(st.lists(st.binary(max_size=3000), max_size=6))
def test_arbitrary_bytes_never_raise_and_the_buffer_stays_bounded(chunks):
    decoder = BisAsciiDecoder()
    for chunk in chunks:
        decoder.feed(chunk)
        assert len(decoder._line) <= MAX_LINE_BYTES
    decoder.finish()


def test_an_over_long_line_is_discarded_and_the_next_record_read():
    [m] = decode_all(b"\x00" + REAL_LINE.encode() + b"\r\n")
    decoder = BisAsciiDecoder()
    out = decoder.feed(b"x" * (3 * MAX_LINE_BYTES)) + decoder.feed(b"yy\r\n" + encode(m))
    assert out == [m] and decoder.stats.rejected == 1
    assert decoder.stats.skipped_bytes >= 3 * MAX_LINE_BYTES
