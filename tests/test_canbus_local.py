"""The hub embedded in another loop (the rig's), its in-process node (LocalCanBus), and the
determinism that buys: can.log stamped with simulation time, the same run to run."""
from __future__ import annotations

import queue
import selectors
import socket
import threading
import time

import can
import pytest
from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message

from emulators.canbus import CanHub
from emulators.canbus_local import LocalCanBus
from protocol import pump_profile as pp


def serve(hub: CanHub, sel: selectors.BaseSelector, passes: int = 3, wait_s: float = 0.02) -> None:
    """Passes of an embedding loop, as the rig makes them."""
    for _ in range(passes):
        hub.flush()
        ready = sel.select(wait_s)
        hub.service(ready)
        hub.flush()


def read_lines(sock: socket.socket) -> list[str]:
    """Every `< ... >` line readable now, without waiting."""
    data = b""
    while True:
        try:
            chunk = sock.recv(65536, socket.MSG_DONTWAIT)
        except BlockingIOError:
            break
        if not chunk:
            break
        data += chunk
    return ["<" + part.split(b"<", 1)[1].decode() + ">" for part in data.split(b">") if b"<" in part]


@pytest.fixture
def embedded(tmp_path):
    """An embedded hub (no hold, clock = sim[0]) with a local bus and one raw TCP client in raw mode."""
    sim = [5.0]
    hub = CanHub(log_path=tmp_path / "can.log", clock=lambda: sim[0], handshake_hold_s=0).open()
    sel = selectors.DefaultSelector()
    hub.register(sel)
    bus = LocalCanBus(hub)
    raw = socket.create_connection(("127.0.0.1", hub.port))
    serve(hub, sel)
    assert read_lines(raw) == ["< hi >"]
    for command in (b"< open can0 >", b"< rawmode >"):
        raw.sendall(command)
        serve(hub, sel)
        assert read_lines(raw) == ["< ok >"]
    yield hub, sel, bus, raw, sim
    raw.close()
    bus.shutdown()
    hub.stop()
    sel.close()


def test_the_local_bus_sends_through_the_hub_and_a_pass_goes_out_in_one_send(embedded, tmp_path):
    hub, sel, bus, raw, sim = embedded
    assert hub.running and not any(t.name.startswith("canbus") for t in threading.enumerate())
    sim[0] = 7.0
    bus.send(can.Message(arbitration_id=0x100, data=b"\x01\x02\x03\x04\x05\x06", is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x1ABCDEF0, data=b"\xff", is_extended_id=True))
    assert read_lines(raw) == []            # queued, not sent frame by frame
    hub.flush()
    time.sleep(0.05)
    got = [convert_ascii_message_to_can_message(line) for line in read_lines(raw)]
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.timestamp) for m in got] == [
        (0x100, b"\x01\x02\x03\x04\x05\x06", False, 7.0), (0x80, b"", False, 7.0),
        (0x1ABCDEF0, b"\xff", True, 7.0)]
    assert bus.recv(timeout=0) is None      # never its own frames back
    hub.stop()
    assert (tmp_path / "can.log").read_text().splitlines() == [
        "(7.000000) can0 100#010203040506", "(7.000000) can0 080#", "(7.000000) can0 1ABCDEF0#FF"]


def test_frames_held_by_the_local_bus_go_out_at_release_in_order_and_the_log_can_wait(embedded, tmp_path):
    hub, sel, bus, raw, sim = embedded
    sim[0] = 3.0
    bus.hold_frames()                       # as the rig holds a tick's frames (TickBatch)
    bus.send_frame(0x80, b"")
    bus.send(can.Message(arbitration_id=0x190, data=b"\x01\x02", is_extended_id=False))
    bus.send_frame(0x710, b"\x05")
    hub.flush()
    time.sleep(0.05)
    assert read_lines(raw) == []            # held
    bus.release_frames()
    hub.flush(log=False)
    time.sleep(0.05)
    got = [convert_ascii_message_to_can_message(line) for line in read_lines(raw)]
    assert [(m.arbitration_id, bytes(m.data), m.timestamp) for m in got] == [
        (0x80, b"", 3.0), (0x190, b"\x01\x02", 3.0), (0x710, b"\x05", 3.0)]
    assert (tmp_path / "can.log").read_text() == ""     # written with the next flush that logs
    hub.flush()
    assert (tmp_path / "can.log").read_text().splitlines() == [
        "(3.000000) can0 080#", "(3.000000) can0 190#0102", "(3.000000) can0 710#05"]
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send_frame(0x80, b"")


