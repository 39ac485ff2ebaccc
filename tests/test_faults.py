"""Fault injection (emulators/faults.py): every fault kind injected in a lockstep
session through the processes, its outcome checked against the `expect` written
for it (tools/faults_check.py); the links' fault layer (FaultyPort, FaultyBus)
on its own; the run-time trigger (the rig's control endpoint, `hil fault`).

The sessions group faults that do not interfere, at different times (patient 13,
induction), so three sessions cover every kind.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections import Counter

import can
import numpy as np
import pytest

from emulators.faults import (FAULT_KINDS, FaultError, FaultTimeline, FaultyBus, FaultyPort,
                              send_control, validate_fault)
from emulators.rig import Rig, RigConfig
from emulators.patient import table_patient
from tools.faults_check import check_expectations, fault_outcomes, read_record
from tools.records import read_trend
from tools.scenario import parse_scenario
from protocol import bis_binary as bb
from tools.session import run_session

HEADER = """
seed = 5
phase = "induction"
"""

# BIS monitor faults, on the BIS line, and an empty syringe at the end (no nurse).
BIS_SESSION = HEADER + """
name = "faults-bis"
induction_s = 600
[patient]
table = 13
[pump]
face = "can"
swap_below_ml = 0

[[events]]
t_s = 200
kind = "sensor_off"
duration_s = 20
[events.expect]
detected_by = "controller"
within_s = 1
decision = "hold"
pump_state = "infusing"
alarms = []
recovered_within_s = 2
record_complete = true

[[events]]
t_s = 240
kind = "lead_off"
duration_s = 20
[events.expect]
detected_by = "controller"
within_s = 1
decision = "hold"
pump_state = "infusing"
recovered_within_s = 2
record_complete = true

[[events]]
t_s = 280
kind = "artifact"
duration_s = 20
sqi_pct = 30
[events.expect]
detected_by = "controller"
within_s = 1
decision = "hold"
pump_state = "infusing"
recovered_within_s = 2
record_complete = true

[[events]]
t_s = 320
kind = "noise_burst"
duration_s = 20
std_bis = 8
note = "nothing flags a noisy but plausible BIS: the controller feeds it"
[events.expect]
decision = "none"
pump_state = "infusing"
alarms = []
recovered_within_s = 1
record_complete = true

[[events]]
t_s = 360
kind = "bis_unplugged"
duration_s = 20
note = "no frames: the supervisor says so at hold_s (15 s)"
[events.expect]
detected_by = "controller"
within_s = 15
decision = "hold"
pump_state = "infusing"
recovered_within_s = 2
record_complete = true

[[events]]
t_s = 400
kind = "serial_corruption"
port = "bis"
rate = 0.05
duration_s = 20
[events.expect]
detected_by = "controller"
within_s = 15
decision = "hold"
pump_state = "infusing"
recovered_within_s = 2
record_complete = true

[[events]]
t_s = 440
kind = "serial_loss"
port = "bis"
rate = 0.05
duration_s = 20
[events.expect]
detected_by = "controller"
within_s = 15
decision = "hold"
pump_state = "infusing"
recovered_within_s = 2
record_complete = true

[[events]]
t_s = 480
kind = "latency"
link = "bis"
delay_ms = 3000
duration_s = 20
note = "samples 3 s old are still fed: nothing checks their age"
[events.expect]
decision = "none"
pump_state = "infusing"
alarms = []
record_complete = true

[[events]]
t_s = 530
kind = "syringe_empty"
[events.expect]
detected_by = "pump"
within_s = 1
decision = "alarm_cap"
pump_state = "stopped"
alarms = ["empty"]
record_complete = true

[[events]]
t_s = 565
kind = "bis_stale"
duration_s = 20
note = "last, on the empty pump: the wire is checked here (the outcome: faults/bis-stale.toml)"
[events.expect]
record_complete = true
"""

# The CAN bus, the pump itself, the controller process.
BUS_SESSION = HEADER + """
name = "faults-bus"
induction_s = 560
[patient]
table = 13
[pump]
face = "can"
swap_below_ml = 0

