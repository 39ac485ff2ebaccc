"""Asena GH serial protocol: CRC, framing, streaming decoder, typed messages."""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import asena as a
from protocol.asena import (
    AsenaAlarm, AsenaDecoder, AsenaError, AsenaFrame, ErrorCode, ErrorReply, FrameFault,
    InfState, UnparsedReply, crc16, encode, encode_frame, parse_command, parse_reply,
)

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])

GOOD = b"!INF|4961\r"     # a frame known to be valid (check value from PROTOCOLS.md)

# Replies recorded from a real GH (PROTOCOLS.md), exactly as on the wire.
RECORDED_REPLIES = [
    b"!INST_SERIALNO^8002-51740|050B\r",
    b"!COMMS_PROTOCOL^Asena Rev 2.1.5|661A\r",
    b"!REMOTE_CTRL^ENABLED^****^PERMIT^0^ms|7BB0\r",
    b"!REMOTE_CTRL^DISABLED|EF95\r",
    b"!COMMS_RESPONSE_MAX^4000^ms|DFDF\r",
    b"!SYRINGE_STATUS^BD PLASTIPAK^ 50^CONF|1CF8\r",
    b"!INF_RATE_MAX_SYRINGE^1200.00^ml/h|8575\r",
    b"!INF_RATE^0.10^ml/h|D407\r",
    b"!INF_START|38F3\r",
    b"!INF_STOP|CD57\r",
    b"!INF_VI_CLEAR|A706\r",
    b"!ALARM^AL_NOALM^ ^ |C73B\r",
]
# A status reply from a real GH on hold with an alarm (quoted in a comment of
# mdpnp's AlarisMITM.java; its CRC checks).
REAL_INF = b"!INF^8002-51733^A^HLD^0.00^ml/h^^0.969^ml^530.15^mmHg^00:04:09^EVENT^214725|DB9D\r"
# Commands as drivers send them (mdpnp Asena.java, SingleSimAlaris.java).
RECORDED_COMMANDS = [
    b"!INST_SERIALNO|457D\r", b"!COMMS_PROTOCOL|E8DA\r", b"!COMMS_RESPONSE_MAX|7E29\r",
    b"!REMOTE_CTRL^ENABLED^3CC1|B1F1\r", b"!REMOTE_CTRL^DISABLED|EF95\r",
    b"!SYRINGE_STATUS|4102\r", b"!INF_RATE_MAX_SYRINGE|8F30\r", b"!ALARM|50B2\r",
    b"!INF|4961\r", b"!INF_START|38F3\r", b"!INF_STOP|CD57\r", b"!INF_VI_CLEAR|A706\r",
]


def decode_all(data: bytes, **kwargs) -> list:
    return AsenaDecoder(report_errors=True, **kwargs).feed(data)


def frames_of(items) -> list[AsenaFrame]:
    return [item for item in items if isinstance(item, AsenaFrame)]


def one_frame(data: bytes) -> AsenaFrame:
    items = decode_all(data)
    assert len(items) == 1 and isinstance(items[0], AsenaFrame), items
    return items[0]


# --- CRC and key --------------------------------------------------------------------
@pytest.mark.parametrize("text, check", [
    ("INF", "4961"), ("INF_START", "38F3"), ("INF_RATE^3.50^ml/h", "3885"),
    ("123456789", "29B1"),     # the catalogue check value of CRC-16/CCITT-FALSE
])
def test_crc_check_values(text, check):
    assert a.crc_text(text) == check
    assert crc16(text.encode()) == int(check, 16)


def test_crc_of_empty_text_is_init():
    assert crc16(b"") == 0xFFFF


def test_remote_key_rule():
    assert a.remote_key("8002-51740") == "3CC1"
    assert a.remote_key("8002-51733") == "9535"    # key mdpnp's driver sends to that pump


def test_encode_frame_layout():
    assert encode_frame(["INF_RATE", "3.50", "ml/h"]) == b"!INF_RATE^3.50^ml/h|3885\r"
    assert encode_frame(("INF",)) == GOOD


