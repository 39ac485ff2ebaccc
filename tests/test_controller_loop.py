"""The control loop with small fake drivers on a simulated clock.

The fakes make a small world on a SimClock (protocol/clock.py's interface,
deterministic): BIS samples, CAN SYNCs and the pump's heartbeats come at
t = 0, 1, 2 ... s per each test's script, faults are injected by a hook at
each whole second, and the world stops the loop on request. Time moves only
in the clock's wait: to the earliest of its deadline and the next scripted
input, as a lockstep rig would move it, so every run is the same and takes no
wall time. Each test asserts the logged decisions and the rates the loop
commanded, at clock times.
"""
from __future__ import annotations

import functools
import heapq
import io
import json
import math
import os
import signal
from collections import Counter
from dataclasses import dataclass, field

import pytest

from controller.bis_client import BisPortLost
from controller.bis_sample import BisSample
from controller.loop import ControlLog, ControlLoop, LoopSettings, SampleClock
from controller.pump_serial_client import CycleResult, PumpPortLost, PumpTimeout
from controller.pump_units import PumpRateUnits
from controller.supervisor import Supervisor, SupervisorSettings
from protocol import asena as a
from protocol import pump_profile as pp
from protocol.clock import Channel, ClockLost, WallClock


# --- the simulated clock -----------------------------------------------------------------

class SimClock:
    """now(), wait(until_s) -> bool, channel(), watch(), unwatch(), as protocol/clock.py.

    `at(t_s, fn)` schedules an event of the fake world; fn() says whether it gave
    the participant input (a SYNC, a sample, a heartbeat) or not (a fault hook).
    `wait` runs every event up to until_s in time order, moving now to each, and
    returns True at the first instant that gave input; else now becomes until_s
    and it returns False. `ready` holds callables that make every wait return at
    once (a closed bus reads as EOF, as a real drain says). `lost_at`: from then
    on the clock channel is closed (ClockLost).

    A loop that waits forever (until_s beyond MAX_S with nothing scheduled) or
    spins (MAX_IDLE_WAITS waits in a row with neither time nor the world moving)
    fails the test instead of hanging it."""

    mode = "sim"
    speed = 1.0
    MAX_S = 1000.0
    MAX_IDLE_WAITS = 200

    def __init__(self):
        self.t = 0.0
        self._events: list = []             # heap of (t_s, seq, fn)
        self._seq = 0
        self._channels: dict[str, Channel] = {}
        self.ready: list = []
        self.lost_at: float | None = None
        self.waits = 0
        self._idle = 0

    def now(self) -> float:
        return self.t

    def at(self, t_s: float, fn) -> None:
        heapq.heappush(self._events, (float(t_s), self._seq, fn))
        self._seq += 1

    def channel(self, name: str) -> Channel:
        if name not in self._channels:
            self._channels[name] = Channel(name)
        return self._channels[name]

    def watch(self, channel, fd, drain) -> None:
        pass

    def unwatch(self, channel, announce: bool = True) -> None:
        pass

    def wait(self, until_s: float, reply_expected: bool = False, idle_work=None) -> bool:
        if math.isnan(until_s):
            raise ValueError("wait: until_s is NaN")
        if idle_work is not None:
            idle_work()                 # as the real clocks: once idle, before time moves
        self.waits += 1
        start, ran, got = self.t, False, False
        while not got:
            if any(ready() for ready in self.ready):
                got = True
                break
            horizon = max(until_s, self.t)
            next_s = self._events[0][0] if self._events else math.inf
            if self.lost_at is not None and self.lost_at <= min(next_s, horizon):
                self.t = max(self.t, self.lost_at)
                raise ClockLost("the clock channel closed (the rig has gone)")
            if next_s <= horizon:
                self.t = max(self.t, next_s)
                while self._events and self._events[0][0] <= self.t:
                    got |= bool(heapq.heappop(self._events)[2]())
                ran = True
                continue
            if horizon > self.MAX_S:
                raise AssertionError(f"the loop waits until {until_s} with nothing left to come")
            self.t = horizon
            break
        if self.t > start or ran:
            self._idle = 0
        else:
            self._idle += 1
            if self._idle > self.MAX_IDLE_WAITS:
                raise AssertionError(f"the loop spins: {self._idle} waits at t = {self.t} without "
                                     f"time or input moving (until_s = {until_s})")
        return got


# --- fakes -----------------------------------------------------------------------------

class EchoAlgorithm:
    """rate = f(bis), recording every update."""

    name = "echo"
    target_bis = 50.0
    seed = 0
    settings = None

    def __init__(self, rule=lambda bis: bis - 40.0):
        self.rule = rule
        self.calls: list[tuple[float, float]] = []
        self.tracked: list[float] = []
        self.rate_mg_min = 0.0

    def update(self, bis, t_s):
        self.calls.append((bis, t_s))
        self.rate_mg_min = self.rule(bis)
        return self.rate_mg_min

    def reset(self):
        self.calls.clear()

    def track(self, rate_mg_min):
        self.tracked.append(rate_mg_min)
        self.rate_mg_min = rate_mg_min

    def state(self):
        return {"rate_mg_min": self.rate_mg_min}

    def restore(self, state):
        self.rate_mg_min = float(state["rate_mg_min"])


@dataclass(frozen=True)
class FakePumpInfo(PumpRateUnits):
    """What a driver read at connect: 10 mg/ml, and what the pump was doing."""
    concentration_mg_ml: float = 10.0
    rate_min_ml_h: float = 0.1
    rate_max_ml_h: float = 1200.0
    rate_actual_ml_h: float = 0.0
    infusing: bool = False
    alarm_flags: int = 0


def sample(t_s, bis=60.0, **kw):
    return BisSample(t_s=t_s, bis=bis, sqi_pct=kw.pop("sqi_pct", 95.0), **kw)


class FakeBis:
    """The monitor's port: each scripted batch arrives at its clock time and waits in
    the driver's buffer for read_samples(0). A port that failed loses what comes
    until it is reopened."""

    def __init__(self, clock: SimClock, script: dict | None = None):
        self.clock = clock
        self._counts = clock.channel("bis")     # the loop sums its reads (rig_gone_after_s)
        self.buffer: list[BisSample] = []
        self.connected = 0
        self.reopened = 0
        self.closed = False
        self.lost = False
        self.fail_reads = 0          # the next reads raise BisPortLost
        self.fail_reopens = 0        # the next reopens raise OSError
        self.reads = 0
        for t_s, batch in sorted((script or {}).items()):
            clock.at(t_s, functools.partial(self._arrive, list(batch)))

    def _arrive(self, batch) -> bool:
        if self.lost or self.closed or not self.connected:
            return False
        self.buffer += batch
        self._counts.read += 64 * len(batch)
        return True

    def connect(self):
        self.connected += 1

    def read_samples(self, timeout_s):
        assert timeout_s == 0        # the loop never waits in a read: the clock's wait does
        self.reads += 1
        if self.fail_reads:
            self.fail_reads -= 1
            self.lost = True
            self.buffer.clear()
            raise BisPortLost("/dev/pts/7", "read failed: [Errno 5] Input/output error")
        batch, self.buffer = self.buffer, []
        return batch

    def reopen(self, wait_s):
        assert wait_s == 0           # one attempt: the loop paces its retries
        if self.fail_reopens:
            self.fail_reopens -= 1
            raise OSError(2, "No such file or directory")
        self.lost = False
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
    """The script: what comes at each whole second (CAN fields are the CAN pump's)."""
    ticks: int = 40                                      # SYNCs at t = 0 .. ticks - 1
    samples: dict = field(default_factory=dict)          # t -> [BisSample] arriving then
    no_sync: frozenset = frozenset()                     # whole seconds without a SYNC
    alarm_flags: dict = field(default_factory=dict)      # t -> TPDO3 alarm flags from then on
    emcy: dict = field(default_factory=dict)             # t -> [FakeEmergency]
    heartbeat_stops_at: int | None = None                # pump heartbeats at t < this (None: ticks)
    reboot_at: int | None = None
    bus_closes_at: int | None = None                     # the bus's other end closes after this SYNC
    on_tick: object = None                               # on_tick(t, sim) first in each whole second
    hook_ticks: int = 100


