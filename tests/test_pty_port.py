"""The serial device end on a pseudo-terminal (emulators/pty_port.py)."""
from __future__ import annotations

import errno
import os
import select
import selectors
import time
import tracemalloc
import tty

import pytest
import serial

from emulators.pty_port import PtyPort

ALL_BYTES = bytes(range(256))
TEN_MB = 10 * 1024 * 1024


@pytest.fixture
def port(tmp_path):
    p = PtyPort(tmp_path / "run" / "bis")
    yield p
    p.close()


def read_exactly(port: PtyPort, n: int, timeout_s: float = 2.0) -> bytes:
    """Device side: wait on fileno() until n bytes arrived."""
    data = b""
    deadline = time.monotonic() + timeout_s
    while len(data) < n and time.monotonic() < deadline:
        select.select([port.fileno()], [], [], 0.05)
        data += port.read_available()
    return data


def open_raw_client(path) -> int:
    """A client that sets nothing (like `cat`): relies on the port's raw mode."""
    return os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)


def client_read(fd: int, wait_s: float = 0.2) -> bytes:
    data = b""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.02)
        if r:
            try:
                data += os.read(fd, 65536)
            except BlockingIOError:
                pass
    return data


def drain(client: serial.Serial) -> bytes:
    got = b""
    while True:
        data = client.read(65536)
        if not data:
            return got
        got += data


# -- the kernel facts the design rests on ---------------------------------------------------
def test_linux_pty_without_an_opener_hangs_up_and_keeps_stale_bytes():
    master, slave = os.openpty()
    try:
        name = os.ttyname(slave)
        tty.setraw(slave)
        os.set_blocking(master, False)
        os.close(slave)
        poller = select.poll()
        poller.register(master, select.POLLIN)
        assert any(ev & select.POLLHUP for _, ev in poller.poll(0))   # level-triggered HUP
        with pytest.raises(OSError) as err:
            os.read(master, 10)
        assert err.value.errno == errno.EIO
        queued = 0
        while True:                       # writes still succeed, up to a bound
            try:
                queued += os.write(master, b"s" * 1024)
            except BlockingIOError:
                break
        assert 1024 <= queued <= 256 * 1024
        fd = open_raw_client(name)        # ... and the next opener reads them: stale
        try:
            assert client_read(fd, 0.1).startswith(b"s")
        finally:
            os.close(fd)
    finally:
        os.close(master)


# -- the symlink --------------------------------------------------------------------------------
def test_symlink_appears_points_at_the_pts_and_is_removed(tmp_path):
    link = tmp_path / "run" / "bis"
    p = PtyPort(link)
    assert link.is_symlink() and os.readlink(link) == p.slave_path
    assert p.slave_path.startswith("/dev/pts/") and os.path.exists(link)
    p.close()
    assert not os.path.lexists(link)
    p.close()                                             # idempotent
    with pytest.raises(ValueError):
        p.write(b"x")


def test_stale_symlink_is_replaced_and_a_file_is_not(tmp_path):
    link = tmp_path / "bis"
    os.symlink("/dev/pts/999999", link)                  # left by a dead rig
    with PtyPort(link) as p:
        assert os.readlink(link) == p.slave_path
    assert not os.path.lexists(link)
    regular = tmp_path / "data"
    regular.write_text("keep me")
    with pytest.raises(FileExistsError, match="not a symlink"):
        PtyPort(regular)
    assert regular.read_text() == "keep me"


def test_close_leaves_a_link_taken_over_by_another_port(tmp_path):
    link = tmp_path / "bis"
    first = PtyPort(link)
    second = PtyPort(link)
    first.close()
    assert os.readlink(link) == second.slave_path
    second.close()
    assert not os.path.lexists(link)


# -- byte-exact both ways -----------------------------------------------------------------------
def test_pyserial_client_and_device_exchange_every_byte_value(port):
    with serial.Serial(str(port.link_path), 57600, timeout=1) as client:
        payload = ALL_BYTES * 4 + b"\r\n\n\r\x03\x11\x13\x00\x7f"
        assert port.write(payload) == len(payload)
        assert client.read(len(payload)) == payload
        client.write(payload[::-1])
        assert read_exactly(port, len(payload)) == payload[::-1]
        assert port.read_available() == b""               # nothing echoed, nothing extra


def test_raw_mode_without_client_settings(port):
    fd = open_raw_client(port.link_path)
    try:
        special = b"\r\n\x03\x04\x11\x13\x1a\x7f\x00\xff"
        port.write(special)
        assert client_read(fd) == special                 # no ONLCR/ICRNL, no signals
        os.write(fd, special + ALL_BYTES)
        assert read_exactly(port, len(special) + 256) == special + ALL_BYTES
        assert client_read(fd, 0.05) == b""               # the device's input was not echoed
        assert port.read_available() == b""               # nor its output echoed back to it
    finally:
        os.close(fd)


