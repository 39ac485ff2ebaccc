"""Bytes at the pace of a serial line: 10 bits a byte (8N1) at the line's baud rate.

A `LinePacer` says how many of the bytes a port holds for the line have
crossed it by now, so the port hands the host a 142-byte PROCESSED_VARS frame
at 57600 baud over 24.5 ms, as a real line would, not in one piece. It never
sleeps and never blocks: the port writes what is due (a few bytes at a time)
and the event loop wakes it again `due_in()` seconds later (emulators/rig.py,
`_serve`). A byte is handed over as its transmission begins (the first byte of
a burst at once, byte i at t0 + i x 10 / baud), so the last byte of a frame of
n bytes arrives (n - 1) x 10 / baud after the first; the bytes arrive in
pieces of about a millisecond of line time (the event loop's wake-up grain),
never faster than the line rate on average.

Which clock: the pacing is in wall time, `speed` simulated seconds per wall
second (line time is simulation time, so at realtime speed S a byte takes
10 / baud / S wall seconds; the wall clock is speed 1). Lockstep has no pacer
at all: the rig's instants are simulation time, and wall-time pacing would cap
a session at about 40 x (a 142-byte frame every simulated second is 24.5 ms of
wall time); there the bytes of an instant cross the line within it.
"""
from __future__ import annotations

import math
import time

BITS_PER_BYTE = 10               # 8N1: start bit, 8 data bits, stop bit
WAKE_GRAIN_S = 0.001             # wall: the event loop's wait is rounded up to whole ms anyway


class LinePacer:
    """The line-rate budget of one direction of a serial line (device to host)."""
    __slots__ = ("baud", "speed", "byte_s", "_clock", "_t0", "_sent", "_piece")

    def __init__(self, baud: int, speed: float = 1.0, clock=time.monotonic):
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"baud must be a positive integer, got {baud!r}")
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        self.baud = baud
        self.speed = float(speed)
        self.byte_s = BITS_PER_BYTE / baud / self.speed     # wall seconds a byte takes
        self._clock = clock
        self._t0: float | None = None    # when the burst now on the line began (None: line idle)
        self._sent = 0                   # bytes of that burst handed over
        # wake up for a piece of about WAKE_GRAIN_S of line time, not for every byte
        self._piece = max(1, int(WAKE_GRAIN_S / self.byte_s))

    def allowance(self, waiting: int) -> int:
        """How many of the `waiting` bytes may go to the host now (0 .. waiting)."""
        if waiting <= 0:
            return 0
        now = self._clock()
        if self._t0 is None:             # the line was idle: this burst starts now
            self._t0, self._sent = now, 0
        crossed = int((now - self._t0) / self.byte_s + 1e-6) + 1 - self._sent   # 1e-6: float noise
        return max(0, min(waiting, crossed))

    def sent(self, n: int, left: int) -> None:
        """`n` bytes were handed over; `left` still wait (0: the line goes idle)."""
        self._sent += n
        if left <= 0:
            self._t0 = None

    def reset(self) -> None:
        """The waiting bytes were dropped: the line is idle."""
        self._t0 = None

    def due_in(self, waiting: int) -> float | None:
        """Wall seconds until the next piece of the `waiting` bytes may go (None: nothing waits)."""
        if waiting <= 0:
            return None
        if self._t0 is None:
            return 0.0
        due = self._t0 + (self._sent + min(waiting, self._piece) - 1) * self.byte_s
        return max(0.0, due - self._clock())

    def line_time_s(self, n_bytes: int) -> float:
        """Wall seconds n bytes take on this line."""
        return n_bytes * self.byte_s

    def __repr__(self) -> str:
        return f"LinePacer({self.baud} baud, speed {self.speed:g})"


class PacedWrites:
    """The write side a device port shares (emulators/pty_port.py PtyPort,
    emulators/serial_device.py SerialDevicePort): what the line (a pacer) or the
    reader's kernel queue will not take yet waits in `_pending`, at most
    `max_pending_bytes`; a write that does not fit is dropped whole, counted in
    `stats.dropped_overflow_bytes` / `dropped_writes`. The port provides `_pending`
    (a bytearray), `max_pending_bytes`, `pacer` (a LinePacer or None), `stats` and
    `_os_write(data) -> bytes written` (never blocking)."""

    _queue_full = False      # the last paced write met a full kernel queue

    def _queue_write(self, data: bytes) -> int:
        """Send or queue `data`; the bytes accepted (0: dropped whole)."""
        if self._pending:
            if len(self._pending) + len(data) > self.max_pending_bytes:
                self._drop_overflow(len(data))
                return 0
            self._pending += data
            self._flush_pending()
            return len(data)
        sent = self._line_write(data)
        rest = len(data) - sent
        if rest == 0:
            return sent
        if rest <= self.max_pending_bytes:
            self._pending += data[sent:]
            return len(data)
        self._drop_overflow(rest)
        if self.pacer is not None:
            self.pacer.reset()
        return sent

    def _drop_overflow(self, n: int) -> None:
        self.stats.dropped_overflow_bytes += n
        self.stats.dropped_writes += 1

    def _line_write(self, data) -> int:
        """Write what the line has carried by now (all of it without a pacer)."""
        pacer = self.pacer
        if pacer is None:
            return self._os_write(data)
        n = pacer.allowance(len(data))
        sent = self._os_write(data[:n]) if n else 0
        pacer.sent(sent, len(data) - sent)
        self._queue_full = sent < n
        return sent

    def _flush_pending(self) -> None:
        n = self._line_write(self._pending)
        del self._pending[:n]

    def tx_due_s(self) -> float | None:
        """Wall seconds until the pacer lets the next piece of the pending bytes go (0: now;
        None: nothing waits for the line, or no pacer). Bytes that wait for a slow reader
        have no due time (the event loop would spin on them): they go at the port's next
        call, as without a pacer."""
        if self.pacer is None or not self._pending or self._queue_full:
            return None
        return self.pacer.due_in(len(self._pending))

    @property
    def pending_bytes(self) -> int:
        """Bytes waiting in the port for the line (a pacer) or a slow reader (never above
        max_pending_bytes)."""
        return len(self._pending)
