"""A bedside of real lines (issue 14): the rig's devices on one end of two null-modem
cables, the controller on the other, with nothing shared but the cables (no endpoints
file anywhere, each process on its own clock), realtime at speed 1.

`hil rig --pump serial --dialect gh --bis-port A1 --pump-port B1` (one patient behind
both devices, the pump answering as a real Asena GH) and `hil controller --bis A2
--pump-serial B2 --concentration 10` (PID, patient 13) for 60 s: at least 4 ml delivered
and BIS below its start by the end.
"""
from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time

from tools.nullmodem import NullModem

RUN_S = 60.0
RIG_READY_S = 30.0


def _wait_for_line(process: subprocess.Popen, words: str, limit_s: float) -> str:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line and process.poll() is not None:
            break
        if words in line:
            return line
    raise AssertionError(f"no {words!r} from the rig within {limit_s:g} s")


def _stop(process: subprocess.Popen, grace_s: float = 10.0) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(grace_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def test_the_controller_drives_the_rig_through_two_null_modem_cables_with_no_endpoints_file(tmp_path):
    ends = {name: tmp_path / name for name in ("a1", "a2", "b1", "b2")}
    record = tmp_path / "record"
    ctl_log = tmp_path / "controller.jsonl"
    with NullModem(ends["a1"], ends["a2"]), NullModem(ends["b1"], ends["b2"]):
        rig = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "rig", "--pump", "serial", "--dialect", "gh",
             "--bis-port", str(ends["a1"]), "--pump-port", str(ends["b1"]), "--clock", "realtime",
             "--speed", "1", "--patient", "13", "--duration", str(int(RUN_S + 30)), "--record", str(record),
             "--run-dir", str(tmp_path / "run")],
            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=tmp_path)
        controller = None
        try:
            ready = _wait_for_line(rig, "endpoints:", RIG_READY_S)
            assert '"bis_device"' in ready and '"pump_serial_device"' in ready
            controller = subprocess.Popen(
                [sys.executable, "-m", "tools.cli", "controller", "--bis", str(ends["a2"]),
                 "--pump-serial", str(ends["b2"]), "--concentration", "10", "--syringe", "50",
                 "--algorithm", "pid", "--log", str(ctl_log)],
                stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=tmp_path)
            time.sleep(RUN_S)
            assert controller.poll() is None, controller.stderr.read()
            assert _stop(controller) == 0, controller.stderr.read()
        finally:
            if controller is not None:
                _stop(controller)
            _stop(rig)
    assert not list(tmp_path.rglob("endpoints*.json"))                     # no endpoints file anywhere
    records = [json.loads(line) for line in ctl_log.read_text().splitlines()]
    start = next(r for r in records if r["kind"] == "controller_start")
    assert start["clock"] == "wall"                                        # its own clock
    connected = next(r for r in records if r["kind"] == "pump_connected")
    assert connected["info"]["concentration_source"] == "configured"       # a real GH cannot tell it
    assert [r for r in records if r["kind"] == "sample" and r["fed"]]       # BIS came over the cable
    assert [r for r in records if r["kind"] == "command" and r.get("ok")]
    with open(record / "trend.csv", newline="") as f:
        trend = list(csv.DictReader(f))
    infused_ml = max(float(r["infused_ml"]) for r in trend)
    assert infused_ml >= 4.0, infused_ml
    bis = [float(r["bis_true"]) for r in trend]
    assert bis[-1] < bis[0] - 0.1, (bis[0], bis[-1])            # falling (the effect site lags a minute)
