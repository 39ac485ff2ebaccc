"""Conformance clauses for a syringe pump on CANopen (protocol/spec/canopen-pump.md).

The tester is a CANopen master and nothing else: a stock canopen `RemoteNode`
built from the EDS (SDO client, PDO maps) on the python-can bus of the
configuration, plus a recorder of every frame on the bus. It never imports
emulators/, so the same suite runs against the rig's bus and a real pump on a
real bus.

Clause ids follow the spec's `##` sections: 1 Bus, node and COB-IDs,
2 Object dictionary (2.1 Communication area, 2.2 Manufacturer configuration,
2.3 Manufacturer process data), 3 State machine, 4 Out-of-range setpoints,
5 PDOs, 6 NMT and boot-up, 7 Heartbeat, 8 EMCY, 9 SYNC and TIME, 10 Error
behaviour.

Time is the bus's: the tester counts SYNC frames. On the rig's bus the SYNC
comes once per simulated second, and heartbeats, consumer timeouts and PDO
timing are checked in SYNC ticks. When no SYNC is on the bus (a real pump on
a bench) the tester produces SYNC itself every `sync_period_s` and counts
its own. The tester's heartbeat (node `master_node_id`, state OPERATIONAL) is
sent on SYNC, only in the clauses that need it.

Options (`Target.options`): `master_node_id` (default 1), `sync_period_s`
(default 1.0), `sync_wait_s` (how long to look for a SYNC at start, default
3.0), `sdo_timeout_s` (default 0.5), `max_wait_s` (default 60: a clause that
would wait longer is n/a).

The suite leaves the pump reset (NMT reset node) at the end, so
communication and configuration objects are back at their power-on values.
"""
from __future__ import annotations

import math
import statistics
import struct
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.objectdictionary import datatypes as dt
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from protocol import pump_profile as pp
from protocol.links import open_can
from tools.conformance import (
    Checks, ClauseContext, ClauseFailed, NotApplicable, Suite, Target, TargetError, target_speed,
)

DEFAULT_SYNC_PERIOD_S = 1.0
DEFAULT_SYNC_WAIT_S = 3.5
DEFAULT_SDO_TIMEOUT_S = 0.5
DEFAULT_MAX_WAIT_S = 60.0
RIG_TICK_MS = 1000           # the rig's SYNC period in bus time (Ts = 1 s)
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
ABORT_LENGTH = 0x06070010
TEST_SETPOINT = 200          # 2.00 ml/h: the tester's harmless rate
FLOW_SETPOINT = 30000        # 300 ml/h: some volume in a few ticks, far from the near-empty warning
_NUMERIC_SIZES = {dt.BOOLEAN: 1, dt.INTEGER8: 1, dt.UNSIGNED8: 1, dt.INTEGER16: 2, dt.UNSIGNED16: 2,
                  dt.INTEGER32: 4, dt.UNSIGNED32: 4, dt.INTEGER64: 8, dt.UNSIGNED64: 8, dt.REAL32: 4,
                  dt.REAL64: 8}


@dataclass(frozen=True)
class Frame:
    seq: int
    t_wall: float
    can_id: int
    data: bytes
    sync: int                 # SYNCs seen when it arrived (a SYNC frame: its own count)
    extended: bool = False


def hexs(data: bytes) -> str:
    return data.hex(" ").upper() or "(no data)"


class _Recorder(can.Listener):
    def __init__(self, tester: "CanTester"):
        self.tester = tester

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            self.tester._record(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)

    def stop(self) -> None:
        pass