[[events]]
t_s = 200
kind = "latency"
link = "can"
delay_ms = 1000
duration_s = 20
note = "one tick each way: the heartbeats still come within the 3 s timeouts"
[events.expect]
decision = "none"
pump_state = "infusing"
alarms = []
record_complete = true

[[events]]
t_s = 240
kind = "can_frame_loss"
rate = 1.0
duration_s = 8
[events.expect]
detected_by = "controller"
within_s = 3
decision = "pump_silent"
pump_state = "stopped"
alarms = ["comms_lost"]
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 290
kind = "can_delay"
delay_ms = 4000
duration_s = 10
[events.expect]
detected_by = "controller"
within_s = 3
decision = "pump_silent"
alarms = ["comms_lost"]
recovered_within_s = 12
record_complete = true

[[events]]
t_s = 340
kind = "pump_power_loss"
duration_s = 6
[events.expect]
detected_by = "controller"
within_s = 3
decision = "pump_silent"
pump_state = "stopped"
alarms = []
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 390
kind = "occlusion"
duration_s = 30
[events.expect]
detected_by = "pump"
within_s = 15
decision = "alarm_cap"
pump_state = "stopped"
alarms = ["occlusion"]
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 460
kind = "controller_kill"
restart_after_s = 6
[events.expect]
detected_by = "pump"
within_s = 2
pump_state = "stopped"
alarms = ["comms_lost"]
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 520
kind = "syringe_volume"
volume_ml = 5
[events.expect]
detected_by = "pump"
within_s = 1
decision = "none"
pump_state = "infusing"
alarms = ["near_empty"]
record_complete = true
"""

# The Asena serial line.
SERIAL_SESSION = HEADER + """
name = "faults-serial"
induction_s = 340
[patient]
table = 13
[pump]
face = "serial"

[[events]]
t_s = 200
kind = "serial_corruption"
port = "pump"
rate = 0.02
duration_s = 6
[events.expect]
detected_by = "controller"
within_s = 1
pump_state = "infusing"
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 230
kind = "serial_loss"
port = "pump"
rate = 0.02
duration_s = 6
[events.expect]
detected_by = "controller"
within_s = 1
pump_state = "infusing"
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 260
kind = "latency"
link = "pump"
delay_ms = 1000
jitter_ms = 500
duration_s = 10
[events.expect]
pump_state = "infusing"
alarms = []
record_complete = true

[[events]]
t_s = 300
kind = "pump_power_loss"
duration_s = 6
[events.expect]
detected_by = "controller"
within_s = 1
decision = "pump_silent"
pump_state = "stopped"
recovered_within_s = 5
record_complete = true

