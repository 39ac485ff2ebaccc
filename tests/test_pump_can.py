"""The pump's CANopen face and the controller's CANopen client, over a real bus.

Realistic set-up: the loopback hub (emulators/canbus.py) with one socketcand
client for the rig and one for each master (our client, a stock canopen
RemoteNode, a sniffer). A small harness plays the rig's role in a thread,
in the rig's order per tick: TIME (every 60 ticks), SYNC, face.on_sync, the
window (service until the RPDO came or a wall-clock limit), apply_pending,
pump.tick. The SDO error matrix runs on python-can's `virtual` bus.
Frames are decoded here with struct from the spec's layouts, not with the
face's code.
"""
from __future__ import annotations

import queue
import selectors
import struct
import subprocess
import sys
import threading
import time
import uuid

import can
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from controller.pump_can_client import CanopenPumpClient
from emulators.canbus import CanHub
from emulators.faces import NullLink
from emulators.pump_can import CanopenPumpFace
from emulators.pump_model import PumpConfig, SyringePump
from protocol import pump_profile as pp
from protocol.links import open_can

NODE = pp.DEFAULT_NODE_ID
TS_S = 1.0
EPOCH_UNIX_S = 1_767_254_400.0      # 2026-01-01 08:00 UTC


class RigHarness:
    """The rig's role: one thread owns the face, the pump and the rig's bus."""

    def __init__(self, bus, pump, face, link, window_s=0.5):
        self.bus, self.pump, self.face, self.link = bus, pump, face, link
        self.window_s = window_s
        self.k = 0
        self.windows_timed_out = 0
        self._jobs: queue.Queue = queue.Queue()
        self._stop = False
        self._sel = selectors.DefaultSelector()
        self._fds = face.fds()
        for fd in self._fds:
            self._sel.register(fd, selectors.EVENT_READ)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def t_s(self):
        return self.k * TS_S

    def _wait_input(self, timeout_s):
        if self._fds:
            self._sel.select(timeout_s)
        else:                       # virtual bus: no fd, poll
            time.sleep(min(timeout_s, 0.0005))

    def _run(self):
        while not self._stop:
            try:
                job, box = self._jobs.get_nowait()
            except queue.Empty:
                self._wait_input(0.002)
                self.face.service(self.t_s)
                continue
            try:
                box["result"] = job()
            except BaseException as error:   # handed to the caller
                box["error"] = error
            box["done"].set()

    def _tick(self):
        t_s = self.t_s
        self.link.commands = 0
        if self.k % 60 == 0:
            self.bus.send(can.Message(arbitration_id=pp.TIME_COB_ID, is_extended_id=False,
                                      data=pp.encode_time_of_day(EPOCH_UNIX_S + t_s)))
        self.bus.send(can.Message(arbitration_id=pp.SYNC_COB_ID, is_extended_id=False, data=b""))
        self.face.on_sync(t_s)
        deadline = time.monotonic() + self.window_s
        while self.link.commands == 0:
            left = deadline - time.monotonic()
            if left <= 0:
                self.windows_timed_out += 1
                break
            self._wait_input(left)
            self.face.service(t_s)
        self.face.apply_pending(t_s)
        self.pump.tick(t_s, TS_S)
        self.k += 1

    def call(self, job, *args):
        """Run job(*args) in the rig's thread and return its result."""
        box = {"done": threading.Event()}
        self._jobs.put((lambda: job(*args), box))
        assert box["done"].wait(30), "rig harness stuck"
        if "error" in box:
            raise box["error"]
        return box.get("result")

    def tick(self, n=1):
        self.call(lambda: [self._tick() for _ in range(n)])

    def stop(self):
        self._stop = True
        self._thread.join(5)


