"""BIS monitor binary mode: frames, PROCESSED_VARS layout, resynchronisation."""
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.bis_binary import (
    FRAME_OVERHEAD, HOST_REQUEST_DATA_LENGTH, MAX_PAYLOAD, Ack, BisBinaryDecoder, DataPacket,
    DscInfo, HostRequest, ImpedanceBlock, MessageId, Nak, OtherMessage, ProcessedVars,
    RevisionInfo, TrendBlock, encode, encode_frame, encode_processed_vars, packet, revision_bytes,
    revision_text,
)

SETTINGS = settings(max_examples=80, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def decode_all(data: bytes, decoder=None):
    decoder = decoder or BisBinaryDecoder()
    return decoder.feed(data) + decoder.finish()


def u(bits):
    return st.integers(0, 2**bits - 1)


def s(bits):
    return st.integers(-2**(bits - 1), 2**(bits - 1) - 1)


# --- strategies -------------------------------------------------------------

dsc_infos = st.builds(DscInfo, u(8), u(8), u(8), u(8), u(16), u(16), s(32), s(32), s(32), s(32))
impedances = st.builds(ImpedanceBlock, u(16), u(16))
trends = st.builds(TrendBlock, s(16), s(16), u(16), s(16), s(16), s(16), s(16), s(16), s(32), u(32))
processed_vars = st.builds(ProcessedVars, dsc_infos, st.tuples(impedances, impedances),
                           u(32), u(32), u(32), u(32), st.tuples(trends, trends, trends))
revisions = st.binary(min_size=4, max_size=4)
revision_infos = st.builds(RevisionInfo, revisions, revisions, revisions, revisions, revisions,
                           revisions, u(32))
host_requests = st.sampled_from(sorted(HOST_REQUEST_DATA_LENGTH)).flatmap(
    lambda mid: st.builds(HostRequest, st.just(mid),
                          st.binary(min_size=HOST_REQUEST_DATA_LENGTH[mid],
                                    max_size=HOST_REQUEST_DATA_LENGTH[mid])))
known_ids = set(HOST_REQUEST_DATA_LENGTH) | {MessageId.PROCESSED_VARS, MessageId.REVISION_INFO}
others = st.builds(OtherMessage, u(32).filter(lambda i: i not in known_ids),
                   st.binary(max_size=200))
bodies = processed_vars | revision_infos | host_requests | others
data_packets = st.builds(DataPacket, u(16), u(32), u(16), bodies)
packets = data_packets | st.builds(Ack, u(16)) | st.builds(Nak, u(16))
streams = st.lists(packets, min_size=1, max_size=6)


# --- layout -----------------------------------------------------------------

def test_request_bytes_match_a_public_driver():
    # xeonfusion/VSCaptureBISV poll_request_processed_data: BA AB, then these 19 bytes, then
    # the 16-bit sum of them (0x0086), little-endian
    driver = bytes([0x00, 0x00, 0x0D, 0x00, 0x01, 0x00, 0x04, 0x00, 0x00, 0x00, 0x73, 0x00, 0x00,
                    0x00, 0x00, 0x00, 0x01, 0x00, 0x00])
    assert encode(packet(HostRequest.send_processed_vars())) == b"\xba\xab" + driver + b"\x86\x00"


def test_processed_vars_is_120_bytes_in_the_documented_order():
    pv = ProcessedVars(
        dsc=DscInfo(1, 2, 3, 4, 5, 6, 7, 8, 9, 10),
        impedance=(ImpedanceBlock(11, 12), ImpedanceBlock(13, 14)),
        filter_setting=15, smoothing_setting=16, spectral_artifact_mask=17,
        bispectral_artifact_mask=18,
        channels=tuple(TrendBlock(100 * c + 1, 100 * c + 2, 100 * c + 3, 100 * c + 4, 100 * c + 5,
                                  100 * c + 6, 100 * c + 7, 100 * c + 8, 100 * c + 9, 100 * c + 10)
                       for c in range(3)))
    body = pv.encode_body()
    assert len(body) == 120
    assert struct.unpack_from("<4B2H4i", body, 0) == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)
    assert struct.unpack_from("<4H4I", body, 24) == (11, 12, 13, 14, 15, 16, 17, 18)
    for c in range(3):   # Ch. 1, Ch. 2, Ch. 12: eight s16 then SQI and artifact as 32 bits
        assert struct.unpack_from("<8h2i", body, 48 + 24 * c) == tuple(100 * c + k for k in range(1, 11))
    frame = encode(packet(pv, frame_seq=7, msg_seq=3))
    assert len(frame) == FRAME_OVERHEAD + 12 + 120
    assert struct.unpack_from("<HHHH", frame, 0) == (0xABBA, 7, 132, 1)
    assert struct.unpack_from("<IIHH", frame, 8) == (4, 52, 3, 120)
    assert struct.unpack_from("<H", frame, len(frame) - 2)[0] == sum(frame[2:-2]) & 0xFFFF


