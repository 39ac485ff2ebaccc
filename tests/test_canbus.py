"""The loopback CAN segment, talked to by stock python-can socketcand clients and raw TCP."""
from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from can.interfaces.socketcand.socketcand import (convert_ascii_message_to_can_message,
                                                   convert_can_message_to_ascii_message)
from hypothesis import given, settings
from hypothesis import strategies as st

from emulators.canbus import (CanHub, frame_line, parse_send, python_can_config, split_commands,
                              stamp_text)
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def buses():
    """Open python-can clients on a hub; all shut down at the end."""
    opened = []

    def open_bus(hub_or_config):
        config = hub_or_config.can_config if isinstance(hub_or_config, CanHub) else hub_or_config
        bus = can.Bus(**config)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in opened:
        bus.shutdown()


@pytest.fixture
def hub(tmp_path):
    with CanHub(log_path=tmp_path / "bus.log") as h:
        yield h


def receive(bus, count, timeout_s=2.0):
    got = []
    for _ in range(count):
        msg = bus.recv(timeout_s)
        if msg is None:
            break
        got.append(msg)
    return got


def drain(bus, quiet_s=0.3):
    got = []
    while (msg := bus.recv(quiet_s)) is not None:
        got.append(msg)
    return got


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.dlc, bytes(a.data)) == \
           (b.arbitration_id, b.is_extended_id, b.dlc, bytes(b.data))


def wait_for(predicate, timeout_s=3.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class RawClient:
    """A plain TCP client, for what python-can would never send."""

    def __init__(self, port):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2)
        self.buf = b""

    def send(self, data: bytes):
        self.sock.sendall(data)

    def expect(self, text: bytes, timeout_s=2.0) -> bytes:
        """Read until `text` has arrived; return everything read before and with it."""
        end = time.monotonic() + timeout_s
        while text not in self.buf:
            self.sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                chunk = self.sock.recv(65536)
            except socket.timeout:
                raise AssertionError(f"no {text!r} within {timeout_s} s; got {self.buf!r}") from None
            if not chunk:
                raise AssertionError(f"connection closed before {text!r}; got {self.buf!r}")
            self.buf += chunk
        head, _, self.buf = self.buf.partition(text)
        return head + text

    def nothing_within(self, quiet_s=0.3) -> bool:
        self.sock.settimeout(quiet_s)
        try:
            chunk = self.sock.recv(65536)
        except socket.timeout:
            return self.buf.strip() == b""
        self.buf += chunk
        return False

    def handshake(self, raw=True):
        self.expect(b"< hi >")
        self.send(b"< open can0 >")
        self.expect(b"< ok >")
        if raw:
            self.send(b"< rawmode >")
            self.expect(b"< ok >")

    def close(self):
        self.sock.close()


# --- fan-out through stock python-can ---

def test_frames_reach_every_other_client_and_never_the_sender(hub, buses):
    a, b, c = buses(hub), buses(hub), buses(hub)
    sent = [can.Message(arbitration_id=0x123, data=b"\xde\xad\xbe\xef", is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDEF0, data=bytes(range(8)), is_extended_id=True)]
    for msg in sent:
        a.send(msg)
    for bus in (b, c):
        got = receive(bus, 2)
        assert len(got) == 2 and all(same_frame(x, y) for x, y in zip(got, sent))
    assert a.recv(0.3) is None
    reply = can.Message(arbitration_id=0x581, data=b"\x60\x00\x10\x00\x00\x00\x00\x00", is_extended_id=False)
    b.send(reply)
    assert [same_frame(m, reply) for m in receive(a, 1) + receive(c, 1)] == [True, True]
    assert b.recv(0.3) is None
    stats = hub.stats
    assert stats.frames_in == 3 and stats.frames_out == 6 and stats.frames_dropped == 0
    assert stats.clients == 3 and {s.mode for s in stats.per_client} == {"raw"}


def test_ids_dlc_data_and_extended_are_preserved(hub, buses):
    a, b = buses(hub), buses(hub)
    rng = random.Random(4)
    sent = [can.Message(arbitration_id=0, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x7FF, data=b"\xff" * 8, is_extended_id=False),
            can.Message(arbitration_id=0, data=b"\x00", is_extended_id=True),
            can.Message(arbitration_id=0x1FFFFFFF, data=b"", is_extended_id=True),
            can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=True)]  # small id, 29-bit frame
    for dlc in range(9):
        for extended in (False, True):
            sent.append(can.Message(arbitration_id=rng.randrange(0x20000000 if extended else 0x800),
                                    data=rng.randbytes(dlc), is_extended_id=extended))
    for msg in sent:
        a.send(msg)
    got = receive(b, len(sent))
    assert len(got) == len(sent)
    for g, s in zip(got, sent):
        assert same_frame(g, s), (g, s)
        assert g.is_rx and not g.is_error_frame and not g.is_remote_frame