class ControlLoop:
    """A minimal controller loop: one command per SYNC (None: command_stop)."""

    def __init__(self, client, rate_mg_min=None):
        self.client = client
        self.rate_mg_min = rate_mg_min
        self.syncs = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop:
            sync = self.client.wait_sync(0.05)
            if sync is None or self._stop:
                continue
            self.syncs.append(sync)
            if self.rate_mg_min is None:
                self.client.command_stop()
            else:
                self.client.command_rate(self.rate_mg_min)

    def stop(self):
        self._stop = True
        self._thread.join(5)


def drain(bus, quiet_s=0.05):
    got = []
    while (msg := bus.recv(quiet_s)) is not None:
        got.append(msg)
    return got


def frames(msgs, can_id):
    return [bytes(m.data) for m in msgs if m.arbitration_id == can_id]


def emcy_codes(msgs):
    return [struct.unpack_from("<H", d)[0] for d in frames(msgs, pp.EMCY_COB_BASE + NODE)]


# ---------------------------------------------------------------- fixtures

@pytest.fixture
def hub():
    with CanHub() as h:
        yield h


@pytest.fixture
def open_bus(hub):
    opened = []

    def _open():
        bus = open_can(dict(hub.can_config, tcp_tune=True))
        opened.append(bus)
        return bus
    yield _open
    for bus in opened:
        bus.shutdown()


@pytest.fixture
def make_rig(hub, open_bus):
    made = []

    def _make(config=None, window_s=0.5, before_face=None):
        if before_face:
            before_face()
        bus = open_bus()
        pump = SyringePump(config or PumpConfig())
        link = NullLink()
        face = CanopenPumpFace(bus, pump, node_id=NODE, link=link, serial_number=4242)
        rig = RigHarness(bus, pump, face, link, window_s=window_s)
        made.append(rig)
        return rig
    yield _make
    for rig in made:
        rig.stop()


@pytest.fixture
def make_client(hub):
    made = []

    def _make(**kwargs):
        kwargs.setdefault("bootup_wait_s", 0.2)
        client = CanopenPumpClient(dict(hub.can_config, tcp_tune=True), NODE, str(pp.EDS_PATH), **kwargs)
        made.append(client)
        return client
    yield _make
    for client in made:
        client.close()


@pytest.fixture
def stock_master(hub):
    """A stock canopen master: RemoteNode from the EDS alone, nothing of ours."""
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.1          # a quick teardown
    network.bus = open_can(dict(hub.can_config, tcp_tune=True))
    network.connect()
    node = network.add_node(NODE, str(pp.EDS_PATH))
    yield network, node
    network.disconnect()


def connected(make_rig, make_client, config=None, rate_mg_min=None, **client_kwargs):
    rig = make_rig(config)
    client = make_client(**client_kwargs)
    client.connect()
    loop = ControlLoop(client, rate_mg_min)
    return rig, client, loop


# ---------------------------------------------------------------- NMT, stock master

def test_boot_up_then_nmt_start_goes_operational_and_takes_control(make_rig, open_bus):
    sniffer = open_bus()
    time.sleep(0.15)                       # the hub holds a new client's frames 0.1 s
    rig = make_rig(window_s=0.05)
    got = drain(sniffer)
    assert frames(got, pp.HEARTBEAT_COB_BASE + NODE) == [bytes([pp.NMT_BOOTUP])]
    assert rig.face.state == pp.NMT_PRE_OPERATIONAL and not rig.link.in_control
    rig.tick()                             # pre-operational: heartbeat, no PDO
    got = drain(sniffer)
    assert frames(got, pp.HEARTBEAT_COB_BASE + NODE) == [bytes([pp.NMT_PRE_OPERATIONAL])]
    assert not frames(got, pp.TPDO_COB_BASES[0] + NODE)
    sniffer.send(can.Message(arbitration_id=0, data=[0x01, NODE], is_extended_id=False))
    deadline = time.monotonic() + 2
    while not rig.link.in_control and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rig.link.in_control and rig.face.state == pp.NMT_OPERATIONAL
    rig.tick()
    got = drain(sniffer)
    assert frames(got, pp.HEARTBEAT_COB_BASE + NODE) == [bytes([pp.NMT_OPERATIONAL])]
    assert len(frames(got, pp.TPDO_COB_BASES[0] + NODE)) == 1


