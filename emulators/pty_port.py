"""The device end of a serial line, on a pseudo-terminal.

A `PtyPort` is what an emulated serial device (the BIS monitor, the Asena
pump) writes to and reads from. The host side is the pty's slave, published
under a stable symlink the caller chooses (`/tmp/hil-XXXX/bis -> /dev/pts/7`),
so a driver opens it as it would a real port:
`serial.Serial("/tmp/hil-XXXX/bis", 57600, timeout=1)` (a pty ignores the baud
rate, parity and flow control a client sets).

Both ends are in raw mode: no echo, no CR/LF translation, no special
characters (0x03, 0x11, 0x13, 0x7f ... pass as data); every byte value goes
through unchanged.

How Linux behaves (measured on kernel 6.18, see tests/test_pty_port.py), and
what this port does about it:

- Nobody has the slave open (no reader attached): reads on the master fail
  with EIO and poll() reports POLLHUP, *level-triggered*: a loop that selects
  on the master would spin. Writes on the master still succeed until about
  12 to 20 KiB are queued (the slave's 4 KiB line-discipline buffer plus the
  tty flip buffers; the exact figure depends on the write sizes), then fail
  with EAGAIN. Those bytes stay queued and the next opener reads them: stale
  data, which a real port never gives (a host that opens a real serial port
  receives what arrives on the wire after it opened, modulo a few bytes of
  UART FIFO; the kernel discards a real port's buffers when it closes).
- Termios settings of the slave survive a close and reopen as long as the
  master stays open, and so do the bytes a reader left unread when it closed.

So, to behave like a real line:

- While no reader is attached the port holds a slave fd of its own (the
  "hold"): the master never reports HUP, a select loop never spins, and what
  the device writes is dropped at once (counted in
  `stats.dropped_no_reader_bytes`), as bits sent on a real line with nobody
  listening are lost. Nothing reaches the kernel buffer.
- Attach is detected by a probe at every `write`, `read_available` and
  `service` call while detached: close the hold and poll the master; no HUP
  means someone else has the slave open (attached), HUP means nobody (reopen
  the hold). A probe is three cheap system calls.
- Detach is detected while attached by POLLHUP on the master (the rig's
  selector wakes on it; `read_available` sees EIO). The port then reopens the
  hold, puts the slave back in raw mode (a client may have changed it) and
  flushes the slave's input queue (`tcflush(TCIFLUSH)`), so the next opener
  gets only data written after it opened. Bytes the client wrote before it
  closed are still delivered to the device.
- Limit: a reader that closes and another that opens between two calls of
  this port is not seen as a detach; the newcomer may then get what its
  predecessor left unread (at most the kernel buffer). pyserial discards its
  input buffer when it opens a port, so pyserial clients never see it.

No blocking, bounded memory: a `write` never blocks. With a reader attached
that does not read, the kernel queue fills (the same 12 to 20 KiB), then up
to `max_pending_bytes` wait in the port and go out as the reader drains;
a write that does not fit is dropped whole (`stats.dropped_overflow_bytes`),
as a real host's receive buffer overruns and loses the newest bytes. Whole
frames are kept or lost; only a write larger than the whole room can be cut.

Line rate: with a `pacer` (emulators/line_pacing.py `LinePacer`; the rig
gives its ports one in realtime, none in lockstep) the bytes reach the host at
the line's pace, 10 bits a byte at the baud rate: a `write` hands over what
the line has carried by then (the first byte at once) and keeps the rest in
the pending bytes, which `service` pushes as it falls due; `tx_due_s()` says
when the next piece is due, for the caller's event loop. Without one, bytes
go out as fast as the reader takes them (tests, lockstep). The pending bytes
and their bound are the same for both reasons to wait (the line, a slow reader).

Capture: `capture_path` receives every byte the device wrote, delivered or
dropped (what a sniffer on the device's transmit line would record; it does
not depend on when readers come and go, so a lockstep run's capture is
reproducible); `capture_rx_path` every byte the device read. Both are raw,
appended and unbuffered (nothing is lost if the process dies).
"""
from __future__ import annotations

