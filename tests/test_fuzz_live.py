"""Hostile input on the LIVE devices (issue 7, item 4): the daemons run as
separate processes on their real ports (pseudo-terminals, the CAN hub's TCP
port) and are flooded and fuzzed from outside, as a hostile or broken host
would. The decoders have their own fuzz tests (tests/test_bis_*.py,
tests/test_asena.py, tests/test_canbus.py); here the whole device is under
test: port, decoder, face, rig loop and, for CAN, the embedded hub.

After each flood the device must still answer a valid request correctly, and
its memory (VmRSS, and VmHWM for the peak, from /proc/PID/status) must stay
within the bound stated in the test. Random valid frames are checked against
the protocol specifications (protocol/spec/*.md), frame by frame. Every wait
has a timeout: a device that hangs fails, it never stalls the suite.

Frames are built here by hand (struct, the CRC written out) so that a bug in
the project's encoders cannot hide one in the devices; replies are read with
the protocol's decoders (themselves tested against the specs).
"""
from __future__ import annotations

import itertools
import os
import random
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal

import canopen
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from live_daemons import HubClient, SerialHost, send_line, start_daemon
from protocol import asena
from protocol import bis_ascii as ba
from protocol import bis_binary as bb
from protocol import pump_profile as pp

FLOOD_BYTES = 1 << 20            # 1 MiB of random bytes per serial flood
WARM_UP_BYTES = 64 << 10         # some garbage first, so one-time allocations are not counted
CAN_FLOOD_FRAMES = 100_000
BIS_SPEED = 50                   # simulated seconds per wall second: a sample every 20 ms
PUMP_SPEED = 2                   # the Asena watchdog (4 s simulated) stays 2 s of wall time
STALL_SPEED = 200                # the never-reading test: 28 KB/s of frames to refuse

# Memory bounds (KiB), justified in the tests' docstrings.
SERIAL_GROWTH_KIB = 1024
CAN_GROWTH_KIB = 8 * 1024

# Deterministic (derandomize), and a failing example is reported as found, not
# shrunk: every try on a live device may cost a timeout.
FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                phases=[Phase.explicit, Phase.generate],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def flood_bytes(seed: int, n: int = FLOOD_BYTES) -> bytes:
    return random.Random(seed).randbytes(n)


def collect(host: SerialHost, decoder, done, timeout_s: float, what: str) -> list:
    """Feed what the device sends to `decoder` until done(items); fail after timeout_s."""
    items: list = []
    deadline = time.monotonic() + timeout_s
    while not done(items):
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {timeout_s} s; last items: {items[-4:]!r}")
        items.extend(decoder.feed(host.take()))
    return items


def measure_from(daemon) -> dict:
    """The daemon's memory now, its peak counted from now on."""
    daemon.reset_peak()
    return daemon.memory_kib()


def growth_kib(before: dict, after: dict) -> tuple[int, int]:
    """(VmRSS growth, VmHWM peak above the VmRSS before), KiB."""
    return after["VmRSS"] - before["VmRSS"], after["VmHWM"] - before["VmRSS"]


def report(what: str, before: dict, after: dict, **figures) -> None:
    rss, peak = growth_kib(before, after)
    extra = ", ".join(f"{k} {v}" for k, v in figures.items())
    print(f"\n[{what}] VmRSS {before['VmRSS']} -> {after['VmRSS']} KiB (growth {rss}, "
          f"peak +{peak}); {extra}")


# =============================================================================
# BIS monitor, binary mode
# =============================================================================
START = b"\xba\xab"
DATA, ACK, NAK = 1, 2, 3
# spec/bis.md, "Host to monitor": data bytes each request carries. The monitor
# ACKs those it serves, NAKs SEND_RAW_EEG (no EEG), and drops a known request
# with another data length as malformed.
REQUEST_DATA_BYTES = {111: 2, 112: 0, 115: 1, 116: 0, 1000: 0, 1001: 0, 1002: 0, 1003: 0, 1004: 0}
SEND_RAW_EEG, SEND_PROCESSED_VARS, STOP_PROCESSED_VARS, SEND_REVISION_INFO = 111, 115, 116, 1004
# Monitor-to-host messages decoded by size (spec: "Monitor to host"): another size is malformed.
MONITOR_MESSAGE_BYTES = {52: 120, 1102: 28}
MAX_PAYLOAD = 1024
PROCESSED_VARS_FRAME_BYTES = 10 + 12 + 120
# An idle line (zeros are no frame): completes any candidate frame a stray `BA AB`
# left waiting for its declared length (at most 10 + 1024 bytes; spec, "Receiving").
BINARY_FILL = bytes(10 + MAX_PAYLOAD)


def binary_frame(seq: int, frame_type: int, payload: bytes = b"", checksum_delta: int = 0) -> bytes:
    body = struct.pack("<HHH", seq, len(payload), frame_type) + payload
    return START + body + struct.pack("<H", (sum(body) + checksum_delta) & 0xFFFF)


def binary_request(message_id: int, data: bytes = b"", seq: int = 0, routing: int = 4,
                   msg_seq: int = 0, declared_bytes: int | None = None) -> bytes:
    declared = len(data) if declared_bytes is None else declared_bytes
    payload = struct.pack("<IIHH", routing, message_id, msg_seq, declared) + data
    return binary_frame(seq, DATA, payload)


def acks(items) -> list[tuple[str, int]]:
    return [("ack" if isinstance(i, bb.Ack) else "nak", i.seq) for i in items if isinstance(i, (bb.Ack, bb.Nak))]


def processed_vars(items) -> list[bb.DataPacket]:
    return [i for i in items if isinstance(i, bb.DataPacket) and isinstance(i.message, bb.ProcessedVars)]


def check_processed_vars(packets: list[bb.DataPacket], lowest_bis: float = 80) -> None:
    """One frame a simulated second, one BIS in all three channels (above 80: an
    awake patient, who gets no drug from the BIS monitor daemon)."""
    seqs = [p.msg_seq for p in packets]
    assert all(b - a == 1 for a, b in zip(seqs, seqs[1:])), seqs
    for p in packets:
        bis = [ch.bis for ch in p.message.channels]
        assert bis[0] == bis[1] == bis[2] and lowest_bis < bis[0] <= 100, bis
        assert all(0 <= ch.sqi_pct <= 100 for ch in p.message.channels)


@pytest.fixture(scope="module")
def bis_binary(tmp_path_factory):
    daemon = start_daemon(tmp_path_factory.mktemp("bis-binary"), "bis-monitor", "--mode", "binary",
                          "--clock", "realtime", "--speed", str(BIS_SPEED))
    host = SerialHost(daemon.endpoints["bis"])
    decoder = bb.BisBinaryDecoder()      # one for the whole stream: it must never reject
    yield daemon, host, decoder
    host.close()
    assert daemon.stop() == 0
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0


def binary_round_trip(host, decoder, frame: bytes, seq: int, timeout_s: float = 5.0) -> list:
    """Send an idle fill and `frame`; items up to the ACK/NAK of `seq`."""
    host.write(BINARY_FILL + frame)
    return collect(host, decoder, lambda items: any(s == seq for _, s in acks(items)), timeout_s,
                   f"ACK/NAK for frame {seq}")