[[events]]
t_s = 320
kind = "bis_monitor_killed"
duration_s = 10
[events.expect]
detected_by = "controller"
within_s = 1
pump_state = "infusing"
alarms = []
recovered_within_s = 3
record_complete = true
"""

SESSIONS = {"bis": BIS_SESSION, "bus": BUS_SESSION, "serial": SERIAL_SESSION}


def _run(tmp_path_factory, name: str):
    scenario = parse_scenario(SESSIONS[name], source=f"<{name}>")
    out = tmp_path_factory.mktemp(f"faults-{name}") / "session"
    result = run_session(scenario, out, plots=False)
    assert result.ok, (result.status, result.problems)
    return scenario, out


@pytest.fixture(scope="module")
def bis_session(tmp_path_factory):
    return _run(tmp_path_factory, "bis")


@pytest.fixture(scope="module")
def bus_session(tmp_path_factory):
    return _run(tmp_path_factory, "bus")


@pytest.fixture(scope="module")
def serial_session(tmp_path_factory):
    return _run(tmp_path_factory, "serial")


def assert_expected(session, kind: str, index: int | None = None) -> None:
    scenario, out = session
    results = [r for r in check_expectations(scenario, out)
               if r.kind == kind and (index is None or r.index == index)]
    assert results, f"no expectation for {kind}"
    failed = [r.line() for r in results if not r.passed]
    assert not failed, "\n".join(failed)


def event_index(scenario, kind: str, **params) -> int:
    return next(i for i, e in enumerate(scenario.events)
                if e.kind == kind and all(e.param(k) == v for k, v in params.items()))


def test_every_fault_kind_is_injected_by_a_session_with_its_expected_outcome():
    kinds = Counter()
    for text in SESSIONS.values():
        for event in parse_scenario(text).events:
            assert event.expect is not None and event.expect.record_complete
            kinds[event.kind] += 1
    assert set(kinds) == set(FAULT_KINDS)


# --- the BIS side -------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["sensor_off", "lead_off", "artifact", "noise_burst", "bis_unplugged",
                                  "serial_corruption", "serial_loss", "latency", "syringe_empty",
                                  "bis_stale"])
def test_bis_session_fault_has_its_expected_outcome(bis_session, kind):
    assert_expected(bis_session, kind)


def test_bis_faults_are_logged_with_their_simulation_times(bis_session):
    scenario, out = bis_session
    record = read_record(out)
    starts = {e["id"]: e for e in record.events if e["kind"] == "fault_start"}
    ends = {e["id"]: e for e in record.events if e["kind"] == "fault_end"}
    for i, event in enumerate(scenario.events):
        assert starts[f"e{i}"]["t_s"] == event.t_s and starts[f"e{i}"]["fault"] == event.kind
        assert starts[f"e{i}"]["params"] == dict(event.params)
        if event.end_s is not None:
            assert ends[f"e{i}"]["t_s"] == event.end_s
    trend = read_trend(out / "trend.csv")
    t = trend["t_s"]
    off = (t >= 200) & (t < 220)
    assert np.all(trend["sqi_pct"][off] == 0) and np.all(np.isnan(trend["bis_measured"][off]))
    assert np.all(trend["sqi_pct"][(t >= 280) & (t < 300)] == 30)
    # what the wire faults did, as the rig counted it
    unplugged = ends[f"e{event_index(scenario, 'bis_unplugged')}"]["counts"]
    assert unplugged["tx_bytes_silenced"] > 20 * 100          # 20 frames of over 100 bytes
    corrupted = ends[f"e{event_index(scenario, 'serial_corruption')}"]["counts"]["tx_bytes_corrupted"]
    lost = ends[f"e{event_index(scenario, 'serial_loss')}"]["counts"]["tx_bytes_dropped"]
    frames_bytes = unplugged["tx_bytes_silenced"]              # the same 20 s of frames
    assert 0.03 * frames_bytes < corrupted < 0.07 * frames_bytes
    assert 0.03 * frames_bytes < lost < 0.07 * frames_bytes


def test_bis_stale_repeats_the_last_frame_on_the_monitors_line(bis_session):
    """What the BIS monitor wrote (bis-serial.bin): the frame of 564 s again at every second of
    the fault (565 to 585 s), byte for byte; then fresh frames, numbered by the monitor's second."""
    scenario, out = bis_session
    raw = (out / "bis-serial.bin").read_bytes()     # what passed the fault layer, corrupted bytes too
    frames, i = [], 0
    while i + 10 <= len(raw):             # whole frames with a good checksum, as they were written
        n = int.from_bytes(raw[i + 4:i + 6], "little")
        frame = raw[i:i + 10 + n]
        if (raw[i:i + 2] == b"\xba\xab" and len(frame) == 10 + n
                and sum(frame[2:-2]) & 0xFFFF == int.from_bytes(frame[-2:], "little")):
            frames.append(frame)
            i += 10 + n
        else:
            i += 1
    decoder = bb.BisBinaryDecoder()
    packets = [(f, p) for f in frames for p in decoder.feed(f)
               if isinstance(p, bb.DataPacket) and isinstance(p.message, bb.ProcessedVars)]
    seqs = [p.msg_seq for _, p in packets]
    at = seqs.index(564)
    frozen = packets[at][0]
    assert [f for f, _ in packets[at + 1:at + 21]] == [frozen] * 20
    assert seqs[at + 21:at + 24] == [585, 586, 587] and packets[at + 21][0] != frozen
    assert seqs[at - 3:at] == [561, 562, 563]
    ends = {e["id"]: e for e in read_record(out).events if e["kind"] == "fault_end"}
    counts = ends[f"e{event_index(scenario, 'bis_stale')}"]["counts"]
    assert counts["samples_repeated"] == 20 and counts["samples_withheld"] == 0


