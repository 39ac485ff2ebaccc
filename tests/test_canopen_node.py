"""The CAN pump as a real CANopen node, driven by a stock master (python-can + canopen).

`hil rig --no-sync` (realtime, speed 1) produces no SYNC: a stock
`canopen.Network` joins the rig's bus (the endpoints file's python-can
configuration, as any third-party master would) and is the SYNC producer with
`network.sync.start(period)`. A second python-can client on the same bus, the
sniffer, stamps every frame with the wall clock when it arrives, the master's
SYNCs included (a socketcand client does not receive its own frames).

- the pump answers each SYNC with one set of TPDOs, within a few ms, and
  nothing once the master stops; its heartbeat goes on without SYNC;
- the SYNC counter (CiA 301) is respected: a type-n TPDO follows the counter;
- 0x1005 (the COB-ID the pump listens on; bit 30, producer, refused),
  0x1006 (SYNC watch), 0x1016 (consumer heartbeat: armed by the first
  heartbeat, then silence is comms lost), 0x1017 (producer heartbeat 500 ms);
- `hil conformance pump-can` passes against `hil pump --no-sync`, the tester
  producing the SYNC;
- in lockstep (in-process rig, no participant) a heartbeat period that is not
  a whole number of ticks is an instant of the rig's, and `sync_producer=False`
  puts no SYNC on the bus: the records repeat byte for byte.
"""
from __future__ import annotations

import json
import statistics
import threading
import time

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError

from emulators.patient import NOMINAL_PATIENT, table_patient
from emulators.rig import Rig, RigConfig
from live_daemons import start_daemon
from protocol import pump_profile as pp
from tools import cli

NODE = pp.DEFAULT_NODE_ID
MASTER = pp.CONTROLLER_NODE_ID
TPDO_COBS = tuple(base + NODE for base in pp.TPDO_COB_BASES)
HEARTBEAT_COB = pp.HEARTBEAT_COB_BASE + NODE
EMCY_COB = pp.EMCY_COB_BASE + NODE


class Master:
    """A stock CANopen master on the rig's bus, and a sniffer that stamps what it sees."""

    def __init__(self, can_config: dict, eds: str):
        self.network = canopen.Network()
        self.network.connect(**can_config)
        self.node = self.network.add_node(NODE, eds)          # RemoteNode from the EDS
        self.node.sdo.RESPONSE_TIMEOUT = 2.0
        self.frames: list[tuple[float, int, bytes]] = []      # (wall s, COB-ID, data), as the sniffer got them
        self._cond = threading.Condition()
        self._sniffer = can.Bus(**can_config)
        self._notifier = can.Notifier(self._sniffer, [self._on_frame], timeout=0.05)

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        with self._cond:
            self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))
            self._cond.notify_all()

    def mark(self) -> int:
        with self._cond:
            return len(self.frames)

    def since(self, mark: int, cob_id: int | None = None) -> list[tuple[float, int, bytes]]:
        with self._cond:
            got = self.frames[mark:]
        return [f for f in got if cob_id is None or f[1] == cob_id]

    def wait_for(self, mark: int, predicate, timeout_s: float):
        """The first frame after `mark` that satisfies predicate(frame), or None."""
        end = time.monotonic() + timeout_s
        seen = mark
        with self._cond:
            while True:
                for frame in self.frames[seen:]:
                    if predicate(frame):
                        return frame
                seen = len(self.frames)
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def heartbeat(self, state: int = pp.NMT_OPERATIONAL) -> None:
        self.network.send_message(pp.HEARTBEAT_COB_BASE + MASTER, bytes([state]))

    def operational(self) -> None:
        mark = self.mark()
        self.node.nmt.state = "OPERATIONAL"
        beat = self.wait_for(mark, lambda f: f[1] == HEARTBEAT_COB and f[2] == b"\x05", 3.0)
        assert beat is not None, "no heartbeat in OPERATIONAL"

    def close(self) -> None:
        self.network.sync.stop()
        self._notifier.stop()
        self._sniffer.shutdown()
        self.network.disconnect()


def abort_code(call) -> int | None:
    try:
        call()
    except SdoAbortedError as error:
        return error.code
    return None


