"""The Asena codec's fast paths give what the plain definitions give:
the CRC (binascii) against a bit-by-bit CRC-16/CCITT-FALSE, the number
formatting and parsing (text rounding) against decimal.Decimal half-up
rounding, the frame encoder's single check of the joined fields against
a check of each field, and the decoder's whole-frame path against the same
bytes fed one at a time (the general path)."""
from __future__ import annotations

from decimal import ROUND_HALF_UP, Decimal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import asena as a
from tests.test_fuzz_live import crc_ccitt_false   # the bit-by-bit reference of the spec

SETTINGS = settings(max_examples=200, deadline=None)




def decimal_format(value: float, places: int) -> str:
    exact = Decimal(repr(float(value))).quantize(Decimal(1).scaleb(-places), rounding=ROUND_HALF_UP)
    return f"{abs(exact) if exact == 0 else exact:.{places}f}"


def decimal_parse(text: str, places: int) -> float:
    return float(Decimal(text).quantize(Decimal(1).scaleb(-places), rounding=ROUND_HALF_UP)) + 0.0


@SETTINGS
@given(st.binary(max_size=300))
def test_crc_is_the_bitwise_ccitt_false(data):
    assert a.crc16(data) == crc_ccitt_false(data)


# values near the rounding edges: k/1000 + half a unit of the 2nd and 3rd decimal
edges = st.builds(lambda k, d: k / 1000 + d, st.integers(-10**9 + 1, 10**9 - 1),
                  st.sampled_from([0.0, 0.005, 0.0005, -0.005, 0.004999, 1e-7]))
numbers = st.one_of(st.floats(-1e9 + 1, 1e9 - 1, allow_nan=False), edges,
                    st.floats(-1e-3, 1e-3), st.integers(-10**8, 10**8))


@SETTINGS
@given(numbers, st.sampled_from([2, 3]))
def test_format_decimal_rounds_half_up_as_decimal_does(value, places):
    if not abs(value) < 1e9:
        return
    assert a.format_decimal(value, places) == decimal_format(value, places)


@pytest.mark.parametrize("value, places, text", [
    (0.095, 2, "0.10"), (3.456, 2, "3.46"), (2.675, 2, "2.68"), (-0.004, 2, "0.00"),
    (-0.005, 2, "-0.01"), (1e-05, 3, "0.000"), (999999999.995, 2, "1000000000.00"), (12, 3, "12.000")])
def test_format_decimal_edges(value, places, text):
    assert a.format_decimal(value, places) == text == decimal_format(value, places)


wire_numbers = st.builds(
    lambda sign, whole, dot, frac: sign + whole + (("." + frac) if dot else ""),
    st.sampled_from(["", "-"]), st.from_regex(r"[0-9]{1,9}", fullmatch=True), st.booleans(),
    st.from_regex(r"[0-9]{0,9}", fullmatch=True))


@SETTINGS
@given(wire_numbers, st.sampled_from([2, 3]))
def test_parse_decimal_reads_as_decimal_does(text, places):
    got = a.parse_decimal(text, places)
    want = decimal_parse(text, places)
    assert got == want and str(got) == str(want)       # -0.0 is 0.0 both ways


@SETTINGS
@given(st.lists(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7e), max_size=12),
                min_size=1, max_size=8))
def test_encode_frame_accepts_exactly_the_fields_a_frame_can_carry(fields):
    fields[0] = fields[0] or "X"
    legal = all(not set(f) & set("!^|") for f in fields)
    if legal:
        raw = a.encode_frame(fields)
        assert a.AsenaDecoder().feed(raw)[0].fields == tuple(fields)
    else:
        bad = next(f for f in fields if set(f) & set("!^|"))
        with pytest.raises(ValueError, match="only printable ASCII") as error:
            a.encode_frame(fields)
        assert repr(bad) in str(error.value)


@pytest.mark.parametrize("fields", [("INF", 12), ("INF", None), ("INF", "é"), ("INF", "a\tb")])
def test_encode_frame_refuses_fields_that_are_not_printable_text(fields):
    with pytest.raises(ValueError, match="only printable ASCII"):
        a.encode_frame(fields)


def _decoded(decoder: a.AsenaDecoder, items) -> tuple:
    return (tuple(items), decoder.stats.messages, decoder.stats.rejected, decoder.stats.skipped_bytes,
            decoder.aborted, decoder.buffered)


frame_like = st.one_of(
    st.lists(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E, blacklist_characters="!^|"),
                     max_size=12), min_size=1, max_size=6).filter(lambda f: f[0])
    .map(a.encode_frame),                                         # good frames
    st.lists(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E, blacklist_characters="!^|"),
                     max_size=12), min_size=1, max_size=6).filter(lambda f: f[0])
    .map(lambda f: bytearray(a.encode_frame(f))).flatmap(         # a byte changed: bad CRC, two frames...
        lambda b: st.tuples(st.integers(0, len(b) - 1), st.sampled_from(b"!\r\x1baZ|^0")).map(
            lambda iv: bytes(b[:iv[0]] + bytes([iv[1]]) + b[iv[0] + 1:]))),
    st.binary(max_size=40).map(lambda b: b"!" + b + b"\r"),      # anything between the delimiters
    st.just(b"!" + b"A" * (a.MAX_FRAME_BYTES - 2) + b"\r"),      # the longest and one too long
    st.just(b"!" + b"A" * (a.MAX_FRAME_BYTES - 1) + b"\r"),
)


@SETTINGS
@given(frame_like, st.binary(max_size=3))
def test_a_whole_frame_read_at_once_decodes_as_byte_by_byte(data, before):
    for prefix in (b"", before):     # a decoder fresh or in the middle of something
        whole, single = a.AsenaDecoder(report_errors=True), a.AsenaDecoder(report_errors=True)
        whole.feed(prefix), single.feed(prefix)
        at_once = whole.feed(data)
        one_by_one = [item for i in range(len(data)) for item in single.feed(data[i:i + 1])]
        assert _decoded(whole, at_once) == _decoded(single, one_by_one)