def test_what_tcp_clients_send_reaches_the_local_bus_stamped_by_the_hub_clock(embedded, tmp_path):
    hub, sel, bus, raw, sim = embedded
    sim[0] = 12.0
    raw.sendall(b"< send 610 8 40 10 21 0 0 0 0 0 >< sendrtr 123 3 >< send 12345678 1 AB >")
    serve(hub, sel)
    first, second, third = (bus.recv(timeout=0) for _ in range(3))
    assert bus.recv(timeout=0) is None
    assert (first.arbitration_id, bytes(first.data), first.timestamp, first.is_rx) == (
        0x610, bytes([0x40, 0x10, 0x21, 0, 0, 0, 0, 0]), 12.0, True)
    assert second.is_remote_frame and (second.arbitration_id, second.dlc) == (0x123, 3)
    assert third.is_extended_id and (third.arbitration_id, bytes(third.data)) == (0x12345678, b"\xab")
    assert read_lines(raw) == []            # nor the sender its own
    hub.stop()
    assert (tmp_path / "can.log").read_text().splitlines()[0] == "(12.000000) can0 610#4010210000000000"


def test_filters_injected_frames_and_a_shut_down_bus(embedded):
    hub, sel, bus, raw, sim = embedded
    other = LocalCanBus(hub, can_filters=[{"can_id": 0x700, "can_mask": 0x780}])
    hub.inject_frame(0x710, b"\x05")
    hub.inject_frame(0x190, b"\x00")
    assert bus.recv(0) is None and read_lines(raw) == []     # embedded: they go out at the next flush
    serve(hub, sel, passes=1)
    assert [(m.arbitration_id, bytes(m.data)) for m in (bus.recv(0), bus.recv(0))] == [
        (0x710, b"\x05"), (0x190, b"\x00")]
    assert [m.arbitration_id for m in iter(lambda: other.recv(0), None)] == [0x710]
    assert read_lines(raw) == ["< frame 710 5.000000 05 >", "< frame 190 5.000000 00 >"]
    bus.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
    assert other.recv(0).arbitration_id == 0x701      # local ports hear each other too
    hub.flush()
    time.sleep(0.05)
    assert read_lines(raw) == ["< frame 701 5.000000 05 >"]
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x800, data=b"", is_extended_id=False))   # not 11-bit
    other.shutdown()
    with pytest.raises(can.CanOperationError):
        other.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))
    raw.sendall(b"< send 111 0 >")
    serve(hub, sel)
    assert other.recv(0) is None and bus.recv(0).arbitration_id == 0x111
    assert (hub.stats.frames_in, hub.stats.frames_out) == (4, 9)   # 2 injected, 0x701, 0x111; 3 to each


class Loop(threading.Thread):
    """An embedding loop in a thread: everything touching the hub or the local bus runs here."""

    def __init__(self, hub: CanHub, idle_wait_s: float):
        super().__init__(daemon=True)
        self.hub, self.idle_wait_s = hub, idle_wait_s
        self.sel = selectors.DefaultSelector()
        hub.open()
        hub.register(self.sel)
        self.bus = LocalCanBus(hub)
        self.calls: queue.Queue = queue.Queue()
        self.received: queue.Queue = queue.Queue()
        self.stopping = False

    def run(self):
        while not self.stopping:
            self.hub.flush()
            hold_s = self.hub.timeout()
            ready = self.sel.select(self.idle_wait_s if hold_s is None else min(hold_s, self.idle_wait_s))
            self.hub.service(ready)
            for msg in iter(lambda: self.bus.recv(0), None):
                self.received.put(msg)
            while not self.calls.empty():
                self.calls.get()()
            self.hub.flush()
        self.bus.shutdown()
        self.hub.stop()


def test_stock_python_can_clients_on_an_embedded_hub_held_frames_wake_the_loop(tmp_path):
    # the loop otherwise sleeps 1 s: the rawmode hold (0.1 s) must bound its wait (timeout())
    loop = Loop(CanHub(log_path=tmp_path / "can.log"), idle_wait_s=1.0)
    loop.start()
    try:
        client = can.Bus(**loop.hub.can_config)
        try:
            start = time.monotonic()
            loop.calls.put(lambda: loop.bus.send(can.Message(arbitration_id=0x80, data=b"",
                                                              is_extended_id=False)))
            client.send(can.Message(arbitration_id=0x601, data=b"\x40\x00\x10\x00", is_extended_id=False))
            msg = client.recv(1.5)
            assert msg is not None and msg.arbitration_id == 0x80
            assert time.monotonic() - start < 0.7
            got = loop.received.get(timeout=2)
            assert (got.arbitration_id, bytes(got.data)) == (0x601, b"\x40\x00\x10\x00")
        finally:
            client.shutdown()
    finally:
        loop.stopping = True
        loop.join(5)
    assert not loop.is_alive()


