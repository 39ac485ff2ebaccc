"""The virtual BIS monitor's wire face: its serial port, in binary or ASCII mode
(protocol/spec/bis.md).

The face sits on a pseudo-terminal (emulators/pty_port.py `PtyPort`) or an
existing serial device (emulators/serial_device.py `SerialDevicePort`: a USB
adapter, one end of a null-modem pair), paced at the line rate in realtime, and
turns the measuring model's readings (emulators/bis_model.py `BisReading`)
into what a real monitor sends. It follows the rig's face interface
(emulators/faces.py): `fds()`, `service(t_s)` (answer host commands at once),
`publish(t_s, reading) -> bool` (the tick: send the sample when due),
`close()`. It never starts a thread, never sleeps, never blocks.

Host commands, binary (frames checked by protocol/bis_binary.py):
- SEND_PROCESSED_VARS: ACK, output on; STOP_PROCESSED_VARS: ACK, output off.
  A request for spectra is taken as a plain one (message 52; the emulator
  computes no spectra), and the event says so.
- SEND_REVISION_INFO: ACK, then REVISION_INFO (routing 6).
- impedance on/off, errors on/off: ACK; the setting is kept (`settings`) but
  no impedance (1100) or error (1101) messages are sent: their layout is not
  public.
- SEND_RAW_EEG: NAK (the emulator has no EEG); STOP_RAW_EEG: ACK.
- a well-formed frame carrying anything else (an unknown id, a monitor
  message): NAK. Bad frames (checksum, framing, malformed request) are
  counted by the decoder and ignored: the next valid request is served.
  ACK/NAK carry the request frame's sequence id. Host ACK/NAKs are counted.
ASCII: the single command bytes `C` (all output off), `V` (a VERSION record),
`D` (S_HDR3 and TIME header records at once, then data lines), `U` (data
lines, no headers), `E`/`e`, `N`/`n`, `Z`/`z`, `X`/`x` (kept in `settings`;
no ERROR, event, IMPED or extra records are sent: their layout is not
public). Any other byte is ignored and counted.

Timing (`publish`): binary, one PROCESSED_VARS per second of simulation time;
ASCII, one data line every `ascii_period_s` (5 s as the real monitor, or 1)
at simulation times that are multiples of it (the monitor's own cadence, not
the host's request time: after `D` at t = 3 s the first line is at 5 s). A
sample goes out only while output is on; `publish` returns True only when one
was written to a reader. The binary payload sequence number is the monitor's
second count (whole simulation seconds mod 65536), so a host can tell a lost
frame from a late one; ASCII TIME is `epoch + t_s` (default 2026-01-01
08:00:00, the rig's SIM_EPOCH).

Readings on the wire, as a real monitor reports them (bis_model.py's table):
the three channel blocks carry the one index the model computes, each with
its own artifact mask; status bits, impedances and their test flags as the
model gives them. No value: binary writes the invalid sentinel (-32768);
ASCII writes 0.0 where the monitor has no EEG at all (SQI 0: sensor off,
lead off, computation restarting; real captures show 0.0 values there, and
BISBIT 8000 without a sensor) and -3276.8 for a value blanked with a signal
present (BIS during an artifact with SQI below the blanking level). ASCII
impedance is per electrode in Ch. 1 and Ch. 2, 0 in Ch. 12 (as captured),
3277 when not measured. Binary impedance is in 0.1 kOhm, 32767 when not
measured; bis_alt and bis_alt2 repeat BIS.

Readers coming and going: a real monitor cannot see a host close its port
(no handshake lines), so output stays on until `C` / STOP. The pty port
drops what is written while nobody has it open and flushes what a reader
left unread, so a reader that opens the port gets the stream from the next
sample on, and asking again (SEND_PROCESSED_VARS, `D`) is harmless (ACK,
headers again). Opening and closing of the port (on a pty; a serial device,
like the real monitor, cannot tell), output started/stopped, refused requests
and bad input are reported with `link.event`.

Fault injection: `lose_next_samples(n)`: the next n due samples are lost on
the line (not written; in binary their sequence numbers are used up).
`freeze_output(counts)` / `thaw_output(counts)` (the `bis_stale` fault,
emulators/faults.py): the monitor's output buffer freezes on the last sample
frame it wrote (a PROCESSED_VARS frame, an ASCII data line). While frozen,
each sample that falls due (the same pace: binary every second, ASCII every
`ascii_period_s`) goes out as those exact bytes: the same payload, the same
frame and payload sequence numbers, the same TIME, so the wire shows a
frozen monitor; with no sample written before, nothing goes out. The
monitor's input side still works (output on/off, settings are obeyed) but
nothing else reaches the wire: ACK/NAK, REVISION_INFO, VERSION and headers
are held back (the transmitter only repeats its buffer). Behind the buffer
the monitor goes on as ever, and so do its counts: after the thaw the first
fresh frame carries the payload sequence number of its second (the
monitor's own second count, which never stopped) and the frame sequence
number as if every frame composed meanwhile had been sent; ASCII TIME is the
monitor's clock. A host thus sees one jump, as after lost frames, and its
sample times stay exact. Freezes nest (one `counts` dict each, where the
face counts `samples_repeated`, `samples_withheld` (due, nothing to repeat)
and `replies_withheld`): the output thaws when the last one ends.
"""
from __future__ import annotations