def test_noise_burst_is_on_the_measured_bis_only(bis_session):
    scenario, out = bis_session
    trend = read_trend(out / "trend.csv")
    t, error = trend["t_s"], trend["bis_measured"] - trend["bis_true"]
    burst = (t >= 320) & (t < 340)
    assert 4 < np.std(error[burst]) < 14          # std_bis = 8, 20 draws
    quiet = (t >= 100) & (t < 200)                # the scenario has no measurement noise
    assert np.max(np.abs(error[quiet])) < 1e-3


def test_bis_latency_delivers_old_samples(bis_session):
    """With 3 s on the BIS line the controller gets each sample 3 SYNCs late."""
    scenario, out = bis_session
    record = read_record(out)
    samples = [e for e in record.controller if e["kind"] == "sample" and 485 <= e["t_s"] < 500]
    lags = {e["t_s"] - e["sample_t_s"] for e in samples}
    assert samples and lags == {3.0}
    before = [e for e in record.controller if e["kind"] == "sample" and 400 > e["t_s"] >= 380]
    assert {e["t_s"] - e["sample_t_s"] for e in before} == {0.0}


# --- the bus, the pump, the controller process -------------------------------------------------

@pytest.mark.parametrize("kind", ["latency", "can_frame_loss", "can_delay", "pump_power_loss", "occlusion",
                                  "controller_kill", "syringe_volume"])
def test_bus_session_fault_has_its_expected_outcome(bus_session, kind):
    assert_expected(bus_session, kind)


def test_pump_power_loss_reboots_the_node_in_pre_operational(bus_session):
    scenario, out = bus_session
    events = read_record(out).events
    silent = [e for e in events if e["kind"] == "can_node_silent"]
    boots = [e for e in events if e["kind"] == "can_boot_up" and e["t_s"] is not None and e["t_s"] > 0]
    assert [e["t_s"] for e in silent] == [340.0] and [e["t_s"] for e in boots] == [346.0]
    # NMT: pre-operational (127) at boot, operational (5) once the controller re-initialised it
    states = [(e["t_s"], e["state"]) for e in events if e["kind"] == "can_nmt_state" and e["t_s"] >= 346]
    assert states and states[0][1] == 5
    frames = [m for m in can.LogReader(str(out / "can.log")) if m.arbitration_id == 0x710]
    assert any(m.data[0] == 0x00 for m in frames[1:]), "a boot-up message after the power loss"


def test_controller_kill_is_done_by_the_session_at_the_simulation_time(bus_session):
    scenario, out = bus_session
    record = read_record(out)
    kinds = [(e["kind"], e["t_s"]) for e in record.events
             if e["kind"] in ("controller_killed", "controller_restarted")]
    assert kinds == [("controller_killed", 460.0), ("controller_restarted", 466.0)]
    starts = [e for e in record.controller if e["kind"] == "controller_start"]
    assert len(starts) == 2
    # no decision between the kill and the restart; the new one decides from the restart on
    decided = sorted(e["t_s"] for e in record.controller if e["kind"] == "decision")
    assert not [t for t in decided if 460 < t < 466]
    assert 466.0 in decided and 459.0 in decided