@SETTINGS
@given(processed_vars, u(16), u(16))
def test_the_one_pack_processed_vars_encoder_gives_the_frames_encode_gives(pv, frame_seq, msg_seq):
    fast = encode_processed_vars(
        frame_seq, msg_seq, dsc=pv.dsc, impedance=[(b.value_deci_kohm, b.test_result) for b in pv.impedance],
        settings=(pv.filter_setting, pv.smoothing_setting, pv.spectral_artifact_mask,
                  pv.bispectral_artifact_mask),
        channels=[t.fields() for t in pv.channels])
    assert fast == encode(packet(pv, frame_seq=frame_seq, msg_seq=msg_seq))


def test_engineering_units_and_invalid_sentinels():
    t = TrendBlock(sr_deci_pct=125, sef95_centi_hz=1450, bis_bits=0, bis_deci=453,
                   bis_alt_deci=-3277, bis_alt2_deci=-3276, totpow_centi_db=6091,
                   emglow_centi_db=-32768, sqi_deci_pct=985, artifact_mask=0)
    assert (t.sr_pct, t.sef_hz, t.bis, t.totpow_db, t.sqi_pct) == (12.5, 14.5, 45.3, 60.91, 98.5)
    assert t.bis_alt is None and t.emglow_db is None      # raw <= -3277
    assert t.bis_alt2 == -327.6                            # just above the limit: a value
    no_bis = TrendBlock(sr_deci_pct=0, sef95_centi_hz=0, bis_bits=0x8000, bis_deci=0,
                        sqi_deci_pct=0, totpow_centi_db=0, emglow_centi_db=0)
    assert (no_bis.bis, no_bis.sqi_pct, no_bis.sr_pct, no_bis.emglow_db) == (None,) * 4
    assert ImpedanceBlock(52, 0).impedance_kohm == 5.2 and ImpedanceBlock(32768, 4).impedance_kohm is None


def test_from_values_round_trips_through_the_accessors():
    t = TrendBlock.from_values(bis=45.3, sqi_pct=98.5, emglow_db=30.12, sr_pct=0.0, sef_hz=14.55)
    assert (t.bis_deci, t.sqi_deci_pct, t.emglow_centi_db, t.sef95_centi_hz) == (453, 985, 3012, 1455)
    assert (t.bis, t.sqi_pct, t.emglow_db, t.sr_pct, t.sef_hz) == (45.3, 98.5, 30.12, 0.0, 14.55)
    assert t.totpow_db is None and t.totpow_centi_db == -32768
    assert TrendBlock.fields_from_values(bis=45.3, sqi_pct=98.5, artifact_mask=7) == TrendBlock.from_values(
        bis=45.3, sqi_pct=98.5, artifact_mask=7).fields()
    with pytest.raises(ValueError):
        TrendBlock.from_values(bis=4000.0)


def test_revision_info_and_text():
    info = RevisionInfo(system_rev=revision_bytes("3.30"), serial_number=8800)
    [p] = decode_all(encode(packet(info, msg_seq=1)))
    assert p.routing_id == 6 and p.message == info
    assert revision_text(p.message.system_rev) == "3.30" and len(info.encode_body()) == 28


def test_requests_are_built_as_the_drivers_send_them():
    assert HostRequest.send_processed_vars(with_spectra=True).data == b"\x01"
    assert HostRequest.send_processed_vars().with_spectra is False
    assert HostRequest.send_raw_eeg(128).data == b"\x80\x00"
    assert packet(HostRequest.send_revision_info()).routing_id == 6
    assert [HostRequest.impedance(True).message_id, HostRequest.errors(False).message_id] == [1000, 1003]


# --- properties -------------------------------------------------------------

@SETTINGS
@given(packets)
def test_round_trip_every_message_type(p):
    decoder = BisBinaryDecoder()
    assert decode_all(encode(p), decoder) == [p]
    assert (decoder.stats.rejected, decoder.stats.skipped_bytes) == (0, 0)


@settings(max_examples=20, deadline=None)
@given(st.lists(packets, min_size=1, max_size=3))
def test_a_stream_split_at_every_byte_boundary_decodes_the_same(ps):
    data = b"".join(encode(p) for p in ps)
    for i in range(len(data) + 1):
        decoder = BisBinaryDecoder()
        assert decoder.feed(data[:i]) + decoder.feed(data[i:]) + decoder.finish() == ps


@SETTINGS
@given(streams, st.data())
def test_garbage_between_frames_loses_nothing(ps, data):
    parts = []
    for p in ps:
        parts += [data.draw(st.binary(max_size=60)), encode(p)]
    # garbage heavy in start bytes, as a payload would carry them
    parts.append(data.draw(st.lists(st.sampled_from([b"\xba", b"\xab", b"\xba\xab", b"\x00"]),
                                    max_size=10).map(b"".join)))
    assert decode_all(b"".join(parts)) == ps