def test_bis_binary_serves_after_a_1_mib_random_flood(bis_binary):
    """1 MiB of random bytes written at full speed, then SEND_PROCESSED_VARS:
    ACK with the request's sequence id, then PROCESSED_VARS once a simulated
    second with the patient's BIS; everything the monitor sent meanwhile
    decodes without a single rejected frame.

    Memory bound: VmRSS growth and VmHWM peak < 1 MiB. Nothing in the daemon
    may scale with the input: the decoder holds at most 10 + 1024 bytes, the
    port at most 4 KiB for a slow reader, reads are 64 KiB, and bad input is
    reported at counts 1, 10, 100... only. Retaining the flood (1 MiB as
    bytes, far more as Python objects) would exceed the bound; allocator noise
    measured here is tens of KiB.
    """
    daemon, host, decoder = bis_binary
    host.write(flood_bytes(11, WARM_UP_BYTES))
    binary_round_trip(host, decoder, binary_request(SEND_REVISION_INFO, seq=1, routing=6), 1)
    before = measure_from(daemon)
    t0 = time.monotonic()
    host.write(flood_bytes(1))
    write_s = time.monotonic() - t0
    items = binary_round_trip(host, decoder, binary_request(SEND_PROCESSED_VARS, b"\x00", seq=0x1234), 0x1234)
    served_s = time.monotonic() - t0
    assert acks(items)[-1] == ("ack", 0x1234)
    start = len(items)
    items += collect(host, decoder, lambda new: len(processed_vars(new)) >= 4, 5.0, "PROCESSED_VARS")
    check_processed_vars(processed_vars(items[start:]))
    after = daemon.memory_kib()
    report("BIS binary flood", before, after, write_s=round(write_s, 3), served_after_s=round(served_s, 3),
           mb_per_s=round(FLOOD_BYTES / write_s / 1e6, 1))
    rss, peak = growth_kib(before, after)
    assert rss < SERIAL_GROWTH_KIB and peak < SERIAL_GROWTH_KIB
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0


# A random host frame: (kind, message id, data, routing, msg_seq, extra)
binary_frames = st.one_of(
    st.tuples(st.just("data"), st.sampled_from(sorted(REQUEST_DATA_BYTES) + [52, 53, 50, 1100, 1101, 1102]),
              st.binary(max_size=4), st.integers(0, 2**32 - 1), st.integers(0, 0xFFFF), st.just(0)),
    st.tuples(st.just("data_exact"), st.sampled_from(sorted(REQUEST_DATA_BYTES) + [52, 1102]),
              st.binary(min_size=120, max_size=120), st.integers(0, 2**32 - 1), st.integers(0, 0xFFFF),
              st.just(0)),
    st.tuples(st.just("data"), st.integers(0, 2**32 - 1), st.binary(max_size=40), st.integers(0, 2**32 - 1),
              st.integers(0, 0xFFFF), st.just(0)),
    st.tuples(st.just("data_size"), st.integers(0, 2**32 - 1), st.sampled_from([1011, 1012, 1013, 1100]),
              st.just(4), st.just(0), st.just(0)),
    st.tuples(st.sampled_from(["host_ack", "host_nak", "bad_type", "ack_payload", "short_payload"]),
              st.just(0), st.binary(min_size=1, max_size=11), st.just(0), st.just(0),
              st.integers(4, 0xFFFF)),
    st.tuples(st.sampled_from(["bad_checksum", "length_mismatch"]), st.sampled_from([115, 1004, 9999]),
              st.binary(max_size=4), st.just(4), st.just(0), st.integers(1, 0xFFFF)),
)


def build_binary(spec, seq: int) -> tuple[bytes, tuple[str, int] | None, int | None]:
    """The frame's bytes, the answer the spec requires (None: ignored), and the
    effect on the output (115/116 served: on/off)."""
    kind, mid, data, routing, msg_seq, extra = spec
    if kind == "data_exact":
        data = data[:REQUEST_DATA_BYTES.get(mid, MONITOR_MESSAGE_BYTES.get(mid, 0))]
    if kind == "data_size":
        data = bytes(data)            # zeros, of the size drawn: around the 1024-byte payload limit
    if kind in ("data", "data_exact", "data_size"):
        frame = binary_request(mid, data, seq, routing, msg_seq)
        if 12 + len(data) > MAX_PAYLOAD:
            return frame, None, None                           # longer than any payload
        if mid in REQUEST_DATA_BYTES:
            if len(data) != REQUEST_DATA_BYTES[mid]:
                return frame, None, None                       # malformed request
            if mid == SEND_RAW_EEG:
                return frame, ("nak", seq), None
            effect = {SEND_PROCESSED_VARS: True, STOP_PROCESSED_VARS: False}.get(mid)
            return frame, ("ack", seq), effect
        if mid in MONITOR_MESSAGE_BYTES and len(data) != MONITOR_MESSAGE_BYTES[mid]:
            return frame, None, None                           # malformed monitor message
        return frame, ("nak", seq), None                       # well formed, not a request we serve
    if kind == "host_ack":
        return binary_frame(seq, ACK), None, None              # counted, never answered
    if kind == "host_nak":
        return binary_frame(seq, NAK), None, None
    if kind == "bad_type":
        return binary_frame(seq, extra, data), None, None
    if kind == "ack_payload":
        return binary_frame(seq, ACK, data), None, None
    if kind == "short_payload":
        return binary_frame(seq, DATA, data), None, None       # shorter than the payload header
    if kind == "bad_checksum":
        return binary_frame(seq, DATA, struct.pack("<IIHH", routing, mid, 0, len(data)) + data, extra), None, None
    # length_mismatch: the payload header's data length disagrees with the frame's
    return binary_request(mid, data, seq, routing, declared_bytes=(len(data) + extra) & 0xFFFF), None, None


_markers = itertools.count()


@FUZZ
@given(specs=st.lists(binary_frames, min_size=1, max_size=12))
def test_bis_binary_random_host_frames_are_answered_as_the_spec_says(bis_binary, specs):
    """Random requests (random ids, lengths, routing, sequence numbers) and
    broken frames: each well-formed frame gets its ACK or NAK, in order, with
    its sequence id; malformed ones and the host's own ACK/NAKs get nothing;
    REVISION_INFO follows each served SEND_REVISION_INFO; and the output is on
    or off as the last served SEND/STOP_PROCESSED_VARS left it."""
    daemon, host, decoder = bis_binary
    n = next(_markers)
    begin, end = 0x8000 + 2 * (n % 0x3FFF), 0x8001 + 2 * (n % 0x3FFF)   # unknown id: NAK
    frames, expected, output, revisions = [], [], None, 0
    for seq, spec in enumerate(specs):
        frame, answer, effect = build_binary(spec, seq)
        frames.append(frame)
        if answer is not None:
            expected.append(answer)
            revisions += answer[0] == "ack" and spec[1] == SEND_REVISION_INFO
        if effect is not None:
            output = effect
    host.write(BINARY_FILL + binary_request(0x7FFF0000, seq=begin))
    items = collect(host, decoder, lambda it: ("nak", begin) in acks(it), 5.0, "the start marker")
    host.write(b"".join(frames) + binary_request(0x7FFF0000, seq=end) + BINARY_FILL)
    items = collect(host, decoder, lambda it: ("nak", end) in acks(it), 5.0, "the end marker")
    assert acks(items)[:-1] == expected
    got_revisions = [i for i in items if isinstance(i, bb.DataPacket) and isinstance(i.message, bb.RevisionInfo)]
    assert len(got_revisions) == revisions
    assert all(r.message.serial_number == got_revisions[0].message.serial_number for r in got_revisions)
    if output is not None:
        period_s = 1 / BIS_SPEED
        if output:
            collect(host, decoder, lambda it: len(processed_vars(it)) >= 2, 2.0, "PROCESSED_VARS (output on)")
        else:
            late = []
            deadline = time.monotonic() + 4 * period_s
            while time.monotonic() < deadline:
                late.extend(decoder.feed(host.take(0.01)))
            assert processed_vars(late) == [], "PROCESSED_VARS after STOP_PROCESSED_VARS"
    assert daemon.running()