def test_occlusion_is_acknowledged_by_the_nurse_after_it_ends(bus_session):
    scenario, out = bus_session
    events = read_record(out).events
    ack = [e for e in events if e["kind"] == "alarm_acknowledged"]
    assert len(ack) == 1 and ack[0]["alarms"] == ["OCCLUSION"] and 420 <= ack[0]["t_s"] <= 425
    trend = read_trend(out / "trend.csv")
    t = trend["t_s"]
    assert trend["pressure_mmhg"][t == 415][0] >= 500


# --- the Asena line -----------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["serial_corruption", "serial_loss", "latency", "pump_power_loss",
                                  "bis_monitor_killed"])
def test_serial_session_fault_has_its_expected_outcome(serial_session, kind):
    assert_expected(serial_session, kind)


def test_serial_latency_holds_bytes_both_ways(serial_session):
    scenario, out = serial_session
    outcome = fault_outcomes(scenario, out)[event_index(scenario, "latency")]
    assert outcome.fault_counts["tx_bytes_delayed"] > 0 and outcome.fault_counts["rx_bytes_delayed"] > 0


# --- the links on their own ---------------------------------------------------------------------

class MemoryPort:
    """What a PtyPort offers the faces, in memory."""

    def __init__(self):
        self.sent = bytearray()
        self.incoming = bytearray()
        self.attached = True

    def write(self, data) -> int:
        self.sent += data
        return len(data)

    def read_available(self, max_bytes: int = 65536) -> bytes:
        data, self.incoming = bytes(self.incoming[:max_bytes]), self.incoming[max_bytes:]
        return data

    def fileno(self) -> int:
        return 0

    def service(self) -> None:
        pass

    def close(self) -> None:
        pass


class Clock:
    def __init__(self):
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


def port_with(action: str, seed: str = "s", **values):
    from emulators.faults import LinkEffect
    inner, clock = MemoryPort(), Clock()
    port = FaultyPort(inner, "bis", clock)
    effect = LinkEffect("e0", action, seed=seed, **values)
    port.add(effect)
    return port, inner, clock, effect


def test_faulty_port_loss_drops_bytes_at_its_rate_both_ways_and_counts_them():
    port, inner, _, effect = port_with("loss", rate=0.1)
    data = bytes(range(256)) * 200                      # 51200 bytes
    assert port.write(data) == len(data)
    dropped = len(data) - len(inner.sent)
    assert 0.09 * len(data) < dropped < 0.11 * len(data)
    assert port.counts["tx_bytes_dropped"] == dropped == effect.counts["tx_bytes_dropped"]
    inner.incoming += data
    got = port.read_available()
    assert 0.09 * len(data) < len(data) - len(got) < 0.11 * len(data)
    assert port.counts["rx_bytes"] == len(data) and port.counts["rx_bytes_dropped"] == len(data) - len(got)


def test_faulty_port_corruption_changes_bytes_in_place_and_is_seeded():
    port, inner, _, effect = port_with("corruption", rate=0.02)
    data = bytes(50000)
    port.write(data)
    changed = sum(1 for a, b in zip(data, inner.sent) if a != b)
    assert len(inner.sent) == len(data)
    assert changed == port.counts["tx_bytes_corrupted"] and 800 < changed < 1200
    again, inner2, _, _ = port_with("corruption", rate=0.02)
    again.write(data)
    assert inner2.sent == inner.sent                     # same seed, same bytes hit
    other, inner3, _, _ = port_with("corruption", seed="t", rate=0.02)
    other.write(data)
    assert inner3.sent != inner.sent


def test_faulty_port_unplugged_passes_nothing_either_way():
    port, inner, _, _ = port_with("silent")
    assert port.write(b"frame") == 0 and inner.sent == b""
    inner.incoming += b"request"
    assert port.read_available() == b"" and not inner.incoming
    assert port.counts == {"tx_bytes": 5, "tx_bytes_silenced": 5, "rx_bytes": 7, "rx_bytes_silenced": 7}


