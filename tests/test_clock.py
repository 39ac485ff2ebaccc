"""The clock channel (protocol/spec/clock.md): codec, the rig's server with its
barrier and its answers to bad input, and the participant clocks."""
from __future__ import annotations

import math
import os
import selectors
import socket
import threading
import time

import pytest
from hypothesis import given, strategies as st

from emulators.clock_server import ClockServer, RigChannel
from protocol import clock_channel as cc
from protocol.clock import ClockError, LockstepClock, RealtimeClock, WallClock, join_clock

names = st.text(st.characters(min_codepoint=33, max_codepoint=0x2FF), min_size=1, max_size=20).filter(
    lambda t: 1 <= len(t.encode()) <= cc.MAX_NAME)
times = st.floats(-1e9, 1e9, allow_nan=False)
counts = st.integers(0, 2**64 - 1)
messages = st.one_of(
    st.builds(cc.Hello, names, st.integers(0, 65535)),
    st.builds(cc.Idle, st.one_of(times, st.just(math.inf)),
              st.lists(st.builds(cc.ChannelCounts, names, counts, counts), max_size=4).map(tuple)),
    st.builds(cc.Open, names), st.builds(cc.Close, names),
    st.builds(cc.Welcome, st.sampled_from(cc.MODES), st.floats(0.001, 1000), times, st.floats(0.01, 10),
              st.integers(0, 65535), st.lists(names, max_size=3).map(tuple)),
    st.builds(cc.Time, times),
    st.builds(cc.Outputs, st.lists(st.tuples(names, counts), max_size=4).map(tuple)),
    st.builds(cc.Error, st.integers(0, 65535), st.text(max_size=50)))


@given(st.lists(messages, min_size=1, max_size=6), st.data())
def test_every_message_survives_any_split_with_garbage_between(sent, data):
    wire = b"".join(cc.encode(m) for m in sent)
    junk = b"\x00garbage\xff"
    wire = junk + wire
    decoder = cc.ClockDecoder()
    out = []
    at = 0
    while at < len(wire):
        step = data.draw(st.integers(1, 17))
        out += decoder.feed(wire[at:at + step])
        at += step
    got = [m for m in out if not isinstance(m, cc.Invalid)]
    assert got == sent
    assert any(isinstance(m, cc.Invalid) for m in out)      # the garbage was said, not swallowed
    assert decoder.pending == 0


def test_a_payload_that_does_not_parse_is_invalid_and_the_next_frame_still_decodes():
    bad = bytes((cc.MAGIC, cc.TIME, 3, 0)) + b"abc"          # a Time needs 8 bytes
    unknown = bytes((cc.MAGIC, 0x55, 0, 0))
    out = cc.ClockDecoder().feed(bad + unknown + cc.encode(cc.Time(4.0)))
    assert [type(m) for m in out] == [cc.Invalid, cc.Invalid, cc.Time]
    assert "too short" in out[0].reason and "unknown message type 0x55" in out[1].reason


def test_encoding_refuses_what_the_wire_cannot_carry():
    with pytest.raises(ValueError, match="name"):
        cc.encode(cc.Open(""))
    with pytest.raises(ValueError, match="finite"):
        cc.encode(cc.Time(math.nan))
    with pytest.raises(ValueError, match="mode"):
        cc.encode(cc.Welcome("fast", 1.0, 0.0, 1.0, 1))


# --- the server ---------------------------------------------------------------------------

