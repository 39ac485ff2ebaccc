"""The control loop with small fake drivers: SYNC ticks, BIS samples, pump replies.

Each fault is driven through the fakes and the test asserts the logged
decisions and the rates the loop commanded.
"""
from __future__ import annotations

import io
import json
import math
import os
import signal
from dataclasses import dataclass, field

import pytest

from controller.bis_client import BisPortLost
from controller.bis_sample import BisSample
from controller.loop import ControlLog, ControlLoop, LoopSettings, SampleClock
from controller.pump_serial_client import CycleResult, PumpPortLost, PumpTimeout
from controller.supervisor import Supervisor, SupervisorSettings
from protocol import asena as a
from protocol import pump_profile as pp


# --- fakes -----------------------------------------------------------------------------

class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def monotonic(self):
        return self.now

    def sleep(self, s):
        self.now += s


class EchoAlgorithm:
    """rate = f(bis), recording every update."""

    name = "echo"
    target_bis = 50.0
    seed = 0
    settings = None

    def __init__(self, rule=lambda bis: bis - 40.0):
        self.rule = rule
        self.calls: list[tuple[float, float]] = []
        self.rate_mg_min = 0.0

    def update(self, bis, t_s):
        self.calls.append((bis, t_s))
        self.rate_mg_min = self.rule(bis)
        return self.rate_mg_min

    def reset(self):
        self.calls.clear()


def sample(t_s, bis=60.0, **kw):
    return BisSample(t_s=t_s, bis=bis, sqi_pct=kw.pop("sqi_pct", 95.0), **kw)


class FakeBis:
    """Samples by tick (CAN: the tick the fake pump is at) or by call (serial)."""

    def __init__(self, world=None, batches=None, clock=None):
        self.world = world
        self.batches = list(batches or [])
        self.clock = clock
        self.connected = 0
        self.reopened = 0
        self.closed = False
        self.fail_reads = 0          # raise OSError on this many reads
        self.fail_reopens = 0
        self.stop_after_s = None     # serial: stop the loop after this much fake wall time
        self.loop = None

    def connect(self):
        self.connected += 1

    def read_samples(self, timeout_s):
        if self.stop_after_s is not None and self.clock.now - 1000.0 >= self.stop_after_s:
            self.loop.stop("test over")
        if self.fail_reads:
            self.fail_reads -= 1
            raise BisPortLost("/dev/pts/7", "read failed: [Errno 5] Input/output error")
        if self.world is not None:
            return self.world.samples.pop(self.world.tick, [])
        batch = self.batches.pop(0) if self.batches else []
        if not batch and self.clock is not None:
            self.clock.sleep(timeout_s)     # nothing came within the timeout
        return batch

    def reopen(self, wait_s):
        assert wait_s == 0                 # one attempt: the loop paces its retries
        if self.fail_reopens:
            self.fail_reopens -= 1
            raise OSError(2, "No such file or directory")
        self.reopened += 1

    def close(self):
        self.closed = True


@dataclass(frozen=True)
class FakeCanStatus:
    sync: int
    alarm_flags: int = 0


@dataclass(frozen=True)
class FakeEmergency:
    sync: int
    code: int
    error_register: int = 0x81
    alarm_flags: int | None = 0


@dataclass
class World:
    ticks: int = 40
    tick: int = -1
    samples: dict = field(default_factory=dict)          # tick -> [BisSample]
    alarm_flags: dict = field(default_factory=dict)      # tick -> flags from then on
    emcy: dict = field(default_factory=dict)             # tick -> [FakeEmergency]
    heartbeat_stops_at: int | None = None
    reboot_at: int | None = None