@pytest.mark.parametrize("fields", [(), ("",), ("A^B",), ("INF", "a|b"), ("INF", "x!"),
                                    ("INF", "\r"), ("INF", "\x1b"), ("INF", "é"), ("X" * 300,)])
def test_encode_frame_refuses_what_a_frame_cannot_carry(fields):
    with pytest.raises(ValueError):
        encode_frame(fields)


# --- recorded frames ------------------------------------------------------------------
@pytest.mark.parametrize("raw", RECORDED_REPLIES + [REAL_INF])
def test_recorded_replies_decode_and_reencode_byte_identical(raw):
    reply = parse_reply(one_frame(raw))
    assert not isinstance(reply, UnparsedReply), reply
    assert encode(reply) == raw


def test_recorded_reply_values():
    values = [parse_reply(one_frame(raw)) for raw in RECORDED_REPLIES]
    serial, proto, ena, dis, resp, syr, rmax, rate, start, stop, clear, alarm = values
    assert serial == a.SerialNoReply("8002-51740")
    assert proto.version == "Asena Rev 2.1.5"
    assert ena.enabled and ena.permission == "PERMIT" and ena.time_ms == 0
    assert not dis.enabled and isinstance(dis, a.RemoteCtrlReply)
    assert resp.response_max_ms == 4000
    assert (syr.brand, syr.size_ml, syr.status) == ("BD PLASTIPAK", 50, "CONF")
    assert rmax.rate_max_ml_h == 1200.0
    assert rate == a.RateReply(0.1)
    assert (type(start), type(stop), type(clear)) == (
        a.InfStartReply, a.InfStopReply, a.VolumeInfusedClearReply)
    assert alarm.code == AsenaAlarm.NONE and not alarm.active


def test_real_status_reply_fields():
    status = parse_reply(one_frame(REAL_INF))
    assert status.serial == "8002-51733"
    assert status.alarm_active is True
    assert status.state == InfState.HOLD and not status.running
    assert status.rate_ml_h == 0.0
    assert status.drug == ""
    assert status.volume_infused_ml == pytest.approx(0.969)
    assert status.pressure_mmhg == pytest.approx(530.15)
    assert status.time_remaining_s == 4 * 60 + 9
    assert (status.log_type, status.log_id) == ("EVENT", 214725)


@pytest.mark.parametrize("raw", RECORDED_COMMANDS)
def test_recorded_commands_parse_and_reencode_byte_identical(raw):
    command = parse_command(one_frame(raw))
    assert not isinstance(command, ErrorReply), command
    assert encode(command) == raw


def test_rate_sent_with_one_decimal_is_taken_and_reencoded_with_two():
    command = parse_command(one_frame(b"!INF_RATE^0.1^ml/h|B775\r"))   # as a driver sent it
    assert command == a.RateSet(0.1)
    assert encode(command) == b"!INF_RATE^0.10^ml/h|D407\r"


def test_remote_ctrl_command_carries_the_key():
    assert parse_command(one_frame(b"!REMOTE_CTRL^ENABLED^3CC1|B1F1\r")) == a.RemoteCtrl(True, "3CC1")
    assert encode(a.RemoteCtrl(True, a.remote_key("8002-51740"))) == b"!REMOTE_CTRL^ENABLED^3CC1|B1F1\r"


def test_same_text_is_a_command_one_way_and_a_reply_the_other():
    frame = one_frame(b"!INF_RATE^3.50^ml/h|3885\r")
    assert parse_command(frame) == a.RateSet(3.5)
    assert parse_reply(frame) == a.RateReply(3.5)
    assert parse_command(AsenaFrame(("INF_RATE",))) == a.RateQuery()


# --- rates and numbers ------------------------------------------------------------------
def rate_cmd(text: str, **kwargs):
    return parse_command(AsenaFrame(("INF_RATE", text, "ml/h")), **kwargs)


