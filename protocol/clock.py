"""One clock for every participant: "now" and "wait for input until t".

    clock = join_clock(endpoints.get("clock"), name="controller")   # None: the wall clock
    bis = clock.channel("bis")                 # counts what this end writes and reads
    clock.watch(bis, fd, drain)                # drain(): read what is there (counting), True if any
    ...
    clock.now()                                # simulation seconds
    clock.wait(deadline_s)                     # True: input was drained; False: deadline_s reached
    clock.wait(deadline_s, idle_work=log.flush)   # work that may run while the clock moves on

Every timer of a participant (reply timeouts, keep-alives, heartbeats, hold and
fallback) is a deadline on this clock, so its code is the same in front of a
real device (WallClock), beside a realtime rig (RealtimeClock) and in lockstep
(LockstepClock). See ../shared/DESIGN.md, "Time", and protocol/spec/clock.md.

While a participant waits, the clock drains every watched channel (the drain
callbacks read into the drivers' own buffers), so input on one device never
stalls time for another (an Asena driver waiting for a reply while a BIS
sample arrives). Counts are kept by the drivers' port layers: `channel.written`
and `channel.read` in bytes (serial) or frames (CAN).

Lockstep, participant side: `wait` tells the clock Idle(deadline, counts) and
blocks; the clock grants time only when every participant is idle and every
channel drained. A Time message always comes before the instant's device
outputs (a local stream socket delivers in the sender's order, before the rig
touches a device; the socket is read whenever a device is, since one poll may
see a device's byte and miss the Time before it), and Outputs after them with
the counts written to us, so a participant acts on an instant only once all of
its outputs are read: the same record on an idle or a loaded machine. `reply_expected=True` (a driver waiting
for a reply that comes within the instant) delays the Idle by a short poll: the
record does not depend on it, only the number of messages.
"""
from __future__ import annotations

import math
import select
import socket
import struct
import time

from protocol import clock_channel as cc

REPLY_GRACE_S = 0.002        # wall: a reply wait polls this long before telling the clock it is idle
IDLE_SPIN_S = 0.002          # wall: lockstep, once idle: poll this long before sleeping (the next
                             # instant usually comes within it; waking an idle CPU costs ~0.1 ms)
SPIN_BACKOFF = 20            # waits without spinning after a spin that found nothing
OUTPUTS_WAIT_S = 5.0         # wall: how long the instant's announced outputs may take to be readable
JOIN_TIMEOUT_S = 10.0        # wall: Hello -> Welcome
POLL_SLICE_S = 0.01          # wall: channels without a file descriptor are polled this often
_RECV_BYTES = 65536


class ClockError(Exception):
    """The clock refused what this participant said (an Error message), or cannot be joined."""


class ClockLost(ClockError):
    """The clock channel closed: the rig has gone."""


class Channel:
    """One device channel as this participant sees it: what it wrote and read, in bytes
    (a serial line) or frames (CAN), since it last opened it."""
    __slots__ = ("name", "written", "read", "fd", "drain", "_wire_name")

    def __init__(self, name: str):
        self.name = name
        self.written = 0
        self.read = 0
        self.fd: int | None = None
        self.drain = None
        self._wire_name = cc._name(name)

    def __repr__(self) -> str:
        return f"Channel({self.name!r}, written={self.written}, read={self.read})"