@pytest.fixture
def rig(tmp_path):
    """`hil rig --pump can --no-sync`, realtime at speed 1, and a stock master on its bus."""
    daemon = start_daemon(tmp_path, "rig", "--pump", "can", "--no-sync", "--clock", "realtime",
                          "--speed", "1", "--duration", "120")
    master = Master(daemon.endpoints["can"], daemon.endpoints["pump_eds"])
    try:
        yield daemon, master
    finally:
        master.close()
        assert daemon.stop() == 0, daemon.log()[-3000:]


def sync_windows(frames, sync_cob: int = pp.SYNC_COB_ID):
    """[(t_sync, [frames up to the next SYNC])] of a list of sniffed frames."""
    windows = []
    for frame in frames:
        if frame[1] == sync_cob:
            windows.append((frame[0], []))
        elif windows:
            windows[-1][1].append(frame)
    return windows


def test_no_sync_rig_answers_each_sync_of_a_stock_master_one_for_one(rig):
    daemon, master = rig
    mark = master.mark()
    time.sleep(2.2)
    quiet = master.since(mark)
    assert not [f for f in quiet if f[1] == pp.SYNC_COB_ID], "the rig produced SYNC with --no-sync"
    assert len([f for f in quiet if f[1] == HEARTBEAT_COB]) >= 2, "the heartbeat needs no SYNC"
    master.operational()
    time.sleep(1.0)
    assert not [f for f in master.since(mark) if f[1] in TPDO_COBS], "TPDOs without a SYNC"

    period_s = 0.1
    mark = master.mark()
    master.network.sync.start(period_s)
    time.sleep(3.0)
    master.network.sync.stop()
    stopped = time.monotonic()
    time.sleep(1.5)
    frames = master.since(mark)
    windows = sync_windows(frames)
    assert len(windows) >= 25, f"{len(windows)} SYNCs in 3 s at {period_s} s"
    latencies = []
    for t_sync, after in windows:
        tpdos = [f for f in after if f[1] in TPDO_COBS]
        assert [f[1] for f in tpdos] == list(TPDO_COBS), f"after the SYNC at {t_sync:.3f}: {tpdos}"
        assert [len(f[2]) for f in tpdos] == [6, 8, 7]
        latencies.append(tpdos[0][0] - t_sync)
    assert max(latencies) < 0.05 and statistics.median(latencies) < 0.01, latencies
    tpdos = [f for f in frames if f[1] in TPDO_COBS]
    assert len(tpdos) == 3 * len(windows)                       # one set per SYNC, no more
    last_sync = windows[-1][0]
    assert all(f[0] < last_sync + 0.05 for f in tpdos)          # none once the SYNCs stopped
    beats = [f for f in frames if f[1] == HEARTBEAT_COB and f[0] > stopped]
    assert beats and all(f[2] == b"\x05" for f in beats)       # still alive, still OPERATIONAL
    status = master.node.sdo[pp.STATUS_WORD.index].raw
    assert status & pp.Status.REMOTE_OK and not status & pp.Status.ALARM_ACTIVE


def test_a_type_n_tpdo_follows_the_sync_counter(rig):
    daemon, master = rig
    master.operational()
    master.node.sdo[pp.TPDO_COMM[0]][2].raw = 2                # TPDO1: every 2nd SYNC
    # 8 and 9 are the 5th and 6th SYNCs since boot-up: the counter decides, not the count
    COUNTERS = (1, 2, 3, 4, 8, 9)
    mark = master.mark()
    for counter in COUNTERS:
        master.network.sync.transmit(counter)                  # SYNC with its counter byte
        time.sleep(0.15)
    for data in (b"\x00", bytes([pp.SYNC_COUNTER_MAX + 1]), b"\x01\x02"):   # malformed: ignored
        master.network.send_message(pp.SYNC_COB_ID, data)
        time.sleep(0.15)
    time.sleep(0.2)
    got = [(f[1], f[2] if f[1] == pp.SYNC_COB_ID else None) for f in master.since(mark)
           if f[1] in (pp.SYNC_COB_ID, TPDO_COBS[0], TPDO_COBS[2])]
    expected = []                      # the sniffer sees each SYNC (its counter), then its answer
    for counter in COUNTERS:
        expected.append((pp.SYNC_COB_ID, bytes([counter])))
        if counter % 2 == 0:
            expected.append((TPDO_COBS[0], None))
        expected.append((TPDO_COBS[2], None))
    expected += [(pp.SYNC_COB_ID, d) for d in (b"\x00", bytes([pp.SYNC_COUNTER_MAX + 1]), b"\x01\x02")]
    assert got == expected
    master.node.sdo[pp.TPDO_COMM[0]][2].raw = 1


