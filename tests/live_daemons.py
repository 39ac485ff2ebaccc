"""Device daemons as separate processes, driven from outside as third-party
programs would (tests/test_fuzz_live.py).

- `start_daemon(dir, "bis-monitor", ...)`: runs `python -m tools.cli ...` with
  --endpoints and --run-dir in `dir`, waits for the endpoints file, returns a
  `Daemon` (pid, endpoints, memory from /proc, its log, stop()). The daemon's
  output goes to a file, never to a pipe nobody reads (a chatty daemon would
  block on a full pipe and look hung).
- `SerialHost`: a host on a serial port (pyserial) whose thread reads
  everything the device sends, so the device never waits on the test.
- `HubClient`: a raw socketcand client of the CAN hub (text protocol over TCP,
  no python-can), to send frames at full speed and to watch the bus.

Imports nothing of the project: these are black-box tests.
"""
from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import serial

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 10.0


def memory_kib(pid: int) -> dict[str, int]:
    """VmRSS (resident now) and VmHWM (resident peak) of a process, in KiB."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0])
    return out


class Daemon:
    def __init__(self, process: subprocess.Popen, endpoints: dict, log_path: Path):
        self.process = process
        self.endpoints = endpoints
        self.log_path = log_path

    @property
    def pid(self) -> int:
        return self.process.pid

    def running(self) -> bool:
        return self.process.poll() is None

    def memory_kib(self) -> dict[str, int]:
        assert self.running(), f"the daemon died:\n{self.log()[-3000:]}"
        return memory_kib(self.pid)

    def reset_peak(self) -> None:
        """Restart VmHWM from the present VmRSS (Linux >= 4.0), so a later VmHWM is
        the peak since now. Without the permission, VmHWM stays the lifetime peak:
        still an upper bound."""
        try:
            with open(f"/proc/{self.pid}/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            pass

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        """SIGTERM, then its exit status; killed (and an AssertionError) if it hangs."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(STOP_TIMEOUT_S)
            raise AssertionError(f"the daemon did not stop on SIGTERM:\n{self.log()[-3000:]}") from None


def start_daemon(work_dir: Path, *args: str) -> Daemon:
    """`hil ARGS... --endpoints work_dir/endpoints.json --run-dir work_dir/run`."""
    work_dir.mkdir(parents=True, exist_ok=True)
    endpoints = work_dir / "endpoints.json"
    log_path = work_dir / "daemon.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", *args, "--endpoints", str(endpoints),
             "--run-dir", str(work_dir / "run")],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    daemon = Daemon(process, {}, log_path)
    deadline = time.monotonic() + START_TIMEOUT_S
    while not endpoints.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            process.wait()
            raise AssertionError(f"hil {' '.join(args)} did not start:\n{daemon.log()[-3000:]}")
        time.sleep(0.02)
    daemon.endpoints = json.loads(endpoints.read_text())   # written atomically by the daemon
    return daemon


class SerialHost:
    """A host on a serial port: `write` blocks as a real host's does; a thread
    reads all the device sends; `take()` returns what arrived since last time."""

    def __init__(self, path: str, baud: int = 57600):
        self.port = serial.Serial(path, baud, timeout=0.01, write_timeout=10)
        self.bytes_received = 0
        self._data = bytearray()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._read_loop, name=f"host:{path}", daemon=True)
        self._thread.start()

    def _read_loop(self) -> None:
        while not self._stopping:
            try:
                chunk = self.port.read(65536)
            except (serial.SerialException, OSError, TypeError, ValueError):
                return   # the port closed under us
            if chunk:
                with self._cond:
                    self._data += chunk
                    self.bytes_received += len(chunk)
                    self._cond.notify_all()

    def write(self, data: bytes, chunk_bytes: int = 4096) -> None:
        for i in range(0, len(data), chunk_bytes):
            self.port.write(data[i:i + chunk_bytes])

    def take(self, wait_s: float = 0.05) -> bytes:
        """Bytes received since the last call; waits up to wait_s when there are none."""
        with self._cond:
            if not self._data:
                self._cond.wait(wait_s)
            data = bytes(self._data)
            self._data.clear()
        return data

    def close(self) -> None:
        self._stopping = True
        self._thread.join(2.0)
        self.port.close()