class CanTester(ClauseContext):
    """A CANopen master for one pump node (see the module docstring)."""

    def __init__(self, can_config: dict, node_id: int, eds_path: str, options: dict | None = None,
                 speed: float = 1.0, rig: bool = False):
        super().__init__()
        options = options or {}
        self.node_id = node_id
        self.master_id = int(options.get("master_node_id", pp.CONTROLLER_NODE_ID))
        if self.master_id == node_id:
            raise TargetError(f"master node id {self.master_id} is the pump's own node id")
        self.sync_period_s = float(options.get("sync_period_s", DEFAULT_SYNC_PERIOD_S))
        self.sync_wait_s = float(options.get("sync_wait_s", DEFAULT_SYNC_WAIT_S))
        self.max_wait_s = float(options.get("max_wait_s", DEFAULT_MAX_WAIT_S))
        self.speed = float(speed)
        self.rig = rig
        self.eds_path = eds_path
        self._cond = threading.Condition()
        self.log: list[Frame] = []
        self.sync_count = 0
        self.heartbeat_on = False
        self.heartbeats_sent: list[int] = []      # SYNC counts at which ours went out
        self.own_sync = False
        self._stop_sync = threading.Event()
        self._sync_thread: threading.Thread | None = None
        self.tick_wall_s = self.sync_period_s
        self.tick_ms = RIG_TICK_MS
        self.producer_ms = 1000                   # 0x1017 as found at start

        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.1
        self.network.bus = open_can(can_config)
        try:
            self.node = canopen.RemoteNode(node_id, str(eds_path))
        except Exception as error:
            self.network.bus.shutdown()
            raise TargetError(f"cannot load the EDS {eds_path}: {error}") from None
        self.node.sdo.RESPONSE_TIMEOUT = float(options.get("sdo_timeout_s", DEFAULT_SDO_TIMEOUT_S))
        self.network.add_node(self.node)
        self.od = self.node.object_dictionary
        self.network.listeners.append(_Recorder(self))
        self.network.connect()
        self.node.rpdo.read(from_od=True)
        self.rpdo_cob = self.od[pp.RPDO1_COMM][1].default & 0x7FF
        self.tpdo_cobs = [self.od[c][1].default & 0x7FF for c in pp.TPDO_COMM]
        self.tpdo_layouts = [self._layout(m) for m in pp.TPDO_MAPPING]
        self.description = f"CANopen pump node {node_id} on {can_config.get('interface')} ({Path(eds_path).name})"

    # ----- the recorder (notifier thread) ------------------------------------------------
    def _record(self, can_id: int, data: bytes, extended: bool) -> None:
        with self._cond:
            if can_id == pp.SYNC_COB_ID and not extended:
                self.sync_count += 1
            self.log.append(Frame(len(self.log), time.monotonic(), can_id, data, self.sync_count, extended))
            self._cond.notify_all()
        if can_id == pp.SYNC_COB_ID and not extended:
            self._on_sync()

    def _on_sync(self) -> None:
        if self.heartbeat_on:
            try:
                self.network.send_message(pp.HEARTBEAT_COB_BASE + self.master_id, bytes([pp.NMT_OPERATIONAL]))
                self.heartbeats_sent.append(self.sync_count)
            except (can.CanError, OSError):
                pass

    def _sync_producer(self) -> None:
        # on a fixed schedule (start + n periods), so that the period does not drift with the
        # machine's load: the clauses count bus time in SYNCs
        next_s = time.monotonic() + self.sync_period_s
        while not self._stop_sync.wait(max(0.0, next_s - time.monotonic())):
            next_s += self.sync_period_s
            if next_s < time.monotonic():          # far behind (a stalled machine): start again
                next_s = time.monotonic() + self.sync_period_s
            # our own frames are not received back: count it first, so that no answer to it
            # can be logged before it
            self._record(pp.SYNC_COB_ID, b"", False)
            try:
                self.network.send_message(pp.SYNC_COB_ID, b"")
            except (can.CanError, OSError):
                pass

    # ----- start and end -----------------------------------------------------------------
    def start(self) -> None:
        """Find the bus clock: the rig's SYNC, or produce our own."""
        first = self.mark()
        deadline = time.monotonic() + self.sync_wait_s
        with self._cond:
            while self.sync_count < 4 and time.monotonic() < deadline:
                self._cond.wait(deadline - time.monotonic())
        syncs = [f.t_wall for f in self.log[first:] if f.can_id == pp.SYNC_COB_ID]
        if len(syncs) >= 2:
            steady = syncs[1:] if len(syncs) >= 3 else syncs    # the first may come in a connection burst
            self.tick_wall_s = statistics.median(b - a for a, b in zip(steady, steady[1:]))
            self.tick_ms = RIG_TICK_MS if self.rig else max(1, round(self.tick_wall_s * self.speed * 1000))
            self.description += f", SYNC on the bus every {self.tick_wall_s * 1000:.0f} ms"
        else:
            self.own_sync = True
            self.tick_wall_s = self.sync_period_s
            self.tick_ms = max(1, round(self.sync_period_s * self.speed * 1000))   # bus time, as above
            self._sync_thread = threading.Thread(target=self._sync_producer, name="tester SYNC", daemon=True)
            self._sync_thread.start()
            self.description += f", no SYNC on the bus: the tester sends SYNC every {self.sync_period_s:g} s"
        data, abort = None, None
        try:
            data, abort = self.sdo_try_read(pp.PRODUCER_HEARTBEAT_MS.index, 0)
        except ClauseFailed:
            pass
        if data is not None and abort is None:
            self.producer_ms = self.var(pp.PRODUCER_HEARTBEAT_MS.index).decode_raw(data)

    @property
    def heartbeat_ticks(self) -> int:
        """SYNC ticks between two heartbeats of the pump (as found at start)."""
        return max(1, math.ceil(self.producer_ms / self.tick_ms)) if self.producer_ms else 1

    def close(self) -> None:
        self.deadline = None
        self.heartbeat_on = False
        try:
            self.nmt(NMT_RESET_NODE)       # back to the power-on values
            time.sleep(min(0.5, self.tick_wall_s))
        except Exception:                  # closing must not hide the report (the bus may be gone)
            pass
        self._stop_sync.set()
        try:
            self.network.disconnect()
        except Exception:                  # closing must not hide the report
            pass

    def end_clause(self, clause) -> None:
        self.heartbeat_on = False

    # ----- time and frames -----------------------------------------------------------------
    def ticks_wall(self, n: float) -> float:
        return n * self.tick_wall_s

    def mark(self) -> int:
        with self._cond:
            return len(self.log)

    def frames(self, since: int = 0, can_id: int | None = None) -> list[Frame]:
        with self._cond:
            got = self.log[since:]
        return [f for f in got if can_id is None or (f.can_id == can_id and not f.extended)]

    def wait_frame(self, predicate, since: int, timeout_s: float) -> Frame | None:
        end = time.monotonic() + timeout_s
        seen = since
        while True:
            self.check_time()
            with self._cond:
                for f in self.log[seen:]:
                    if predicate(f):
                        return f
                seen = len(self.log)
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.05))

    def wait_syncs(self, n: int = 1) -> int:
        """Wait until n more SYNCs have passed; returns the SYNC count."""
        with self._cond:
            target = self.sync_count + n
        end = time.monotonic() + self.ticks_wall(n) * 2 + 1.0
        while True:
            self.check_time()
            with self._cond:
                if self.sync_count >= target:
                    return self.sync_count
                left = end - time.monotonic()
                if left <= 0:
                    raise ClauseFailed(f"no SYNC on the bus: {target - self.sync_count} of {n} SYNCs missing "
                                       f"after {self.ticks_wall(n) * 2 + 1.0:.1f} s")
                self._cond.wait(min(left, 0.05))

    def wait_heartbeat(self, state: int | None, since: int, ticks: float | None = None) -> Frame | None:
        """The pump's first heartbeat (in `state`) after `since`, within `ticks` SYNCs
        (default: two heartbeat periods and one SYNC)."""
        ticks = 2 * self.heartbeat_ticks + 1 if ticks is None else ticks
        cob = pp.HEARTBEAT_COB_BASE + self.node_id
        return self.wait_frame(lambda f: f.can_id == cob and not f.extended and len(f.data) >= 1
                               and (state is None or f.data[0] == state),
                               since, self.ticks_wall(ticks) + 0.5)

    def pump_frames(self, since: int, kind: str) -> list[Frame]:
        cob = {"emcy": pp.EMCY_COB_BASE + self.node_id, "heartbeat": pp.HEARTBEAT_COB_BASE + self.node_id,
               "tpdo1": self.tpdo_cobs[0], "tpdo2": self.tpdo_cobs[1], "tpdo3": self.tpdo_cobs[2]}[kind]
        return self.frames(since, cob)

    def tpdos(self, since: int) -> list[Frame]:
        return [f for f in self.frames(since) if f.can_id in self.tpdo_cobs and not f.extended]

    def wait_tpdo1(self, sync: int, timeout_ticks: float = 2) -> Frame | None:
        """TPDO1 sent after SYNC number `sync` (None if it did not come before the next one)."""
        cob = self.tpdo_cobs[0]
        f = self.wait_frame(lambda f: f.can_id == cob and f.sync >= sync, 0, self.ticks_wall(timeout_ticks) + 0.5)
        return f if f is not None and f.sync == sync else None

    # ----- object dictionary and SDO ---------------------------------------------------------
    def var(self, index: int, sub: int = 0) -> ODVariable:
        obj = self.od[index]
        return obj if isinstance(obj, ODVariable) else obj[sub]

    def entries(self):
        """Every variable of the EDS, in index order."""
        for index in self.od:
            obj = self.od[index]
            if isinstance(obj, ODVariable):
                yield obj
            else:
                for sub in obj:
                    yield obj[sub]

    def sdo_try_read(self, index: int, sub: int = 0) -> tuple[bytes | None, int | None]:
        """(data, None) or (None, abort code); no answer at all fails the clause."""
        self.check_time()
        try:
            return self.node.sdo.upload(index, sub), None
        except SdoAbortedError as error:
            return None, error.code
        except SdoCommunicationError as error:
            raise ClauseFailed(f"no SDO answer to a read of 0x{index:04X}:{sub:02X}: {error}") from None

    def sdo_read(self, index: int, sub: int = 0):
        data, abort = self.sdo_try_read(index, sub)
        if abort is not None:
            raise ClauseFailed(f"SDO read of 0x{index:04X}:{sub:02X} aborted 0x{abort:08X}")
        return self.var(index, sub).decode_raw(data)

    def sdo_try_write(self, index: int, sub: int, data: bytes) -> int | None:
        """None if written, else the abort code."""
        self.check_time()
        try:
            self.node.sdo.download(index, sub, data)
            return None
        except SdoAbortedError as error:
            return error.code
        except SdoCommunicationError as error:
            raise ClauseFailed(f"no SDO answer to a write of 0x{index:04X}:{sub:02X}: {error}") from None

    def encode(self, index: int, sub: int, value) -> bytes:
        return self.var(index, sub).encode_raw(value)

    def sdo_write(self, index: int, sub: int, value) -> None:
        abort = self.sdo_try_write(index, sub, self.encode(index, sub, value))
        if abort is not None:
            raise ClauseFailed(f"SDO write of {value!r} to 0x{index:04X}:{sub:02X} aborted 0x{abort:08X}")

    # ----- NMT, PDO, command word --------------------------------------------------------------
    def nmt(self, command: int, node: int | None = None) -> None:
        self.network.send_message(pp.NMT_COB_ID, bytes([command, self.node_id if node is None else node]))

    def rpdo(self, word: int, setpoint_raw: int) -> None:
        """RPDO1 through the EDS's mapping (canopen's PdoMap)."""
        pdo = self.node.rpdo[1]
        pdo[pp.COMMAND_WORD.index].raw = word
        pdo[pp.RATE_SETPOINT.index].raw = setpoint_raw
        pdo.transmit()

    def pulse(self, bits: int) -> None:
        """Rising edges of `bits` over SDO: 0, bits, 0 (SDO commands act at once)."""
        for word in (0, bits, 0):
            self.sdo_write(pp.COMMAND_WORD.index, 0, word)

    def status(self) -> int:
        return self.sdo_read(pp.STATUS_WORD.index)

    def baseline(self, setpoint_raw: int = TEST_SETPOINT) -> None:
        """PRE-OPERATIONAL, stopped, a harmless accepted setpoint, no tester heartbeat."""
        self.heartbeat_on = False
        self.nmt(NMT_PRE_OPERATIONAL)
        self.pulse(int(pp.Command.STOP))
        self.sdo_write(pp.RATE_SETPOINT.index, 0, setpoint_raw)
        if self.sdo_read(pp.ALARM_FLAGS.index):
            self.pulse(int(pp.Command.ACK_ALARMS))

    def operational(self) -> None:
        self.nmt(NMT_START)
        status = self.status()          # the pump handles frames in order: after the NMT start
        if not status & pp.Status.REMOTE_OK:
            raise ClauseFailed(f"NMT start: status word 0x{status:04X} has no REMOTE_OK")

    # ----- PDO layouts from the EDS --------------------------------------------------------------
    def _layout(self, mapping_index: int) -> list[tuple[int, int, ODVariable]]:
        record = self.od[mapping_index]
        layout = []
        for sub in range(1, record[0].default + 1):
            entry = record[sub].default
            index, subindex = entry >> 16, (entry >> 8) & 0xFF
            layout.append((index, subindex, self.var(index, subindex)))
        return layout

    def decode_tpdo(self, number: int, data: bytes) -> dict | None:
        """{index: value} by the EDS's mapping of TPDO `number` (1..3); None if too short."""
        values, offset = {}, 0
        for index, _sub, var in self.tpdo_layouts[number - 1]:
            size = len(var) // 8
            if len(data) < offset + size:
                return None
            values[index] = var.decode_raw(data[offset:offset + size])
            offset += size
        return values

    def layout_bytes(self, number: int) -> int:
        return sum(len(var) // 8 for _i, _s, var in self.tpdo_layouts[number - 1])


def status_text(word: int) -> str:
    names = [s.name for s in pp.Status if word & s]
    return f"0x{word:04X} ({'|'.join(names) or '-'})"


def emcy_text(f: Frame) -> str:
    return f"EMCY {hexs(f.data)}"


def emcy_code(f: Frame) -> int | None:
    return struct.unpack_from("<H", f.data)[0] if len(f.data) >= 2 else None


@contextmanager
def connect(target: Target):
    endpoints = target.endpoints or {}
    config = target.can if target.can is not None else endpoints.get("can")
    if config is None:
        raise TargetError("pump-can needs --can JSON, or an endpoints file with 'can' "
                          "(hil pump --face can|both --endpoints FILE)")
    node_id = target.node_id if target.node_id is not None else endpoints.get("pump_node_id", pp.DEFAULT_NODE_ID)
    eds = target.eds or endpoints.get("pump_eds") or str(pp.EDS_PATH)
    if not Path(eds).is_file():
        raise TargetError(f"EDS {eds}: no such file")
    tester = CanTester(config, int(node_id), eds, target.options, target_speed(target),
                       rig=target.endpoints is not None)
    try:
        tester.start()
        yield tester
    finally:
        tester.close()


SUITE = Suite("pump-can", "syringe pump, project CANopen profile", "protocol/spec/canopen-pump.md", connect)
clause = SUITE.clause


def expect_abort(c: Checks, what: str, abort: int | None, expected: int) -> bool:
    got = "written" if abort is None else f"abort 0x{abort:08X}"
    return c.expect(abort == expected, f"{what}: {got}", f"abort 0x{expected:08X}")


def name_of(index: int, sub: int) -> str:
    return f"0x{index:04X}:{sub:02X}"


# ===== 1 Bus, node and COB-IDs ==========================================================================
@clause("CAN-1.1", "COB-IDs of the pre-defined connection set (SYNC, TIME, EMCY, PDOs, SDO, heartbeat)", "1")
def cob_ids(ctx: CanTester):
    c = Checks()
    n = ctx.node_id
    since = ctx.mark()
    for (index, sub), want in (((0x1005, 0), 0x80), ((0x1012, 0), 0x80000100), ((0x1014, 0), 0x80 + n),
                               ((0x1400, 1), 0x200 + n)):
        value = ctx.sdo_read(index, sub)
        c.expect(value == want, f"0x{index:04X}:{sub:02X} = 0x{value:08X}", f"0x{want:08X}")
    for comm, base in zip(pp.TPDO_COMM, pp.TPDO_COB_BASES):
        value = ctx.sdo_read(comm, 1)
        c.expect(value & 0x7FF == base + n and not value & 0x80000000,
                 f"0x{comm:04X}:01 = 0x{value:08X}", f"0x{base + n:03X}, enabled")
    answers = {f.can_id for f in ctx.frames(since) if f.can_id in range(0x580, 0x600)}
    c.expect(answers == {0x580 + n}, f"SDO answers on {sorted(hex(i) for i in answers)}", f"0x{0x580 + n:03X}")
    beat = ctx.wait_heartbeat(None, since)
    c.expect(beat is not None, f"heartbeat on 0x{0x700 + n:03X}: {hexs(beat.data) if beat else 'none'}")
    return c.verdict()


# ===== 2 Object dictionary ===============================================================================
@clause("CAN-2.1", "Every object of the EDS answers an SDO read with its data type's size", "2", timeout_s=90)
def sdo_read_all(ctx: CanTester):
    c = Checks()
    count = 0
    for var in ctx.entries():
        if var.access_type == "wo":
            continue
        count += 1
        where = name_of(var.index, var.subindex)
        data, abort = ctx.sdo_try_read(var.index, var.subindex)
        if abort is not None:
            c.expect(False, f"{where} ({var.name}): abort 0x{abort:08X}")
            continue
        size = _NUMERIC_SIZES.get(var.data_type)
        if size is not None and len(data) != size:
            c.expect(False, f"{where} ({var.name}): {len(data)} bytes", f"{size} (data type 0x{var.data_type:04X})")
        elif var.data_type == dt.VISIBLE_STRING and not all(0x20 <= b <= 0x7E for b in data):
            c.expect(False, f"{where}: not a visible string {data!r}")
    c.note(f"{count} entries read, sizes match their data types")
    return c.verdict()


@clause("CAN-2.2", "Read-only and const objects refuse SDO writes with abort 0x06010002 and keep their value",
        "2", timeout_s=90)
def sdo_read_only(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    count = 0
    for var in ctx.entries():
        if var.access_type not in ("ro", "const"):
            continue
        count += 1
        where = name_of(var.index, var.subindex)
        data, abort = ctx.sdo_try_read(var.index, var.subindex)
        if abort is not None:
            c.expect(False, f"{where}: read aborted 0x{abort:08X}")
            continue
        written = ctx.sdo_try_write(var.index, var.subindex, data)   # its own value: harmless if taken
        if written != pp.ABORT_READ_ONLY:
            expect_abort(c, f"{where} ({var.name}, {var.access_type}) written", written, pp.ABORT_READ_ONLY)
    c.note(f"{count} ro/const entries refused writes with 0x{pp.ABORT_READ_ONLY:08X}")
    return c.verdict()


# Side effects of a write even of the same value: loads a syringe; only 0 may be written.
_NOT_WRITTEN_BACK = {(pp.SYRINGE_FILL_VOLUME.index, 0), (pp.ERROR_HISTORY_COUNT.index, 0)}


@clause("CAN-2.3", "Read-write objects accept their own value written back (stopped pump)", "2", timeout_s=90)
def sdo_write_back(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    count = 0
    for var in ctx.entries():
        key = (var.index, var.subindex)
        if var.access_type != "rw" or key in _NOT_WRITTEN_BACK:
            continue
        count += 1
        where = name_of(*key)
        data, abort = ctx.sdo_try_read(*key)
        if abort is not None:
            c.expect(False, f"{where}: read aborted 0x{abort:08X}")
            continue
        written = ctx.sdo_try_write(var.index, var.subindex, data)
        again, _ = ctx.sdo_try_read(*key)
        if written is not None or again != data:
            c.expect(False, f"{where} ({var.name}) = {hexs(data)}: "
                     f"{'written' if written is None else f'abort 0x{written:08X}'}, reads {hexs(again or b'')}")
    c.note(f"{count} rw entries written back with their own value (not 0x2002: it loads a syringe; "
           f"0x1003:00: see CAN-2.5)")
    return c.verdict()


@clause("CAN-2.4", "Device type, device name and identity object (0x1000, 0x1008, 0x1018) as in the EDS", "2.1")
def identity(ctx: CanTester):
    c = Checks()
    for index, sub in ((0x1000, 0), (0x1008, 0), (0x1018, 0), (0x1018, 1), (0x1018, 2), (0x1018, 3)):
        value, want = ctx.sdo_read(index, sub), ctx.var(index, sub).default
        c.expect(value == want, f"0x{index:04X}:{sub:02X} = {value!r}", f"{want!r} (EDS)")
    c.note(f"serial number 0x1018:04 = {ctx.sdo_read(0x1018, 4)}")
    return c.verdict()


@clause("CAN-2.5", "Error history 0x1003: the newest EMCY code in sub 1 (resets not recorded); writing 0 "
        "clears it, other values abort 0x06090030", "2.1")
def error_history(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    rate_max = ctx.sdo_read(pp.RATE_MAX.index)
    since = ctx.mark()
    ctx.sdo_try_write(pp.RATE_SETPOINT.index, 0, ctx.encode(pp.RATE_SETPOINT.index, 0, rate_max + 1))
    emcy = ctx.wait_frame(lambda f: f.can_id == pp.EMCY_COB_BASE + ctx.node_id and emcy_code(f) == 0xFF04,
                          since, ctx.ticks_wall(3) + 0.5)
    c.require(emcy is not None, "EMCY 0xFF04 after a refused setpoint")
    count, newest = ctx.sdo_read(0x1003, 0), ctx.sdo_read(0x1003, 1)
    c.expect(count >= 1 and newest == 0xFF04, f"after it 0x1003:00 = {count}, 0x1003:01 = 0x{newest:08X}",
             "count >= 1, sub 1 = 0x0000FF04")
    since = ctx.mark()
    ctx.sdo_write(pp.RATE_SETPOINT.index, 0, TEST_SETPOINT)       # clears the alarm: EMCY 0x0000
    reset = ctx.wait_frame(lambda f: f.can_id == pp.EMCY_COB_BASE + ctx.node_id and emcy_code(f) == 0,
                           since, ctx.ticks_wall(3) + 0.5)
    c.expect(reset is not None, "error reset EMCY 0x0000 after an accepted setpoint")
    newest = ctx.sdo_read(0x1003, 1)
    c.expect(newest == 0xFF04, f"after the reset 0x1003:01 = 0x{newest:08X}", "still 0x0000FF04")
    expect_abort(c, "0x1003:00 = 1", ctx.sdo_try_write(0x1003, 0, b"\x01"), pp.ABORT_VALUE_RANGE)
    c.expect(ctx.sdo_try_write(0x1003, 0, b"\x00") is None, "0x1003:00 = 0 written")
    count = ctx.sdo_read(0x1003, 0)
    c.expect(count == 0, f"then 0x1003:00 = {count}", "0")
    return c.verdict()


@clause("CAN-2.6", "Configuration writes out of range are aborted (0x06090031 above, 0x06090032 below, "
        "0x06090030 not a valid step), never clamped", "2.2")
def config_out_of_range(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    cases = ((pp.CONCENTRATION, 0, pp.ABORT_VALUE_TOO_LOW), (pp.CONCENTRATION, 100001, pp.ABORT_VALUE_TOO_HIGH),
             (pp.SYRINGE_SIZE, 0, pp.ABORT_VALUE_TOO_LOW), (pp.SYRINGE_SIZE, 101, pp.ABORT_VALUE_TOO_HIGH),
             (pp.RATE_MIN, 0, pp.ABORT_VALUE_TOO_LOW), (pp.RATE_MAX, 120001, pp.ABORT_VALUE_TOO_HIGH),
             (pp.NEAR_EMPTY_THRESHOLD, 100001, pp.ABORT_VALUE_TOO_HIGH),
             (pp.OCCLUSION_LIMIT, 50, pp.ABORT_VALUE_TOO_LOW), (pp.OCCLUSION_LIMIT, 950, pp.ABORT_VALUE_TOO_HIGH),
             (pp.OCCLUSION_LIMIT, 525, pp.ABORT_VALUE_RANGE), (pp.HOST_LOSS_ACTION, 2, pp.ABORT_VALUE_TOO_HIGH))
    for entry, value, code in cases:
        before = ctx.sdo_read(entry.index)
        abort = ctx.sdo_try_write(entry.index, 0, ctx.encode(entry.index, 0, value))
        after = ctx.sdo_read(entry.index)
        expect_abort(c, f"0x{entry.index:04X} = {value}", abort, code)
        c.expect(after == before, f"reads {after}", f"{before} (unchanged)")
    return c.verdict()


@clause("CAN-2.7", "Inconsistent configuration is refused: rate minimum >= maximum (0x06090036), fill volume "
        "or syringe size against the syringe (0x06040043)", "2.2")
def config_consistency(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    rate_min, rate_max = ctx.sdo_read(pp.RATE_MIN.index), ctx.sdo_read(pp.RATE_MAX.index)
    expect_abort(c, f"0x2003 = 0x2004 = {rate_max}", ctx.sdo_try_write(0x2003, 0, ctx.encode(0x2003, 0, rate_max)),
                 pp.ABORT_MAX_LESS_THAN_MIN)
    expect_abort(c, f"0x2004 = 0x2003 = {rate_min}", ctx.sdo_try_write(0x2004, 0, ctx.encode(0x2004, 0, rate_min)),
                 pp.ABORT_MAX_LESS_THAN_MIN)
    size = ctx.sdo_read(pp.SYRINGE_SIZE.index)
    fill = size * 1000 + 1000
    if fill <= ctx.var(0x2002).max:
        expect_abort(c, f"0x2002 = {fill} (> {size} ml syringe)", ctx.sdo_try_write(0x2002, 0, ctx.encode(0x2002, 0, fill)),
                     pp.ABORT_PARAMETER_INCOMPATIBLE)
    remaining_ml = ctx.sdo_read(pp.REMAINING_VOLUME.index) / 1000
    smaller = next((s for s in (5, 10, 20, 30) if s < remaining_ml), None)
    if smaller is not None:
        expect_abort(c, f"0x2001 = {smaller} ml (< {remaining_ml:.1f} ml left)",
                     ctx.sdo_try_write(0x2001, 0, ctx.encode(0x2001, 0, smaller)), pp.ABORT_PARAMETER_INCOMPATIBLE)
    c.expect((ctx.sdo_read(0x2003), ctx.sdo_read(0x2004), ctx.sdo_read(0x2001)) == (rate_min, rate_max, size),
             "rate minimum, maximum and syringe size unchanged")
    return c.verdict()


@clause("CAN-2.8", "Configuration writes while infusing are aborted 0x08000022", "2.2")
def config_while_infusing(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    try:
        ctx.pulse(int(pp.Command.START))
        status = ctx.status()
        c.require(status & pp.Status.INFUSING, f"infusing after a START edge: status {status_text(status)}")
        for entry in (pp.CONCENTRATION, pp.OCCLUSION_LIMIT, pp.HOST_LOSS_ACTION):
            value = ctx.sdo_read(entry.index)
            expect_abort(c, f"0x{entry.index:04X} = {value} while infusing",
                         ctx.sdo_try_write(entry.index, 0, ctx.encode(entry.index, 0, value)), pp.ABORT_DEVICE_STATE)
    finally:
        ctx.pulse(int(pp.Command.STOP))
    value = ctx.sdo_read(pp.CONCENTRATION.index)
    c.expect(ctx.sdo_try_write(0x2000, 0, ctx.encode(0x2000, 0, value)) is None, "0x2000 written once stopped")
    return c.verdict()


@clause("CAN-2.9", "Communication objects refuse unsupported values with 0x06090030 (transmission types, "
        "COB-IDs that are not 11-bit, consumer heartbeat entries)", "2.1")
def comm_out_of_range(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    cases = (((0x1400, 2), 241), ((0x1800, 2), 0), ((0x1802, 2), 241), ((0x1400, 1), 0x00001210 + ctx.node_id),
             ((0x1801, 1), 0x40001290 + ctx.node_id), ((0x1016, 1), 0x01010BB8), ((0x1016, 1), 0x00800BB8))
    for (index, sub), value in cases:
        before = ctx.sdo_read(index, sub)
        abort = ctx.sdo_try_write(index, sub, ctx.encode(index, sub, value))
        expect_abort(c, f"0x{index:04X}:{sub:02X} = 0x{value:X}", abort, pp.ABORT_VALUE_RANGE)
        after = ctx.sdo_read(index, sub)
        c.expect(after == before, f"reads 0x{after:X}", f"0x{before:X} (unchanged)")
    return c.verdict()


# ===== 3 State machine =====================================================================================
@clause("CAN-3.1", "Command word edges: START infuses at the setpoint, holding it does nothing more, STOP "
        "stops and wins over START in one word, reserved bits are ignored; STOPPED is the complement of "
        "INFUSING", "3")
def command_edges(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    word = pp.COMMAND_WORD.index

    def step(value: int, infusing: bool, what: str):
        ctx.sdo_write(word, 0, value)
        status = ctx.status()
        rate = ctx.sdo_read(pp.ACTUAL_RATE.index)
        complement = bool(status & pp.Status.INFUSING) != bool(status & pp.Status.STOPPED)
        c.expect(bool(status & pp.Status.INFUSING) == infusing and complement
                 and rate == (TEST_SETPOINT if infusing else 0),
                 f"{what} (word 0x{value:04X}): {status_text(status)}, actual rate {rate}",
                 f"{'INFUSING' if infusing else 'STOPPED'}, rate {TEST_SETPOINT if infusing else 0}")
    try:
        step(0x0000, False, "word 0")
        step(0x0001, True, "START rises")
        step(0x0001, True, "START held")
        step(0x0003, False, "STOP rises, START held")
        step(0x0000, False, "all low")
        step(0x0003, False, "START and STOP rise together")
        step(0x0000, False, "all low")
        step(0xFFF0, False, "reserved bits only")
        step(0x0000, False, "all low")
        step(0x0001, True, "START rises")
    finally:
        ctx.pulse(int(pp.Command.STOP))
    return c.verdict()


@clause("CAN-3.2", "START is refused outside OPERATIONAL: COMMAND_REFUSED set, state unchanged; cleared by "
        "the next accepted START", "3")
def start_refused(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.pulse(int(pp.Command.START))
    status = ctx.status()
    c.expect(status & pp.Status.STOPPED and status & pp.Status.COMMAND_REFUSED,
             f"PRE-OPERATIONAL, START edge: {status_text(status)}", "STOPPED|COMMAND_REFUSED")
    ctx.operational()
    try:
        ctx.pulse(int(pp.Command.START))
        status = ctx.status()
        c.expect(status & pp.Status.INFUSING and not status & pp.Status.COMMAND_REFUSED,
                 f"OPERATIONAL, START edge: {status_text(status)}", "INFUSING, COMMAND_REFUSED clear")
    finally:
        ctx.pulse(int(pp.Command.STOP))
    return c.verdict()


@clause("CAN-3.3", "Leaving OPERATIONAL (NMT pre-operational or stop) stops an infusion without an alarm", "3")
def leave_operational(ctx: CanTester):
    c = Checks()
    for command, name in ((NMT_PRE_OPERATIONAL, "enter pre-operational"), (NMT_STOP, "stop")):
        ctx.baseline()
        ctx.operational()
        ctx.pulse(int(pp.Command.START))
        status = ctx.status()
        c.require(status & pp.Status.INFUSING, f"infusing before: {status_text(status)}")
        since = ctx.mark()
        ctx.nmt(command)
        if command == NMT_STOP:
            ctx.wait_heartbeat(pp.NMT_STOPPED, since)
            ctx.nmt(NMT_PRE_OPERATIONAL)
        status, flags = ctx.status(), ctx.sdo_read(pp.ALARM_FLAGS.index)
        emcys = [f for f in ctx.pump_frames(since, "emcy") if emcy_code(f)]
        c.expect(status & pp.Status.STOPPED and not flags and not emcys,
                 f"NMT {name}: {status_text(status)}, alarm flags 0x{flags:X}, {len(emcys)} EMCY",
                 "STOPPED, no alarm, no EMCY")
    return c.verdict()


@clause("CAN-3.4", "CLEAR_VOLUME edge sets the infused volume to 0; the syringe's remaining volume goes down "
        "by what was infused", "3")
def clear_volume(ctx: CanTester):
    c = Checks()
    ctx.baseline(FLOW_SETPOINT)
    ctx.pulse(int(pp.Command.CLEAR_VOLUME))
    remaining0 = ctx.sdo_read(pp.REMAINING_VOLUME.index)
    ctx.operational()
    try:
        ctx.pulse(int(pp.Command.START))
        ctx.wait_syncs(3)
    finally:
        ctx.pulse(int(pp.Command.STOP))
    infused, remaining = ctx.sdo_read(pp.INFUSED_VOLUME.index), ctx.sdo_read(pp.REMAINING_VOLUME.index)
    c.expect(infused > 0 and abs((remaining0 - remaining) - infused) <= 1,
             f"after ~2 ticks at {FLOW_SETPOINT / 100:g} ml/h: infused {infused / 1000:.3f} ml, remaining "
             f"{remaining0 / 1000:.3f} -> {remaining / 1000:.3f} ml")
    ctx.pulse(int(pp.Command.CLEAR_VOLUME))
    after = ctx.sdo_read(pp.INFUSED_VOLUME.index)
    c.expect(after == 0, f"CLEAR_VOLUME edge: infused {after}", "0")
    ctx.sdo_write(pp.RATE_SETPOINT.index, 0, TEST_SETPOINT)
    return c.verdict()


# ===== 4 Out-of-range setpoints ==================================================================================
@clause("CAN-4.1", "An out-of-range RPDO setpoint is refused, never clamped: the last setpoint stays in force, "
        "SETPOINT_REFUSED is set, EMCY 0xFF04 once; an accepted setpoint clears it (EMCY 0x0000)", "4")
def rpdo_setpoint_refused(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    start, bad = int(pp.Command.START), ctx.sdo_read(pp.RATE_MAX.index) + 1
    try:
        ctx.wait_syncs(1)
        ctx.rpdo(start, TEST_SETPOINT)
        k = ctx.wait_syncs(1)
        since = ctx.mark()
        for _ in range(3):                   # the same bad value every cycle
            ctx.rpdo(start, bad)
            k = ctx.wait_syncs(1)
        tpdo = ctx.wait_tpdo1(k)
        c.require(tpdo is not None, f"TPDO1 after SYNC {k}")
        values = ctx.decode_tpdo(1, tpdo.data)
        status, rate = values[pp.STATUS_WORD.index], values[pp.ACTUAL_RATE.index]
        c.expect(status & pp.Status.SETPOINT_REFUSED and status & pp.Status.INFUSING and rate == TEST_SETPOINT,
                 f"setpoint {bad} three times: TPDO1 {status_text(status)}, actual rate {rate}",
                 f"SETPOINT_REFUSED, INFUSING at {TEST_SETPOINT}")
        refusals = [f for f in ctx.pump_frames(since, "emcy") if emcy_code(f) == 0xFF04]
        c.expect(len(refusals) == 1, f"{len(refusals)} EMCY 0xFF04 for the three refusals", "exactly 1")
        since = ctx.mark()
        ctx.rpdo(start, TEST_SETPOINT + 50)
        k = ctx.wait_syncs(1)
        tpdo = ctx.wait_tpdo1(k)
        c.require(tpdo is not None, f"TPDO1 after SYNC {k}")
        values = ctx.decode_tpdo(1, tpdo.data)
        status, rate = values[pp.STATUS_WORD.index], values[pp.ACTUAL_RATE.index]
        c.expect(not status & pp.Status.SETPOINT_REFUSED and rate == TEST_SETPOINT + 50,
                 f"then setpoint {TEST_SETPOINT + 50}: {status_text(status)}, rate {rate}")
        resets = [f for f in ctx.pump_frames(since, "emcy") if emcy_code(f) == 0]
        c.expect(len(resets) == 1 and not struct.unpack_from("<I", resets[0].data, 3)[0] & pp.Alarm.SETPOINT_REFUSED,
                 f"error reset: {[emcy_text(f) for f in resets]}", "one EMCY 0x0000 without flag 4")
    finally:
        ctx.rpdo(int(pp.Command.STOP), TEST_SETPOINT)
        ctx.wait_syncs(1)
    return c.verdict()


@clause("CAN-4.2", "An out-of-range SDO setpoint is aborted (0x06090031 above the maximum, 0x06090032 below the "
        "minimum) and 0x2101 keeps its value", "4")
def sdo_setpoint_refused(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    rate_min, rate_max = ctx.sdo_read(pp.RATE_MIN.index), ctx.sdo_read(pp.RATE_MAX.index)
    for value, code in ((rate_max + 1, pp.ABORT_VALUE_TOO_HIGH), (rate_min - 1, pp.ABORT_VALUE_TOO_LOW)):
        if value <= 0:
            continue
        expect_abort(c, f"0x2101 = {value}", ctx.sdo_try_write(0x2101, 0, ctx.encode(0x2101, 0, value)), code)
        after = ctx.sdo_read(pp.RATE_SETPOINT.index)
        c.expect(after == TEST_SETPOINT, f"0x2101 reads {after}", f"{TEST_SETPOINT} (unchanged)")
        status = ctx.status()
        c.expect(status & pp.Status.SETPOINT_REFUSED, f"status {status_text(status)}", "SETPOINT_REFUSED")
    ctx.sdo_write(pp.RATE_SETPOINT.index, 0, 0)            # 0 is always accepted
    status = ctx.status()
    c.expect(not status & pp.Status.SETPOINT_REFUSED, f"0x2101 = 0 accepted: status {status_text(status)}")
    return c.verdict()


# ===== 5 PDOs =================================================================================================
@clause("CAN-5.1", "PDO mapping and communication objects read over SDO are the EDS's and the spec's layouts "
        "(RPDO1 2100+2101, TPDO1 2110+2111, TPDO2 2112+2113, TPDO3 2115+2114+1001), synchronous type 1", "5")
def pdo_mapping(ctx: CanTester):
    c = Checks()
    layouts = ((pp.RPDO1_MAPPING, pp.RPDO1_COMM, pp.RPDO1_LAYOUT),) + tuple(zip(pp.TPDO_MAPPING, pp.TPDO_COMM, pp.TPDO_LAYOUTS))
    for mapping, comm, spec_layout in layouts:
        count = ctx.sdo_read(mapping, 0)
        device = [ctx.sdo_read(mapping, sub) for sub in range(1, count + 1)]
        eds = [ctx.var(mapping, sub).default for sub in range(1, ctx.var(mapping, 0).default + 1)]
        spec = [e.index << 16 | e.subindex << 8 | _NUMERIC_SIZES[e.data_type] * 8 for e in spec_layout]
        c.expect(device == eds == spec, f"0x{mapping:04X}: {[f'{v:08X}' for v in device]}",
                 f"EDS {[f'{v:08X}' for v in eds]} = spec {[f'{v:08X}' for v in spec]}")
        sub0, kind = ctx.sdo_read(comm, 0), ctx.sdo_read(comm, 2)
        c.expect(sub0 == 2 and kind == ctx.var(comm, 2).default == 1,
                 f"0x{comm:04X}: sub 0 = {sub0}, transmission type {kind}", "2 and 1")
    return c.verdict()


@clause("CAN-5.2", "In OPERATIONAL every SYNC is followed by TPDO1 (6 bytes), TPDO2 (8), TPDO3 (7), in order, "
        "before the next SYNC, with the values SDO reads", "5")
def tpdo_after_sync(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    ctx.wait_syncs(1)
    first = ctx.wait_syncs(1)
    last = ctx.wait_syncs(4) - 1
    want = [(ctx.tpdo_cobs[n], ctx.layout_bytes(n + 1)) for n in range(3)]
    for k in range(first, last + 1):
        got = [(f.can_id, len(f.data)) for f in ctx.frames(0) if f.sync == k and f.can_id in ctx.tpdo_cobs]
        c.expect(got == want, f"after SYNC {k}: {[(hex(i), n) for i, n in got]}",
                 f"{[(hex(i), n) for i, n in want]}")
    frames = {f.can_id: f for f in ctx.frames(0) if f.sync == last}
    if all(cob in frames for cob in ctx.tpdo_cobs):
        t1, t2, t3 = (ctx.decode_tpdo(n + 1, frames[cob].data) for n, cob in enumerate(ctx.tpdo_cobs))
        sdo = {e.index: ctx.sdo_read(e.index) for e in (pp.STATUS_WORD, pp.ACTUAL_RATE, pp.REMAINING_VOLUME,
                                                         pp.ALARM_FLAGS, pp.ERROR_REGISTER)}
        pdo = {**t1, **t2, **t3}
        same = {i: (pdo.get(i), v) for i, v in sdo.items()}
        c.expect(all(a == b for a, b in same.values()),
                 "TPDO values = SDO reads: " + ", ".join(f"0x{i:04X} {a}/{b}" for i, (a, b) in same.items()))
        flags = t3[pp.ALARM_FLAGS.index]
        c.expect(t3[pp.ERROR_REGISTER.index] == pp.error_register(flags),
                 f"TPDO3 error register 0x{t3[pp.ERROR_REGISTER.index]:02X} for alarm flags 0x{flags:X}")
    return c.verdict()


@clause("CAN-5.3", "An RPDO1 received after SYNC k is applied at SYNC k+1: the TPDO1 after SYNC k does not show "
        "it, the one after SYNC k+1 does", "5")
def rpdo_applied_on_sync(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    try:
        k = ctx.wait_syncs(1)
        ctx.rpdo(int(pp.Command.START), TEST_SETPOINT + 100)
        sdo_mark = ctx.mark()
        early = ctx.status()      # SDO is handled after the RPDO (frames in order)
        answer = ctx.frames(sdo_mark, pp.SDO_TX_COB_BASE + ctx.node_id)
        if answer and answer[-1].sync == k:
            c.expect(early & pp.Status.STOPPED, f"status read over SDO before SYNC {k + 1}: {status_text(early)}",
                     "STOPPED: not applied before the SYNC")
        else:
            c.note("the SDO status read was answered after the next SYNC: not conclusive")
        before, after = ctx.wait_tpdo1(k), ctx.wait_tpdo1(k + 1)
        c.require(before is not None and after is not None, f"TPDO1 after SYNC {k} and {k + 1}")
        v0, v1 = ctx.decode_tpdo(1, before.data), ctx.decode_tpdo(1, after.data)
        c.expect(v0[pp.STATUS_WORD.index] & pp.Status.STOPPED and v0[pp.ACTUAL_RATE.index] == 0,
                 f"RPDO START + {TEST_SETPOINT + 100} after SYNC {k}; TPDO1 of SYNC {k}: "
                 f"{status_text(v0[pp.STATUS_WORD.index])}, rate {v0[pp.ACTUAL_RATE.index]}", "not applied yet")
        c.expect(v1[pp.STATUS_WORD.index] & pp.Status.INFUSING and v1[pp.ACTUAL_RATE.index] == TEST_SETPOINT + 100,
                 f"TPDO1 of SYNC {k + 1}: {status_text(v1[pp.STATUS_WORD.index])}, rate {v1[pp.ACTUAL_RATE.index]}",
                 f"INFUSING at {TEST_SETPOINT + 100}")
        k = after.sync
        ctx.rpdo(int(pp.Command.STOP), TEST_SETPOINT)
        stopped = ctx.wait_tpdo1(k + 1)
        c.expect(stopped is not None and ctx.decode_tpdo(1, stopped.data)[pp.STATUS_WORD.index] & pp.Status.STOPPED,
                 f"RPDO STOP after SYNC {k}: TPDO1 of SYNC {k + 1} "
                 f"{status_text(ctx.decode_tpdo(1, stopped.data)[pp.STATUS_WORD.index]) if stopped else 'missing'}")
    finally:
        ctx.pulse(int(pp.Command.STOP))
    return c.verdict()


@clause("CAN-5.4", "An RPDO1 shorter than 6 bytes is not processed (EMCY 0x8210, nothing applied); a longer "
        "one is read from its first 6 bytes", "5")
def rpdo_length(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    try:
        ctx.wait_syncs(1)
        since = ctx.mark()
        ctx.network.send_message(ctx.rpdo_cob, struct.pack("<HH", int(pp.Command.START), 500))
        emcy = ctx.wait_frame(lambda f: f.can_id == pp.EMCY_COB_BASE + ctx.node_id and emcy_code(f) == 0x8210,
                              since, ctx.ticks_wall(2) + 0.5)
        c.expect(emcy is not None, f"4-byte RPDO1: {emcy_text(emcy) if emcy else 'no EMCY 0x8210'}")
        k = ctx.wait_syncs(1)
        tpdo = ctx.wait_tpdo1(k)
        status = ctx.decode_tpdo(1, tpdo.data)[pp.STATUS_WORD.index] if tpdo else None
        setpoint = ctx.sdo_read(pp.RATE_SETPOINT.index)
        c.expect(status is not None and status & pp.Status.STOPPED and setpoint == TEST_SETPOINT,
                 f"then TPDO1 {status_text(status) if status is not None else 'missing'}, setpoint {setpoint}",
                 f"STOPPED, setpoint {TEST_SETPOINT}")
        c.expect(ctx.sdo_read(pp.ALARM_FLAGS.index) == 0, "no alarm flag (not latched)")
        ctx.network.send_message(ctx.rpdo_cob, struct.pack("<HI", int(pp.Command.START), 300) + b"\xAA\x55")
        k = ctx.wait_syncs(1)
        tpdo = ctx.wait_tpdo1(k)
        values = ctx.decode_tpdo(1, tpdo.data) if tpdo else {}
        c.expect(values.get(pp.STATUS_WORD.index, 0) & pp.Status.INFUSING and values.get(pp.ACTUAL_RATE.index) == 300,
                 f"8-byte RPDO1 START + 300: TPDO1 {status_text(values.get(pp.STATUS_WORD.index, 0))}, "
                 f"rate {values.get(pp.ACTUAL_RATE.index)}", "INFUSING at 300")
    finally:
        ctx.pulse(int(pp.Command.STOP))
    return c.verdict()


@clause("CAN-5.5", "TPDO transmission type n sends after every n-th SYNC; COB-ID bit 31 disables the PDO", "5")
def tpdo_transmission_type(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    comm1, comm2 = pp.TPDO_COMM[0], pp.TPDO_COMM[1]
    type1, cob2 = ctx.sdo_read(comm1, 2), ctx.sdo_read(comm2, 1)
    try:
        ctx.sdo_write(comm1, 2, 2)
        ctx.sdo_write(comm2, 1, cob2 | 0x80000000)
        ctx.operational()
        start = ctx.wait_syncs(1)
        ctx.wait_syncs(6)
        window = [f for f in ctx.frames(0) if start <= f.sync < start + 6]     # 6 complete SYNC windows
        n1 = sum(f.can_id == ctx.tpdo_cobs[0] for f in window)
        n2 = sum(f.can_id == ctx.tpdo_cobs[1] for f in window)
        n3 = sum(f.can_id == ctx.tpdo_cobs[2] for f in window)
        c.expect(n1 == 3, f"TPDO1 with type 2: {n1} in 6 SYNCs", "3")
        c.expect(n2 == 0, f"TPDO2 disabled (bit 31): {n2} in 6 SYNCs", "0")
        c.expect(n3 == 6, f"TPDO3 with type 1: {n3} in 6 SYNCs", "6")
    finally:
        ctx.nmt(NMT_PRE_OPERATIONAL)
        ctx.sdo_write(comm1, 2, type1)
        ctx.sdo_write(comm2, 1, cob2)
    return c.verdict()


# ===== 6 NMT and boot-up ========================================================================================
def _reset_clause(ctx: CanTester, command: int, config_kept: bool) -> Checks:
    c = Checks()
    ctx.baseline()
    period, limit = ctx.sdo_read(pp.PRODUCER_HEARTBEAT_MS.index), ctx.sdo_read(pp.OCCLUSION_LIMIT.index)
    new_limit = 600 if limit != 600 else 650
    ctx.sdo_write(pp.PRODUCER_HEARTBEAT_MS.index, 0, 2 * period or 2000)
    ctx.sdo_write(pp.OCCLUSION_LIMIT.index, 0, new_limit)
    ctx.operational()
    since = ctx.mark()
    ctx.nmt(command)
    boot = ctx.wait_heartbeat(pp.NMT_BOOTUP, since, ticks=1)
    c.expect(boot is not None and boot.data == b"\x00",
             f"boot-up {hexs(boot.data) if boot else 'missing'} on 0x{0x700 + ctx.node_id:03X}", "1 byte 00")
    beat = ctx.wait_heartbeat(None, since if boot is None else boot.seq + 1)
    c.expect(beat is not None and beat.data[:1] == bytes([pp.NMT_PRE_OPERATIONAL]),
             f"then heartbeat {hexs(beat.data) if beat else 'missing'}", "7F (PRE-OPERATIONAL)")
    status = ctx.status()
    c.expect(status & pp.Status.STOPPED and not status & pp.Status.REMOTE_OK, f"status {status_text(status)}")
    now_period, now_limit = ctx.sdo_read(pp.PRODUCER_HEARTBEAT_MS.index), ctx.sdo_read(pp.OCCLUSION_LIMIT.index)
    c.expect(now_period == period, f"0x1017 (communication) = {now_period}", f"{period} (restored)")
    want = new_limit if config_kept else limit
    c.expect(now_limit == want, f"0x2006 (configuration) = {now_limit}",
             f"{want} ({'kept' if config_kept else 'restored'})")
    ctx.sdo_write(pp.OCCLUSION_LIMIT.index, 0, limit)
    return c


@clause("CAN-6.1", "NMT reset node: boot-up (0x700+node, 1 byte 0x00), PRE-OPERATIONAL, communication and "
        "configuration objects back to their power-on values", "6")
def reset_node(ctx: CanTester):
    return _reset_clause(ctx, NMT_RESET_NODE, config_kept=False).verdict()


@clause("CAN-6.2", "NMT reset communication: boot-up, PRE-OPERATIONAL, 0x1000-0x1FFF restored, configuration "
        "kept", "6")
def reset_communication(ctx: CanTester):
    return _reset_clause(ctx, NMT_RESET_COMMUNICATION, config_kept=True).verdict()


@clause("CAN-6.3", "PRE-OPERATIONAL: heartbeat 0x7F, SDO answered, no TPDO, RPDO ignored", "6")
def pre_operational(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    since = ctx.mark()
    beat = ctx.wait_heartbeat(None, since)
    c.expect(beat is not None and beat.data == bytes([pp.NMT_PRE_OPERATIONAL]),
             f"heartbeat {hexs(beat.data) if beat else 'missing'}", "7F")
    ctx.rpdo(int(pp.Command.START), TEST_SETPOINT + 100)
    ctx.wait_syncs(3)
    c.expect(not ctx.tpdos(since), f"{len(ctx.tpdos(since))} TPDOs over 3 SYNCs", "none")
    status, setpoint = ctx.status(), ctx.sdo_read(pp.RATE_SETPOINT.index)
    c.expect(status & pp.Status.STOPPED and setpoint == TEST_SETPOINT,
             f"RPDO START + {TEST_SETPOINT + 100}: {status_text(status)}, setpoint {setpoint}",
             f"ignored: STOPPED, setpoint {TEST_SETPOINT}")
    return c.verdict()


@clause("CAN-6.4", "NMT start: OPERATIONAL, heartbeat 0x05, REMOTE_OK, TPDOs", "6")
def operational(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    since = ctx.mark()
    ctx.nmt(NMT_START)
    beat = ctx.wait_heartbeat(pp.NMT_OPERATIONAL, since)
    c.expect(beat is not None, f"heartbeat 05 {'seen' if beat else 'missing'} within "
             f"{2 * ctx.heartbeat_ticks + 1} SYNCs")
    status = ctx.status()
    c.expect(status & pp.Status.REMOTE_OK, f"status {status_text(status)}", "REMOTE_OK")
    ctx.wait_syncs(1)
    # the answer to that SYNC (with our own SYNC the count moves as it goes out, before it)
    ctx.wait_frame(lambda f: f.can_id == ctx.tpdo_cobs[2] and not f.extended, since, ctx.ticks_wall(1) + 0.5)
    c.expect(len(ctx.tpdos(since)) >= 3, f"{len(ctx.tpdos(since))} TPDOs", "TPDO1-3 after each SYNC")
    return c.verdict()


@clause("CAN-6.5", "NMT stop: STOPPED, heartbeat 0x04, no PDO, no SDO answer; NMT still obeyed", "6")
def stopped(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    since = ctx.mark()
    ctx.nmt(NMT_STOP)
    beat = ctx.wait_heartbeat(pp.NMT_STOPPED, since)
    c.require(beat is not None, f"heartbeat 04 within {2 * ctx.heartbeat_ticks + 1} SYNCs")
    quiet = ctx.mark()
    sdo_cob = pp.SDO_RX_COB_BASE + ctx.node_id
    ctx.network.send_message(sdo_cob, bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]))   # upload 0x1000
    ctx.wait_syncs(max(3, ctx.heartbeat_ticks + 1))
    answers = ctx.frames(quiet, pp.SDO_TX_COB_BASE + ctx.node_id)
    pdos = [f for f in ctx.frames(quiet) if f.sync > beat.sync and f.can_id in ctx.tpdo_cobs]
    c.expect(not answers, f"SDO upload request: {len(answers)} answers", "none")
    c.expect(not pdos, f"{len(pdos)} TPDOs while STOPPED", "none")
    beats = [f.data for f in ctx.pump_frames(quiet, "heartbeat")]
    c.expect(beats and all(b == bytes([pp.NMT_STOPPED]) for b in beats),
             f"heartbeats while stopped: {[hexs(b) for b in beats]}", "04 (heartbeat goes on)")
    since = ctx.mark()
    ctx.nmt(NMT_START)
    c.expect(ctx.wait_heartbeat(pp.NMT_OPERATIONAL, since) is not None, "NMT start from STOPPED: heartbeat 05")
    ctx.nmt(NMT_PRE_OPERATIONAL)
    return c.verdict()


@clause("CAN-6.6", "NMT to node 0 (all nodes) is obeyed; NMT to another node is ignored", "6")
def nmt_addressing(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    since = ctx.mark()
    ctx.nmt(NMT_START, node=0)
    c.expect(ctx.wait_heartbeat(pp.NMT_OPERATIONAL, since) is not None, "NMT start to node 0: heartbeat 05")
    other = ctx.node_id % 127 + 1
    ctx.nmt(NMT_PRE_OPERATIONAL, node=other)
    since = ctx.mark()
    ctx.wait_syncs(ctx.heartbeat_ticks + 1)
    beats = [hexs(f.data) for f in ctx.pump_frames(since, "heartbeat")]
    c.expect(beats and all(b == "05" for b in beats), f"NMT pre-operational to node {other}: heartbeats {beats}",
             "still 05")
    since = ctx.mark()
    ctx.nmt(NMT_PRE_OPERATIONAL, node=0)
    c.expect(ctx.wait_heartbeat(pp.NMT_PRE_OPERATIONAL, since) is not None,
             "NMT pre-operational to node 0: heartbeat 7F")
    return c.verdict()


# ===== 7 Heartbeat ================================================================================================
@clause("CAN-7.1", "Producer heartbeat every 0x1017 ms of bus time, counted in SYNC ticks (1000: each SYNC, 2000: "
        "every 2nd, 0: none), carrying the NMT state", "7", timeout_s=120)
def producer_heartbeat(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    period = ctx.sdo_read(pp.PRODUCER_HEARTBEAT_MS.index)
    c.note(f"0x1017 = {period} ms, SYNC tick = {ctx.tick_ms} ms")
    try:
        for period_ms, syncs in ((period, 4), (2 * ctx.tick_ms, 4), (0, 3)):
            if period_ms and period_ms < ctx.tick_ms:
                c.note(f"{period_ms} ms is shorter than a SYNC tick: not counted")
                continue
            ctx.sdo_write(pp.PRODUCER_HEARTBEAT_MS.index, 0, period_ms)
            start = ctx.wait_syncs(1)
            ctx.wait_syncs(syncs)
            # complete windows only: what follows SYNC start .. start+syncs-1 (SYNC start+syncs is in)
            beats = [f for f in ctx.pump_frames(0, "heartbeat") if start <= f.sync < start + syncs]
            expected = syncs * ctx.tick_ms / period_ms if period_ms else 0
            c.expect(abs(len(beats) - expected) <= (1 if period_ms else 0),
                     f"0x1017 = {period_ms}: {len(beats)} heartbeats in {syncs} SYNCs", f"{expected:g}")
            c.expect(all(f.data == bytes([pp.NMT_PRE_OPERATIONAL]) for f in beats),
                     f"states {sorted({hexs(f.data) for f in beats})}", "7F (PRE-OPERATIONAL)")
    finally:
        ctx.sdo_write(pp.PRODUCER_HEARTBEAT_MS.index, 0, period)
    return c.verdict()


def _consumer_setup(ctx: CanTester) -> tuple[int, int, int]:
    """Watch our heartbeat: (the old 0x1016:01, consumer time ms, in SYNC ticks)."""
    old = ctx.sdo_read(pp.CONSUMER_HEARTBEAT_1.index, 1)
    time_ms = old & 0xFFFF or 3000
    ticks = math.ceil(time_ms / ctx.tick_ms)
    if ctx.ticks_wall(ticks + 6) > ctx.max_wait_s:
        raise NotApplicable(f"the consumer time {time_ms} ms would take {ctx.ticks_wall(ticks + 6):.0f} s here, "
                            f"more than the {ctx.max_wait_s:g} s allowed (max_wait_s)")
    ctx.sdo_write(pp.CONSUMER_HEARTBEAT_1.index, 1, ctx.master_id << 16 | time_ms)
    return old, time_ms, ticks


@clause("CAN-7.2", "Consumer heartbeat: monitoring starts with the first heartbeat received (a master that sends "
        "none is not reported)", "7", timeout_s=120)
def consumer_not_started(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    old, time_ms, ticks = _consumer_setup(ctx)
    try:
        ctx.operational()
        since = ctx.mark()
        ctx.wait_syncs(ticks + 2)
        lost = [f for f in ctx.pump_frames(since, "emcy") if emcy_code(f) == pp.EMCY_HEARTBEAT_LOST]
        status = ctx.status()
        c.expect(not lost and status & pp.Status.REMOTE_OK and not status & pp.Status.COMMS_LOST,
                 f"no heartbeat from node {ctx.master_id} for {ticks + 2} SYNCs (consumer {time_ms} ms): "
                 f"{len(lost)} EMCY 0x8130, status {status_text(status)}", "no alarm")
    finally:
        ctx.sdo_write(pp.CONSUMER_HEARTBEAT_1.index, 1, old)
    return c.verdict()


@clause("CAN-7.3", "Consumer heartbeat lost: EMCY 0x8130 (error register 0x11) within the 0x1016 time in SYNC "
        "ticks, the pump stops (0x2007 = 0), COMMS_LOST latched until ACK_ALARMS after the heartbeat returns",
        "7", timeout_s=120)
def consumer_lost(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    old, time_ms, ticks = _consumer_setup(ctx)
    action = ctx.sdo_read(pp.HOST_LOSS_ACTION.index)
    emcy_cob = pp.EMCY_COB_BASE + ctx.node_id
    try:
        ctx.heartbeat_on = True
        ctx.operational()
        ctx.pulse(int(pp.Command.START))
        since = ctx.mark()
        ctx.wait_syncs(ticks + 1)
        early = [f for f in ctx.pump_frames(since, "emcy") if emcy_code(f) == pp.EMCY_HEARTBEAT_LOST]
        status = ctx.status()
        c.require(not early and status & pp.Status.INFUSING and status & pp.Status.REMOTE_OK,
                  f"with our heartbeat each SYNC: {status_text(status)}, {len(early)} EMCY 0x8130")
        ctx.heartbeat_on = False
        last = ctx.heartbeats_sent[-1]
        since = ctx.mark()
        emcy = ctx.wait_frame(lambda f: f.can_id == emcy_cob and emcy_code(f) == pp.EMCY_HEARTBEAT_LOST,
                              since, ctx.ticks_wall(ticks + 3) + 0.5)
        c.require(emcy is not None, f"EMCY 0x8130 within {ticks + 3} SYNCs of our last heartbeat")
        after = emcy.sync - last
        c.expect(ticks <= after <= ticks + 1, f"EMCY 0x8130 after SYNC {emcy.sync}, {after} SYNCs after our last "
                 f"heartbeat (SYNC {last})", f"{ticks} to {ticks + 1} ({time_ms} ms)")
        flags = struct.unpack_from("<I", emcy.data, 3)[0] if len(emcy.data) >= 7 else 0
        c.expect(len(emcy.data) == 8 and emcy.data[2] == 0x11 and flags & pp.Alarm.COMMS_LOST,
                 f"{emcy_text(emcy)}", "error register 0x11, alarm flag 3")
        status, rate = ctx.status(), ctx.sdo_read(pp.ACTUAL_RATE.index)
        stops = action == pp.HOST_LOSS_STOP
        c.expect(bool(status & pp.Status.STOPPED) == stops and status & pp.Status.COMMS_LOST
                 and status & pp.Status.ALARM_ACTIVE and not status & pp.Status.REMOTE_OK and (rate == 0) == stops,
                 f"0x2007 = {action}: {status_text(status)}, actual rate {rate}",
                 f"{'STOPPED' if stops else 'INFUSING'}|COMMS_LOST|ALARM_ACTIVE, no REMOTE_OK")
        ctx.heartbeat_on = True
        ctx.wait_syncs(2)
        flags = ctx.sdo_read(pp.ALARM_FLAGS.index)
        c.expect(flags & pp.Alarm.COMMS_LOST, f"heartbeat back: alarm flags 0x{flags:X}", "COMMS_LOST still latched")
        since = ctx.mark()
        ctx.pulse(int(pp.Command.ACK_ALARMS))
        flags = ctx.sdo_read(pp.ALARM_FLAGS.index)
        reset = ctx.wait_frame(lambda f: f.can_id == emcy_cob and emcy_code(f) == 0, since, ctx.ticks_wall(3) + 0.5)
        c.expect(flags == 0 and reset is not None,
                 f"ACK_ALARMS: alarm flags 0x{flags:X}, {emcy_text(reset) if reset else 'no EMCY 0x0000'}")
        status = ctx.status()
        c.expect(status & pp.Status.STOPPED or not stops, f"after ACK: {status_text(status)}",
                 "STOPPED (no restart by itself)")
    finally:
        ctx.heartbeat_on = False
        ctx.sdo_write(pp.CONSUMER_HEARTBEAT_1.index, 1, old)       # ends the monitoring
        ctx.pulse(int(pp.Command.STOP | pp.Command.ACK_ALARMS))
    return c.verdict()


# ===== 8 EMCY ======================================================================================================
@clause("CAN-8.1", "EMCY frames: 8 bytes, code (LE), error register as 0x1001, alarm flags (U32 LE) as 0x2115, "
        "byte 7 zero; an alarm clearing sends code 0x0000 with what remains", "8")
def emcy_format(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    rate_max = ctx.sdo_read(pp.RATE_MAX.index)
    emcy_cob = pp.EMCY_COB_BASE + ctx.node_id
    since = ctx.mark()
    ctx.sdo_try_write(pp.RATE_SETPOINT.index, 0, ctx.encode(pp.RATE_SETPOINT.index, 0, rate_max + 1))
    raised = ctx.wait_frame(lambda f: f.can_id == emcy_cob and emcy_code(f) == 0xFF04, since, ctx.ticks_wall(3) + 0.5)
    register, flags = ctx.sdo_read(pp.ERROR_REGISTER.index), ctx.sdo_read(pp.ALARM_FLAGS.index)
    c.require(raised is not None, "EMCY 0xFF04 after a refused setpoint")
    since = ctx.mark()
    ctx.sdo_write(pp.RATE_SETPOINT.index, 0, TEST_SETPOINT)
    cleared = ctx.wait_frame(lambda f: f.can_id == emcy_cob and emcy_code(f) == 0, since, ctx.ticks_wall(3) + 0.5)
    c.require(cleared is not None, "EMCY 0x0000 after an accepted setpoint")
    for f, want_register, want_flags in ((raised, register, flags), (cleared, 0, 0)):
        d = f.data
        ok = (len(d) == 8 and d[2] == want_register and struct.unpack_from("<I", d, 3)[0] == want_flags
              and d[7] == 0 and d[2] == pp.error_register(want_flags))
        c.expect(ok, f"{emcy_text(f)}", f"8 bytes, register 0x{want_register:02X}, flags 0x{want_flags:08X}, byte 7 0")
    c.expect(flags & pp.Alarm.SETPOINT_REFUSED and register == 0x81,
             f"while refused 0x1001 = 0x{register:02X}, 0x2115 = 0x{flags:X}", "0x81, flag 4")
    return c.verdict()


# ===== 9 SYNC and TIME ===============================================================================================
def _private_sync(ctx: CanTester) -> int:
    """Move the pump's SYNC to a COB-ID of the tester's own (its node's EMCY COB-ID, which it
    never sends), so that no other SYNC producer on the bus reaches the pump; returns it."""
    cob = pp.EMCY_COB_BASE + ctx.master_id
    ctx.sdo_write(pp.COB_ID_SYNC.index, 0, cob)
    return cob


def _sync_answer(ctx: CanTester, cob: int, data: bytes = b"") -> list[Frame]:
    """Send one SYNC on `cob`; the TPDOs that answer it (waited for up to a SYNC tick)."""
    since = ctx.mark()
    ctx.network.send_message(cob, data)
    last = ctx.tpdo_cobs[2]
    ctx.wait_frame(lambda f: f.can_id == last and not f.extended, since, ctx.ticks_wall(1) + 0.3)
    return ctx.tpdos(since)


@clause("CAN-9.1", "SYNC is consumed on the COB-ID of 0x1005: a written one is followed, the old one no longer "
        "answered; bit 30 (produce SYNC) and bit 29 (29-bit) are refused with 0x06090030", "9")
def sync_cob_id(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    original = ctx.sdo_read(pp.COB_ID_SYNC.index)
    for value, what in ((original | pp.COB_ID_SYNC_PRODUCER, "bit 30 (produce)"),
                        (original | pp.COB_ID_EXTENDED, "bit 29 (29-bit)")):
        abort = ctx.sdo_try_write(pp.COB_ID_SYNC.index, 0, ctx.encode(pp.COB_ID_SYNC.index, 0, value))
        expect_abort(c, f"0x1005 = 0x{value:08X}, {what}", abort, pp.ABORT_VALUE_RANGE)
        after = ctx.sdo_read(pp.COB_ID_SYNC.index)
        c.expect(after == original, f"reads 0x{after:08X}", f"0x{original:08X} (unchanged)")
    try:
        ctx.operational()
        cob = _private_sync(ctx)
        c.expect(ctx.sdo_read(pp.COB_ID_SYNC.index) == cob, f"0x1005 = 0x{cob:03X} written")
        answer = _sync_answer(ctx, cob)
        c.expect([f.can_id for f in answer] == ctx.tpdo_cobs,
                 f"SYNC on 0x{cob:03X}: {[hex(f.can_id) for f in answer]}", "TPDO1-3")
        old = _sync_answer(ctx, original & 0x7FF)
        c.expect(not old, f"SYNC on the old 0x{original & 0x7FF:03X}: {len(old)} TPDOs", "none")
    finally:
        ctx.nmt(NMT_PRE_OPERATIONAL)
        ctx.sdo_write(pp.COB_ID_SYNC.index, 0, original)
    return c.verdict()


@clause("CAN-9.2", "One TPDO set per SYNC; with a SYNC counter (1 data byte, 1..240) a type-n TPDO follows the "
        "counter; a malformed SYNC (counter 0 or > 240, 2 bytes) is ignored", "9")
def sync_counter(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    original, type1 = ctx.sdo_read(pp.COB_ID_SYNC.index), ctx.sdo_read(pp.TPDO_COMM[0], 2)
    try:
        ctx.sdo_write(pp.TPDO_COMM[0], 2, 2)
        ctx.operational()
        cob = _private_sync(ctx)
        once = [f.can_id for f in _sync_answer(ctx, cob)]
        c.expect(once in (ctx.tpdo_cobs, ctx.tpdo_cobs[1:]),
                 f"SYNC without a counter: {[hex(i) for i in once]}", "one set (TPDO1 of type 2 or not)")
        for counter in (1, 2, 3, 4, 9, 10):      # the counter decides, not how many SYNCs came before
            answer = [f.can_id for f in _sync_answer(ctx, cob, bytes([counter]))]
            want = ctx.tpdo_cobs if counter % 2 == 0 else ctx.tpdo_cobs[1:]
            c.expect(answer == want, f"counter {counter}, TPDO1 of type 2: {[hex(i) for i in answer]}",
                     f"{[hex(i) for i in want]}")
        for data in (b"\x00", bytes([241]), b"\x01\x02"):
            answer = _sync_answer(ctx, cob, data)
            c.expect(not answer, f"SYNC {hexs(data)}: {len(answer)} TPDOs", "none (malformed)")
    finally:
        ctx.nmt(NMT_PRE_OPERATIONAL)
        ctx.sdo_write(pp.COB_ID_SYNC.index, 0, original)
        ctx.sdo_write(pp.TPDO_COMM[0], 2, type1)
    return c.verdict()


# ===== 10 Error behaviour ============================================================================================
@clause("CAN-10.1", "SDO to an absent index aborts 0x06020000, to an absent sub-index 0x06090011", "10")
def sdo_absent(ctx: CanTester):
    c = Checks()
    for index, sub, code in ((0x2200, 0, ABORT_NO_OBJECT), (0x1019, 0, ABORT_NO_OBJECT), (0x1018, 5, ABORT_NO_SUBINDEX),
                             (0x1600, 3, ABORT_NO_SUBINDEX), (0x2000, 1, ABORT_NO_SUBINDEX)):
        _data, abort = ctx.sdo_try_read(index, sub)
        expect_abort(c, f"read 0x{index:04X}:{sub:02X}", abort, code)
    expect_abort(c, "write 0x2200:00", ctx.sdo_try_write(0x2200, 0, b"\x01\x00"), ABORT_NO_OBJECT)
    return c.verdict()


@clause("CAN-10.2", "An SDO write of the wrong length aborts 0x06070010 and changes nothing", "10")
def sdo_wrong_length(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    for entry, data in ((pp.CONCENTRATION, b"\x10\x27"), (pp.SYRINGE_SIZE, b"\x32\x00\x00\x00"),
                        (pp.HOST_LOSS_ACTION, b"\x00\x00"), (pp.PRODUCER_HEARTBEAT_MS, b"\xE8")):
        before = ctx.sdo_read(entry.index)
        expect_abort(c, f"0x{entry.index:04X} written {len(data)} bytes", ctx.sdo_try_write(entry.index, 0, data),
                     ABORT_LENGTH)
        after = ctx.sdo_read(entry.index)
        c.expect(after == before, f"reads {after}", f"{before}")
    return c.verdict()


@clause("CAN-10.3", "Malformed NMT and TIME, unknown COB-IDs and extended frames are ignored: state and service "
        "unchanged", "10")
def ignored_input(ctx: CanTester):
    c = Checks()
    ctx.baseline()
    ctx.operational()
    ctx.network.send_message(pp.NMT_COB_ID, b"\x80")                 # NMT without a node byte
    ctx.network.send_message(pp.TIME_COB_ID, b"\x01\x02\x03")        # TIME too short
    ctx.network.send_message(0x123, bytes(range(8)))
    ctx.network.send_message(0x0600 + ctx.node_id | 0x10000000, bytes(8))   # extended id
    ctx.network.send_message(pp.NMT_COB_ID, b"\x7E\x00")             # unknown NMT command
    since = ctx.mark()
    ctx.wait_syncs(ctx.heartbeat_ticks + 1)
    beats = [hexs(f.data) for f in ctx.pump_frames(since, "heartbeat")]
    status = ctx.status()
    c.expect(beats and all(b == "05" for b in beats) and status & pp.Status.REMOTE_OK,
             f"after them: heartbeats {beats}, status {status_text(status)}", "still OPERATIONAL")
    c.expect(ctx.sdo_read(0x1018, 2) == ctx.var(0x1018, 2).default, "SDO still answered")
    return c.verdict()