class _Clock:
    """What the three clocks share: channels, their drains, polling them."""
    mode = "wall"
    speed = 1.0

    def __init__(self):
        self._channels: dict[str, Channel] = {}
        self._watched: list[Channel] = []
        self._poll = select.poll()
        self._fd_channel: dict[int, Channel] = {}
        self._unpolled: list[Channel] = []      # watched without a file descriptor

    def channel(self, name: str) -> Channel:
        ch = self._channels.get(name)
        if ch is None:
            ch = self._channels[name] = Channel(name)
        return ch

    def watch(self, channel: Channel, fd: int | None, drain) -> None:
        """The channel is open on fd (None: no descriptor, polled); drain() reads what is
        there without blocking, counting it, and says whether it got anything."""
        self.unwatch(channel, announce=False)
        channel.fd, channel.drain = fd, drain
        self._watched.append(channel)
        if fd is None:
            self._unpolled.append(channel)
        else:
            self._fd_channel[fd] = channel
            self._poll.register(fd, select.POLLIN)

    def unwatch(self, channel: Channel, announce: bool = True) -> None:
        if channel not in self._watched:
            return
        self._watched.remove(channel)
        if channel.fd is None:
            self._unpolled.remove(channel)
        elif self._fd_channel.get(channel.fd) is channel:
            del self._fd_channel[channel.fd]
            try:
                self._poll.unregister(channel.fd)
            except (KeyError, ValueError):
                pass
        channel.fd = channel.drain = None

    def _drain_fds(self, events) -> bool:
        got = False
        for fd, _ in events:
            ch = self._fd_channel.get(fd)
            if ch is not None and ch.drain is not None and ch.drain():
                got = True
        return got

    def _drain_unpolled(self) -> bool:
        got = False
        for ch in tuple(self._unpolled):
            if ch.drain is not None and ch.drain():
                got = True
        return got

    def _poll_ms(self, timeout_s: float | None) -> float | None:
        if self._unpolled:
            timeout_s = POLL_SLICE_S if timeout_s is None else min(timeout_s, POLL_SLICE_S)
        return None if timeout_s is None else max(0.0, timeout_s) * 1000.0

    def _timed_wait(self, until_s: float, idle_work) -> bool:
        """Wait on the local monotonic clock (wall, realtime) until until_s or input."""
        if idle_work is not None:
            idle_work()
        while True:
            if self.drain_now():
                return True
            left = until_s - self.now()
            if left <= 0:
                return False
            events = self._poll.poll(self._poll_ms(left / self.speed if math.isfinite(left) else None))
            self._clock_events(events)
            if self._drain_fds(events) or self._drain_unpolled():
                return True

    def _clock_events(self, events) -> None:
        """Messages of the clock channel among the events (a joined clock's)."""

    def drain_now(self) -> bool:
        """Read whatever every watched channel holds now, without waiting."""
        return self._drain_fds(self._poll.poll(0)) | self._drain_unpolled()

    def close(self) -> None:
        pass


class WallClock(_Clock):
    """In front of real devices: the local monotonic clock, 0 when it was made."""
    mode = "wall"

    def __init__(self, monotonic=time.monotonic):
        super().__init__()
        self._mono = monotonic
        self._start = monotonic()

    def now(self) -> float:
        return self._mono() - self._start

    def wait(self, until_s: float, reply_expected: bool = False, idle_work=None) -> bool:
        return self._timed_wait(until_s, idle_work)


