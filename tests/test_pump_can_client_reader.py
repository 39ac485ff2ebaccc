"""The CANopen pump client reads the bus in its caller's thread (no Notifier thread).

What must hold: every frame is handed on, in bus order, whether it arrives
during SDO work (connect, reinitialise, a direct SDO call) or in the cyclic
phase; a closed connection ends `wait_sync` at once instead of spinning; and
each SYNC still gets exactly one heartbeat and one RPDO from the client, the
two in one TCP segment on a socketcand bus.
"""
from __future__ import annotations

import socket
import struct
import threading
import time

import can

from controller.pump_can_client import DEAD_BUS_WAIT_S, CanopenPumpClient
from protocol import pump_profile as pp
# the rig harness, the minimal loop and the hub fixtures of the client's main tests
from tests.test_pump_can import (NODE, ControlLoop, drain, hub, make_client, make_rig,  # noqa: F401
                                 open_bus)

EMCY_ID = pp.EMCY_COB_BASE + NODE
HEARTBEAT_ID = pp.HEARTBEAT_COB_BASE + pp.CONTROLLER_NODE_ID
RPDO_ID = pp.RPDO1_COB_BASE + NODE
MARK_BASE = 0x1000            # numbered EMCY codes of our own, far from the pump's


def numbered_emcy(i: int) -> can.Message:
    return can.Message(arbitration_id=EMCY_ID, is_extended_id=False,
                       data=struct.pack("<HB5s", MARK_BASE + i, 0, b""))


def marks(client) -> list:
    return [e for e in client.emergencies() if e.code >= MARK_BASE]


# ---------------------------------------------------------------- order across SDO and cyclic

def test_frames_during_and_after_sdo_work_are_all_seen_in_order(make_rig, make_client, open_bus):
    rig = make_rig()
    client = make_client()
    injector = open_bus()
    sent = []
    sending = threading.Lock()
    stop = threading.Event()

    def send_next():
        with sending:
            injector.send(numbered_emcy(len(sent)))
            sent.append(len(sent))

    def inject():                         # numbered frames all along: SDO, switch, cycles
        while not stop.is_set() and len(sent) < 3000:
            send_next()
            time.sleep(0.0005)
    thread = threading.Thread(target=inject, daemon=True)
    thread.start()
    try:
        client.connect()                              # SDO while they come
        burst = len(sent)
        for _ in range(50):                           # a burst between SDO work and the first SYNC
            send_next()
        loop = ControlLoop(client, rate_mg_min=5.0)
        rig.tick(3)
        loop.stop()
        assert client.node.sdo[pp.STATUS_WORD.index].raw & pp.Status.INFUSING   # a direct SDO call
        client.reinitialise()
        loop = ControlLoop(client, rate_mg_min=5.0)
        rig.tick(3)
        loop.stop()
    finally:
        stop.set()
        thread.join(5)
    got = []
    deadline = time.monotonic() + 5
    while len(got) < len(sent) and time.monotonic() < deadline:
        got += marks(client)
        time.sleep(0.01)
    assert burst > 0 and len(sent) > burst + 50
    assert [e.code - MARK_BASE for e in got] == sent          # none lost, none reordered
    syncs = [e.sync for e in got]
    assert syncs == sorted(syncs) and syncs[-1] >= 5          # stamped by the SYNCs read before them
    assert rig.windows_timed_out == 0


# ---------------------------------------------------------------- a closed connection

class FakeSocketcand:
    """Just enough of a socketcand server: the handshake, frames on demand, a close."""

    def __init__(self):
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.conn = None
        self.ready = threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while self.conn is None:
            conn, _ = self.listener.accept()
            conn.settimeout(5)
            try:
                conn.sendall(b"< hi >")
                if conn.recv(256) != b"< open can0 >":      # open_can's probe closes at once
                    raise OSError("not a client")
                conn.sendall(b"< ok >")
                if conn.recv(256) != b"< rawmode >":
                    raise OSError("no rawmode")
                conn.sendall(b"< ok >")
            except OSError:
                conn.close()
                continue
            self.conn = conn
            self.ready.set()

    @property
    def can_config(self) -> dict:
        return {"interface": "socketcand", "host": "127.0.0.1", "port": self.port, "channel": "can0"}

    def send(self, *msgs: can.Message) -> None:
        self.conn.sendall(b"".join(f"< frame {m.arbitration_id:03X} 1.000000 {bytes(m.data).hex().upper()} >"
                                   .encode() for m in msgs))

    def close(self) -> None:
        self.conn.close()
        self.listener.close()


def test_wait_sync_returns_none_promptly_once_the_peer_closed():
    server = FakeSocketcand()
    client = CanopenPumpClient(server.can_config, NODE, str(pp.EDS_PATH), bootup_wait_s=0.1)
    try:
        assert server.ready.wait(5)
        sync = can.Message(arbitration_id=pp.SYNC_COB_ID, is_extended_id=False, data=b"")
        server.send(sync)
        assert client.wait_sync(2.0) == 0
        # the last frames, then EOF: the frames are all handed on, then None at once
        server.send(sync, numbered_emcy(0), numbered_emcy(1))
        server.close()
        start = time.monotonic()
        assert client.wait_sync(2.0) == 1
        assert client.wait_sync(2.0) is None
        assert time.monotonic() - start < 0.5                # not the 2 s timeout
        assert client.bus_closed
        assert [e.code - MARK_BASE for e in marks(client)] == [0, 1]
        # later calls neither block for their timeout nor spin a core
        wall0, cpu0 = time.monotonic(), time.process_time()
        for _ in range(5):
            assert client.wait_sync(2.0) is None
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
        assert wall < 5 * DEAD_BUS_WAIT_S + 0.3
        assert cpu < 0.3 * wall + 0.02
    finally:
        client.close()