class FakeCanPump:
    def __init__(self, world: World, clock: FakeClock, on_tick=None):
        self.world = world
        self.clock = clock
        self.on_tick = on_tick
        self.commands: list[tuple[int, float]] = []
        self.acks: list[int] = []
        self.reinits: list[int] = []
        self.rebooted = False
        self.flags = 0
        self.closed = False
        self.bus_closed = False

    def connect(self):
        return {"concentration_mg_ml": 10.0}

    def wait_sync(self, timeout_s):
        w = self.world
        if w.tick + 1 >= w.ticks:
            self.clock.sleep(timeout_s)
            return None
        w.tick += 1
        self.clock.sleep(0.01)
        self.flags = w.alarm_flags.get(w.tick, self.flags)
        if w.reboot_at == w.tick:
            self.rebooted = True
        if self.on_tick:
            self.on_tick(w.tick)
        return w.tick

    @property
    def status(self):
        return FakeCanStatus(self.world.tick, self.flags)

    def emergencies(self):
        return self.world.emcy.pop(self.world.tick, [])

    @property
    def last_pump_heartbeat_sync(self):
        stop = self.world.heartbeat_stops_at
        return self.world.tick if stop is None or self.world.tick < stop else stop - 1

    @property
    def pump_rebooted(self):
        return self.rebooted

    def reinitialise(self):
        self.reinits.append(self.world.tick)
        self.rebooted = False
        return {"concentration_mg_ml": 10.0}

    def acknowledge_alarms(self):
        self.acks.append(self.world.tick)

    def command_rate(self, rate_mg_min):
        assert math.isfinite(rate_mg_min) and 0 <= rate_mg_min <= 50
        self.commands.append((self.world.tick, rate_mg_min))
        return rate_mg_min * 6.0

    def close(self):
        self.closed = True


def run_can(world, algorithm=None, supervisor_settings=None, on_tick=None, **loop_kw):
    clock = FakeClock()
    bis = FakeBis(world=world)
    pump = FakeCanPump(world, clock, on_tick)
    out = io.StringIO()
    alg = algorithm or EchoAlgorithm()
    loop = ControlLoop(bis, pump, alg, Supervisor(supervisor_settings or SupervisorSettings()),
                       ControlLog(out), monotonic=clock.monotonic, sleep=clock.sleep,
                       max_cycles=loop_kw.pop("max_cycles", world.ticks), **loop_kw)
    reason = loop.run()
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    return reason, records, pump, bis, alg, loop


def decisions(records):
    return {r["t_s"]: r for r in records if r["kind"] == "decision"}


def events(records):
    return [(r["t_s"], r["event"]) for r in records if r["kind"] == "event"]


def every_tick(n, **kw):
    return {k: [sample(100.0 + k, **kw)] for k in range(n)}


# --- CAN: one command per SYNC ------------------------------------------------------------

def test_can_every_sync_drains_bis_feeds_the_algorithm_and_commands_once():
    world = World(ticks=10, samples={k: [sample(500.0 + k, bis=60.0 + k)] for k in range(10)})
    reason, records, pump, bis, alg, _ = run_can(world)
    assert reason == "max_cycles"
    assert pump.commands == [(k, 20.0 + k) for k in range(10)]
    assert alg.calls == [(60.0 + k, 500.0 + k) for k in range(10)]   # the sample's own time
    d = decisions(records)
    assert [d[k]["decision"] for k in range(10)] == ["feed"] * 10
    # the log: JSON objects with kind, bus time and wall time; start and end records
    assert records[0]["kind"] == "controller_start" and records[-1]["kind"] == "controller_end"
    assert all({"kind", "t_s", "wall_s"} <= set(r) for r in records)
    kinds_at_3 = [r["kind"] for r in records if r["t_s"] == 3.0]
    assert kinds_at_3 == ["sample", "algorithm", "pump_status", "decision", "command"]
    assert pump.closed and bis.closed


def test_can_a_tick_without_a_sample_still_commands_once():
    # ASCII lines every 5 s: a command every SYNC anyway, the rate kept between lines
    world = World(ticks=12, samples={k: [sample(float(k), bis=70.0)] for k in range(0, 12, 5)})
    _, records, pump, _, alg, _ = run_can(world)
    assert [t for t, _ in pump.commands] == list(range(12))
    assert all(rate == 30.0 for _, rate in pump.commands)
    assert len(alg.calls) == 3
    d = decisions(records)
    assert [d[k]["decision"] for k in range(6)] == ["feed", "keep", "keep", "keep", "keep", "feed"]