# =============================================================================
# BIS monitor, ASCII mode
# =============================================================================
@pytest.fixture(scope="module")
def bis_ascii(tmp_path_factory):
    daemon = start_daemon(tmp_path_factory.mktemp("bis-ascii"), "bis-monitor", "--mode", "ascii",
                          "--ascii-period", "1", "--clock", "realtime", "--speed", str(BIS_SPEED))
    host = SerialHost(daemon.endpoints["bis"], 9600)
    decoder = ba.BisAsciiDecoder()
    yield daemon, host, decoder
    host.close()
    assert daemon.stop() == 0
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0


def records(items) -> list[str]:
    """The non-data records, by name, in order."""
    names = {ba.VersionLine: "VERSION", ba.HeaderLine: "S_HDR3", ba.FieldNamesLine: "TIME"}
    return [names.get(type(i), type(i).__name__) for i in items if not isinstance(i, ba.DataLine)]


def data_lines(items) -> list[ba.DataLine]:
    return [i for i in items if isinstance(i, ba.DataLine)]


def drain_until_quiet(host, decoder, quiet_s: float = 0.2, timeout_s: float = 30.0) -> list:
    """Everything the device sends until it has been silent for quiet_s."""
    items: list = []
    deadline = time.monotonic() + timeout_s
    last = time.monotonic()
    while time.monotonic() - last < quiet_s:
        assert time.monotonic() < deadline, "the device never fell silent"
        data = host.take(0.02)
        if data:
            items.extend(decoder.feed(data))
            last = time.monotonic()
    return items


def test_bis_ascii_serves_after_a_1_mib_random_flood(bis_ascii):
    """1 MiB of random bytes (about 4 000 of each command byte among them, so
    thousands of VERSION and header records to send back), then `D`: the
    header records, then a data line every simulated second with the
    patient's BIS; all the monitor sent decodes without a rejected record.

    Memory bound: VmRSS growth and VmHWM peak < 1 MiB; the ASCII face keeps no
    input at all (one byte, one command) and its port at most 4 KiB of output
    for a slow reader, so nothing scales with the flood; keeping it would cost
    at least its 1 MiB.
    """
    daemon, host, decoder = bis_ascii
    host.write(flood_bytes(12, WARM_UP_BYTES) + b"C")
    drain_until_quiet(host, decoder)
    before = measure_from(daemon)
    t0 = time.monotonic()
    host.write(flood_bytes(2))
    write_s = time.monotonic() - t0
    host.write(b"C")                   # output off: the monitor falls silent once it has handled it all
    drain_until_quiet(host, decoder)
    handled_s = time.monotonic() - t0
    host.write(b"D")
    items = collect(host, decoder, lambda it: len(data_lines(it)) >= 3, 5.0, "headers and data lines")
    assert records(items) == ["S_HDR3", "TIME"]
    lines = data_lines(items)
    seconds = [(b.time - a.time).total_seconds() for a, b in zip(lines, lines[1:])]
    assert seconds and all(s == 1 for s in seconds), seconds
    for line in lines:
        assert line.ch1.bis == line.ch2.bis == line.ch12.bis and 80 < line.ch12.bis <= 100
    after = daemon.memory_kib()
    report("BIS ASCII flood", before, after, write_s=round(write_s, 3), handled_s=round(handled_s, 3),
           bytes_back=host.bytes_received)
    rss, peak = growth_kib(before, after)
    assert rss < SERIAL_GROWTH_KIB and peak < SERIAL_GROWTH_KIB
    assert decoder.stats.rejected == 0


ASCII_COMMANDS = b"CVDUEeNnZzXx"


@FUZZ
@given(data=st.lists(st.one_of(st.sampled_from(list(ASCII_COMMANDS)), st.integers(0, 255)),
                     min_size=1, max_size=24).map(bytes))
def test_bis_ascii_random_command_bytes_are_answered_as_the_spec_says(bis_ascii, data):
    """Random bytes, command bytes among them: `V` answers a VERSION record,
    `D` the S_HDR3 and TIME header records, in order; every other byte gets
    nothing; the output is on or off as the last of `C`, `D`, `U` left it."""
    daemon, host, decoder = bis_ascii
    decoder.feed(host.take(0))
    expected = []
    output = None
    for byte in data:
        if byte == ord("V"):
            expected.append("VERSION")
        elif byte == ord("D"):
            expected += ["S_HDR3", "TIME"]
        if byte in b"CDU":
            output = byte != ord("C")
    expected.append("VERSION")          # the closing `V`: everything before it was handled
    host.write(data + b"V")
    items = collect(host, decoder, lambda it: len(records(it)) >= len(expected), 5.0, f"records {expected}")
    assert records(items) == expected
    after_marker = []
    if output:
        collect(host, decoder, lambda it: len(data_lines(it)) >= 2, 2.0, "data lines (output on)")
    elif output is False:
        deadline = time.monotonic() + 4 / BIS_SPEED
        while time.monotonic() < deadline:
            after_marker.extend(decoder.feed(host.take(0.01)))
        assert data_lines(after_marker) == [], "data lines after C"
    assert daemon.running()


# =============================================================================
# The never-reading host
# =============================================================================
def test_a_reader_that_never_reads_costs_the_bis_monitor_nothing(tmp_path):
    """A host opens the BIS port, asks for PROCESSED_VARS and never reads.

    By design (emulators/pty_port.py) the monitor then keeps at most the pty's
    kernel buffer (12 to 20 KiB) plus 4 KiB of its own and drops the rest, so
    after 3.5 s at 200 simulated seconds a second (about 100 KB of frames) the
    host finds at most 32 KiB waiting, frames were lost (a gap in the second
    count), none of it is broken, and the daemon's VmRSS did not grow by 1 MiB
    while it refused the rest.
    """
    daemon = start_daemon(tmp_path, "bis-monitor", "--mode", "binary", "--clock", "realtime",
                          "--speed", str(STALL_SPEED))
    try:
        waiting, fresh, early, late = stall(daemon)
    finally:
        status = daemon.stop()
    assert status == 0
    decoder = bb.BisBinaryDecoder()
    packets = processed_vars(decoder.feed(waiting + fresh))
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0
    seqs = [p.msg_seq for p in packets]
    gaps = [b - a - 1 for a, b in zip(seqs, seqs[1:]) if b - a != 1]
    report("never-reading host", early, late, waiting_bytes=len(waiting), frames_lost=sum(gaps))
    assert 0 < len(waiting) <= 32 * 1024
    assert gaps and sum(gaps) * PROCESSED_VARS_FRAME_BYTES > len(waiting)   # dropped more than it kept
    rss, peak = growth_kib(early, late)
    assert rss < SERIAL_GROWTH_KIB and peak < SERIAL_GROWTH_KIB