import errno
import os
import select
import termios
import tty
from dataclasses import dataclass
from pathlib import Path

from emulators.line_pacing import LinePacer, PacedWrites

DEFAULT_MAX_PENDING_BYTES = 4096
_READ_CHUNK = 65536


@dataclass
class PtyStats:
    bytes_written: int = 0             # accepted by the kernel for the reader
    bytes_read: int = 0
    dropped_no_reader_bytes: int = 0   # written while nobody had the port open
    dropped_overflow_bytes: int = 0    # a reader attached but not reading fast enough
    dropped_writes: int = 0            # write calls dropped (whole or in part)
    attaches: int = 0                  # readers seen opening the port
    detaches: int = 0                  # readers seen closing it
    stale_flushes: int = 0             # times the slave's input queue was flushed at detach


class PtyCounts:
    """A port's bytes written (accepted by the kernel) and read, under a channel name: the
    rig's end of a device channel as the clock's barrier counts it."""
    __slots__ = ("name", "_stats")

    def __init__(self, name: str, stats: PtyStats):
        self.name, self._stats = name, stats

    @property
    def written(self) -> int:
        return self._stats.bytes_written

    @property
    def read(self) -> int:
        return self._stats.bytes_read


def _set_raw(fd: int) -> None:
    tty.setraw(fd, termios.TCSANOW)
    attrs = termios.tcgetattr(fd)
    attrs[2] |= termios.CLOCAL | termios.CREAD  # no modem control lines on a pty
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