@pytest.mark.parametrize("bad, reason", [({"sensor_ok": False}, "sensor_off"),
                                         ({"sqi_pct": 30.0}, "sqi_low"),
                                         ({"bis": None}, "bis_invalid"),
                                         ({"lead_off": True}, "lead_off")])
def test_can_bad_samples_are_not_fed_then_hold_then_fallback(bad, reason):
    s = SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_rate_mg_min=7.0)
    samples = {k: [sample(float(k), bis=65.0)] for k in range(5)}
    samples.update({k: [sample(float(k), **{"bis": 65.0, **bad})] for k in range(5, 30)})
    _, records, pump, _, alg, _ = run_can(World(ticks=30, samples=samples), supervisor_settings=s)
    assert len(alg.calls) == 5                      # only the good ones reached the algorithm
    rejected = [r for r in records if r["kind"] == "sample" and not r["fed"]]
    assert len(rejected) == 25 and all(reason in r["reasons"] for r in rejected)
    rates = dict(pump.commands)
    assert all(rates[k] == 25.0 for k in range(0, 14))   # last valid at 4: kept up to 13
    assert all(rates[k] == 7.0 for k in range(14, 30))   # fallback from 4 + 10
    d = decisions(records)
    assert d[9]["decision"] == "hold" and d[14]["decision"] == "fallback"
    assert (9.0, "hold_started") in events(records) and (14.0, "fallback_started") in events(records)


def test_can_frames_stopped_hold_then_fallback_stop_then_recovery():
    s = SupervisorSettings(hold_s=3, fallback_after_s=8, fallback="stop")
    samples = {k: [sample(float(k), bis=62.0)] for k in range(6)}
    samples.update({k: [sample(float(k), bis=55.0)] for k in range(20, 25)})
    _, records, pump, _, _, _ = run_can(World(ticks=25, samples=samples), supervisor_settings=s)
    rates = dict(pump.commands)
    assert [rates[k] for k in (5, 8, 12, 13, 19, 20)] == [22.0, 22.0, 22.0, 0.0, 0.0, 15.0]
    assert [e for e in events(records)] == [(8.0, "hold_started"), (13.0, "fallback_started"),
                                           (20.0, "bis_recovered")]


def test_can_pump_alarm_stops_increases_and_occlusion_stops_the_rate():
    # BIS rises (the algorithm asks for more each tick); near-empty at 5, occlusion at 10
    samples = {k: [sample(float(k), bis=50.0 + k)] for k in range(15)}
    world = World(ticks=15, samples=samples,
                  alarm_flags={5: int(pp.Alarm.NEAR_EMPTY), 10: int(pp.Alarm.NEAR_EMPTY | pp.Alarm.OCCLUSION)})
    _, records, pump, _, _, _ = run_can(world)
    rates = dict(pump.commands)
    assert [rates[k] for k in range(5)] == [10.0, 11.0, 12.0, 13.0, 14.0]
    assert all(rates[k] == 14.0 for k in range(5, 10))     # capped at the last accepted rate
    assert all(rates[k] == 0.0 for k in range(10, 15))     # occlusion: 0
    d = decisions(records)
    assert d[5]["decision"] == "alarm_cap" and d[5]["alarms"] == ["near_empty"]
    assert (5.0, "alarm_raised:near_empty") in events(records)
    assert (10.0, "alarm_raised:occlusion") in events(records)


def test_can_emcy_is_logged_and_caps_at_once():
    samples = {k: [sample(float(k), bis=50.0 + k)] for k in range(8)}
    world = World(ticks=8, samples=samples,
                  emcy={4: [FakeEmergency(4, 0xFF01, alarm_flags=int(pp.Alarm.OCCLUSION))],
                        6: [FakeEmergency(6, 0x8210, alarm_flags=0)]})
    _, records, pump, _, _, _ = run_can(world)
    rates = dict(pump.commands)
    assert rates[3] == 13.0 and rates[4] == 0.0      # the EMCY arrives before TPDO3 shows it
    assert rates[5] == 15.0                          # flags clear (the fake's TPDO3 never showed it)
    assert rates[6] == 15.0                          # unknown EMCY: no increase that tick
    emcy = [r for r in records if r["kind"] == "emcy"]
    assert [r["code_hex"] for r in emcy] == ["0xFF01", "0x8210"]
    assert (6.0, "emcy:0x8210") in events(records)


