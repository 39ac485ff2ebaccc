"""The Asena client's control cycle, made cheap without changing what the pump
sees (protocol/spec/asena.md, "Keep-alive rule"):
- REMOTE_CTRL^ENABLED goes out first in a cycle when 1 s of bus time (or a
  quarter of the pump's watchdog, COMMS_RESPONSE_MAX, if shorter) has passed
  since the last one answered, and the pump never loses remote control for it;
- the frames of a cycle come in the order the spec gives.
Run against the emulated pump's face on a real pseudo-terminal, serviced by a
thread (the rig's role); the frames the face read are taken from the port's
receive capture.
"""
from __future__ import annotations

import select
import threading
import time

import pytest

from controller.loop import _AsenaPump
from controller.pump_serial_client import AsenaPumpClient, CycleResult, PumpTimeout
from emulators.pump_model import Alarm, PumpConfig, SyringePump
from emulators.pump_serial import AsenaPumpFace
from emulators.pty_port import PtyPort
from protocol import asena as a
from protocol.asena import ErrorCode


class PumpThread:
    """The face on a pty, serviced in a thread; simulation time moves on request."""

    def __init__(self, tmp_path, watchdog_s: float):
        self.capture = tmp_path / "pump-rx.bin"
        self.pump = SyringePump(PumpConfig())
        self.face = AsenaPumpFace(PtyPort(tmp_path / "pump", capture_rx_path=self.capture), self.pump,
                                  watchdog_timeout_s=watchdog_s)
        self.path = str(tmp_path / "pump")
        self.t_s = 0.0
        self._lock = threading.Lock()
        self._stop = False
        self.paused = False
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while not self._stop:
            if self.paused:
                time.sleep(0.005)
                continue
            select.select(self.face.fds(), [], [], 0.01)
            with self._lock:
                self.face.service(self.t_s)

    def advance_to(self, t_s: float):
        with self._lock:
            while self.t_s < t_s:
                self.face.publish(self.t_s)
                self.pump.tick(self.t_s, 1.0)
                self.t_s += 1.0
            self.face.publish(self.t_s)

    def commands(self) -> list[str]:
        """Every command the face has read, in order."""
        time.sleep(0.02)
        return [f.command for f in a.AsenaDecoder().feed(self.capture.read_bytes())]

    def stop(self):
        self._stop = True
        self._thread.join(2)
        self.face.close()


@pytest.fixture
def make_pump(tmp_path):
    pumps = []

    def make(watchdog_s: float):
        where = tmp_path / f"p{len(pumps)}"
        where.mkdir()
        pumps.append(PumpThread(where, watchdog_s))
        return pumps[-1]
    yield make
    for pump in pumps:
        pump.stop()


def run_cycles(pump: PumpThread, client: AsenaPumpClient, times) -> list[bool]:
    kept = []
    for t_s in times:
        pump.advance_to(t_s)
        result = client.cycle(20.0, t_s=t_s)
        assert result.ok, result
        kept.append(result.kept_alive)
    return kept


@pytest.mark.parametrize("watchdog_s, spacing_s, period_s, every",
                         [(10.0, 0.5, 1.0, 2), (4.0, 1.0, 1.0, 1), (2.0, 0.25, 0.5, 2), (20.0, 0.25, 1.0, 4)])
def test_the_keep_alive_goes_every_second_or_quarter_watchdog_of_bus_time(make_pump, watchdog_s, spacing_s,
                                                                           period_s, every):
    pump = make_pump(watchdog_s)
    client = AsenaPumpClient(pump.path)
    info = client.connect()
    assert info.response_max_ms == watchdog_s * 1000 and client.keepalive_period_s == period_s
    before = len(pump.commands())
    times = [spacing_s * (i + 1) for i in range(40)]
    kept = run_cycles(pump, client, times)
    # due at the first cycle after connect (its bus time is unknown), then each period
    assert kept == [i % every == 0 for i in range(40)]
    sent = pump.commands()[before:]
    assert sent.count("REMOTE_CTRL") == sum(kept)
    assert sent.count("INF") == 40 and sent.count("INF_RATE") == 40        # status every cycle
    assert sent[-1] == "INF_RATE"                                           # the terminal command last
    assert pump.face.remote and Alarm.COMMS_LOST not in pump.pump.alarms   # the watchdog never fired
    client.close()


def test_five_second_cycles_on_the_rigs_watchdog_carry_it_every_time(make_pump):
    pump = make_pump(10.0)
    client = AsenaPumpClient(pump.path)
    client.connect()
    assert run_cycles(pump, client, [5.0 * k for k in range(1, 13)]) == [True] * 12   # ASCII lines
    assert pump.face.remote and not pump.pump.alarms
    client.close()