def test_stock_master_starts_sets_rate_reads_status_volume_and_heartbeat(make_rig, stock_master):
    network, node = stock_master
    rig = make_rig()
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    assert node.sdo[0x1018][4].raw == 4242           # the emulator's serial number
    node.nmt.state = "OPERATIONAL"
    rpdo = node.rpdo[1]
    rpdo[0x2100].raw = pp.Command.START
    rpdo[0x2101].raw = 36000                         # 360.00 ml/h = 0.1 ml per second
    # a synchronous master: one RPDO1 answering every SYNC
    network.subscribe(pp.SYNC_COB_ID, lambda *args: rpdo.transmit())
    rig.tick(10)
    assert rig.windows_timed_out == 0
    time.sleep(0.05)                                 # the last TPDOs are on their way
    assert node.tpdo[1].is_received
    status = node.tpdo[1][0x2110].raw
    assert status & pp.Status.INFUSING and not status & pp.Status.STOPPED
    assert status & pp.Status.REMOTE_OK
    assert node.tpdo[1][0x2111].raw == 36000
    # TPDO2 of the 10th SYNC: 9 ticks delivered; SDO after 10 ticks: 1.000 ml
    assert node.tpdo[2][0x2112].raw == 900
    assert node.tpdo[2][0x2113].raw == 50000 - 900
    assert node.sdo[0x2112].raw == 1000
    assert node.sdo[0x2112].phys == pytest.approx(1.0)
    assert node.nmt.state == "OPERATIONAL" and node.nmt.timestamp is not None
    network.unsubscribe(pp.SYNC_COB_ID)


# ---------------------------------------------------------------- our client

def test_client_converts_with_the_concentration_read_from_the_pump(make_rig, make_client, open_bus):
    sniffer = open_bus()
    rig = make_rig()
    client = make_client()
    info = client.connect()
    assert info.concentration_mg_ml == 10.0 and info.syringe_ml == 50
    assert (info.rate_min_ml_h, info.rate_max_ml_h) == (0.1, 1200.0)
    assert info.serial_number == 4242 and info.device_name == "HIL syringe pump"
    assert rig.link.in_control and rig.face.state == pp.NMT_OPERATIONAL
    # the client armed the pump's consumer heartbeat on its own node id
    assert rig.call(lambda: rig.face.node.sdo[0x1016][1].raw) == (pp.CONTROLLER_NODE_ID << 16) | 3000
    loop = ControlLoop(client, rate_mg_min=5.0)      # 5 mg/min at 10 mg/ml = 30 ml/h
    rig.tick(3)
    loop.stop()
    rpdos = [struct.unpack("<HI", d) for d in frames(drain(sniffer), pp.RPDO1_COB_BASE + NODE)]
    assert [sp for _, sp in rpdos][-3:] == [3000, 3000, 3000]
    assert rpdos[-3][0] & pp.Command.START and not rpdos[-1][0] & pp.Command.START
    assert rig.pump.running and rig.pump.rate_set_ml_h == 30.0
    status = client.status
    assert status.infusing and status.rate_actual_ml_h == 30.0
    assert status.rate_actual_mg_min == pytest.approx(5.0)
    # the pump now holds 20 mg/ml (SDO write while stopped); the client re-reads it
    client.command_stop()
    rig.tick()
    client.node.sdo[0x2000].raw = 20000
    assert rig.pump.config.concentration_mg_ml == 20.0
    assert client.reinitialise().concentration_mg_ml == 20.0
    loop = ControlLoop(client, rate_mg_min=5.0)      # same dose, half the volume
    rig.tick(3)
    loop.stop()
    rpdos = [struct.unpack("<HI", d) for d in frames(drain(sniffer), pp.RPDO1_COB_BASE + NODE)]
    assert rpdos[-1][1] == 1500 and rig.pump.rate_set_ml_h == 15.0
    assert client.status.rate_actual_mg_min == pytest.approx(5.0)