import datetime
import math
from dataclasses import dataclass, field

from emulators.bis_model import SensorState
from emulators.faces import NullLink
from protocol import bis_ascii as ba
from protocol import bis_binary as bb
from protocol.bis_binary import MessageId

MODES = ("binary", "ascii")
ASCII_PERIODS_S = (1, 5)
DEFAULT_EPOCH = datetime.datetime(2026, 1, 1, 8, 0, 0)   # emulators.rig.SIM_EPOCH
SEQ_MODULO = 65536

DSC_ID = 10                       # ids of the real sample record (SerialCOM)
PIC_ID = 27
SOFTWARE_VERSION = "3.30"         # S_HDR3 `SYS 3.30`
VERSION_REVISIONS = ("3.30", "3.30", "1.25", "1.08", "3.15", "3.00")   # as RevisionInfo's defaults
SERIAL_NUMBER = 1234567
FILTERS_ON = 1                    # binary filter setting: filters on (ASCII `Filters On`)
ASCII_CH12_IMPEDANCE_KOHM = 0     # the combined channel shows 0 in every capture
EVENT_COUNTS = (1, 10, 100, 1000, 10000)   # bad input is reported at these counts only
_DSC = bb.DscInfo(dsc_id=DSC_ID, pic_id=PIC_ID)

_ACKED = {MessageId.SEND_PROCESSED_VARS, MessageId.STOP_PROCESSED_VARS, MessageId.STOP_RAW_EEG,
          MessageId.IMPEDANCE_ON, MessageId.IMPEDANCE_OFF, MessageId.ERRORS_ON,
          MessageId.ERRORS_OFF, MessageId.SEND_REVISION_INFO}
_ASCII_SETTINGS = {  # command -> (setting, value)
    ba.Command.ERRORS_ON: ("errors", True), ba.Command.ERRORS_OFF: ("errors", False),
    ba.Command.EVENTS_ON: ("events", True), ba.Command.EVENTS_OFF: ("events", False),
    ba.Command.IMPEDANCE_ON: ("impedance", True), ba.Command.IMPEDANCE_OFF: ("impedance", False),
    ba.Command.EXTRA_VARS_ON: ("extra_vars", True), ba.Command.EXTRA_VARS_OFF: ("extra_vars", False),
}
_BINARY_SETTINGS = {
    MessageId.IMPEDANCE_ON: ("impedance", True), MessageId.IMPEDANCE_OFF: ("impedance", False),
    MessageId.ERRORS_ON: ("errors", True), MessageId.ERRORS_OFF: ("errors", False),
}


@dataclass
class FaceCounters:
    samples_sent: int = 0          # written to a reader
    samples_unread: int = 0        # due with output on, not delivered: no reader, or its buffer full
    samples_lost: int = 0          # fault injection (lose_next_samples)
    samples_repeated: int = 0      # fault injection (freeze_output): the frozen frame again
    requests: int = 0              # valid host requests (binary frames, ASCII command bytes)
    refused: int = 0               # binary requests answered with NAK
    ignored_bytes: int = 0         # ASCII bytes that are no command
    host_acks: int = 0             # ACK/NAK frames from the host (binary)
    settings: dict = field(default_factory=dict)


def _value(x: float | None) -> float | None:
    """A reading's value as the wire can carry it (None for anything not a number >= 0)."""
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0:
        return None
    return float(x)


