"""The device end of a serial line on an existing serial device: a USB adapter, a
real RS-232 port, one end of a null-modem pair (`python -m tools.nullmodem`,
socat), or a pyserial URL with a file descriptor (`socket://HOST:PORT`,
`hwgrep://REGEXP`, `spy://PATH`).

`SerialDevicePort` has the interface of emulators/pty_port.py `PtyPort`
(`write`, `read_available`/`read`, `fileno`, `service`, `counts`, `stats`,
`pending_bytes`, `tx_due_s`, `close`), so the BIS monitor's and the Asena
pump's faces, the fault layer in front of them and the rig's clock use either
unchanged. `open_serial_line` makes the one the configuration asks for.

Opening: pyserial opens and configures the port (`serial_for_url`: the
protocol's baud rate, 8N1, no flow control, raw; `exclusive=True`, so a port
another pyserial program (or another emulator) holds is refused); anything it
refuses raises `SerialLineError` naming the port and why, before the rig
starts. A URL whose handler has no file descriptor (`loop://`, `rfc2217://`,
`cp2110://`) is refused too: the rig waits on descriptors. Reads and writes go
to the descriptor directly, without blocking (pyserial's own write would spin
on a full output queue; `spy://` therefore logs its configuration only: the
rig's captures record the bytes).

What differs from a pseudo-terminal: a real line cannot tell whether a host
listens (no handshake lines: CLOCAL), so `attached` is None, every write goes
to the line and nothing is dropped for want of a reader; the host end is the
far end of the cable, which the rig cannot name (the endpoints file says
`bis_device`/`pump_serial_device`, the rig's end). Bytes wait in the port
(`max_pending_bytes`, then whole writes are dropped) only for the line (the
pacer) or a full output queue (a hardware UART sends 10 bits a byte at the baud
rate whatever the software does; a pty pair does not, hence the pacer on every
face). A line that hangs up (the USB adapter unplugged, the null-modem gone:
EIO or end of file) raises `SerialLineGone` from the next read or write: the
rig's run ends with that error, as a device whose cable was cut cannot go on.
"""
from __future__ import annotations

import errno
import io
import os
import termios

import serial

from emulators.line_pacing import LinePacer, PacedWrites
from emulators.pty_port import DEFAULT_MAX_PENDING_BYTES, PtyCounts, PtyPort, PtyStats
from protocol.links import ASENA_BAUD, BIS_ASCII_BAUD, BIS_BINARY_BAUD, LinkError

_READ_CHUNK = 65536


def protocol_baud(line: str, bis_mode: str = "binary") -> int:
    """The baud rate of one of the rig's serial lines, the real device's (PROTOCOLS.md): the
    BIS monitor's 57600 (binary) or 9600 (ASCII), the Asena pump's ("pump") 38400."""
    if line == "pump":
        return ASENA_BAUD
    return BIS_BINARY_BAUD if bis_mode == "binary" else BIS_ASCII_BAUD


class SerialLineError(LinkError):
    """A serial device named in the configuration cannot be opened. `line` is the rig's
    name for it ("bis", "pump"), `port` the path or URL, `reason` pyserial's or ours."""

    def __init__(self, line: str, port: str, reason: str):
        super().__init__(f"cannot open serial port {port!r}: {reason}")
        self.line, self.port, self.reason = line, port, reason


class SerialLineGone(OSError):
    """The serial line hung up under a running device (EIO, end of file)."""

    def __str__(self) -> str:
        return self.strerror or super().__str__()