@SETTINGS
@given(streams, st.data())
def test_garbage_inside_a_frame_loses_only_that_frame(ps, data):
    k = data.draw(st.integers(0, len(ps) - 1))
    frame = encode(ps[k])
    at = data.draw(st.integers(1, len(frame) - 1))
    garbage = data.draw(st.binary(min_size=1, max_size=60))
    stream = (b"".join(encode(p) for p in ps[:k]) + frame[:at] + garbage + frame[at:]
              + b"".join(encode(p) for p in ps[k + 1:]))
    # the touched frame is gone, or (garbage that only preceded its start bytes) still read
    assert decode_all(stream) in (ps[:k] + ps[k + 1:], ps)


@SETTINGS
@given(st.lists(st.binary(max_size=3000), max_size=6))
def test_arbitrary_bytes_never_raise_and_the_buffer_stays_bounded(chunks):
    decoder = BisBinaryDecoder()
    for chunk in chunks:
        decoder.feed(chunk)
        assert len(decoder._buf) <= FRAME_OVERHEAD + MAX_PAYLOAD
    decoder.finish()
    assert len(decoder._buf) == 0


@SETTINGS
@given(packets, packets, packets, st.data())
def test_a_single_flipped_bit_is_always_rejected(before, p, after, data):
    frame = bytearray(encode(p))
    bit = data.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit // 8] ^= 1 << (bit % 8)
    assert decode_all(bytes(frame)) == []
    # and the neighbours survive, wherever the bit was (start bytes, length, checksum ...)
    assert decode_all(encode(before) + bytes(frame) + encode(after)) == [before, after]


def test_every_single_bit_flip_of_a_processed_vars_frame_is_rejected():
    # exhaustively, the sum checksum catches every flip outside the length field and the
    # frame/payload length check every flip inside it
    good = encode(packet(ProcessedVars(channels=(TrendBlock.from_values(bis=45.0),) * 3)))
    for bit in range(8 * len(good)):
        frame = bytearray(good)
        frame[bit // 8] ^= 1 << (bit % 8)
        assert decode_all(bytes(frame)) == [], bit


def test_a_flipped_length_bit_does_not_lose_later_frames_even_without_finish():
    later = [packet(ProcessedVars(channels=(TrendBlock.from_values(bis=float(i)),) * 3), msg_seq=i)
             for i in range(12)]                         # 12 x 142 bytes > a maximal frame
    bad = bytearray(encode(later[0]))
    bad[5] ^= 0x02                                       # length 132 -> 644: waits for more bytes
    decoder = BisBinaryDecoder()
    out = decoder.feed(encode(Ack(1)) + bytes(bad) + b"".join(encode(p) for p in later))
    assert out == [Ack(1)] + later and decoder.stats.rejected >= 1


def test_start_bytes_inside_a_payload_cannot_desynchronise():
    tricky = ProcessedVars(filter_setting=0xABBA, spectral_artifact_mask=0x0084ABBA,
                           channels=(TrendBlock(artifact_mask=0xABBAABBA),) * 3)
    frames = [packet(tricky, msg_seq=i) for i in range(3)]
    assert decode_all(b"".join(encode(f) for f in frames)) == frames
    broken = bytearray(encode(frames[0]))
    broken[-1] ^= 0xFF                                   # bad checksum on the first
    assert decode_all(bytes(broken) + encode(frames[1]) + encode(frames[2])) == frames[1:]


def test_absurd_length_is_rejected_at_once():
    decoder = BisBinaryDecoder()
    out = decoder.feed(b"\xba\xab\x00\x00\xff\xff\x01\x00" + encode(Ack(3)))
    assert out == [Ack(3)] and decoder.stats.rejected == 1


def test_a_sound_frame_with_a_malformed_message_is_dropped_whole():
    short = struct.pack("<IIHH", 4, 52, 0, 100) + bytes(100)      # PROCESSED_VARS of 100 bytes
    decoder = BisBinaryDecoder()
    out = decode_all(encode_frame(1, 1, short) + encode(Nak(2)), decoder)
    assert out == [Nak(2)] and decoder.stats.rejected == 1
    assert decoder.stats.skipped_bytes == FRAME_OVERHEAD + len(short)


def test_frame_and_payload_header_lengths_must_agree():
    # checksum right, but the payload header claims 5 data bytes where the frame holds 10
    lying = encode_frame(1, 1, struct.pack("<IIHH", 4, 50, 0, 5) + bytes(10))
    decoder = BisBinaryDecoder()
    assert decode_all(lying + encode(Ack(4)), decoder) == [Ack(4)]
    assert decoder.stats.rejected == 1
