"""A null-modem cable between two pseudo-terminals, for tests and for machines
without socat.

    python -m tools.nullmodem PATH_A PATH_B [--baud 57600]
    hil nullmodem PATH_A PATH_B [--baud 57600]

Makes two pseudo-terminals, publishes them as symlinks at PATH_A and PATH_B,
and carries every byte written on one to the other (TxD to RxD, both ways; no
handshake lines), until SIGINT or SIGTERM. An emulator opens one end as a
serial device (`hil bis-monitor --port PATH_A`), a host the other
(`serial.Serial(PATH_B, 57600)`). Like socat's
`pty,raw,echo=0,link=PATH_A pty,raw,echo=0,link=PATH_B`, with the behaviour of
a cable where a pty pair differs (emulators/pty_port.py): bytes sent while
nobody has the other end open are lost, not kept for its next opener, and a
reader that stops reading loses the newest bytes once its buffer and 4 KiB
more are full. Every byte value passes unchanged (raw mode at both ends).

`--baud` paces each direction at that line rate (10 bits a byte, 8N1) as a
UART does: the cable takes a sender's bytes only as fast as it carries them (a
16-byte FIFO), so a sender that writes faster fills its own kernel queue and
then waits, as on a hardware port. Without it the cable is as fast as the
programs at its ends, and the pacing is the sender's own (the emulators pace
their writes themselves, except in lockstep).

In a test, the same cable on a thread:

    with NullModem(tmp / "a", tmp / "b") as cable:
        ...   # cable.carried: bytes carried a -> b and b -> a
"""
from __future__ import annotations

import argparse
import os
import select
import signal
import sys
import threading
from pathlib import Path

from emulators.line_pacing import LinePacer
from emulators.pty_port import PtyPort
from tools.usage import UsageError

IDLE_WAIT_S = 0.5          # nothing due: how long one wait may last (a stop wakes it anyway)
FIFO_BYTES = 16            # --baud: what the cable takes ahead of the line (a 16550 UART's FIFO)


class NullModem:
    """Two pseudo-terminals cross-connected. `run()` carries bytes until `stop()`;
    `start()` runs it on a thread; `close()` stops it and removes both links."""

    def __init__(self, path_a: str | os.PathLike, path_b: str | os.PathLike, baud: int | None = None):
        if baud is not None and (isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0):
            raise ValueError(f"baud must be a positive whole number, got {baud!r}")
        if Path(path_a).absolute() == Path(path_b).absolute():
            raise ValueError(f"the two ends must be different paths, got {str(path_a)!r} twice")
        self.baud = baud
        self.carried = [0, 0]      # bytes carried a -> b, b -> a
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.ends: list[PtyPort] = []
        self._wake_r, self._wake_w = os.pipe()
        try:
            for path in (path_a, path_b):
                self.ends.append(PtyPort(path, pacer=LinePacer(baud) if baud else None))
        except BaseException:
            self.close()
            raise
        self._poll = select.poll()
        self._taking = [True, True]        # whether each end's input is read (--baud: FIFO room)
        for end in self.ends:
            self._poll.register(end.fileno(), select.POLLIN)
        self._poll.register(self._wake_r, select.POLLIN)

    @property
    def paths(self) -> tuple[str, str]:
        return tuple(str(end.link_path) for end in self.ends)

    def step(self, timeout_s: float = IDLE_WAIT_S) -> bool:
        """Wait up to timeout_s (less when paced bytes fall due) and carry what arrived.
        True if any byte was carried."""
        a, b = self.ends
        pairs = ((a, b), (b, a))
        for i, (src, dst) in enumerate(pairs):
            due = dst.tx_due_s()
            if due is not None:
                timeout_s = min(timeout_s, due)
            taking = self._room(dst) > 0       # a full FIFO: the sender's bytes wait in its queue
            if taking != self._taking[i]:
                self._taking[i] = taking
                self._poll.modify(src.fileno(), select.POLLIN if taking else 0)
        events = self._poll.poll(max(0.0, timeout_s) * 1000.0)
        if any(fd == self._wake_r for fd, _ in events):
            os.read(self._wake_r, 4096)
        moved = False
        for i, (src, dst) in enumerate(pairs):
            room = self._room(dst)
            data = src.read_available(room) if room > 0 else b""
            if data:
                dst.write(data)
                self.carried[i] += len(data)
                moved = True
        for end in self.ends:
            end.service()          # readers coming and going; paced bytes that are due
        return moved

    def _room(self, dst: PtyPort) -> int:
        """How many bytes the cable takes from the sender now: all (unpaced), or what the
        FIFO in front of `dst`'s line has room for."""
        if self.baud is None:
            return 1 << 16
        return max(0, FIFO_BYTES - dst.pending_bytes)

    def run(self) -> None:
        while not self._stopping:
            self.step()

    def start(self) -> NullModem:
        self._thread = threading.Thread(target=self.run, name="nullmodem", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def close(self) -> None:
        self.stop()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        for end in self.ends:
            end.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    def summary(self) -> str:
        lost = sum(end.stats.dropped_no_reader_bytes + end.stats.dropped_overflow_bytes for end in self.ends)
        a, b = self.paths
        return (f"{a} -> {b}: {self.carried[0]} bytes, {b} -> {a}: {self.carried[1]} bytes, "
                f"{lost} lost (no reader, or a reader not reading)")

    def __enter__(self) -> NullModem:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def add_arguments(parser) -> None:
    parser.add_argument("path_a", metavar="PATH_A", help="the symlink to one end (replaced if a symlink)")
    parser.add_argument("path_b", metavar="PATH_B", help="the symlink to the other end")
    parser.add_argument("--baud", type=int, metavar="BAUD",
                        help="pace each direction at this line rate, 10 bits a byte (default: unpaced)")


def register(subparsers) -> None:
    p = subparsers.add_parser("nullmodem", help="two pseudo-terminals cross-connected, as a null-modem cable",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if args.baud is not None and args.baud <= 0:
        raise UsageError(f"--baud must be a positive whole number of bits per second, got {args.baud}")
    try:
        cable = NullModem(args.path_a, args.path_b, baud=args.baud)
    except (OSError, ValueError) as error:
        raise UsageError(str(error)) from None

    def handler(signum, frame):
        cable.stop()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    a, b = cable.ends
    print(f"nullmodem: {a.link_path} -> {a.slave_path} <-> {b.link_path} -> {b.slave_path}"
          + (f", {args.baud} baud" if args.baud else ""), file=sys.stderr, flush=True)
    try:
        cable.run()
    finally:
        summary = cable.summary()
        cable.close()
    print(f"nullmodem: {summary}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.nullmodem", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UsageError as error:
        print(f"nullmodem: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