def open_device(url_or_path: str, baud: int, line: str = "serial") -> serial.SerialBase:
    """Open a serial device for an emulator: 8N1 at `baud`, no flow control, exclusive,
    non-blocking, with a file descriptor. Raises SerialLineError."""
    if not isinstance(url_or_path, str) or not url_or_path.strip():
        raise SerialLineError(line, str(url_or_path), "expected a device path or a pyserial URL")
    try:
        port = serial.serial_for_url(
            url_or_path, baudrate=baud, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE, xonxoff=False, rtscts=False, dsrdtr=False,
            timeout=0, write_timeout=0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as error:
        raise SerialLineError(line, url_or_path, _reason(error)) from error
    try:
        fd = port.fileno()
        if not isinstance(fd, int) or fd < 0:
            raise io.UnsupportedOperation("no file descriptor")
    except (AttributeError, OSError, ValueError) as error:
        scheme = url_or_path.split("://", 1)[0] + "://" if "://" in url_or_path else "this port"
        port.close()
        raise SerialLineError(line, url_or_path, f"pyserial's {scheme} handler has no file descriptor for "
                              "the rig to wait on (use a device path, socket://, spy:// or hwgrep://)"
                              ) from error
    os.set_blocking(fd, False)
    if os.isatty(fd):
        # VMIN 1 (pyserial sets 0): a non-blocking read of nothing is EAGAIN, so a read of
        # 0 bytes means the line hung up, as on a socket
        attrs = termios.tcgetattr(fd)
        attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    return port


def _reason(error: Exception) -> str:
    """pyserial's refusal in a few words (the caller names the port)."""
    text = str(error).strip() or type(error).__name__
    code = getattr(error, "errno", None)
    if "exclusively lock" in text:
        return "it is already open elsewhere (another program holds its exclusive lock)"
    if "Inappropriate ioctl" in text or code == errno.ENOTTY:
        return "not a serial device (it takes no terminal settings)"
    if isinstance(code, int) and code > 0:
        return os.strerror(code)
    return text


class SerialDevicePort(PacedWrites):
    """One serial device end on an existing port: `write`, `read_available`, `fileno`, `close`."""

    attached = None          # a real line cannot tell whether anyone listens

    def __init__(self, url_or_path: str, baud: int, *, capture_path=None, capture_rx_path=None,
                 max_pending_bytes: int = DEFAULT_MAX_PENDING_BYTES, pacer: LinePacer | None = None,
                 line: str = "serial"):
        if not isinstance(max_pending_bytes, int) or max_pending_bytes < 0:
            raise ValueError(f"max_pending_bytes must be an integer >= 0, got {max_pending_bytes!r}")
        self.name = url_or_path
        self.baud = baud
        self.line = line
        self.max_pending_bytes = max_pending_bytes
        self.pacer = pacer
        self.stats = PtyStats()
        self._pending = bytearray()
        self._closed = False
        self._tx_capture = self._rx_capture = None
        self._serial = open_device(url_or_path, baud, line)
        self._fd = self._serial.fileno()
        try:
            if capture_path is not None:
                self._tx_capture = open(capture_path, "ab", buffering=0)
            if capture_rx_path is not None:
                self._rx_capture = open(capture_rx_path, "ab", buffering=0)
        except BaseException:
            self.close()
            raise

    # -- I/O -----------------------------------------------------------------------------
    def counts(self, name: str) -> PtyCounts:
        return PtyCounts(name, self.stats)

    def fileno(self) -> int:
        self._check_closed()
        return self._fd

    def service(self) -> None:
        """Push the pending bytes that are due; never blocks."""
        self._check_closed()
        if self._pending:
            self._flush_pending()

    def write(self, data: bytes) -> int:
        """Send `data` to the line; never blocks. Returns the bytes accepted (sent or
        queued); 0 when dropped (the port's queue is full)."""
        self._check_closed()
        data = bytes(data)
        if not data:
            return 0
        try:
            return self._write(data)
        finally:
            if self._tx_capture is not None:
                self._tx_capture.write(data)

    def _write(self, data: bytes) -> int:
        return self._queue_write(data)

    def _os_write(self, data) -> int:
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            return 0
        except OSError as error:
            if error.errno in (errno.EIO, errno.EPIPE, errno.ECONNRESET, errno.ENXIO):
                raise SerialLineGone(error.errno, f"serial line {self.name} hung up ({error.strerror})"
                                     ) from None
            raise
        self.stats.bytes_written += n
        return n

    def read_available(self, max_bytes: int = _READ_CHUNK) -> bytes:
        """Whatever arrived from the host, without blocking (b"" when nothing)."""
        self._check_closed()
        if self._pending:
            self._flush_pending()
        chunks, total = [], 0
        while total < max_bytes:
            want = min(_READ_CHUNK, max_bytes - total)
            try:
                chunk = os.read(self._fd, want)
            except BlockingIOError:
                break
            except OSError as error:
                if error.errno in (errno.EIO, errno.ECONNRESET, errno.ENXIO):
                    raise SerialLineGone(error.errno, f"serial line {self.name} hung up ({error.strerror})"
                                         ) from None
                raise
            if not chunk:   # end of file: a socket closed, a pty whose other side is gone
                if chunks:
                    break   # what came before it first; the next read raises
                raise SerialLineGone(errno.EIO, f"serial line {self.name} hung up (end of file)")
            chunks.append(chunk)
            total += len(chunk)
            if len(chunk) < want:
                break
        data = b"".join(chunks)
        if data:
            self.stats.bytes_read += len(data)
            if self._rx_capture is not None:
                self._rx_capture.write(data)
        return data

    read = read_available

    # -- lifetime ------------------------------------------------------------------------
    def _check_closed(self) -> None:
        if self._closed:
            raise ValueError(f"port {self.name!r} is closed")

    def close(self) -> None:
        """Close the port (its lock goes with it) and the captures; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._serial.close()
        except (serial.SerialException, OSError):
            pass
        for f in (self._tx_capture, self._rx_capture):
            if f is not None:
                f.close()

    def __enter__(self) -> SerialDevicePort:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SerialDevicePort({self.name!r}, {self.baud} baud, {'closed' if self._closed else 'open'})"


def open_serial_line(line: str, device: str | None, link_path, baud: int, *, speed: float | None,
                     capture_path=None):
    """The device end of one of the rig's serial lines: an existing serial device when
    `device` names one (a path or pyserial URL), else a new pseudo-terminal published at
    `link_path`. `speed`: pace the bytes at `baud` in wall time at this many simulated
    seconds per wall second (realtime; 1 for the wall clock); None: no pacing (lockstep)."""
    pacer = LinePacer(baud, speed) if speed is not None else None
    if device is None:
        return PtyPort(link_path, capture_path=capture_path, pacer=pacer)
    return SerialDevicePort(device, baud, capture_path=capture_path, pacer=pacer, line=line)