class FakeCanPump:
    """The CAN pump driver's view of the bus: SYNC and the pump's heartbeat at whole
    seconds, our heartbeat every HEARTBEAT_PERIOD_S of the clock (with an RPDO when
    begin_cycle found it due, else alone)."""

    HEARTBEAT_PERIOD_S = 1.0

    def __init__(self, clock: SimClock, world: World):
        self.clock = clock
        self.world = world
        self._counts = clock.channel("can")
        self.commands: list[tuple[float, float]] = []     # (clock time, mg/min)
        self.heartbeats: list[float] = []                 # our heartbeats, clock times
        self.acks: list[float] = []
        self.reinits: list[float] = []
        self.rebooted = False
        self.flags = 0
        self.closed = False
        self.bus_closed = False
        self.sync_count = 0
        self.sync_times: list[float] = []
        self._sync_taken = 0
        self._emcy: list = []
        self.last_pump_heartbeat_t_s: float | None = None
        self._last_sent_s: float | None = None
        self._heartbeat_due = False
        hb_end = world.ticks if world.heartbeat_stops_at is None else world.heartbeat_stops_at
        for t in range(max(world.ticks, hb_end)):
            sync = t < world.ticks and t not in world.no_sync
            clock.at(t, functools.partial(self._instant, t, sync, t < hb_end))
        clock.ready.append(lambda: self.bus_closed)      # a closed bus reads as EOF

    def _instant(self, t: int, sync: bool, heartbeat: bool) -> bool:
        if self.bus_closed:
            return False
        w = self.world
        if sync:
            self.sync_count += 1
            self.sync_times.append(self.clock.now())
            self.flags = w.alarm_flags.get(t, self.flags)
            if w.reboot_at == t:
                self.rebooted = True
            self._emcy += w.emcy.get(t, [])
            self._counts.read += 2 + len(w.emcy.get(t, []))    # SYNC, TPDO3, EMCYs
        if heartbeat:
            self.last_pump_heartbeat_t_s = self.clock.now()
            self._counts.read += 1
        if w.bus_closes_at == t:
            self.bus_closed = True
        return sync or heartbeat

    def connect(self):
        return {"concentration_mg_ml": 10.0}

    info = FakePumpInfo()

    # the PDO trigger
    def take_sync(self) -> bool:
        if self.sync_count > self._sync_taken:
            self._sync_taken = self.sync_count
            return True
        return False

    @property
    def sync_pending(self) -> bool:
        return self.sync_count > self._sync_taken

    # our heartbeat
    @property
    def next_heartbeat_s(self) -> float:
        if self.bus_closed:
            return math.inf
        if self._last_sent_s is None:
            return self.clock.now()
        return self._last_sent_s + self.HEARTBEAT_PERIOD_S

    def begin_cycle(self, t_s):
        if t_s >= self.next_heartbeat_s:
            self._heartbeat_due = True

    def send_heartbeat_if_due(self, t_s) -> bool:
        if not self._heartbeat_due and t_s < self.next_heartbeat_s:
            return False
        self._send_heartbeat()
        return True

    def _send_heartbeat(self):
        self.heartbeats.append(self.clock.now())
        self._last_sent_s = self.clock.now()
        self._heartbeat_due = False
        self._counts.written += 1

    # the pump
    @property
    def status(self):
        return FakeCanStatus(self.sync_count, self.flags)

    def emergencies(self):
        out, self._emcy = self._emcy, []
        return out

    @property
    def pump_rebooted(self):
        return self.rebooted

    def reinitialise(self):
        self.reinits.append(self.clock.now())
        self.rebooted = False
        return {"concentration_mg_ml": 10.0}

    def acknowledge_alarms(self):
        self.acks.append(self.clock.now())

    def command_rate(self, rate_mg_min):
        assert math.isfinite(rate_mg_min) and 0 <= rate_mg_min <= 50
        self.commands.append((self.clock.now(), rate_mg_min))
        self._counts.written += 1
        if self._heartbeat_due:
            self._send_heartbeat()          # in the same send as the RPDO
        return rate_mg_min * 6.0

    def close(self):
        self.closed = True


def status_reply(alarm=False, running=True):
    return a.StatusReply("8002-51740", alarm, a.InfState.RUNNING if running else a.InfState.HOLD,
                         0.0, 0.0, 0.0, None, 1)


class FakeAsena:
    """The Asena driver: request/reply on the clock. A silent pump costs the reply
    timeout of clock time per exchange (the driver's wait drains the BIS port
    meanwhile); a lost port fails at once. The keep-alive is its own timer
    (next_keepalive_s), sent first in a cycle when due."""

    REPLY_TIMEOUT_S = 0.5

    def __init__(self, clock: SimClock, keepalive_period_s: float = 1.0):
        self.clock = clock
        self._counts = clock.channel("pump")
        self.keepalive_period_s = keepalive_period_s
        self.keepalive_t_s: float | None = None
        self.connected_t_s = 0.0
        self.cycles: list[tuple[float, float]] = []     # (t_s, mg/min) the pump took
        self.keep_alives: list[float] = []              # answered REMOTE_CTRL, alone or in a cycle
        self.last_reply_s: float | None = None
        self.connects = 0
        self.reopens = 0
        self.silent = False
        self.port_lost = False       # the device is gone
        self.port_closed = False     # the client dropped its port: only reopen() helps
        self.refuse_remote = False   # the pump left remote control (until connect takes it again)
        self.alarm_code = a.AsenaAlarm.NONE
        self.closed = False
        self.calls: list[tuple[str, float | None]] = []

    @property
    def rates(self) -> list[float]:
        return [rate for _, rate in self.cycles]

    @property
    def next_keepalive_s(self) -> float:
        # as the real driver: a period after the last keep-alive, or after connect's REMOTE_CTRL
        last = self.keepalive_t_s if self.keepalive_t_s is not None else self.connected_t_s
        return last + self.keepalive_period_s

    def _exchange(self, name):
        if self.port_lost or self.port_closed:
            self.port_closed = True
            raise PumpPortLost("/dev/pts/9", "gone")
        self._counts.written += 1
        if self.silent:
            deadline = self.clock.now() + self.REPLY_TIMEOUT_S
            while self.clock.now() < deadline:
                self.clock.wait(deadline, reply_expected=True)
            raise PumpTimeout(name, self.REPLY_TIMEOUT_S, 1)
        self._counts.read += 1
        self.last_reply_s = self.clock.now()

    def connect(self):
        self.calls.append(("connect", self.clock.now()))
        self._exchange("INST_SERIALNO")
        self.connects += 1
        self.refuse_remote = False
        self.keepalive_t_s = None       # as the real driver: due at the next cycle
        self.connected_t_s = self.clock.now()
        return {"serial": "8002-51740"}

    def begin_cycle(self, t_s=None):
        self.calls.append(("begin_cycle", t_s))
        return True

    def cycle(self, rate_mg_min, t_s=None):
        self.calls.append(("cycle", t_s))
        t_s = self.clock.now() if t_s is None else t_s
        kept_alive = self.keepalive_t_s is None or t_s - self.keepalive_t_s >= self.keepalive_period_s
        if kept_alive:
            self.keep_alive(t_s)
        self._exchange("INF")
        alarm = self.alarm_code != a.AsenaAlarm.NONE
        command = "INF_RATE" if rate_mg_min > 0 else "INF_STOP"
        if self.refuse_remote:
            error = a.ErrorReply(command, a.ErrorCode.NOT_REMOTE, "not in remote control")
            return CycleResult(rate_mg_min, command, None, None, False, status_reply(alarm), (error,),
                               kept_alive)
        self._exchange(command)
        self.cycles.append((t_s, rate_mg_min))
        return CycleResult(rate_mg_min, command, rate_mg_min * 6.0, rate_mg_min, False,
                           status_reply(alarm), (), kept_alive)

    def keep_alive(self, t_s=None):
        self.calls.append(("keep_alive", t_s))
        self._exchange("REMOTE_CTRL")
        if self.refuse_remote:
            self.keepalive_t_s = None
            return a.ErrorReply("REMOTE_CTRL", a.ErrorCode.NOT_REMOTE, "not in remote control")
        self.keepalive_t_s = self.clock.now() if t_s is None else t_s
        self.keep_alives.append(self.keepalive_t_s)
        return a.RemoteCtrlReply(True)

    def alarm(self):
        return a.AlarmReply(self.alarm_code)

    start_rate_mg_min = 0.0          # what the pump delivers when the controller starts
    alarm_at_connect = None

    @property
    def status_at_connect(self):
        return a.StatusReply("8002-51740", self.alarm_code != a.AsenaAlarm.NONE,
                             a.InfState.RUNNING if self.start_rate_mg_min > 0 else a.InfState.HOLD,
                             self.start_rate_mg_min * 6.0, 0.0, 0.0, None, 1)

    def ml_h_to_mg_min(self, rate_ml_h):
        return rate_ml_h / 6.0

    def acknowledge_alarms(self):
        return a.AlarmReply(self.alarm_code)

    def reopen(self, wait_s=5.0):
        self.calls.append(("reopen", self.clock.now()))
        if self.port_lost:
            raise PumpPortLost("/dev/pts/9", "still gone")
        self.port_closed = False
        self.reopens += 1
        self.connects += 1
        self.refuse_remote = False
        self.keepalive_t_s = None
        return {"serial": "8002-51740"}

    def close(self):
        self.closed = True