def test_sync_cob_id_1005_is_where_the_pump_listens_and_producing_is_refused(rig):
    daemon, master = rig
    sdo = master.node.sdo
    assert sdo[pp.COB_ID_SYNC.index].raw == 0x80
    for value in (0x40000080, 0x20000080, 0x00000800, 0x00000000, 0x00000701):
        # bit 30 (the pump cannot produce SYNC), bit 29 (29-bit), bits 28-11, restricted CAN-IDs
        assert abort_code(lambda: setattr(sdo[pp.COB_ID_SYNC.index], "raw", value)) == pp.ABORT_VALUE_RANGE, hex(value)
        assert sdo[pp.COB_ID_SYNC.index].raw == 0x80
    master.operational()
    sdo[pp.COB_ID_SYNC.index].raw = 0x81
    assert sdo[pp.COB_ID_SYNC.index].raw == 0x81
    mark = master.mark()
    master.network.send_message(0x80, b"")
    time.sleep(0.3)
    assert not [f for f in master.since(mark) if f[1] in TPDO_COBS], "answered a SYNC on the old COB-ID"
    master.network.send_message(0x81, b"")
    assert master.wait_for(mark, lambda f: f[1] == TPDO_COBS[2], 0.5) is not None
    assert [f[1] for f in master.since(mark) if f[1] in TPDO_COBS] == list(TPDO_COBS)
    # reset communication: 0x1005 back to 0x80
    mark = master.mark()
    master.node.nmt.send_command(0x82)
    assert master.wait_for(mark, lambda f: f[1] == HEARTBEAT_COB and f[2] == b"\x00", 2.0) is not None
    assert sdo[pp.COB_ID_SYNC.index].raw == 0x80
    master.operational()
    mark = master.mark()
    master.network.sync.transmit()
    assert master.wait_for(mark, lambda f: f[1] == TPDO_COBS[2], 0.5) is not None


def test_comm_cycle_period_1006_watches_the_sync(rig):
    daemon, master = rig
    sdo = master.node.sdo
    assert sdo[pp.COMM_CYCLE_PERIOD_US.index].raw == 0         # none
    master.operational()
    sdo[pp.COMM_CYCLE_PERIOD_US.index].raw = 200_000           # 0.2 s: lost after 0.3 s without one
    assert sdo[pp.COMM_CYCLE_PERIOD_US.index].raw == 200_000
    mark = master.mark()
    master.network.sync.start(0.05)
    time.sleep(1.0)
    assert not master.since(mark, EMCY_COB), "EMCY while SYNC came every 50 ms"
    master.network.sync.stop()
    stopped = time.monotonic()
    lost = master.wait_for(mark, lambda f: f[1] == EMCY_COB, 2.0)
    assert lost is not None and lost[2][:2] == pp.EMCY_SYNC_LOST.to_bytes(2, "little"), lost
    last_sync = master.since(mark, pp.SYNC_COB_ID)[-1][0]
    assert 0.25 < lost[0] - last_sync < 0.6, lost[0] - last_sync
    register = pp.ERROR_REGISTER_GENERIC | pp.ERROR_REGISTER_COMMUNICATION
    assert lost[2][2] == register and sdo[pp.ERROR_REGISTER.index].raw == register
    time.sleep(max(0.0, stopped + 1.0 - time.monotonic()))
    assert len(master.since(mark, EMCY_COB)) == 1              # one EMCY per loss
    mark = master.mark()
    master.network.sync.transmit()                             # SYNC again: the error is gone
    back = master.wait_for(mark, lambda f: f[1] == EMCY_COB, 1.0)
    assert back is not None and back[2][:3] == b"\x00\x00\x00", back
    assert sdo[pp.ERROR_REGISTER.index].raw == 0
    sdo[pp.COMM_CYCLE_PERIOD_US.index].raw = 0                 # no cycle: SYNC not watched
    mark = master.mark()
    master.network.sync.transmit()
    time.sleep(1.0)
    assert not master.since(mark, EMCY_COB)