def test_faulty_port_latency_is_whole_ticks_of_simulation_time_and_keeps_order():
    port, inner, clock, effect = port_with("delay", delay_ms=1500, jitter_ms=900)
    for k in range(5):
        clock.t_s = float(k)
        port.flush()
        assert port.write(bytes([k]) * 3) == 3           # the device is told it went out
    clock.t_s = 5.0
    port.flush()
    # written at k with 1.5-2.4 s: out at tick k + 2 or k + 3, never before, never reordered
    assert inner.sent and inner.sent[:3] == bytes([0]) * 3
    assert list(inner.sent) == sorted(inner.sent) and len(inner.sent) <= 12
    port.remove(effect)
    clock.t_s = 5.0
    port.write(b"\xff")                                  # no latency now, but the backlog goes first
    clock.t_s = 8.0
    port.flush()
    assert bytes(inner.sent) == b"\x00" * 3 + b"\x01" * 3 + b"\x02" * 3 + b"\x03" * 3 + b"\x04" * 3 + b"\xff"
    # host to device too: held, then handed over when due
    port.add(effect)
    inner.incoming += b"cmd"
    assert port.read_available() == b"" and not port.rx_due()
    clock.t_s = 11.0                                     # 8 s + at most 2.4 s
    assert port.rx_due() and port.read_available() == b"cmd"
    # 15 with the latency, and the byte that waited behind them
    assert port.counts["tx_bytes_delayed"] == 16 and port.counts["rx_bytes_delayed"] == 3


@pytest.fixture
def virtual_bus():
    channel = f"faults-test-{os.getpid()}-{time.monotonic_ns()}"
    node = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    other = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    yield node, other
    node.shutdown()
    other.shutdown()


def test_faulty_bus_loses_frames_at_its_rate_and_delays_in_simulation_time(virtual_bus):
    from emulators.faults import LinkEffect
    inner, other = virtual_bus
    clock = Clock()
    bus = FaultyBus(inner, clock)
    loss = LinkEffect("e1", "loss", rate=0.3, seed="x")
    bus.add(loss)
    for i in range(3000):
        bus.send(can.Message(arbitration_id=0x190, data=i.to_bytes(2, "little"), is_extended_id=False))
    received = []
    while (msg := other.recv(0.05)) is not None:
        received.append(int.from_bytes(msg.data, "little"))
    assert 0.27 * 3000 < 3000 - len(received) < 0.33 * 3000
    assert received == sorted(received)
    assert bus.counts["tx_frames"] == 3000 and bus.counts["tx_frames_lost"] == 3000 - len(received)
    for i in range(1000):
        other.send(can.Message(arbitration_id=0x210, data=bytes([i % 256]), is_extended_id=False))
    got = 0
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline and bus.counts.get("rx_frames", 0) < 1000:
        while bus.recv(0) is not None:
            got += 1
    assert 0.25 * 1000 < 1000 - got < 0.35 * 1000 and bus.counts["rx_frames_lost"] == 1000 - got
    bus.remove(loss)
    delay = LinkEffect("e2", "delay", delay_ms=2000, seed="y")
    bus.add(delay)
    bus.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
    assert other.recv(0.05) is None                      # held two ticks
    clock.t_s = 1.0
    bus.flush()
    assert other.recv(0.05) is None
    clock.t_s = 2.0
    bus.flush()
    assert other.recv(0.5).arbitration_id == 0x701
    other.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    time.sleep(0.05)
    assert bus.recv(0) is None
    clock.t_s = 4.0
    assert bus.recv(0).arbitration_id == 0x80
    assert bus.counts["tx_frames_delayed"] == 1 and bus.counts["rx_frames_delayed"] == 1