# socketcand raw mode: < frame ID SEC.USEC HEX >
FRAME_LINE = re.compile(rb"< frame ([0-9A-F]{3}|[0-9A-F]{8}) ([0-9]+\.[0-9]+) ([0-9A-F]*) >")


class HubClient:
    """A socketcand client speaking the text protocol itself.

    `raw=False` (BCM mode): sends frames, receives none; `echo()` is a
    round-trip through the hub (the hub handles a client's commands in order,
    so the echo comes back once everything sent before it was taken).
    `raw=True`: a thread collects the frames of `watch_ids` as
    (can_id, stamp_s, data) in `frames` and counts all frames in `frames_seen`.
    """

    def __init__(self, can_config: dict, raw: bool = False, watch_ids=(), timeout_s: float = 10.0):
        self.sock = socket.create_connection((can_config["host"], can_config["port"]), timeout=timeout_s)
        self._rbuf = b""
        self.expect(b"< hi >")
        self.sock.sendall(b"< open %s >" % can_config["channel"].encode())
        self.expect(b"< ok >")
        self.frames: list[tuple[int, float, bytes]] = []
        self.frames_seen = 0
        self._watch = frozenset(watch_ids)
        self._lock = threading.Lock()
        self._stopping = False
        self._thread = None
        if raw:
            self.sock.sendall(b"< rawmode >")
            self.expect(b"< ok >")
            self.sock.settimeout(0.1)
            self._thread = threading.Thread(target=self._watch_loop, name="hub-watch", daemon=True)
            self._thread.start()

    def expect(self, token: bytes) -> bytes:
        """Read until `token` arrives (socket timeout applies); returns what came before it."""
        while token not in self._rbuf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError(f"the hub closed the connection waiting for {token!r}")
            self._rbuf += chunk
        head, _, self._rbuf = self._rbuf.partition(token)
        return head

    def send_lines(self, lines: bytes) -> None:
        self.sock.sendall(lines)

    def send(self, can_id: int, data: bytes) -> None:
        self.sock.sendall(send_line(can_id, data))

    def echo(self) -> None:
        self.sock.sendall(b"< echo >")
        self.expect(b"< echo >")

    def _watch_loop(self) -> None:
        buf = self._rbuf
        while not self._stopping:
            try:
                chunk = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            end = buf.rfind(b">") + 1
            kept = []
            n = 0
            for m in FRAME_LINE.finditer(buf, 0, end):
                n += 1
                can_id = int(m.group(1), 16)
                if can_id in self._watch:
                    kept.append((can_id, float(m.group(2)), bytes.fromhex(m.group(3).decode())))
            buf = buf[end:]
            with self._lock:
                self.frames_seen += n
                self.frames.extend(kept)

    def watched(self, can_id: int | None = None, since: int = 0) -> list[tuple[int, float, bytes]]:
        with self._lock:
            return [f for f in self.frames[since:] if can_id is None or f[0] == can_id]

    def mark(self) -> int:
        """A position in `frames`, for `watched(since=...)`."""
        with self._lock:
            return len(self.frames)

    def close(self) -> None:
        self._stopping = True
        if self._thread is not None:
            self._thread.join(2.0)
        self.sock.close()


def send_line(can_id: int, data: bytes, extended: bool = False) -> bytes:
    """A socketcand `< send ID DLC B0 B1 ... >` command."""
    ident = b"%08X" % can_id if extended else b"%03X" % can_id
    return b"< send %s %d %s >" % (ident, len(data), b" ".join(b"%02X" % b for b in data))