def test_out_of_range_setpoint_is_refused_never_clamped(make_rig, make_client):
    rig, client, loop = connected(make_rig, make_client, rate_mg_min=5.0)
    rig.tick(3)
    client.emergencies()
    loop.rate_mg_min = 250.0                          # 1500 ml/h > 1200 ml/h
    rig.tick(4)
    assert rig.pump.rate_set_ml_h == 30.0 and rig.pump.running     # the last accepted, still infusing
    status = client.status
    assert status.setpoint_refused and status.alarm_flags & pp.Alarm.SETPOINT_REFUSED
    assert status.infusing and status.rate_actual_ml_h == 30.0
    refused = [e for e in client.emergencies() if e.code == 0xFF04]
    assert len(refused) == 1                          # once, on the transition
    assert refused[0].alarm_flags & pp.Alarm.SETPOINT_REFUSED and refused[0].error_register == 0x81
    # by SDO: aborted, above and below, and the setpoint keeps its value
    with pytest.raises(SdoAbortedError) as high:
        client.node.sdo[0x2101].raw = 130000
    assert high.value.code == pp.ABORT_VALUE_TOO_HIGH
    with pytest.raises(SdoAbortedError) as low:
        client.node.sdo[0x2101].raw = 5               # 0.05 ml/h < 0.10 minimum
    assert low.value.code == pp.ABORT_VALUE_TOO_LOW
    assert client.node.sdo[0x2101].raw == 3000
    loop.rate_mg_min = 6.0                            # accepted: the flag clears with EMCY 0x0000
    rig.tick(2)
    loop.stop()
    assert rig.pump.rate_set_ml_h == 36.0
    assert [(e.code, e.alarm_flags) for e in client.emergencies()] == [(0x0000, 0)]
    assert not client.status.setpoint_refused


def test_occlusion_alarm_gives_emcy_and_its_clearing_emcy_0000(make_rig, make_client):
    rig, client, loop = connected(make_rig, make_client, rate_mg_min=60.0)  # 360 ml/h
    rig.tick(2)
    client.emergencies()
    rig.call(rig.pump.set_occlusion, True)            # the model's fault hook
    rig.tick(8)                                       # ~100 mmHg/s into a blocked line
    emcy = client.emergencies()
    assert [(e.code, e.error_register) for e in emcy] == [(0xFF01, 0x81)]
    assert emcy[0].alarms == pp.Alarm.OCCLUSION
    status = client.status
    assert not status.infusing and status.has(pp.Status.OCCLUSION) and status.alarm_active
    assert status.pressure_mmhg >= 500 and not rig.pump.running
    rig.call(rig.pump.set_occlusion, False)
    rig.tick(3)
    assert client.status.has(pp.Status.OCCLUSION)     # latched until acknowledged
    assert not client.emergencies()
    client.acknowledge_alarms()
    rig.tick(3)
    loop.stop()
    emcy = client.emergencies()
    assert [(e.code, e.error_register, e.alarm_flags) for e in emcy] == [(0x0000, 0, 0)]
    assert rig.pump.running                           # a new START edge after the ACK
    assert client.status.infusing and client.status.alarm_flags == 0


