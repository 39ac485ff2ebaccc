"""The loopback CAN segment: a hub speaking the socketcand protocol on 127.0.0.1.

For machines without SocketCAN (no vcan module): every process that needs the
bus opens stock python-can with ``interface="socketcand"`` on the hub, and the
hub forwards each frame a client sends to every *other* client in raw mode,
never back to its sender, as a CAN segment does.

What a client sees (as a socketcand daemon in front of one bus would show it):

    hub     < hi >
    client  < open can0 >             hub  < ok >   (another name: < error could not open bus >, closed)
    client  < rawmode >               hub  < ok >
    client  < send 123 2 1 F1 >       other clients in raw mode: < frame 123 1700000000.123456 01F1 >
    client  < send 1AAAAAAA 0 >       (8 hex digits = extended id; DLC 0..8; data bytes in hex)
    client  < sendrtr 123 2 >         other clients: < rtr 123 1700000000.123456 2 >
    client  < echo >                  hub  < echo >
    client  < bcmmode >               hub  < ok >   (the client stops receiving frames)
    anything else                     hub  < error unknown command >

As in socketcand, a malformed ``send`` (bad id, DLC above 8, byte count not
matching the DLC) is dropped without an answer, and bytes outside ``< ... >``
are discarded; both are counted. BCM-mode commands other than ``send``
(add, subscribe, filter, ...) are not implemented and get the unknown-command
error. Stock python-can sends a remote frame as ``< send ID DLC >`` with no
data bytes: socketcand (and so this hub) refuses it as malformed when DLC > 0
and passes it as a data frame when DLC = 0. After answering ``< rawmode >``
the hub holds that client's frames for 0.1 s (DEFAULT_HANDSHAKE_HOLD_S), since
python-can fails its handshake if a frame shares the read of that ``< ok >``.

Design: one selector, all sockets non-blocking. Each client has a
bounded outbound queue of lines: a client that does not read loses its own
frames (counted) and never stalls the hub or the others. Frames are stamped
by a clock the hub is given (``clock()`` in seconds, default ``time.time``)
once per batch read from a sender, so an embedding rig can stamp them with
simulation time.

Two ways to run it. ``start()``/``stop()``: the hub serves in a thread of its
own (``hil canbus``, tests). Embedded: ``open()``, then ``register(selector)``
puts its sockets into the embedding loop's selector, and each pass of that
loop calls ``flush()`` (queued lines go out, one send per client, and the log
is written), waits at most ``timeout()`` (a handshake hold ending), and
``service(ready)`` (accepts and reads); ``stop()`` closes it. Either way,
``local_port()`` gives an in-process node (the embedding rig's own frames):
what it sends is forwarded to the TCP clients and logged with no text or
socket in between, and it receives what the others send, never its own
frames (emulators/canbus_local.py wraps it as a python-can bus). Lines to raw clients are padded in front with blanks to 64
bytes, so python-can's 1024-byte reads end between frames (see
LINE_UNIT_BYTES). An optional candump ``.log`` tap (the format of
``candump -L`` and python-can's ``can.LogReader``) is written and flushed by
each ``flush()`` (an embedding loop may leave a pass's lines to the next one's:
``flush(log=False)``), and at ``stop()``.

Imports nothing of the project (and not python-can): only the standard library.
"""
from __future__ import annotations

import binascii
import ipaddress
import itertools
import os
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

DEFAULT_HOST = "127.0.0.1"
DEFAULT_CHANNEL = "can0"
DEFAULT_QUEUE_LIMIT_FRAMES = 10_000
# After `< rawmode >` is answered, frames for that client are held this long.
# python-can reads the `< ok >` with one recv() and compares it exactly: a frame
# arriving in the same read would make its handshake fail.
DEFAULT_HANDSHAKE_HOLD_S = 0.1
# Fixed kernel send buffer per client, so a client that stops reading reaches
# its (counted) queue limit after a bounded amount of kernel buffering.
DEFAULT_SNDBUF_BYTES = 64 * 1024

MAX_CHANNEL_CHARS = 16          # socketcand's limit on a bus name
MAX_COMMAND_BYTES = 512         # the longest legal command is about 45 bytes
RECV_BYTES = 64 * 1024
FLUSH_LINES = 1024              # lines joined per send() call
# Lines to raw clients are padded in front with blanks to this size (clients
# skip blanks between commands). python-can reads 1024 bytes at a time, a
# multiple of it, so its reads end right after a frame's '>', not inside a
# frame (it would log "Got incomplete message") nor in blanks after one (it
# would log "Bad data: No opening <").
LINE_UNIT_BYTES = 64