def stall(daemon) -> tuple[bytes, bytes, dict, dict]:
    """Ask for frames, read nothing for a while: (what waited, what came next, memory before, after)."""
    fd = os.open(daemon.endpoints["bis"], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.write(fd, binary_request(SEND_PROCESSED_VARS, b"\x00", seq=7))
        time.sleep(1.0)                    # 28 KB of frames by now: the buffers are full
        early = measure_from(daemon)
        time.sleep(2.5)
        late = daemon.memory_kib()
        waiting = b""
        while True:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            waiting += chunk
        fresh = b""
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            try:
                fresh += os.read(fd, 65536)
            except BlockingIOError:
                time.sleep(0.01)
    finally:
        os.close(fd)
    return waiting, fresh, early, late


# =============================================================================
# The pump: Asena serial face and CANopen face, one daemon
# =============================================================================
@pytest.fixture(scope="module")
def pump(tmp_path_factory):
    daemon = start_daemon(tmp_path_factory.mktemp("pump"), "pump", "--face", "both",
                          "--clock", "realtime", "--speed", str(PUMP_SPEED))
    yield daemon
    assert daemon.stop() == 0


@pytest.fixture(scope="module")
def asena_host(pump):
    host = SerialHost(pump.endpoints["pump_serial"], 38400)
    decoder = asena.AsenaDecoder()
    yield host, decoder
    host.close()
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0


def crc_ccitt_false(data: bytes) -> int:
    """spec/asena.md: poly 0x1021, init 0xFFFF, no reflection, no final XOR."""
    reg = 0xFFFF
    for byte in data:
        reg ^= byte << 8
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1021) & 0xFFFF if reg & 0x8000 else (reg << 1) & 0xFFFF
    return reg


def asena_frame(text: bytes, crc: str | None = None) -> bytes:
    return b"!" + text + b"|" + (crc or f"{crc_ccitt_false(text):04X}").encode() + b"\r"


def asena_query(host, decoder, text: bytes) -> asena.AsenaFrame:
    """Send a query; its reply (after any replies still due to earlier input)."""
    name = text.split(b"^")[0].decode()
    host.write(asena_frame(text))
    return collect(host, decoder, lambda it: bool(it) and it[-1].command == name, 5.0, f"the {name} reply")[-1]


def test_asena_serves_after_a_1_mib_random_flood(pump, asena_host):
    """1 MiB of random bytes: the pump answers refused frames in it (BAD_FRAME,
    BAD_CRC) and nothing else, as many as its line carries; once it is silent,
    INST_SERIALNO gets its reply with a correct CRC. Every reply during the
    flood decodes.

    Memory bound: VmRSS growth and VmHWM peak < 1 MiB: the decoder holds at
    most one 256-byte frame, the port at most 4 KiB of replies for a slow
    reader; nothing scales with the input.
    """
    host, decoder = asena_host
    host.write(flood_bytes(13, WARM_UP_BYTES))
    serial_no = asena_query(host, decoder, b"INST_SERIALNO")
    before = measure_from(pump)
    t0 = time.monotonic()
    host.write(flood_bytes(3))
    write_s = time.monotonic() - t0
    # The pump answers what it can of the flood at its line rate (38400 baud); what would
    # not fit its 4 KiB transmit backlog is lost, as on a real line, which could not have
    # carried the flood in that time either. Once it has fallen silent it serves again.
    refusals = drain_until_quiet(host, decoder, quiet_s=1.0, timeout_s=120.0)
    host.write(asena_frame(b"INST_SERIALNO"))
    replies = refusals + collect(host, decoder, lambda it: bool(it) and it[-1].command == "INST_SERIALNO",
                                 10.0, "the INST_SERIALNO reply")
    served_s = time.monotonic() - t0
    after = pump.memory_kib()
    assert replies[-1].fields == serial_no.fields and len(serial_no.fields) == 2 and serial_no.fields[1]
    host.write(asena_frame(b"INST_SERIALNO"))     # once more, its bytes read raw: the CRC checked by hand
    raw = b""
    deadline = time.monotonic() + 5.0
    while not raw.endswith(b"\r"):
        assert time.monotonic() < deadline, f"no INST_SERIALNO reply: {raw!r}"
        raw += host.take()
    text, _, crc = raw[1:-1].rpartition(b"|")
    assert raw.startswith(b"!INST_SERIALNO^") and crc == f"{crc_ccitt_false(text):04X}".encode(), raw
    refusals = replies[:-1]
    assert refusals and all(r.fields[:2] == ("ERROR", "?") and r.fields[2] in ("BAD_FRAME", "BAD_CRC")
                            for r in refusals)
    report("Asena flood", before, after, write_s=round(write_s, 3), served_after_s=round(served_s, 3),
           error_replies=len(refusals))
    rss, peak = growth_kib(before, after)
    assert rss < SERIAL_GROWTH_KIB and peak < SERIAL_GROWTH_KIB


# --- random Asena frames and what spec/asena.md requires for each -----------------
E = asena.ErrorCode
NUMBER = re.compile(r"-?[0-9]{1,9}(\.[0-9]{0,9})?")      # spec: "Numbers on the wire"
KEY = "<KEY>"                                              # replaced by the pump's key
PRINTABLE = "".join(chr(c) for c in range(0x20, 0x7F) if chr(c) not in "!^|")
# command name -> (reply class, needs remote control); none of these takes arguments
NO_ARGUMENTS = {
    "INST_SERIALNO": (asena.SerialNoReply, False), "COMMS_PROTOCOL": (asena.CommsProtocolReply, False),
    "COMMS_RESPONSE_MAX": (asena.CommsResponseMaxReply, False), "INF": (asena.StatusReply, False),
    "INF_START": (asena.InfStartReply, True), "INF_STOP": (asena.InfStopReply, True),
    "INF_VI": (asena.VolumeInfusedReply, False), "INF_VI_CLEAR": (asena.VolumeInfusedClearReply, True),
    "SYRINGE_STATUS": (asena.SyringeStatusReply, False),
    "INF_RATE_MAX_SYRINGE": (asena.RateMaxSyringeReply, False), "ALARM": (asena.AlarmReply, False),
    "INF_CONC": (asena.ConcentrationReply, False), "ALARM_ACK": (asena.AlarmAckReply, True),
}
NAMES = sorted(NO_ARGUMENTS) + ["INF_RATE", "REMOTE_CTRL", "REMOTE_CFG"]


@dataclass
class Expect:
    echo: str                           # the command field of the reply (the name, or ?)
    allowed: frozenset                  # reply classes and/or ErrorCode values
    check: object = None                # more to check on a non-error reply


@dataclass
class PumpState:
    serial: str
    key: str
    rate_max_ml_h: Decimal
    remote: bool = False