# --- running a world ---------------------------------------------------------------------

@dataclass
class Sim:
    clock: SimClock
    bis: FakeBis | None = None
    pump: object = None
    alg: EchoAlgorithm | None = None
    loop: ControlLoop | None = None
    out: io.StringIO = field(default_factory=io.StringIO)
    reason: str | None = None

    @property
    def records(self) -> list[dict]:
        return [json.loads(line) for line in self.out.getvalue().splitlines()]

    def run(self) -> "Sim":
        self.reason = self.loop.run()
        return self


def _start(world: World) -> Sim:
    sim = Sim(SimClock())
    if world.on_tick is not None:      # first in each whole second: before that instant's input
        for t in range(world.hook_ticks):
            sim.clock.at(t, functools.partial(lambda t: world.on_tick(t, sim) and False, t))
    return sim


def _finish_setup(sim: Sim, algorithm, supervisor_settings, until_s, loop_kw) -> Sim:
    sim.alg = algorithm or EchoAlgorithm()
    loop_kw.setdefault("wall_monotonic", sim.clock.now)     # the endpoints check's pace, deterministic
    sim.loop = ControlLoop(sim.bis, sim.pump, sim.alg, Supervisor(supervisor_settings or SupervisorSettings()),
                           ControlLog(sim.out), clock=sim.clock, **loop_kw)
    if until_s is not None:            # last in its instant: the loop ends after that pass
        def stop():
            sim.loop.stop("test over")
            return True
        sim.clock.at(until_s, stop)
    return sim


def make_can(world: World, algorithm=None, supervisor_settings=None, until_s=None, **loop_kw) -> Sim:
    sim = _start(world)
    sim.pump = FakeCanPump(sim.clock, world)
    sim.bis = FakeBis(sim.clock, world.samples)
    loop_kw.setdefault("max_cycles", world.ticks)
    return _finish_setup(sim, algorithm, supervisor_settings, until_s, loop_kw)


def run_can(world: World, **kw) -> Sim:
    return make_can(world, **kw).run()


def make_serial(samples: dict, on_tick=None, algorithm=None, supervisor_settings=None, until_s=None,
                keepalive_period_s=1.0, **loop_kw) -> Sim:
    """until_s (default: the last sample's time, if max_cycles is not given): the world
    stops the loop after that instant's pass."""
    world = World(ticks=0, samples=samples, on_tick=on_tick)
    sim = _start(world)
    sim.pump = FakeAsena(sim.clock, keepalive_period_s)
    sim.bis = FakeBis(sim.clock, samples)
    if until_s is None and "max_cycles" not in loop_kw and samples:
        until_s = max(samples)
    return _finish_setup(sim, algorithm, supervisor_settings, until_s, loop_kw)


def run_serial(samples: dict, **kw) -> Sim:
    return make_serial(samples, **kw).run()


def decisions(records):
    return {r["t_s"]: r for r in records if r["kind"] == "decision"}


def events(records):
    return [(r["t_s"], r["event"]) for r in records if r["kind"] == "event"]


def every_tick(n, **kw):
    return {k: [sample(100.0 + k, **kw)] for k in range(n)}


def end_record(records):
    assert records[-1]["kind"] == "controller_end"
    return records[-1]


# --- CAN: one command per SYNC ------------------------------------------------------------

def test_can_every_sync_drains_bis_feeds_the_algorithm_and_commands_once():
    world = World(ticks=10, samples={k: [sample(500.0 + k, bis=60.0 + k)] for k in range(10)})
    sim = run_can(world)
    assert sim.reason == "max_cycles"
    assert sim.pump.commands == [(k, 20.0 + k) for k in range(10)]   # at the SYNC's clock time
    assert sim.alg.calls == [(60.0 + k, 500.0 + k) for k in range(10)]   # the sample's own time
    records = sim.records
    d = decisions(records)
    assert sorted(d) == list(range(10))                 # decisions at clock time, not the stamps
    assert [d[k]["decision"] for k in range(10)] == ["feed"] * 10
    assert not any("on_timer" in r for r in d.values())
    # the log: JSON objects with kind, clock time and wall time; start and end records
    start = records[0]
    assert start["kind"] == "controller_start" and start["clock"] == "sim" and start["speed"] == 1.0
    assert start["pump"] == "can" and start["loop"]["period_s"] == 1.0
    assert start["loop"]["sample_overdue_s"] == 0.5
    assert end_record(records)["counters"]["timer_cycles"] == 0
    assert all({"kind", "t_s", "wall_s"} <= set(r) for r in records)
    kinds_at_3 = [r["kind"] for r in records if r["t_s"] == 3.0]
    assert kinds_at_3 == ["sample", "algorithm", "pump_status", "decision", "command"]
    # our heartbeat (1 s) goes with the RPDO, never alone, while SYNC comes every second
    assert sim.pump.heartbeats == [float(k) for k in range(10)]
    assert end_record(records)["counters"]["heartbeats"] == 0
    assert sim.pump.closed and sim.bis.closed
    assert sim.clock.now() == 9.0                       # no wait past the last cycle


