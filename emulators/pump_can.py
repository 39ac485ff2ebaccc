"""The syringe pump's CANopen face: a LocalNode from the profile's EDS on the rig's bus.

The object dictionary is protocol/pump.eds, the behaviour protocol/spec/canopen-pump.md.
The face sits on the shared pump model (emulators/pump_model.py) and runs in
the rig's single loop: no Notifier, no thread, no sleep, and nothing from
canopen that runs on the wall clock. It is a CANopen SYNC consumer: every SYNC
it receives on the COB-ID of 0x1005, whoever produced it, is answered at once
(the last RPDO1 applied, EMCY for alarm changes, then TPDO1-3 by their
transmission types), one set per SYNC. The rig calls (emulators/rig.py):

    face.service(t_s)        # whenever input may be there: drain bus.recv(0), dispatch
                             # (a SYNC among the frames is answered there and then)
    face.on_sync(t_s)        # the rig's own SYNC, just sent on the bus the face shares (which
                             # does not echo it): answered as a received one, then tick(t_s)
    face.tick(t_s)           # a tick with no SYNC of the rig's (`hil rig --no-sync`): EMCY for
                             # alarm changes, then timers(t_s)
    face.timers(t_s)         # at next_timer_s(): the producer heartbeat, the SYNC watch (0x1006)
    face.apply_pending(t_s)  # the rig as SYNC producer, after the barrier (or the realtime tick):
                             # the cycle's RPDO goes to the pump model, in force from t_s

canopen's LocalNode gives the SDO server and the data store; NMT, SYNC,
heartbeat (producer and consumer), PDOs and EMCY are done here in simulation time.
Reads of manufacturer objects return the pump's live values (read callback);
writes are checked against the EDS limits and the spec's rules (LocalNode
does not) and refused with the spec's abort codes, never clamped.

Mapping onto the pump model (see the spec's "Emulator notes"):
- alarm flags are the model's latched alarms (`pump.alarms`), by name, plus
  SETPOINT_REFUSED kept by this face; the model's generic FAULT (its one fault
  hook) is reported as AIR_IN_LINE, the profile's stopping, latched,
  fault-injector alarm;
- configuration objects (0x2000-0x2007) write the model's configuration; the
  model has no reconfiguration call, so `_set_pump_config` replaces its
  (frozen, validated) config, which it reads live.
"""
from __future__ import annotations

import dataclasses
import logging
import struct
from decimal import Decimal

import can
import canopen
from canopen.sdo import SdoAbortedError

from emulators.canbus_local import frame_sender
from emulators.faces import NullLink
from emulators.pump_model import PumpRefusal, RefusalCode, SyringePump
from protocol import pump_profile as pp

log = logging.getLogger("hil.pump_can")

MAX_FRAMES_PER_SERVICE = 10_000   # keeps one service() call bounded under a flood
MAX_SDO_SEGMENTED_BYTES = 1024    # a segmented SDO download longer than this is aborted
_ABORT_LENGTH_TOO_HIGH = 0x06070012   # CiA 301: length of service parameter too high
_ABORT_COMMAND_SPECIFIER = 0x05040001  # CiA 301: command specifier not valid
_EPS_S = 1e-9
_HOST_LOSS = {pp.HOST_LOSS_STOP: "stop", pp.HOST_LOSS_KEEP_RATE: "keep"}
_CONFIG_INDICES = range(0x2000, 0x2008)
_TRANSMISSION_TYPES = {(pp.RPDO1_COMM, 2)} | {(comm, 2) for comm in pp.TPDO_COMM}
_COB_ID_OBJECTS = {(pp.RPDO1_COMM, 1)} | {(comm, 1) for comm in pp.TPDO_COMM}
# Plain ints of the profile's flags: status_word runs every tick, and IntFlag operations
# cost a Python call each.
_STATUS_INFUSING, _STATUS_STOPPED = int(pp.Status.INFUSING), int(pp.Status.STOPPED)
_STATUS_ALARM_ACTIVE, _STATUS_REMOTE_OK = int(pp.Status.ALARM_ACTIVE), int(pp.Status.REMOTE_OK)
_STATUS_COMMAND_REFUSED = int(pp.Status.COMMAND_REFUSED)
_ALARM_STATUS_BITS = tuple((int(alarm), int(bit)) for alarm, bit in pp.ALARM_STATUS_BITS.items())


def bus_fds(bus: can.BusABC) -> list[int]:
    """The file descriptor(s) to wait on for the bus's input; [] means: poll."""
    try:
        return [bus.fileno()]          # socketcan and others
    except (NotImplementedError, AttributeError, OSError, ValueError):
        pass
    # python-can's socketcand client has no fileno(); its TCP socket is a
    # name-mangled private attribute. A hack in one place: if python-can renames
    # it, the rig simply polls the face (it services the CAN face on every pass).
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    try:
        return [sock.fileno()] if sock is not None else []
    except OSError:
        return []


def _set_pump_config(pump: SyringePump, **changes) -> None:
    """Change the pump model's configuration (raises ValueError naming the field).

    The model reads these fields from `pump.config` when it uses them, so
    replacing the frozen config (validated by PumpConfig) is how an SDO
    configuration write takes effect.
    """
    pump.config = dataclasses.replace(pump.config, **changes)