def expect_for(fields: list[str], state: PumpState) -> Expect:
    name, args = fields[0], tuple(fields[1:])

    def error(*codes):
        return Expect(name, frozenset(codes))

    if name in NO_ARGUMENTS:
        reply, remote_only = NO_ARGUMENTS[name]
        if args:
            return error(E.BAD_ARGUMENT)
        if remote_only and not state.remote:
            return error(E.NOT_REMOTE)
        if name == "INF_START":    # refused while a stopping alarm is latched (e.g. the syringe ran empty)
            return Expect(name, frozenset({reply, E.ALARM_ACTIVE, E.NO_SYRINGE}))
        checks = {
            "INST_SERIALNO": lambda r: r.serial == state.serial,
            "INF": lambda r: r.serial == state.serial,
            "INF_RATE_MAX_SYRINGE": lambda r: Decimal(str(r.rate_max_ml_h)) == state.rate_max_ml_h,
            "INF_CONC": lambda r: r.concentration_mg_ml == 10.0,
        }
        return Expect(name, frozenset({reply}), checks.get(name))
    if name == "INF_RATE":
        if not args:
            return Expect(name, frozenset({asena.RateReply}))
        if len(args) != 2 or args[1] != "ml/h" or not NUMBER.fullmatch(args[0]):
            return error(E.BAD_ARGUMENT)
        rate = Decimal(args[0]).quantize(Decimal("0.01"), rounding=ROUND_HALF_UP)
        if not Decimal("0.1") <= rate <= state.rate_max_ml_h:
            return error(E.OUT_OF_RANGE)
        if not state.remote:
            return error(E.NOT_REMOTE)
        return Expect(name, frozenset({asena.RateReply, E.ALARM_ACTIVE}),
                      lambda r: Decimal(str(r.rate_ml_h)) == rate)
    if name in ("REMOTE_CTRL", "REMOTE_CFG"):
        reply = asena.RemoteCtrlReply if name == "REMOTE_CTRL" else asena.RemoteCfgReply
        if args == ("DISABLED",):
            if name == "REMOTE_CTRL":
                state.remote = False
            return Expect(name, frozenset({reply}), lambda r: not r.enabled)
        if len(args) == 2 and args[0] == "ENABLED" and args[1]:
            if args[1] != state.key:
                return error(E.BAD_KEY)
            if name == "REMOTE_CTRL":
                state.remote = True
            return Expect(name, frozenset({reply}), lambda r: r.enabled)
        return error(E.BAD_ARGUMENT)
    return Expect(name if len(name) <= 32 else "?", frozenset({E.UNKNOWN_COMMAND}))


field_text = st.text(alphabet=PRINTABLE, max_size=10)
number_text = st.one_of(
    st.builds(lambda x, places: f"{x:.{places}f}", st.floats(-5, 1300, allow_nan=False), st.integers(0, 4)),
    st.sampled_from(["0", "0.09", "0.094", "0.095", "0.1", "1200", "1200.004", "1200.005", "1200.01",
                     "-1", "1e3", "nan", "inf", " 5", "+5", "5,0", "", "12.", ".5", "0000000001",
                     "1234567890", "-0"]))
argument = st.one_of(st.sampled_from(["ENABLED", "DISABLED", "ml/h", "ml", "mg/ml", "", "****", KEY]),
                     number_text, field_text)
asena_fields = st.one_of(
    st.sampled_from(NAMES).map(lambda name: [name]),                 # every command, bare
    st.tuples(st.just("INF_RATE"), number_text, st.sampled_from(["ml/h", "ml/h", "ML/H", "ml"])).map(list),
    st.tuples(st.sampled_from(["REMOTE_CTRL", "REMOTE_CFG"]), st.just("ENABLED"),
              st.sampled_from([KEY, KEY, "0000", "3cc1", ""])).map(list),
    st.tuples(st.sampled_from(["REMOTE_CTRL", "REMOTE_CFG"]), st.just("DISABLED")).map(list),
    st.builds(lambda n, a: [n, *a], st.sampled_from(NAMES), st.lists(argument, min_size=1, max_size=3)),
    st.builds(lambda n, a: [n, *a], st.one_of(field_text.filter(bool), st.sampled_from(["inf", "Inf_Rate"]),
                                              st.text(alphabet="ABC_", min_size=33, max_size=40)),
              st.lists(argument, max_size=2)),
)
KINDS = ["valid"] * 8 + ["bad_crc", "lower_crc", "control_char", "too_long", "truncated", "escaped",
                         "noise", "empty_name"]
asena_items = st.tuples(st.sampled_from(KINDS), asena_fields, st.integers(1, 0xFFFF),
                        st.sampled_from([*range(0x00, 0x0D), *range(0x0E, 0x1B), *range(0x1C, 0x20), 0x7F,
                                         0x80, 0xC3, 0xFF]),
                        st.sampled_from([249, 250, 251, 300]), st.binary(max_size=20))


def build_asena(item, state: PumpState) -> tuple[bytes, Expect | None]:
    """A frame's bytes and the one reply the spec requires (None: no reply)."""
    kind, fields, delta, bad_byte, long_size, noise = item
    fields = [state.key if f == KEY else f for f in fields]
    text = "^".join(fields).encode()
    crc = f"{crc_ccitt_false(text):04X}"
    bad_frame = Expect("?", frozenset({E.BAD_FRAME}))
    if kind == "valid":
        if len(text) + 5 > 254:          # '!' + text + '|' + 4 digits + CR > 256 bytes
            return asena_frame(text), bad_frame
        return asena_frame(text), expect_for(fields, state)
    if kind == "bad_crc":
        return asena_frame(text, f"{int(crc, 16) ^ delta:04X}"), Expect("?", frozenset({E.BAD_CRC}))
    if kind == "lower_crc":
        if crc.lower() == crc:           # no hex letter: still a good frame
            return asena_frame(text), expect_for(fields, state)
        return asena_frame(text, crc.lower()), bad_frame
    if kind == "control_char":
        at = delta % (len(text) + 1)
        text = text[:at] + bytes([bad_byte]) + text[at:]
        return asena_frame(text), bad_frame
    if kind == "too_long":
        text = b"INF^" + b"A" * (long_size - 4)  # 249 fits exactly (256 bytes): an INF with an argument
        if len(text) + 5 > 254:
            return asena_frame(text), bad_frame
        return asena_frame(text), Expect("INF", frozenset({E.BAD_ARGUMENT}))
    if kind == "truncated":             # cut off by the next '!': no reply to it, the next one is answered
        return b"!" + text + asena_frame(b"INST_SERIALNO"), expect_for(["INST_SERIALNO"], state)
    if kind == "escaped":
        return b"!" + text + b"\x1b", None
    if kind == "noise":                 # between frames: skipped
        return noise.replace(b"!", b""), None
    return asena_frame(b"^" + text), bad_frame   # empty command name


def check_reply(frame: asena.AsenaFrame, expect: Expect, fields_sent) -> None:
    reply = asena.parse_reply(frame)
    assert not isinstance(reply, asena.UnparsedReply), (fields_sent, reply)
    if isinstance(reply, asena.ErrorReply):
        assert (reply.command, reply.code) in {(expect.echo, c) for c in expect.allowed
                                               if isinstance(c, asena.ErrorCode)}, (fields_sent, reply)
    else:
        assert type(reply) in expect.allowed and reply.NAME == expect.echo, (fields_sent, reply)
        assert expect.check is None or expect.check(reply), (fields_sent, reply)


@pytest.fixture(scope="module")
def pump_state(pump, asena_host):
    host, decoder = asena_host
    serial = asena_query(host, decoder, b"INST_SERIALNO").fields[1]
    rate_max = asena_query(host, decoder, b"INF_RATE_MAX_SYRINGE").fields[1]
    return serial, asena.crc_text(serial), Decimal(rate_max)


def _item(kind, fields, delta=1, bad_byte=0x07, long_size=300, noise=b"\r\x1bx"):
    return kind, fields, delta, bad_byte, long_size, noise