def test_can_pump_silent_detected_within_the_stated_time():
    s = SupervisorSettings(pump_silent_after_s=3)
    samples = {k: [sample(float(k), bis=50.0 + k)] for k in range(20)}
    world = World(ticks=20, samples=samples, heartbeat_stops_at=10)   # last heartbeat at 9
    _, records, pump, _, _, _ = run_can(world, supervisor_settings=s)
    d = decisions(records)
    first = min(t for t, r in d.items() if r["decision"] == "pump_silent")
    assert first == 12.0                              # 3 s after the last heartbeat (9)
    assert (12.0, "pump_silent") in events(records)
    rates = dict(pump.commands)
    assert all(rates[k] == 19.0 for k in range(12, 20))   # no increase: rate when last heard
    assert pump.reinits == []                         # a silent CAN pump is not re-initialised blind


def test_can_pump_reboot_is_reinitialised_and_comms_lost_acknowledged():
    world = World(ticks=12, samples=every_tick(12), reboot_at=4,
                  alarm_flags={6: int(pp.Alarm.COMMS_LOST), 9: 0})
    _, records, pump, _, _, _ = run_can(world)
    assert pump.reinits == [4]
    assert any(r["kind"] == "reinitialise" and r["ok"] for r in records)
    assert pump.acks == [6]                            # once; the next allowed 5 s later, cleared by then
    assert any(r["kind"] == "acknowledge" for r in records)


def test_can_algorithm_output_out_of_bounds_is_bounded():
    outputs = iter([10.0, 80.0, -5.0, float("nan"), 20.0, float("inf")])
    world = World(ticks=6, samples=every_tick(6))
    _, records, pump, _, _, _ = run_can(world, algorithm=EchoAlgorithm(lambda bis: next(outputs)))
    assert [r for _, r in pump.commands] == [10.0, 50.0, 0.0, 0.0, 20.0, 20.0]
    d = decisions(records)
    assert [d[k]["decision"] for k in range(6)] == ["feed", "bounded", "bounded", "bounded", "feed", "bounded"]
    algo = [r["rate_mg_min"] for r in records if r["kind"] == "algorithm"]
    assert algo[3] == "nan" and algo[5] == "inf"     # the log stays strict JSON


def test_can_bis_port_lost_is_reopened_and_logged():
    world = World(ticks=10, samples=every_tick(10))
    clock = FakeClock()
    bis = FakeBis(world=world)
    pump = FakeCanPump(world, clock)
    out = io.StringIO()

    def lose(tick):
        if tick == 3:
            bis.fail_reads = 1
            bis.fail_reopens = 2
    pump.on_tick = lose
    loop = ControlLoop(bis, pump, EchoAlgorithm(), Supervisor(), ControlLog(out),
                       settings=LoopSettings(reopen_every_s=0.02), monotonic=clock.monotonic,
                       sleep=clock.sleep, max_cycles=10)
    loop.run()
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [r["kind"] for r in records if r["kind"] in ("port_lost", "reconnect")] == \
        ["port_lost", "reconnect", "reconnect"]
    ok = [r for r in records if r["kind"] == "reconnect" and r["ok"]]
    assert len(ok) == 1 and bis.reopened == 1
    assert len(pump.commands) == 10                   # the pump got its command on every SYNC anyway


def test_can_ends_when_the_endpoints_file_goes(tmp_path):
    endpoints = tmp_path / "endpoints.json"
    endpoints.write_text("{}")
    clock = FakeClock()

    def remove(tick):
        if tick == 5:
            endpoints.unlink()
    world = World(ticks=100, samples=every_tick(100))
    reason, records, pump, *_ = run_can(world, on_tick=remove, endpoints_path=endpoints, max_cycles=None,
                                        settings=LoopSettings(check_rig_every_s=0.001))
    assert reason == "rig gone: endpoints file removed"
    assert records[-1]["kind"] == "controller_end" and records[-1]["reason"] == reason
    assert len(pump.commands) < 10