class BisMonitorFace:
    def __init__(self, port, model, mode: str = "binary", ascii_period_s: int = 5, link=None,
                 epoch: datetime.datetime = DEFAULT_EPOCH, acknowledge: bool = True):
        if mode not in MODES:
            raise ValueError(f"BIS monitor mode must be one of {', '.join(MODES)}, got {mode!r}")
        if ascii_period_s not in ASCII_PERIODS_S or isinstance(ascii_period_s, bool):
            raise ValueError(f"BIS monitor ascii_period_s must be one of "
                             f"{', '.join(map(str, ASCII_PERIODS_S))} (seconds), got {ascii_period_s!r}")
        self.port = port
        self.model = model
        self.mode = mode
        self.ascii_period_s = int(ascii_period_s)
        self.period_s = 1 if mode == "binary" else self.ascii_period_s
        self.link = link if link is not None else NullLink()
        self.epoch = epoch
        self.acknowledge = acknowledge
        self.decoder = bb.BisBinaryDecoder() if mode == "binary" else None
        self.counters_ = FaceCounters(settings={"errors": False, "events": False,
                                                "impedance": False, "extra_vars": False})
        self.output_on = False
        self._frame_seq = 0
        self._revision_seq = 0
        self._last_slot: int | None = None
        self._lose = 0
        self._last_sample: bytes | None = None     # the last sample frame written (fresh)
        self._frozen: bytes | None = None          # what the frozen output buffer repeats
        self._freezes: list[dict] = []             # one counts dict per active freeze
        self._attached: bool | None = None
        self._reported: dict[str, int] = {}
        self._closed = False

    # -- the rig's face interface ------------------------------------------------------
    def fds(self) -> list[int]:
        return [self.port.fileno()]

    def service(self, t_s: float) -> None:
        """Read everything the host sent and answer it at once."""
        if self._closed:
            return
        data = self.port.read_available()
        self._note_reader()
        if not data:
            return
        if self.mode == "binary":
            for item in self.decoder.feed(data):
                self._binary_request(item, t_s)
            self._note_count("bad_input", "bad_frames", self.decoder.stats.rejected,
                             skipped_bytes=self.decoder.stats.skipped_bytes)
        else:
            for byte in data:
                self._ascii_command(byte, t_s)

    def publish(self, t_s: float, reading) -> bool:
        """Tick at simulation time t_s: send the sample when one is due and output is on.
        True only when a sample was written to a reader (a controller will act on it)."""
        if self._closed:
            return False
        slot = math.floor(t_s / self.period_s + 1e-9)
        if slot == self._last_slot:
            return False
        self._last_slot = slot
        if not self.output_on:
            return False
        if self._lose > 0:
            self._lose -= 1
            self.counters_.samples_lost += 1
            return False
        if self._freezes:
            # bis_stale: the output buffer is frozen, the wire gets the old frame again. Behind it
            # the monitor composes its message as ever, so after the thaw its numbers go on as if
            # it had counted all along, not from where they froze: a real BIS Vista whose output
            # buffer froze keeps processing and numbering its own messages (the payload sequence
            # is its second count, slot; the frame count goes on here), so its first fresh
            # message carries the count it has reached: a jump, as after lost frames.
            if self.mode == "binary":
                self._next_frame_seq()
            data = self._frozen
            self._count_freezes("samples_repeated" if data is not None else "samples_withheld")
            if data is None:
                return False
            self.counters_.samples_repeated += 1
        elif self.mode == "binary":
            data = self._processed_vars_frame(reading, msg_seq=slot % SEQ_MODULO)
            self._last_sample = data
        else:
            data = ba.encode(self._data_line(t_s, reading))
            self._last_sample = data
        sent = self._write(data, sample=True)
        if sent:
            self.counters_.samples_sent += 1
        else:
            self.counters_.samples_unread += 1
        self._note_reader()
        return sent

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.port.close()

    # -- controls and counters -----------------------------------------------------------
    def lose_next_samples(self, n: int = 1) -> None:
        """Fault injection: the next n due samples are lost on the line."""
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ValueError(f"lose_next_samples n must be an integer >= 0, got {n!r}")
        self._lose += n

    def freeze_output(self, counts: dict | None = None) -> bool:
        """Fault injection (bis_stale): the output buffer freezes on the last sample frame
        written (see the module docstring); `counts` is where this freeze is counted (also its
        handle for thaw_output). True if there is a frame to repeat."""
        counts = {} if counts is None else counts
        for key in ("samples_repeated", "samples_withheld", "replies_withheld"):
            counts.setdefault(key, 0)
        if not self._freezes:
            self._frozen = self._last_sample
        self._freezes.append(counts)
        return self._frozen is not None

    def thaw_output(self, counts: dict | None = None) -> None:
        """End the freeze counted in `counts` (None: every freeze); fresh frames again once
        none is left."""
        if counts is None:
            self._freezes.clear()
        else:
            self._freezes = [c for c in self._freezes if c is not counts]
        if not self._freezes:
            self._frozen = None

    @property
    def frozen(self) -> bool:
        return bool(self._freezes)

    def _count_freezes(self, what: str) -> None:
        for counts in self._freezes:
            counts[what] = counts.get(what, 0) + 1

    @property
    def settings(self) -> dict:
        """Host-selected record switches (errors, events, impedance, extra_vars)."""
        return dict(self.counters_.settings)

    def counters(self) -> dict:
        c = self.counters_
        out = {"samples_sent": c.samples_sent, "samples_unread": c.samples_unread,
               "samples_lost": c.samples_lost, "samples_repeated": c.samples_repeated,
               "requests": c.requests, "refused": c.refused,
               "ignored_bytes": c.ignored_bytes, "host_acks": c.host_acks,
               "output_on": self.output_on}
        if self.decoder is not None:
            s = self.decoder.stats
            out.update(rejected_frames=s.rejected, skipped_bytes=s.skipped_bytes)
        return out

    # -- binary host requests ------------------------------------------------------------
    def _binary_request(self, item, t_s: float) -> None:
        if isinstance(item, (bb.Ack, bb.Nak)):
            self.counters_.host_acks += 1
            return
        message = item.message
        if not isinstance(message, bb.HostRequest) or message.message_id not in _ACKED:
            self.counters_.refused += 1
            name = _name(item.message_id)
            self._note_count("request_refused", name, self.counters_.refused, request=name)
            self._reply(bb.Nak(item.frame_seq))
            return
        self.counters_.requests += 1
        self._reply(bb.Ack(item.frame_seq))
        mid = message.message_id
        if mid == MessageId.SEND_PROCESSED_VARS:
            self._set_output(True, with_spectra=message.with_spectra)
        elif mid == MessageId.STOP_PROCESSED_VARS:
            self._set_output(False)
        elif mid == MessageId.SEND_REVISION_INFO:
            seq = self._revision_seq
            self._revision_seq = (seq + 1) % SEQ_MODULO
            info = bb.RevisionInfo(serial_number=SERIAL_NUMBER)
            self._write(bb.encode(bb.packet(info, frame_seq=self._next_frame_seq(), msg_seq=seq)))
        elif mid in _BINARY_SETTINGS:
            key, value = _BINARY_SETTINGS[mid]
            self.counters_.settings[key] = value
        # STOP_RAW_EEG: nothing runs, nothing to stop

    def _reply(self, message) -> None:
        if self.acknowledge:
            self._write(bb.encode(message))

    def _next_frame_seq(self) -> int:
        seq = self._frame_seq
        self._frame_seq = (seq + 1) % SEQ_MODULO
        return seq

    # -- ASCII host commands -------------------------------------------------------------
    def _ascii_command(self, byte: int, t_s: float) -> None:
        command = ba.parse_command(byte)
        if command is None:
            self.counters_.ignored_bytes += 1
            self._note_count("bad_input", "ignored_bytes", self.counters_.ignored_bytes)
            return
        self.counters_.requests += 1
        if command == ba.Command.STOP_ALL:
            self._set_output(False)
        elif command == ba.Command.VERSION:
            self._write(ba.encode(ba.VersionLine(self._clock(t_s), VERSION_REVISIONS,
                                                 str(SERIAL_NUMBER))))
        elif command == ba.Command.HEADERS_AND_DATA:
            self._write(ba.encode(ba.HeaderLine(SOFTWARE_VERSION))
                        + ba.encode(ba.FieldNamesLine(ba.DEFAULT_FIELD_NAMES)))
            self._set_output(True, headers=True)
        elif command == ba.Command.UPDATES_ON:
            self._set_output(True, headers=False)
        else:
            key, value = _ASCII_SETTINGS[command]
            self.counters_.settings[key] = value

    # -- readings on the wire ------------------------------------------------------------
    def _processed_vars_frame(self, r, msg_seq: int) -> bytes:
        """The PROCESSED_VARS frame of reading r: the one index the model computes in all three
        channels, each with its own artifact mask."""
        bis = _value(r.bis)
        trend = bb.TrendBlock.fields_from_values(
            sr_pct=_value(r.sr_pct), sef_hz=_value(r.sef_hz), bis=bis, bis_alt=bis, bis_alt2=bis,
            totpow_db=_value(r.total_power_db), emglow_db=_value(r.emg_db), sqi_pct=_value(r.sqi_pct),
            bis_bits=r.bisbits)
        channels = [trend[:-1] + (mask,) for mask in r.artifact_masks]   # the mask is the last field
        impedance = [(_impedance_raw(kohm), test) for kohm, test in zip(r.impedance_kohm, r.impedance_flags)]
        settings = (FILTERS_ON, getattr(self.model, "smoothing_s", 15), r.artifact_mask, r.artifact_mask)
        return bb.encode_processed_vars(self._next_frame_seq(), msg_seq, dsc=_DSC, impedance=impedance,
                                        settings=settings, channels=channels)

    def _data_line(self, t_s: float, r) -> ba.DataLine:
        no_eeg = not r.sqi_pct   # SQI 0: nothing computed; the monitor writes 0.0 there

        def v(x):
            x = _value(x)
            return 0.0 if x is None and no_eeg else x

        sensor_off = r.sensor_state == SensorState.SENSOR_OFF
        impedances = [*(None if k is None else round(k) for k in r.impedance_kohm),
                      None if sensor_off else ASCII_CH12_IMPEDANCE_KOHM]
        channels = [ba.ChannelValues(
            sr_pct=v(r.sr_pct), sef_hz=v(r.sef_hz), bisbits=r.bisbits, bis=v(r.bis),
            totpow_db=v(r.total_power_db), emglow_db=v(r.emg_db), sqi_pct=v(r.sqi_pct),
            impedance_kohm=None if imp is None or imp >= ba.IMPEDANCE_INVALID_KOHM else imp,
            artifact_mask=mask)
            for imp, mask in zip(impedances, r.artifact_masks)]
        return ba.DataLine(time=self._clock(t_s), dsc=DSC_ID, pic=PIC_ID, filters_on=True,
                           alarm="None", lo_limit=None, hi_limit=None, silence=False,
                           ch1=channels[0], ch2=channels[1], ch12=channels[2])

    def _clock(self, t_s: float) -> datetime.datetime:
        return self.epoch + datetime.timedelta(seconds=math.floor(t_s + 1e-9))

    # -- output, port, events ------------------------------------------------------------
    def _set_output(self, on: bool, **fields) -> None:
        if on != self.output_on:
            self.output_on = on
            self.link.event("output_started" if on else "output_stopped", mode=self.mode, **fields)

    def _write(self, data: bytes, sample: bool = False) -> bool:
        if self._freezes and not sample:
            self._count_freezes("replies_withheld")     # the frozen buffer: only it goes out
            return False
        try:
            return self.port.write(data) > 0
        except ValueError:       # the port is closed
            return False

    def _note_reader(self) -> None:
        attached = getattr(self.port, "attached", None)
        if attached is None or attached == self._attached:
            return
        if self._attached is not None or attached:
            self.link.event("host_opened_port" if attached else "host_closed_port",
                            output_on=self.output_on)
        self._attached = attached

    def _note_count(self, kind: str, what: str, count: int, **fields) -> None:
        """Report a growing count at 1, 10, 100... only: the log stays small under a flood."""
        reported = self._reported.get(what, 0)
        if any(reported < n <= count for n in EVENT_COUNTS):
            self._reported[what] = count
            self.link.event(kind, what=what, count=count, **fields)


def _impedance_raw(kohm: float | None) -> int:
    if kohm is None or not isinstance(kohm, (int, float)) or not math.isfinite(kohm) or kohm < 0:
        return bb.IMPEDANCE_INVALID_RAW
    return min(round(kohm * 10), bb.IMPEDANCE_INVALID_RAW - 1)


def _name(message_id: int) -> str:
    try:
        return MessageId(message_id).name
    except ValueError:
        return str(message_id)