# ---------------------------------------------------------------- heartbeat and RPDO per SYNC

def per_sync(msgs) -> list[list[int]]:
    """The ids of the frames after each SYNC, up to the next one (from the first SYNC on)."""
    cycles = []
    for m in msgs:
        if m.arbitration_id == pp.SYNC_COB_ID:
            cycles.append([])
        elif cycles:
            cycles[-1].append(m.arbitration_id)
    return cycles


def test_one_heartbeat_and_one_rpdo_per_sync(make_rig, make_client, open_bus):
    sniffer = open_bus()
    rig = make_rig()
    client = make_client()
    client.connect()
    drain(sniffer)
    tx0 = dict(client.stats)
    loop = ControlLoop(client, rate_mg_min=5.0)
    rig.tick(10)
    loop.stop()
    cycles = per_sync(drain(sniffer))
    assert len(cycles) == 10
    for ids in cycles:
        ours = [i for i in ids if i in (HEARTBEAT_ID, RPDO_ID)]
        assert ours == [HEARTBEAT_ID, RPDO_ID]            # one each, the heartbeat first
    assert client.stats["heartbeats_tx"] - tx0["heartbeats_tx"] == 10
    assert client.stats["rpdo_tx"] - tx0["rpdo_tx"] == 10
    assert rig.windows_timed_out == 0


def test_a_cycle_without_command_still_sends_its_heartbeat(make_rig, make_client, open_bus):
    sniffer = open_bus()
    rig = make_rig(window_s=0.05)
    client = make_client()
    client.connect()
    drain(sniffer)
    rig.tick()
    first = client.wait_sync(1.0)                     # no command in this cycle
    rig.tick()
    second = client.wait_sync(1.0)                    # the first cycle's heartbeat goes here
    client.command_rate(5.0)
    ids = [m.arbitration_id for m in drain(sniffer) if m.arbitration_id in (HEARTBEAT_ID, RPDO_ID)]
    assert second == first + 1
    assert ids == [HEARTBEAT_ID, HEARTBEAT_ID, RPDO_ID]
    assert client.last_heartbeat_sent_sync == second


class RecordingProxy:
    """A TCP proxy in front of the hub that keeps each chunk the client side sent."""

    def __init__(self, hub_port: int):
        self.hub_port = hub_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.chunks: list[bytes] = []
        self._socks = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                down, _ = self.listener.accept()
            except OSError:
                return
            up = socket.create_connection(("127.0.0.1", self.hub_port))
            for s in (down, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._socks += [down, up]
            threading.Thread(target=self._pipe, args=(down, up, True), daemon=True).start()
            threading.Thread(target=self._pipe, args=(up, down, False), daemon=True).start()

    def _pipe(self, src, dst, record):
        try:
            while data := src.recv(65536):
                if record:
                    self.chunks.append(data)
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self):
        self.listener.close()
        for s in self._socks:
            s.close()


def test_heartbeat_and_rpdo_leave_in_one_tcp_segment(hub, make_rig):
    proxy = RecordingProxy(hub.can_config["port"])
    rig = make_rig()
    config = dict(hub.can_config, port=proxy.port, tcp_tune=True)
    client = CanopenPumpClient(config, NODE, str(pp.EDS_PATH), bootup_wait_s=0.2)
    try:
        client.connect()
        loop = ControlLoop(client, rate_mg_min=5.0)
        rig.tick(10)
        loop.stop()
    finally:
        client.close()
        proxy.close()
    rpdo, heartbeat = f"< send {RPDO_ID:03X} ".encode(), f"< send {HEARTBEAT_ID:03X} ".encode()
    with_rpdo = [c for c in proxy.chunks if rpdo in c]
    assert len(with_rpdo) >= 10
    for chunk in with_rpdo:                           # each read that has the RPDO has the heartbeat
        assert heartbeat in chunk and chunk.index(heartbeat) < chunk.index(rpdo)


# ---------------------------------------------------------------- the socketcand text, both ways

def test_socketcand_frames_are_read_as_python_can_reads_them():
    from controller.pump_can_client import _SocketcandReader
    ours, theirs = socket.socketpair()
    try:
        reader = _SocketcandReader(ours, quickack=False)
        theirs.sendall(b"< frame 080 1.500000  >< frame 190 2.25 0A0B >junk< frame 12345678 3.0 FF >"
                       b"< error 20000004 4.0  >< ok >< frame 7")
        assert reader.read(1.0) == [(0x080, bytearray(), 1.5), (0x190, bytearray(b"\x0a\x0b"), 2.25),
                                    (0x12345678, bytearray(b"\xff"), 3.0)]   # no error frame, no "< ok >"
        assert reader.read(0.0) == []                      # nothing more: no wait
        theirs.sendall(b"10 5.0 05 >")                     # the rest of the cut frame
        assert reader.read(1.0) == [(0x710, bytearray(b"\x05"), 5.0)]
        theirs.close()
        assert reader.read(1.0) is None                    # EOF
    finally:
        ours.close()


def test_frames_are_sent_in_python_can_s_text():
    from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message

    from controller.pump_can_client import socketcand_send_text
    for can_id, data in ((0x210, bytes([1, 0, 0xB8, 0x0B, 0, 0])), (0x705, b"\x05"), (0x080, b""),
                         (0x1ABCDEF0, b"\xff\x00")):
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF)  # canopen's
        assert socketcand_send_text(can_id, data) == convert_can_message_to_ascii_message(msg)
