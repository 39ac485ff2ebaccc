"""The virtual BIS monitor's wire face (emulators/bis_monitor.py) on a real
pseudo-terminal, driven by a small rig (tests/bis_minirig.py) and read by a
raw pyserial host that knows only the spec (protocol/spec/bis.md)."""
from __future__ import annotations

import struct
import time

import pytest
import serial

from bis_minirig import MiniRig, script_bis
from emulators.bis_monitor import DEFAULT_EPOCH, BisMonitorFace
from emulators.bis_model import BisMonitorModel
from emulators.pty_port import PtyPort
from protocol import bis_ascii as ba
from protocol import bis_binary as bb

PV_FRAME_BYTES = 10 + 12 + 120


# -- a raw host ----------------------------------------------------------------------------
def open_host(path) -> serial.Serial:
    return serial.Serial(str(path), 57600, timeout=0)


def read_quiet(ser: serial.Serial, first_wait_s: float = 0.5, quiet_s: float = 0.05) -> bytes:
    """Everything that arrives until the line has been quiet for quiet_s."""
    data = b""
    deadline = time.monotonic() + first_wait_s
    last = None
    while True:
        chunk = ser.read(4096)
        now = time.monotonic()
        if chunk:
            data += chunk
            last = now
        elif (last is not None and now - last >= quiet_s) or (last is None and now >= deadline):
            return data
        time.sleep(0.005)


def read_items(ser: serial.Serial, n: int, timeout_s: float = 2.0) -> list:
    """Decode monitor output until n items arrived (then a short wait for extras)."""
    decoder = bb.BisBinaryDecoder()
    items = []
    deadline = time.monotonic() + timeout_s
    while len(items) < n and time.monotonic() < deadline:
        items += decoder.feed(ser.read(4096))
        time.sleep(0.005)
    items += decoder.feed(read_quiet(ser, first_wait_s=0.05))
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0
    return items


def request(ser, message, seq: int = 7) -> None:
    ser.write(bb.encode(bb.packet(message, frame_seq=seq, msg_seq=seq)))


def frames_by_hand(raw: bytes) -> list[bytes]:
    """Split monitor output into frames by the length field; assert every checksum."""
    frames, i = [], 0
    while i < len(raw):
        assert raw[i:i + 2] == b"\xba\xab", f"frame start expected at {i}"
        n = struct.unpack_from("<H", raw, i + 4)[0]
        frame = raw[i:i + 10 + n]
        assert len(frame) == 10 + n
        assert sum(frame[2:-2]) & 0xFFFF == struct.unpack_from("<H", frame, len(frame) - 2)[0]
        frames.append(frame)
        i += 10 + n
    return frames


def decode_all(raw: bytes):
    decoder = bb.BisBinaryDecoder()
    items = decoder.feed(raw)
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0
    return items


def vars_of(items):
    return [p for p in items if isinstance(p, bb.DataPacket) and isinstance(p.message, bb.ProcessedVars)]


@pytest.fixture
def binary_rig(tmp_path):
    rig = MiniRig(tmp_path / "bis", mode="binary")
    host = open_host(rig.path)
    yield rig, host
    host.close()
    rig.close()


@pytest.fixture
def ascii_rig(tmp_path, request):
    period = getattr(request, "param", 5)
    rig = MiniRig(tmp_path / "bis", mode="ascii", ascii_period_s=period)
    host = open_host(rig.path)
    yield rig, host
    host.close()
    rig.close()


def start_binary(rig, host, seq: int = 7):
    request(host, bb.HostRequest.send_processed_vars(), seq)
    items = decode_all(read_quiet(host))
    assert items == [bb.Ack(seq)]


# -- binary ------------------------------------------------------------------------------
def test_binary_processed_vars_once_per_simulated_second_with_the_patients_bis(binary_rig):
    rig, host = binary_rig
    assert rig.tick(2) == [False, False]            # nothing before the host asks
    assert read_quiet(host, first_wait_s=0.1) == b""
    start_binary(rig, host)
    seqs = []
    for _ in range(5):
        t = rig.t_s
        assert rig.tick() == [True]
        raw = read_quiet(host)
        frames = frames_by_hand(raw)
        assert len(frames) == 1 and len(frames[0]) == PV_FRAME_BYTES
        (packet,) = vars_of(decode_all(raw))
        assert packet.routing_id == bb.Routing.DATA
        pv = packet.message
        for ch in (pv.ch1, pv.ch2, pv.ch12):
            assert ch.bis == pytest.approx(script_bis(t), abs=0.05)
            assert ch.sqi_pct == 100.0 and ch.bis_bits == 0 and ch.artifact_mask == 0
        assert pv.ch12.bis_deci == round(script_bis(t) * 10)
        assert all(b.test_result == 0 and 0 < b.impedance_kohm < 10 for b in pv.impedance)
        seqs.append(packet.msg_seq)
    assert seqs == list(range(2, 7))                  # the monitor's second count
    assert rig.face.counters()["samples_sent"] == 5
    assert "output_started" in rig.link.kinds()

    request(host, bb.HostRequest.stop_processed_vars(), 8)
    time.sleep(0.05)
    assert decode_all(read_quiet(host)) == [bb.Ack(8)]
    assert rig.tick(3) == [False] * 3
    assert read_quiet(host, first_wait_s=0.1) == b""
    assert "output_stopped" in rig.link.kinds()


