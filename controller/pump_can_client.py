"""The controller's driver for the syringe pump over CANopen (protocol/spec/canopen-pump.md).

A stock canopen `RemoteNode` built from the EDS alone, on a `canopen.Network`.
Time is the clock's (protocol/clock.py; a WallClock unless one is given): the
bus is watched by it (channel "can", frames counted), SDO and status waits are
deadlines on it, the client's own heartbeat is produced on its own timer
(`next_heartbeat_s`, `begin_cycle`, `send_heartbeat_if_due`), not by canopen's
wall-clock heartbeat thread, and the pump's heartbeats are stamped with it
(`last_pump_heartbeat_t_s`). SYNC is what it is on a real bus, the PDO trigger:
`take_sync()` says one came. (`wait_sync` and the SYNC counts remain for tools
that count SYNCs on purpose, such as the conformance tester.)

No reader thread: the caller's thread reads the bus (a socketcand bus's TCP
socket directly, any other through `bus.recv`) and hands every frame, in bus
order, to the network's subscribers (canopen's `Network.notify`: TPDO, EMCY,
heartbeat, SYNC and SDO-response subscribers), inside
the calls that wait for something: `wait_sync`, `wait_status`, `connect`, any
SDO transfer (the SDO client's `read_response` reads the bus while it waits,
so `client.node.sdo[...]` works at any time), and `poll` / `emergencies`
(what has arrived, without waiting). One thread at a time reads; a second
thread that waits meanwhile is woken after each batch the first one read
(the frames are the same stream either way), so nothing is lost or reordered.
Between those calls frames wait in the socket, and `status` and the other
properties show what was read up to the last call.

Use, one control cycle per SYNC:

    client = CanopenPumpClient(endpoints["can"], endpoints["pump_node_id"], endpoints["pump_eds"])
    client.connect()                      # boot-up/heartbeat, SDO reads, 0x1016, NMT start
    while True:
        sync = client.wait_sync(2.0)      # None: no SYNC (rig gone or stopped)
        ...                               # read BIS, decide (client.status is this SYNC's)
        client.command_rate(rate_mg_min)  # exactly one RPDO1 per call, once per SYNC

- The heartbeat is due when `wait_sync` hands a SYNC to the control loop
  (every `heartbeat_period_syncs`) and leaves just before that cycle's RPDO,
  in the same TCP segment on a socketcand bus (one send for the two);
  a cycle with no command sends it at the next `wait_sync`. A loop that hangs
  stops the heartbeat and the pump declares the controller lost (consumer
  time `consumer_timeout_ms` of bus time, written to the pump's 0x1016 at connect).
- mg/min <-> ml/h uses the concentration READ FROM THE PUMP (0x2000) at connect.
- `command_rate` sends START as a rising edge when the pump is not infusing and
  no stopping alarm is latched, `command_stop` holds STOP; `acknowledge_alarms`
  and `clear_volume` put their bit (an edge) into the next RPDO.
- Out-of-range setpoints are sent as asked: the pump refuses them (status bit,
  EMCY 0xFF04), it never clamps, and neither does this client.
- A silent pump: `pump_alive(now_sync)` is False once no heartbeat has been
  seen for more than `pump_timeout_syncs` SYNCs (default: two producer periods
  + 1, i.e. 3 SYNCs = 3 s of bus time with the pump's 1000 ms). If the SYNCs
  stop too, `wait_sync` returns None after its timeout (of the clock); if the
  bus's connection is closed (the rig ended: EOF on the socketcand socket) it
  returns None at once, and then after at most DEAD_BUS_WAIT_S per call
  (`bus_closed` tells it).
- A pump reboot (boot-up seen again, or a heartbeat in PRE-OPERATIONAL after
  we started it) sets `pump_rebooted`; `reinitialise()` redoes the SDO
  configuration and NMT start. With `auto_reinitialise=True`, `wait_sync`
  does it by itself on the next SYNC.

Never imports emulators/ (the controller is tested against the rig's wire only).
"""
from __future__ import annotations

import logging
import math
import select
import socket
import struct
import threading
from collections import deque
from dataclasses import dataclass

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from controller.pump_units import PumpRateUnits
from protocol import pump_profile as pp
from protocol.clock import WallClock
from protocol.links import open_can

log = logging.getLogger("hil.pump_can_client")

SYNC_PERIOD_S = 1.0          # simulation seconds per SYNC (the rig's Ts)
# Clock s to wait for the pump's boot-up or heartbeat before configuring it (a CANopen master
# checks a node is there first). Long enough for a realtime rig at high speed, whose loopback
# hub holds a new client's frames 0.1 s of wall clock (emulators/canbus.py); it ends at the
# first heartbeat, so in lockstep it costs nothing.
DEFAULT_BOOTUP_WAIT_S = 10.0
DEFAULT_SDO_TIMEOUT_S = 1.0
DEFAULT_STATUS_WAIT_S = 0.05
DEAD_BUS_WAIT_S = 0.1        # clock s: one wait_sync on a closed bus (no spinning, no long block)
MAX_FRAMES_PER_BATCH = 256   # frames handed on per turn at the bus before waiters look again
SOCKETCAND_RECV_BYTES = 65536
SOCKETCAND_MAX_PARTIAL = 200  # chars of an unfinished "< ... >" kept (python-can's limit)
_STOPPING_FLAGS = int(pp.STOPPING_ALARMS | pp.Alarm.COMMS_LOST)
# the command bits as plain ints: IntFlag arithmetic runs Python code for every & and |
_START, _STOP = int(pp.Command.START), int(pp.Command.STOP)
_ACK_ALARMS, _CLEAR_VOLUME = int(pp.Command.ACK_ALARMS), int(pp.Command.CLEAR_VOLUME)
_PULSE_BITS = (_ACK_ALARMS, _CLEAR_VOLUME)
_INFUSING = int(pp.Status.INFUSING)


