"""The emulators on any serial line, paced at its baud rate (issue "Real devices on
both sides of the wire", item 1).

- (a) `hil bis-monitor --port A1` on one end of a null-modem cable
  (`python -m tools.nullmodem`), read from the other end by a BIS Vista binary
  decoder written here from ../shared/PROTOCOLS.md alone (not protocol/bis_binary.py):
  good checksums, and frames no faster than 57600 baud allows;
- (b) `hil pump --serial-port B1 --dialect gh` driven by a third-party Asena driver,
  infupy (jaj42/infupy, PyPI `infupy`): remote control, a rate set, status read back;
- (c) the pacing itself, on a pseudo-terminal: a 142-byte write at 57600 takes
  >= 24 ms; lockstep lines are not paced in wall time;
- (d) bad input: a path that is no serial device, a port open elsewhere, a pyserial
  URL it refuses, a port for a face that is not there: one line naming the option,
  exit 2, nothing started.
"""
from __future__ import annotations

import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from emulators.line_pacing import LinePacer
from emulators.patient import table_patient
from emulators.pty_port import PtyPort
from emulators.rig import Rig, RigConfig
from live_daemons import REPO, start_daemon
from tools.cli import main
from tools.nullmodem import NullModem

BIS_BAUD = 57600            # PROTOCOLS.md: BIS Vista binary mode, 8N1
ASENA_BAUD = 38400          # PROTOCOLS.md: Alaris Asena GH, 8N1
BITS_PER_BYTE = 10          # 8N1: start, 8 data, stop


# --- a null-modem cable in its own process (python -m tools.nullmodem) ------------------------
class Cable:
    def __init__(self, a: Path, b: Path, log: Path):
        self.a, self.b = a, b
        self._log = open(log, "wb")
        self.process = subprocess.Popen([sys.executable, "-m", "tools.nullmodem", str(a), str(b)],
                                        cwd=REPO, stdin=subprocess.DEVNULL, stdout=self._log,
                                        stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 20
        while not (a.is_symlink() and b.is_symlink()):
            assert self.process.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.02)

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        status = self.process.wait(10)
        self._log.close()
        return status


@pytest.fixture
def cable(tmp_path):
    made = []

    def make(a: str, b: str) -> Cable:
        made.append(Cable(tmp_path / a, tmp_path / b, tmp_path / f"nullmodem-{a}-{b}.log"))
        return made[-1]
    yield make
    for c in made:
        assert c.stop() == 0
        assert not c.a.exists() and not c.b.exists()     # the cable removes its links


# --- BIS Vista binary, from PROTOCOLS.md ------------------------------------------------------
START = b"\xba\xab"
DATA, ACK, NAK = 1, 2, 3
ROUTING_DATA = 4
SEND_PROCESSED_VARS, PROCESSED_VARS = 115, 52
PROCESSED_VARS_BYTES = 120


def checksum(body: bytes) -> int:
    """16-bit sum of every byte after the start bytes up to the checksum."""
    return sum(body) & 0xFFFF


def bis_frame(seq: int, frame_type: int, payload: bytes) -> bytes:
    body = struct.pack("<HHH", seq, len(payload), frame_type) + payload
    return START + body + struct.pack("<H", checksum(body))


def bis_request(seq: int, message_id: int, data: bytes = b"", msg_seq: int = 0) -> bytes:
    return bis_frame(seq, DATA, struct.pack("<IIHH", ROUTING_DATA, message_id, msg_seq, len(data)) + data)


def bis_decode(stream: bytes):
    """Frames of a byte stream: framed by the length field, resynchronised on a bad checksum.
    Returns ([(offset, seq, type, payload)], bytes skipped)."""
    frames, skipped, i = [], 0, 0
    while i + 10 <= len(stream):
        if stream[i:i + 2] != START:
            i += 1
            skipped += 1
            continue
        seq, length, frame_type = struct.unpack_from("<HHH", stream, i + 2)
        end = i + 10 + length
        if end > len(stream):
            break                                  # a frame still arriving
        (check,) = struct.unpack_from("<H", stream, end - 2)
        if check != checksum(stream[i + 2:end - 2]):
            i += 1
            skipped += 1
            continue
        frames.append((i, seq, frame_type, stream[i + 8:end - 2]))
        i = end
    return frames, skipped