def test_producer_heartbeat_1017_500_ms(rig):
    daemon, master = rig
    sdo = master.node.sdo
    assert sdo[pp.PRODUCER_HEARTBEAT_MS.index].raw == 1000
    sdo[pp.PRODUCER_HEARTBEAT_MS.index].raw = 500
    assert sdo[pp.PRODUCER_HEARTBEAT_MS.index].raw == 500
    time.sleep(1.1)                                            # the new period starts at the next tick
    mark = master.mark()
    time.sleep(3.1)
    beats = [f[0] for f in master.since(mark, HEARTBEAT_COB)]
    assert len(beats) in (6, 7), beats
    intervals = [b - a for a, b in zip(beats, beats[1:])]
    assert all(0.4 < dt < 0.6 for dt in intervals), intervals
    assert all(f[2] == bytes([pp.NMT_PRE_OPERATIONAL]) for f in master.since(mark, HEARTBEAT_COB))
    sdo[pp.PRODUCER_HEARTBEAT_MS.index].raw = 0                # off
    mark = master.mark()
    time.sleep(1.5)
    assert not master.since(mark, HEARTBEAT_COB)


def test_consumer_heartbeat_1016_armed_by_the_first_heartbeat_then_silence_is_comms_lost(rig):
    daemon, master = rig
    sdo = master.node.sdo
    entry = sdo[pp.CONSUMER_HEARTBEAT_1.index][1]
    assert entry.raw == MASTER << 16 | 3000
    entry.raw = MASTER << 16 | 1000                            # watch node 1, 1 s
    assert entry.raw == MASTER << 16 | 1000
    master.operational()
    time.sleep(2.5)                                            # no heartbeat from us yet: not watched
    assert not sdo[pp.ALARM_FLAGS.index].raw & pp.Alarm.COMMS_LOST
    mark = master.mark()
    for _ in range(10):                                        # the first heartbeat arms the watch
        master.heartbeat()
        time.sleep(0.2)
    assert not sdo[pp.ALARM_FLAGS.index].raw & pp.Alarm.COMMS_LOST
    assert sdo[pp.STATUS_WORD.index].raw & pp.Status.REMOTE_OK
    silent = time.monotonic()                                  # then silence: lost after 1 s of it
    emcy = master.wait_for(mark, lambda f: f[1] == EMCY_COB, 4.0)
    assert emcy is not None and emcy[2][:2] == pp.EMCY_HEARTBEAT_LOST.to_bytes(2, "little"), emcy
    assert 0.9 < emcy[0] - silent < 3.5
    assert sdo[pp.ALARM_FLAGS.index].raw & pp.Alarm.COMMS_LOST
    status = sdo[pp.STATUS_WORD.index].raw
    assert status & pp.Status.COMMS_LOST and not status & pp.Status.REMOTE_OK


def test_conformance_passes_against_the_pump_without_sync_the_tester_producing_it(tmp_path, capsys):
    daemon = start_daemon(tmp_path, "pump", "--face", "can", "--no-sync", "--clock", "realtime", "--speed", "10")
    try:
        report_path = tmp_path / "report.json"
        status = cli.main(["conformance", "pump-can", "--endpoints", str(tmp_path / "endpoints.json"),
                           "--sync-period", "0.1", "--json", str(report_path)])
        capsys.readouterr()
        report = json.loads(report_path.read_text())
    finally:
        assert daemon.stop() == 0, daemon.log()[-3000:]
    bad = {c["id"]: c["evidence"] for c in report["clauses"] if c["status"] != "pass"}
    assert not bad and status == 0, json.dumps(bad, indent=1)
    assert "no SYNC on the bus: the tester sends SYNC every 0.1 s" in report["target"]