class PumpNotResponding(RuntimeError):
    """The pump did not answer during connect/reinitialise."""


@dataclass(frozen=True)
class PumpInfo(PumpRateUnits):
    """What connect() read from the pump over SDO."""

    vendor_id: int
    product_code: int
    revision: int
    serial_number: int
    device_name: str
    concentration_mg_ml: float
    syringe_ml: int
    rate_min_ml_h: float
    rate_max_ml_h: float
    producer_heartbeat_ms: int
    alarm_flags: int
    status_word: int = 0            # at connect: what the pump was doing (a restarted
    rate_actual_ml_h: float = 0.0   # controller starts from it: bumpless)

    @property
    def infusing(self) -> bool:
        return bool(self.status_word & pp.Status.INFUSING)


@dataclass(frozen=True)
class PumpCanStatus:
    """The latest TPDO1-3, decoded; `sync` is the SYNC count they came after."""

    sync: int
    status_word: int
    rate_actual_ml_h: float
    rate_actual_mg_min: float
    infused_ml: float | None
    remaining_ml: float | None
    pressure_mmhg: int | None
    alarm_flags: int | None
    error_register: int | None

    def has(self, bit: pp.Status) -> bool:
        return bool(self.status_word & bit)

    @property
    def infusing(self) -> bool:
        return self.has(pp.Status.INFUSING)

    @property
    def alarm_active(self) -> bool:
        return self.has(pp.Status.ALARM_ACTIVE)

    @property
    def remote_ok(self) -> bool:
        return self.has(pp.Status.REMOTE_OK)

    @property
    def setpoint_refused(self) -> bool:
        return self.has(pp.Status.SETPOINT_REFUSED)

    @property
    def command_refused(self) -> bool:
        return self.has(pp.Status.COMMAND_REFUSED)

    @property
    def alarms(self) -> pp.Alarm:
        return pp.Alarm(self.alarm_flags or 0)


@dataclass(frozen=True)
class PumpEmergency:
    """One EMCY from the pump. code 0x0000: an alarm cleared (see alarm_flags)."""

    sync: int
    code: int
    error_register: int
    alarm_flags: int | None

    @property
    def alarms(self) -> pp.Alarm:
        return pp.Alarm(self.alarm_flags or 0)


class _PdoLayout:
    """A PDO's static mapping (from the EDS) as one struct.Struct: the values canopen's
    per-variable decode_raw and raw setter give, in one call (three TPDOs are decoded
    and one RPDO encoded every SYNC)."""

    def __init__(self, pdo):
        formats, offset = [], 0
        for var in pdo.map:
            packer = var.od.STRUCT_TYPES.get(var.od.data_type)
            if (var.offset != offset or var.length % 8 or var.length != len(var.od)
                    or type(packer) is not struct.Struct):
                raise ValueError(f"{pdo.name}: {var.name} is not a whole number at a byte "
                                 "boundary (the client packs its PDOs with struct)")
            formats.append(packer.format.lstrip("<"))
            offset += var.length
        self.indices = tuple(var.index for var in pdo.map)
        self.struct = struct.Struct("<" + "".join(formats))

    def decode(self, data) -> dict[int, int | float] | None:
        """{object index: raw value}; None if the frame is shorter than the mapping."""
        if len(data) < self.struct.size:
            return None
        return dict(zip(self.indices, self.struct.unpack_from(data)))

    def encode(self, values: dict[int, int]) -> bytes:
        try:
            return self.struct.pack(*[values[index] for index in self.indices])
        except struct.error:
            raise ValueError("Value does not fit in specified type") from None   # as encode_raw


def socketcand_send_text(can_id: int, data: bytes) -> str:
    """A frame as python-can's socketcand client sends it
    (convert_can_message_to_ascii_message of canopen's can.Message)."""
    ident = f"{can_id & 0x1FFFFFFF:08X}" if can_id > 0x7FF else f"{can_id:03X}"
    return f"< send {ident} {len(data):X} {' '.join(f'{x:x}' for x in data)} >"