@pytest.mark.parametrize("text, rate", [
    ("12", 12.0), ("12.0", 12.0), ("12.00", 12.0), ("3.456", 3.46), ("3.454", 3.45),
    ("0.1", 0.1), ("0.095", 0.1), ("2.125", 2.13), ("2.135", 2.14), ("1200", 1200.0), ("1200.00", 1200.0), ("007.5", 7.5),
])
def test_rate_set_accepts_host_formats_and_rounds_to_resolution(text, rate):
    assert rate_cmd(text) == a.RateSet(rate)
    assert encode(a.RateReply(rate)).split(b"^")[1] == f"{rate:.2f}".encode()


@pytest.mark.parametrize("text", ["nan", "NaN", "inf", "-inf", "1e3", "1E3", "", "abc", "12,5",
                                  " 12", "12 ", "+5", "0x10", "1_000", ".5", "١٢", "12.3.4",
                                  "9" * 20])
def test_rate_set_rejects_non_numbers_as_bad_argument(text):
    reply = rate_cmd(text)
    assert isinstance(reply, ErrorReply) and reply.code == ErrorCode.BAD_ARGUMENT
    assert reply.command == "INF_RATE"


@pytest.mark.parametrize("text", ["0", "0.00", "0.09", "0.094", "1200.01", "1201", "-1", "5000"])
def test_rate_set_rejects_out_of_range(text):
    reply = rate_cmd(text)
    assert isinstance(reply, ErrorReply) and reply.code == ErrorCode.OUT_OF_RANGE


def test_rate_limit_follows_the_syringe():
    assert rate_cmd("700", rate_max_ml_h=600.0).code == ErrorCode.OUT_OF_RANGE
    assert rate_cmd("600", rate_max_ml_h=600.0) == a.RateSet(600.0)
    assert max(a.RATE_MAX_BY_SYRINGE_ML.values()) == a.RATE_MAX_ML_H


@pytest.mark.parametrize("fields", [("INF_RATE", "12"), ("INF_RATE", "12", "ml/min"),
                                    ("INF_RATE", "12", "ml/h", "x")])
def test_rate_set_needs_the_ml_h_unit(fields):
    assert parse_command(AsenaFrame(fields)).code == ErrorCode.BAD_ARGUMENT


@pytest.mark.parametrize("text, value", [("12", 12.0), ("-50.00", -50.0), ("0.969", 0.969),
                                         ("3.4567", 3.457)])
def test_parse_decimal(text, value):
    assert a.parse_decimal(text, 3) == value


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), 1e12])
def test_format_decimal_refuses_what_is_not_a_finite_value(value):
    with pytest.raises(ValueError):
        a.format_decimal(value, 2)


def test_format_decimal_rounds_half_up_and_never_writes_minus_zero():
    assert a.format_decimal(3.455, 2) == "3.46"
    assert a.format_decimal(-0.001, 2) == "0.00"


# --- command errors -------------------------------------------------------------------
def test_unknown_command_names_it():
    reply = parse_command(AsenaFrame(("REMQUERY", "DEACT")))
    assert reply == a.error_reply("REMQUERY", ErrorCode.UNKNOWN_COMMAND)


def test_error_reply_to_any_decodable_frame_can_be_sent():
    # a 250-character unknown name must not make the answer too long to encode
    name = "X" * (a.MAX_FRAME_BYTES - 8)
    reply = parse_command(one_frame(encode_frame((name,))))
    assert reply.code == ErrorCode.UNKNOWN_COMMAND and reply.command == "?"
    assert parse_reply(one_frame(encode(reply))) == reply
    short = parse_command(AsenaFrame(("Y" * a.MAX_ECHOED_NAME,)))
    assert short.command == "Y" * a.MAX_ECHOED_NAME


@pytest.mark.parametrize("fields", [
    ("INF_START", "now"), ("INF", ""), ("REMOTE_CTRL",), ("REMOTE_CTRL", "ENABLED"),
    ("REMOTE_CTRL", "ENABLED", ""), ("REMOTE_CTRL", "ON", "3CC1"), ("REMOTE_CFG", "DISABLED", "x"),
])
def test_bad_arguments(fields):
    reply = parse_command(AsenaFrame(fields))
    assert isinstance(reply, ErrorReply) and reply.code == ErrorCode.BAD_ARGUMENT
    assert reply.command == fields[0]