def test_can_a_tick_without_a_sample_still_commands_once():
    # ASCII lines every 5 s: a command every SYNC anyway, the rate kept between lines
    world = World(ticks=12, samples={k: [sample(float(k), bis=70.0)] for k in range(0, 12, 5)})
    sim = run_can(world)
    assert [t for t, _ in sim.pump.commands] == list(range(12))
    assert all(rate == 30.0 for _, rate in sim.pump.commands)
    assert len(sim.alg.calls) == 3
    d = decisions(sim.records)
    assert [d[k]["decision"] for k in range(6)] == ["feed", "keep", "keep", "keep", "keep", "feed"]


@pytest.mark.parametrize("bad, reason", [({"sensor_ok": False}, "sensor_off"),
                                         ({"sqi_pct": 30.0}, "sqi_low"),
                                         ({"bis": None}, "bis_invalid"),
                                         ({"lead_off": True}, "lead_off")])
def test_can_bad_samples_are_not_fed_then_hold_then_fallback(bad, reason):
    s = SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_max_mg_min=7.0)
    samples = {k: [sample(float(k), bis=65.0)] for k in range(5)}
    samples.update({k: [sample(float(k), **{"bis": 65.0, **bad})] for k in range(5, 30)})
    sim = run_can(World(ticks=30, samples=samples), supervisor_settings=s)
    records = sim.records
    assert len(sim.alg.calls) == 5                      # only the good ones reached the algorithm
    rejected = [r for r in records if r["kind"] == "sample" and not r["fed"]]
    assert len(rejected) == 25 and all(reason in r["reasons"] for r in rejected)
    rates = dict(sim.pump.commands)
    assert len(rates) == len(sim.pump.commands) == 30   # one command per SYNC
    assert all(rates[k] == 25.0 for k in range(0, 14))   # last valid at 4: kept up to 13
    assert all(rates[k] == 7.0 for k in range(14, 30))   # fallback from 4 + 10, exactly
    d = decisions(records)
    assert d[8]["decision"] == "keep" and d[9]["decision"] == "hold"    # hold at 4 + 5, exactly
    assert d[13]["decision"] == "hold" and d[14]["decision"] == "fallback"
    assert (9.0, "hold_started") in events(records) and (14.0, "fallback_started") in events(records)


def test_can_frames_stopped_hold_then_fallback_stop_then_recovery():
    # BIS back at 20 after a fallback: control resumes after resume_after_s (3 s) of valid
    # samples, the algorithm started from the delivered rate (0: bumpless), then its own
    s = SupervisorSettings(hold_s=3, fallback_after_s=8, fallback="stop", resume_after_s=3)
    samples = {k: [sample(float(k), bis=62.0)] for k in range(6)}
    samples.update({k: [sample(float(k), bis=55.0)] for k in range(20, 25)})
    sim = run_can(World(ticks=25, samples=samples), supervisor_settings=s)
    rates = dict(sim.pump.commands)
    assert [t for t, _ in sim.pump.commands] == list(range(25))     # SYNC goes on: no timer cycle
    assert [rates[k] for k in (5, 7, 8, 12, 13, 19, 20, 22, 23, 24)] == [
        22.0, 22.0, 22.0, 22.0, 0.0, 0.0, 0.0, 0.0, 0.0, 15.0]
    assert events(sim.records) == [(8.0, "hold_started"), (13.0, "fallback_started"),
                                   (20.0, "bis_returned"), (23.0, "bis_recovered")]
    assert sim.alg.tracked == [0.0]                                  # the bumpless resume
    assert [r["decision"] for r in decisions(sim.records).values()][20:23] == ["resuming"] * 3


def test_can_pump_alarm_stops_increases_and_occlusion_stops_the_rate():
    # BIS rises (the algorithm asks for more each tick); near-empty at 5 (advisory: no rate
    # changes), comms_lost at 8 (increases stop), occlusion at 11 (0)
    samples = {k: [sample(float(k), bis=50.0 + k)] for k in range(15)}
    near, lost = int(pp.Alarm.NEAR_EMPTY), int(pp.Alarm.COMMS_LOST)
    world = World(ticks=15, samples=samples,
                  alarm_flags={5: near, 8: near | lost, 11: near | lost | int(pp.Alarm.OCCLUSION)})
    sim = run_can(world)
    rates = dict(sim.pump.commands)
    assert [rates[k] for k in range(8)] == [10.0 + k for k in range(8)]   # near empty changes nothing
    assert all(rates[k] == 17.0 for k in range(8, 11))     # capped at the last accepted rate
    assert all(rates[k] == 0.0 for k in range(11, 15))     # occlusion: 0
    records = sim.records
    d = decisions(records)
    assert d[5]["decision"] == "feed" and d[5]["alarms"] == ["near_empty"]
    assert d[8]["decision"] == "alarm_cap"
    assert (5.0, "alarm_raised:near_empty") in events(records)
    assert (11.0, "alarm_raised:occlusion") in events(records)
    alarms = [(r["t_s"], r["name"], r["priority"], r["state"]) for r in records if r["kind"] == "alarm"]
    assert alarms == [(5.0, "syringe_near_empty", "low", "raised"), (8.0, "pump_comms_lost", "medium", "raised"),
                      (11.0, "pump_occlusion", "high", "raised")]


def test_can_emcy_is_logged_and_caps_at_once():
    samples = {k: [sample(float(k), bis=50.0 + k)] for k in range(8)}
    world = World(ticks=8, samples=samples,
                  emcy={4: [FakeEmergency(4, 0xFF01, alarm_flags=int(pp.Alarm.OCCLUSION))],
                        6: [FakeEmergency(6, 0x8210, alarm_flags=0)]})
    sim = run_can(world)
    rates = dict(sim.pump.commands)
    assert rates[3] == 13.0 and rates[4] == 0.0      # the EMCY arrives before TPDO3 shows it
    # flags clear at 5 (the fake's TPDO3 never showed it): the sample of 5 came while the pump
    # was stopped and was not fed, so the rate of before the stop (14) goes out
    assert rates[5] == 14.0
    assert rates[6] == 14.0                          # unknown EMCY: no increase that tick
    records = sim.records
    emcy = [r for r in records if r["kind"] == "emcy"]
    assert [(r["t_s"], r["code_hex"]) for r in emcy] == [(4.0, "0xFF01"), (6.0, "0x8210")]
    assert (6.0, "emcy:0x8210") in events(records)


def test_can_pump_silent_detected_within_the_stated_time():
    s = SupervisorSettings(pump_silent_after_s=3)
    samples = {k: [sample(float(k), bis=50.0 + k)] for k in range(20)}
    world = World(ticks=20, samples=samples, heartbeat_stops_at=10)   # last heartbeat at 9
    sim = run_can(world, supervisor_settings=s)
    assert sim.pump.last_pump_heartbeat_t_s == 9.0
    records = sim.records
    d = decisions(records)
    first = min(t for t, r in d.items() if r["decision"] == "pump_silent")
    assert first == 12.0                              # 3 s of the clock after the last heartbeat (9)
    assert d[11]["decision"] == "feed"
    assert (12.0, "pump_silent") in events(records)
    rates = dict(sim.pump.commands)
    assert all(rates[k] == 19.0 for k in range(12, 20))   # no increase: rate when last heard
    assert sim.pump.reinits == []                     # a silent CAN pump is not re-initialised blind