class _PumpSdoServer(canopen.sdo.SdoServer):
    """canopen's SDO server with a bounded segmented download.

    canopen appends every download segment to its buffer without a limit, so a
    host sending segments without end grew the pump without bound (7 bytes a
    frame). Every object of the pump is far shorter than MAX_SDO_SEGMENTED_BYTES:
    past it the transfer is aborted (0x06070012) and ended. A segment with no
    transfer in progress is aborted with 0x05040001 (canopen raised
    AttributeError there and logged a traceback per frame).
    """

    def segmented_download(self, command, request):
        if self._buffer is None:
            raise SdoAbortedError(_ABORT_COMMAND_SPECIFIER)
        if len(self._buffer) >= MAX_SDO_SEGMENTED_BYTES:
            self._buffer = None
            raise SdoAbortedError(_ABORT_LENGTH_TOO_HIGH)
        super().segmented_download(command, request)


class _PumpNode(canopen.LocalNode):
    """canopen's LocalNode without its NMT slave: the face does NMT and heartbeat itself.

    LocalNode registers NmtSlave.on_write for 0x1017, which starts a wall-clock
    heartbeat thread, and subscribes NmtSlave.on_command to 0x000 (which raises
    on a short frame). Both are removed here.
    """

    def __init__(self, node_id: int, od):
        super().__init__(node_id, od)
        self._write_callbacks.remove(self.nmt.on_write)
        self.sdo = _PumpSdoServer(self.sdo.rx_cobid, self.sdo.tx_cobid, self)

    def associate_network(self, network) -> None:
        super().associate_network(network)
        network.unsubscribe(pp.NMT_COB_ID, self.nmt.on_command)


class _Layout:
    """A static PDO mapping read from the object dictionary (the EDS), packed and unpacked
    with one struct.Struct: what canopen's per-variable encode_raw/decode_raw give, in one
    call (the TPDOs are encoded on every SYNC, the RPDO decoded every cycle)."""

    def __init__(self, od, mapping_index: int):
        record = od[mapping_index]
        self.variables = []
        formats = []
        for sub in range(1, record[0].default + 1):
            entry = record[sub].default
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            obj = od[index]
            var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]
            if len(var) != bits:
                raise ValueError(f"EDS mapping 0x{mapping_index:04X}:{sub} maps {bits} bits of a "
                                 f"{len(var)}-bit object")
            packer = var.STRUCT_TYPES.get(var.data_type)
            if type(packer) is not struct.Struct:
                raise ValueError(f"EDS mapping 0x{mapping_index:04X}:{sub} maps 0x{index:04X}, "
                                 f"whose type has no struct format")
            self.variables.append(var)
            formats.append(packer.format.lstrip("<"))
        self.struct = struct.Struct("<" + "".join(formats))
        self.size_bytes = self.struct.size
        self.keys = tuple((v.index, v.subindex) for v in self.variables)

    def encode(self, values) -> bytes:
        """The raw values, in mapping order."""
        try:
            return self.struct.pack(*values)
        except struct.error:
            raise ValueError("Value does not fit in specified type") from None   # as encode_raw

    def decode(self, data: bytes) -> dict | None:
        """{(index, sub): raw} from the first size_bytes; None if the frame is too short."""
        if len(data) < self.size_bytes:
            return None
        return dict(zip(self.keys, self.struct.unpack_from(data)))


@dataclasses.dataclass(frozen=True)
class _CommParameters:
    """What the SYNC answer, the timers and the heartbeat consumer read of the object
    dictionary every tick."""

    tpdos: tuple          # (cob_id, every_n_syncs, layout, value getters) of each enabled TPDO
    heartbeat_ms: int     # 0x1017, the producer heartbeat time
    consumer_entry: int   # 0x1016:1, the watched node << 16 | time_ms
    sync_cycle_us: int    # 0x1006, the communication cycle period (0: SYNC not watched)


def _bits(flags: int):
    bit = 1
    while bit <= flags:
        if flags & bit:
            yield bit
        bit <<= 1