def test_binary_revision_info_answered(binary_rig):
    rig, host = binary_rig
    request(host, bb.HostRequest.send_revision_info(), 3)
    items = read_items(host, 2)
    assert items[0] == bb.Ack(3)
    (info,) = items[1:]
    assert info.routing_id == bb.Routing.REVISION_INFO
    assert isinstance(info.message, bb.RevisionInfo)
    assert bb.revision_text(info.message.system_rev) == "3.30"


def test_binary_garbage_and_bad_checksum_are_counted_and_the_next_request_served(binary_rig):
    rig, host = binary_rig
    good = bb.encode(bb.packet(bb.HostRequest.send_processed_vars(), frame_seq=5))
    bad = bytearray(good)
    bad[-1] ^= 0x01
    garbage = b"\x00\xffnot a frame\xba"
    host.write(garbage + bytes(bad))
    assert read_quiet(host, first_wait_s=0.2) == b""          # no answer to a bad frame
    assert rig.tick() == [False]                               # and no output started
    host.write(good)
    assert decode_all(read_quiet(host)) == [bb.Ack(5)]
    assert rig.tick() == [True]
    assert len(vars_of(decode_all(read_quiet(host)))) == 1
    counts = rig.face.counters()
    assert counts["rejected_frames"] >= 1
    assert counts["skipped_bytes"] >= len(garbage) + len(bad) - 1
    assert "bad_input" in rig.link.kinds()


def test_binary_raw_eeg_and_unknown_requests_are_refused_with_nak(binary_rig):
    rig, host = binary_rig
    request(host, bb.HostRequest.send_raw_eeg(128), 11)
    request(host, bb.OtherMessage(4242, b"\x01\x02"), 12)
    request(host, bb.HostRequest.stop_raw_eeg(), 13)
    request(host, bb.HostRequest.impedance(True), 14)
    assert read_items(host, 4) == [bb.Nak(11), bb.Nak(12), bb.Ack(13), bb.Ack(14)]
    assert rig.face.counters()["refused"] == 2
    assert rig.face.settings["impedance"] is True
    assert rig.tick() == [False]                  # none of them starts the processed variables


def test_binary_sensor_off_lead_off_and_artifact_on_the_wire(binary_rig):
    rig, host = binary_rig
    start_binary(rig, host)

    def one_frame():
        rig.tick()
        (packet,) = vars_of(decode_all(read_quiet(host)))
        return packet.message

    rig.model.set_sensor_off(True)
    pv = one_frame()
    for ch in pv.channels:
        assert ch.bis_bits & bb.NO_BIS_FLAG
        assert ch.bis_deci == bb.INVALID_RAW and ch.bis is None and ch.sqi_pct is None
        assert ch.artifact_mask == 0x06001000
    assert all(b.impedance_kohm is None for b in pv.impedance)

    rig.model.set_sensor_off(False)
    rig.model.set_lead_off(True, channel=2)
    pv = one_frame()
    assert pv.ch12.bis_bits == 0 and pv.ch12.bis_deci == bb.INVALID_RAW and pv.ch12.bis is None
    assert pv.ch12.sqi_deci_pct == 0
    assert pv.impedance[1].test_result == bb.ImpedanceBlock.LEAD_OFF | bb.ImpedanceBlock.HIGH_IMPEDANCE
    assert pv.impedance[1].impedance_kohm == 1000.0 and pv.impedance[0].test_result == 0
    assert (pv.ch1.artifact_mask, pv.ch2.artifact_mask, pv.ch12.artifact_mask) == (0, 0x9010, 0x2000)

    rig.model.set_lead_off(False)
    rig.model.set_artifact(10.0)
    pv = one_frame()
    assert pv.ch12.sqi_pct == 10.0 and pv.ch12.bis is None      # blanked below SQI 15
    assert pv.ch12.artifact_mask == 0x88
    rig.model.set_artifact(35.0)
    pv = one_frame()
    assert pv.ch12.sqi_pct == 35.0 and pv.ch12.bis == pytest.approx(script_bis(rig.t_s - 1), abs=0.05)