def test_time_stamps_come_from_the_clock_the_hub_is_given(buses):
    sim = {"t_s": 12.0}
    with CanHub(clock=lambda: sim["t_s"]) as hub:
        a, b = buses(hub), buses(hub)
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        first = receive(b, 1)[0]
        sim["t_s"] = 13.5
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        second = receive(b, 1)[0]
    assert first.timestamp == pytest.approx(12.0, abs=1e-6)
    assert second.timestamp == pytest.approx(13.5, abs=1e-6)


def test_new_clients_connect_reliably_while_frames_flow(hub, buses):
    """python-can compares its first read after `< rawmode >` with `< ok >`: no frame may share it."""
    sender = buses(hub)
    stop = threading.Event()

    def traffic():
        msg = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        while not stop.is_set():
            sender.send(msg)
            time.sleep(0.0002)

    def busy():  # another thread in the client process takes the GIL, as in a real controller
        while not stop.is_set():
            sum(range(2000))

    threads = [threading.Thread(target=traffic), threading.Thread(target=busy)]
    for t in threads:
        t.start()
    try:
        for _ in range(20):
            can.Bus(**hub.can_config).shutdown()   # raises CanError if the handshake is broken
    finally:
        stop.set()
        for t in threads:
            t.join()


def test_the_rawmode_answer_arrives_alone_even_to_a_client_slow_to_read_it(hub, buses):
    """What python-can does, made slow: one recv(256) after `< rawmode >` must be exactly `< ok >`."""
    sender = buses(hub)
    raw = RawClient(hub.port)
    raw.handshake(raw=False)
    raw.send(b"< rawmode >")
    for _ in range(20):       # frames flow while the client has not read yet
        sender.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        time.sleep(0.001)
    raw.sock.settimeout(2)
    assert raw.sock.recv(256) == b"< ok >"
    assert b"< frame 080 " in raw.expect(b" >")   # the held frames follow
    raw.close()


def test_a_slow_client_loses_only_its_own_frames_and_stalls_no_one(buses):
    total, chunk = 8000, 100   # the fast reader is at most one chunk behind: within its queue
    with CanHub(queue_limit_frames=200) as hub:
        a, fast, slow = buses(hub), buses(hub), buses(hub)
        msg = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
        received = 0
        for start in range(0, total, chunk):
            for i in range(start, start + chunk):
                msg.data[0:4] = i.to_bytes(4, "little")
                a.send(msg)
            got = receive(fast, chunk, timeout_s=2.0)   # slow never reads meanwhile
            assert [int.from_bytes(m.data[0:4], "little") for m in got] == list(range(start, start + chunk))
            received += len(got)
        assert received == total
        stats = hub.stats
        # The sender gets nothing, the fast reader everything, the slow one loses the rest.
        assert sorted((s.frames_out + s.frames_dropped, s.frames_dropped > 0) for s in stats.per_client) \
            == [(0, False), (total, False), (total, True)]
        slow_stats = next(s for s in stats.per_client if s.frames_dropped)
        assert slow_stats.frames_dropped == stats.frames_dropped
        # What the slow client reads later is exactly what was not dropped, in order.
        late = [int.from_bytes(m.data[0:4], "little") for m in drain(slow)]
        assert len(late) + slow_stats.frames_dropped == total
        assert late == sorted(late) and late[0] == 0


# --- bad input never kills the hub ---

