"""Wall mode: the controller in front of a device with nothing but its own monotonic
clock (no clock channel, no BIS frames at all), as in front of a real Asena pump.

A `hil pump` daemon (Asena face, realtime at speed 1, its 4 s watchdog) stands for
the pump; the BIS port is a pseudo-terminal nobody writes to. The controller's
keep-alive is its own 1 s timer: the pump never leaves remote control.
"""
from __future__ import annotations

import json
import threading

from controller.algorithms import make_algorithm
from controller.bis_client import BisClient
from controller.loop import ControlLog, ControlLoop
from controller.pump_serial_client import AsenaPumpClient
from controller.supervisor import Supervisor, SupervisorSettings
from emulators.pty_port import PtyPort
from protocol.clock import WallClock
from tests.live_daemons import start_daemon

RUN_S = 20.0


def test_keep_alives_come_every_second_of_the_controllers_own_clock_with_no_bis(tmp_path):
    daemon = start_daemon(tmp_path / "pump", "pump", "--face", "serial", "--clock", "realtime",
                          "--speed", "1", "--record", str(tmp_path / "record"))
    silent_monitor = PtyPort(tmp_path / "bis")
    clock = WallClock()
    log_path = tmp_path / "controller.jsonl"
    log = ControlLog(log_path)
    try:
        bis = BisClient(str(tmp_path / "bis"), clock=clock)
        pump = AsenaPumpClient(daemon.endpoints["pump_serial"], clock=clock)
        loop = ControlLoop(bis, pump, make_algorithm("amcnfc"), Supervisor(SupervisorSettings()), log,
                           clock=clock)
        assert clock.mode == "wall" and loop.clock is clock
        timer = threading.Timer(RUN_S, loop.stop, args=("test over",))
        timer.start()
        try:
            reason = loop.run()
        finally:
            timer.cancel()
    finally:
        log.close()
        silent_monitor.close()
        assert daemon.stop() == 0
    assert reason == "test over"
    records = [json.loads(line) for line in log_path.read_text().splitlines()]
    assert not [r for r in records if r["kind"] == "sample"]            # no BIS at all
    keep_alives = [r for r in records if r["kind"] == "keep_alive"]
    assert all(r["ok"] for r in keep_alives)
    assert len(keep_alives) >= RUN_S - 2
    # 1 s apart on the controller's own clock, and on the wall clock (speed 1) as well
    for field in ("t_s", "wall_s"):
        times = [r[field] for r in keep_alives]
        gaps = [b - a for a, b in zip(times, times[1:])]
        assert all(abs(gap - 1.0) <= 0.1 for gap in gaps), (field, gaps)
    events = [json.loads(line) for line in (tmp_path / "record" / "events.jsonl").read_text().splitlines()]
    assert [e for e in events if e["kind"] == "asena_remote_enabled"]
    assert not [e for e in events if e["kind"] == "asena_remote_lost"]
    assert not [e for e in events if e.get("alarm") == "COMMS_LOST"]
    # the hold/fallback policy ran without a sample: decisions on the timer, every second
    decisions = [r for r in records if r["kind"] == "decision"]
    assert decisions and all(r.get("on_timer") for r in decisions)