def test_can_pump_reboot_is_reinitialised_and_comms_lost_acknowledged():
    world = World(ticks=12, samples=every_tick(12), reboot_at=4,
                  alarm_flags={6: int(pp.Alarm.COMMS_LOST), 9: 0})
    sim = run_can(world)
    assert sim.pump.reinits == [4.0]
    records = sim.records
    assert [r["t_s"] for r in records if r["kind"] == "reinitialise" and r["ok"]] == [4.0]
    assert sim.pump.acks == [6.0]                      # once; the next allowed 5 s later, cleared by then
    assert [r["t_s"] for r in records if r["kind"] == "acknowledge"] == [6.0]


def test_can_algorithm_output_out_of_bounds_is_bounded():
    outputs = iter([10.0, 80.0, -5.0, float("nan"), 20.0, float("inf")])
    world = World(ticks=6, samples=every_tick(6))
    sim = run_can(world, algorithm=EchoAlgorithm(lambda bis: next(outputs)))
    assert [r for _, r in sim.pump.commands] == [10.0, 50.0, 0.0, 0.0, 20.0, 20.0]
    records = sim.records
    d = decisions(records)
    assert [d[k]["decision"] for k in range(6)] == ["feed", "bounded", "bounded", "bounded", "feed", "bounded"]
    algo = [r["rate_mg_min"] for r in records if r["kind"] == "algorithm"]
    assert algo[3] == "nan" and algo[5] == "inf"     # the log stays strict JSON


def test_can_bis_port_lost_is_reopened_every_reopen_every_s_of_the_clock():
    def lose(t, sim):
        if t == 3:
            sim.bis.fail_reads = 1          # the read after the instant's sample arrived
            sim.bis.fail_reopens = 2
    sim = run_can(World(ticks=10, samples=every_tick(10), on_tick=lose),
                  settings=LoopSettings(reopen_every_s=0.25))
    records = sim.records
    lost = [(r["kind"], r["t_s"], r.get("ok")) for r in records if r["kind"] in ("port_lost", "reconnect")]
    # one attempt each 0.25 s of the clock: fails at 3.25 (logged) and 3.5 (not: only the 1st, 10th ...)
    assert lost == [("port_lost", 3.0, None), ("reconnect", 3.25, False), ("reconnect", 3.75, True)]
    assert sim.bis.reopened == 1
    assert [t for _, t in sim.alg.calls] == [100.0 + k for k in range(10) if k != 3]   # 3's went with the port
    assert [t for t, _ in sim.pump.commands] == list(range(10))    # a command on every SYNC anyway
    assert end_record(records)["counters"]["bis_port_lost"] == 1


def test_can_ends_when_the_endpoints_file_goes(tmp_path):
    endpoints = tmp_path / "endpoints.json"
    endpoints.write_text("{}")

    def remove(t, sim):
        if t == 5:
            endpoints.unlink()
    world = World(ticks=100, samples=every_tick(100), on_tick=remove)
    # the check's pace is wall time (here the fake's clock): once a second
    sim = run_can(world, endpoints_path=endpoints, max_cycles=None,
                  settings=LoopSettings(check_rig_every_s=1.0))
    assert sim.reason == "rig gone: endpoints file removed"
    records = sim.records
    assert end_record(records)["reason"] == sim.reason
    assert [t for t, _ in sim.pump.commands] == list(range(6)) and sim.clock.now() == 5.0
    assert sim.pump.closed and sim.bis.closed


def test_can_ends_when_nothing_is_heard_for_rig_gone_after_s():
    # SYNC, heartbeats and samples stop after 4: the loop cycles on its timer (5.5, 6.5 ...)
    # and ends at its first pass more than 3 s of the clock after the last frame
    world = World(ticks=5, samples=every_tick(5))
    sim = run_can(world, settings=LoopSettings(rig_gone_after_s=3.0), max_cycles=None)
    assert sim.reason.startswith("rig gone: nothing from any device for")
    assert "limit 3 s" in sim.reason
    assert 3.0 < sim.clock.now() - 4.0 <= 3.0 + 1.0           # within a period of the limit
    assert sim.clock.now() == 7.5
    records = sim.records
    assert end_record(records)["reason"] == sim.reason
    assert [t for t, _ in sim.pump.commands][:5] == [0, 1, 2, 3, 4]
    assert all(t in (5.5, 6.5, 7.5) for t, _ in sim.pump.commands[5:])   # only on the timer since


def test_can_pump_heartbeats_alone_keep_the_loop_going():
    # No SYNC after 4 (the SYNC producer went), the pump's heartbeats go on up to 11:
    # the rig is not gone while anything is read; 3 s after the last heartbeat it is.
    world = World(ticks=5, samples=every_tick(5), heartbeat_stops_at=12)
    sim = run_can(world, settings=LoopSettings(rig_gone_after_s=3.0), max_cycles=None)
    assert sim.reason.startswith("rig gone: nothing from any device")
    assert 3.0 < sim.clock.now() - 11.0 <= 3.0 + 1.0
    # our heartbeat went on every second all along, alone between timer cycles
    hb = sim.pump.heartbeats
    assert hb[0] == 0.0 and all(b - a_ == 1.0 for a_, b in zip(hb, hb[1:])) and hb[-1] >= 14.0
    assert end_record(sim.records)["counters"]["heartbeats"] >= 9


def test_can_no_sync_cycles_on_the_timer_hold_fallback_and_heartbeats_go_on():
    # SYNC and BIS stop after 4; the pump is still heard (heartbeats). The loop cycles on
    # its timer at 4 + 1.5, then every period_s: hold and fallback within a period of their
    # times (4 + 2, 4 + 4), and our heartbeat keeps its 1 s alone.
    s = SupervisorSettings(hold_s=2, fallback_after_s=4, fallback_max_mg_min=7.0)
    world = World(ticks=5, samples=every_tick(5), heartbeat_stops_at=100)
    sim = run_can(world, supervisor_settings=s, max_cycles=10)
    records = sim.records
    d = decisions(records)
    assert sorted(d) == [0, 1, 2, 3, 4, 5.5, 6.5, 7.5, 8.5, 9.5]
    timer = [t for t, r in d.items() if r.get("on_timer")]
    assert timer == [5.5, 6.5, 7.5, 8.5, 9.5]
    assert [d[t]["decision"] for t in timer] == ["keep", "hold", "hold", "fallback", "fallback"]
    assert events(records) == [(6.5, "hold_started"), (8.5, "fallback_started")]
    assert end_record(records)["counters"]["timer_cycles"] == 5
    commands = sim.pump.commands
    assert [(t, r) for t, r in commands if t <= 4] == [(k, 20.0) for k in range(5)]
    assert all(t in timer and r == d[t]["rate_mg_min"] for t, r in commands if t > 4)
    assert (8.5, 7.0) in commands                               # the fallback rate went out on the timer
    assert sim.pump.heartbeats == [float(k) for k in range(10)]  # 1 s apart with or without SYNC


def test_can_a_sync_gap_is_bridged_on_the_timer_and_sync_takes_over_again():
    world = World(ticks=10, samples=every_tick(10), no_sync=frozenset({4, 5, 6}))
    sim = run_can(world, max_cycles=None, until_s=9)
    records = sim.records
    d = decisions(records)
    assert sorted(d) == [0, 1, 2, 3, 4.5, 5.5, 6.5, 7, 8, 9]
    assert [t for t, r in d.items() if r.get("on_timer")] == [4.5, 5.5, 6.5]
    # every sample fed, in order: those of the gap at the timer cycle after them
    assert [t for _, t in sim.alg.calls] == [100.0 + k for k in range(10)]
    assert [r["t_s"] for r in records if r["kind"] == "sample"] == [0, 1, 2, 3, 4.5, 5.5, 6.5, 7, 8, 9]
    per_time = Counter(t for t, _ in sim.pump.commands)
    assert all(per_time[t] == 1 for t in sim.pump.sync_times)   # exactly one command per SYNC
    assert set(per_time) <= set(d)                              # and none outside a cycle


