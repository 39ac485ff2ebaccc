"""A serial port as the controller's drivers read and write it: through its file
descriptor where it has one (a tty: a pty, a USB adapter), else through pyserial.

    port = wrap(ser, channel)      # ser: an open pyserial port (timeout 0); channel: its counts
    data = port.read()             # what is there now, b"" if nothing (never waits)
    port.write(data, wait_s)       # False: the device would not take it within wait_s

Both raise OSError / serial.SerialException when the device has gone. The bytes
read and written are counted on `channel` (protocol.clock.Channel), which the
clock's lockstep barrier compares with the other end's counts; waiting for
input is the clock's (protocol/clock.py), not this module's. The one wait here
is a write's, for room in the port: the line's own time, so the wall clock.
"""
from __future__ import annotations

import os
import select
import time

import serial

READ_BYTES = 4096


class _Counts:
    """Where a port counts when nobody asked for counts."""
    __slots__ = ("written", "read")

    def __init__(self):
        self.written = self.read = 0


def wrap(ser, channel=None):
    channel = channel if channel is not None else _Counts()
    return FdPort(ser, channel) if FdPort.fits(ser) else PyserialPort(ser, channel)


def fileno(ser) -> int | None:
    """The port's descriptor for a poll loop, or None (a pyserial URL such as loop://)."""
    try:
        fd = ser.fileno()
    except (AttributeError, OSError, ValueError, NotImplementedError):
        return None
    return fd if isinstance(fd, int) else None


class FdPort:
    """A serial device (a tty: a pty, a USB adapter) read and written through its
    file descriptor: one poll, one read and one write per exchange (pyserial's
    wrappers add a select and an ioctl to each). Raises OSError / SerialException
    when the device has gone."""

    @staticmethod
    def fits(ser) -> bool:
        # pyserial's posix Serial itself (its fd non-blocking); not URL ports (loop://, socket://,
        # which have none) nor subclasses such as spy://, which must see every byte
        return type(ser) is serial.Serial and isinstance(getattr(ser, "fd", None), int)

    def __init__(self, ser, channel):
        self.fd = ser.fd
        self.channel = channel
        self._poll = select.poll()
        self._poll.register(self.fd, select.POLLIN)

    def read(self) -> bytes:
        """What has arrived, without waiting. (pyserial sets VMIN = 0, so a read of nothing
        returns b"": the poll tells "nothing yet" from a hang-up.)"""
        if not self._poll.poll(0):
            return b""
        try:
            data = os.read(self.fd, READ_BYTES)
        except BlockingIOError:
            return b""
        if not data:    # readable but nothing: the other end closed (as pyserial reports it)
            raise serial.SerialException("device reports readiness to read but returned no data "
                                         "(device disconnected?)")
        self.channel.read += len(data)
        return data

    def write(self, data: bytes, wait_s: float) -> bool:
        """All of `data`, or False if the device would not take it within wait_s."""
        deadline = time.monotonic() + wait_s
        view = memoryview(data)
        channel = self.channel
        while view:
            try:
                n = os.write(self.fd, view)
                channel.written += n
                view = view[n:]
            except BlockingIOError:
                left_ms = int((deadline - time.monotonic()) * 1000)
                if left_ms <= 0 or not select.select([], [self.fd], [], left_ms / 1000)[1]:
                    return False
        return True


class PyserialPort:
    """Any other pyserial port (a URL such as socket:// or loop://), through its API."""

    def __init__(self, ser, channel):
        self.ser = ser
        self.channel = channel

    def read(self) -> bytes:
        waiting = self.ser.in_waiting
        data = self.ser.read(waiting) if waiting else b""
        self.channel.read += len(data)
        return data

    def write(self, data: bytes, _wait_s: float) -> bool:
        self.ser.write(data)
        self.channel.written += len(data)
        return True