def test_garbage_and_malformed_frames_are_counted_and_the_hub_keeps_serving(hub, buses):
    listener = buses(hub)
    raw = RawClient(hub.port)
    raw.expect(b"< hi >")
    raw.send(b"\x00\xff\xfe garbage >>> \r\n")
    raw.send(b"< send 123 0 >")                 # not opened yet: an unknown command
    raw.expect(b"< error unknown command >")
    raw.send(b"< open can0 >")
    raw.expect(b"< ok >")
    raw.send(b"< rawmode >")
    raw.expect(b"< ok >")
    before = hub.stats.malformed
    bad_sends = [b"< send 123 2 01 >",            # fewer bytes than the DLC
                 b"< send 123 1 01 02 >",         # more bytes than the DLC
                 b"< send 12345 1 00 >",          # 5 hex digits: neither 11 nor 29 bits
                 b"< send 800 0 >",               # above 0x7FF in a standard id
                 b"< send 3FFFFFFF 0 >",          # above 29 bits
                 b"< send 123 9 1 2 3 4 5 6 7 8 9 >",   # DLC above 8
                 b"< send 123 1 1FF >",           # a byte above 0xFF
                 b"< send 12G 0 >", b"< send 123 x >", b"< send >",
                 "< send 123 1 é >".encode("utf-8")]
    raw.send(b"".join(bad_sends))
    raw.send(b"<" + b"A" * 10000)                 # far longer than any command, never closed
    raw.send(b">")
    raw.send(b"< bogus command >")
    raw.expect(b"< error unknown command >")
    raw.send(b"< echo >")
    raw.expect(b"< echo >")
    assert listener.recv(0.3) is None             # nothing malformed reached the bus
    assert hub.stats.malformed - before >= len(bad_sends) + 2
    raw.send(b"xx< send 321 1 aa >")              # junk before a valid frame
    got = receive(listener, 1)
    assert len(got) == 1 and got[0].arbitration_id == 0x321 and bytes(got[0].data) == b"\xaa"
    # A half-sent command, then an abrupt close (RST).
    raw.send(b"< send 123 8 01 02")
    raw.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    raw.close()
    assert wait_for(lambda: hub.stats.clients == 1)
    # The next stock clients still work.
    c, d = buses(hub), buses(hub)
    c.send(can.Message(arbitration_id=0x700, data=b"\x05", is_extended_id=False))
    assert [m.arbitration_id for m in receive(d, 1) + receive(listener, 1)] == [0x700, 0x700]
    assert hub.running


def test_an_unknown_bus_is_refused_and_the_connection_closed_as_socketcand_does(hub):
    raw = RawClient(hub.port)
    raw.expect(b"< hi >")
    raw.send(b"< open vcan7 >")
    raw.expect(b"< error could not open bus >")
    raw.sock.settimeout(2)
    assert raw.sock.recv(100) == b""
    raw.close()
    with pytest.raises(can.CanError):
        can.Bus(**python_can_config(hub.port, channel="vcan7"))


def test_any_channel_accepts_every_bus_name(buses):
    with CanHub(channel="vcan0", any_channel=True) as hub:
        a = buses(python_can_config(hub.port, channel="can1"))
        b = buses(python_can_config(hub.port, channel="vcan0"))
        a.send(can.Message(arbitration_id=0x10, data=b"", is_extended_id=False))
        assert len(receive(b, 1)) == 1


def test_bcm_mode_clients_send_but_do_not_receive(hub, buses):
    listener = buses(hub)
    bcm = RawClient(hub.port)
    bcm.handshake(raw=False)
    bcm.send(b"< send 1AAAAAAA 2 1 F1 >")       # the example of socketcand's protocol.md
    got = receive(listener, 1)
    assert len(got) == 1 and got[0].arbitration_id == 0x1AAAAAAA and got[0].is_extended_id
    assert bytes(got[0].data) == b"\x01\xf1"
    listener.send(can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))
    assert bcm.nothing_within(0.3)
    bcm.close()


def test_remote_frames_and_injected_frames(hub, buses, tmp_path):
    py = buses(hub)
    raw_rx, raw_tx = RawClient(hub.port), RawClient(hub.port)
    raw_rx.handshake()
    raw_tx.handshake()
    raw_tx.send(b"< sendrtr 701 0 >< sendrtr 1AAAAAAA 2 >")
    line = raw_rx.expect(b"2 >")
    assert b"< rtr 701 " in line and b"< rtr 1AAAAAAA " in line
    hub.inject_frame(0x80, b"")                  # e.g. a SYNC from the rig's clock
    hub.inject_error_frame()
    got = receive(py, 2)
    assert got[0].arbitration_id == 0x80 and not got[0].is_error_frame
    assert got[1].is_error_frame
    raw_rx.close()
    raw_tx.close()


# --- the candump tap ---