class PtyPort(PacedWrites):
    """One serial device end: `write`, `read_available`, `fileno`, `close`."""

    def __init__(self, link_path: str | os.PathLike, *, capture_path: str | os.PathLike | None = None,
                 capture_rx_path: str | os.PathLike | None = None,
                 max_pending_bytes: int = DEFAULT_MAX_PENDING_BYTES, pacer: LinePacer | None = None):
        if not isinstance(max_pending_bytes, int) or max_pending_bytes < 0:
            raise ValueError(f"max_pending_bytes must be an integer >= 0, got {max_pending_bytes!r}")
        self.link_path = Path(link_path)
        self.max_pending_bytes = max_pending_bytes
        self.pacer = pacer
        self.stats = PtyStats()
        self._pending = bytearray()
        self._closed = False
        self._tx_capture = self._rx_capture = None
        master, slave = os.openpty()
        self._master = master
        self._poller = select.poll()      # one for the port's life: a HUP check at every call
        self._poller.register(master, select.POLLIN)
        self._hold: int | None = slave   # our own slave fd while nobody is attached
        try:
            self.slave_path = os.ttyname(slave)
            _set_raw(master)
            _set_raw(slave)
            os.set_blocking(master, False)
            os.set_blocking(slave, False)
            self._publish_link()
            if capture_path is not None:
                self._tx_capture = open(capture_path, "ab", buffering=0)
            if capture_rx_path is not None:
                self._rx_capture = open(capture_rx_path, "ab", buffering=0)
        except BaseException:
            self.close()
            raise

    # -- the symlink ---------------------------------------------------------------------
    def _publish_link(self) -> None:
        link = self.link_path
        if link.exists() or link.is_symlink():
            if not link.is_symlink():
                raise FileExistsError(f"link_path {str(link)!r} exists and is not a symlink; "
                                      "refusing to replace it")
        link.parent.mkdir(parents=True, exist_ok=True)
        # Create beside it and rename over it: a reader never finds the path missing
        # or pointing at a stale pts.
        tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(self.slave_path, tmp)
        os.replace(tmp, link)
        self._link_published = True

    def _remove_link(self) -> None:
        if not getattr(self, "_link_published", False):
            return
        self._link_published = False
        try:
            if os.readlink(self.link_path) == self.slave_path:
                os.unlink(self.link_path)   # only ours: another port may have taken the path
        except OSError:
            pass

    # -- attach / detach -----------------------------------------------------------------
    @property
    def attached(self) -> bool:
        """Whether a reader had the port open at the last check (see `service`)."""
        return self._hold is None and not self._closed

    def _master_hup(self) -> bool:
        return any(ev & select.POLLHUP for _, ev in self._poller.poll(0))

    def _open_hold(self) -> bool:
        try:
            fd = os.open(self.slave_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            # e.g. EBUSY: a client holds the port with TIOCEXCL; try again next time
            return False
        self._hold = fd
        return True

    def service(self) -> None:
        """Check attach/detach and push pending bytes; never blocks.

        `write` and `read_available` call it; a device may call it at each tick."""
        self._check_closed()
        if self._hold is not None:
            os.close(self._hold)
            self._hold = None
            if self._master_hup():          # nobody else has the slave open
                self._open_hold()
            else:
                self.stats.attaches += 1
        elif self._master_hup():
            self._detach()
        if self._pending and self._hold is None:
            self._flush_pending()

    def _detach(self) -> None:
        if not self._open_hold():
            return   # cannot hold the slave now; the next call tries again
        self.stats.detaches += 1
        self.stats.dropped_overflow_bytes += len(self._pending)
        self._pending.clear()
        if self.pacer is not None:
            self.pacer.reset()
        try:
            _set_raw(self._hold)                           # a client may have changed it
            termios.tcflush(self._hold, termios.TCIFLUSH)  # what the last reader left unread
            self.stats.stale_flushes += 1
        except termios.error:
            pass

    # -- I/O -----------------------------------------------------------------------------
    def counts(self, name: str) -> PtyCounts:
        return PtyCounts(name, self.stats)

    def fileno(self) -> int:
        """The master fd, for select/selectors (readable when the host wrote, or hung up)."""
        self._check_closed()
        return self._master

    def write(self, data: bytes) -> int:
        """Send `data` to the host; never blocks. Returns the bytes accepted (sent or
        queued); 0 when dropped (no reader, or the reader's buffer is full)."""
        self._check_closed()
        data = bytes(data)
        if not data:
            return 0
        try:
            return self._write(data)
        finally:
            # after the bytes are on their way: the host is not kept waiting for the file
            if self._tx_capture is not None:
                self._tx_capture.write(data)

    def _write(self, data: bytes) -> int:
        self.service()
        if self._hold is not None:
            self.stats.dropped_no_reader_bytes += len(data)
            self.stats.dropped_writes += 1
            return 0
        return self._queue_write(data)

    def _os_write(self, data) -> int:
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            return 0
        except OSError as e:
            if e.errno == errno.EIO:
                return 0
            raise
        self.stats.bytes_written += n
        return n

    def read_available(self, max_bytes: int = _READ_CHUNK) -> bytes:
        """Whatever the host has written, without blocking (b"" when nothing)."""
        self._check_closed()
        self.service()
        chunks = []
        total = 0
        hung_up = False
        while total < max_bytes:
            want = min(_READ_CHUNK, max_bytes - total)
            try:
                chunk = os.read(self._master, want)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno != errno.EIO:
                    raise
                hung_up = True   # the reader closed; what it wrote before was read above
                break
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if len(chunk) < want:
                break    # a short read took all there was (a hang-up is seen at the next call)
        if hung_up and self._hold is None:
            self._detach()
        data = b"".join(chunks)
        if data:
            self.stats.bytes_read += len(data)
            if self._rx_capture is not None:
                self._rx_capture.write(data)
        return data

    read = read_available  # the name the device faces use

    # -- lifetime ------------------------------------------------------------------------
    def _check_closed(self) -> None:
        if self._closed:
            raise ValueError(f"port {str(self.link_path)!r} is closed")

    def close(self) -> None:
        """Remove the symlink, close the pty and the captures; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._remove_link()
        for fd in (self._hold, getattr(self, "_master", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._hold = None
        for f in (self._tx_capture, self._rx_capture):
            if f is not None:
                f.close()

    def __enter__(self) -> PtyPort:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("attached" if self.attached else "no reader")
        return f"PtyPort({str(self.link_path)!r} -> {getattr(self, 'slave_path', '?')}, {state})"
