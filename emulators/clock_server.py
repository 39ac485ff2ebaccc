"""The rig's side of the clock channel (protocol/spec/clock.md): who takes part, and
in lockstep the time-advance barrier.

    server = ClockServer(path, mode="lockstep", speed=1.0, tick_s=1.0,
                         channels={"bis": RigChannel("bis"), ...}, log=rig.event)
    server.register(selector)          # a face of the rig: service() reads the participants
    server.time(t_s)                   # an instant begins (before any device output of it)
    server.outputs()                   # lockstep: the instant's outputs are out, with counts
    server.ready(now_s)                # every participant idle after now_s and every channel drained
    server.next_wake_s()               # the earliest wake-up the participants asked for

The rig's own end of each device channel is a RigChannel whose `written` and
`read` its ports and its bus keep (bytes, frames). A participant's counts start
at its Open of a channel; the server notes the rig's counts then (the baseline),
so a channel is drained for a participant when it has read at least what the rig
wrote since, and the rig has read at least what it wrote. "At least": a
participant that reopens a port may read a few bytes the rig wrote before its
Open, which no later count can take back.

Bad input (garbage, a time in the past, an unknown channel, a message before
Hello) is answered with an Error naming what was wrong, written to the event log
with the participant's name, and otherwise ignored: the participant stays busy
(so the barrier waits on it and the hang guard names it), the rig goes on for the
others.
"""
from __future__ import annotations

import math
import os
import selectors
import socket
import time
from dataclasses import dataclass, field

from protocol import clock_channel as cc

_RECV_BYTES = 65536


@dataclass
class RigChannel:
    """The rig's end of a device channel: what it wrote and read (bytes or frames)."""
    name: str
    written: int = 0
    read: int = 0


@dataclass
class Participant:
    sock: socket.socket
    number: int
    name: str = ""                         # from Hello; "" until then
    decoder: cc.ClockDecoder = field(default_factory=cc.ClockDecoder)
    idle_until: float | None = None        # None: busy
    counts: dict = field(default_factory=dict)     # channel -> (written, read), from the last Idle
    base: dict = field(default_factory=dict)       # channel -> (rig written, rig read) at its Open
    needs_time: bool = False               # joined within the instant: its Time is still to come
    gone: set = field(default_factory=set)  # channels the rig closed under it, until its Close
    errors: int = 0

    @property
    def label(self) -> str:
        return f"{self.name or 'unnamed'} (participant {self.number})"


class HangGuard(RuntimeError):
    """A participant stayed connected without letting time move for too long."""