@settings(parent=FUZZ, max_examples=100)
@given(items=st.lists(asena_items, min_size=1, max_size=10), remote=st.booleans())
@example(items=[_item("too_long", [], long_size=249), _item("too_long", [], long_size=250),   # 256 / 257 bytes
                _item("valid", ["INF_START"]), _item("valid", ["INF_RATE", "3.456", "ml/h"]),
                _item("valid", ["REMOTE_CTRL", "ENABLED", "0000"]),
                _item("valid", ["REMOTE_CTRL", "ENABLED", KEY]),
                _item("valid", ["INF_RATE", "0.095", "ml/h"]), _item("valid", ["INF_RATE", "1200.005", "ml/h"]),
                _item("valid", ["INF_RATE", "-1", "ml/h"]), _item("valid", ["INF_RATE", "1e3", "ml/h"]),
                _item("truncated", ["INF"]), _item("escaped", ["INF_STOP"]), _item("noise", []),
                _item("empty_name", ["X"]), _item("lower_crc", ["INF_START"]), _item("control_char", ["INF"]),
                _item("bad_crc", ["INF"]), _item("valid", ["A" * 33]), _item("valid", ["INF_STOP"]),
                _item("valid", ["REMOTE_CTRL", "DISABLED"]), _item("valid", ["INF_STOP"])], remote=False)
def test_asena_random_commands_are_answered_as_the_spec_says(pump, asena_host, pump_state, items, remote):
    """Random commands with random arguments (rates, keys, units, names), bad
    CRCs, lower-case CRCs, control characters, over-long, truncated and
    ESC-abandoned frames, noise: exactly the replies spec/asena.md requires,
    in order, each echoing its command (or `?`), each with a good CRC."""
    host, decoder = asena_host
    serial, key, rate_max = pump_state
    state = PumpState(serial, key, rate_max)
    n = next(_markers)
    begin, end = f"BEGIN_{n}", f"END_{n}"          # unknown commands: UNKNOWN_COMMAND echoes them
    start = ["REMOTE_CTRL", "ENABLED", key] if remote else ["REMOTE_CTRL", "DISABLED"]
    wire = [asena_frame(begin.encode()), asena_frame("^".join(start).encode())]
    expected = [Expect(begin, frozenset({E.UNKNOWN_COMMAND})), expect_for(start, state)]
    sent = [begin, start]
    for item in items:
        data, expect = build_asena(item, state)
        wire.append(data)
        if expect is not None:
            expected.append(expect)
            sent.append(item[:2])
    wire.append(asena_frame(end.encode()))
    expected.append(Expect(end, frozenset({E.UNKNOWN_COMMAND})))
    sent.append(end)
    host.write(b"".join(wire))
    replies = collect(host, decoder, lambda it: bool(it) and it[-1].fields[1:2] == (end,), 5.0,
                      f"the replies up to {end}")
    begin_at = max(i for i, r in enumerate(replies) if r.fields[1:2] == (begin,))
    replies = replies[begin_at:]
    assert len(replies) == len(expected), ([r.fields for r in replies], sent)
    for reply, expect, what in zip(replies, expected, sent):
        check_reply(reply, expect, what)
    assert decoder.stats.rejected == 0          # every reply's CRC checks out
    assert pump.running()


# --- CAN -----------------------------------------------------------------------------------
def can_ids(node: int) -> dict[str, int]:
    return {"nmt": pp.NMT_COB_ID, "sync": pp.SYNC_COB_ID, "time": pp.TIME_COB_ID,
            "rpdo": pp.RPDO1_COB_BASE + node, "sdo_rx": pp.SDO_RX_COB_BASE + node,
            "sdo_tx": pp.SDO_TX_COB_BASE + node, "heartbeat": pp.HEARTBEAT_COB_BASE + node,
            "watched_heartbeat": pp.HEARTBEAT_COB_BASE + pp.CONTROLLER_NODE_ID,
            "emcy": pp.EMCY_COB_BASE + node,
            **{f"tpdo{i}": base + node for i, base in enumerate(pp.TPDO_COB_BASES)}}


def random_frames(seed: int, n: int, node: int) -> bytes:
    """n socketcand send/sendrtr commands: 60 % on the pump's own ids (NMT, SDO,
    RPDO, heartbeats, SYNC, TIME, its TPDO/EMCY ids spoofed), 30 % any 11-bit id,
    10 % 29-bit ids; DLC 0..8, random data; 5 % remote frames.

    SDO writes of the producer heartbeat time (0x1017) are left out: the test
    checks afterwards that the heartbeat continues at its configured period."""
    rng = random.Random(seed)
    pump_ids = list(can_ids(node).values())
    sdo_rx = pp.SDO_RX_COB_BASE + node
    lines = []
    while len(lines) < n:
        r = rng.random()
        extended = r >= 0.9
        can_id = rng.choice(pump_ids) if r < 0.6 else rng.randrange(1 << 29 if extended else 1 << 11)
        dlc = rng.randrange(9)
        ident = b"%08X" % can_id if extended else b"%03X" % can_id
        if rng.random() < 0.05:
            lines.append(b"< sendrtr %s %d >" % (ident, dlc))
            continue
        data = rng.randbytes(dlc)
        if can_id == sdo_rx and not extended and data[1:3] == b"\x17\x10":
            continue
        lines.append(send_line(can_id, data, extended))
    return b"".join(lines)


class NoAnswer(Exception):
    pass


def sdo_response(watch: HubClient, cob_id: int, since: int, accept, wait_s: float) -> bytes:
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        for _, _, data in watch.watched(cob_id, since):
            if len(data) == 8 and accept(data):
                return data
        time.sleep(0.005)
    raise NoAnswer


def sdo_upload_once(sender: HubClient, watch: HubClient, node: int, index: int, sub: int,
                    wait_s: float = 0.5) -> bytes:
    """One SDO upload (expedited or segmented) by hand (CiA 301).

    Aborts are not taken as the answer: canopen's server aborts with the index
    of the last transfer it started, so right after a flood an abort for a
    flood frame can carry this request's index. A real abort of this request
    shows as no answer, and `sdo_upload` fails after its retries."""
    rx, tx = pp.SDO_RX_COB_BASE + node, pp.SDO_TX_COB_BASE + node
    mux = struct.pack("<HB", index, sub)
    mark = watch.mark()
    sender.send(rx, b"\x40" + mux + bytes(4))
    first = sdo_response(watch, tx, mark, lambda d: d[1:4] == mux and d[0] & 0xE0 == 0x40, wait_s)
    if first[0] & 0x02:                                  # expedited
        size = 4 - ((first[0] >> 2) & 3) if first[0] & 0x01 else 4
        return first[4:4 + size]
    size = struct.unpack_from("<I", first, 4)[0]
    data, toggle = b"", 0
    while True:
        mark = watch.mark()
        sender.send(rx, bytes([0x60 | toggle]) + bytes(7))
        seg = sdo_response(watch, tx, mark, lambda d: d[0] & 0xF0 == toggle, wait_s)
        data += seg[1:8 - ((seg[0] >> 1) & 7)]
        if seg[0] & 0x01:
            assert len(data) == size
            return data
        toggle ^= 0x10


def sdo_upload(sender, watch, node, index, sub, timeout_s: float = 20.0, before_each=None) -> tuple[bytes, int]:
    """An upload retried every 0.5 s: after a flood the hub may have dropped a
    request (a client too slow to read loses its frames), as on a real bus a
    master retries after its SDO timeout. Returns the value and the attempts."""
    deadline = time.monotonic() + timeout_s
    for attempt in itertools.count(1):
        if before_each is not None:
            before_each()
        try:
            return sdo_upload_once(sender, watch, node, index, sub), attempt
        except NoAnswer:
            if time.monotonic() > deadline:
                raise AssertionError(f"no answer to an SDO read of 0x{index:04X}:{sub} "
                                     f"after {attempt} attempts in {timeout_s} s") from None