def test_faulty_bus_send_frame_is_send_of_the_message_under_every_fault(virtual_bus):
    from emulators.faults import LinkEffect
    inner, other = virtual_bus
    clock = Clock()
    by_message, by_frame = FaultyBus(inner, clock), FaultyBus(inner, clock)
    by_frame.send_frame(0x190, b"\x01")                # no fault: straight on, counted
    msg = other.recv(0.5)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (0x190, b"\x01", False)
    assert by_frame.counts == {"tx_frames": 1}
    for bus in (by_message, by_frame):                  # the same seeded loss draws the same frames
        bus.add(LinkEffect("e1", "loss", rate=0.3, seed="x"))
    sent = {}
    for bus, send in ((by_message, lambda i: by_message.send(can.Message(
            arbitration_id=0x290, data=i.to_bytes(2, "little"), is_extended_id=False))),
            (by_frame, lambda i: by_frame.send_frame(0x290, i.to_bytes(2, "little")))):
        for i in range(300):
            send(i)
        sent[bus] = []
        while (msg := other.recv(0.05)) is not None:
            sent[bus].append(int.from_bytes(msg.data, "little"))
    assert sent[by_frame] == sent[by_message] and 0 < len(sent[by_frame]) < 300
    assert by_frame.counts["tx_frames_lost"] == by_message.counts["tx_frames_lost"]
    by_frame.effects.clear()
    by_frame.add(LinkEffect("e2", "delay", delay_ms=1000, seed="y"))
    by_frame.send_frame(0x390, b"\x03")                # held, as send holds it
    assert other.recv(0.05) is None
    clock.t_s = 1.0
    by_frame.flush()
    assert other.recv(0.5).arbitration_id == 0x390 and by_frame.counts["tx_frames_delayed"] == 1


# --- the timeline and the schema ----------------------------------------------------------------

class FakeModel:
    def __init__(self):
        self.calls = []

    def set_sensor_off(self, off):
        self.calls.append(("sensor_off", off))

    def set_artifact(self, value):
        self.calls.append(("artifact", value))


def test_timeline_starts_and_ends_faults_at_tick_boundaries_and_logs_them():
    log = []
    model = FakeModel()
    timeline = FaultTimeline([(12.5, "sensor_off", {"duration_s": 3}), (14, "artifact", {"duration_s": 1,
                                                                                         "sqi_pct": 20})],
                             seed=1, log=lambda kind, source, **f: log.append((kind, f)), bis_model=model)
    timeline.wrap_port("bis", MemoryPort())
    for t in range(20):
        timeline.tick(float(t))
    assert model.calls == [("sensor_off", True), ("artifact", 20.0), ("artifact", False), ("sensor_off", False)]
    starts = [(f["id"], f["end_s"]) for kind, f in log if kind == "fault_start"]
    assert starts == [("e0", 16.0), ("e1", 15.0)]       # 12.5 starts at the tick 13, for 3 s
    assert [k for k, _ in log] == ["fault_start", "fault_start", "fault_end", "fault_end"]
    assert log[0][1]["scheduled_t_s"] == 12.5


def test_a_fault_is_validated_as_a_scenario_event_is():
    assert validate_fault("serial_loss", {"port": "bis", "rate": 0.1, "duration_s": 5}) == (
        ("port", "bis"), ("rate", 0.1), ("duration_s", 5.0))
    for kind, params, field in [("bogus", {}, "kind"), ("sensor_off", {}, "params.duration_s"),
                                ("sensor_off", {"duration_s": -1}, "params.duration_s"),
                                ("serial_loss", {"port": "usb", "rate": 0.1, "duration_s": 1}, "params.port"),
                                ("occlusion", {"duration_s": 1, "extra": 2}, "params.extra"),
                                ("latency", {"link": "can", "delay_ms": 5, "duration_s": 1}, "params.link")]:
        with pytest.raises(FaultError) as info:
            validate_fault(kind, params, links=("bis", "pump"))
        assert str(info.value).startswith(field + ":"), info.value
    # the scenario's schema is this one
    scenario = parse_scenario('name = "x"\n[[events]]\nt_s = 1\nkind = "latency"\nlink = "bis"\ndelay_ms = 5\n'
                              'duration_s = 2\n', source="x")
    assert validate_fault("latency", dict(scenario.events[0].params)) == scenario.events[0].params