def test_the_local_bus_on_a_threaded_hub_waits_for_frames():
    with CanHub() as hub:
        bus = LocalCanBus(hub)
        client = can.Bus(**hub.can_config)
        try:
            time.sleep(0.15)                # the rawmode hold
            threading.Timer(0.2, lambda: client.send(
                can.Message(arbitration_id=0x222, data=b"\x01", is_extended_id=False))).start()
            start = time.monotonic()
            msg = bus.recv(timeout=2.0)
            assert msg is not None and msg.arbitration_id == 0x222 and time.monotonic() - start >= 0.15
            bus.send(can.Message(arbitration_id=0x333, data=b"\x02", is_extended_id=False))
            echo = client.recv(2.0)
            assert echo is not None and echo.arbitration_id == 0x333
            assert bus.recv(timeout=0.2) is None
        finally:
            client.shutdown()
            bus.shutdown()


def test_the_rig_embeds_the_hub_in_its_own_loop(tmp_path):
    from emulators.patient import table_patient
    from emulators.rig import Rig, RigConfig
    rig = Rig(RigConfig(patient=table_patient(13), duration_s=5, pump_face="can", bis_monitor=False,
                        run_dir=tmp_path, record_dir=tmp_path / "rec", control=False))
    try:
        endpoints = rig.open()
        assert isinstance(rig.bus, LocalCanBus)
        assert not any(t.name.startswith("canbus") for t in threading.enumerate())
        assert endpoints["can"]["interface"] == "socketcand" and endpoints["can"]["port"] == rig.hub.port
    finally:
        rig.close()
    assert (tmp_path / "rec" / "can.log").read_text() == f"(0.000000) can0 {0x700 + rig.config.pump_node_id:03X}#00\n"


def test_a_rig_ended_by_an_exception_leaves_every_tick_in_the_trend_and_the_can_log(tmp_path):
    """The rig writes a tick's trend row and log lines after the next tick's frames went out:
    what was held must still reach the record when the run ends early."""
    from emulators.patient import table_patient
    from emulators.rig import Rig, RigConfig
    rig = Rig(RigConfig(patient=table_patient(13), duration_s=50, pump_face="can", bis_monitor=False,
                        run_dir=tmp_path, record_dir=tmp_path / "rec", control=False, wait_for_control=False))
    step = rig.patient.step

    def step_failing_at_tick_7(rate_mg_min):
        if rig.tick == 7:
            raise RuntimeError("the model failed")
        return step(rate_mg_min)
    rig.patient.step = step_failing_at_tick_7
    try:
        rig.open()
        with pytest.raises(RuntimeError):
            rig.run()
    finally:
        rig.close()
    rows = (tmp_path / "rec" / "trend.csv").read_text().splitlines()[1:]
    assert [int(row.split(",")[0]) for row in rows] == list(range(8))     # tick 7 was taken before the step
    syncs = [m.timestamp for m in can.LogReader(str(tmp_path / "rec" / "can.log"))
             if m.arbitration_id == pp.SYNC_COB_ID]
    assert syncs == [float(k) for k in range(8)]


def test_two_lockstep_sessions_of_one_scenario_give_the_same_can_log(tmp_path):
    from tests.test_session import short_scenario
    from tools.session import run_session
    seconds = 90
    scenario = short_scenario("can", seconds=seconds)
    logs = []
    for name in ("a", "b"):
        result = run_session(scenario, tmp_path / name, plots=False)
        assert result.ok, result.problems
        logs.append((tmp_path / name / "can.log").read_bytes())
    assert logs[0] == logs[1]
    frames = list(can.LogReader(str(tmp_path / "a" / "can.log")))
    syncs = [m.timestamp for m in frames if m.arbitration_id == pp.SYNC_COB_ID]
    assert syncs == [float(k) for k in range(seconds)]      # stamped with simulation time
    rpdo_stamps = {m.timestamp for m in frames if m.arbitration_id == pp.RPDO1_COB_BASE + pp.DEFAULT_NODE_ID}
    assert rpdo_stamps == set(syncs)                         # an RPDO answered every SYNC, in its cycle