CAN_SFF_MASK = 0x7FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_ERR_FLAG = 0x20000000
CAN_ERR_BUSERROR = 0x00000080

NOBUS, BCM, RAW = "nobus", "bcm", "raw"

_OK = b"< ok >"
_UNKNOWN = b"< error unknown command >"
_NO_BUS = b"< error could not open bus >"
_QUICKACK = getattr(socket, "TCP_QUICKACK", None)


def python_can_config(port: int, host: str = DEFAULT_HOST, channel: str = DEFAULT_CHANNEL) -> dict:
    """The python-can configuration of a client of the hub: ``can.Bus(**config)``."""
    return {"interface": "socketcand", "host": host, "port": int(port), "channel": channel}


# --- wire format: pure functions (no sockets), so they can be tested alone ---

def split_commands(buf: bytes, max_len: int = MAX_COMMAND_BYTES) -> tuple[list[bytes], bytes, int]:
    """Cut ``buf`` into the bodies of its complete ``< ... >`` commands.

    Returns ``(bodies, rest, garbage)``: the text between each ``<`` and its
    ``>``, the unfinished tail to keep for the next read (starting at ``<``),
    and how many stretches of non-blank bytes outside any command, or commands
    longer than ``max_len``, were discarded.
    """
    bodies = []
    garbage = 0
    pieces = buf.split(b">")
    rest = pieces.pop()
    for piece in pieces:
        start = piece.find(b"<")
        if start < 0:
            garbage += 1
            continue
        if start and piece[:start].strip():
            garbage += 1
        if len(piece) - start > max_len:
            garbage += 1
            continue
        bodies.append(piece[start + 1:])
    start = rest.find(b"<")
    if start < 0:
        if rest.strip():
            garbage += 1
        return bodies, b"", garbage
    if start and rest[:start].strip():
        garbage += 1
    rest = rest[start:]
    if len(rest) > max_len:
        return bodies, b"", garbage + 1
    return bodies, rest, garbage


def parse_id(text: bytes) -> tuple[int, bool] | None:
    """A socketcand CAN id: 8 hex digits = extended (29 bit), 1 to 3 = standard (11 bit)."""
    try:
        can_id = int(text, 16)
    except ValueError:
        return None
    extended = len(text) == 8
    if not extended and len(text) > 3:
        return None
    if can_id < 0 or can_id > (CAN_EFF_MASK if extended else CAN_SFF_MASK):
        return None
    return can_id, extended


def parse_send(tokens: list[bytes]) -> tuple[int, bool, bytes] | None:
    """``[b"send", ID, DLC, b0, ...]`` -> ``(can_id, extended, data)``, or None if malformed."""
    if len(tokens) < 3:
        return None
    parsed = parse_id(tokens[1])
    if parsed is None:
        return None
    try:
        dlc = int(tokens[2])            # socketcand reads the DLC as decimal
        data = bytes([int(t, 16) for t in tokens[3:]])
    except ValueError:                  # not a number, or a byte outside 0..255
        return None
    if dlc > 8 or dlc != len(data):
        return None
    return parsed[0], parsed[1], data


def parse_sendrtr(tokens: list[bytes]) -> tuple[int, bool, int] | None:
    """``[b"sendrtr", ID, DLC]`` -> ``(can_id, extended, dlc)``, or None if malformed."""
    if len(tokens) != 3:
        return None
    parsed = parse_id(tokens[1])
    if parsed is None:
        return None
    try:
        dlc = int(tokens[2])
    except ValueError:
        return None
    if not 0 <= dlc <= 8:
        return None
    return parsed[0], parsed[1], dlc


def id_text(can_id: int, extended: bool) -> bytes:
    return b"%08X" % can_id if extended else b"%03X" % can_id


def stamp_text(t_s: float) -> bytes:
    return b"%.6f" % t_s


def frame_line(can_id: int, extended: bool, data: bytes, stamp: bytes) -> bytes:
    """``< frame ID SEC.USEC HEX >`` as socketcand sends it in raw mode.

    The data is one run of hex digits, and with no data there are two spaces
    before ``>``: python-can splits the body on single spaces and expects three
    fields.
    """
    return b"< frame %s %s %s >" % (id_text(can_id, extended), stamp, binascii.hexlify(data).upper())