class Server:
    """A ClockServer served by a thread, as the rig's loop does."""

    def __init__(self, tmp_path, mode="lockstep", channels=("bis",)):
        self.channels = {name: RigChannel(name) for name in channels}
        self.events = []
        self.server = ClockServer(tmp_path / "clock.sock", mode=mode, speed=2.0, tick_s=1.0,
                                  channels=self.channels, log=lambda kind, **f: self.events.append((kind, f)))
        self.selector = selectors.DefaultSelector()
        self.server.register(self.selector)
        self.lock = threading.Lock()
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop:
            if self.selector.select(0.01):
                with self.lock:
                    self.server.service(self.server.now_s)

    def until(self, predicate, timeout_s=5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return True
            time.sleep(0.005)
        return False

    def close(self):
        self._stop = True
        self.thread.join()
        self.server.close()


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.close()


def raw_participant(server, name="tester"):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(server.server.path)
    sock.settimeout(5.0)
    decoder = cc.ClockDecoder()
    sock.sendall(cc.encode(cc.Hello(name)))
    welcome = read_one(sock, decoder)
    assert isinstance(welcome, cc.Welcome)
    return sock, decoder, welcome


def read_one(sock, decoder):
    while True:
        out = decoder.feed(sock.recv(4096))
        if out:
            assert len(out) == 1
            return out[0]


def test_bad_input_gets_an_error_naming_the_sender_and_the_rig_goes_on(server):
    bad, bad_decoder, _ = raw_participant(server, "bad-controller")
    good, good_decoder, welcome = raw_participant(server, "good-controller")
    assert welcome.mode == "lockstep" and welcome.channels == ("bis",)
    for sent, code, words in [
            (b"\x13\x37garbage", cc.BAD_FRAME, "bytes that are not a frame"),
            (cc.encode(cc.Idle(-5.0)), cc.BAD_TIME, "not after the current instant"),
            (cc.encode(cc.Idle(3.0, (cc.ChannelCounts("pump", 0, 0),))), cc.UNKNOWN_CHANNEL, "'pump'"),
            (cc.encode(cc.Open("spi")), cc.UNKNOWN_CHANNEL, "'spi'"),
            (cc.encode(cc.Time(1.0)), cc.BAD_FRAME, "only the clock sends")]:
        bad.sendall(sent)
        error = read_one(bad, bad_decoder)
        assert isinstance(error, cc.Error) and error.code == code
        assert "bad-controller" in error.text and words in error.text
    # the well-behaved participant is unaffected: it goes idle and the barrier sees it
    good.sendall(cc.encode(cc.Idle(1.0)))
    assert not server.until(lambda: server.server.ready(0.0), 0.3)   # the bad one is still busy
    logged = [f for kind, f in server.events if kind == "clock_error"]
    assert len(logged) == 5 and all("bad-controller" in f["participant"] for f in logged)
    bad.close()                                                       # it leaves: time may move
    assert server.until(lambda: server.server.ready(0.0))
    assert server.until(lambda: any(kind == "clock_left" for kind, _ in server.events))
    good.close()


def test_a_message_before_hello_is_refused(server):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(server.server.path)
    sock.settimeout(5.0)
    sock.sendall(cc.encode(cc.Idle(1.0)))
    error = read_one(sock, cc.ClockDecoder())
    assert error.code == cc.NOT_JOINED and "before Hello" in error.text
    sock.close()


def test_the_barrier_waits_for_idle_and_for_every_channel_drained(server):
    sock, decoder, _ = raw_participant(server)
    bis = server.channels["bis"]
    bis.written, bis.read = 100, 7            # before the Open: not the participant's
    sock.sendall(cc.encode(cc.Open("bis")))
    sock.sendall(cc.encode(cc.Idle(2.5, (cc.ChannelCounts("bis", 0, 0),))))
    assert server.until(lambda: server.server.ready(0.0))
    with server.lock:
        assert server.server.next_wake_s() == 2.5
        bis.written += 142                    # the rig wrote a frame: not drained
        assert not server.server.ready(0.0)
        assert "rig wrote 142, it read 0" in server.server.blocking(0.0)[0]
    sock.sendall(cc.encode(cc.Idle(2.5, (cc.ChannelCounts("bis", 5, 142),))))   # read it, wrote 5
    assert not server.until(lambda: server.server.ready(0.0), 0.2)   # the rig has not read the 5
    with server.lock:
        bis.read += 5
        assert server.server.ready(0.0)
        assert not server.server.ready(2.5)   # at its wake-up it is busy
    sock.close()


# --- the participants' clocks -----------------------------------------------------------------

def test_lockstep_participant_waits_in_simulation_time_and_reads_the_whole_instant(tmp_path):
    srv = Server(tmp_path)
    a, b = socket.socketpair()                # a device channel: the rig writes into b
    try:
        clock = join_clock(srv.server.path, "controller")
        assert isinstance(clock, LockstepClock) and clock.now() == 0.0
        ch = clock.channel("bis")
        got = bytearray()

        def drain():
            try:
                data = a.recv(4096, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return False
            ch.read += len(data)
            got.extend(data)
            return bool(data)

        clock.watch(ch, a.fileno(), drain)
        assert srv.until(lambda: any(p.base for p in srv.server.participants.values()))
        results = []
        waiter = threading.Thread(target=lambda: results.append(clock.wait(5.0)))
        waiter.start()
        assert srv.until(lambda: srv.server.ready(0.0))
        with srv.lock:                        # the rig: an instant at t = 1 with 3 bytes out
            srv.server.time(1.0)
            b.sendall(b"abc")
            srv.channels["bis"].written += 3
            srv.server.outputs()
        waiter.join(5.0)
        assert results == [True] and clock.now() == 1.0 and bytes(got) == b"abc"
        # nothing more comes: it tells the clock it is idle until 5, and wakes there
        waiter = threading.Thread(target=lambda: results.append(clock.wait(5.0)))
        waiter.start()
        assert srv.until(lambda: srv.server.ready(1.0))
        with srv.lock:
            assert srv.server.next_wake_s() == 5.0
            srv.server.time(5.0)
            srv.server.outputs()
        waiter.join(5.0)
        assert results == [True, False] and clock.now() == 5.0
        clock.close()
    finally:
        a.close()
        b.close()
        srv.close()


def test_realtime_participant_learns_epoch_and_speed(tmp_path):
    srv = Server(tmp_path, mode="realtime")
    try:
        clock = join_clock(srv.server.path, "controller")
        assert isinstance(clock, RealtimeClock) and clock.speed == 2.0
        start = time.monotonic()
        assert clock.wait(0.2) is False                 # 0.2 s of simulation at speed 2
        assert 0.08 <= time.monotonic() - start < 0.5
        with srv.lock:
            srv.server.time(100.0)                      # the rig's tick re-anchors it
        clock.wait(clock.now() + 0.02)
        assert clock.now() >= 100.0
        clock.close()
    finally:
        srv.close()


def test_wall_clock_and_refusals():
    clock = WallClock()
    start = clock.now()
    assert clock.wait(start + 0.05) is False and clock.now() >= start + 0.05
    assert isinstance(join_clock(None, "x"), WallClock)
    with pytest.raises(ClockError, match="cannot join"):
        join_clock(os.path.join("/nonexistent", "clock.sock"), "x", timeout_s=0.5)