def test_commands_that_need_remote_control():
    needing = {cls.NAME for cls in a.COMMAND_TYPES if cls.NEEDS_REMOTE}
    assert needing == {"INF_RATE", "INF_START", "INF_STOP", "INF_VI_CLEAR"}
    assert not a.RateQuery.NEEDS_REMOTE and a.RateSet.NEEDS_REMOTE


def test_error_reply_layout():
    raw = encode(a.error_reply("INF_RATE", ErrorCode.OUT_OF_RANGE, "rate 5000 too high"))
    text, crc = raw[1:-1].split(b"|")
    assert raw[:1] == b"!" and raw[-1:] == b"\r"
    assert text.split(b"^") == [b"ERROR", b"INF_RATE", b"OUT_OF_RANGE", b"rate 5000 too high"]
    assert int(crc, 16) == crc16(text)
    assert parse_reply(one_frame(raw)).code == ErrorCode.OUT_OF_RANGE


def test_every_error_code_has_a_text():
    for code in ErrorCode:
        assert a.error_reply("X", code).text


def test_pump_answers_bad_crc_and_malformed_but_not_truncated():
    items = decode_all(b"!INF|4962\r" b"!INF\r" b"!INF_ST" + GOOD)
    assert [i.reason for i in items if isinstance(i, AsenaError)] == [
        FrameFault.BAD_CRC, FrameFault.MALFORMED, FrameFault.TRUNCATED]
    assert frames_of(items) == [AsenaFrame(("INF",))]
    answers = [a.error_reply_for(i) for i in items if isinstance(i, AsenaError)]
    assert [x.code if x else None for x in answers] == [ErrorCode.BAD_CRC, ErrorCode.BAD_FRAME, None]
    assert all(x.command == "?" for x in answers if x)


# --- replies ---------------------------------------------------------------------------
def status(**changes) -> a.StatusReply:
    base = dict(serial="8002-51740", alarm_active=False, state=InfState.RUNNING, rate_ml_h=3.5,
                volume_infused_ml=1.25, pressure_mmhg=17.91, time_remaining_s=3600, log_id=7)
    return a.StatusReply(**{**base, **changes})


def test_status_reply_layout():
    fields = encode(status())[1:-6].decode().split("^")
    assert fields == ["INF", "8002-51740", "-", "RUN", "3.50", "ml/h", "", "1.250", "ml", "17.91",
                      "mmHg", "01:00:00", "EVENT", "7"]


@pytest.mark.parametrize("time_s, text", [(None, "24+"), (0, "00:00:00"), (249, "00:04:09"),
                                          (86399, "23:59:59"), (86400, "24+"), (10**6, "24+")])
def test_status_time_remaining(time_s, text):
    assert status(time_remaining_s=time_s).fields()[11] == text


@pytest.mark.parametrize("index, bad", [(2, "X"), (3, ""), (4, "nan"), (5, "ml/min"), (7, "inf"),
                                        (9, "high"), (10, "kPa"), (11, "4 min"), (13, "-1")])
def test_status_reply_with_a_bad_field_is_unparsed_not_raised(index, bad):
    fields = list(status().fields())
    fields[index] = bad
    assert isinstance(parse_reply(AsenaFrame(tuple(fields))), UnparsedReply)


def test_status_reply_keeps_an_unknown_state_token():
    fields = list(status().fields())
    fields[3] = "DOSE"
    assert parse_reply(AsenaFrame(tuple(fields))).state == "DOSE"


def test_alarm_reply_forms():
    occl = a.AlarmReply.for_alarm(AsenaAlarm.OCCLUSION)
    assert occl.active and encode(occl)[1:-6] == b"ALARM^AL_OCCLU^OCCLUSION^ "
    assert encode(a.AlarmReply()) == b"!ALARM^AL_NOALM^ ^ |C73B\r"
    assert set(a.ALARM_TEXTS) == set(AsenaAlarm)
    # a form seen in public code: code, text, empty fourth field; and an unknown code
    assert parse_reply(AsenaFrame(("ALARM", "AL_VTBIS", "", ""))).code == "AL_VTBIS"