def rtr_line(can_id: int, extended: bool, dlc: int, stamp: bytes) -> bytes:
    return b"< rtr %s %s %d >" % (id_text(can_id, extended), stamp, dlc)


def error_line(error_class: int, stamp: bytes) -> bytes:
    """An error frame as socketcand sends it; python-can reads it as ``is_error_frame``."""
    return b"< error %03X %s >" % (error_class & CAN_EFF_MASK, stamp)


def log_line(channel: bytes, can_id: int, extended: bool, data: bytes, stamp: bytes) -> bytes:
    """One line of a candump -L log: ``(1700000000.123456) can0 123#DEADBEEF``."""
    return b"(%s) %s %s#%s\n" % (stamp, channel, id_text(can_id, extended), binascii.hexlify(data).upper())


def log_rtr_line(channel: bytes, can_id: int, extended: bool, dlc: int, stamp: bytes) -> bytes:
    tail = b"R%d" % dlc if dlc else b"R"
    return b"(%s) %s %s#%s\n" % (stamp, channel, id_text(can_id, extended), tail)


def log_error_line(channel: bytes, error_class: int, data: bytes, stamp: bytes) -> bytes:
    can_id = CAN_ERR_FLAG | (error_class & CAN_EFF_MASK)
    return b"(%s) %s %08X#%s\n" % (stamp, channel, can_id, binascii.hexlify(data).upper())


def _lines(items: list[tuple], stamp: bytes) -> list[bytes]:
    """The raw-mode lines (padded) of frames as tuples (kind, id_or_class, extended, data_or_dlc)."""
    lines = []
    for kind, can_id, extended, value in items:
        if kind == "frame":
            line = frame_line(can_id, extended, value, stamp)
        elif kind == "rtr":
            line = rtr_line(can_id, extended, value, stamp)
        else:
            line = error_line(can_id, stamp)
        lines.append(line.rjust(LINE_UNIT_BYTES))
    return lines


def _log_lines(channel: bytes, items: list[tuple], stamp: bytes) -> list[bytes]:
    """The candump log lines of the same frames."""
    lines = []
    for kind, can_id, extended, value in items:
        if kind == "frame":
            lines.append(log_line(channel, can_id, extended, value, stamp))
        elif kind == "rtr":
            lines.append(log_rtr_line(channel, can_id, extended, value, stamp))
        else:
            lines.append(log_error_line(channel, can_id, value, stamp))
    return lines


# --- statistics ---

@dataclass(frozen=True)
class ClientStats:
    peer: str               # "127.0.0.1:PORT" of the client
    mode: str               # "nobus" (not opened yet), "bcm" or "raw" (receives frames)
    frames_in: int          # valid frames this client sent
    frames_out: int         # frames queued for this client
    frames_dropped: int     # frames lost because this client's queue was full
    malformed: int          # malformed commands and garbage from this client
    queued: int             # lines waiting in its queue now


@dataclass(frozen=True)
class HubStats:
    frames_in: int          # valid frames received from clients (plus injected ones)
    frames_out: int         # copies queued for receiving clients
    frames_dropped: int     # copies lost to full client queues
    malformed: int          # malformed commands and garbage, all clients
    clients: int            # connected now
    clients_total: int      # connections accepted since start
    per_client: tuple[ClientStats, ...]


class _Client:
    __slots__ = ("sock", "peer", "mode", "rbuf", "out", "hold_until", "want_write", "closed",
                 "frames_in", "frames_out", "frames_dropped", "malformed")

    def __init__(self, sock: socket.socket, peer: str):
        self.sock = sock
        self.peer = peer
        self.mode = NOBUS
        self.rbuf = b""
        self.out: deque[bytes] = deque()
        self.hold_until = 0.0
        self.want_write = False
        self.closed = False
        self.frames_in = self.frames_out = self.frames_dropped = self.malformed = 0

    def stats(self) -> ClientStats:
        return ClientStats(self.peer, self.mode, self.frames_in, self.frames_out,
                           self.frames_dropped, self.malformed, len(self.out))