def test_can_ends_at_once_when_the_bus_closes():
    world = World(ticks=100, samples=every_tick(100), bus_closes_at=4)   # the rig went after SYNC 4
    sim = run_can(world, max_cycles=None)
    assert sim.reason == "rig gone: CAN bus closed"
    assert len(sim.pump.commands) == 5
    assert sim.clock.now() == 4.0                 # no wait for a timer, nor for a rig-gone limit
    assert end_record(sim.records)["reason"] == sim.reason and sim.pump.closed


def test_the_clock_channel_closing_ends_the_loop_cleanly():
    sim = make_can(World(ticks=100, samples=every_tick(100)), max_cycles=None)
    sim.clock.lost_at = 5.5
    sim.run()
    assert sim.reason.startswith("rig gone: ") and "clock channel closed" in sim.reason
    assert [t for t, _ in sim.pump.commands] == list(range(6))
    records = sim.records
    assert end_record(records)["reason"] == sim.reason
    assert not any(r["kind"] == "error" for r in records)
    assert sim.pump.closed and sim.bis.closed


def test_sigterm_ends_the_loop_cleanly():
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def kill(t, sim):
        if t == 7:
            os.kill(os.getpid(), signal.SIGTERM)
    sim = make_can(World(ticks=100, samples=every_tick(100), on_tick=kill), max_cycles=None)
    try:
        sim.loop.install_signal_handlers()
        sim.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    assert sim.reason == "signal SIGTERM"
    assert len(sim.pump.commands) == 8 and sim.pump.closed     # the cycle in progress is completed
    last = sim.records[-1]
    assert last["kind"] == "controller_end" and last["reason"] == "signal SIGTERM"


# --- the loop's clock and settings -----------------------------------------------------------

def test_the_loop_takes_the_bis_clients_clock_else_a_wall_clock():
    clock = SimClock()
    pump = FakeCanPump(clock, World(ticks=0))
    bis = FakeBis(clock)
    loop = ControlLoop(bis, pump, EchoAlgorithm(), Supervisor(), ControlLog(io.StringIO()))
    assert loop.clock is clock and loop.pump_kind == "can"
    other = SimClock()
    assert ControlLoop(bis, pump, EchoAlgorithm(), Supervisor(), ControlLog(io.StringIO()),
                       clock=other).clock is other
    bis.clock = None
    loop = ControlLoop(bis, FakeAsena(clock), EchoAlgorithm(), Supervisor(), ControlLog(io.StringIO()))
    assert isinstance(loop.clock, WallClock) and loop.pump_kind == "serial"


@pytest.mark.parametrize("gone", ["speed", "monotonic", "sleep"])
def test_the_old_time_arguments_are_gone(gone):
    clock = SimClock()
    with pytest.raises(TypeError):
        ControlLoop(FakeBis(clock), FakeAsena(clock), EchoAlgorithm(), Supervisor(),
                    ControlLog(io.StringIO()), clock=clock, **{gone: 1.0})


def test_loop_settings_period_and_overdue():
    s = LoopSettings()
    assert (s.period_s, s.sample_overdue_s) == (1.0, 0.5)
    for name in ("period_s", "sample_overdue_s", "reopen_every_s", "rig_gone_after_s"):
        for bad in (0, -1.0, True, "1"):
            with pytest.raises(ValueError, match=name):
                LoopSettings(**{name: bad})
    for gone in ("sync_timeout_s", "sample_timeout_s", "keepalive_every_s"):
        with pytest.raises(TypeError):
            LoopSettings(**{gone: 1.0})


# --- Asena: one cycle per BIS sample, timers between -------------------------------------------

def test_serial_one_cycle_per_sample_and_one_for_a_late_batch():
    samples = {0: [sample(0.0, bis=60.0)], 1: [sample(1.0, bis=61.0)],
               3: [sample(2.0, bis=62.0), sample(3.0, bis=63.0)],   # 2's frame came late, with 3's
               4: [sample(4.0, bis=64.0)]}
    sim = run_serial(samples)
    assert sim.reason == "test over"
    assert sim.pump.rates == [20.0, 21.0, 23.0, 24.0]
    assert [t for _, t in sim.alg.calls] == [0.0, 1.0, 2.0, 3.0, 4.0]     # every sample fed, in order
    records = sim.records
    assert [r["t_s"] for r in records if r["kind"] == "command"] == [0.0, 1.0, 3.0, 4.0]
    # nothing at 2: the cycle on the timer at 1 + 1.5 decides (keep) and sends nothing new
    d = decisions(records)
    assert sorted(d) == [0.0, 1.0, 2.5, 3.0, 4.0]
    assert d[2.5]["on_timer"] is True and d[2.5]["decision"] == "keep"
    assert [r["t_s"] for r in records if r["kind"] == "keep_alive"] == [2.0]    # its own timer
    # each cycle is begun, at the clock time it then runs at, before the rate is worked out
    cycle_calls = [c for c in sim.pump.calls if c[0] in ("begin_cycle", "cycle")]
    assert cycle_calls == [(name, t) for t in (0.0, 1.0, 3.0, 4.0) for name in ("begin_cycle", "cycle")]


def test_serial_a_sample_late_by_less_than_sample_overdue_s_brings_no_timer_cycle():
    samples = {0: [sample(0.0)], 1: [sample(1.0)], 2.45: [sample(2.0)], 3.45: [sample(3.0)]}
    sim = run_serial(samples)
    d = decisions(sim.records)
    assert sorted(d) == [0.0, 1.0, 2.45, 3.45]
    assert not any(r.get("on_timer") for r in d.values())
    assert [t for t, _ in sim.pump.cycles] == [0.0, 1.0, 2.45, 3.45]


def test_serial_cycle_runs_at_clock_time_whatever_the_samples_stamps_say():
    samples = {0: [sample(100.0)], 1: [sample(0.0), sample(1.0)]}    # the monitor restarted its count
    sim = run_serial(samples)
    assert [c for c in sim.pump.calls if c[0] in ("begin_cycle", "cycle")] == \
        [("begin_cycle", 0.0), ("cycle", 0.0), ("begin_cycle", 1.0), ("cycle", 1.0)]
    assert [t for _, t in sim.alg.calls] == [100.0, 101.0, 102.0]   # the stamps, made monotonic
    assert sorted(decisions(sim.records)) == [0.0, 1.0]


def test_serial_sensor_off_and_sqi_low_are_not_fed():
    samples = {k: [sample(float(k), bis=60.0)] for k in range(3)}
    samples.update({3: [sample(3.0, bis=90.0, sensor_ok=False)], 4: [sample(4.0, bis=90.0, sqi_pct=10.0)],
                    5: [sample(5.0, bis=90.0, artifact=True)]})
    sim = run_serial(samples)
    assert len(sim.alg.calls) == 3
    assert sim.pump.rates == [20.0] * 6                # kept, not 50 from the bad readings
    reasons = [r["reasons"] for r in sim.records if r["kind"] == "sample" and not r["fed"]]
    assert reasons == [["sensor_off"], ["sqi_low"], ["artifact"]]