def test_volume_infused_reply():
    assert encode(a.VolumeInfusedReply(1.5))[1:-6] == b"INF_VI^1.500^ml"


@pytest.mark.parametrize("fields", [("NOPE",), ("INF_START", "x"), ("INF_VI", "1"),
                                    ("INF_VI", "x", "ml"), ("REMOTE_CTRL", "MAYBE"),
                                    ("SYRINGE_STATUS", "BD", "fifty", "CONF"), ("ALARM",),
                                    ("COMMS_RESPONSE_MAX", "-1", "ms"), ("ERROR", "X")])
def test_unreadable_replies_are_unparsed(fields):
    assert isinstance(parse_reply(AsenaFrame(fields)), UnparsedReply)


# --- hypothesis: round trips of every message type ------------------------------------
FIELD_CHARS = st.characters(min_codepoint=0x20, max_codepoint=0x7E, blacklist_characters="!^|")
text = st.text(FIELD_CHARS, max_size=12)
short = st.text(FIELD_CHARS, max_size=8)
token = st.text(FIELD_CHARS, min_size=1, max_size=8)
rates = st.integers(10, 120000).map(lambda c: c / 100)
any_rate = st.integers(0, 120000).map(lambda c: c / 100)
volumes = st.integers(0, 10**7).map(lambda m: m / 1000)
pressures = st.integers(-10**5, 10**5).map(lambda c: c / 100)
uints = st.integers(0, 10**9 - 1)


def remote(cls):
    return st.one_of(st.just(cls(False)), token.map(lambda key: cls(True, key)))


def remote_reply(cls):
    return st.one_of(st.just(cls(False)), st.builds(cls, st.just(True), short, uints))


COMMAND_STRATEGIES = {
    **{cls: st.just(cls()) for cls in a.COMMAND_TYPES if cls not in (a.RemoteCtrl, a.RemoteCfg, a.RateSet)},
    a.RemoteCtrl: remote(a.RemoteCtrl),
    a.RemoteCfg: remote(a.RemoteCfg),
    a.RateSet: rates.map(a.RateSet),
}
REPLY_STRATEGIES = {
    a.SerialNoReply: token.map(a.SerialNoReply),
    a.CommsProtocolReply: text.map(a.CommsProtocolReply),
    a.CommsResponseMaxReply: uints.map(a.CommsResponseMaxReply),
    a.RemoteCtrlReply: remote_reply(a.RemoteCtrlReply),
    a.RemoteCfgReply: remote_reply(a.RemoteCfgReply),
    a.StatusReply: st.builds(
        a.StatusReply, serial=short, alarm_active=st.booleans(),
        state=st.one_of(st.sampled_from(InfState), token), rate_ml_h=any_rate,
        volume_infused_ml=volumes, pressure_mmhg=pressures,
        time_remaining_s=st.one_of(st.none(), st.integers(0, 86399)), log_id=uints,
        drug=short, log_type=short),
    a.RateReply: any_rate.map(a.RateReply),
    a.InfStartReply: st.just(a.InfStartReply()),
    a.InfStopReply: st.just(a.InfStopReply()),
    a.VolumeInfusedReply: volumes.map(a.VolumeInfusedReply),
    a.VolumeInfusedClearReply: st.just(a.VolumeInfusedClearReply()),
    a.SyringeStatusReply: st.builds(a.SyringeStatusReply, text, st.integers(0, 999), text),
    a.RateMaxSyringeReply: rates.map(a.RateMaxSyringeReply),
    a.AlarmReply: st.builds(a.AlarmReply, st.one_of(st.sampled_from(AsenaAlarm), token), text, text),
    a.ErrorReply: st.builds(a.ErrorReply, token, st.one_of(st.sampled_from(ErrorCode), token), text),
}
commands = st.sampled_from(list(COMMAND_STRATEGIES)).flatmap(COMMAND_STRATEGIES.get)
replies = st.sampled_from(list(REPLY_STRATEGIES)).flatmap(REPLY_STRATEGIES.get)