class LocalPort:
    """A node inside the embedding process, on the segment like a raw-mode client.

    ``send_frame`` / ``send_rtr`` put a frame on the segment: every raw client
    (and every other local port) gets it, stamped and logged as if sent over
    TCP. ``rx`` holds what the others send, oldest first, as tuples
    ``(kind, can_id, extended, data_or_dlc, t_s)`` with kind ``"frame"``
    (data bytes), ``"rtr"`` (the DLC) or ``"error"`` (the error class as
    can_id, data bytes); it is bounded like a client's queue (the rest is
    dropped and counted). Made by ``CanHub.local_port()``. With the hub in its
    own thread, sends are handed to that thread and ``wait(timeout_s)`` blocks
    until rx has something; embedded, sends take effect at once (stamped by the
    hub's clock now) and nothing waits: the embedding loop serves the hub.
    """

    def __init__(self, hub: "CanHub", name: str):
        self._hub = hub
        self.name = name
        self.rx: deque[tuple] = deque()
        self.closed = False
        self.frames_in = self.frames_out = self.frames_dropped = 0
        self._ready = threading.Event()
        self._held: list[tuple] | None = None   # between hold() and release()

    def send_frame(self, can_id: int, data: bytes = b"", extended: bool | None = None) -> None:
        """A data frame (0..8 bytes); ValueError for an id or length no classic CAN frame has."""
        extended = _check_frame(can_id, extended, data)
        self._hub._local_send(self, ("frame", can_id, extended, bytes(data)))

    def send_rtr(self, can_id: int, dlc: int = 0, extended: bool | None = None) -> None:
        """A remote frame asking for ``dlc`` bytes (0..8)."""
        extended = _check_frame(can_id, extended, b"", dlc)
        self._hub._local_send(self, ("rtr", can_id, extended, dlc))

    def hold(self) -> None:
        """Embedded: keep what this port sends until ``release()``, which stamps and forwards it
        as one run, as the hub forwards the frames of one TCP read (the rig's frames of a tick are
        formatted in one pass, not one call each). What is sent and in which order is unchanged.
        Threaded, sends are handed over in runs anyway."""
        if self._held is None:
            self._held = []

    def release(self) -> None:
        held, self._held = self._held, None
        if held:
            self._hub._forward_items(held, self)

    def wait(self, timeout_s: float | None) -> bool:
        """Threaded hub: wait until rx has something (True) or timeout_s passes. Embedded: no wait."""
        if self.rx:
            return True
        if self._hub._thread is None or timeout_s == 0 or self.closed:
            return False
        self._ready.clear()
        if self.rx:
            return True
        self._ready.wait(timeout_s)
        return bool(self.rx)

    def close(self) -> None:
        """Leave the segment: nothing more is received or sent."""
        self._hub._local_close(self)

    def stats(self) -> ClientStats:
        return ClientStats(self.name, RAW, self.frames_in, self.frames_out, self.frames_dropped, 0, len(self.rx))


def _check_frame(can_id: int, extended: bool | None, data: bytes, dlc: int | None = None) -> bool:
    extended = can_id > CAN_SFF_MASK if extended is None else bool(extended)
    if not isinstance(can_id, int) or not 0 <= can_id <= (CAN_EFF_MASK if extended else CAN_SFF_MASK):
        raise ValueError(f"can_id: out of range for a {'29' if extended else '11'}-bit id: {can_id!r}")
    if len(data) > 8 or (dlc is not None and not (isinstance(dlc, int) and 0 <= dlc <= 8)):
        raise ValueError("data/dlc: a classic CAN frame has 0..8 bytes")
    return extended


_WAKEUP = object()


