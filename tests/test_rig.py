"""The rig as a separate process, driven as outside programs would drive it:
pyserial on the BIS and Asena ports, stock python-can + canopen on the bus.

Frames are decoded here with struct and the protocol's codecs, never with
the emulators' code.
"""
from __future__ import annotations

import csv
import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import canopen
import pytest
import serial

from protocol.clock import ClockLost, join_clock
from protocol import asena
from protocol import bis_binary as bb
from protocol import pump_profile as pp
from protocol.links import open_can

NODE = pp.DEFAULT_NODE_ID


def start_rig(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, dict]:
    endpoints = tmp_path / "endpoints.json"
    process = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "rig", "--endpoints", str(endpoints),
         "--run-dir", str(tmp_path / "run"), "--record", str(tmp_path / "record"), *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 20
    while not endpoints.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"the rig did not start: {process.stdout.read()}")
        time.sleep(0.02)
    return process, json.loads(endpoints.read_text())


def stop(process: subprocess.Popen) -> str:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    out, _ = process.communicate(timeout=20)
    return out


def read_trend(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def realtime_rig(tmp_path):
    process, endpoints = start_rig(tmp_path, "--clock", "realtime", "--speed", "20", "--pump", "both",
                                   "--duration", "100000")
    yield endpoints, tmp_path / "record"
    assert stop(process) is not None
    assert process.returncode == 0


def test_bis_port_gives_valid_frames_once_per_simulated_second(realtime_rig):
    endpoints, _ = realtime_rig
    port = serial.Serial(endpoints["bis"], 57600, timeout=0.2)
    port.write(bb.encode(bb.packet(bb.HostRequest.send_processed_vars(False), frame_seq=1, msg_seq=1)))
    decoder = bb.BisBinaryDecoder()
    vars_seen = []
    deadline = time.monotonic() + 5
    while len(vars_seen) < 6 and time.monotonic() < deadline:
        for item in decoder.feed(port.read(4096)):
            if isinstance(item, bb.DataPacket) and isinstance(item.message, bb.ProcessedVars):
                vars_seen.append(item)
    port.close()
    assert len(vars_seen) >= 6 and decoder.stats.rejected == 0
    seqs = [p.msg_seq for p in vars_seen]
    assert all(b - a == 1 for a, b in zip(seqs, seqs[1:]))   # the monitor's second count
    assert all(p.message.channels[2].bis == pytest.approx(93.1, abs=0.05) for p in vars_seen)


def test_stock_canopen_master_drives_the_pump_and_the_patient_responds(realtime_rig):
    endpoints, record = realtime_rig
    assert endpoints["pump_eds"] == str(pp.EDS_PATH) and Path(endpoints["pump_eds"]).is_absolute()
    network = canopen.Network()
    network.bus = open_can(endpoints["can"])
    network.connect()
    heartbeats, emcys = [], []
    network.subscribe(pp.HEARTBEAT_COB_BASE + NODE, lambda cob, data, ts: heartbeats.append(bytes(data)))
    network.subscribe(0x80 + NODE, lambda cob, data, ts: emcys.append(bytes(data)))
    try:
        node = network.add_node(NODE, endpoints["pump_eds"])   # the EDS alone
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        concentration = node.sdo[pp.CONCENTRATION.index].phys
        node.nmt.state = "OPERATIONAL"
        rpdo = node.rpdo[1]
        rpdo[pp.COMMAND_WORD.index].raw = pp.Command.START
        rpdo[pp.RATE_SETPOINT.index].raw = pp.rate_ml_h_to_wire(300.0)   # 50 mg/min at 10 mg/ml
        network.subscribe(pp.SYNC_COB_ID, lambda *args: rpdo.transmit())
        deadline = time.monotonic() + 10
        while node.sdo[pp.INFUSED_VOLUME.index].raw < pp.volume_ml_to_wire(2.0):
            assert time.monotonic() < deadline, "no drug delivered"
            time.sleep(0.1)
        assert node.tpdo[1][pp.STATUS_WORD.index].raw & pp.Status.INFUSING
        assert node.tpdo[1][pp.ACTUAL_RATE.index].raw == pp.rate_ml_h_to_wire(300.0)
        assert bytes([pp.NMT_OPERATIONAL]) in heartbeats
        # An out-of-range setpoint is refused (never clamped) with an EMCY.
        rpdo[pp.RATE_SETPOINT.index].raw = pp.rate_ml_h_to_wire(1500.0)
        deadline = time.monotonic() + 5
        while not emcys and time.monotonic() < deadline:
            time.sleep(0.05)
        network.unsubscribe(pp.SYNC_COB_ID)
        assert emcys and struct.unpack_from("<H", emcys[0])[0] == pp.EMCY_CODES[pp.Alarm.SETPOINT_REFUSED]
        time.sleep(0.3)
        assert node.tpdo[1][pp.ACTUAL_RATE.index].raw == pp.rate_ml_h_to_wire(300.0)   # not clamped
        # The drug reaches the patient: BIS falls (the trend is flushed every tick).
        deadline = time.monotonic() + 20
        while min(float(r["bis_true"]) for r in read_trend(record / "trend.csv")) > 85:
            assert time.monotonic() < deadline, "BIS did not fall"
            time.sleep(0.2)
    finally:
        network.disconnect()
    assert concentration == pytest.approx(10.0)
    assert float(read_trend(record / "trend.csv")[0]["bis_true"]) == pytest.approx(93.1)


def asena_exchange(port: serial.Serial, *fields: str) -> asena.AsenaFrame:
    port.write(asena.encode_frame(fields))
    decoder = asena.AsenaDecoder()
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline:
        frames = decoder.feed(port.read(256))
        if frames:
            return frames[0]
    raise AssertionError(f"no reply to {fields}")


def test_asena_client_takes_remote_control_sets_and_reads_rate_and_volume(realtime_rig):
    endpoints, _ = realtime_rig
    # short reads: at speed 20 the pump's 4 s watchdog is 0.2 s of wall clock
    port = serial.Serial(endpoints["pump_serial"], 38400, timeout=0.005)
    serial_no = asena_exchange(port, "INST_SERIALNO").fields[1]
    refused = asena_exchange(port, "INF_RATE", "120.00", "ml/h")
    assert refused.command == "ERROR" and "NOT_REMOTE" in refused.fields
    reply = asena_exchange(port, "REMOTE_CTRL", "ENABLED", asena.remote_key(serial_no))
    assert reply.fields[:2] == ("REMOTE_CTRL", "ENABLED")
    assert asena_exchange(port, "INF_START").command == "INF_START"
    assert asena_exchange(port, "INF_RATE", "120", "ml/h").fields == ("INF_RATE", "120.00", "ml/h")
    assert asena_exchange(port, "INF_RATE").fields[1] == "120.00"
    deadline = time.monotonic() + 5
    volume = 0.0
    while volume <= 0.1 and time.monotonic() < deadline:
        asena_exchange(port, "REMOTE_CTRL", "ENABLED", asena.remote_key(serial_no))   # keep-alive
        volume = float(asena_exchange(port, "INF_VI").fields[1])
        time.sleep(0.02)
    port.close()
    assert volume > 0.1


def lockstep_session(tmp_path: Path, ticks: int) -> Path:
    """A lockstep rig with a minimal controller made of the project's drivers."""
    from controller.algorithms import make_algorithm
    from controller.bis_client import BisClient
    from controller.pump_can_client import CanopenPumpClient

    process, endpoints = start_rig(tmp_path, "--clock", "lockstep", "--pump", "can", "--duration", str(ticks),
                                   "--noise", "--seed", "3")
    clock = join_clock(endpoints["clock"], "test-controller")
    bis = BisClient(endpoints["bis"], endpoints["bis_mode"], clock=clock)
    bis.connect()
    pump = CanopenPumpClient(endpoints["can"], endpoints["pump_node_id"], endpoints["pump_eds"], clock=clock)
    pump.connect()
    algorithm = make_algorithm("pid")
    rate = 0.0
    syncs = 0
    try:
        while True:
            try:
                if pump.wait_sync(3.0) is None:     # 3 s of the rig's time
                    break
            except ClockLost:                       # the rig ended after its last tick
                break
            syncs += 1
            for sample in bis.read_samples(0):
                if sample.bis is not None:
                    rate = algorithm.update(sample.bis, sample.t_s)
            pump.command_rate(rate)
    finally:
        pump.close()
        bis.close()
        clock.close()
    out, _ = process.communicate(timeout=20)
    assert process.returncode == 0, out
    assert f"ended after {ticks} ticks" in out and syncs == ticks
    return tmp_path / "record"


def test_lockstep_same_seed_same_record(tmp_path):
    a = lockstep_session(tmp_path / "a", 240)
    b = lockstep_session(tmp_path / "b", 240)
    trend_a, trend_b = (a / "trend.csv").read_text(), (b / "trend.csv").read_text()
    assert len(trend_a.splitlines()) == 241
    assert trend_a == trend_b
    rows = read_trend(a / "trend.csv")
    assert float(rows[-1]["bis_true"]) < 80 and float(rows[-1]["rate_mg_min"]) > 0
    assert (a / "bis-serial.bin").read_bytes() == (b / "bis-serial.bin").read_bytes()
    frames = list(can.LogReader(str(a / "can.log")))
    assert any(m.arbitration_id == pp.SYNC_COB_ID for m in frames)


def test_sigterm_ends_the_rig_cleanly_with_a_complete_record(tmp_path):
    process, _ = start_rig(tmp_path, "--clock", "realtime", "--speed", "50", "--duration", "100000")
    time.sleep(1.0)
    stop(process)
    assert process.returncode == 0
    record = tmp_path / "record"
    text = (record / "trend.csv").read_text()
    assert text.endswith("\n") and len(text.splitlines()) > 5
    events = [json.loads(line) for line in (record / "events.jsonl").read_text().splitlines()]
    assert events[-1]["kind"] == "rig_end" and any(e["kind"] == "signal" for e in events)
    assert len(text.splitlines()) == 1 + events[-1]["ticks"]     # a row for every tick run
    assert not (tmp_path / "endpoints.json").exists()


def test_bad_options_are_refused_before_anything_starts(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tools.cli", "rig", "--scenario", "no-such-scenario"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "no-such-scenario" in out.stderr
    out = subprocess.run([sys.executable, "-m", "tools.cli", "rig", "--can", "{not json"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--can" in out.stderr
    out = subprocess.run([sys.executable, "-m", "tools.cli", "rig", "--window-limit", "2"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--window-limit is gone" in out.stderr and "--hang-guard" in out.stderr