@pytest.fixture(scope="module")
def eds():
    return canopen.import_od(str(pp.EDS_PATH), pp.DEFAULT_NODE_ID)


def check_pump_serves(pump, watch, sender, eds, speed: float = PUMP_SPEED) -> tuple[int, float]:
    """After a flood: NMT pre-operational (the flood may have stopped the node,
    which then answers no SDO), the SDO reads answered with the EDS values
    (a segmented upload of 0x1008 exercises the SDO state machine), and the
    heartbeat continues in pre-operational every 0x1017 ms of bus time.
    Returns the attempts the first read took and the time it took."""
    node = pump.endpoints["pump_node_id"]
    t0 = time.monotonic()
    name, attempts = sdo_upload(sender, watch, node, 0x1008, 0,
                                before_each=lambda: sender.send(pp.NMT_COB_ID, bytes([0x80, node])))
    drained_s = time.monotonic() - t0
    assert name.decode() == eds[0x1008].default
    period, _ = sdo_upload(sender, watch, node, 0x1017, 0, timeout_s=5.0)
    assert struct.unpack("<H", period)[0] == eds[0x1017].default == 1000
    mark = watch.mark()
    hb = pp.HEARTBEAT_COB_BASE + node
    deadline = time.monotonic() + 6.0 / speed
    while len(watch.watched(hb, mark)) < 4 and time.monotonic() < deadline:
        time.sleep(0.02)
    beats = watch.watched(hb, mark)
    assert len(beats) >= 4, f"heartbeats after the flood: {beats}"
    assert all(data == bytes([pp.NMT_PRE_OPERATIONAL]) for _, _, data in beats)
    stamps = [stamp for _, stamp, _ in beats]                 # the hub stamps frames with bus time
    assert [round(b - a, 6) for a, b in zip(stamps, stamps[1:])] == [1.0] * (len(stamps) - 1)
    return attempts, drained_s


@pytest.fixture
def can_clients(pump):
    node = pump.endpoints["pump_node_id"]
    ids = can_ids(node)
    watch = HubClient(pump.endpoints["can"], raw=True, watch_ids={ids["sdo_tx"], ids["heartbeat"]})
    sender = HubClient(pump.endpoints["can"])
    time.sleep(0.15)                  # the hub holds a new raw client's frames for 0.1 s
    yield watch, sender
    sender.close()
    watch.close()


def flood_can(sender: HubClient, blob: bytes) -> float:
    """Send the frames at full speed; seconds until the hub had parsed (and
    forwarded or dropped) them all: its echo comes after them."""
    t0 = time.monotonic()
    sender.send_lines(blob)
    sender.echo()
    return time.monotonic() - t0


def test_can_pump_serves_after_100000_random_frames(pump, can_clients, eds):
    """100 000 random frames (ids incl. the pump's NMT, SDO, RPDO and heartbeat
    ids; random DLC and data; remote and 29-bit frames) sent at full speed
    through the hub: the hub takes them all, the pump handles what it can (the
    hub drops, and counts, what the pump's connection cannot take), then
    answers SDO reads with the EDS values and keeps its heartbeat. Twice.

    Memory bound: the second flood adds < 8 MiB to VmRSS and to the VmHWM
    peak. The first one brings the process's allocator to its working size:
    measured +9 to +15 MB on a fresh daemon, and a plateau near +16 MB after
    twelve floods (1.2 M frames); tracemalloc shows the live Python objects
    grow by about 0.1 MB, so that is freed memory malloc keeps for reuse.
    Bounded by design: the hub's queue per client (10 000 lines of 64 bytes,
    two receiving clients here), python-can's parse buffer (one 1 KiB read),
    the SDO server's transfer (1 KiB, emulators/pump_can.py). 8 MiB for 100 000
    frames is what a leak of 80 bytes a frame would cost; keeping the frames
    as hub lines (about 100 bytes each) or as can.Message objects (some 300)
    would exceed it. The first flood only has to stay below a runaway guard of
    32 MiB.
    """
    watch, sender = can_clients
    node = pump.endpoints["pump_node_id"]
    check_pump_serves(pump, watch, sender, eds)
    warm_up = measure_from(pump)
    flood_can(sender, random_frames(6, CAN_FLOOD_FRAMES, node))
    check_pump_serves(pump, watch, sender, eds)
    before = measure_from(pump)
    hub_s = flood_can(sender, random_frames(7, CAN_FLOOD_FRAMES, node))
    attempts, drained_s = check_pump_serves(pump, watch, sender, eds)
    after = pump.memory_kib()
    report("CAN flood", before, after, first_flood_growth=before["VmRSS"] - warm_up["VmRSS"],
           hub_s=round(hub_s, 3), hub_frames_per_s=round(CAN_FLOOD_FRAMES / hub_s),
           pump_served_after_s=round(drained_s, 3), sdo_attempts=attempts, watch_frames_seen=watch.frames_seen)
    rss, peak = growth_kib(before, after)
    assert rss < CAN_GROWTH_KIB and peak < CAN_GROWTH_KIB
    assert before["VmRSS"] - warm_up["VmRSS"] < 4 * CAN_GROWTH_KIB


def segments(rx: int, n: int) -> bytes:
    """n SDO download segments (7 bytes each, never the last), toggle 0, 1, 0, ..."""
    return b"".join(send_line(rx, bytes([0x10 * (i % 2)]) + b"\x55" * 7) for i in range(n))


def sdo_answers(watch: HubClient, tx: int, since: int, n: int, timeout_s: float = 10.0) -> list[bytes]:
    deadline = time.monotonic() + timeout_s
    while len(watch.watched(tx, since)) < n and time.monotonic() < deadline:
        time.sleep(0.02)
    answers = [data for _, _, data in watch.watched(tx, since)]
    assert len(answers) == n, f"{len(answers)} SDO answers to {n} segments"
    return answers


def abort_code(answer: bytes) -> int | None:
    return struct.unpack_from("<I", answer, 4)[0] if answer[0] == 0x80 else None


def test_can_endless_sdo_download_is_aborted(pump, can_clients, eds):
    """A segmented SDO download that never ends: canopen's server appended every
    segment to its buffer without limit (memory grew 7 bytes a frame for as long
    as the host kept sending). The pump now acknowledges segments up to 1 KiB,
    then aborts (0x06070012, length too high) and answers every further segment
    with 0x05040001 (no transfer in progress): 20 400 segments in all, in
    batches the pump's connection can take, every one answered. Memory within
    the CAN bound (8 MiB)."""
    watch, sender = can_clients
    node = pump.endpoints["pump_node_id"]
    rx, tx = pp.SDO_RX_COB_BASE + node, pp.SDO_TX_COB_BASE + node
    sender.send(pp.NMT_COB_ID, bytes([0x80, node]))
    mark = watch.mark()
    sender.send(rx, b"\x20" + struct.pack("<HB", 0x1017, 0) + bytes(4))       # initiate, size not given
    sdo_response(watch, tx, mark, lambda d: d[0] == 0x60 and d[1:4] == b"\x17\x10\x00", 5.0)
    before = measure_from(pump)
    mark = watch.mark()
    sender.send_lines(segments(rx, 400))
    answers = sdo_answers(watch, tx, mark, 400)
    acked = next((i for i, a in enumerate(answers) if a[0] == 0x80), None)
    assert acked is not None, "400 segments (2.8 KB) and the download was never aborted"
    assert all(a[0] == 0x20 | 0x10 * (i % 2) for i, a in enumerate(answers[:acked]))   # segment acks
    assert 1024 <= acked * 7 < 1024 + 7                  # the last one acked reached 1 KiB
    codes = [abort_code(a) for a in answers[acked:]]
    assert codes[0] == 0x06070012 and set(codes[1:]) == {0x05040001}
    for _ in range(20):
        mark = watch.mark()
        sender.send_lines(segments(rx, 1000))
        assert {abort_code(a) for a in sdo_answers(watch, tx, mark, 1000)} == {0x05040001}
    check_pump_serves(pump, watch, sender, eds)
    after = pump.memory_kib()
    report("endless SDO download", before, after, segments=20_400)
    rss, peak = growth_kib(before, after)
    assert rss < CAN_GROWTH_KIB and peak < CAN_GROWTH_KIB