def test_the_candump_log_is_written_as_frames_pass_and_python_can_reads_it(tmp_path, buses):
    log = tmp_path / "bus.log"
    sim = {"t_s": 100.25}
    with CanHub(log_path=log, clock=lambda: sim["t_s"]) as hub:
        a, b = buses(hub), buses(hub)
        sent = [can.Message(arbitration_id=0x123, data=b"\xde\xad\xbe\xef", is_extended_id=False),
                can.Message(arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True),
                can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False)]
        for msg in sent:
            a.send(msg)
        assert len(receive(b, 3)) == 3
        # flushed while the hub runs: a crash would not lose it
        assert wait_for(lambda: log.read_text().count("\n") == 3)
        assert log.read_text().splitlines()[0] == "(100.250000) can0 123#DEADBEEF"
        sim["t_s"] = 101.0
        hub.inject_frame(0x701, b"\x05")
        assert len(receive(b, 1)) == 1
    logged = list(can.LogReader(str(log)))
    assert len(logged) == 4
    assert all(same_frame(x, y) for x, y in zip(logged, sent))
    assert [m.timestamp for m in logged] == pytest.approx([100.25] * 3 + [101.0])
    assert logged[3].arbitration_id == 0x701 and all(m.channel == "can0" for m in logged)


# --- the daemon ---

def test_the_daemon_serves_clients_and_ends_cleanly_on_sigterm(tmp_path, buses):
    log, endpoints = tmp_path / "bus.log", tmp_path / "endpoints.json"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "canbus", "--port", "0",
                             "--log", str(log), "--endpoints", str(endpoints)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(endpoints.exists, timeout_s=15), proc.stderr.read() if proc.poll() else ""
        config = json.loads(endpoints.read_text())["can"]
        assert config["interface"] == "socketcand" and config["host"] == "127.0.0.1"
        assert config["channel"] == "can0" and config["port"] > 0
        a, b = buses(config), buses(config)
        for i in range(50):
            a.send(can.Message(arbitration_id=0x200 + i, data=bytes([i]), is_extended_id=False))
        assert [m.arbitration_id for m in receive(b, 50)] == [0x200 + i for i in range(50)]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert f"127.0.0.1:{config['port']}" in out and "frames in 50" in err
    assert [m.arbitration_id for m in can.LogReader(str(log))] == [0x200 + i for i in range(50)]


@pytest.mark.parametrize("argv, field", [
    (["--port", "70000"], "--port"),
    (["--channel", "has blank"], "--channel"),
    (["--queue-limit", "0"], "--queue-limit"),
    (["--log", "bus.txt"], "--log"),
])
def test_command_line_mistakes_are_one_clear_error(argv, field, capsys):
    assert main(["canbus", *argv]) == 2
    err = capsys.readouterr().err
    assert field in err and err.count("\n") == 1


def test_the_hub_refuses_to_bind_beyond_loopback():
    with pytest.raises(ValueError, match="host"):
        CanHub(host="0.0.0.0")


# --- the wire format alone, with python-can's own converters as the reference ---

frames = st.builds(
    lambda ext, can_id, data: can.Message(arbitration_id=can_id % (0x20000000 if ext else 0x800),
                                          data=data, is_extended_id=ext),
    st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))


@settings(max_examples=200, deadline=None)
@given(frames, st.floats(0, 4e9, allow_nan=False))
def test_what_python_can_sends_is_parsed_and_what_the_hub_sends_python_can_reads(msg, t_s):
    tokens = convert_can_message_to_ascii_message(msg).encode()[1:-1].split()
    assert parse_send(tokens) == (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
    back = convert_ascii_message_to_can_message(
        frame_line(msg.arbitration_id, msg.is_extended_id, bytes(msg.data), stamp_text(t_s)).decode())
    assert same_frame(back, msg) and back.timestamp == pytest.approx(t_s, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=20),  # in all shorter than the longest command kept
                          st.sampled_from([b"< send 123 1 ff >", b"<", b">", b"< echo >"])), max_size=20),
       st.integers(1, 50))
def test_splitting_never_raises_and_does_not_depend_on_where_reads_end(parts, step):
    stream = b"".join(parts)
    whole, _, _ = split_commands(stream)
    pieces, rest = [], b""
    for i in range(0, len(stream), step):
        bodies, rest, _ = split_commands(rest + stream[i:i + step])
        pieces += bodies
    assert pieces == whole
    for body in whole:
        parse_send(body.split())     # never raises


def test_clients_may_leave_at_any_time(hub, buses):
    a, b = buses(hub), buses(hub)
    leaving = can.Bus(**hub.can_config)
    msg = can.Message(arbitration_id=0x300, data=b"\x01", is_extended_id=False)
    for _ in range(100):
        a.send(msg)                     # queued for `leaving`, which never reads them
    assert len(receive(b, 100)) == 100
    leaving.shutdown()
    assert wait_for(lambda: hub.stats.clients == 2)
    for _ in range(100):
        a.send(msg)
    assert len(receive(b, 100)) == 100 and hub.running
    assert hub.stats.clients_total == 3
