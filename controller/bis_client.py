"""The controller's driver for the BIS monitor's serial port, both modes
(protocol/spec/bis.md), as a host talks to a real monitor.

    bis = BisClient("/tmp/hil-rig/bis", mode="binary")   # or mode="ascii"
    bis.connect()                          # open, ask for the processed variables
    samples = bis.read_samples(0)          # what is there now, never blocks
    samples = bis.read_samples(2.0)        # waits up to 2 s (of its clock) for at least one
    bis.close()

Time is the clock's (protocol/clock.py; a WallClock unless one is given): the
port is watched by it (channel "bis"), so while any driver of the process
waits, what the monitor sends is read and decoded here and waits in a queue
for read_samples.

Start request (`connect`): binary sends SEND_PROCESSED_VARS (plain, no
spectra) and, with `revision_info=True`, SEND_REVISION_INFO (the reply lands
in `.revision_info`); ASCII sends `D` (header records, then a data line every
5 s or 1 s). A real monitor keeps its output going until told otherwise, so
connecting again is harmless; `close()` sends the stop (STOP_PROCESSED_VARS
or `C`) before closing, best effort.

Samples (controller/bis_sample.py `BisSample`), from one channel, Ch. 12 (the
combined channel the monitor displays) unless `channel` says otherwise:
- `t_s`, from the frames, never from the wall clock. Binary: PROCESSED_VARS
  comes once a second and its payload sequence number counts them, so
  t_s = seconds since the first frame seen, by sequence number: a frame lost
  on the line leaves a gap in t_s instead of shifting the ones after it
  (counted in `counters.lost_samples`; the number wraps at 65536 and is
  unwrapped). ASCII: the data line's TIME field, in seconds after the first
  line's. If time goes back (the monitor restarted its counter or its
  clock), the client re-anchors one interval (1 s binary, the last line
  interval ASCII) after the previous sample and counts a resync, so t_s
  never goes back, even across `reopen()`. If it stands still (the same
  sequence number or TIME again: a monitor resending its last frame), the
  sample has the previous t_s and counts as `repeats`; the supervisor does
  not use it. After a reopen a monitor that
  kept running continues its sequence and t_s stays exact.
- `bis`: None when the monitor sent no value (invalid sentinel, status bit 15)
  and when it sent BIS 0.0 with SQI 0.0, its pattern for "not computed" with
  a sensor connected (real captures).
- `sensor_ok`: BIS is computed on the channel (status bit 15 clear);
  `lead_off`: an electrode reports lead off (binary impedance test bit, or the
  lead-off artifact pattern on Ch. 1 or Ch. 2); `artifact`: the channel's
  artifact mask has a bit beyond the sensor patterns (protocol/bis_flags.py).
- `source_seq`: the payload sequence number (binary), the data line's number
  since the client was made (ASCII); `arrival_t_s`: the clock time the frame
  was decoded (the supervisor's sample age).

Wire input never raises: the decoder counts bad frames and garbage (`stats`),
the client counts ACK/NAK, other messages, lost samples and resyncs
(`counters`).

The port vanishing (the monitor restarted: its pty closed, its symlink gone
and back, maybe to a new pts) raises `BisPortLost` from read_samples (after
returning any samples decoded before the failure). `reopen(wait_s)` closes
the dead port and retries opening the path every RETRY_EVERY_S (0.05 s)
until it opens or wait_s passes (then BisPortLost again; wait_s=0 makes one
attempt), and re-sends the start request. Never imports emulators/.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import serial

from controller import serial_port
from controller.bis_sample import BisSample
from protocol import bis_ascii as ba
from protocol import bis_binary as bb
from protocol import bis_flags as flags
from protocol.clock import WallClock
from protocol.common import DecoderStats
from protocol.links import BIS_ASCII_BAUD, BIS_BINARY_BAUD, LinkError, open_serial

MODES = ("binary", "ascii")
CHANNELS = ("ch1", "ch2", "ch12")
REOPEN_WAIT_S = 5.0          # how long reopen() keeps trying by default
RETRY_EVERY_S = 0.05         # reopen(): one attempt to open the path this often
MAX_READ_PER_CALL = 65536    # bytes drained per read_samples pass (bounds one call's work)
SEQ_MODULO = 65536
WRITE_WAIT_S = 1.0           # wall: how long a request may wait for room in the port (an I/O guard)
STOP_WRITE_WAIT_S = 0.1      # wall: the same for the stop request at close (best effort)


class BisPortLost(Exception):
    """The monitor's port cannot be opened, or failed (device restart): use reopen()."""

    def __init__(self, port: str, reason: str):
        super().__init__(f"BIS monitor port {port}: {reason}")
        self.port = port