def test_can_hub_survives_garbage_on_its_tcp_port(pump, can_clients, eds):
    """1 MiB of random bytes on a raw TCP connection to the hub (reconnecting
    if the hub hangs up), then random socketcand commands whose answers are
    checked: `< echo >` echoes, `< bcmmode >` is ok, every unknown command or
    misplaced `open` gets `< error unknown command >`, `send`/`sendrtr` (valid
    or malformed) get nothing. Afterwards a new client connects and the pump
    answers through the hub. Memory within the CAN bound (8 MiB)."""
    watch, sender = can_clients
    config = pump.endpoints["can"]
    before = measure_from(pump)
    garbage = flood_bytes(5)
    reconnects, sent = 0, 0
    t0 = time.monotonic()
    while sent < len(garbage):
        with socket.create_connection((config["host"], config["port"]), timeout=10) as sock:
            try:
                while sent < len(garbage):
                    sock.sendall(garbage[sent:sent + 65536])
                    sent += 65536
                # End of input: the hub closes once it has read (and refused) it all.
                sock.shutdown(socket.SHUT_WR)
                while sock.recv(65536):
                    pass
            except (BrokenPipeError, ConnectionResetError):
                reconnects += 1
    garbage_s = time.monotonic() - t0
    rng = random.Random(9)
    commands, expected = [], []
    words = [b"echo", b"bcmmode", b"open", b"send", b"sendrtr", b"add", b"subscribe", b"filter", b"hi",
             b"frame", b"ok", b"ECHO", b""]
    for _ in range(2000):
        word = rng.choice(words)
        tokens = [rng.choice([b"%X" % rng.randrange(0x1000), b"%08X" % rng.randrange(1 << 32),
                              b"%d" % rng.randrange(-2, 12), b"%02X" % rng.randrange(256), b"zz", b"can0"])
                  for _ in range(rng.randrange(5))]
        commands.append(b"< " + b" ".join([word, *tokens]) + b" >")
        if word == b"echo" and not tokens:
            expected.append(b"< echo >")
        elif word == b"bcmmode" and not tokens:
            expected.append(b"< ok >")
        elif word in (b"send", b"sendrtr"):
            pass                       # forwarded when valid, dropped silently when malformed
        else:
            expected.append(b"< error unknown command >")
    expected.append(b"< echo >")      # the closing echo: every command before it was answered
    fuzz = HubClient(config)
    fuzz.send_lines(b"".join(commands) + b"< echo >")
    received = b"".join(fuzz.expect(b"< echo >") + b"< echo >" for _ in range(expected.count(b"< echo >")))
    fuzz.close()
    assert re.findall(rb"< [^<>]* >", received) == expected
    check_pump_serves(pump, watch, sender, eds)
    after = pump.memory_kib()
    report("hub garbage", before, after, garbage_s=round(garbage_s, 3), reconnects=reconnects)
    rss, peak = growth_kib(before, after)
    assert rss < CAN_GROWTH_KIB and peak < CAN_GROWTH_KIB


# =============================================================================
# The rig: every device in one process, every port flooded at once
# =============================================================================
RIG_SPEED = 5


def in_thread(target, *args) -> threading.Thread:
    """Run target(*args) in a thread; an exception is kept in thread.error."""
    def run():
        try:
            target(*args)
        except BaseException as error:      # reported by the test
            thread.error = error
    thread = threading.Thread(target=run, daemon=True)
    thread.error = None
    thread.start()
    return thread


def test_the_rig_serves_on_every_port_after_floods_on_all_of_them_at_once(tmp_path, eds):
    """`hil rig` (patient, BIS monitor, both pump faces and the embedded hub in
    one process and one loop): 1 MiB of random bytes on the BIS port and on the
    Asena port and 100 000 random CAN frames, all at the same time; then every
    face answers a valid request correctly.

    Twice: the first round brings the allocator to its working size (see the
    CAN flood test); the second must add < 10 MiB to VmRSS and VmHWM, the sum
    of the per-device bounds (1 + 1 + 8 MiB). The CAN flood may start the
    infusion, so BIS is only required to be a valid index."""
    daemon = start_daemon(tmp_path, "rig", "--clock", "realtime", "--speed", str(RIG_SPEED), "--pump", "both",
                          "--duration", "100000")
    hosts, clients = [], []
    try:
        bis = SerialHost(daemon.endpoints["bis"])
        pump_serial = SerialHost(daemon.endpoints["pump_serial"], 38400)
        hosts += [bis, pump_serial]
        node = daemon.endpoints["pump_node_id"]
        ids = can_ids(node)
        watch = HubClient(daemon.endpoints["can"], raw=True, watch_ids={ids["sdo_tx"], ids["heartbeat"]})
        sender = HubClient(daemon.endpoints["can"])
        clients += [watch, sender]
        bis_decoder, asena_decoder = bb.BisBinaryDecoder(), asena.AsenaDecoder()
        for round_number, seed in enumerate((31, 41)):
            blob = random_frames(seed, CAN_FLOOD_FRAMES, node)
            before = measure_from(daemon)
            t0 = time.monotonic()
            floods = [in_thread(bis.write, flood_bytes(seed + 1)),
                      in_thread(pump_serial.write, flood_bytes(seed + 2)), in_thread(flood_can, sender, blob)]
            for thread in floods:
                thread.join(60.0)
                assert not thread.is_alive(), "a flood did not finish in 60 s"
                assert thread.error is None, thread.error
            floods_s = time.monotonic() - t0
            seq = 0x4321 + round_number
            items = binary_round_trip(bis, bis_decoder, binary_request(SEND_PROCESSED_VARS, b"\x00", seq=seq),
                                      seq, timeout_s=10.0)
            assert acks(items)[-1] == ("ack", seq)
            packets = processed_vars(collect(bis, bis_decoder, lambda new: len(processed_vars(new)) >= 3, 5.0,
                                             "PROCESSED_VARS"))
            check_processed_vars(packets, lowest_bis=0)
            serial_no = asena_query(pump_serial, asena_decoder, b"INST_SERIALNO")
            assert len(serial_no.fields) == 2 and serial_no.fields[1]
            check_pump_serves(daemon, watch, sender, eds, speed=RIG_SPEED)
            after = daemon.memory_kib()
            report(f"rig, all ports at once, round {round_number + 1}", before, after, floods_s=round(floods_s, 3))
        assert bis_decoder.stats.rejected == 0 and asena_decoder.stats.rejected == 0
        rss, peak = growth_kib(before, after)
        bound = 2 * SERIAL_GROWTH_KIB + CAN_GROWTH_KIB
        assert rss < bound and peak < bound
    finally:
        for host in hosts:
            host.close()
        for client in clients:
            client.close()
        status = daemon.stop()
    assert status == 0