# -- no reader, slow reader ---------------------------------------------------------------------------
def test_ten_megabytes_without_a_reader_neither_block_nor_grow(port):
    chunk = b"x" * 4096
    tracemalloc.start()
    started = time.monotonic()
    for _ in range(TEN_MB // len(chunk)):
        port.write(chunk)
    elapsed = time.monotonic() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert elapsed < 5.0
    assert peak < 256 * 1024
    assert port.stats.dropped_no_reader_bytes == TEN_MB and port.stats.bytes_written == 0
    assert port.pending_bytes == 0 and not port.attached
    fd = open_raw_client(port.link_path)                  # a reader now: nothing stale
    try:
        assert client_read(fd, 0.05) == b""
        port.write(b"fresh")
        assert client_read(fd) == b"fresh"
    finally:
        os.close(fd)


def test_reader_that_does_not_read_is_bounded(tmp_path):
    with PtyPort(tmp_path / "bis", max_pending_bytes=2048) as p, \
            serial.Serial(str(p.link_path), 9600, timeout=0.2) as client:
        frame = bytes(range(200))
        tracemalloc.start()
        for _ in range(TEN_MB // len(frame) // 20):        # 0.5 MB in 200-byte frames
            p.write(frame)
            assert p.pending_bytes <= 2048
        for _ in range(20):                                # and 9.5 MB in big writes
            p.write(b"\xaa" * (TEN_MB // 20))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < 2 * (TEN_MB // 20) + 512 * 1024      # the caller's chunk, not a backlog
        assert p.stats.dropped_overflow_bytes > 0
        assert p.stats.bytes_written < 1024 * 1024         # the kernel's queue is small
        got = drain(client)
        assert 0 < len(got) <= p.stats.bytes_written
        waiting = p.pending_bytes
        p.write(b"after")                                  # drained: data flows again,
        rest = drain(client)                               # what waited in the port first
        assert rest.endswith(b"after") and len(rest) == waiting + 5
        delivered = got + rest[:-5]
        # the first frames, whole and in order; the rest dropped whole, not cut
        assert len(delivered) % len(frame) == 0
        assert delivered == frame * (len(delivered) // len(frame))


# -- readers that come and go -------------------------------------------------------------------------
def test_reader_reopening_gets_fresh_data_and_the_device_keeps_going(port):
    a = open_raw_client(port.link_path)
    port.write(b"one")
    assert client_read(a) == b"one"
    port.write(b"left unread")
    os.write(a, b"bye")
    os.close(a)
    port.write(b"nobody hears this")                      # notices the hang-up, drops
    assert read_exactly(port, 3) == b"bye"                # what it wrote before closing
    assert not port.attached
    b = open_raw_client(port.link_path)
    try:
        assert client_read(b, 0.05) == b""                # no stale "left unread"
        port.write(b"two")
        assert client_read(b) == b"two"
    finally:
        os.close(b)
    port.service()                                        # a device loop's next call
    with serial.Serial(str(port.link_path), 57600, timeout=1) as c:
        for i in range(3):
            port.write(b"frame%d" % i)
            assert c.read(6) == b"frame%d" % i
    port.write(b"x")
    s = port.stats
    assert (s.attaches, s.detaches) == (3, 3)
    assert s.dropped_no_reader_bytes >= len(b"nobody hears this") + 1


def test_select_does_not_spin_without_a_reader(port):
    sel = selectors.DefaultSelector()
    sel.register(port.fileno(), selectors.EVENT_READ)
    try:
        assert sel.select(0.05) == []                     # no reader yet: quiet
        fd = open_raw_client(port.link_path)
        port.write(b"hi")
        os.write(fd, b"cmd")
        assert sel.select(1.0)                            # host input wakes the device
        assert port.read_available() == b"cmd"
        os.close(fd)
        assert sel.select(1.0)                            # the hang-up wakes it once
        assert port.read_available() == b""
        assert sel.select(0.05) == []                     # ... and then it is quiet again
        assert not port.attached
    finally:
        sel.close()


# -- capture ----------------------------------------------------------------------------------------
def test_capture_records_what_the_device_sent_and_received(tmp_path):
    tx, rx = tmp_path / "bis-tx.bin", tmp_path / "bis-rx.bin"
    with PtyPort(tmp_path / "bis", capture_path=tx, capture_rx_path=rx) as p:
        p.write(b"\x00before reader|")                    # dropped on the line, still captured
        with serial.Serial(str(p.link_path), 9600, timeout=1) as client:
            p.write(ALL_BYTES)
            assert client.read(256) == ALL_BYTES
            client.write(b"U" + ALL_BYTES)
            assert read_exactly(p, 257) == b"U" + ALL_BYTES
            assert tx.read_bytes() == b"\x00before reader|" + ALL_BYTES   # flushed as written
            assert rx.read_bytes() == b"U" + ALL_BYTES


def test_bad_configuration(tmp_path):
    with pytest.raises(ValueError, match="max_pending_bytes"):
        PtyPort(tmp_path / "bis", max_pending_bytes=-1)
    assert not os.path.lexists(tmp_path / "bis")