def test_no_reader_nothing_blocks_nothing_grows_and_a_new_reader_gets_a_fresh_stream(binary_rig):
    rig, host = binary_rig
    start_binary(rig, host)
    host.close()
    start = time.monotonic()
    assert rig.tick(300) == [False] * 300             # nobody reads: publish never blocks
    assert time.monotonic() - start < 3.0
    assert rig.port.pending_bytes == 0
    assert rig.port.stats.dropped_no_reader_bytes >= 299 * PV_FRAME_BYTES
    assert rig.face.counters()["samples_unread"] >= 299
    assert "host_closed_port" in rig.link.kinds()

    again = open_host(rig.path)
    try:
        assert read_quiet(again, first_wait_s=0.1) == b""      # nothing stale
        t = rig.t_s
        assert rig.tick() == [True]            # the monitor kept streaming: no need to ask
        (packet,) = vars_of(decode_all(read_quiet(again)))
        assert packet.msg_seq == int(t) and packet.message.ch12.bis == pytest.approx(script_bis(t), abs=0.05)
        request(again, bb.HostRequest.send_processed_vars(), 9)   # asking again is harmless
        assert decode_all(read_quiet(again)) == [bb.Ack(9)]
        assert rig.tick() == [True]
        assert len(vars_of(decode_all(read_quiet(again)))) == 1
    finally:
        again.close()


def test_a_reader_that_never_reads_costs_bounded_memory_and_never_blocks(binary_rig):
    rig, host = binary_rig
    start_binary(rig, host)
    start = time.monotonic()
    sent = rig.tick(400)                        # the host keeps the port open, reads nothing
    assert time.monotonic() - start < 3.0
    assert sent[0] and not sent[-1]             # accepted until the buffers are full, then dropped
    assert rig.port.pending_bytes <= rig.port.max_pending_bytes
    assert rig.port.stats.dropped_overflow_bytes > 0
    assert rig.face.counters()["samples_unread"] == sent.count(False)


def test_lost_sample_uses_up_its_sequence_number(binary_rig):
    rig, host = binary_rig
    start_binary(rig, host)
    rig.face.lose_next_samples(1)
    assert rig.tick(3) == [False, True, True]
    seqs = [p.msg_seq for p in vars_of(decode_all(read_quiet(host)))]
    assert seqs == [1, 2]


# -- ASCII -------------------------------------------------------------------------------
def records(raw: bytes) -> list[str]:
    """Monitor output split into records: each NUL, text, CR LF."""
    assert raw.startswith(b"\x00") and raw.endswith(b"\r\n")
    out = []
    for chunk in raw.split(b"\x00")[1:]:
        assert chunk.endswith(b"\r\n") and b"\r\n" not in chunk[:-2]
        out.append(chunk[:-2].decode("ascii"))
    return out


def fields(line: str) -> list[str]:
    assert line.endswith("|")
    return line[:-1].split("|")


def check_widths(line: str) -> list[str]:
    f = fields(line)
    assert len(f) == 35
    assert len(f[0]) == 19
    widths = [len(x) for x in f[1:]]
    if f[0].strip() in ("TIME", "S_HDR3"):
        assert widths == [8] * 34
    else:
        assert widths == [9] + [8] * 33
        assert len(line) == 327
    return f


def sim_time_text(t_s: float) -> str:
    from datetime import timedelta
    return ba.format_time(DEFAULT_EPOCH + timedelta(seconds=t_s))


def test_epoch_is_the_rigs():
    from emulators.rig import SIM_EPOCH
    assert DEFAULT_EPOCH == SIM_EPOCH