def test_it_is_sent_when_bus_time_is_unknown_went_back_or_remote_control_was_lost(make_pump):
    pump = make_pump(10.0)
    client = AsenaPumpClient(pump.path)
    client.connect()
    assert run_cycles(pump, client, [10.0, 10.5]) == [True, False]
    assert client.cycle(20.0).kept_alive                              # no bus time: always
    assert run_cycles(pump, client, [12.0, 12.5]) == [True, False]
    assert run_cycles(pump, client, [3.0]) == [True]                  # a device clock restarted

    client.transact(a.RemoteCtrl(False))                              # the pump leaves remote control
    lost = client.cycle(20.0, t_s=3.5)                                # not due: refused
    assert not lost.ok and not lost.kept_alive and lost.error.code == ErrorCode.NOT_REMOTE
    retaken = client.cycle(20.0, t_s=5.0)                             # due again at once
    assert retaken.ok and retaken.kept_alive and pump.face.remote
    client.close()


def test_the_loop_gives_the_driver_the_cycles_bus_time():
    class Timed:
        def __init__(self):
            self.calls = []

        def cycle(self, rate_mg_min, t_s=None):
            self.calls.append(("cycle", rate_mg_min, t_s))
            return CycleResult(rate_mg_min, "INF_RATE", rate_mg_min * 6, rate_mg_min, False, None)

        def keep_alive(self, t_s=None):
            self.calls.append(("keep_alive", t_s))
            return a.RemoteCtrlReply(True)

    client = Timed()
    pump = _AsenaPump(client, 0.2)
    assert pump.cycle(42.0, 20.0, 0.0)["ok"] and pump.keep_alive(44.5, 0.0)["ok"]
    assert client.calls == [("cycle", 20.0, 42.0), ("keep_alive", 44.5)]


def test_a_pyserial_url_port_runs_the_same_cycle(make_pump, tmp_path):
    pump = make_pump(10.0)
    log = tmp_path / "spy.txt"
    client = AsenaPumpClient(f"spy://{pump.path}?file={log}")   # pyserial's API, not the fd
    client.connect()
    assert run_cycles(pump, client, [1.0, 1.5]) == [True, False]
    assert "INF_RATE" in log.read_text()                          # the spy saw every byte
    client.close()


def test_a_cycle_on_a_line_that_answers_nothing_still_feeds_the_watchdog(make_pump):
    """On a lossy or slow line the answers come too late, but the pump must still get the
    keep-alive when it is due: it goes first, and its bytes reach the pump after the delay."""
    pump = make_pump(10.0)
    client = AsenaPumpClient(pump.path, reply_timeout_s=0.2, retries=0)
    client.connect()
    run_cycles(pump, client, [0.0])                  # keep-alive sent at 0 s
    pump.paused = True
    time.sleep(0.05)                                 # the line "stops": nothing is answered
    before = pump.commands().count("REMOTE_CTRL")
    with pytest.raises(PumpTimeout, match="REMOTE_CTRL"):
        client.cycle(20.0, t_s=3.0)                  # 3 s after the last: a keep-alive is due
    pump.paused = False                              # the delayed bytes are read now
    assert pump.commands().count("REMOTE_CTRL") == before + 1
    client.close(release=False)


@pytest.mark.parametrize("begun_early", [False, True])
def test_a_cycle_puts_its_frames_in_the_specs_order(make_pump, begun_early):
    """The same frames in the same order whether or not begin_cycle() sent the first one."""
    pump = make_pump(10.0)
    client = AsenaPumpClient(pump.path)
    client.connect()
    before = len(pump.commands())
    kept = []
    for t_s in (1.0, 1.5, 2.0):
        pump.advance_to(t_s)
        if begun_early:
            assert client.begin_cycle(t_s)
            assert not client.begin_cycle(t_s)      # one command on the wire at a time
        result = client.cycle(20.0, t_s=t_s)
        assert result.ok
        kept.append(result.kept_alive)
    assert kept == [True, False, True]
    assert pump.commands()[before:] == ["REMOTE_CTRL", "INF", "INF_START", "INF_RATE", "INF", "INF_RATE",
                                        "REMOTE_CTRL", "INF", "INF_RATE"]
    assert client.last_status.running and client.stale_replies == 0
    client.close()


def test_a_command_between_begin_cycle_and_cycle_makes_the_early_reply_stale(make_pump):
    pump = make_pump(10.0)
    client = AsenaPumpClient(pump.path)
    client.connect()
    before = len(pump.commands())
    assert client.begin_cycle(1.0)                   # the keep-alive (due after connect)
    assert client.status().serial                    # another command first
    result = client.cycle(20.0, t_s=1.0)             # sends its own keep-alive
    assert result.ok and result.kept_alive
    assert pump.commands()[before:] == ["REMOTE_CTRL", "INF", "REMOTE_CTRL", "INF", "INF_START", "INF_RATE"]
    assert client.stale_replies == 1
    client.close()