def test_can_ends_when_sync_stops_for_the_limit():
    world = World(ticks=5, samples=every_tick(5))
    reason, records, pump, *_ = run_can(world, settings=LoopSettings(rig_gone_after_s=3.0), max_cycles=None)
    assert reason.startswith("rig gone: no SYNC")
    assert len(pump.commands) == 5 and records[-1]["kind"] == "controller_end"


def test_can_ends_at_once_when_the_bus_closes():
    clock = FakeClock()

    class Closing(FakeCanPump):
        def wait_sync(self, timeout_s):
            tick = super().wait_sync(timeout_s)
            if tick == 4:
                self.bus_closed = True       # the rig went after this SYNC
            return None if self.bus_closed and tick != 4 else tick
    world = World(ticks=100, samples=every_tick(100))
    pump = Closing(world, clock)
    loop = ControlLoop(FakeBis(world=world), pump, EchoAlgorithm(), Supervisor(), ControlLog(io.StringIO()),
                       monotonic=clock.monotonic, sleep=clock.sleep)
    assert loop.run() == "rig gone: CAN bus closed"
    assert len(pump.commands) == 5 and clock.now < 1001.0     # no wait for a rig-gone limit


def test_sigterm_ends_the_loop_cleanly():
    world = World(ticks=100, samples=every_tick(100))
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    clock = FakeClock()
    pump = FakeCanPump(world, clock, on_tick=lambda t: t == 7 and os.kill(os.getpid(), signal.SIGTERM))
    out = io.StringIO()
    loop = ControlLoop(FakeBis(world=world), pump, EchoAlgorithm(), Supervisor(), ControlLog(out),
                       monotonic=clock.monotonic, sleep=clock.sleep)
    try:
        loop.install_signal_handlers()
        reason = loop.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    assert reason == "signal SIGTERM"
    assert len(pump.commands) == 8 and pump.closed     # the tick in progress is completed
    last = json.loads(out.getvalue().splitlines()[-1])
    assert last["kind"] == "controller_end" and last["reason"] == "signal SIGTERM"


# --- Asena: one cycle per BIS wake-up ---------------------------------------------------------

def status_reply(alarm=False, running=True):
    return a.StatusReply("8002-51740", alarm, a.InfState.RUNNING if running else a.InfState.HOLD,
                         0.0, 0.0, 0.0, None, 1)


class FakeAsena:
    def __init__(self, clock):
        self.clock = clock
        self.cycles: list[float] = []
        self.keep_alives = 0
        self.connects = 0
        self.reopens = 0
        self.silent = False
        self.port_lost = False       # the device is gone
        self.port_closed = False     # the client dropped its port: only reopen() helps
        self.alarm_code = a.AsenaAlarm.NONE
        self.closed = False
        self.calls: list[tuple[str, float | None]] = []   # begin_cycle and cycle, with their bus times

    def connect(self):
        if self.silent:
            raise PumpTimeout("INST_SERIALNO", 0.5, 1)
        self.connects += 1
        return {"serial": "8002-51740"}

    def _check(self, name):
        if self.port_lost or self.port_closed:
            self.port_closed = True
            raise PumpPortLost("/dev/pts/9", "gone")
        if self.silent:
            self.clock.sleep(0.5)
            raise PumpTimeout(name, 0.5, 1)

    def begin_cycle(self, t_s=None):
        self.calls.append(("begin_cycle", t_s))
        return True

    def cycle(self, rate_mg_min, t_s=None):
        self.calls.append(("cycle", t_s))
        self._check("REMOTE_CTRL")
        self.cycles.append(rate_mg_min)
        alarm = self.alarm_code != a.AsenaAlarm.NONE
        command = "INF_RATE" if rate_mg_min > 0 else "INF_STOP"
        return CycleResult(rate_mg_min, command, rate_mg_min * 6.0, rate_mg_min, False,
                           status_reply(alarm), ())

    def keep_alive(self, t_s=None):
        self._check("REMOTE_CTRL")
        self.keep_alives += 1
        return a.RemoteCtrlReply(True)

    def alarm(self):
        return a.AlarmReply(self.alarm_code)

    def acknowledge_alarms(self):
        return a.AlarmReply(self.alarm_code)

    def reopen(self, wait_s=5.0):
        if self.port_lost:
            raise PumpPortLost("/dev/pts/9", "still gone")
        self.port_closed = False
        self.reopens += 1
        return {"serial": "8002-51740"}

    def close(self):
        self.closed = True