@dataclass
class BisClientCounters:
    samples: int = 0
    lost_samples: int = 0      # binary: sequence numbers skipped (frames lost on the line)
    resyncs: int = 0           # time went back: re-anchored
    repeats: int = 0           # the same sequence number / TIME again (a frozen monitor)
    acks: int = 0
    naks: int = 0              # the monitor refused one of our requests
    other_messages: int = 0    # decoded, not samples: headers, version, revision info...
    reopens: int = 0


class BisClient:
    def __init__(self, port: str, mode: str = "binary", baudrate: int | None = None,
                 channel: str = "ch12", clock=None):
        if mode not in MODES:
            raise ValueError(f"BIS client mode must be one of {', '.join(MODES)}, got {mode!r}")
        if channel not in CHANNELS:
            raise ValueError(f"BIS client channel must be one of {', '.join(CHANNELS)}, got {channel!r}")
        if baudrate is not None and (isinstance(baudrate, bool) or not isinstance(baudrate, int)
                                     or baudrate <= 0):
            raise ValueError(f"BIS client baudrate must be a positive integer or None, got {baudrate!r}")
        self.port = port
        self.mode = mode
        self.channel = channel
        self.baudrate = baudrate or (BIS_BINARY_BAUD if mode == "binary" else BIS_ASCII_BAUD)
        self._channel_index = CHANNELS.index(channel)
        self._decoder = bb.BisBinaryDecoder() if mode == "binary" else ba.BisAsciiDecoder()
        self.counters = BisClientCounters()
        self.revision_info: bb.RevisionInfo | None = None   # binary, after connect(revision_info=True)
        self.version: ba.VersionLine | None = None          # ASCII, if a VERSION record came
        self.software_version: str | None = None            # ASCII, from S_HDR3
        self.clock = clock if clock is not None else WallClock()
        self._counts = self.clock.channel("bis")
        self._queue: list[BisSample] = []                   # decoded, not yet read_samples'd
        self._ser = None
        self._port = None                                   # controller.serial_port over _ser
        self._fd: int | None = None
        self._pending_loss: BisPortLost | None = None
        self._want_revision = False
        self._frame_seq = 0
        self._lines = 0
        # the sample clock
        self._last_t_s: float | None = None
        self._last_seq: int | None = None
        self._last_time = None
        self._interval_s = 1.0

    # -- port ---------------------------------------------------------------------------
    @property
    def stats(self) -> DecoderStats:
        """The decoder's counts (messages, rejected frames, skipped bytes), kept across reopens."""
        return self._decoder.stats

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        """Open the port (nothing is sent); connect() does this too."""
        if self._ser is not None:
            return
        try:
            # timeout 0: every read returns at once; waiting is the clock's
            self._ser = open_serial(self.port, self.baudrate, timeout_s=0)
        except LinkError as error:
            raise BisPortLost(self.port, str(error)) from error
        self._fd = serial_port.fileno(self._ser)     # None: a pyserial URL without one (loop://)
        self._port = serial_port.wrap(self._ser, self._counts)
        self.clock.watch(self._counts, self._fd, self._take)

    def connect(self, revision_info: bool = False) -> None:
        """Open the port if needed and send the start request (see the module docstring)."""
        self._want_revision = self._want_revision or revision_info
        self.open()
        if self.mode == "binary":
            self._write(self._request(bb.HostRequest.send_processed_vars()))
            if self._want_revision:
                self._write(self._request(bb.HostRequest.send_revision_info()))
        else:
            self._write(ba.encode_command(ba.Command.HEADERS_AND_DATA))

    def fileno(self) -> int:
        """The port's descriptor, for a select loop (readable: bytes, or the port failed)."""
        if self._ser is None:
            raise BisPortLost(self.port, "not open (connect() or reopen())")
        if self._fd is None:
            raise ValueError(f"BIS monitor port {self.port} has no file descriptor "
                             "(a pyserial URL such as loop://); poll read_samples(0) instead")
        return self._fd

    def reopen(self, wait_s: float = REOPEN_WAIT_S) -> None:
        """The port vanished (monitor restart): retry opening it every RETRY_EVERY_S up to
        wait_s, then send the start request again. Raises BisPortLost if it never opens."""
        if not (isinstance(wait_s, (int, float)) and math.isfinite(wait_s) and wait_s >= 0):
            raise ValueError(f"reopen wait_s must be a number of seconds >= 0, got {wait_s!r}")
        self._drop_port()
        self._pending_loss = None
        self._decoder.finish()   # a frame cut short by the restart is counted, not glued on
        deadline = self.clock.now() + wait_s
        while True:
            try:
                self.connect()
                self.counters.reopens += 1
                return
            except BisPortLost:
                self._drop_port()
                now = self.clock.now()
                if now >= deadline:
                    raise
                self.clock.wait(min(now + RETRY_EVERY_S, deadline))

    def close(self, stop_output: bool = True) -> None:
        """Ask the monitor to stop its output (best effort), close the port; idempotent."""
        if self._ser is not None and stop_output:
            stop = (self._request(bb.HostRequest.stop_processed_vars()) if self.mode == "binary"
                    else ba.encode_command(ba.Command.STOP_ALL))
            try:
                self._port.write(stop, STOP_WRITE_WAIT_S)
            except (serial.SerialException, OSError):
                pass
        self._drop_port()

    def _drop_port(self) -> None:
        if self._ser is not None:
            self.clock.unwatch(self._counts)
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
        self._ser = self._port = None
        self._fd = None

    def _request(self, request: bb.HostRequest) -> bytes:
        seq = self._frame_seq
        self._frame_seq = (seq + 1) % SEQ_MODULO
        return bb.encode(bb.packet(request, frame_seq=seq, msg_seq=seq))

    def _write(self, data: bytes) -> None:
        if self._ser is None:
            raise BisPortLost(self.port, "not open (connect() or reopen())")
        try:
            if not self._port.write(data, WRITE_WAIT_S):
                raise OSError(f"the port did not take the request within {WRITE_WAIT_S:g} s")
        except (serial.SerialException, OSError) as error:
            self._drop_port()
            raise BisPortLost(self.port, f"write failed: {error} (monitor restarted? reopen())") from error

    # -- samples ------------------------------------------------------------------------
    def read_samples(self, timeout_s: float = 0.0) -> list[BisSample]:
        """The samples that arrived. timeout_s 0: at once, with what is there; otherwise
        wait up to timeout_s (of the clock) for at least one, never longer."""
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s >= 0):
            raise ValueError(f"read_samples timeout_s must be a number of seconds >= 0, got {timeout_s!r}")
        if self._pending_loss is not None and not self._queue:
            loss, self._pending_loss = self._pending_loss, None
            raise loss
        if self._ser is None and not self._queue:
            raise BisPortLost(self.port, "not open (connect() or reopen())")
        if self._ser is not None:
            self._take()
        if not self._queue and timeout_s > 0:
            deadline = self.clock.now() + timeout_s
            while not self._queue and self._pending_loss is None and self._ser is not None:
                if not self.clock.wait(deadline) and self.clock.now() >= deadline:
                    break
        samples, self._queue = self._queue, []
        if self._pending_loss is not None and not samples:
            loss, self._pending_loss = self._pending_loss, None
            raise loss
        return samples   # a loss after some samples is raised by the next call

    def _take(self) -> bool:
        """Drain what the port holds (without blocking), decode it into the queue; whether
        any byte came (the clock's drain for this port)."""
        total = 0
        while total < MAX_READ_PER_CALL and self._port is not None:
            try:
                data = self._port.read()          # what is there, without waiting
            except (serial.SerialException, OSError) as error:
                self._drop_port()
                self._pending_loss = BisPortLost(
                    self.port, f"read failed: {error} (monitor restarted? reopen())")
                return True
            if not data:
                break
            total += len(data)
            for message in self._decoder.feed(data):
                sample = self._sample_of(message)
                if sample is not None:
                    sample = dataclasses.replace(sample, arrival_t_s=self.clock.now())
                    self._queue.append(sample)
        return total > 0

    def _sample_of(self, message) -> BisSample | None:
        if isinstance(message, bb.DataPacket) and isinstance(message.message, bb.ProcessedVars):
            return self._binary_sample(message)
        if isinstance(message, ba.DataLine):
            return self._ascii_sample(message)
        if isinstance(message, bb.Ack):
            self.counters.acks += 1
        elif isinstance(message, bb.Nak):
            self.counters.naks += 1
        else:
            self.counters.other_messages += 1
            if isinstance(message, bb.DataPacket) and isinstance(message.message, bb.RevisionInfo):
                self.revision_info = message.message
            elif isinstance(message, ba.VersionLine):
                self.version = message
            elif isinstance(message, ba.HeaderLine):
                self.software_version = message.software_version
        return None

    def _binary_sample(self, packet: bb.DataPacket) -> BisSample:
        pv: bb.ProcessedVars = packet.message
        ch = pv.channels[self._channel_index]
        lead_off = (any(block.test_result & flags.IMPEDANCE_LEAD_OFF for block in pv.impedance)
                    or flags.lead_off(pv.ch1.artifact_mask) or flags.lead_off(pv.ch2.artifact_mask))
        return self._sample(self._binary_time(packet.msg_seq), ch.bis, ch.sqi_pct, ch.emglow_db,
                            ch.sr_pct, not ch.no_bis, ch.artifact_mask, lead_off, packet.msg_seq)

    def _ascii_sample(self, line: ba.DataLine) -> BisSample:
        ch = line.channels[self._channel_index]
        lead_off = flags.lead_off(line.ch1.artifact_mask) or flags.lead_off(line.ch2.artifact_mask)
        self._lines += 1
        return self._sample(self._ascii_time(line.time), ch.bis, ch.sqi_pct, ch.emglow_db,
                            ch.sr_pct, not ch.no_bis, ch.artifact_mask, lead_off, self._lines)

    def _sample(self, t_s, bis, sqi_pct, emg_db, sr_pct, sensor_ok, mask, lead_off, seq) -> BisSample:
        if bis is not None and bis == 0.0 and not sqi_pct:
            bis = None      # BIS 0.0 with SQI 0: the monitor computed nothing
        self.counters.samples += 1
        return BisSample(t_s=t_s, bis=bis, sqi_pct=sqi_pct, emg_db=emg_db, sr_pct=sr_pct,
                         sensor_ok=sensor_ok, artifact=flags.artifact(mask), lead_off=lead_off,
                         source_seq=seq)

    # -- the sample clock ---------------------------------------------------------------
    def _binary_time(self, seq: int) -> float:
        if self._last_seq is None:
            t_s = 0.0
        else:
            delta = (seq - self._last_seq) % SEQ_MODULO
            if delta == 0:   # the same frame again: its time stands still
                self.counters.repeats += 1
                return self._last_t_s
            if 0 < delta < SEQ_MODULO // 2:
                t_s = self._last_t_s + delta
                self.counters.lost_samples += delta - 1
            else:        # the counter restarted: we cannot know the gap, take one second
                self.counters.resyncs += 1
                t_s = self._last_t_s + 1.0
        self._last_seq = seq
        self._last_t_s = t_s
        return t_s

    def _ascii_time(self, when) -> float:
        if self._last_time is None:
            t_s = 0.0
        else:
            delta = (when - self._last_time).total_seconds()
            if delta == 0:   # the same line again
                self.counters.repeats += 1
                return self._last_t_s
            if delta > 0:
                t_s = self._last_t_s + delta
                self._interval_s = delta
            else:        # the monitor's clock went back (restart, clock set): one interval on
                self.counters.resyncs += 1
                t_s = self._last_t_s + self._interval_s
        self._last_time = when
        self._last_t_s = t_s
        return t_s

    def __enter__(self) -> BisClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"BisClient({self.port!r}, mode={self.mode!r}, {'open' if self.is_open else 'closed'})"