def test_ascii_headers_then_data_lines_every_five_simulated_seconds(ascii_rig):
    rig, host = ascii_rig
    host.write(b"D")
    header, names = records(read_quiet(host))
    h = check_widths(header)
    assert h[0] == "S_HDR3".ljust(19) and h[1].startswith("SYS ")
    assert (h[8].strip(), h[17].strip(), h[26].strip()) == ("Ch. 1", "Ch. 2", "Ch. 12")
    n = check_widths(names)
    assert [x.strip() for x in n] == list(ba.DEFAULT_FIELD_NAMES)

    lines_at = []
    for _ in range(11):
        t = rig.t_s
        sent = rig.tick()[0]
        raw = read_quiet(host, first_wait_s=0.1 if not sent else 0.5)
        assert sent == bool(raw)
        if raw:
            (line,) = records(raw)
            f = check_widths(line)
            assert f[0] == sim_time_text(t)
            assert f[1] == "       10" and f[3] == "On      " and f[5] == "Off     "
            for block in (8, 17, 26):   # SR SEF BISBIT BIS TOTPOW EMGLOW SQI IMPEDNCE ARTF2
                assert f[block + 3] == f"{script_bis(t):8.1f}"
                assert f[block + 2] == "    0000" and f[block + 6] == "   100.0"
                assert f[block + 8] == "00000000"
            assert f[8 + 7].strip().isdigit() and f[26 + 7] == "       0"
            lines_at.append(t)
    assert lines_at == [0.0, 5.0, 10.0]


@pytest.mark.parametrize("ascii_rig", [1], indirect=True)
def test_ascii_one_second_period_stop_updates_and_version(ascii_rig):
    rig, host = ascii_rig
    host.write(b"U")                                     # updates: no headers
    rig.output_on()
    assert rig.tick(3) == [True] * 3
    lines = records(read_quiet(host))
    assert [fields(x)[0] for x in lines] == [sim_time_text(t) for t in (0, 1, 2)]
    host.write(b"C")
    rig.serve_until(lambda: not rig.face.output_on)
    assert rig.tick(2) == [False, False]
    assert read_quiet(host, first_wait_s=0.1) == b""
    host.write(b"V")
    (version,) = records(read_quiet(host))
    v = fields(version)
    assert v[0] == "VERSION " and v[1] == sim_time_text(rig.t_s)
    assert isinstance(ba.BisAsciiDecoder().feed(b"\x00" + version.encode() + b"\r\n")[0], ba.VersionLine)
    host.write(b"zZeExXnN")
    rig.serve_until(lambda: rig.face.counters()["requests"] == 11)
    assert rig.face.settings == {"errors": True, "events": True, "impedance": True, "extra_vars": True}


@pytest.mark.parametrize("ascii_rig", [1], indirect=True)
def test_ascii_garbage_bytes_are_ignored_and_the_next_command_served(ascii_rig):
    rig, host = ascii_rig
    host.write(b"\x00\xff?#q\r\nD")
    header, names = records(read_quiet(host))
    assert header.startswith("S_HDR3") and names.startswith("TIME")
    assert rig.face.counters()["ignored_bytes"] == 7
    assert rig.tick() == [True]


@pytest.mark.parametrize("ascii_rig", [1], indirect=True)
def test_ascii_sensor_off_lead_off_and_artifact_patterns(ascii_rig):
    rig, host = ascii_rig
    host.write(b"U")
    rig.output_on()

    def one_line():
        rig.tick()
        (line,) = records(read_quiet(host))
        return check_widths(line)

    rig.model.set_sensor_off(True)
    f = one_line()
    for block in (8, 17, 26):   # the no-sensor line: 0.0 values, BISBIT 8000, ARTF2 06001000
        assert f[block:block + 9] == ["     0.0", "     0.0", "    8000", "     0.0", "     0.0",
                                      "     0.0", "     0.0", "    3277", "06001000"]

    rig.model.set_sensor_off(False)
    rig.model.set_lead_off(True, channel=2)
    f = one_line()
    for block in (8, 17, 26):   # a sensor connected, no EEG: 0.0 with SQI 0.0 (real captures)
        assert f[block + 2] == "    0000" and f[block + 3] == "     0.0" and f[block + 6] == "     0.0"
    assert f[17 + 7] == "    1000" and f[17 + 8] == "00009010"
    assert f[8 + 8] == "00000000" and f[26 + 8] == "00002000"

    rig.model.set_lead_off(False)
    rig.model.set_artifact(10.0)
    f = one_line()
    assert f[26 + 3] == " -3276.8" and f[26 + 6] == "    10.0" and f[26 + 8] == "00000088"
    decoded = ba.BisAsciiDecoder().feed(b"\x00" + "|".join(f).encode() + b"|\r\n")[0]
    assert decoded.ch12.bis is None and decoded.ch12.sqi_pct == 10.0


def test_bad_configuration_is_refused_clearly(tmp_path):
    with PtyPort(tmp_path / "p") as port:
        with pytest.raises(ValueError, match="binary, ascii"):
            BisMonitorFace(port, BisMonitorModel(), mode="hex")
        with pytest.raises(ValueError, match="ascii_period_s.*1, 5"):
            BisMonitorFace(port, BisMonitorModel(), mode="ascii", ascii_period_s=2)