class _Joined(_Clock):
    """A clock learnt from the clock channel (a local stream socket)."""

    def __init__(self, sock: socket.socket, welcome: cc.Welcome, decoder: cc.ClockDecoder, backlog: list):
        super().__init__()
        self._sock = sock
        self._decoder = decoder
        self._backlog = backlog                 # messages that came with the Welcome
        self.welcome = welcome
        self.speed = welcome.speed
        self.tick_s = welcome.tick_s
        self._now = welcome.now_s
        self._sock_fd = sock.fileno()
        self._poll.register(self._sock_fd, select.POLLIN)
        self.errors: list[str] = []

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except OSError as error:
            raise ClockLost(f"the clock channel failed: {error}") from error

    def _messages(self) -> list:
        """What the clock sent (non-blocking); ClockLost at EOF."""
        out, self._backlog = self._backlog, []
        try:
            data = self._sock.recv(_RECV_BYTES, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return out
        except OSError as error:
            raise ClockLost(f"the clock channel failed: {error}") from error
        if not data:
            raise ClockLost("the clock channel closed (the rig has gone)")
        for message in self._decoder.feed(data):
            if isinstance(message, cc.Error):
                raise ClockError(f"the clock refused: {cc.ERROR_NAMES.get(message.code, message.code)}: "
                                 f"{message.text}")
            if isinstance(message, cc.Invalid):
                raise ClockError(f"the clock sent what is not a message: {message.reason}")
            out.append(message)
        return out

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass


class RealtimeClock(_Joined):
    """Beside a realtime rig: epoch and speed from the clock channel, then the local
    monotonic clock; each Time re-anchors it (never backwards)."""
    mode = "realtime"

    def __init__(self, sock, welcome, decoder, backlog, monotonic=time.monotonic):
        super().__init__(sock, welcome, decoder, backlog)
        self._mono = monotonic
        self._anchor = (welcome.now_s, monotonic())
        self._last = welcome.now_s

    def now(self) -> float:
        t_s, mono = self._anchor
        now = t_s + (self._mono() - mono) * self.speed
        if now < self._last:
            return self._last
        self._last = now
        return now

    def _take_messages(self) -> None:
        for message in self._messages():
            if isinstance(message, cc.Time):
                self._anchor = (message.now_s, self._mono())

    def _clock_events(self, events) -> None:
        if any(fd == self._sock_fd for fd, _ in events):
            self._take_messages()

    def wait(self, until_s: float, reply_expected: bool = False, idle_work=None) -> bool:
        self._take_messages()
        return self._timed_wait(until_s, idle_work)


class LockstepClock(_Joined):
    """In lockstep: time moves only when the clock grants it (see the module's docstring)."""
    mode = "lockstep"
    _IDLE_HEAD = struct.Struct("<BBHdB")

    def __init__(self, sock, welcome, decoder, backlog):
        super().__init__(sock, welcome, decoder, backlog)
        self._awaiting = False                  # a Time came: its Outputs not yet
        self._targets = None                    # from Outputs: counts to read before acting
        self._told = None                       # (until, counts) of the last Idle sent
        self._spin_misses = 0                   # waits left without spinning (see _events)
        self.instants = 0

    def now(self) -> float:
        return self._now

    def watch(self, channel: Channel, fd, drain) -> None:
        super().watch(channel, fd, drain)
        channel.written = channel.read = 0
        self._send(cc.encode(cc.Open(channel.name)))

    def unwatch(self, channel: Channel, announce: bool = True) -> None:
        watched = channel in self._watched
        super().unwatch(channel, announce)
        if watched and announce:
            try:
                self._send(cc.encode(cc.Close(channel.name)))
            except ClockLost:       # the rig has gone: there is nobody to tell
                pass

    def _reads(self) -> int:
        return sum(ch.read for ch in self._watched)

    def _counts(self) -> tuple:
        return tuple((ch.written, ch.read) for ch in self._watched)

    def _idle(self, until_s: float) -> None:
        watched = self._watched
        parts = [b""]
        for ch in watched:
            parts.append(ch._wire_name)
            parts.append(cc._U64X2.pack(ch.written, ch.read))
        body = b"".join(parts)
        head = self._IDLE_HEAD.pack(cc.MAGIC, cc.IDLE, 9 + len(body), until_s, len(watched))
        self._send(head + body)
        self._told = (until_s, self._counts())

    def _take_messages(self) -> None:
        for message in self._messages():
            kind = type(message)
            if kind is cc.Time:
                self._now = message.now_s
                self._awaiting = True
                self.instants += 1
            elif kind is cc.Outputs:
                self._targets = message.counts
        if self._awaiting and self._targets is not None:
            self._read_outputs(self._targets)
            self._awaiting, self._targets = False, None

    def _read_outputs(self, targets) -> None:
        """Read every channel up to what the clock says it wrote to us in this instant."""
        deadline = None
        for name, written in targets:
            ch = self._channels.get(name)
            while ch is not None and ch.drain is not None and ch.read < written:
                if ch.drain():
                    continue
                if deadline is None:
                    deadline = time.monotonic() + OUTPUTS_WAIT_S
                left = deadline - time.monotonic()
                if left <= 0:
                    # announced but never readable (lost by the kernel?): act anyway; the
                    # barrier then waits on us and its hang guard names us
                    self.errors.append(f"{name}: {written - ch.read} announced units never arrived")
                    break
                if ch.fd is None:
                    time.sleep(min(POLL_SLICE_S, left))
                else:
                    select.select([ch.fd], [], [], left)

    def _spin(self, limit_s: float):
        """Poll (without sleeping) for up to limit_s of wall clock; the events, or () ."""
        poll = self._poll.poll
        end = time.perf_counter() + limit_s
        while True:
            events = poll(0)
            if events or time.perf_counter() >= end:
                return events

    def _events(self, spin_s: float, block: bool):
        """What is ready: polled for spin_s first when spinning pays (the other end answered
        within it the last time: on a machine shared with other work it rarely does, and
        spinning then only takes a CPU from it), then, if block, waiting for it."""
        if spin_s and self._spin_misses == 0:
            events = self._spin(spin_s)
            if events:
                return events
            self._spin_misses = SPIN_BACKOFF
        elif self._spin_misses:
            self._spin_misses -= 1
        return self._poll.poll(self._poll_ms(None) if block else 0)

    def _handle(self, events) -> bool:
        """The clock's messages first (a Time is queued before the new instant's first byte,
        so it is seen before them), then every channel; whether input came."""
        before = self._reads()
        if self._backlog or any(fd == self._sock_fd for fd, _ in events):
            self._take_messages()            # the instant's outputs may be read here
        got = self._drain_fds(events) | self._drain_unpolled()
        return got or self._reads() != before

    def wait(self, until_s: float, reply_expected: bool = False, idle_work=None) -> bool:
        if math.isnan(until_s):
            raise ValueError("wait: until_s is NaN")
        got = self._handle(self._poll.poll(0))
        told = False
        grace = reply_expected
        while True:
            if not self._awaiting:           # else what came waits for its instant's Outputs
                if got:
                    # Before acting on it, the socket once more: poll looks at its descriptors
                    # one after the other, so it can see a device's byte and miss the Time
                    # queued before it (measured: once in 20 000 instants). A read now finds
                    # that Time, and the input then waits for its instant's Outputs.
                    self._take_messages()
                    if self._awaiting:
                        continue
                    return True
                if self._now >= until_s:
                    return False
                if grace:                    # the reply comes within this instant: poll a moment
                    grace = False            # before telling the clock this end is idle
                    got = self._handle(self._events(REPLY_GRACE_S, block=False))
                    continue
                if not told or self._told != (until_s, self._counts()):
                    self._idle(until_s)      # (again when counts moved: another channel's input)
                    if not told and idle_work is not None:
                        idle_work()          # the clock knows this end is idle: time may move
                    told = True
            got |= self._handle(self._events(IDLE_SPIN_S, block=True))


def join_clock(address: str | None, name: str, timeout_s: float = JOIN_TIMEOUT_S):
    """The clock of the rig at `address` (the endpoints file's "clock": a socket path),
    or the wall clock when there is none (real devices)."""
    if not address:
        return WallClock()
    if not isinstance(address, str):
        raise ClockError(f"the clock's address must be a socket path, got {address!r}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(timeout_s)
        sock.connect(address)
        sock.sendall(cc.encode(cc.Hello(name)))
        decoder = cc.ClockDecoder()
        deadline = time.monotonic() + timeout_s
        messages: list = []
        while not messages:
            sock.settimeout(max(0.01, deadline - time.monotonic()))
            data = sock.recv(_RECV_BYTES)
            if not data:
                raise ClockLost(f"the clock at {address} closed before welcoming {name!r}")
            messages = decoder.feed(data)
        sock.settimeout(None)
        sock.setblocking(True)
    except OSError as error:
        sock.close()
        raise ClockError(f"cannot join the clock at {address}: {error}") from error
    except ClockError:
        sock.close()
        raise
    first, rest = messages[0], messages[1:]
    if isinstance(first, cc.Error):
        sock.close()
        raise ClockError(f"the clock at {address} refused {name!r}: {first.text}")
    if not isinstance(first, cc.Welcome):
        sock.close()
        raise ClockError(f"the clock at {address} answered {first!r}, not a Welcome")
    cls = LockstepClock if first.mode == "lockstep" else RealtimeClock
    return cls(sock, first, decoder, rest)