def test_serial_occlusion_alarm_caps_at_zero_from_the_next_cycle():
    def occlude(t, sim):
        if t == 3:
            sim.pump.alarm_code = a.AsenaAlarm.OCCLUSION
    samples = {k: [sample(float(k), bis=60.0 + k)] for k in range(7)}
    sim = run_serial(samples, on_tick=occlude)
    # cycle 3 reads the alarm in its INF status; the rate is 0 from cycle 4 on
    assert sim.pump.rates == [20.0, 21.0, 22.0, 23.0, 0.0, 0.0, 0.0]
    d = decisions(sim.records)
    assert d[4.0]["decision"] == "alarm_cap" and d[4.0]["alarms"] == ["occlusion"]


def test_serial_pump_silent_detected_and_reconnected():
    s = SupervisorSettings(pump_silent_after_s=3)

    def silence(t, sim):
        sim.pump.silent = 5 <= t < 12       # each exchange then costs the 0.5 s reply timeout
    samples = {k: [sample(float(k), bis=60.0 + k)] for k in range(16)}
    sim = run_serial(samples, on_tick=silence, supervisor_settings=s,
                     settings=LoopSettings(reopen_every_s=0.1))
    records = sim.records
    d = decisions(records)
    # answered up to the cycle at 4; the cycles at 5, 6, 7 (and keep-alives between, each
    # 0.5 s later) unanswered; at 8 the last attempt (the keep-alive at 7.5) is 3 s after
    # the last reply (4): silent, as pump_silent_after_s says
    assert min(t for t, r in d.items() if r["decision"] == "pump_silent") == 8.0
    assert d[7.0]["decision"] == "feed"
    failed = [r["t_s"] for r in records if r["kind"] == "command" and not r["ok"]]
    assert failed == [5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0]      # the samples still drive the cycles
    assert all(r.get("timeout") for r in records if r["kind"] == "command" and not r["ok"])
    reinit = [r for r in records if r["kind"] == "reinitialise"]
    assert reinit[0]["t_s"] == 8.0 and not reinit[0]["ok"]        # asked at once; the pump is still silent
    assert all(r["reason"] == "pump silent" for r in reinit)
    # no increase while silent: 24 mg/min was the rate of the last answered cycle (4)
    assert all(d[float(t)]["rate_mg_min"] == 24.0 for t in range(8, 13))
    assert (13.0, "pump_heard_again") in events(records)          # cycle 12 was answered
    assert d[13.0]["decision"] == "feed" and sim.pump.rates[-1] == 35.0
    # the keep-alive timer tried again between the failed cycles (KEEPALIVE_RETRY_S after a
    # failure; each failed exchange costs the 0.5 s reply timeout); at 8 the re-initialise's
    # own exchanges (its REMOTE_CTRL) take that half second
    failed_ka = [r["t_s"] for r in records if r["kind"] == "keep_alive" and not r["ok"]]
    assert failed_ka == [5.5, 6.5, 7.5, 9.5, 10.5, 11.5]


def test_serial_port_lost_is_reopened():
    def unplug(t, sim):
        if t == 2:
            sim.pump.port_lost = True
        if t == 4:
            sim.pump.port_lost = False
    samples = {k: [sample(float(k), bis=60.0)] for k in range(7)}
    sim = run_serial(samples, on_tick=unplug, settings=LoopSettings(reopen_every_s=0.01))
    records = sim.records
    assert [r["t_s"] for r in records if r["kind"] == "port_lost"] == [2.0]   # once per loss
    assert sim.pump.reopens == 1
    ok = [r for r in records if r["kind"] == "reinitialise" and r["ok"]]
    assert [r["t_s"] for r in ok] == [4.0]                         # before the cycle at 4
    assert [t for t, _ in sim.pump.cycles] == [0.0, 1.0, 4.0, 5.0, 6.0]
    # while lost, the reopen is tried at every opportunity, never more often than reopen_every_s
    tries = [t for name, t in sim.pump.calls if name == "reopen"]
    assert tries[-1] == 4.0 and all(b - a_ >= 0.01 for a_, b in zip(tries, tries[1:]))


def test_serial_remote_control_refused_is_taken_again_before_the_next_cycle():
    def refuse(t, sim):
        if t == 3:
            sim.pump.refuse_remote = True
    samples = {k: [sample(float(k), bis=60.0)] for k in range(6)}
    sim = run_serial(samples, on_tick=refuse)
    records = sim.records
    commands = {r["t_s"]: r for r in records if r["kind"] == "command"}
    assert not commands[3.0]["ok"] and commands[3.0]["alarms"] == ["remote_refused"]
    assert [r["t_s"] for r in records if r["kind"] == "reinitialise" and r["ok"]] == [3.0]
    assert sim.pump.connects == 2
    assert [t for t, _ in sim.pump.cycles] == [0.0, 1.0, 2.0, 4.0, 5.0]
    assert decisions(records)[4.0]["alarms"] == ["remote_refused"]    # as the cycle at 3 left it
    assert (5.0, "alarm_cleared:remote_refused") in events(records)


def test_serial_frames_stopped_keep_alive_hold_and_fallback_on_the_timer():
    s = SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_max_mg_min=6.0)
    samples = {k: [sample(float(k), bis=70.0)] for k in range(3)}
    sim = run_serial(samples, supervisor_settings=s, until_s=14.5)
    assert sim.reason == "test over"
    # three cycles at 30 mg/min, then one on the timer at the fallback rate
    assert sim.pump.cycles == [(0.0, 30.0), (1.0, 30.0), (2.0, 30.0), (12.5, 6.0)]
    records = sim.records
    on_timer = [r for r in records if r["kind"] == "decision" and r.get("on_timer")]
    # the last sample at 2: on the timer at 2 + 1.5, then every period_s
    assert [r["t_s"] for r in on_timer] == [2.5 + k for k in range(1, 13)]
    first_hold = min(r["t_s"] for r in on_timer if r["rate_mg_min"] == 30.0 and "hold" in r["conditions"])
    first_fallback = min(r["t_s"] for r in on_timer if "fallback" in r["conditions"])
    assert first_hold == 7.5 and 7.0 <= first_hold < 8.0           # within a period of 2 + 5
    assert first_fallback == 12.5 and 12.0 <= first_fallback < 13.0  # within a period of 2 + 10
    command = [r for r in records if r["kind"] == "command"][-1]
    assert command["t_s"] == 12.5 and command["on_timer"] is True and command["ok"]
    # keep-alives 1 s apart throughout: in the cycles, then on their own timer
    assert sim.pump.keep_alives == [float(k) for k in range(15)]
    assert [r["t_s"] for r in records if r["kind"] == "keep_alive"] == [float(k) for k in range(3, 15)]


@pytest.mark.parametrize("period_s", [1.0, 0.75])
def test_serial_keep_alives_follow_the_drivers_timer_with_no_bis_at_all(period_s):
    # No monitor at all: the loop still keeps the pump in remote control, at the driver's
    # next_keepalive_s (1 s, or a quarter of a short watchdog), a period after connect on.
    sim = run_serial({}, until_s=10.0, keepalive_period_s=period_s)
    assert sim.reason == "test over"
    ka = sim.pump.keep_alives
    assert ka[0] == period_s and ka[-1] >= 10.0 - period_s
    assert all(b - a_ == period_s for a_, b in zip(ka, ka[1:]))
    records = sim.records
    d = decisions(records)
    assert sorted(d) == [1.5 + k for k in range(9)]
    assert all(r["on_timer"] and r["decision"] == "wait_bis" and r["rate_mg_min"] == 0.0 for r in d.values())
    assert sim.pump.cycles == [] and not any(r["kind"] == "command" for r in records)
    assert end_record(records)["counters"]["keep_alives"] == len(ka)