def run_serial(batches, supervisor_settings=None, max_cycles=None, stop_after_s=None, **kw):
    clock = FakeClock()
    bis = FakeBis(batches=batches, clock=clock)
    bis.stop_after_s = stop_after_s
    pump = FakeAsena(clock)
    out = io.StringIO()
    alg = kw.pop("algorithm", None) or EchoAlgorithm()
    loop = ControlLoop(bis, pump, alg, Supervisor(supervisor_settings or SupervisorSettings()),
                       ControlLog(out), monotonic=clock.monotonic, sleep=clock.sleep,
                       max_cycles=max_cycles if max_cycles is not None else len(
                           [b for b in batches if b]), **kw)
    bis.loop = loop
    reason = loop.run()
    return reason, [json.loads(line) for line in out.getvalue().splitlines()], pump, alg, loop


class ScriptedBis(FakeBis):
    """Serial-mode batches, with a hook run before each read (to inject faults)."""

    def __init__(self, batches, clock, hook):
        super().__init__(batches=batches, clock=clock)
        self.hook = hook
        self.reads = 0

    def read_samples(self, timeout_s):
        self.hook(self.reads)
        self.reads += 1
        self.clock.sleep(0.05)       # wall time passes between samples
        return super().read_samples(timeout_s)


def run_serial_hooked(batches, hook_factory, supervisor_settings=None, max_cycles=None, **kw):
    clock = FakeClock()
    pump = FakeAsena(clock)
    bis = ScriptedBis(batches, clock, hook_factory(pump, clock))
    out = io.StringIO()
    alg = EchoAlgorithm()
    loop = ControlLoop(bis, pump, alg, Supervisor(supervisor_settings or SupervisorSettings()),
                       ControlLog(out), monotonic=clock.monotonic, sleep=clock.sleep,
                       max_cycles=max_cycles, **kw)
    reason = loop.run()
    return reason, [json.loads(line) for line in out.getvalue().splitlines()], pump, alg


def test_serial_one_cycle_per_sample_and_one_for_a_late_batch():
    batches = [[sample(0.0, bis=60.0)], [sample(1.0, bis=61.0)],
               [sample(2.0, bis=62.0), sample(3.0, bis=63.0)],   # the loop was late: one cycle
               [sample(4.0, bis=64.0)]]
    reason, records, pump, alg, _ = run_serial(batches)
    assert pump.cycles == [20.0, 21.0, 23.0, 24.0]
    assert [t for _, t in alg.calls] == [0.0, 1.0, 2.0, 3.0, 4.0]     # every sample fed, in order
    assert [r["t_s"] for r in records if r["kind"] == "command"] == [0.0, 1.0, 3.0, 4.0]
    # each cycle is begun, at the bus time it then runs at, before the rate is worked out
    assert pump.calls == [(name, t) for t in (0.0, 1.0, 3.0, 4.0) for name in ("begin_cycle", "cycle")]


def test_serial_cycle_begins_at_the_bus_time_of_a_restarted_clock():
    batches = [[sample(100.0)], [sample(0.0), sample(1.0)]]     # the monitor restarted its count
    _, _, pump, _, _ = run_serial(batches)
    assert pump.calls == [("begin_cycle", 100.0), ("cycle", 100.0), ("begin_cycle", 102.0), ("cycle", 102.0)]


def test_serial_sensor_off_and_sqi_low_are_not_fed():
    batches = [[sample(float(k), bis=60.0)] for k in range(3)]
    batches += [[sample(3.0, bis=90.0, sensor_ok=False)], [sample(4.0, bis=90.0, sqi_pct=10.0)],
                [sample(5.0, bis=90.0, artifact=True)]]
    _, records, pump, alg, _ = run_serial(batches)
    assert len(alg.calls) == 3
    assert pump.cycles == [20.0] * 6                   # kept, not 50 from the bad readings
    reasons = [r["reasons"] for r in records if r["kind"] == "sample" and not r["fed"]]
    assert reasons == [["sensor_off"], ["sqi_low"], ["artifact"]]