def _lockstep_can_log(tmp_path, name: str, heartbeat_ms: int, sync_producer: bool = True) -> bytes:
    """can.log of a 4 s lockstep rig, the CAN pump alone, 0x1017 written before it runs."""
    rig = Rig(RigConfig(patient=table_patient(NOMINAL_PATIENT), duration_s=4, pump_face="can",
                        bis_monitor=False, clock="lockstep", wait_for_control=False, control=False,
                        sync_producer=sync_producer, run_dir=tmp_path / f"{name}-run",
                        record_dir=tmp_path / name))
    try:
        rig.open()
        rig.can_face.node.set_data(pp.PRODUCER_HEARTBEAT_MS.index, 0, heartbeat_ms.to_bytes(2, "little"))
        rig.run()
    finally:
        rig.close()
    return (tmp_path / name / "can.log").read_bytes()


def test_lockstep_timers_are_instants_and_no_sync_means_none_on_the_bus(tmp_path):
    log = _lockstep_can_log(tmp_path, "a", 500)
    assert log == _lockstep_can_log(tmp_path, "b", 500)              # byte for byte
    frames = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(tmp_path / "a" / "can.log"))]
    beats = [t for t, cob, data in frames if cob == HEARTBEAT_COB and data != b"\x00"]
    assert beats == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5]           # stamped with the instant's bus time
    assert [t for t, cob, _ in frames if cob == pp.SYNC_COB_ID] == [0.0, 1.0, 2.0, 3.0]
    _lockstep_can_log(tmp_path, "c", 1000, sync_producer=False)
    frames = [(m.timestamp, m.arbitration_id) for m in can.LogReader(str(tmp_path / "c" / "can.log"))]
    assert not [f for f in frames if f[1] == pp.SYNC_COB_ID]
    assert [t for t, cob in frames if cob == HEARTBEAT_COB] == [0.0, 0.0, 1.0, 2.0, 3.0]   # boot-up, then each tick
    assert [t for t, cob in frames if cob == pp.TIME_COB_ID] == [0.0]  # the rig's clock, still


@pytest.mark.parametrize("argv, message", [
    (("rig", "--pump", "serial", "--no-sync"), "--no-sync is the CAN face's: it needs --pump can or both"),
    (("pump", "--face", "serial", "--no-sync"), "--no-sync is the CAN face's: it needs --face can or both"),
])
def test_no_sync_without_a_can_face_is_a_usage_error(capsys, argv, message):
    assert cli.main(list(argv)) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_the_controller_produces_the_sync_for_a_rig_that_does_not(tmp_path):
    """`hil controller --sync-producer` in front of `hil rig --no-sync` (as of a real pump
    with no master on the bus): its SYNCs are the cycle; the pump answers each one."""
    import subprocess
    import sys
    record = tmp_path / "record"
    daemon = start_daemon(tmp_path, "rig", "--pump", "can", "--no-sync", "--clock", "realtime",
                          "--speed", "1", "--duration", "60", "--record", str(record))
    log_path = tmp_path / "controller.jsonl"
    controller = subprocess.Popen([sys.executable, "-m", "tools.cli", "controller", "--endpoints",
                                   str(tmp_path / "endpoints.json"), "--pump", "can", "--sync-producer",
                                   "--algorithm", "pid", "--log", str(log_path)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60.0           # started (a loaded machine takes seconds)
        while b'"kind":"pump_connected"' not in (log_path.read_bytes() if log_path.exists() else b""):
            assert controller.poll() is None and time.monotonic() < deadline, controller.stderr.read()
            time.sleep(0.1)
        time.sleep(10.0)
    finally:
        controller.terminate()
        assert controller.wait(10) == 0, controller.stderr.read()
        assert daemon.stop() == 0, daemon.log()[-3000:]
    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    cycles = [r for r in records if r["kind"] == "decision" and not r.get("on_timer")]
    assert len(cycles) >= 8                              # one a SYNC of its own, 1 s apart
    gaps = [b["t_s"] - a["t_s"] for a, b in zip(cycles, cycles[1:])]
    assert all(abs(g - 1.0) < 0.2 for g in gaps), gaps
    statuses = [r for r in records if r["kind"] == "pump_status"]
    assert statuses and statuses[-1]["status"]["status_word"] & pp.Status.INFUSING   # TPDOs answered them
    assert statuses[-1]["status"]["rate_actual_ml_h"] > 0
    with open(record / "trend.csv") as f:
        rates = [float(line.split(",")[9]) for line in list(f)[1:]]
    assert max(rates) > 0                                # the pump took the commands