class CanopenPumpFace:
    """The pump as a CANopen node (NMT slave) on `bus`; see the module docstring."""

    def __init__(self, bus: can.BusABC, pump: SyringePump, node_id: int = pp.DEFAULT_NODE_ID,
                 link=None, serial_number: int = 0, t_s: float = 0.0):
        if isinstance(node_id, bool) or not isinstance(node_id, int) or not 1 <= node_id <= 127:
            raise ValueError(f"node_id: must be an integer 1..127, got {node_id!r}")
        if isinstance(serial_number, bool) or not isinstance(serial_number, int) \
                or not 0 <= serial_number <= 0xFFFFFFFF:
            raise ValueError(f"serial_number: must be an integer 0..0xFFFFFFFF, got {serial_number!r}")
        self.bus = bus
        self._send_frame = frame_sender(bus)   # canopen's send_message would build a can.Message
        self.pump = pump
        self.node_id = node_id
        self.link = link if link is not None else NullLink()
        self.serial_number = serial_number
        self.od = pp.load_od(node_id)
        self.network = canopen.Network(bus)     # no connect(): no Notifier thread
        self.node = _PumpNode(node_id, self.od)
        self.network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        # first, so that every SDO write drops what is kept of the OD, whatever _on_write does
        self.node.add_write_callback(self._drop_comm_parameters)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(pp.NMT_COB_ID, self._on_nmt)
        self.network.subscribe(pp.TIME_COB_ID, self._on_time_frame)   # SYNC: at 0x1005's, _resubscribe
        self._rpdo_layout = _Layout(self.od, pp.RPDO1_MAPPING)
        self._tpdo_layouts = [_Layout(self.od, index) for index in pp.TPDO_MAPPING]
        self._boot_config = pump.config
        self._boot_occlusion_mmhg = pump.occlusion_threshold_mmhg
        self.stats = {key: 0 for key in (
            "frames", "sdo_requests", "nmt", "rpdo", "rpdo_short", "rpdo_ignored",
            "heartbeats_rx", "sync_rx", "time_rx", "malformed", "ignored", "errors", "bus_errors",
            "emcy_tx", "tpdo_tx", "heartbeats_tx", "boots", "setpoints_refused", "starts_refused",
            "sync_lost")}
        self.state = pp.NMT_PRE_OPERATIONAL
        self._now_s = t_s
        self._closed = False
        self._powered = pump.powered
        self._subscribed: dict[str, int] = {}
        self._history: list[int] = []
        self._live_values = self._live_table()
        self._comm: _CommParameters | None = None    # see _comm_parameters
        self._boot(t_s)

    # ----- the rig's calls -------------------------------------------------------------
    def fds(self) -> list[int]:
        return bus_fds(self.bus)

    def service(self, t_s: float) -> None:
        """Handle every frame available now (bus.recv(timeout=0) until None)."""
        self._now_s = t_s
        live = self._alive(t_s)
        for _ in range(MAX_FRAMES_PER_SERVICE):
            try:
                msg = self.bus.recv(timeout=0)
            except (can.CanError, OSError) as error:
                self.stats["bus_errors"] += 1
                if self.stats["bus_errors"] in (1, 100):
                    log.warning("CAN receive failed: %s", error)
                return
            if msg is None:
                return
            self.stats["frames"] += 1
            if live and not self._closed:
                self._dispatch(msg)

    def on_sync(self, t_s: float, data: bytes = b"") -> None:
        """The caller (the rig's SYNC producer) has just sent SYNC on the bus this face shares:
        a bus does not echo a node its own frames, so it is handed over here and answered as any
        SYNC received (on 0x1005's COB-ID only), then the tick boundary (tick)."""
        self._now_s = t_s
        if self._closed or not self._alive(t_s):
            return
        self._deliver(pp.SYNC_COB_ID, bytes(data), t_s)
        self.tick(t_s)

    publish = on_sync   # the Face protocol's name for the tick boundary

    def tick(self, t_s: float) -> None:
        """A tick boundary of the rig's: alarm changes by EMCY (none left if a SYNC has just
        reported them), then the timers that are due."""
        self._now_s = t_s
        if self._closed or not self._alive(t_s):
            return
        if self.state != pp.NMT_STOPPED:
            self._send_alarm_changes()
        self.timers(t_s)

    def timers(self, t_s: float) -> None:
        """What is due at bus time t_s (see next_timer_s): the producer heartbeat (0x1017),
        the SYNC watch (0x1006)."""
        self._now_s = t_s
        if self._closed or not self._alive(t_s):
            return
        comm = self._comm or self._comm_parameters()
        period_ms = comm.heartbeat_ms
        if period_ms and (self._next_heartbeat_s is None or t_s >= self._next_heartbeat_s - _EPS_S):
            self._send(pp.HEARTBEAT_COB_BASE + self.node_id, bytes([self.state]))
            self.stats["heartbeats_tx"] += 1
            period_s = period_ms / 1000
            base = t_s if self._next_heartbeat_s is None else self._next_heartbeat_s
            self._next_heartbeat_s = base + period_s
            if self._next_heartbeat_s <= t_s + _EPS_S:    # fell behind: restart the phase
                self._next_heartbeat_s = t_s + period_s
        deadline = self._sync_deadline_s(comm)
        if deadline is not None and t_s >= deadline - _EPS_S:
            self._sync_lost = True
            self.stats["sync_lost"] += 1
            self._emcy(pp.EMCY_SYNC_LOST, self._reported_flags)
            self.link.event("can_sync_lost", cycle_us=comm.sync_cycle_us, last_sync_s=self._last_sync_s)

    def next_timer_s(self) -> float | None:
        """The bus time of the next timer (heartbeat, SYNC watch) after the last call; None if
        none is set. A heartbeat due "at the next call" (after boot-up or a write of 0x1017)
        waits for the rig's next tick."""
        if self._closed or not self.pump.powered:
            return None
        comm = self._comm or self._comm_parameters()
        due = self._next_heartbeat_s if comm.heartbeat_ms else None
        deadline = self._sync_deadline_s(comm)
        if deadline is not None and (due is None or deadline < due):
            due = deadline
        return due

    def _sync_deadline_s(self, comm: _CommParameters) -> float | None:
        if (not comm.sync_cycle_us or self._last_sync_s is None or self._sync_lost
                or self.state == pp.NMT_STOPPED):
            return None
        return self._last_sync_s + pp.SYNC_TIMEOUT_CYCLES * comm.sync_cycle_us / 1e6

    def apply_pending(self, t_s: float) -> None:
        """The RPDO received in this cycle: command-word edges, then the setpoint."""
        self._now_s = t_s
        pending, self._pending = self._pending, None
        if pending is None or self._closed or not self._alive(t_s) or self.state != pp.NMT_OPERATIONAL:
            return
        word, setpoint_raw = pending
        self._apply_command_word(word)
        self._apply_setpoint(setpoint_raw)

    def close(self) -> None:
        """Stop answering; the bus belongs to the rig, which shuts it down."""
        self._closed = True

    # ----- fault injection -------------------------------------------------------------
    def power_loss(self) -> None:
        """The pump loses power: it stops and the node goes silent."""
        if self.pump.powered:
            self.pump.power_loss()
        self._alive(self._now_s)

    def power_on(self, t_s: float) -> None:
        """Power comes back: boot-up, PRE-OPERATIONAL, alarms reported again by EMCY."""
        self.pump.power_on()
        self._now_s = t_s
        self._alive(t_s)

    @property
    def alarm_flags(self) -> int:
        """0x2115 now: the model's latched alarms as profile bits, plus SETPOINT_REFUSED."""
        flags = pp.Alarm.SETPOINT_REFUSED if self._setpoint_refused else 0
        for alarm in self.pump.alarms:
            flags |= self._alarm_bit(alarm)
        return int(flags)

    @staticmethod
    def _alarm_bit(alarm) -> int:
        bit = pp.Alarm.__members__.get(alarm.name)
        if bit is None and alarm.name == "FAULT":
            bit = pp.Alarm.AIR_IN_LINE
        return int(bit or 0)

    # ----- boot, power, NMT ------------------------------------------------------------
    def _alive(self, t_s: float) -> bool:
        """Follow the model's power: silent while off, boot-up when it comes back."""
        if not self.pump.powered:
            if self._powered:
                self._powered = False
                self._pending = None
                self.link.event("can_node_silent", reason="power_loss")
            return False
        if not self._powered:
            self._powered = True
            self._restore_configuration()
            self.node.data_store.clear()
            self._history.clear()
            self._boot(t_s)
        return True

    def _boot(self, t_s: float) -> None:
        """Boot-up message, PRE-OPERATIONAL, process state of a fresh node."""
        self.state = pp.NMT_PRE_OPERATIONAL
        self._prev_word = 0
        self._pending = None
        self._command_refused = False
        self._setpoint_refused = False
        self._last_setpoint = None        # (raw as received, rate_set_ml_h it gave)
        self._reported_flags = 0          # EMCY baseline: every present alarm is reported again
        self._sync_count = 0              # SYNCs received since boot-up
        self._last_sync_s = None          # SYNC watch (0x1006): starts with the first one received
        self._sync_lost = False
        self._next_heartbeat_s = None     # first heartbeat at the rig's next tick
        self._monitoring = False          # consumer heartbeat: starts with the first one received
        self._comm = None                 # the object dictionary was reset: read it again
        self._resubscribe()
        self.stats["boots"] += 1
        if self.pump.powered:
            self._send(pp.HEARTBEAT_COB_BASE + self.node_id, bytes([pp.NMT_BOOTUP]))
        self.link.event("can_boot_up", node_id=self.node_id)

    def _restore_configuration(self) -> None:
        """Configuration objects back to their power-on values (the pump's configuration)."""
        if self.pump.config != self._boot_config:
            self.pump.config = self._boot_config
        if self.pump.occlusion_threshold_mmhg != self._boot_occlusion_mmhg:
            self._model(self.pump.set_occlusion_threshold_mmhg, self._boot_occlusion_mmhg)

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) < 2:
            self.stats["malformed"] += 1
            return
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        self.stats["nmt"] += 1
        if command == 0x01:
            self._enter(pp.NMT_OPERATIONAL)
        elif command == 0x02:
            self._enter(pp.NMT_STOPPED)
        elif command == 0x80:
            self._enter(pp.NMT_PRE_OPERATIONAL)
        elif command in (0x81, 0x82):
            self._reset(node=command == 0x81)
        else:
            self.stats["malformed"] += 1

    def _enter(self, state: int) -> None:
        old = self.state
        if state == old:
            return
        if old == pp.NMT_OPERATIONAL:
            self._leave_operational()
        self.state = state
        if state == pp.NMT_STOPPED:
            self._stop_monitoring()
            self._stop_sync_watch()
        self.link.event("can_nmt_state", state=state)
        if state == pp.NMT_OPERATIONAL:
            self.link.host_took_control()

    def _leave_operational(self) -> None:
        """A deliberate NMT change is not a comms loss: stop without an alarm."""
        self._pending = None
        if self.pump.running:
            self._model(self.pump.stop)

    def _reset(self, node: bool) -> None:
        if self.state == pp.NMT_OPERATIONAL or self.pump.running:
            self._leave_operational()
        self._stop_monitoring()
        if node:      # reset node: configuration too, and the error history
            self._restore_configuration()
            self.node.data_store.clear()
            self._history.clear()
        else:         # reset communication: 0x1000-0x1FFF only
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
        self._boot(self._now_s)

    def _stop_sync_watch(self) -> None:
        """The SYNC watch starts again with the next SYNC (a loss reported is cleared)."""
        self._last_sync_s = None
        if self._sync_lost:
            self._sync_lost = False
            if self.state != pp.NMT_STOPPED:
                self._emcy(pp.EMCY_ERROR_RESET, self._reported_flags)

    def _stop_monitoring(self) -> None:
        self._monitoring = False
        if self.pump.powered and self.pump.watchdog_armed:
            self._model(self.pump.disarm_watchdog)

    # ----- frames ---------------------------------------------------------------------
    def _dispatch(self, msg: can.Message) -> None:
        # not is_rx: a bus that echoes our own frames (receive_own_messages) gives them back
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or not msg.is_rx:
            self.stats["ignored"] += 1
            return
        can_id = msg.arbitration_id
        if can_id == self.node.sdo.rx_cobid:
            if self.state == pp.NMT_STOPPED:     # no SDO in STOPPED
                self.stats["ignored"] += 1
                return
            self.stats["sdo_requests"] += 1
        self._deliver(can_id, msg.data, msg.timestamp)

    def _deliver(self, can_id: int, data, timestamp) -> None:
        if can_id not in self.network.subscribers:
            self.stats["ignored"] += 1
            return
        try:
            self.network.notify(can_id, data, timestamp)
        except Exception:   # wire input never raises out of the face
            self.stats["errors"] += 1
            log.exception("handling CAN frame 0x%03X %s", can_id, bytes(data).hex())

    def _resubscribe(self) -> None:
        """(Re)subscribe SYNC, the RPDO and the watched heartbeat at their current COB-IDs."""
        handlers = {"sync": self._on_sync_frame, "rpdo": self._on_rpdo,
                    "heartbeat": self._on_consumer_heartbeat}
        for key, can_id in self._subscribed.items():
            if self.network.subscribers.get(can_id):
                self.network.unsubscribe(can_id, handlers[key])
        self._subscribed = {"sync": self._od_raw(pp.COB_ID_SYNC.index, 0) & 0x7FF}
        rpdo_cob = self._od_raw(pp.RPDO1_COMM, 1)
        if not rpdo_cob & 0x80000000:
            self._subscribed["rpdo"] = rpdo_cob & 0x7FF
        entry = self._od_raw(pp.CONSUMER_HEARTBEAT_1.index, 1)
        watched, time_ms = (entry >> 16) & 0xFF, entry & 0xFFFF
        if 1 <= watched <= 127 and time_ms:
            self._subscribed["heartbeat"] = pp.HEARTBEAT_COB_BASE + watched
        for key, can_id in self._subscribed.items():
            self.network.subscribe(can_id, handlers[key])

    def _on_sync_frame(self, can_id, data, timestamp) -> None:
        """A SYNC (from the bus, or the rig's own by on_sync), at bus time _now_s: the last RPDO1
        applied, EMCY for alarm changes, then the TPDOs of this SYNC (type n: when the SYNC
        counter, if the SYNC carries one, else the count of SYNCs since boot-up, is a multiple
        of n). A malformed SYNC (counter 0 or above 240, 2 bytes or more) is counted, ignored."""
        counter = pp.sync_counter(bytes(data))
        if counter is None:
            self.stats["malformed"] += 1
            return
        self.stats["sync_rx"] += 1
        t_s = self._now_s
        self._sync_count += 1
        if self.state != pp.NMT_STOPPED:
            if (self._comm or self._comm_parameters()).sync_cycle_us:
                self._last_sync_s = t_s
            if self._sync_lost:
                self._sync_lost = False
                self._emcy(pp.EMCY_ERROR_RESET, self._reported_flags)
                self.link.event("can_sync_resumed")
        self.apply_pending(t_s)
        if self.state != pp.NMT_STOPPED:
            self._send_alarm_changes()
        comm = self._comm or self._comm_parameters()
        if self.state == pp.NMT_OPERATIONAL:
            number = counter or self._sync_count
            for cob_id, every, layout, getters in comm.tpdos:
                if number % every:
                    continue
                self._send(cob_id, layout.encode([value() for value in getters]))
                self.stats["tpdo_tx"] += 1

    def _on_time_frame(self, can_id, data, timestamp) -> None:
        if pp.decode_time_of_day(bytes(data)) is None:
            self.stats["malformed"] += 1
        else:
            self.stats["time_rx"] += 1

    def _on_consumer_heartbeat(self, can_id, data, timestamp) -> None:
        if len(data) < 1:
            self.stats["malformed"] += 1
            return
        self.stats["heartbeats_rx"] += 1
        if self.state == pp.NMT_STOPPED:
            return
        time_ms = (self._comm or self._comm_parameters()).consumer_entry & 0xFFFF
        if not time_ms:
            return
        if not self._monitoring:
            self._model(self.pump.arm_watchdog, time_ms / 1000, self._now_s)
            self._monitoring = True
        self._model(self.pump.host_alive, self._now_s)

    def _on_rpdo(self, can_id, data, timestamp) -> None:
        if self.state != pp.NMT_OPERATIONAL:
            self.stats["rpdo_ignored"] += 1
            return
        values = self._rpdo_layout.decode(data)
        if values is None:
            self.stats["rpdo_short"] += 1
            self._emcy(pp.EMCY_RPDO_LENGTH, self._reported_flags)
            if self.stats["rpdo_short"] in (1, 10, 100, 1000):
                self.link.event("can_rpdo_short", length=len(data), count=self.stats["rpdo_short"])
            return
        self.stats["rpdo"] += 1
        self._pending = (values[(pp.COMMAND_WORD.index, 0)], values[(pp.RATE_SETPOINT.index, 0)])
        self.link.command_received()

    # ----- the command word and the setpoint -------------------------------------------
    def _apply_command_word(self, word: int) -> None:
        if not word & ~self._prev_word:      # no bit rose (the usual cycle): no edge, no IntFlag
            self._prev_word = word & 0xFFFF
            return
        edges = pp.rising_edges(self._prev_word, word)
        self._prev_word = word & 0xFFFF
        if pp.Command.STOP in edges:
            self._model(self.pump.stop)
            self._command_refused = False
        if pp.Command.ACK_ALARMS in edges:
            cleared = self._model(self.pump.acknowledge_alarms)
            if cleared:
                self.link.event("can_alarms_acknowledged", alarms=sorted(a.name for a in cleared))
        if pp.Command.CLEAR_VOLUME in edges:
            self._model(self.pump.clear_volume_infused)
        if pp.Command.START in edges and pp.Command.STOP not in edges:
            reason = "not NMT operational" if self.state != pp.NMT_OPERATIONAL else None
            if reason is None:
                try:
                    self.pump.start()
                except PumpRefusal as refusal:
                    reason = refusal.message
            self._command_refused = reason is not None
            if reason is not None:
                self.stats["starts_refused"] += 1
                self.link.event("can_start_refused", reason=reason)

    def _apply_setpoint(self, raw: int) -> int | None:
        """Give the setpoint to the pump; None if accepted, else the SDO abort code."""
        pump = self.pump
        if self._last_setpoint == (raw, pump.rate_set_ml_h):
            self._setpoint_refused = False     # the same accepted value again: no change
            return None
        min_raw = round(pump.config.rate_min_ml_h * pp.RATE_WIRE_PER_ML_H)
        max_raw = round(pump.rate_limit_ml_h * pp.RATE_WIRE_PER_ML_H)
        too = pp.ABORT_VALUE_TOO_HIGH if raw > max_raw else pp.ABORT_VALUE_TOO_LOW
        if not pp.setpoint_acceptable(raw, min_raw, max_raw):
            code, reason = too, f"outside 0 or [{min_raw}, {max_raw}] x 0.01 ml/h"
        else:
            try:
                accepted = pump.set_rate(Decimal(raw) / pp.RATE_WIRE_PER_ML_H)
            except PumpRefusal as refusal:
                code = pp.ABORT_DEVICE_STATE if refusal.code in (
                    RefusalCode.ALARM_ACTIVE, RefusalCode.POWERED_OFF) else too
                reason = refusal.message
            else:
                self._last_setpoint = (raw, accepted)
                self._setpoint_refused = False
                return None
        self.stats["setpoints_refused"] += 1
        if not self._setpoint_refused:
            self.link.event("can_setpoint_refused", setpoint_raw=raw, reason=reason)
        self._setpoint_refused = True
        return code

    def _model(self, operation, *args):
        """A host operation on the model that the protocol does not answer."""
        try:
            return operation(*args)
        except PumpRefusal as refusal:
            log.info("pump refused %s: %s", getattr(operation, "__name__", operation), refusal.message)
            return None

    # ----- outputs --------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self._send_frame(can_id, data)
        except (can.CanError, OSError) as error:
            self.stats["bus_errors"] += 1
            if self.stats["bus_errors"] in (1, 100):
                log.warning("CAN send failed: %s", error)

    def _emcy(self, code: int, flags: int) -> None:
        if code != pp.EMCY_ERROR_RESET:
            self._history.insert(0, code)
            del self._history[pp.ERROR_HISTORY_DEPTH:]
        cob_id = self._od_raw(pp.COB_ID_EMCY.index, 0)
        if cob_id & 0x80000000:
            return
        payload = struct.pack("<HB", code, self._error_register(flags)) + pp.emcy_data(flags)
        self._send(cob_id & 0x7FF, payload)
        self.stats["emcy_tx"] += 1

    def _send_alarm_changes(self) -> None:
        """One EMCY per alarm raised (its code) or cleared (0x0000) since the last report."""
        now, old = self.alarm_flags, self._reported_flags
        for bit in _bits(old & ~now):
            self._reported_flags &= ~bit
            self._emcy(pp.EMCY_ERROR_RESET, self._reported_flags)
        for bit in _bits(now & ~old):
            self._reported_flags |= bit
            self._emcy(pp.EMCY_CODES.get(pp.Alarm(bit), 0xFF00), self._reported_flags)

    def _error_register(self, flags: int) -> int:
        """0x1001: the alarm flags' (pump_profile.error_register), plus generic and
        communication while SYNC is lost (0x1006)."""
        register = pp.error_register(flags)
        if self._sync_lost:
            register |= pp.ERROR_REGISTER_GENERIC | pp.ERROR_REGISTER_COMMUNICATION
        return register

    def status_word(self) -> int:
        pump, flags = self.pump, self.alarm_flags
        word = _STATUS_INFUSING if pump.running else _STATUS_STOPPED
        if flags:
            word |= _STATUS_ALARM_ACTIVE
        if self.state == pp.NMT_OPERATIONAL and not (self._monitoring and pump.host_lost):
            word |= _STATUS_REMOTE_OK
        for alarm, status_bit in _ALARM_STATUS_BITS:
            if flags & alarm:
                word |= status_bit
        if self._command_refused:
            word |= _STATUS_COMMAND_REFUSED
        return word

    # ----- the object dictionary ------------------------------------------------------
    def _comm_parameters(self) -> _CommParameters:
        """Read (and keep) what the face reads of the object dictionary every tick. Only an
        SDO write or a reset changes these objects, and both drop what is kept."""
        tpdos = []
        for comm, layout in zip(pp.TPDO_COMM, self._tpdo_layouts):
            cob_id, every = self._od_raw(comm, 1), self._od_raw(comm, 2)
            if not cob_id & 0x80000000 and 1 <= every <= 240:
                getters = tuple(self._live_values[v.index] for v in layout.variables)   # all live
                tpdos.append((cob_id & 0x7FF, every, layout, getters))
        self._comm = _CommParameters(tuple(tpdos), self._od_raw(pp.PRODUCER_HEARTBEAT_MS.index, 0),
                                     self._od_raw(pp.CONSUMER_HEARTBEAT_1.index, 1),
                                     self._od_raw(pp.COMM_CYCLE_PERIOD_US.index, 0))
        return self._comm

    def _drop_comm_parameters(self, **_) -> None:
        # a write callback, run before LocalNode stores the value: the next reader reads it again
        self._comm = None

    def _od_raw(self, index: int, subindex: int):
        """A value as the node holds it: live, else stored by SDO, else the EDS value or
        default. What `node.get_data` gives, decoded, without encoding a default only to
        decode it again."""
        live = self._live(index, subindex)
        if live is not None:
            return live
        obj = self.od[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]
        stored = self.node.data_store.get(index, {}).get(subindex)
        if stored is not None:
            return var.decode_raw(stored)
        return var.value if var.value is not None else var.default

    def _live(self, index: int, subindex: int):
        """The raw value of an object that reflects the pump now; None for stored ones."""
        if index == pp.ERROR_HISTORY_COUNT.index:
            if subindex == 0:
                return len(self._history)
            return self._history[subindex - 1] if subindex <= len(self._history) else 0
        if (index, subindex) == (pp.SERIAL_NUMBER.index, pp.SERIAL_NUMBER.subindex):
            return self.serial_number
        live = self._live_values.get(index)
        return live() if live is not None else None

    def _live_table(self) -> dict:
        """index -> the function giving its live raw value (built once: TPDOs read it every tick).
        Each reads the pump and its config when called: an SDO write replaces the config."""
        pump = self.pump
        return {
            pp.ERROR_REGISTER.index: lambda: self._error_register(self.alarm_flags),
            pp.CONCENTRATION.index: lambda: round(pump.config.concentration_mg_ml * pp.CONCENTRATION_WIRE_PER_MG_ML),
            pp.SYRINGE_SIZE.index: lambda: pump.config.syringe_ml,
            pp.SYRINGE_FILL_VOLUME.index: lambda: round(pump.loaded_ml * pp.VOLUME_WIRE_PER_ML),
            pp.RATE_MIN.index: lambda: round(pump.config.rate_min_ml_h * pp.RATE_WIRE_PER_ML_H),
            pp.RATE_MAX.index: lambda: round(pump.rate_limit_ml_h * pp.RATE_WIRE_PER_ML_H),
            pp.NEAR_EMPTY_THRESHOLD.index: lambda: round(pump.config.near_empty_ml * pp.VOLUME_WIRE_PER_ML),
            pp.OCCLUSION_LIMIT.index: lambda: pump.occlusion_threshold_mmhg,
            pp.HOST_LOSS_ACTION.index: lambda: (pp.HOST_LOSS_KEEP_RATE if pump.config.on_host_loss == "keep"
                                                else pp.HOST_LOSS_STOP),
            pp.COMMAND_WORD.index: lambda: self._prev_word,
            pp.RATE_SETPOINT.index: lambda: round(pump.rate_set_ml_h * pp.RATE_WIRE_PER_ML_H),
            pp.STATUS_WORD.index: self.status_word,
            pp.ACTUAL_RATE.index: lambda: round(pump.rate_actual_ml_h * pp.RATE_WIRE_PER_ML_H),
            pp.INFUSED_VOLUME.index: lambda: max(0, round(pump.infused_ml * pp.VOLUME_WIRE_PER_ML)),
            pp.REMAINING_VOLUME.index: lambda: max(0, round(pump.remaining_ml * pp.VOLUME_WIRE_PER_ML)),
            pp.LINE_PRESSURE.index: lambda: max(-32768, min(32767, round(pump.pressure_mmhg))),
            pp.ALARM_FLAGS.index: lambda: self.alarm_flags,
        }

    def _check_subindex(self, index, subindex) -> None:
        # LocalNode answers any sub-index of a VAR object with the VAR; CiA 301: only sub 0 exists
        if subindex and isinstance(self.od[index], canopen.objectdictionary.ODVariable):
            raise SdoAbortedError(0x06090011)

    def _on_read(self, index, subindex, od, **_):
        self._check_subindex(index, subindex)
        return self._live(index, subindex)

    def _on_write(self, index, subindex, od, data, **_):
        """Check and apply an SDO write; raise SdoAbortedError to refuse it."""
        self._check_subindex(index, subindex)
        value = od.decode_raw(data)
        key = (index, subindex)
        if index == pp.COMMAND_WORD.index:
            self._apply_command_word(value)       # SDO acts at once
            return
        if index == pp.RATE_SETPOINT.index:       # refused as from an RPDO, and aborted
            code = self._apply_setpoint(value)
            if code is not None:
                raise SdoAbortedError(code)
            return
        if index in _CONFIG_INDICES and self.pump.running:
            raise SdoAbortedError(pp.ABORT_DEVICE_STATE)
        if key in _TRANSMISSION_TYPES:
            if not (od.min or 0) <= value <= (od.max if od.max is not None else 255):
                raise SdoAbortedError(pp.ABORT_VALUE_RANGE)
        elif od.min is not None and value < od.min:
            raise SdoAbortedError(pp.ABORT_VALUE_TOO_LOW)
        elif od.max is not None and value > od.max:
            raise SdoAbortedError(pp.ABORT_VALUE_TOO_HIGH)
        if index == pp.ERROR_HISTORY_COUNT.index and subindex == 0:
            if value != 0:
                raise SdoAbortedError(pp.ABORT_VALUE_RANGE)
            self._history.clear()
        elif key in _COB_ID_OBJECTS:
            if value & 0x3FFFF800:            # 11-bit identifiers only
                raise SdoAbortedError(pp.ABORT_VALUE_RANGE)
        elif index == pp.COB_ID_SYNC.index:
            # CiA 301: a node that cannot produce SYNC refuses bit 30 (gen), one with 11-bit
            # identifiers only bit 29 (frame); bit 31 is "do not care"
            if value & 0x7FFFF800 or pp.restricted_can_id(value & 0x7FF):
                raise SdoAbortedError(pp.ABORT_VALUE_RANGE)
        elif key == (pp.CONSUMER_HEARTBEAT_1.index, 1):
            watched = (value >> 16) & 0xFF
            if value >> 24 or watched > 127 or (watched == 0 and value & 0xFFFF):
                raise SdoAbortedError(pp.ABORT_VALUE_RANGE)
        elif index == pp.PRODUCER_HEARTBEAT_MS.index:
            self._next_heartbeat_s = None
        elif index in _CONFIG_INDICES:
            self._write_configuration(index, value)
        if (key in _COB_ID_OBJECTS or key == (pp.CONSUMER_HEARTBEAT_1.index, 1)
                or index == pp.COB_ID_SYNC.index):
            # LocalNode stores the value after the callbacks: store it first, then follow it
            self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
            if key == (pp.CONSUMER_HEARTBEAT_1.index, 1):
                self._stop_monitoring()        # restarts with the next heartbeat received
            self._resubscribe()
        if index in (pp.COB_ID_SYNC.index, pp.COMM_CYCLE_PERIOD_US.index):
            self._stop_sync_watch()            # restarts with the next SYNC received

    def _write_configuration(self, index: int, value: int) -> None:
        pump, cfg = self.pump, self.pump.config
        try:
            if index == pp.CONCENTRATION.index:
                _set_pump_config(pump, concentration_mg_ml=value / pp.CONCENTRATION_WIRE_PER_MG_ML)
            elif index == pp.SYRINGE_SIZE.index:
                if pump.remaining_ml > value:
                    raise SdoAbortedError(pp.ABORT_PARAMETER_INCOMPATIBLE)
                _set_pump_config(pump, syringe_ml=value, initial_volume_ml=min(cfg.initial_ml, value))
            elif index == pp.SYRINGE_FILL_VOLUME.index:
                if value > cfg.syringe_ml * pp.VOLUME_WIRE_PER_ML:
                    raise SdoAbortedError(pp.ABORT_PARAMETER_INCOMPATIBLE)
                pump.load_syringe(value / pp.VOLUME_WIRE_PER_ML)
            elif index == pp.RATE_MIN.index:
                if value >= round(pump.rate_limit_ml_h * pp.RATE_WIRE_PER_ML_H):
                    raise SdoAbortedError(pp.ABORT_MAX_LESS_THAN_MIN)
                _set_pump_config(pump, rate_min_ml_h=value / pp.RATE_WIRE_PER_ML_H)
            elif index == pp.RATE_MAX.index:
                if value <= round(cfg.rate_min_ml_h * pp.RATE_WIRE_PER_ML_H):
                    raise SdoAbortedError(pp.ABORT_MAX_LESS_THAN_MIN)
                _set_pump_config(pump, rate_max_ml_h=value / pp.RATE_WIRE_PER_ML_H)
            elif index == pp.NEAR_EMPTY_THRESHOLD.index:
                _set_pump_config(pump, near_empty_ml=value / pp.VOLUME_WIRE_PER_ML)
            elif index == pp.OCCLUSION_LIMIT.index:
                pump.set_occlusion_threshold_mmhg(value)
            elif index == pp.HOST_LOSS_ACTION.index:
                _set_pump_config(pump, on_host_loss=_HOST_LOSS[value])
        except (ValueError, PumpRefusal) as error:
            log.info("configuration write 0x%04X = %d refused: %s", index, value, error)
            raise SdoAbortedError(pp.ABORT_VALUE_RANGE) from None
        self.link.event("can_configuration", index=f"0x{index:04X}", value=value)