def test_strategies_cover_every_message_type():
    assert set(COMMAND_STRATEGIES) == set(a.COMMAND_TYPES)
    assert set(REPLY_STRATEGIES) == set(a.REPLY_TYPES)


@SETTINGS
@given(commands)
def test_command_round_trip(command):
    assert parse_command(one_frame(a.encode_command(command))) == command


@SETTINGS
@given(replies)
def test_reply_round_trip(reply):
    assert parse_reply(one_frame(a.encode_reply(reply))) == reply


def test_encoders_check_direction():
    with pytest.raises(TypeError):
        a.encode_command(a.InfStartReply())
    with pytest.raises(TypeError):
        a.encode_reply(a.InfStart())


@SETTINGS
@given(st.lists(text, min_size=1, max_size=6).filter(lambda f: f[0]))
def test_any_fields_round_trip_through_the_frame(fields):
    assert one_frame(encode_frame(fields)).fields == tuple(fields)


@SETTINGS
@given(st.lists(st.text(st.characters(max_codepoint=0x7F), max_size=10), min_size=1, max_size=15))
def test_parsers_never_raise_on_any_fields(fields):
    frame = AsenaFrame(tuple(fields))
    assert isinstance(parse_command(frame), (ErrorReply, *a.COMMAND_TYPES))
    assert isinstance(parse_reply(frame), (UnparsedReply, *a.REPLY_TYPES))


@SETTINGS
@given(st.lists(text, min_size=1, max_size=30).filter(lambda f: f[0]), st.integers(0, 240))
def test_pump_can_always_encode_its_answer_to_a_decoded_frame(fields, pad):
    fields[0] = fields[0] + "N" * pad
    try:
        raw = encode_frame(fields)
    except ValueError:
        return                              # too long to be a frame at all
    answer = parse_command(one_frame(raw))
    assert isinstance(encode(answer), bytes)


# --- hypothesis: the streaming decoder ----------------------------------------------------
messages = st.lists(st.one_of(commands, replies), min_size=1, max_size=6)


@SETTINGS
@given(messages)
def test_split_at_every_byte_boundary_decodes_the_same(msgs):
    stream = b"".join(encode(m) for m in msgs)
    expected = decode_all(stream)
    assert len(expected) == len(msgs)
    assert [parse_reply(f) if isinstance(m, a.AsenaReply) else parse_command(f)
            for f, m in zip(expected, msgs)] == msgs
    for cut in range(len(stream) + 1):
        decoder = AsenaDecoder(report_errors=True)
        assert decoder.feed(stream[:cut]) + decoder.feed(stream[cut:]) == expected
    decoder = AsenaDecoder(report_errors=True)
    assert [x for i in range(len(stream)) for x in decoder.feed(stream[i:i + 1])] == expected


def is_subsequence(needles, haystack) -> bool:
    it = iter(haystack)
    return all(any(n == h for h in it) for n in needles)


@SETTINGS
@given(messages, st.data())
def test_garbage_between_frames_loses_no_frame(msgs, data):
    frames = [encode(m) for m in msgs]
    garbage = [data.draw(st.binary(max_size=40)) for _ in range(len(frames) + 1)]
    stream = garbage[0] + b"".join(f + g for f, g in zip(frames, garbage[1:]))
    decoder = AsenaDecoder()
    got = decoder.feed(stream)
    want = [one_frame(f) for f in frames]
    assert is_subsequence(want, got)
    if not any(b"!" in g for g in garbage):
        assert got == want      # no frame start in the garbage: nothing but the frames
        assert decoder.stats.rejected == 0


@SETTINGS
@given(messages, st.data())
def test_garbage_inside_a_frame_loses_only_that_frame(msgs, data):
    frames = [encode(m) for m in msgs]
    hit = data.draw(st.integers(0, len(frames) - 1))
    at = data.draw(st.integers(1, len(frames[hit]) - 2))     # strictly inside
    junk = data.draw(st.binary(min_size=1, max_size=20))
    broken = frames[hit][:at] + junk + frames[hit][at:]
    stream = b"".join(broken if i == hit else f for i, f in enumerate(frames))
    got = AsenaDecoder().feed(stream)
    others = [one_frame(f) for i, f in enumerate(frames) if i != hit]
    assert is_subsequence(others, got)