def test_consumer_heartbeat_watchdog_in_simulation_time(make_rig, make_client):
    rig, client, loop = connected(make_rig, make_client, rate_mg_min=5.0)
    rig.tick(3)
    client.emergencies()
    wall_start = time.monotonic()
    client.heartbeat_enabled = False                  # the controller keeps commanding, no heartbeat
    last_heartbeat_sync = client.last_heartbeat_sent_sync
    rig.tick(5)
    emcy = client.emergencies()
    assert [(e.code, e.error_register) for e in emcy] == [(pp.EMCY_HEARTBEAT_LOST, 0x11)]
    # 3000 ms of bus time: raised within the tick ending 3 s after the last heartbeat
    assert emcy[0].sync - last_heartbeat_sync == 3
    assert time.monotonic() - wall_start < 3.0        # far less wall time than bus time
    status = client.status
    assert status.has(pp.Status.COMMS_LOST) and not status.remote_ok
    assert not status.infusing and not rig.pump.running      # host-loss action 0: stop
    # heartbeat back, a new rate: refused until the alarm is acknowledged
    client.heartbeat_enabled = True
    loop.rate_mg_min = 8.0
    rig.tick(2)
    assert rig.pump.rate_set_ml_h == 30.0 and client.status.setpoint_refused
    assert client.status.has(pp.Status.COMMS_LOST) and client.status.remote_ok
    client.acknowledge_alarms()
    rig.tick(3)
    loop.stop()
    assert rig.pump.rate_set_ml_h == 48.0 and rig.pump.running
    codes = [e.code for e in client.emergencies()]
    assert codes.count(0xFF04) == 1 and codes.count(0x0000) == 2   # refused, then both cleared
    assert client.status.alarm_flags == 0


def test_malformed_frames_are_counted_and_the_node_keeps_serving(make_rig, make_client, open_bus):
    rig, client, loop = connected(make_rig, make_client, rate_mg_min=5.0)
    rig.tick(2)
    client.emergencies()
    raw = open_bus()
    loop.stop()
    short = can.Message(arbitration_id=pp.RPDO1_COB_BASE + NODE, data=[0x01, 0x00, 0x10],
                        is_extended_id=False)
    rig.link.commands = 0
    raw.send(short)
    raw.send(can.Message(arbitration_id=pp.SDO_RX_COB_BASE + NODE, data=b"", is_extended_id=False))
    raw.send(can.Message(arbitration_id=pp.NMT_COB_ID, data=[0x01], is_extended_id=False))
    raw.send(can.Message(arbitration_id=pp.TIME_COB_ID, data=[1, 2], is_extended_id=False))
    deadline = time.monotonic() + 2
    while rig.face.stats["rpdo_short"] < 1 and time.monotonic() < deadline:
        time.sleep(0.005)
    time.sleep(0.05)
    stats = rig.face.stats
    assert stats["rpdo_short"] == 1 and stats["malformed"] >= 2 and stats["errors"] >= 1
    assert rig.link.commands == 0                     # a short RPDO is not the cycle's command
    time.sleep(0.05)
    assert [e.code for e in client.emergencies()] == [pp.EMCY_RPDO_LENGTH]
    assert rig.pump.rate_set_ml_h == 30.0 and rig.pump.running
    assert client.node.sdo[0x2110].raw & pp.Status.INFUSING      # still answering SDO
    assert rig.call(lambda: rig.face.node.sdo[0x1003][1].raw) == pp.EMCY_RPDO_LENGTH


def test_client_detects_a_silent_pump_and_reinitialises_after_its_reboot(make_rig, make_client):
    rig, client, loop = connected(make_rig, make_client, rate_mg_min=5.0, auto_reinitialise=True)
    rig.window_s = 0.1
    rig.tick(3)
    assert client.pump_alive() and client.pump_timeout_syncs == 3
    rig.call(rig.face.power_loss)
    rig.tick(3)
    last = client.last_pump_heartbeat_sync
    assert client.pump_alive(last + 3) and not client.pump_alive(last + 4)
    rig.tick(1)
    assert not client.pump_alive()                    # 4 SYNCs without a heartbeat
    rig.call(lambda: rig.face.power_on(rig.t_s))      # boot-up, pre-operational
    rig.tick(4)
    loop.stop()
    assert client.reinitialisations == 1 and not client.pump_rebooted
    assert rig.face.state == pp.NMT_OPERATIONAL and client.pump_alive()
    assert rig.pump.running and rig.pump.rate_set_ml_h == 30.0
    assert client.status.infusing


# ---------------------------------------------------------------- SDO rules (virtual bus)