class ClockServer:
    def __init__(self, path: str | os.PathLike, *, mode: str, speed: float, tick_s: float,
                 channels: dict[str, RigChannel], log=None):
        if mode not in cc.MODES:
            raise ValueError(f"clock mode must be one of {', '.join(cc.MODES)}, got {mode!r}")
        self.path = str(path)
        self.mode = mode
        self.speed = speed
        self.tick_s = tick_s
        self.channels = channels
        self._log = log or (lambda kind, **fields: None)
        self.now_s = 0.0
        self.participants: dict[int, Participant] = {}   # by fd
        self._numbers = 0
        self._selector = None
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        self._listener.bind(self.path)
        self._listener.listen(8)
        self._listener.setblocking(False)
        self.stats = {"joined": 0, "left": 0, "errors": 0, "instants": 0}
        self._progress_wall = time.monotonic()

    # -- the rig's loop ------------------------------------------------------------------------
    def fds(self) -> list[int]:
        return [self._listener.fileno()]

    def register(self, selector: selectors.BaseSelector, data=None) -> None:
        """The listener (and each participant, as it joins) wake `selector` with `data`."""
        self._selector, self._data = selector, data if data is not None else self
        selector.register(self._listener, selectors.EVENT_READ, self._data)

    def publish(self, t_s: float) -> None:     # a face of the rig: nothing periodic
        pass

    def service(self, t_s: float) -> None:
        """Accept newcomers and handle what every participant sent (never blocks)."""
        self.now_s = t_s
        self._accept()
        for fd, p in list(self.participants.items()):
            try:
                data = p.sock.recv(_RECV_BYTES, socket.MSG_DONTWAIT)
            except BlockingIOError:
                continue
            except OSError as error:
                self._leave(p, f"its socket failed: {error}")
                continue
            if not data:
                self._leave(p, "it disconnected")
                continue
            self._progress_wall = time.monotonic()
            for message in p.decoder.feed(data):
                self._handle(p, message)

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            sock.setblocking(True)
            self._numbers += 1
            p = Participant(sock, self._numbers)
            self.participants[sock.fileno()] = p
            if self._selector is not None:
                self._selector.register(sock, selectors.EVENT_READ, self._data)

    def _leave(self, p: Participant, why: str) -> None:
        self.participants.pop(p.sock.fileno(), None)
        if self._selector is not None:
            try:
                self._selector.unregister(p.sock)
            except (KeyError, ValueError):
                pass
        try:
            p.sock.close()
        except OSError:
            pass
        self.stats["left"] += 1
        self._progress_wall = time.monotonic()
        if p.name:
            self._log("clock_left", participant=p.name, number=p.number, why=why)

    def _send(self, p: Participant, message_bytes: bytes) -> None:
        try:
            p.sock.sendall(message_bytes)
        except OSError as error:
            self._leave(p, f"sending to it failed: {error}")

    def _refuse(self, p: Participant, code: int, text: str) -> None:
        p.errors += 1
        self.stats["errors"] += 1
        self._log("clock_error", participant=p.label, error=cc.ERROR_NAMES.get(code, str(code)), detail=text)
        self._send(p, cc.encode(cc.Error(code, text)))

    def _handle(self, p: Participant, message) -> None:
        kind = type(message)
        if kind is cc.Invalid:
            self._refuse(p, cc.BAD_FRAME, f"{p.label} sent {message.reason}")
            return
        if not p.name:
            if kind is not cc.Hello:
                self._refuse(p, cc.NOT_JOINED, f"{p.label} sent {kind.__name__} before Hello")
                return
            if message.version != cc.VERSION:
                self._refuse(p, cc.BAD_VERSION, f"{message.name!r} speaks clock protocol version "
                                                f"{message.version}; this rig speaks {cc.VERSION}")
                return
            p.name = message.name
            p.needs_time = True
            self.stats["joined"] += 1
            self._send(p, cc.encode(cc.Welcome(self.mode, self.speed, self.now_s, self.tick_s, p.number,
                                               tuple(self.channels))))
            self._log("clock_joined", participant=p.name, number=p.number)
            return
        if kind is cc.Idle:
            t_wake = message.t_wake_s
            if not t_wake > self.now_s:
                self._refuse(p, cc.BAD_TIME, f"{p.label} is idle until t = {t_wake!r} s, "
                                             f"not after the current instant {self.now_s!r} s")
                return
            counts = {}
            for c in message.counts:
                if c.channel not in self.channels:
                    self._refuse(p, cc.UNKNOWN_CHANNEL, f"{p.label} counted channel {c.channel!r}; "
                                                        f"this rig has {', '.join(self.channels) or 'none'}")
                    return
                counts[c.channel] = (c.written, c.read)
            p.counts = counts
            p.idle_until = t_wake
        elif kind is cc.Open or kind is cc.Close:
            ch = self.channels.get(message.channel)
            if ch is None:
                self._refuse(p, cc.UNKNOWN_CHANNEL, f"{p.label} opened channel {message.channel!r}; "
                                                    f"this rig has {', '.join(self.channels) or 'none'}")
                return
            p.idle_until = None
            p.gone.discard(ch.name)
            if kind is cc.Open:
                p.base[ch.name] = (ch.written, ch.read)
                p.counts[ch.name] = (0, 0)
            else:
                p.base.pop(ch.name, None)
                p.counts.pop(ch.name, None)
        elif kind is cc.Hello:
            self._refuse(p, cc.BAD_FRAME, f"{p.label} said Hello twice")
        else:
            self._refuse(p, cc.BAD_FRAME, f"{p.label} sent {kind.__name__}, which only the clock sends")

    # -- time ----------------------------------------------------------------------------------
    def time(self, t_s: float, newcomers_only: bool = False) -> None:
        """An instant begins: Time to every participant, before any device output of it."""
        self.now_s = t_s
        data = cc.encode(cc.Time(t_s))
        for p in list(self.participants.values()):
            if p.name and (p.needs_time or not newcomers_only):
                p.needs_time = False
                if p.idle_until is not None and p.idle_until <= t_s:
                    p.idle_until = None          # its wake-up: busy until it says idle again
                self._send(p, data)
        if not newcomers_only:
            self.stats["instants"] += 1

    def outputs(self) -> None:
        """Lockstep: the instant's device outputs are out; each participant learns how much
        of each channel it opened it has to read before acting."""
        if self.mode != "lockstep":
            return
        channels = self.channels
        for p in list(self.participants.values()):
            if not p.name or p.needs_time:
                continue
            counts = tuple((name, channels[name].written - base[0]) for name, base in p.base.items())
            self._send(p, cc.encode(cc.Outputs(counts)))

    def channel_gone(self, name: str) -> None:
        """The rig closed its end of a channel (a device died): a participant that had it open
        counts as not drained until it has noticed and said Close (so it notices at the
        instant it happened, however fast it is)."""
        for p in self.participants.values():
            if name in p.base:
                p.gone.add(name)

    def _drained(self, p: Participant) -> bool:
        if p.gone:
            return False
        channels, counts = self.channels, p.counts
        for name, (base_w, base_r) in p.base.items():
            ch = channels[name]
            written, read = counts.get(name, (0, 0))
            if read < ch.written - base_w or ch.read - base_r < written:
                return False
        return True

    def blocking(self, now_s: float) -> list[str]:
        """Who keeps time from moving, and why (empty: nobody)."""
        out = []
        for p in self.participants.values():
            if not p.name:
                out.append(f"{p.label}: connected, no Hello yet")
            elif p.idle_until is None or p.idle_until <= now_s:
                out.append(f"{p.label}: busy (not idle)")
            elif p.gone:
                out.append(f"{p.label}: has not closed {', '.join(sorted(p.gone))}, which the rig closed")
            elif not self._drained(p):
                out.append(f"{p.label}: channels not drained ({self._describe_counts(p)})")
        return out

    def _describe_counts(self, p: Participant) -> str:
        parts = []
        for name, (base_w, base_r) in p.base.items():
            ch = self.channels[name]
            written, read = p.counts.get(name, (0, 0))
            parts.append(f"{name}: rig wrote {ch.written - base_w}, it read {read}; "
                         f"it wrote {written}, rig read {ch.read - base_r}")
        return "; ".join(parts)

    def ready(self, now_s: float) -> bool:
        """Lockstep: may time move past now_s? Every participant idle until after now_s
        and every channel drained."""
        for p in self.participants.values():
            if not p.name or p.idle_until is None or p.idle_until <= now_s or not self._drained(p):
                return False
        return True

    def next_wake_s(self) -> float:
        wakes = [p.idle_until for p in self.participants.values() if p.idle_until is not None]
        return min(wakes) if wakes else math.inf

    def quiet_wall_s(self) -> float:
        """Wall seconds since a participant last sent anything, joined or left."""
        return time.monotonic() - self._progress_wall

    def progressed(self) -> None:
        """The rig saw device input: the hang guard starts again."""
        self._progress_wall = time.monotonic()

    def close(self) -> None:
        for p in list(self.participants.values()):
            try:
                p.sock.close()
            except OSError:
                pass
        self.participants.clear()
        try:
            self._listener.close()
        finally:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