class CanHub:
    """A loopback CAN segment on TCP, speaking socketcand's raw mode.

    ``CanHub(port=0).start()`` listens on a free port (``.port``) and serves in
    a background thread until ``stop()``; it is also a context manager. Stock
    python-can clients connect with ``can.Bus(**hub.can_config)``. Embedded in
    another loop instead: ``open()``, ``register(selector)``, then per pass
    ``flush()``, ``selector.select(timeout())``, ``service(ready)`` (see the
    module docstring); ``stop()`` closes it.

    ``clock`` is called from the serving thread; ``queue_limit_frames`` bounds
    each client's outbound queue (lines beyond it are dropped and counted).
    With ``any_channel`` every bus name is accepted in ``< open NAME >``;
    otherwise only ``channel``, as socketcand accepts only its configured buses.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0, channel: str = DEFAULT_CHANNEL,
                 log_path: str | os.PathLike | None = None, clock: Callable[[], float] = time.time,
                 queue_limit_frames: int = DEFAULT_QUEUE_LIMIT_FRAMES, any_channel: bool = False,
                 handshake_hold_s: float = DEFAULT_HANDSHAKE_HOLD_S,
                 sndbuf_bytes: int | None = DEFAULT_SNDBUF_BYTES):
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise ValueError(f"host: the hub binds a loopback address only (e.g. 127.0.0.1), got {host!r}")
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: must be an integer 0..65535 (0 = pick a free one), got {port!r}")
        check_channel(channel)
        if not isinstance(queue_limit_frames, int) or queue_limit_frames < 1:
            raise ValueError(f"queue_limit_frames: must be a positive integer, got {queue_limit_frames!r}")
        if handshake_hold_s < 0:
            raise ValueError(f"handshake_hold_s: must be >= 0, got {handshake_hold_s!r}")
        if not callable(clock):
            raise ValueError("clock: must be a callable returning seconds")
        self.host = host
        self.channel = channel
        self.log_path = os.fspath(log_path) if log_path is not None else None
        self._requested_port = port
        self._clock = clock
        self._limit = queue_limit_frames
        self._any_channel = any_channel
        self._hold_s = handshake_hold_s
        self._sndbuf = sndbuf_bytes
        self._channel_b = channel.encode("ascii")
        self._port: int | None = None
        self._lock = threading.Lock()           # guards the client table against stats readers
        self._clients: dict[socket.socket, _Client] = {}
        self._receivers: set[_Client] = set()   # clients in raw mode
        self._dirty: set[_Client] = set()       # clients with lines to send
        self._locals: list[LocalPort] = []      # in-process nodes (local_port())
        self._injected: deque[tuple] = deque()  # frames from inject_*() and threaded local ports
        self._log_runs: list[tuple[list, bytes]] = []   # (frames, stamp) to log at the next flush
        self._log = None
        self._done = [0, 0, 0, 0]               # frames in/out/dropped, malformed of closed clients
        self._injected_count = 0
        self._clients_total = 0
        self._stopping = False
        self._opened = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self._sel: selectors.BaseSelector | None = None
        self._own_sel = False                   # True: the threaded mode's selector, closed with the hub
        self._listener_key = object()           # this hub's listener, in a shared selector
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None

    # --- life cycle ---

    def open(self) -> "CanHub":
        """Bind and open the log, serving nothing yet (embedded use). Raises OSError if it cannot."""
        if self._opened:
            raise RuntimeError("the hub is already open")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self.host, self._requested_port))
            listener.listen(64)
            listener.setblocking(False)
            if self.log_path is not None:
                self._log = open(self.log_path, "wb")
        except OSError:
            listener.close()
            raise
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._opened = True
        return self

    def register(self, selector: selectors.BaseSelector) -> None:
        """Embedded: the hub's sockets go into ``selector`` (their keys' data are the hub's own
        objects: pass the whole ready list to ``service``, it takes its keys and ignores the rest)."""
        if not self._opened or self._closed:
            raise RuntimeError("register() needs an open hub: call open() first")
        if self._sel is not None:
            raise RuntimeError("the hub is already registered in a selector")
        self._sel = selector
        selector.register(self._listener, selectors.EVENT_READ, self._listener_key)

    def start(self) -> "CanHub":
        """Bind, open the log, and serve in a background thread. Raises OSError if it cannot."""
        if self._thread is not None or self._opened:
            raise RuntimeError("the hub is already started")
        self.open()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.register(selectors.DefaultSelector())
        self._own_sel = True
        self._sel.register(self._wake_r, selectors.EVENT_READ, _WAKEUP)
        self._thread = threading.Thread(target=self._run, name=f"canbus:{self._port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving, close every connection, flush and close the log."""
        if self._thread is not None:
            self._stopping = True
            self._wake()
            self._thread.join(timeout_s)
        elif self._opened and not self._closed:
            try:
                self.flush()            # what is queued goes out if the sockets take it now
            finally:
                self._shutdown()

    def __enter__(self) -> "CanHub":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("the hub has no port before start()")
        return self._port

    @property
    def can_config(self) -> dict:
        """The python-can configuration dict of a client of this hub."""
        return python_can_config(self.port, self.host, self.channel)

    @property
    def running(self) -> bool:
        if self._thread is not None:
            return self._thread.is_alive()
        return self._opened and not self._closed

    @property
    def stats(self) -> HubStats:
        with self._lock:
            clients = list(self._clients.values())
            done = list(self._done)
            total = self._clients_total
            ports = list(self._locals)
        per = tuple(c.stats() for c in clients)
        per_local = tuple(p.stats() for p in ports)
        every = per + per_local
        return HubStats(
            frames_in=done[0] + self._injected_count + sum(c.frames_in for c in every),
            frames_out=done[1] + sum(c.frames_out for c in every),
            frames_dropped=done[2] + sum(c.frames_dropped for c in every),
            malformed=done[3] + sum(c.malformed for c in per),
            clients=len(per), clients_total=total, per_client=every)

    # --- frames from the embedding process ---

    def local_port(self, name: str = "local") -> LocalPort:
        """An in-process node on the segment (see LocalPort); from the serving thread, or before start()."""
        port = LocalPort(self, name)
        with self._lock:
            self._locals.append(port)
        return port

    def _local_send(self, port: LocalPort, item: tuple) -> None:
        if port.closed or self._closed:
            raise OSError("the local CAN port is closed")
        if self._thread is not None:    # the hub's thread stamps and forwards it
            self._injected.append(item + (port,))
            self._wake()
        elif port._held is not None:
            port._held.append(item)
        else:
            self._forward_items([item], port)

    def _local_close(self, port: LocalPort) -> None:
        port.closed = True
        port._ready.set()
        with self._lock:
            if port in self._locals:
                self._locals.remove(port)
                self._done[0] += port.frames_in
                self._done[1] += port.frames_out
                self._done[2] += port.frames_dropped

    def inject_frame(self, can_id: int, data: bytes = b"", extended: bool | None = None,
                     remote: bool = False, dlc: int | None = None) -> None:
        """Put a frame on the segment as if from a node with no connection: every raw client
        (and local port) gets it. Any thread; embedded, it goes out at the next flush()."""
        data = bytes(data)
        extended = _check_frame(can_id, extended, data, dlc)
        self._injected.append(("rtr", can_id, extended, len(data) if dlc is None else dlc, None) if remote
                              else ("frame", can_id, extended, data, None))
        self._wake()

    def inject_error_frame(self, error_class: int = CAN_ERR_BUSERROR, data: bytes = bytes(8)) -> None:
        """An error frame (socketcand ``< error CLASS SEC.USEC >``); python-can sees ``is_error_frame``."""
        self._injected.append(("error", error_class, True, bytes(data), None))
        self._wake()

    def _wake(self) -> None:
        if self._wake_w is None:
            return  # embedded, or not started: injected frames wait for the next flush
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass  # already woken (buffer full), or closed

    # --- the loop: a thread of its own, or the passes of an embedding loop ---

    def _run(self) -> None:
        sel = self._sel
        try:
            while not self._stopping:
                self.service(sel.select(self._hold_timeout()))
                self.flush()
        finally:
            self._shutdown()

    def timeout(self) -> float | None:
        """Embedded: the longest the loop may wait before the next pass (a handshake hold
        ending), None for no limit."""
        return self._hold_timeout() if self._dirty else None

    def service(self, ready) -> None:
        """Handle the hub's ready keys in ``ready`` (``selector.select()``'s list; other keys
        are ignored): accept connections, read commands, queue the frames for the others."""
        for key, mask in ready:
            what = key.data
            if what is self._listener_key:
                self._accept()
            elif what is _WAKEUP:
                self._drain_wakeup()
            elif type(what) is _Client and not what.closed and self._clients.get(key.fileobj) is what:
                try:
                    if mask & selectors.EVENT_READ:
                        self._read(what)
                    if mask & selectors.EVENT_WRITE and not what.closed:
                        self._flush(what)
                except Exception:  # a bug must cost one client, not the segment
                    what.malformed += 1
                    self._close(what)

    def flush(self, log: bool = True) -> None:
        """Send each client what is queued for it (one send per client, held clients excepted)
        and write the log; with log=False the log lines wait for the next flush (an embedding
        loop writes them once a pass, after its own frames went out)."""
        if self._injected:
            try:
                self._drain_injected()
            except Exception:  # e.g. the given clock failed: lose the injected frames only
                self._injected.clear()
        if self._dirty:
            self._flush_dirty()
        if log and self._log_runs:
            self._write_log()

    def _hold_timeout(self) -> float | None:
        held = [c.hold_until for c in self._dirty if c.hold_until]
        if not held:
            return None
        return max(0.0, min(held) - time.monotonic())

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. out of file descriptors: try again on the next event
                return
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if self._sndbuf:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
            except OSError:
                pass
            client = _Client(sock, f"{addr[0]}:{addr[1]}")
            with self._lock:
                self._clients[sock] = client
                self._clients_total += 1
            self._sel.register(sock, selectors.EVENT_READ, client)
            client.out.append(b"< hi >")
            self._flush(client)

    def _drain_wakeup(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError, OSError):
            pass

    def _drain_injected(self) -> None:
        """Injected frames and (threaded) local ports' frames, in the order they came, one stamp."""
        items: list[tuple] = []
        sender = None
        while self._injected:
            item = self._injected.popleft()
            if item[4] is not sender and items:   # a run from one sender is forwarded together
                self._forward_items(items, sender)
                items = []
            sender = item[4]
            items.append(item[:4])
        if items:
            self._forward_items(items, sender)

    def _forward_items(self, items: list[tuple], sender: LocalPort | None) -> None:
        """Frames as tuples (kind, id_or_class, extended, data_or_dlc) from a local port or
        injected (sender None): stamp, forward, log."""
        stamp = stamp_text(self._clock())
        if sender is None:
            self._injected_count += len(items)
        else:
            sender.frames_in += len(items)
        self._forward(items, sender, stamp)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(client)
            return
        if not data:
            self._close(client)
            return
        if _QUICKACK is not None:
            # As socketcand does: without it, delayed ACKs and the client's
            # Nagle algorithm can hold its next frame for tens of ms.
            try:
                client.sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
            except OSError:
                pass
        bodies, client.rbuf, garbage = split_commands(client.rbuf + data if client.rbuf else data)
        client.malformed += garbage
        items: list[tuple] = []
        stamp = None
        channel = self._channel_b
        for body in bodies:
            tokens = body.split()
            command = tokens[0] if tokens else b""
            if command == b"send" and client.mode != NOBUS:
                frame = parse_send(tokens)
                if frame is None:
                    client.malformed += 1   # socketcand: a syntax error, no answer
                    continue
                if stamp is None:
                    stamp = stamp_text(self._clock())
                items.append(("frame", *frame))
            elif command == b"sendrtr" and client.mode != NOBUS:
                frame = parse_sendrtr(tokens)
                if frame is None:
                    client.malformed += 1
                    continue
                if stamp is None:
                    stamp = stamp_text(self._clock())
                items.append(("rtr", *frame))
            elif command == b"echo" and len(tokens) == 1:
                self._reply(client, b"< echo >".rjust(LINE_UNIT_BYTES) if client.mode == RAW else b"< echo >")
            elif command == b"open" and client.mode == NOBUS and len(tokens) == 2:
                if self._any_channel or tokens[1] == channel:
                    client.mode = BCM
                    self._reply(client, _OK)
                else:  # socketcand answers and hangs up
                    self._reply(client, _NO_BUS)
                    self._flush(client)
                    self._close(client)
                    break
            elif command == b"rawmode" and client.mode != NOBUS and len(tokens) == 1:
                self._reply(client, _OK)
                if client.mode != RAW:
                    self._flush(client)  # the `< ok >` alone, before any frame
                    if client.closed:
                        break
                    client.mode = RAW
                    client.hold_until = time.monotonic() + self._hold_s if self._hold_s else 0.0
                    self._receivers.add(client)
            elif command == b"bcmmode" and client.mode != NOBUS and len(tokens) == 1:
                client.mode = BCM
                self._receivers.discard(client)
                self._reply(client, _OK)
            else:
                client.malformed += 1
                self._reply(client, _UNKNOWN)
        if items:
            client.frames_in += len(items)
            self._forward(items, client, stamp)

    def _reply(self, client: _Client, line: bytes) -> None:
        # A client that floods commands without reading loses answers, not memory.
        if len(client.out) < self._limit:
            client.out.append(line)
            if not client.want_write:
                self._dirty.add(client)

    def _forward(self, items: list[tuple], sender, stamp: bytes) -> None:
        """Frames as tuples (kind, id_or_class, extended, data_or_dlc), stamped `stamp`: to the
        local ports, to every raw client but the sender, and into the log."""
        if self._locals:
            # the time a socketcand client would read from the line's text
            self._deliver_local(items, float(stamp), sender)
        receivers = [client for client in self._receivers if client is not sender]
        if self._log is not None:
            self._log_runs.append((items, stamp))   # its text is made when written (flush)
        if not receivers:
            return      # the controller's frames usually reach the rig's local port alone
        lines = _lines(items, stamp)
        n = len(lines)
        limit = self._limit
        for client in receivers:
            room = limit - len(client.out)
            if room >= n:
                client.out.extend(lines)
                client.frames_out += n
            else:
                room = max(room, 0)
                if room:
                    client.out.extend(lines[:room])
                    client.frames_out += room
                client.frames_dropped += n - room
            if not client.want_write:  # else writability wakes us: no flush attempt per round
                self._dirty.add(client)

    def _deliver_local(self, items: list[tuple], t_s: float, sender) -> None:
        limit = self._limit
        threaded = self._thread is not None
        for port in self._locals:
            if port is sender or port.closed:
                continue
            room = max(limit - len(port.rx), 0)
            taken = items if room >= len(items) else items[:room]
            port.rx.extend(item + (t_s,) for item in taken)
            port.frames_out += len(taken)
            port.frames_dropped += len(items) - len(taken)
            if threaded and taken:
                port._ready.set()

    def _flush_dirty(self) -> None:
        if not self._dirty:
            return
        now = time.monotonic()
        for client in list(self._dirty):
            if client.closed:
                self._dirty.discard(client)
            elif client.hold_until:
                if client.hold_until <= now:
                    client.hold_until = 0.0
                    self._flush(client)
            else:
                self._flush(client)

    def _flush(self, client: _Client) -> None:
        """Send what the client's socket takes now; wait for writability for the rest."""
        out = client.out
        sock = client.sock
        while out:
            n = min(len(out), FLUSH_LINES)
            chunk = out[0] if n == 1 else b"".join(itertools.islice(out, n))
            try:
                sent = sock.send(chunk)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._close(client)
                return
            if sent == len(chunk):
                for _ in range(n):
                    out.popleft()
                continue
            while sent:
                head = out[0]
                if sent >= len(head):
                    sent -= len(head)
                    out.popleft()
                else:
                    out[0] = head[sent:]
                    sent = 0
            break
        # Done, or the socket is full and writability will wake us for the rest.
        self._dirty.discard(client)
        want_write = bool(out)
        if want_write != client.want_write:
            client.want_write = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self._sel.modify(sock, events, client)

    def _write_log(self) -> None:
        if self._log_runs:
            channel = self._channel_b
            try:
                self._log.write(b"".join(line for items, stamp in self._log_runs
                                         for line in _log_lines(channel, items, stamp)))
                self._log.flush()
            except (OSError, ValueError):
                pass  # a full disk must not stop the bus
            self._log_runs.clear()

    def _close(self, client: _Client) -> None:
        if client.closed:
            return
        client.closed = True
        try:
            self._sel.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        self._receivers.discard(client)
        self._dirty.discard(client)
        with self._lock:
            self._clients.pop(client.sock, None)
            self._done[0] += client.frames_in
            self._done[1] += client.frames_out
            self._done[2] += client.frames_dropped
            self._done[3] += client.malformed

    def _shutdown(self) -> None:
        self._closed = True
        for client in list(self._clients.values()):
            self._close(client)
        for port in list(self._locals):
            port.close()
        self._write_log()
        if self._sel is not None and not self._own_sel:   # the embedding loop's selector stays open
            try:
                self._sel.unregister(self._listener)
            except (KeyError, ValueError):
                pass
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        if self._own_sel:
            self._sel.close()
        if self._log is not None:
            self._log.close()


def check_channel(channel: str) -> str:
    """A socketcand bus name: 1 to 16 printable ASCII characters, no blanks or angle brackets."""
    if (not isinstance(channel, str) or not 1 <= len(channel) <= MAX_CHANNEL_CHARS
            or not channel.isascii() or not channel.isprintable()
            or any(c in channel for c in " <>")):
        raise ValueError(f"channel: a bus name of 1 to {MAX_CHANNEL_CHARS} printable ASCII characters "
                         f"without blanks or '<' '>' (e.g. can0), got {channel!r}")
    return channel