@pytest.fixture
def virtual_pump():
    channel = f"pump-can-{uuid.uuid4().hex}"
    rig_bus = open_can({"interface": "virtual", "channel": channel})
    pump = SyringePump(PumpConfig())
    link = NullLink()
    face = CanopenPumpFace(rig_bus, pump, node_id=NODE, link=link)
    rig = RigHarness(rig_bus, pump, face, link, window_s=0.05)
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.1
    network.bus = open_can({"interface": "virtual", "channel": channel})
    network.connect()
    node = network.add_node(NODE, str(pp.EDS_PATH))
    node.sdo.RESPONSE_TIMEOUT = 0.2
    yield rig, node
    rig.stop()
    network.disconnect()
    rig_bus.shutdown()


def abort_code(var, value):
    with pytest.raises(SdoAbortedError) as info:
        var.raw = value
    return info.value.code


def test_sdo_writes_follow_the_spec_rules(virtual_pump):
    rig, node = virtual_pump
    sdo = node.sdo
    assert sdo[0x2000].raw == 10000 and sdo[0x2004].raw == 120000
    assert abort_code(sdo[0x2001], 60) == pp.ABORT_VALUE_RANGE            # no 60 ml syringe model
    assert abort_code(sdo[0x2001], 101) == pp.ABORT_VALUE_TOO_HIGH
    assert abort_code(sdo[0x2002], 60000) == pp.ABORT_PARAMETER_INCOMPATIBLE   # > 50 ml
    assert abort_code(sdo[0x2003], 120000) == pp.ABORT_MAX_LESS_THAN_MIN
    assert abort_code(sdo[0x2006], 525) == pp.ABORT_VALUE_RANGE           # 50 mmHg steps
    assert abort_code(sdo[0x2006], 50) == pp.ABORT_VALUE_TOO_LOW
    assert abort_code(sdo[0x2007], 2) == pp.ABORT_VALUE_TOO_HIGH
    assert abort_code(sdo[0x1802][2], 0) == pp.ABORT_VALUE_RANGE
    assert abort_code(sdo[0x1003][0], 1) == pp.ABORT_VALUE_RANGE
    assert abort_code(sdo[0x1A00][1], 0x21120020) == pp.ABORT_READ_ONLY   # static mapping
    assert abort_code(sdo[0x2112], 0) == pp.ABORT_READ_ONLY
    sdo[0x2006].raw = 300
    sdo[0x2007].raw = 1
    sdo[0x2003].raw = 50
    assert abort_code(sdo[0x2001], 20) == pp.ABORT_PARAMETER_INCOMPATIBLE  # 50 ml still in it
    sdo[0x2002].raw = 20000                           # load 20 ml
    assert sdo[0x2113].raw == 20000
    sdo[0x2001].raw = 20                              # a 20 ml syringe caps the rate at 600 ml/h
    assert sdo[0x2004].raw == 60000
    assert rig.pump.occlusion_threshold_mmhg == 300 and rig.pump.config.on_host_loss == "keep"
    assert abort_code(sdo[0x2101], 60001) == pp.ABORT_VALUE_TOO_HIGH
    # configuration refused while infusing; SDO command word acts at once
    node.nmt.state = "OPERATIONAL"
    sdo[0x2101].raw = 1000
    sdo[0x2100].raw = pp.Command.START
    assert rig.pump.running and sdo[0x2110].raw & pp.Status.INFUSING
    assert abort_code(sdo[0x2000], 20000) == pp.ABORT_DEVICE_STATE
    # reset node: stops, restores the configuration, boots again
    node.nmt.send_command(0x81)
    deadline = time.monotonic() + 2
    while rig.face.stats["boots"] < 2 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not rig.pump.running and rig.face.state == pp.NMT_PRE_OPERATIONAL
    assert sdo[0x2006].raw == 500 and sdo[0x2001].raw == 50 and sdo[0x2003].raw == 10 and sdo[0x2007].raw == 0
    assert sdo[0x2113].raw == 20000 - round(rig.pump.infused_ml * 1000)   # the syringe is not refilled