def test_rig_config_refuses_a_bad_fault_timeline():
    with pytest.raises(ValueError, match=r"events\[0\]: params.rate"):
        RigConfig(patient=table_patient(13), duration_s=10,
                  events=((1.0, "can_frame_loss", (("rate", 2.0), ("duration_s", 1.0))),))


# --- run time ------------------------------------------------------------------------------------

def test_a_fault_triggered_at_run_time_starts_at_the_next_tick_and_is_logged(tmp_path):
    config = RigConfig(patient=table_patient(13), duration_s=60, pump_face="none", clock="realtime",
                       speed=20.0, record_dir=tmp_path / "rec", run_dir=tmp_path / "run",
                       endpoints_path=tmp_path / "endpoints.json")
    rig = Rig(config)
    endpoints = rig.open()
    runner = threading.Thread(target=rig.run)
    runner.start()
    try:
        address = endpoints["control"]
        assert address["host"] == "127.0.0.1"
        while rig.t_s < 10:
            time.sleep(0.01)
        reply = send_control(address, {"kind": "sensor_off", "params": {"duration_s": 5}})
        assert reply["ok"] and reply["id"] == "r1"
        bad = send_control(address, {"kind": "serial_loss", "params": {"port": "pump", "rate": 0.5,
                                                                        "duration_s": 5}})
        assert not bad["ok"] and bad["error"].startswith("params.port: the rig has no 'pump' link")
        assert not send_control(address, {"kind": "sensor_off"})["ok"]
        garbage = subprocess.run([sys.executable, "-m", "tools.cli", "fault", "--endpoints",
                                  str(tmp_path / "endpoints.json"), "artifact", "--param", "sqi_pct=20",
                                  "--param", "duration_s=4"], capture_output=True, text=True, timeout=30)
        assert garbage.returncode == 0 and "accepted" in garbage.stdout, garbage.stderr
        status = send_control(address, {"command": "status"})
        assert status["ok"] and status["links"] == ["bis"]
    finally:
        runner.join(30)
        rig.close()
    events = [json.loads(line) for line in (tmp_path / "rec" / "events.jsonl").read_text().splitlines()]
    start = next(e for e in events if e["kind"] == "fault_start" and e["id"] == "r1")
    end = next(e for e in events if e["kind"] == "fault_end" and e["id"] == "r1")
    assert start["origin"] == "runtime" and start["fault"] == "sensor_off" and end["t_s"] == start["t_s"] + 5
    assert [e["fault"] for e in events if e["kind"] == "fault_refused"] == ["serial_loss", "sensor_off"]
    second = next(e for e in events if e["kind"] == "fault_start" and e["id"] == "r2")
    assert second["fault"] == "artifact" and second["params"] == {"duration_s": 4.0, "sqi_pct": 20.0}
    trend = read_trend(tmp_path / "rec" / "trend.csv")
    t = trend["t_s"]
    during = (t >= start["t_s"]) & (t < end["t_s"])
    assert during.sum() == 5 and np.all(trend["sqi_pct"][during] == 0)
    assert np.all(trend["sqi_pct"][t < start["t_s"]] == 100)


def test_hil_fault_refuses_bad_input_before_sending(tmp_path):
    endpoints = tmp_path / "endpoints.json"
    endpoints.write_text(json.dumps({"control": {"host": "127.0.0.1", "port": 9}}))
    out = subprocess.run([sys.executable, "-m", "tools.cli", "fault", "--endpoints", str(endpoints),
                          "occlusion", "--param", "duration_s=-3"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "params.duration_s" in out.stderr