noise = st.one_of(
    st.binary(max_size=300),
    # long frame-like runs: a start then printable text with no CR, ESC or '!'
    st.text(FIELD_CHARS, min_size=200, max_size=700).map(lambda t: b"!" + t.encode()),
    st.sampled_from([b"!", b"\r", b"\x1b", b"|", GOOD]),
)


@SETTINGS
@given(st.lists(noise, max_size=20))
def test_arbitrary_bytes_never_raise_and_the_buffer_stays_bounded(chunks):
    decoder = AsenaDecoder(report_errors=True)
    for chunk in chunks:
        for item in decoder.feed(chunk):
            assert isinstance(item, (AsenaFrame, AsenaError))
            if isinstance(item, AsenaError):
                assert len(item.raw) <= a.MAX_FRAME_BYTES + 1
        assert decoder.buffered <= a.MAX_FRAME_BYTES
    assert decoder.feed(GOOD)[-1] == AsenaFrame(("INF",))   # still in step afterwards


def test_over_long_frame_is_discarded_counted_and_answered():
    decoder = AsenaDecoder(report_errors=True)
    items = decoder.feed(b"!")
    for _ in range(100):                       # 10 kB without CR, fed in pieces
        items += decoder.feed(b"A" * 100)
        assert decoder.buffered <= a.MAX_FRAME_BYTES
    assert [i.reason for i in items] == [FrameFault.TOO_LONG]
    assert a.error_reply_for(items[0]).code == ErrorCode.BAD_FRAME
    assert decoder.stats.rejected == 1
    assert decoder.feed(b"AAAA\r" + GOOD) == [AsenaFrame(("INF",))]
    assert decoder.stats.skipped_bytes > 9000      # the tail of the long frame


def test_frame_of_exactly_the_maximum_length_passes():
    filler = "X" * (a.MAX_FRAME_BYTES - len(encode_frame(("A", ""))))
    frame = encode_frame(("A", filler))
    assert len(frame) == a.MAX_FRAME_BYTES
    assert one_frame(frame).fields == ("A", filler)


def test_without_report_errors_only_frames_come_out():
    decoder = AsenaDecoder()
    assert decoder.feed(b"xx!INF|0000\r!INF\r" + GOOD) == [AsenaFrame(("INF",))]
    assert decoder.stats.rejected == 2 and decoder.stats.skipped_bytes == 2
    assert decoder.stats.messages == 1


def test_esc_aborts_the_frame_being_received():
    decoder = AsenaDecoder(report_errors=True)
    items = decoder.feed(b"!INF_ST\x1bART|38F3\r" + GOOD + b"\x1b")
    assert items == [AsenaFrame(("INF",))]            # aborted, and never answered
    assert decoder.aborted == 1 and decoder.stats.rejected == 0
    # '!INF_ST' + ESC, then 'ART|38F3\r' outside any frame, then a lone ESC
    assert decoder.stats.skipped_bytes == 8 + 9 + 1


@pytest.mark.parametrize("raw", [b"!|FFFF\r", b"!^A|" + a.crc_text("^A").encode() + b"\r",
                                 b"!INF|4961x\r", b"!INF|496\r",
                                 b"!INF|4961|" + a.crc_text("INF|4961").encode() + b"\r",
                                 b"!INF|496g\r", b"!INF\xff|" + f"{crc16(b'INF' + bytes([255])):04X}".encode() + b"\r",
                                 b"!A\tB|" + a.crc_text("A\tB").encode() + b"\r"])
def test_malformed_frames_are_refused(raw):
    (item,) = decode_all(raw)
    assert isinstance(item, AsenaError) and item.reason == FrameFault.MALFORMED
    assert item.raw == raw


def test_lower_case_crc_digits_are_refused():
    # 'a' and 'A' differ in one bit: accepting both would let that flip through
    crc = a.crc_text("INF_VI_CLEAR")
    assert crc != crc.lower()
    (item,) = decode_all(b"!INF_VI_CLEAR|" + crc.lower().encode() + b"\r")
    assert isinstance(item, AsenaError)