class _SocketcandReader:
    """Frames straight from python-can's socketcand TCP socket, the client being its
    only reader.

    python-can's SocketCanDaemonBus.recv builds a can.Message per frame through a
    general parser, and canopen's listener takes it apart again: about a tenth of a
    lockstep tick for the 5 frames of a SYNC. Here one recv takes what the socket
    holds and each "< frame ID SECONDS HEX >" becomes (can_id, data, timestamp), the
    arguments of canopen's Network.notify. As python-can: TCP_QUICKACK after each
    read with tcp_tune; error frames are dropped (canopen's listener drops them) and
    other messages logged."""

    def __init__(self, sock: socket.socket, quickack: bool):
        self.sock = sock
        self.quickack = quickack and hasattr(socket, "TCP_QUICKACK")
        self._partial = ""       # the start of a message whose ">" has not come yet
        self._poll = select.poll()   # registered once: cheaper than a select per look
        self._poll.register(sock, select.POLLIN)

    def read(self, timeout_s: float) -> list[tuple[int, bytearray, float]] | None:
        """The frames in what the socket holds, waiting up to timeout_s (wall) for some
        bytes ([] if none came, or not a whole frame); None when the peer closed."""
        sock = self.sock
        try:
            if not self._poll.poll(max(0.0, timeout_s) * 1000.0):   # ms, rounded up
                return []
            data = sock.recv(SOCKETCAND_RECV_BYTES, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return []
        except (OSError, ValueError):    # reset, or closed here (poll: POLLNVAL)
            return None
        if not data:
            return None
        if self.quickack:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
            except OSError:
                pass
        *messages, self._partial = (self._partial + data.decode("ascii", "replace")).split(">")
        if len(self._partial) > SOCKETCAND_MAX_PARTIAL:
            log.warning("socketcand: no end to %r...: dropped", self._partial[:40])
            self._partial = ""
        frames = []
        for message in messages:
            parts = message.split()         # "<", "frame", ID, SECONDS[, HEX]
            if parts and parts[0] != "<":   # bytes before the "<": dropped, as python-can does
                parts = message[message.find("<"):].split()
            n = len(parts)
            if (n == 4 or n == 5) and parts[1] == "frame" and parts[0] == "<":
                try:
                    frames.append((int(parts[2], 16), bytearray.fromhex(parts[4]) if n == 5 else bytearray(),
                                   float(parts[3])))
                    continue
                except ValueError:
                    pass
            elif n > 1 and parts[1] == "error":
                continue
            log.warning("socketcand: not a frame: %r", message + ">")
        return frames


class _CountedBus:
    """The client's python-can bus with the frames canopen sends through it counted (SDO
    requests, NMT): the clock's barrier compares them with the rig's."""

    def __init__(self, bus, counts):
        self._bus, self._counts = bus, counts

    def __getattr__(self, name):
        return getattr(self._bus, name)

    def send(self, msg, timeout=None) -> None:
        self._bus.send(msg, timeout)
        self._counts.written += 1

    def recv(self, timeout=None):
        return self._bus.recv(timeout)

    def shutdown(self) -> None:
        self._bus.shutdown()


def _check_int(name: str, value, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name}: must be an integer {low}..{high}, got {value!r}")
    return value


class CanopenPumpClient:
    def __init__(self, can_config: dict, node_id: int, eds_path: str,
                 own_node_id: int = pp.CONTROLLER_NODE_ID, heartbeat_period_syncs: int = 1,
                 consumer_timeout_ms: int = 3000, pump_timeout_syncs: int | None = None,
                 auto_reinitialise: bool = False, bootup_wait_s: float = DEFAULT_BOOTUP_WAIT_S,
                 sdo_timeout_s: float = DEFAULT_SDO_TIMEOUT_S,
                 status_wait_s: float = DEFAULT_STATUS_WAIT_S, on_emergency=None, clock=None,
                 concentration_mg_ml: float | None = None, syringe_ml: float | None = None,
                 sync_producer: bool = False):
        self.node_id = _check_int("node_id", node_id, 1, 127)
        for name, value in (("concentration_mg_ml", concentration_mg_ml), ("syringe_ml", syringe_ml)):
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a number > 0 or None, got {value!r}")
        self.configured_concentration_mg_ml = concentration_mg_ml
        self.configured_syringe_ml = syringe_ml
        self.sync_producer = bool(sync_producer)
        self.sync_period_s = SYNC_PERIOD_S     # read from the pump's 0x1006 at connect, if it has one
        self._last_sync_sent_t_s: float | None = None
        self.own_node_id = _check_int("own_node_id", own_node_id, 1, 127)
        if self.own_node_id == self.node_id:
            raise ValueError(f"own_node_id: must differ from the pump's node id {node_id}")
        self.heartbeat_period_syncs = _check_int("heartbeat_period_syncs", heartbeat_period_syncs, 1, 240)
        self.consumer_timeout_ms = _check_int("consumer_timeout_ms", consumer_timeout_ms, 0, 0xFFFF)
        if pump_timeout_syncs is not None:
            _check_int("pump_timeout_syncs", pump_timeout_syncs, 1, 10_000)
        self._pump_timeout_syncs = pump_timeout_syncs
        self.auto_reinitialise = bool(auto_reinitialise)
        self.bootup_wait_s = bootup_wait_s
        self.status_wait_s = status_wait_s
        self.on_emergency = on_emergency
        self.info: PumpInfo | None = None
        self.heartbeat_enabled = True      # tests/fault injection: False stops our heartbeat
        self.reinitialisations = 0
        self.stats = {"syncs": 0, "syncs_skipped": 0, "tpdo_malformed": 0, "time_malformed": 0,
                      "heartbeats_tx": 0, "rpdo_tx": 0, "bootups_seen": 0, "bus_errors": 0}

        self._lock = threading.Lock()       # state shared with threads other than the reader
        self.clock = clock if clock is not None else WallClock()
        self._counts = self.clock.channel("can")
        self._last_heartbeat_sent_t_s: float | None = None
        self._pump_heartbeat_t_s: float | None = None
        self._sync_taken = -1               # the latest SYNC take_sync() reported
        self._sync_count = -1               # count of the latest SYNC seen (first SYNC = 0)
        self._handed_sync = -1              # the latest SYNC wait_sync returned
        self._last_heartbeat_sent_sync: int | None = None
        self._heartbeat_due: int | None = None   # SYNC whose heartbeat goes with the next RPDO
        self._pump_heartbeat_sync: int | None = None
        self._pump_state: int | None = None
        self._ready = False
        self._rebooted = False
        self._seen_pump = threading.Event()
        self._tpdo: dict[int, tuple[int, dict]] = {}   # TPDO number -> (sync, {index: raw})
        self._status: PumpCanStatus | None = None      # built from _tpdo when first asked for
        self._emergencies: list[PumpEmergency] = []
        self._time_unix_s: float | None = None
        self._time_sync: int | None = None
        self._prev_word = 0
        self._pulses = 0
        self._setpoint_raw = 0

        # Reading the bus (see the module's docstring): one reader at a time.
        self._bus_lock = threading.Lock()
        self._bus_cond = threading.Condition(self._bus_lock)
        self._bus_waiters = 0               # threads waiting for their turn (notified only then)
        self._reader: int | None = None     # thread ident of the one reading the bus now
        self._turns = 0                     # its nested turns (a handler that waits reads too)
        self._bus_closed = False
        self._frames: deque[tuple[int, bytearray, float]] = deque()   # read, not yet handed on

        self.network = canopen.Network()   # never network.connect(): no Notifier thread
        raw_bus = open_can(can_config)
        # python-can's socketcand client keeps its TCP socket in a name-mangled attribute
        # (the rig's pump_can.bus_fds reads it the same way). With it the client reads
        # the frames itself (_SocketcandReader; EOF is seen at once) and writes the
        # heartbeat and the RPDO in one send. Without it (python-can renamed it, or
        # another interface) python-can's bus.recv and bus.send serve as usual.
        sock = getattr(raw_bus, "_SocketCanDaemonBus__socket", None)
        self._sock = sock if isinstance(sock, socket.socket) else None
        self._tcp_quickack = bool(getattr(raw_bus, "_SocketCanDaemonBus__tcp_tune", False))
        self.network.bus = _CountedBus(raw_bus, self._counts)      # canopen's sends are counted
        self._socketcand = (_SocketcandReader(self._sock, self._tcp_quickack)
                            if self._sock is not None else None)
        self.node = canopen.RemoteNode(self.node_id, str(eds_path))
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        # SDO answers are read by the thread waiting for them (canopen's read_response
        # would wait on a queue that only a Notifier thread fills)
        self._canopen_read_response = self.node.sdo.read_response
        self.node.sdo.read_response = self._read_sdo_response
        self.network.add_node(self.node)
        self.node.nmt.add_heartbeat_callback(self._on_pump_heartbeat)
        self.node.emcy.add_callback(self._on_emcy)
        self.network.subscribe(pp.SYNC_COB_ID, self._on_sync)
        self.network.subscribe(pp.TIME_COB_ID, self._on_time)
        # PDO layouts from the EDS (static mappings: no SDO needed). The TPDOs come to
        # _on_tpdo straight from the network, not through canopen's PdoMap.on_message
        # (its lock, notify and bookkeeping, three times a SYNC, served no one here).
        self.node.tpdo.read(from_od=True)
        self.node.rpdo.read(from_od=True)
        for number, pdo in self.node.tpdo.map.items():
            if pdo.enabled:
                self.network.unsubscribe(pdo.cob_id, pdo.on_message)
                layout = _PdoLayout(pdo)
                self.network.subscribe(pdo.cob_id, lambda can_id, data, timestamp, number=number,
                                       layout=layout: self._on_tpdo(number, layout, data))
        rpdo = self.node.rpdo[1]
        self._rpdo_cob_id = rpdo.cob_id
        self._rpdo_layout = _PdoLayout(rpdo)
        if sorted(self._rpdo_layout.indices) != sorted((pp.COMMAND_WORD.index, pp.RATE_SETPOINT.index)):
            raise ValueError(f"{eds_path}: RPDO1 must map the command word and the rate setpoint, "
                             f"maps {[hex(i) for i in self._rpdo_layout.indices]}")
        self.clock.watch(self._counts, self._bus_fd(raw_bus), self._drain)

    def _bus_fd(self, bus) -> int | None:
        if self._sock is not None:
            return self._sock.fileno()
        try:
            fd = bus.fileno()
        except (AttributeError, NotImplementedError, OSError, ValueError):
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def _drain(self) -> bool:
        """The clock's drain for the bus: what has arrived, handed on; whether any came."""
        before = self._counts.read
        handed = self.poll()
        return handed > 0 or self._counts.read > before or self._bus_closed
    # ----- bring-up ------------------------------------------------------------------
    def connect(self) -> PumpInfo:
        """Find the pump, read its configuration, arm its consumer heartbeat, start it."""
        if not self._run_bus_until(self._seen_pump.is_set, self.bootup_wait_s):
            # a pump with its heartbeat off may still answer SDO
            log.info("no boot-up or heartbeat from node %d within %.1f s; trying SDO",
                     self.node_id, self.bootup_wait_s)
        self._configure()
        return self.info

    def reinitialise(self) -> PumpInfo:
        """After a pump reboot: redo the SDO configuration and NMT start."""
        self._configure()
        self.reinitialisations += 1
        return self.info

    def _read_optional(self, index: int):
        """An object the pump may not have (a real node need not): its raw value, or None."""
        try:
            return self.node.sdo[index].raw
        except (KeyError, SdoAbortedError):       # not in the EDS, or the node has no such object
            return None

    def _configured(self, what: str, unit: str, reported, configured):
        """The value to use: the user's and the pump's must agree when both are known."""
        if configured is None:
            if reported is None:
                raise PumpNotResponding(f"pump node {self.node_id} does not tell its {what}: give it "
                                        f"(hil controller --{what.split()[-1]})")
            return reported
        if reported is not None and abs(reported - configured) > 1e-6 * max(1.0, abs(configured)):
            raise PumpNotResponding(f"pump node {self.node_id} reports a {what} of {reported:g} {unit}, "
                                    f"not the {configured:g} {unit} configured: check the pump")
        return float(configured)

    def _configure(self) -> None:
        sdo = self.node.sdo
        try:
            raw = self._read_optional(pp.CONCENTRATION.index)
            concentration = self._configured(
                "concentration", "mg/ml", None if raw is None else pp.wire_to_concentration_mg_ml(raw),
                self.configured_concentration_mg_ml)
            syringe_ml = self._configured("syringe", "ml", self._read_optional(pp.SYRINGE_SIZE.index),
                                          self.configured_syringe_ml)
            cycle_us = self._read_optional(0x1006)     # communication cycle period (CiA 301)
            if self.sync_producer and cycle_us:
                self.sync_period_s = cycle_us / 1e6
            info = PumpInfo(
                vendor_id=sdo[pp.VENDOR_ID.index][pp.VENDOR_ID.subindex].raw,
                product_code=sdo[pp.PRODUCT_CODE.index][pp.PRODUCT_CODE.subindex].raw,
                revision=sdo[pp.REVISION_NUMBER.index][pp.REVISION_NUMBER.subindex].raw,
                serial_number=sdo[pp.SERIAL_NUMBER.index][pp.SERIAL_NUMBER.subindex].raw,
                device_name=sdo[pp.DEVICE_NAME.index].raw,
                concentration_mg_ml=concentration,
                syringe_ml=syringe_ml,
                rate_min_ml_h=pp.wire_to_rate_ml_h(sdo[pp.RATE_MIN.index].raw),
                rate_max_ml_h=pp.wire_to_rate_ml_h(sdo[pp.RATE_MAX.index].raw),
                producer_heartbeat_ms=sdo[pp.PRODUCER_HEARTBEAT_MS.index].raw,
                alarm_flags=sdo[pp.ALARM_FLAGS.index].raw,
                status_word=sdo[pp.STATUS_WORD.index].raw,
                rate_actual_ml_h=pp.wire_to_rate_ml_h(sdo[pp.ACTUAL_RATE.index].raw))
            if info.concentration_mg_ml <= 0:
                raise PumpNotResponding(f"pump node {self.node_id} reports concentration 0")
            sdo[pp.CONSUMER_HEARTBEAT_1.index][1].raw = (self.own_node_id << 16) | self.consumer_timeout_ms
        except (SdoCommunicationError, SdoAbortedError, can.CanError) as error:
            raise PumpNotResponding(f"pump node {self.node_id} did not complete its configuration "
                                    f"over SDO: {error}") from error
        with self._lock:
            self.info = info
            self._prev_word = 0          # the pump's previous word is 0 after boot-up
            self._tpdo.clear()           # status from before a reboot is no longer true
            self._status = None
            self._rebooted = False
            self._ready = True
        self.node.nmt.state = "OPERATIONAL"
        self._send_heartbeat()           # the pump's monitoring starts with our first one
        self._heartbeat_due = None       # this one stands for a heartbeat still due
        # Confirm: the pump handles frames in order, so this SDO answer comes
        # after it processed the NMT start (its heartbeat would wait for a SYNC).
        try:
            status_word = sdo[pp.STATUS_WORD.index].raw
        except (SdoCommunicationError, SdoAbortedError, can.CanError) as error:
            raise PumpNotResponding(f"pump node {self.node_id} did not answer after NMT start: "
                                    f"{error}") from error
        if not status_word & pp.Status.REMOTE_OK:
            raise PumpNotResponding(f"pump node {self.node_id} is not OPERATIONAL after NMT start "
                                    f"(status word 0x{status_word:04X})")

    # ----- bus time ------------------------------------------------------------------
    @property
    def sync_count(self) -> int:
        """The count of the latest SYNC seen (bus time in ticks); -1 before the first."""
        return self._sync_count

    def wait_sync(self, timeout_s: float) -> int | None:
        """Wait for the next SYNC; return its count, or None after timeout_s (of the clock).

        The frames are read here, in this thread. If the loop fell behind, the
        newest SYNC that has arrived is returned (the others are counted in
        stats["syncs_skipped"]). Before returning, the TPDOs of that SYNC are
        awaited briefly (`status_wait_s`) so that `status` is this cycle's, and
        our heartbeat is marked due: it leaves with the cycle's RPDO. A closed
        bus returns None at once (`bus_closed`), and later calls then wait at
        most DEAD_BUS_WAIT_S.
        """
        self._flush_heartbeat()          # the last cycle sent no RPDO: its heartbeat goes now
        if self._bus_closed:             # no frame will come: wait a little (on the clock), no spin
            self.clock.wait(self.clock.now() + min(timeout_s, DEAD_BUS_WAIT_S))
            return None
        if not self._run_bus_until(self._new_sync, timeout_s):
            return None
        sync = self._sync_count
        self.stats["syncs_skipped"] += sync - self._handed_sync - 1
        self._handed_sync = sync
        if self._ready and self.heartbeat_enabled and (
                self._last_heartbeat_sent_sync is None
                or sync - self._last_heartbeat_sent_sync >= self.heartbeat_period_syncs):
            self._heartbeat_due = sync
        if self._rebooted and self.auto_reinitialise:
            try:
                self.reinitialise()
            except PumpNotResponding as error:
                log.warning("re-initialising the pump failed (will retry): %s", error)
        if self._pump_state == pp.NMT_OPERATIONAL:
            self.wait_status(sync, self.status_wait_s)
        return sync

    def _new_sync(self) -> bool:
        return self._sync_count > self._handed_sync

    @property
    def sync_pending(self) -> bool:
        """A SYNC has been read that take_sync() has not reported yet."""
        return self._sync_count > self._sync_taken

    def take_sync(self) -> bool:
        """Did a SYNC come since the last call (what has arrived is read first)? The PDO
        trigger: a control cycle answers it."""
        self.poll()
        sync = self._sync_count
        if sync <= self._sync_taken:
            return False
        if self._sync_taken >= 0:
            self.stats["syncs_skipped"] += sync - self._sync_taken - 1
        self._sync_taken = sync
        return True

    @property
    def heartbeat_period_s(self) -> float:
        return self.heartbeat_period_syncs * SYNC_PERIOD_S

    @property
    def next_heartbeat_s(self) -> float:
        """When our next heartbeat is due on the clock (inf: none to send)."""
        if not (self._ready and self.heartbeat_enabled) or self._bus_closed:
            return math.inf
        if self._last_heartbeat_sent_t_s is None:
            return self.clock.now()
        return self._last_heartbeat_sent_t_s + self.heartbeat_period_s

    @property
    def next_sync_s(self) -> float:
        """When we produce the next SYNC (sync_producer; inf otherwise)."""
        if not (self.sync_producer and self._ready) or self._bus_closed:
            return math.inf
        if self._last_sync_sent_t_s is None:
            return self.clock.now()
        return self._last_sync_sent_t_s + self.sync_period_s

    def produce_sync(self, t_s: float) -> None:
        """Send a SYNC (sync_producer: no other node does): the pump answers it with its
        TPDOs, and it is this end's PDO trigger as any SYNC received (take_sync)."""
        self._send_frames((pp.SYNC_COB_ID, b""))
        self._last_sync_sent_t_s = t_s
        with self._lock:
            self._sync_count += 1
        self.stats["syncs"] += 1

    def begin_cycle(self, t_s: float) -> None:
        """A control cycle at clock time t_s: a due heartbeat goes with its RPDO (in the same
        send), and with `auto_reinitialise` a rebooted pump is configured again."""
        if t_s >= self.next_heartbeat_s:
            self._heartbeat_due = self._sync_count
        if self._rebooted and self.auto_reinitialise:
            try:
                self.reinitialise()
            except PumpNotResponding as error:
                log.warning("re-initialising the pump failed (will retry): %s", error)

    def send_heartbeat_if_due(self, t_s: float) -> bool:
        """Between cycles: our heartbeat, alone, when it is due at t_s (or one marked due by
        begin_cycle went without an RPDO)."""
        if self._heartbeat_due is None and t_s < self.next_heartbeat_s:
            return False
        self._heartbeat_due = self._sync_count
        self._flush_heartbeat()
        return True

    @property
    def bus_closed(self) -> bool:
        """The bus's connection was closed by the other end (or failed): no frame will come."""
        return self._bus_closed

    def bus_time_unix_s(self, sync: int | None = None) -> float | None:
        """Bus time of a SYNC from the last TIME frame (TIME precedes its tick's SYNC)."""
        sync = self._sync_count if sync is None else sync
        if self._time_unix_s is None:
            return None
        return self._time_unix_s + (sync - self._time_sync) * SYNC_PERIOD_S

    # ----- commands ------------------------------------------------------------------
    def command_rate(self, rate_mg_min: float) -> float:
        """Send one RPDO1: the setpoint for rate_mg_min, START edge if needed. Returns ml/h sent."""
        info = self._require_ready()
        if not (isinstance(rate_mg_min, (int, float)) and math.isfinite(rate_mg_min) and rate_mg_min >= 0):
            raise ValueError(f"rate_mg_min: must be a finite number >= 0, got {rate_mg_min!r}")
        raw = pp.setpoint_wire(info.mg_min_to_ml_h(rate_mg_min), info.rate_min_ml_h)
        word = 0
        status = self.status
        if status is None or not status.status_word & _INFUSING:
            blocked = status is not None and (status.alarm_flags or 0) & _STOPPING_FLAGS
            if not blocked and not self._prev_word & _START:
                word |= _START               # an edge: the previous word had START low
        self._send_rpdo(word, raw)
        return pp.wire_to_rate_ml_h(raw)

    def command_stop(self) -> None:
        """Send one RPDO1 holding STOP (the setpoint is left as it was)."""
        self._require_ready()
        self._send_rpdo(_STOP, self._setpoint_raw)

    def acknowledge_alarms(self) -> None:
        """ACK_ALARMS goes (as an edge) into the next command_rate/command_stop RPDO."""
        self._pulses |= _ACK_ALARMS

    def clear_volume(self) -> None:
        """CLEAR_VOLUME goes (as an edge) into the next RPDO."""
        self._pulses |= _CLEAR_VOLUME

    def _send_rpdo(self, word: int, setpoint_raw: int) -> None:
        for bit in _PULSE_BITS:
            if self._pulses & bit and not self._prev_word & bit:
                word |= bit
                self._pulses &= ~bit
        rpdo = (self._rpdo_cob_id, self._rpdo_layout.encode(
            {pp.COMMAND_WORD.index: word, pp.RATE_SETPOINT.index: setpoint_raw}))
        with self._lock:
            heartbeat, self._heartbeat_due = self._heartbeat_due, None
        if heartbeat is None or self._bus_closed:
            self._send_frames(rpdo)
        else:
            # the heartbeat first, as on the wire before: the pump sees it in this window
            self._send_frames(self._heartbeat_frame(), rpdo)
            self._heartbeat_sent(heartbeat)
        self._prev_word = word
        self._setpoint_raw = setpoint_raw
        self.stats["rpdo_tx"] += 1

    def _send_frames(self, *frames: tuple[int, bytes]) -> None:
        """(can_id, data) frames in order. On socketcand in one send, so one TCP segment
        (one wake-up of the hub and of the rig; four syscalls fewer than python-can's
        send per frame between TCP_CORK on and off); elsewhere through canopen."""
        if self._sock is None:
            for can_id, data in frames:
                self.network.send_message(can_id, data)
            return
        text = "".join(socketcand_send_text(can_id, data) for can_id, data in frames)
        self._counts.written += len(frames)
        with self.network.send_lock:
            self._sock.sendall(text.encode("ascii"))
            if self._tcp_quickack:          # as python-can's send with tcp_tune
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)

    def _flush_heartbeat(self) -> None:
        with self._lock:
            heartbeat, self._heartbeat_due = self._heartbeat_due, None
        if heartbeat is not None and not self._bus_closed:
            self._send_heartbeat(heartbeat)

    def _require_ready(self) -> PumpInfo:
        if not self._ready or self.info is None:
            raise RuntimeError("the pump client is not connected: call connect() first")
        return self.info

    # ----- what the pump said -------------------------------------------------------
    @property
    def status(self) -> PumpCanStatus | None:
        """The latest TPDO values (None before the first TPDO1); made once per change
        (the loop and command_rate both ask every cycle)."""
        with self._lock:
            if self._status is None:
                self._status = self._make_status()
            return self._status

    def _make_status(self) -> PumpCanStatus | None:
        first = self._tpdo.get(1)
        if first is None:
            return None
        sync, v1 = first
        v2 = self._tpdo.get(2, (None, {}))[1]
        v3 = self._tpdo.get(3, (None, {}))[1]
        rate_ml_h = pp.wire_to_rate_ml_h(v1[pp.ACTUAL_RATE.index])
        conc = self.info.concentration_mg_ml if self.info else math.nan
        def scaled(values, entry, convert):
            return convert(values[entry.index]) if entry.index in values else None
        return PumpCanStatus(
            sync=sync, status_word=v1[pp.STATUS_WORD.index], rate_actual_ml_h=rate_ml_h,
            rate_actual_mg_min=rate_ml_h * conc / 60.0,
            infused_ml=scaled(v2, pp.INFUSED_VOLUME, pp.wire_to_volume_ml),
            remaining_ml=scaled(v2, pp.REMAINING_VOLUME, pp.wire_to_volume_ml),
            pressure_mmhg=v3.get(pp.LINE_PRESSURE.index), alarm_flags=v3.get(pp.ALARM_FLAGS.index),
            error_register=v3.get(pp.ERROR_REGISTER.index))

    def wait_status(self, sync: int, timeout_s: float) -> PumpCanStatus | None:
        """Read the bus until TPDO1-3 sent after SYNC `sync` have arrived; the status or None."""
        def arrived():
            tpdo = self._tpdo
            return all(tpdo.get(n, (-1,))[0] >= sync for n in (1, 2, 3))
        if not self._run_bus_until(arrived, timeout_s):
            return None
        return self.status

    def emergencies(self) -> list[PumpEmergency]:
        """EMCYs received since the last call (and clears the list); reads what has arrived."""
        self.poll()
        with self._lock:
            got, self._emergencies = self._emergencies, []
        return got

    @property
    def pump_timeout_syncs(self) -> int:
        if self._pump_timeout_syncs is not None:
            return self._pump_timeout_syncs
        period_ms = self.info.producer_heartbeat_ms if self.info else 1000
        period_syncs = max(1, math.ceil(period_ms / (SYNC_PERIOD_S * 1000))) if period_ms else 1
        return 2 * period_syncs + 1

    @property
    def last_heartbeat_sent_sync(self) -> int | None:
        """The SYNC count at which we last sent our own heartbeat."""
        return self._last_heartbeat_sent_sync

    @property
    def pump_timeout_s(self) -> float:
        return self.pump_timeout_syncs * SYNC_PERIOD_S

    @property
    def last_pump_heartbeat_t_s(self) -> float | None:
        """The clock time at which the pump's last heartbeat (or boot-up) arrived."""
        return self._pump_heartbeat_t_s

    @property
    def last_pump_heartbeat_sync(self) -> int | None:
        """The SYNC count at which the pump's last heartbeat (or boot-up) arrived."""
        return self._pump_heartbeat_sync

    def pump_alive(self, now_sync: int | None = None) -> bool:
        """False once the pump has been silent for more than pump_timeout_syncs SYNCs."""
        now = self._sync_count if now_sync is None else now_sync
        last = self._pump_heartbeat_sync
        return last is not None and now - last <= self.pump_timeout_syncs

    @property
    def pump_rebooted(self) -> bool:
        """The pump booted again since we configured it: reinitialise() is needed."""
        return self._rebooted

    @property
    def pump_nmt_state(self) -> int | None:
        return self._pump_state

    # ----- reading the bus ----------------------------------------------------------------
    def poll(self) -> int:
        """Read and hand on the frames that have arrived, without waiting; how many.
        Nothing is read while another thread reads (it hands them on)."""
        with self._bus_lock:
            if self._bus_closed or not self._take_turn():
                return 0
        try:
            return self._read_batch()
        finally:
            self._end_turn()

    def _run_bus_until(self, done, timeout_s: float) -> bool:
        """Read and hand on frames until done() or timeout_s (of the clock); returns done().

        One thread reads at a time; the others wait and look at done() again
        after each batch it handed on (their frames are the same stream)."""
        clock = self.clock
        deadline = clock.now() + timeout_s
        while True:
            with self._bus_lock:
                while True:
                    if done():
                        return True
                    left = deadline - clock.now()
                    if self._bus_closed or left <= 0:
                        return False
                    if self._take_turn():
                        break
                    self._bus_waiters += 1
                    try:
                        self._bus_cond.wait(min(left, DEAD_BUS_WAIT_S))
                    finally:
                        self._bus_waiters -= 1
            try:
                if not self._frames and not done():
                    clock.wait(deadline, reply_expected=True)    # drains the bus (poll)
                self._read_batch()
            finally:
                self._end_turn()

    def _take_turn(self) -> bool:
        """Become the bus's reader (with _bus_lock held); False if another thread is.
        The reading thread may come back (a frame's handler that waits for SDO)."""
        me = threading.get_ident()
        if self._reader is None:
            self._reader, self._turns = me, 1
            return True
        if self._reader == me:
            self._turns += 1
            return True
        return False

    def _end_turn(self) -> None:
        with self._bus_lock:
            self._turns -= 1
            if self._turns == 0:
                self._reader = None
                if self._bus_waiters:
                    self._bus_cond.notify_all()

    def _read_batch(self) -> int:
        """The frames that have arrived, waiting at most timeout_s for the first; handed
        on in bus order to the network's subscribers (canopen's Network.notify, as its
        MessageListener does), at most MAX_FRAMES_PER_BATCH; how many."""
        frames = self._frames
        if not frames:
            self._receive()
        count = 0
        notify = self.network.notify
        while frames and count < MAX_FRAMES_PER_BATCH:
            can_id, data, timestamp = frames.popleft()   # first: a handler that reads goes on from here
            count += 1
            try:
                notify(can_id, data, timestamp)
            except Exception:   # a subscriber's bug must not stop the reading
                log.exception("handling CAN frame 0x%X", can_id)
        return count

    def _receive(self) -> None:
        """Into self._frames: what the bus holds now (never waits: the clock does)."""
        bus = self.network.bus
        if bus is None or self._bus_closed:
            self._bus_closed = True
            return
        reader = self._socketcand
        if reader is None:
            self._receive_python_can(bus)
            return
        frames = reader.read(0.0)
        if frames is None:
            if not self._bus_closed:
                log.warning("CAN bus closed by the other end (%s)", bus.channel_info)
            self._bus_closed = True
            self.clock.unwatch(self._counts)   # no frame will come: nothing to wait on
        elif frames:
            self._counts.read += len(frames)
            self._frames.extend(frames)

    def _receive_python_can(self, bus) -> None:
        try:
            msg = bus.recv(0.0)
            while msg is not None:
                self._counts.read += 1
                if not (msg.is_error_frame or msg.is_remote_frame):   # as canopen's MessageListener
                    self._frames.append((msg.arbitration_id, msg.data, msg.timestamp))
                if len(self._frames) >= MAX_FRAMES_PER_BATCH:
                    return
                msg = bus.recv(0.0)
        except (can.CanError, OSError, ValueError) as error:
            self.stats["bus_errors"] += 1
            if self.stats["bus_errors"] in (1, 100):
                log.warning("CAN receive failed: %s", error)

    def _read_sdo_response(self) -> bytes:
        """canopen's SdoClient.read_response, reading the bus in this thread while it waits."""
        sdo = self.node.sdo
        if not self._run_bus_until(lambda: not sdo.responses.empty(), sdo.RESPONSE_TIMEOUT):
            raise SdoCommunicationError("No SDO response received")
        return self._canopen_read_response()     # there is one: canopen's checks (abort)

    # ----- frame handlers (in the reading thread; never SDO here) ------------------------
    def _on_sync(self, can_id, data, timestamp) -> None:
        # DLC 0 by the profile; a counter byte, if any, is ignored
        with self._lock:
            self._sync_count += 1
        self.stats["syncs"] += 1

    def _on_time(self, can_id, data, timestamp) -> None:
        t_unix_s = pp.decode_time_of_day(bytes(data))
        if t_unix_s is None:
            self.stats["time_malformed"] += 1
            return
        self._time_unix_s = t_unix_s
        self._time_sync = self._sync_count + 1     # TIME is sent just before its tick's SYNC

    def _on_pump_heartbeat(self, state: int) -> None:
        with self._lock:
            self._pump_heartbeat_sync = self._sync_count
            self._pump_heartbeat_t_s = self.clock.now()
            previous, self._pump_state = self._pump_state, state
            if self._ready and (state == pp.NMT_BOOTUP or (
                    state == pp.NMT_PRE_OPERATIONAL and previous == pp.NMT_OPERATIONAL)):
                if not self._rebooted:
                    log.warning("pump node %d rebooted (state 0x%02X)", self.node_id, state)
                self._rebooted = True
        if state == pp.NMT_BOOTUP:
            self.stats["bootups_seen"] += 1
        if not self._seen_pump.is_set():   # Event.set takes a lock and notifies: once is enough
            self._seen_pump.set()

    def _on_tpdo(self, number: int, layout: _PdoLayout, data) -> None:
        values = layout.decode(data)
        if values is None:
            self.stats["tpdo_malformed"] += 1
            return
        with self._lock:
            self._tpdo[number] = (self._sync_count, values)
            self._status = None

    def _on_emcy(self, entry) -> None:
        emergency = PumpEmergency(self._sync_count, entry.code, entry.register,
                                  pp.alarms_from_emcy_data(entry.data))
        with self._lock:
            self._emergencies.append(emergency)
        if self.on_emergency is not None:
            try:
                self.on_emergency(emergency)
            except Exception:   # a consumer's bug must not stop the notifier
                log.exception("on_emergency callback")

    def _heartbeat_frame(self) -> tuple[int, bytes]:
        return pp.HEARTBEAT_COB_BASE + self.own_node_id, bytes([pp.NMT_OPERATIONAL])

    def _send_heartbeat(self, sync: int | None = None) -> None:
        self._send_frames(self._heartbeat_frame())
        self._heartbeat_sent(sync)

    def _heartbeat_sent(self, sync: int | None) -> None:
        self._last_heartbeat_sent_sync = self._sync_count if sync is None else sync
        self._last_heartbeat_sent_t_s = self.clock.now()
        self.stats["heartbeats_tx"] += 1

    def close(self) -> None:
        """Shut the bus; idempotent."""
        self._ready = False
        self._bus_closed = True          # a wait in another thread ends instead of spinning
        self.clock.unwatch(self._counts)
        if self.network.bus is not None:
            try:
                self.network.disconnect()
            except Exception:   # closing goes on
                log.exception("closing the CAN network")