def test_the_decoder_here_agrees_with_the_published_request():
    # PROTOCOLS.md / VSCaptureBISV: SEND_PROCESSED_VARS, checksum 86 00
    assert bis_request(0, SEND_PROCESSED_VARS, b"\x00") == bytes.fromhex(
        "baab 0000 0d00 0100 04000000 73000000 0000 0100 00 8600".replace(" ", ""))


class Reader:
    """Everything that arrives on a port, each chunk with its arrival time."""

    def __init__(self, port: serial.Serial):
        self.port = port
        self.chunks: list[tuple[float, bytes]] = []

    def read_for(self, seconds: float) -> None:
        fd = self.port.fileno()
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if select.select([fd], [], [], min(left, 0.1))[0]:
                data = os.read(fd, 65536)
                self.chunks.append((time.monotonic(), data))

    @property
    def stream(self) -> bytes:
        return b"".join(data for _, data in self.chunks)

    def arrival(self, offset: int) -> float:
        """When the byte at `offset` of the stream arrived."""
        seen = 0
        for t, data in self.chunks:
            seen += len(data)
            if offset < seen:
                return t
        raise IndexError(offset)


def test_a_bis_monitor_on_a_serial_line_sends_good_frames_no_faster_than_57600_baud(tmp_path, cable):
    line = cable("a1", "a2")
    daemon = start_daemon(tmp_path / "bis", "bis-monitor", "--port", str(line.a), "--clock", "realtime",
                          "--patient", "13")
    try:
        endpoints = daemon.endpoints
        assert endpoints["bis_device"] == str(line.a) and endpoints["bis_baud"] == BIS_BAUD
        assert "bis" not in endpoints     # the host's end is the far end of the cable
        with serial.Serial(str(line.b), BIS_BAUD, timeout=0) as port:
            port.write(bis_request(7, SEND_PROCESSED_VARS, b"\x00"))
            reader = Reader(port)
            reader.read_for(7.5)
        assert daemon.running(), daemon.log()
    finally:
        assert daemon.stop() == 0
    frames, skipped = bis_decode(reader.stream)
    assert skipped == 0, "every byte belongs to a frame with a good checksum"
    assert [(seq, t, p) for _, seq, t, p in frames[:1]] == [(7, ACK, b"")]   # the request's sequence id
    data = [(offset, payload) for offset, _, frame_type, payload in frames if frame_type == DATA]
    assert len(data) >= 6, frames
    line_s = (10 + 12 + PROCESSED_VARS_BYTES - 1) * BITS_PER_BYTE / BIS_BAUD   # first byte to last: 24.5 ms
    seconds, durations = [], []
    for offset, payload in data:
        routing, message_id, msg_seq, length = struct.unpack_from("<IIHH", payload)
        assert (routing, message_id, length, len(payload)) == (ROUTING_DATA, PROCESSED_VARS,
                                                               PROCESSED_VARS_BYTES, 12 + PROCESSED_VARS_BYTES)
        (bis_deci,) = struct.unpack_from("<h", payload, 12 + 48 + 6)   # Ch1 trend block: BIS in 0.1
        assert 400 <= bis_deci <= 1000                                 # an awake patient, no drug
        seconds.append(msg_seq)
        durations.append(reader.arrival(offset + 10 + len(payload) - 1) - reader.arrival(offset))
    assert seconds == list(range(seconds[0], seconds[0] + len(seconds)))    # one a second, none lost
    # as on the wire: bytes per second from a frame's first byte to its last, the median frame
    # (a frame whose first byte the cable's process or this one was slow to pass on looks
    # shorter: measured here, one frame in six by up to 5 ms on a loaded machine)
    rates = sorted((10 + 12 + PROCESSED_VARS_BYTES - 1) / d for d in durations)
    assert rates[len(rates) // 2] <= BIS_BAUD / BITS_PER_BYTE * 1.05, durations
    # no frame in one piece (unpaced, a frame takes well under a millisecond)
    assert min(durations) >= 0.5 * line_s, durations


def test_a_bis_monitor_whose_line_hangs_up_ends_with_one_error_line(tmp_path, cable):
    line = cable("a1", "a2")
    daemon = start_daemon(tmp_path / "bis", "bis-monitor", "--port", str(line.a), "--clock", "realtime")
    assert line.stop() == 0                   # the cable goes: the device end hangs up
    assert daemon.process.wait(10) == 1
    assert daemon.log().strip().splitlines()[-1] == (
        f"hil bis-monitor: error: serial line {line.a} hung up (end of file)")


# --- (b) a third-party Asena driver: infupy ---------------------------------------------------
def _events(record: Path) -> list[dict]:
    path = record / "events.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _wait_for_event(record: Path, kind: str, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for event in _events(record):
            if event["kind"] == kind:
                return event
        time.sleep(0.05)
    raise AssertionError(f"no {kind} event within {timeout_s} s: {_events(record)}")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_infupy_drives_the_gh_pump_on_a_serial_line(tmp_path, cable):
    alaris = pytest.importorskip("infupy.backends.alaris")
    line = cable("b1", "b2")
    record = tmp_path / "record"
    daemon = start_daemon(tmp_path / "pump", "pump", "--face", "serial", "--dialect", "gh",
                          "--serial-port", str(line.a), "--clock", "realtime", "--record", str(record))
    comm = None
    try:
        assert daemon.endpoints["pump_serial_device"] == str(line.a)
        assert daemon.endpoints["pump_serial_baud"] == ASENA_BAUD
        comm = alaris.AlarisComm(str(line.b))          # 38400 8N1, its own reader and writer threads
        pump = alaris.AlarisSyringe(comm)               # starts its keep-alive (REMOTE_CTRL every 1 s)

        def command(call, expect: bytes, tries: int = 5) -> bytes:
            """The reply's fields (infupy joins them with spaces): `expect` itself, or containing
            it. infupy's keep-alive thread and this one share one LIFO reply queue, so a reply
            may go to the other thread once in a while; asking again is what its users do."""
            for _ in range(tries):
                reply = call()
                value = reply.value if hasattr(reply, "value") else reply
                if value == expect or (expect and expect in value):
                    return value
                time.sleep(0.2)
            raise AssertionError(f"{call}: got {value!r}, wanted {expect!r}")

        assert pump.securitycode == b"3CC1"             # CRC of the serial number 8002-51740
        _wait_for_event(record, "asena_remote_enabled")
        command(lambda: pump.setRate(12.5), b"12.50 ml/h")         # infupy sends "12.5"
        command(lambda: pump.execCommand(alaris.Command.infstart), b"")
        command(pump.readRate, b"12.50 ml/h")
        status = command(lambda: pump.execRawCommand(b"INF"), b"8002-51740 - RUN 12.50 ml/h")
        assert status.startswith(b"8002-51740 - RUN 12.50 ml/h PROPOFOL 1% "), status
        command(pump.readVolume, b" ml")
        pump.stopKeepAlive()                            # its last act: REMOTE_CTRL^DISABLED
        _wait_for_event(record, "asena_remote_released")
        assert daemon.running(), daemon.log()
    finally:
        assert daemon.stop() == 0
        if comm is not None:
            comm.cancel_read()
    kinds = [e["kind"] for e in _events(record)]
    assert "asena_remote_lost" not in kinds            # the keep-alive held remote control
    rows = (record / "trend.csv").read_text().splitlines()
    header = rows[0].split(",")
    rates = [float(r.split(",")[header.index("rate_cmd_mg_min")]) for r in rows[1:]]
    assert rates[-1] == pytest.approx(12.5 * 10 / 60, abs=1e-4)   # 12.5 ml/h of 10 mg/ml


# --- (c) the pacing itself ---------------------------------------------------------------------
@pytest.mark.parametrize("baud, n_bytes, speed", [(57600, 142, 1.0), (38400, 60, 1.0), (57600, 142, 10.0)],
                         ids=["bis-frame", "asena-reply", "bis-frame-speed-10"])
def test_a_paced_write_on_a_pty_takes_its_line_time(tmp_path, baud, n_bytes, speed):
    port = PtyPort(tmp_path / "p", pacer=LinePacer(baud, speed))
    data = bytes(range(256))[:n_bytes]
    with serial.Serial(str(tmp_path / "p"), baud, timeout=0) as host:
        port.service()                                   # the reader is seen
        t0 = time.monotonic()
        assert port.write(data) == n_bytes               # accepted at once...
        write_s = time.monotonic() - t0
        got = host.read(4096)
        first_s = time.monotonic() - t0 if got else None
        while len(got) < n_bytes and time.monotonic() - t0 < 5:
            due = port.tx_due_s()
            if due is not None:
                time.sleep(due)
            port.service()                               # ... and handed over as the line carries it
            chunk = host.read(4096)
            if chunk and first_s is None:
                first_s = time.monotonic() - t0
            got += chunk
        last_s = time.monotonic() - t0
    port.close()
    assert got == data
    line_s = (n_bytes - 1) * BITS_PER_BYTE / baud / speed
    assert write_s < 0.005                               # a write never waits for the line
    assert last_s >= line_s                              # 142 bytes at 57600: 24.5 ms
    if speed == 1.0:
        assert first_s is not None and first_s < line_s / 2    # the first bytes at once
    if speed == 1.0 and baud == 57600:
        assert last_s >= 0.024


def test_lockstep_lines_are_not_paced_and_realtime_lines_are(tmp_path):
    for clock, paced in (("lockstep", False), ("realtime", True)):
        rig = Rig(RigConfig(patient=table_patient(13), duration_s=1, clock=clock, pump_face="serial",
                            run_dir=tmp_path / clock, control=False))
        try:
            rig.open()
            ports = [rig.faults.ports[name].port for name in ("bis", "pump")]
            assert [p.pacer is not None for p in ports] == [paced, paced]
            if paced:
                assert [p.pacer.baud for p in ports] == [BIS_BAUD, ASENA_BAUD]
        finally:
            rig.close()


def test_a_lockstep_bis_monitor_sends_frames_faster_than_the_wall_clock_line(tmp_path):
    # in lockstep a line's bytes cross within the instant: no wall-time pacing, which would
    # cap a session at 40 frames (simulated seconds) per wall second
    daemon = start_daemon(tmp_path / "bis", "bis-monitor", "--clock", "lockstep")
    try:
        with serial.Serial(daemon.endpoints["bis"], BIS_BAUD, timeout=0) as port:
            port.write(bis_request(0, SEND_PROCESSED_VARS, b"\x00"))
            reader = Reader(port)
            reader.read_for(1.0)
    finally:
        assert daemon.stop() == 0
    frames, skipped = bis_decode(reader.stream)
    assert skipped == 0
    assert sum(t == DATA for _, _, t, _ in frames) > 60


def test_a_lockstep_bis_monitor_on_a_57600_baud_cable_is_paced_by_the_line_and_keeps_going(tmp_path):
    # the cable (tools.nullmodem --baud) carries 5760 bytes/s and takes a sender's bytes no
    # faster, as a UART does: the rig, far faster in lockstep, fills its kernel queue, then its
    # port's own queue, and must wait for the port to be writable, not stall there
    a1, a2 = tmp_path / "a1", tmp_path / "a2"
    with NullModem(a1, a2, baud=BIS_BAUD):
        daemon = start_daemon(tmp_path / "bis", "bis-monitor", "--clock", "lockstep", "--port", str(a1))
        try:
            with serial.Serial(str(a2), BIS_BAUD, timeout=0) as port:
                port.write(bis_request(0, SEND_PROCESSED_VARS, b"\x00"))
                reader = Reader(port)
                reader.read_for(6.0)
            assert daemon.running(), daemon.log()
        finally:
            assert daemon.stop() == 0
    t0 = reader.chunks[0][0]
    late = sum(len(d) for t, d in reader.chunks if t - t0 >= 4.0)      # after the queues ran dry
    assert late >= 0.5 * 1.5 * BIS_BAUD / BITS_PER_BYTE, late
    window = sum(len(d) for t, d in reader.chunks if 1.0 <= t - t0 < 5.0)
    assert window <= 4.0 * BIS_BAUD / BITS_PER_BYTE * 1.05, window      # no faster than the line
    frames, _ = bis_decode(reader.stream)
    assert sum(t == DATA for _, _, t, _ in frames) >= 100


# --- the null-modem cable ------------------------------------------------------------------------
def test_the_null_modem_carries_every_byte_both_ways_and_loses_what_nobody_reads(tmp_path):
    with NullModem(tmp_path / "x", tmp_path / "y") as nm:
        with serial.Serial(str(tmp_path / "x"), 9600, timeout=2) as x:
            x.write(b"before anyone listens")                     # a cable does not buffer
            time.sleep(0.2)
            with serial.Serial(str(tmp_path / "y"), 9600, timeout=2) as y:
                every = bytes(range(256))
                x.write(every)
                assert y.read(256) == every
                y.write(every[::-1])
                assert x.read(256) == every[::-1]
        assert nm.carried == [21 + 256, 256]
        assert nm.ends[1].stats.dropped_no_reader_bytes == 21


def test_the_null_modem_paces_at_its_baud(tmp_path):
    with NullModem(tmp_path / "x", tmp_path / "y", baud=9600):
        with serial.Serial(str(tmp_path / "x"), 9600, timeout=2) as x, \
                serial.Serial(str(tmp_path / "y"), 9600, timeout=2) as y:
            time.sleep(0.1)
            t0 = time.monotonic()
            x.write(bytes(97))
            assert y.read(97) == bytes(97)
            assert time.monotonic() - t0 >= 96 * BITS_PER_BYTE / 9600      # 100 ms


def test_the_null_modem_refuses_a_path_that_is_not_a_symlink(tmp_path, capsys):
    (tmp_path / "file").write_text("keep me")
    assert main(["nullmodem", str(tmp_path / "file"), str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hil nullmodem: error: link_path ")
    assert (tmp_path / "file").read_text() == "keep me" and not (tmp_path / "y").exists()


# --- (d) bad input: one line naming the option, exit 2, nothing started ---------------------
def _bad(tmp_path) -> dict:
    (tmp_path / "file").write_text("not a tty")
    return {"FILE": str(tmp_path / "file"), "DIR": str(tmp_path), "MISSING": str(tmp_path / "missing")}


@pytest.mark.parametrize("command, option, port, reason", [
    (["bis-monitor"], "--port", "FILE", "not a serial device (it takes no terminal settings)"),
    (["bis-monitor", "--mode", "ascii"], "--port", "DIR", "Is a directory"),
    (["bis-monitor"], "--port", "MISSING", "No such file or directory"),
    (["bis-monitor"], "--port", "nosuch://x", "invalid URL, protocol 'nosuch' not known"),
    (["bis-monitor"], "--port", "loop://", "pyserial's loop:// handler has no file descriptor for the rig "
                                           "to wait on (use a device path, socket://, spy:// or hwgrep://)"),
    (["pump", "--face", "serial"], "--serial-port", "FILE", "not a serial device (it takes no terminal settings)"),
    (["pump"], "--serial-port", "hwgrep://no-such-adapter", "no ports found matching regexp 'no-such-adapter'"),
    (["rig", "--clock", "realtime"], "--bis-port", "MISSING", "No such file or directory"),
    (["rig", "--clock", "realtime", "--pump", "serial"], "--pump-port", "FILE",
     "not a serial device (it takes no terminal settings)"),
], ids=["bis-file", "bis-dir", "bis-missing", "bis-unknown-url", "bis-url-without-fd", "pump-file",
        "pump-url-refused", "rig-bis-missing", "rig-pump-file"])
def test_a_port_that_cannot_be_opened_is_one_line_naming_the_option_exit_2(tmp_path, capsys, command,
                                                                           option, port, reason):
    port = _bad(tmp_path).get(port, port)
    baud = {"--serial-port": ASENA_BAUD, "--pump-port": ASENA_BAUD}.get(
        option, 9600 if "ascii" in command else BIS_BAUD)
    run = tmp_path / "run"
    assert main([*command, option, port, "--duration", "1", "--run-dir", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hil {command[0]}: error: {option}: cannot open {port!r} at {baud} baud 8N1: {reason}"]
    assert not run.exists()                                   # nothing started


@pytest.mark.parametrize("command, option", [(["bis-monitor"], "--port"), (["pump", "--face", "serial"],
                                             "--serial-port"), (["rig", "--pump", "both"], "--bis-port")])
def test_a_port_open_elsewhere_is_refused_naming_the_option(tmp_path, capsys, command, option):
    with NullModem(tmp_path / "a1", tmp_path / "a2"):
        with serial.Serial(str(tmp_path / "a1"), exclusive=True):     # another program has it
            run = tmp_path / "run"
            assert main([*command, option, str(tmp_path / "a1"), "--duration", "1", "--run-dir", str(run)]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f"hil {command[0]}: error: {option}: cannot open "), err
            assert err[0].endswith("it is already open elsewhere (another program holds its exclusive lock)")
            assert not run.exists()


@pytest.mark.parametrize("command, option, face_option", [
    (["pump", "--face", "can"], "--serial-port", "--face"),
    (["rig", "--pump", "can"], "--pump-port", "--pump"),
    (["rig", "--pump", "none"], "--pump-port", "--pump")])
def test_a_serial_port_without_the_asena_face_is_refused(tmp_path, capsys, command, option, face_option):
    assert main([*command, option, str(tmp_path / "x"), "--duration", "1", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hil {command[0]}: error: {option} is the Asena serial face's: it needs {face_option} "
                   f"serial or both (got {face_option} {command[-1]})"]