def test_serial_occlusion_alarm_caps_at_zero_from_the_next_cycle():
    def hook(pump, clock):
        def at(read):
            if read == 3:
                pump.alarm_code = a.AsenaAlarm.OCCLUSION
        return at
    batches = [[sample(float(k), bis=60.0 + k)] for k in range(7)]
    _, records, pump, _ = run_serial_hooked(batches, hook, max_cycles=7)
    # cycle 3 reads the alarm in its INF status; the rate is 0 from cycle 4 on
    assert pump.cycles == [20.0, 21.0, 22.0, 23.0, 0.0, 0.0, 0.0]
    d = decisions(records)
    assert d[4.0]["decision"] == "alarm_cap" and d[4.0]["alarms"] == ["occlusion"]


def test_serial_pump_silent_detected_and_reconnected():
    s = SupervisorSettings(pump_silent_after_s=3)

    def hook(pump, clock):
        def at(read):
            pump.silent = 5 <= read < 12
        return at
    batches = [[sample(float(k), bis=60.0 + k)] for k in range(16)]
    _, records, pump, _ = run_serial_hooked(batches, hook, supervisor_settings=s, max_cycles=16,
                                            settings=LoopSettings(reopen_every_s=0.1))
    d = decisions(records)
    # answered up to the cycle at 4; cycles 5, 6, 7 unanswered; at 8 the last attempt (7) is 3 s
    # after the last reply (4): silent
    assert min(t for t, r in d.items() if r["decision"] == "pump_silent") == 8.0
    failed = [r["t_s"] for r in records if r["kind"] == "command" and not r["ok"]]
    assert failed == [5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0]
    reinit = [r for r in records if r["kind"] == "reinitialise"]
    assert reinit[0]["t_s"] == 8.0 and not reinit[0]["ok"]        # asked at once; the pump is still silent
    assert all(r["reason"] == "pump silent" for r in reinit)
    # no increase while silent: 24 mg/min was the rate of the last answered cycle (4)
    assert all(d[float(t)]["rate_mg_min"] == 24.0 for t in range(8, 12))
    assert (13.0, "pump_heard_again") in events(records)          # cycle 12 was answered
    assert d[13.0]["decision"] == "feed" and pump.cycles[-1] == 35.0


def test_serial_port_lost_is_reopened():
    def hook(pump, clock):
        def at(read):
            if read == 2:
                pump.port_lost = True
            if read == 4:
                pump.port_lost = False
        return at
    batches = [[sample(float(k), bis=60.0)] for k in range(7)]
    _, records, pump, _ = run_serial_hooked(batches, hook, max_cycles=7,
                                            settings=LoopSettings(reopen_every_s=0.01))
    assert [r["t_s"] for r in records if r["kind"] == "port_lost"] == [2.0]
    assert pump.reopens == 1
    ok = [r for r in records if r["kind"] == "reinitialise" and r["ok"]]
    assert [r["t_s"] for r in ok] == [4.0]
    assert len(pump.cycles) == 5                       # 0, 1, then 4, 5, 6


def test_serial_frames_stopped_keep_alive_hold_and_fallback_in_estimated_time():
    s = SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_rate_mg_min=6.0)
    batches = [[sample(float(k), bis=70.0)] for k in range(3)] + [[]] * 15
    reason, records, pump, _, _ = run_serial(batches, supervisor_settings=s, max_cycles=1000,
                                             stop_after_s=14.5,
                                             settings=LoopSettings(keepalive_every_s=1.0))
    assert reason == "test over"
    # three cycles at 30 mg/min, then one cycle at the fallback rate; keep-alives in between
    assert pump.cycles == [30.0, 30.0, 30.0, 6.0]
    estimated = [r for r in records if r["kind"] == "decision" and r.get("estimated")]
    assert estimated[0]["t_s"] == pytest.approx(3.0)     # 1 s after the last sample
    first_hold = min(r["t_s"] for r in estimated if r["rate_mg_min"] == 30.0 and "hold" in r["conditions"])
    first_fallback = min(r["t_s"] for r in estimated if "fallback" in r["conditions"])
    assert first_hold == pytest.approx(7.0) and first_fallback == pytest.approx(12.0)
    assert pump.keep_alives >= 8