# --- a single flipped bit is always refused -------------------------------------------------
def check_bit_flips(frame: bytes) -> None:
    original = one_frame(frame)
    text = frame[1:frame.rindex(b"|")]
    for index in range(len(frame)):
        for bit in range(8):
            flipped = bytearray(frame)
            flipped[index] ^= 1 << bit
            decoder = AsenaDecoder(report_errors=True)
            items = decoder.feed(bytes(flipped) + GOOD)
            got = frames_of(items)
            errors = [i for i in items if isinstance(i, AsenaError)]
            assert original not in got or original == AsenaFrame(("INF",)) and got == [original]
            assert got[-1] == AsenaFrame(("INF",))            # the next frame is never lost
            # at most one answer per flipped frame, so a host stays in step
            assert len([e for e in errors if a.error_reply_for(e)]) <= 1
            new = flipped[index]
            if index == 0:                                    # no frame start: skipped
                assert decoder.stats.skipped_bytes == len(frame) and not errors
            elif index == len(frame) - 1:                     # no CR: cut off by the next '!'
                assert [e.reason for e in errors] == [FrameFault.TRUNCATED]
            elif new == 0x1B:                                 # ESC: abandoned, not answered
                assert decoder.aborted == 1 and not errors and got == [AsenaFrame(("INF",))]
            elif new == 0x0D:                                 # CR: a short, malformed frame
                assert [e.reason for e in errors] == [FrameFault.MALFORMED]
            elif new == 0x21:                                 # '!': the frame splits in two
                assert errors[0].reason == FrameFault.TRUNCATED
                # The tail is checked as a frame of its own. It can pass only when
                # the CRC register after the text up to and including the flipped
                # byte is back at its initial value (1 in 65536; see the test
                # below): then it is a different, shorter frame, never the original.
                tail_passes = index <= len(text) and crc16(text[:index]) == 0xFFFF
                assert len(got) == (2 if tail_passes else 1)
            else:
                assert len(errors) == 1 and errors[0].reason in (FrameFault.BAD_CRC,
                                                                 FrameFault.MALFORMED)
                assert got == [AsenaFrame(("INF",))]


@pytest.mark.parametrize("frame", RECORDED_REPLIES + RECORDED_COMMANDS + [REAL_INF])
def test_single_bit_flip_in_recorded_frames_is_refused(frame):
    check_bit_flips(frame)


@settings(max_examples=80, deadline=None)
@given(st.one_of(commands, replies))
def test_single_bit_flip_in_any_message_is_refused(message):
    check_bit_flips(encode(message))


def test_bit_flip_that_makes_a_frame_start():
    # '1' (0x31) -> '!' (0x21): the serial number splits the frame in two
    frame = b"!INST_SERIALNO^8002-51740|050B\r"
    flipped = frame.replace(b"51740", b"5!740")
    items = decode_all(flipped)
    assert [i.reason for i in items] == [FrameFault.TRUNCATED, FrameFault.BAD_CRC]
    assert items[0].raw == b"!INST_SERIALNO^8002-5" and items[1].raw == b"!740|050B\r"
    assert [a.error_reply_for(i) is not None for i in items] == [False, True]


def test_tail_after_a_flipped_start_passes_only_on_a_crc_coincidence():
    # The coincidence built on purpose: the CRC register after "SN4684811" is
    # back at its initial value, so after a flip '1' -> '!' the tail "INF"
    # carries a CRC that is valid for itself. It is a different frame, and the
    # original never passes.
    prefix = b"SN468481"
    assert crc16(prefix + b"1") == 0xFFFF
    text = prefix + b"1INF"
    frame = b"!" + text + b"|" + f"{crc16(text):04X}".encode() + b"\r"
    original = one_frame(frame)
    items = decode_all(frame.replace(prefix + b"1", prefix + b"!"))
    assert [type(i) for i in items] == [AsenaError, AsenaFrame]
    assert items[0].reason == FrameFault.TRUNCATED
    assert items[1] == AsenaFrame(("INF",)) != original