def test_nmt_stopped_answers_no_sdo_and_keeps_its_heartbeat(virtual_pump):
    rig, node = virtual_pump
    states = []
    node.nmt.add_heartbeat_callback(states.append)
    node.nmt.state = "STOPPED"
    time.sleep(0.02)
    with pytest.raises(SdoCommunicationError):
        node.sdo[0x2000].raw
    rig.tick()
    time.sleep(0.02)
    assert states == [pp.NMT_STOPPED]
    node.nmt.state = "PRE-OPERATIONAL"
    time.sleep(0.02)
    assert node.sdo[0x2000].raw == 10000


def test_producer_heartbeat_follows_0x1017_in_bus_time_without_a_thread(virtual_pump):
    rig, node = virtual_pump
    states = []
    node.nmt.add_heartbeat_callback(states.append)
    threads = threading.active_count()
    node.sdo[0x1017].raw = 2000                       # every 2 s of bus time
    assert threading.active_count() == threads        # canopen's wall-clock heartbeat not started
    rig.tick(6)
    time.sleep(0.05)
    assert states == [pp.NMT_PRE_OPERATIONAL] * 3
    node.sdo[0x1017].raw = 0                          # off
    rig.tick(2)
    time.sleep(0.05)
    assert len(states) == 3


def test_controller_never_imports_emulators():
    code = ("import sys, controller.pump_can_client; "
            "print([m for m in sys.modules if m == 'emulators' or m.startswith('emulators.')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_faces_own_reads_of_its_dictionary_equal_what_sdo_serves(make_rig):
    """_od_raw (TPDO parameters, heartbeat period: read every SYNC) takes a short cut
    past canopen's get_data: for every object, default, SDO-written or live, it must
    give what get_data gives, decoded."""
    rig = make_rig()
    face = rig.face

    def compare():
        checked = 0
        for index in face.od:
            obj = face.od[index]
            variables = ([(0, obj)] if isinstance(obj, canopen.objectdictionary.ODVariable)
                         else [(var.subindex, var) for var in obj.values()])
            for subindex, var in variables:
                try:
                    expected = var.decode_raw(face.node.get_data(index, subindex))
                except canopen.SdoAbortedError:
                    continue
                assert face._od_raw(index, subindex) == expected, (hex(index), subindex)
                checked += 1
        return checked
    assert rig.call(compare) > 50
    # SDO-written values (a TPDO's event timer, the producer heartbeat) take the store's
    rig.call(lambda: face.node.set_data(pp.PRODUCER_HEARTBEAT_MS.index, 0, (500).to_bytes(2, "little")))
    assert rig.call(lambda: face._od_raw(pp.PRODUCER_HEARTBEAT_MS.index, 0)) == 500
    assert rig.call(compare) > 50


def test_a_configured_concentration_and_syringe_must_agree_with_the_pump(make_rig, make_client):
    from controller.pump_can_client import PumpNotResponding
    make_rig(PumpConfig(concentration_mg_ml=20.0, syringe_ml=50))
    with pytest.raises(PumpNotResponding, match="concentration of 20 mg/ml, not the 10 mg/ml configured"):
        make_client(concentration_mg_ml=10.0).connect()
    with pytest.raises(PumpNotResponding, match="syringe of 50 ml, not the 20 ml configured"):
        make_client(concentration_mg_ml=20.0, syringe_ml=20).connect()
    info = make_client(concentration_mg_ml=20.0, syringe_ml=50).connect()
    assert (info.concentration_mg_ml, info.syringe_ml) == (20.0, 50)


def test_the_client_reads_what_the_pump_delivers_and_its_limit_at_connect(make_rig, make_client):
    rig = make_rig()
    client = make_client()
    client.connect()
    loop = ControlLoop(client, rate_mg_min=12.0)      # 72 ml/h
    rig.tick(3)
    loop.stop()
    info = make_client().connect()                    # a second controller, as after a restart
    assert info.infusing and info.rate_actual_ml_h == 72.0
    assert info.rate_max_mg_min == pytest.approx(1200.0 * 10.0 / 60)