def test_serial_clock_restart_continues():
    samples = {k: [sample(100.0 + k)] for k in range(3)}
    samples.update({3: [sample(0.0)], 4: [sample(1.0)]})
    sim = run_serial(samples)
    assert [t for _, t in sim.alg.calls] == [100.0, 101.0, 102.0, 103.0, 104.0]
    records = sim.records
    assert [r["kind"] for r in records].count("bis_clock_reset") == 1
    assert [r["t_s"] for r in records if r["kind"] == "bis_clock_reset"] == [3.0]
    assert len(sim.pump.cycles) == 5


def test_serial_ends_when_nothing_is_heard_for_rig_gone_after_s():
    # BIS stops after 2 and the pump goes silent at 3: nothing is read on any channel
    def silence(t, sim):
        if t == 3:
            sim.pump.silent = True
    samples = {k: [sample(float(k))] for k in range(3)}
    sim = run_serial(samples, on_tick=silence, max_cycles=None, settings=LoopSettings(rig_gone_after_s=5.0))
    assert sim.reason.startswith("rig gone: nothing from any device") and "limit 5 s" in sim.reason
    assert sim.pump.last_reply_s == 2.0
    # the loop sees what its drivers read at its next pass (here the keep-alive at 3), so
    # within two periods of the limit
    assert 5.0 < sim.clock.now() - sim.pump.last_reply_s <= 5.0 + 2.0
    assert end_record(sim.records)["reason"] == sim.reason and sim.pump.closed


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


# --- start, restart, state file, anti-windup (issue 13) --------------------------------------

def _can_pump_at(sim, rate_mg_min=0.0, infusing=False, alarm_flags=0):
    sim.pump.info = FakePumpInfo(rate_actual_ml_h=rate_mg_min * 6.0, infusing=infusing, alarm_flags=alarm_flags)


def _alarms(records, state="raised"):
    return [(r["name"], r["priority"]) for r in records if r["kind"] == "alarm" and r["state"] == state]


def test_can_a_controller_that_finds_the_pump_infusing_starts_from_its_rate():
    # a restart: the pump delivers 26 mg/min; PID at BIS 53 would say about 7 mg/min
    from controller.pid import PID
    sim = make_can(World(ticks=10, samples={k: [sample(float(k), bis=53.0 + 0.1 * k)] for k in range(10)}),
                   algorithm=PID())
    _can_pump_at(sim, 26.0, infusing=True)
    sim.run()
    first = sim.pump.commands[0][1]
    assert abs(first - 26.0) <= 0.01 * 10 / 60           # one quantum of 0.01 ml/h at 10 mg/ml
    assert [r for r in sim.records if r["kind"] == "track"][0]["reason"] == "bumpless"
    track = [r for r in sim.records if r["kind"] == "track"][0]
    assert track["algorithm_rate_mg_min"] < 10.0           # what a fresh PID would have sent
    rates = [rate for _, rate in sim.pump.commands]
    assert all(abs(b - a_) < 2.0 for a_, b in zip(rates, rates[1:]))   # and it moves on from there


def test_can_a_pump_idle_at_zero_is_a_new_anaesthetic_not_tracked():
    sim = run_can(World(ticks=5, samples=every_tick(5)))
    assert sim.pump.commands[0][1] == 20.0                  # the algorithm's own first rate
    assert sim.alg.tracked == [] and not [r for r in sim.records if r["kind"] == "track"]


def test_can_a_stopped_pump_without_state_asks_for_manual_control_and_stays_at_zero(capsys):
    world = World(ticks=20, samples=every_tick(20))
    sim = make_can(world)
    _can_pump_at(sim, 0.0, infusing=False, alarm_flags=int(pp.Alarm.COMMS_LOST))
    sim.run()
    assert all(rate == 0.0 for _, rate in sim.pump.commands)
    assert ("manual_control", "high") in _alarms(sim.records)
    assert sim.alg.calls == []                               # nothing fed: no guess
    assert "alarm high manual_control raised" in capsys.readouterr().err


def test_can_a_stopped_pump_is_restarted_at_resume_rate_once_its_alarm_is_cleared():
    world = World(ticks=12, samples=every_tick(12), alarm_flags={0: int(pp.Alarm.COMMS_LOST), 3: 0})
    sim = make_can(world, resume_rate_mg_min=12.0)
    _can_pump_at(sim, 0.0, infusing=False, alarm_flags=int(pp.Alarm.COMMS_LOST))
    sim.run()
    rates = dict(sim.pump.commands)
    assert [rates[k] for k in range(3)] == [0.0, 0.0, 0.0]   # comms_lost: acknowledged first
    assert rates[3] == 12.0                                   # then the given rate, bumpless
    assert sim.pump.acks and sim.alg.tracked[0] == 12.0
    assert ("infusion_restarted", "medium") in _alarms(sim.records)


def test_the_state_file_carries_a_restart_and_a_corrupt_one_is_said_and_ignored(tmp_path):
    from controller.pid import PID
    from controller.state_file import StateFile
    path = tmp_path / "state.json"
    samples = {k: [sample(float(k), bis=70.0 - 0.5 * k)] for k in range(20)}
    first = make_can(World(ticks=20, samples=samples), algorithm=PID(), state_file=StateFile(path))
    first.run()
    saved = json.loads(path.read_text())
    assert saved["algorithm"] == "pid" and saved["supervisor_state"]["bis_state"] == "ok"
    assert saved["algorithm_state"]["integral"] == pytest.approx(first.alg.integral, abs=0.2)
    # a new process 10 s later, its clock at 0 (the file says when, on that clock)
    path.write_text(json.dumps({**saved, "t_s": -10.0}))
    err = io.StringIO()
    second = make_can(World(ticks=3, samples={k: [sample(float(k), bis=60.0)] for k in range(3)}),
                      algorithm=PID(), state_file=StateFile(path), alarm_stream=err)
    _can_pump_at(second, first.pump.commands[-1][1], infusing=True)
    second.run()
    state = next(r for r in second.records if r["kind"] == "state")
    assert state["taken"] and "taken over" in err.getvalue()
    assert second.alg.derivative == pytest.approx(saved["algorithm_state"]["derivative"], abs=5.0)
    # corrupt: random bytes, then another algorithm's state
    for content, words in ((bytes(range(256)), "unreadable"), (b'{"format": "tiva-hil-con', "not JSON"),
                           (path.read_text().replace('"pid"', '"amcnfc"', 1).encode(), "algorithm 'amcnfc'")):
        path.write_bytes(content)
        err = io.StringIO()
        third = make_can(World(ticks=2, samples=every_tick(2)), state_file=StateFile(path), alarm_stream=err)
        assert third.run().reason == "max_cycles"
        state = next(r for r in third.records if r["kind"] == "state")
        assert not state["taken"] and words in state["message"] and words in err.getvalue()


def test_anti_windup_the_algorithm_is_told_the_capped_rate():
    # the supervisor caps at 20 mg/min where the PID would give 50: its integral follows what
    # was delivered, so when BIS falls the rate comes down at once, not after unwinding
    from controller.pid import PID
    samples = {k: [sample(float(k), bis=80.0 if k < 30 else 45.0)] for k in range(40)}
    sim = run_can(World(ticks=40, samples=samples), algorithm=PID(),
                  supervisor_settings=SupervisorSettings(rate_max_mg_min=20.0, fallback_max_mg_min=10.0))
    tracked = [r for r in sim.records if r["kind"] == "track"]
    assert tracked and all(r["reason"] == "delivered" and r["delivered_mg_min"] == 20.0 for r in tracked)
    rates = dict(sim.pump.commands)
    assert all(rates[k] == 20.0 for k in range(1, 30))
    assert rates[31] < 5.0                     # BIS below target: the rate drops at once