def test_serial_clock_restart_continues():
    batches = [[sample(100.0 + k)] for k in range(3)] + [[sample(0.0)], [sample(1.0)]]
    _, records, pump, alg, _ = run_serial(batches)
    assert [t for _, t in alg.calls] == [100.0, 101.0, 102.0, 103.0, 104.0]
    assert [r["kind"] for r in records].count("bis_clock_reset") == 1
    assert len(pump.cycles) == 5


def test_sample_clock_continues_after_a_restart():
    clock = SampleClock(restart_step_s=1.0)
    assert clock.map(10.0) == (10.0, False)
    assert clock.map(12.0) == (12.0, False)
    assert clock.map(0.0) == (13.0, True)      # the source restarted its count
    assert clock.map(4.0) == (17.0, False)     # and its gaps are kept from then on
    assert clock.map(float("nan")) == (17.0, False)


def test_log_to_a_file_is_written_at_each_flush(tmp_path):
    path = tmp_path / "log.jsonl"
    log = ControlLog(path)
    log.write("sample", 1.0, bis=float("nan"), reasons=("bis_invalid",), alarms=frozenset({"b", "a"}))
    assert path.read_text() == ""                      # kept until the cycle's end
    log.flush()
    line = path.read_text()                            # readable before close
    assert json.loads(line) == {"kind": "sample", "t_s": 1.0, "wall_s": json.loads(line)["wall_s"],
                                "bis": "nan", "reasons": ["bis_invalid"], "alarms": ["a", "b"]}
    log.write("decision", 2.0)
    log.close()                                        # close writes what is left
    assert [json.loads(x)["kind"] for x in path.read_text().splitlines()] == ["sample", "decision"]


def test_log_lines_are_the_reference_encoding_of_every_kind_of_value():
    # ControlLog's fast path (json's C encoder, _jsonable only for objects) must write
    # exactly what the reference conversion (_jsonable, then json) writes.
    import enum

    from controller.loop import _ENCODER, _jsonable
    from controller.supervisor import Decision

    class Colour(enum.Enum):
        RED = "red"

    class Level(enum.IntEnum):
        HIGH = 3

    @dataclass(frozen=True)
    class Inner:
        x: float
        tags: frozenset

    values = [None, True, 0, -7, 2 ** 70, 1.5, 0.1 + 0.2, 1797611736.953894, -0.0, "é\n\"x\"", (),
              [1, (2, 3)], {"a": 1, 2: "b", 2.5: "c", (1, 2): "d"}, {"nested": {"deeper": [1.25]}},
              frozenset({"b", "a"}), {3, 1, 2}, set(), Colour.RED, Level.HIGH,
              pp.Alarm.OCCLUSION | pp.Alarm.EMPTY, pp.Command(0), Inner(2.5, frozenset({"z", "y"})),
              [Inner(1.0, frozenset())], {"inner": Inner(0.5, frozenset())},
              Decision(1.0, "feed", 2.0, "why", None, ("hold",), ("x",), ("occlusion",), False, True),
              BisSample(1.0, 50.0, 90.0), object, CycleResult]
    non_finite = [math.nan, math.inf, -math.inf, [1.0, math.nan], Inner(math.inf, frozenset())]
    out = io.StringIO()
    log = ControlLog(out, wall_clock=lambda: 1797611736.9538941)
    for i, value in enumerate(values + non_finite):
        log.write("test", float(i), value=value, again=value)
    log.flush()
    lines = out.getvalue().splitlines()
    assert len(lines) == len(values + non_finite)
    for i, (line, value) in enumerate(zip(lines, values + non_finite)):
        reference = {"kind": "test", "t_s": float(i), "wall_s": 1797611736.953894,
                     "value": value, "again": value}
        assert line == _ENCODER.encode(_jsonable(reference)), (value, line)
    assert json.loads(lines[values.index(frozenset({"b", "a"}))])["value"] == ["a", "b"]
    assert json.loads(lines[len(values)])["value"] == "nan"
