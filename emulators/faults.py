"""Fault injection: faults on the wires (in the links, in front of a port or
bus, so device code stays as it is) and in the devices, on a timeline in
simulation time, and triggered at run time.

    timeline = FaultTimeline(events, seed=events_seed, log=rig.event,
                             bis_model=rig.bis_model, pump=rig.pump)
    port = timeline.wrap_port("bis", PtyPort(...))    # what the BIS face gets
    bus = timeline.wrap_bus(rig_bus)                  # what the CAN pump face gets
    timeline.bind_faces(bis=bis_face, pump=serial_face, can=can_face)
    control = timeline.open_control()                 # UDP on 127.0.0.1, a face of the rig
    ...
    timeline.tick(t_s)                # every tick, first: faults start and end, held bytes go out
    sample = timeline.measured(sample)                # noise bursts on the measured BIS
    while timeline.waiting(): serve the ports         # controller_kill: the session acts
    timeline.finish(t_s)              # the end of the run: faults still active are ended

## Kinds (FAULT_KINDS: the parameter schema, which tools/scenario.py uses too)

| kind | acts on | start / end |
|---|---|---|
| bis_unplugged | the BIS port | silent: nothing passes either way / the cable is back |
| bis_monitor_killed | the BIS monitor | its port closes and its path goes (the daemon died: the host's reads fail) / a new port at the same path, the monitor's output off until the host asks again (it was restarted) |
| bis_stale | the BIS monitor's face | its output buffer freezes (`freeze_output`): each sample due, at the usual pace (binary 1 s, ASCII ascii_period_s), goes out as the exact bytes of the last sample frame sent before the start (payload, frame and payload sequence numbers, ASCII TIME), replies to the host are held back / `thaw_output`: fresh frames, their sequence numbers and TIME as if the monitor had counted all along (emulators/bis_monitor.py) |
| sensor_off, lead_off | the BIS monitor model | `set_sensor_off`, `set_lead_off` (channel 1) on / off |
| artifact | the BIS monitor model | `set_artifact(sqi_pct)` / `set_artifact(False)` |
| noise_burst | the measured BIS | + N(0, std_bis) each second (seeded), clipped to [0, 100] |
| serial_corruption | port bis or pump | each byte, either way, XORed with a random non-zero byte with probability rate |
| serial_loss | port bis or pump | each byte, either way, dropped with probability rate |
| can_frame_loss | the pump's CAN drop cable | each frame, either way, lost with probability rate |
| can_delay | the pump's CAN drop cable | frames held delay_ms |
| latency | link bis, pump or can | bytes / frames held delay_ms + U(0, jitter_ms), either way |
| pump_power_loss | the pump | CAN face `power_loss()` / `power_on(t_s)` (boot-up, PRE-OPERATIONAL, alarms reported again); serial face: the model's `power_loss()` / `power_on()` |
| occlusion | the pump model | `set_occlusion(True)` / `set_occlusion(False)`, then the nurse acknowledges the alarm once the pressure has fallen |
| syringe_empty | the pump model | `set_remaining_ml(0)` (one-off) |
| syringe_volume | the pump model | `set_remaining_ml(volume_ml)` (one-off) |
| controller_kill | the session (tools/session.py) | the rig logs it and waits (serving its ports, clock held) until the session has killed the controller and says `continue`; at `restart_after_s` the same for the restart |

A fault scheduled at t_s starts at the first tick at or after t_s and ends
at the first tick at or after t_s + duration_s (tick resolution, 1 s); the
event log gets `fault_start` and `fault_end` (source "faults", with `fault`
the kind, `id`, `params`, `origin` scenario or runtime, and at the end what
the fault did: bytes and frames dropped, corrupted, held). Scenario events
have ids e0, e1, ... in the scenario's (time) order; run-time ones r1, r2, ...
A fault on a link or device the rig does not have is skipped (`fault_skipped`).

## Latency in simulation time

The links hold bytes and frames in simulation time, never on the wall clock
(a lockstep run stays deterministic): what enters a link at simulation time
t with delay d is released at the first tick boundary at or after t + d,
where the timeline releases everything due (device to host: written to the
port or bus; host to device: handed to the face at once, `face.service`).
Within a tick the rig's simulation time does not move, so a delay is whole
ticks: 1 to 1000 ms hold for one tick, 1001 to 2000 ms for two, and so on
(rounded up: a fault is never weaker than asked). Jitter draws U(0, jitter_ms)
per write or frame (seeded); a link keeps its order (a later byte never
overtakes an earlier one: release = max(its own, the previous one's)), so
the backlog drains in a bunch when the latency ends. The same holds in
realtime (tick resolution).

A device writing into a held line is told its bytes went out (a UART does
not know the cable); a write that nothing of passes (unplugged, all bytes
dropped) returns 0: nothing reached the host (the clock's barrier counts only
bytes that reached the port).

## Seeds and counts

Every fault draws from its own generators, seeded by (events_seed, fault id,
direction), so adding a fault never changes the bytes another one hits.
FaultyPort.counts / FaultyBus.counts count per link; each fault counts what
it did, written in its `fault_end`.

## Run-time control (ControlEndpoint)

UDP on 127.0.0.1 (the endpoints file names it: `"control": {"host", "port"}`),
one JSON object per line of a datagram:
    {"kind": "sensor_off", "params": {"duration_s": 30}}
        -> {"ok": true, "id": "r1", "starts": "next tick"}
    {"command": "status"}   -> {"ok": true, "t_s": ..., "active": [...], "queued": [...]}
    {"command": "continue"} -> the session's word after a controller kill or restart
Faults are validated exactly as the scenario's events (`validate_fault`), and
a refused one is answered `{"ok": false, "error": "..."}` naming the field and
the accepted values (and logged as `fault_refused`). They start at the next
tick. `send_control(address, message)` is the client (`hil fault`).
"""
from __future__ import annotations

import json
import math
import random
import socket
import time
from collections import deque
from dataclasses import dataclass, field, replace

import can

from emulators.canbus_local import frame_sender
from emulators.pump_model import Alarm
from protocol.asena import RATE_MAX_BY_SYRINGE_ML

MAX_FAULT_DURATION_S = 48 * 3600.0
SERIAL_PORTS = ("bis", "pump")
LINKS = ("bis", "pump", "can")
WAIT_LIMIT_S = 30.0           # wall: how long the clock waits for the session (controller_kill)
CONTROL_MAX_DATAGRAM = 65536
NURSE_ACK_TRIES = 30          # ticks the nurse keeps trying to acknowledge an occlusion after it ends
_EPS_S = 1e-9


class FaultError(ValueError):
    """A fault that cannot be injected: the message names the field and what is accepted."""


# --- the schema -------------------------------------------------------------------------

@dataclass(frozen=True)
class Param:
    kind: str                    # "float" | "choice"
    low: float | None = None
    high: float | None = None
    low_open: bool = False       # low itself refused
    choices: tuple[str, ...] = ()
    required: bool = True
    note: str = ""


def _duration():
    return Param("float", 0.0, MAX_FAULT_DURATION_S, low_open=True, note="s")


def _rate():
    return Param("float", 0.0, 1.0, low_open=True, note="fraction of bytes/frames")


# kind -> {parameter: Param}, in the order the scenario writer emits them
FAULT_KINDS: dict[str, dict[str, Param]] = {
    "bis_unplugged": {"duration_s": _duration()},
    "bis_monitor_killed": {"duration_s": _duration()},
    "bis_stale": {"duration_s": _duration()},
    "sensor_off": {"duration_s": _duration()},
    "lead_off": {"duration_s": _duration()},
    "artifact": {"duration_s": _duration(), "sqi_pct": Param("float", 0.0, 100.0)},
    "noise_burst": {"duration_s": _duration(), "std_bis": Param("float", 0.0, 50.0, low_open=True)},
    "serial_corruption": {"port": Param("choice", choices=SERIAL_PORTS), "rate": _rate(),
                          "duration_s": _duration()},
    "serial_loss": {"port": Param("choice", choices=SERIAL_PORTS), "rate": _rate(),
                    "duration_s": _duration()},
    "can_frame_loss": {"rate": _rate(), "duration_s": _duration()},
    "can_delay": {"delay_ms": Param("float", 0.0, 60000.0, low_open=True), "duration_s": _duration()},
    "latency": {"link": Param("choice", choices=LINKS),
                "delay_ms": Param("float", 0.0, 60000.0),
                "jitter_ms": Param("float", 0.0, 60000.0, required=False),
                "duration_s": _duration()},
    "pump_power_loss": {"duration_s": _duration()},
    "occlusion": {"duration_s": _duration()},
    "syringe_empty": {},
    "syringe_volume": {"volume_ml": Param("float", 0.0, float(max(RATE_MAX_BY_SYRINGE_ML)))},
    "controller_kill": {"restart_after_s": Param("float", 0.0, MAX_FAULT_DURATION_S, low_open=True,
                                                 required=False, note="omitted: not restarted"),
                        "state_file": Param("choice", choices=("kept", "deleted", "truncated"),
                                            required=False,
                                            note="the controller's state file before the restart: kept "
                                                 "(default), deleted, or cut to half its bytes")},
}
CAN_ONLY_KINDS = ("can_frame_loss", "can_delay")     # need the CAN pump face
BIS_KINDS = ("bis_unplugged", "bis_monitor_killed", "bis_stale", "sensor_off", "lead_off", "artifact",
             "noise_burst")
BIS_LINE_KINDS = ("bis_unplugged", "bis_monitor_killed", "bis_stale")   # need the BIS monitor's line
PUMP_KINDS = ("pump_power_loss", "occlusion", "syringe_empty", "syringe_volume")


def fault_link(kind: str, params: dict) -> str | None:
    """The wire a fault needs (bis, pump = the Asena line, can), None for device faults."""
    if kind in CAN_ONLY_KINDS:
        return "can"
    if kind in BIS_LINE_KINDS:
        return "bis"
    return params.get("port") or params.get("link")


def describe_params(kind: str) -> str:
    params = FAULT_KINDS[kind]
    if not params:
        return "no parameters"
    parts = []
    for name, p in params.items():
        if p.kind == "choice":
            what = ", ".join(f'"{c}"' for c in p.choices)
        else:
            what = f"a number {'>' if p.low_open else '>='} {p.low:g} and <= {p.high:g}"
        extra = (f", {p.note}" if p.note else "") + ("" if p.required else ", optional")
        parts.append(f"{name} ({what}{extra})")
    return ", ".join(parts)


def validate_fault(kind, params=None, *, links=None, syringe_ml: float | None = None
                   ) -> tuple[tuple[str, object], ...]:
    """Check a fault as the scenario's events are checked; return its parameters in
    FAULT_KINDS order as (name, value) pairs. `links`: the wires present (None: any).
    Raises FaultError naming the field and the accepted values."""
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        raise FaultError(f"kind: must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    params = {} if params is None else params
    if not isinstance(params, dict):
        raise FaultError(f"params: must be an object of {kind}'s parameters, got {params!r}")
    schema = FAULT_KINDS[kind]
    for name in params:
        if name not in schema:
            raise FaultError(f"params.{name}: unknown; {kind} takes {describe_params(kind)}")
    out = []
    for name, p in schema.items():
        if name not in params or params[name] is None:
            if p.required:
                raise FaultError(f"params.{name}: missing; {kind} takes {describe_params(kind)}")
            continue
        value = params[name]
        if p.kind == "choice":
            if value not in p.choices or isinstance(value, bool):
                raise FaultError(f"params.{name}: must be one of "
                                 f"{', '.join(repr(c) for c in p.choices)}, got {value!r}")
        else:
            ok = (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                  and (value > p.low if p.low_open else value >= p.low) and value <= p.high)
            if not ok:
                raise FaultError(f"params.{name}: must be a number {'>' if p.low_open else '>='} "
                                 f"{p.low:g} and <= {p.high:g}, got {value!r}")
            value = float(value)
        out.append((name, value))
    values = dict(out)
    link = fault_link(kind, values)
    if links is not None and link is not None and link not in links:
        field_name = "kind" if kind in CAN_ONLY_KINDS or kind in BIS_LINE_KINDS else (
            "params.port" if "port" in values else "params.link")
        raise FaultError(f"{field_name}: the rig has no {link!r} link (it has: "
                         f"{', '.join(links) or 'none'})")
    if kind == "syringe_volume" and syringe_ml is not None and values["volume_ml"] > syringe_ml:
        raise FaultError(f"params.volume_ml: must be at most the syringe's {syringe_ml:g} ml, "
                         f"got {values['volume_ml']:g}")
    return tuple(out)


def validate_schedule(events, syringe_ml: float | None = None) -> list[Fault]:
    """A fault timeline as the rig gets it: (t_s, kind, params) with params a mapping or
    (name, value) pairs. Returns the faults (ids e0, e1, ... in the given order),
    sorted by time; FaultError names the event and the field."""
    faults = []
    for i, event in enumerate(events):
        try:
            t_s, kind, params = event
        except (TypeError, ValueError):
            raise FaultError(f"events[{i}]: must be (t_s, kind, params), got {event!r}") from None
        if isinstance(t_s, bool) or not (isinstance(t_s, (int, float)) and math.isfinite(t_s) and t_s >= 0):
            raise FaultError(f"events[{i}].t_s: must be a time >= 0 s, got {t_s!r}")
        try:
            checked = validate_fault(kind, dict(params), syringe_ml=syringe_ml)
        except (FaultError, TypeError, ValueError) as error:
            raise FaultError(f"events[{i}]: {error}") from None
        faults.append(Fault(f"e{i}", kind, checked, float(t_s)))
    return sorted(faults, key=lambda f: f.t_s)


# --- wire effects -------------------------------------------------------------------------

@dataclass
class LinkEffect:
    """One fault acting on a link: silent, loss, corruption or delay."""

    fault_id: str
    action: str                       # "silent" | "loss" | "corruption" | "delay"
    rate: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    seed: str = ""
    counts: dict = field(default_factory=dict)

    def __post_init__(self):
        self.rng = {"tx": random.Random(f"{self.seed}/tx"), "rx": random.Random(f"{self.seed}/rx")}

    def count(self, what: str, n: int = 1) -> None:
        if n:
            self.counts[what] = self.counts.get(what, 0) + n

    def delay_s(self, direction: str) -> float:
        jitter = self.rng[direction].uniform(0.0, self.jitter_ms) if self.jitter_ms > 0 else 0.0
        return (self.delay_ms + jitter) / 1000.0


class _Link:
    """What FaultyPort and FaultyBus share: the active effects, the clock, the counts."""

    unit = "bytes"

    def __init__(self, name: str, clock):
        self.name = name
        self._clock = clock
        self.effects: list[LinkEffect] = []
        self.counts: dict[str, int] = {}
        self._queues = {"tx": deque(), "rx": deque()}   # (release_s, item), release non-decreasing

    def add(self, effect: LinkEffect) -> None:
        self.effects.append(effect)

    def remove(self, effect: LinkEffect) -> None:
        if effect in self.effects:
            self.effects.remove(effect)

    def _count(self, what: str, n: int = 1) -> None:
        if n:
            self.counts[what] = self.counts.get(what, 0) + n

    @property
    def silent(self) -> bool:
        return any(e.action == "silent" for e in self.effects)

    def _delay_s(self, direction: str) -> tuple[float, list[LinkEffect]]:
        delays = [e for e in self.effects if e.action == "delay"]
        return sum(e.delay_s(direction) for e in delays), delays

    def _hold(self, direction: str, item, size: int) -> bool:
        """Queue item if a delay is active or older items wait; True if queued."""
        queue = self._queues[direction]
        if not self.effects and not queue:
            return False                  # the usual case: no fault on this link
        delay, effects = self._delay_s(direction)
        now = self._clock()
        if delay <= 0 and (not queue or queue[-1][0] <= now + _EPS_S):
            return False                  # nothing waits: it goes now (callers keep due items first)
        release = now + delay
        if queue and queue[-1][0] > release:
            release = queue[-1][0]        # a link keeps its order
        queue.append((release, item))
        if release > now + _EPS_S:
            self._count(f"{direction}_{self.unit}_delayed", size)
            for e in effects:
                e.count(f"{direction}_{self.unit}_delayed", size)
        return True

    def _due(self, direction: str) -> list:
        queue = self._queues[direction]
        if not queue:
            return []                     # the usual case (every port, every tick)
        now = self._clock()
        out = []
        while queue and queue[0][0] <= now + _EPS_S:
            out.append(queue.popleft()[1])
        return out

    def rx_due(self) -> bool:
        queue = self._queues["rx"]
        return bool(queue) and queue[0][0] <= self._clock() + _EPS_S

    @property
    def held(self) -> dict[str, int]:
        return {d: len(q) for d, q in self._queues.items()}


class FaultyPort(_Link):
    """A PtyPort (or anything with its interface) with faults in front of it.

    The faces use it as the port itself: `write`, `read_available`/`read`,
    `fileno`, `service`, `close`, `attached`; anything else goes to the port.
    `write` (device to host) and `read_available` (host to device) pass
    through the active effects: silent (nothing passes), loss, corruption
    (per byte, seeded), then delay (held in simulation time; `flush` at
    the tick boundary writes what is due). `counts`: tx_bytes, rx_bytes,
    {tx,rx}_bytes_{silenced,dropped,corrupted,delayed}.
    """

    def __init__(self, port, name: str = "port", clock=lambda: 0.0):
        super().__init__(name, clock)
        self.port = port

    def __getattr__(self, name):          # stats, link_path, slave_path, pending_bytes, ...
        return getattr(self.port, name)

    def _through(self, data: bytes, direction: str) -> bytes:
        if not self.effects:
            return data
        n = len(data)
        for effect in self.effects:
            if effect.action == "silent":
                self._count(f"{direction}_bytes_silenced", n)
                effect.count(f"{direction}_bytes_silenced", n)
                return b""
        out = bytearray(data)
        for effect in self.effects:
            if effect.action not in ("loss", "corruption") or not out:
                continue
            rng = effect.rng[direction]
            if effect.action == "loss":
                kept = bytearray(b for b in out if rng.random() >= effect.rate)
                lost = len(out) - len(kept)
                out = kept
                self._count(f"{direction}_bytes_dropped", lost)
                effect.count(f"{direction}_bytes_dropped", lost)
            else:
                hits = 0
                for i in range(len(out)):
                    if rng.random() < effect.rate:
                        out[i] ^= rng.randrange(1, 256)
                        hits += 1
                self._count(f"{direction}_bytes_corrupted", hits)
                effect.count(f"{direction}_bytes_corrupted", hits)
        return bytes(out)

    # -- device to host ------------------------------------------------------------------
    def write(self, data) -> int:
        data = bytes(data)
        if not data:
            return 0
        self._count("tx_bytes", len(data))
        if not self.effects and not self._queues["tx"]:
            return len(data) if self.port.write(data) > 0 else 0   # no fault: what the rest does
        self.flush()
        out = self._through(data, "tx")
        if not out:
            return 0
        if self._hold("tx", out, len(out)):
            return len(data)
        return len(data) if self.port.write(out) > 0 else 0

    def flush(self) -> None:
        """Write out what is due (the rig's timeline calls it at every tick)."""
        for chunk in self._due("tx"):
            self.port.write(chunk)

    # -- host to device ------------------------------------------------------------------
    def read_available(self, max_bytes: int = 65536) -> bytes:
        data = self.port.read_available(max_bytes)
        if data:
            self._count("rx_bytes", len(data))
            data = self._through(data, "rx")
            if data and self._hold("rx", data, len(data)):
                data = b""
        due = self._due("rx")
        return b"".join(due) + data if due else data

    read = read_available

    def service(self) -> None:
        self.flush()
        self.port.service()

    def fileno(self) -> int:
        return self.port.fileno()

    @property
    def attached(self):
        return getattr(self.port, "attached", None)

    def close(self) -> None:
        self.port.close()


class FaultyBus(_Link):
    """A python-can bus with faults in front of it: the pump node's drop cable.

    The CAN pump face gets it instead of the rig's bus (the rig's own SYNC and
    TIME go out on the bus itself). `send` and `recv` pass through loss (per
    frame, seeded) and delay (simulation time; `flush` at the tick boundary
    sends what is due). `counts`: tx_frames, rx_frames,
    {tx,rx}_frames_{silenced,lost,delayed}. `shutdown` does nothing: the rig
    owns the bus.
    """

    unit = "frames"

    def __init__(self, bus, clock=lambda: 0.0, name: str = "can"):
        super().__init__(name, clock)
        self.bus = bus
        self._send_frame = frame_sender(bus)

    def __getattr__(self, name):          # fileno, channel_info, the socketcand socket, ...
        return getattr(self.bus, name)

    def _lost(self, direction: str) -> bool:
        for effect in self.effects:
            if effect.action == "silent":
                self._count(f"{direction}_frames_silenced")
                effect.count(f"{direction}_frames_silenced")
                return True
        lost = False
        for effect in self.effects:       # every effect draws, so its stream stays its own
            if effect.action == "loss" and effect.rng[direction].random() < effect.rate:
                effect.count(f"{direction}_frames_lost")
                lost = True
        if lost:
            self._count(f"{direction}_frames_lost")
        return lost

    def send(self, msg, timeout=None) -> None:
        self._count("tx_frames")
        self.flush()
        if self._lost("tx"):
            return
        if not self._hold("tx", msg, 1):
            self.bus.send(msg, timeout)

    def send_frame(self, can_id: int, data: bytes) -> None:
        """send(can.Message(arbitration_id=can_id, data=data)) of an 11-bit data frame. While no
        fault acts and nothing is held (the usual case) it goes straight on with no Message
        built, as send would pass it; else it takes send's path (a held frame is a Message)."""
        if self.effects or self._queues["tx"]:
            self.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            return
        self._count("tx_frames")
        self._send_frame(can_id, data)

    def flush(self) -> None:
        for msg in self._due("tx"):
            self.bus.send(msg)

    def _take(self, msg) -> None:
        self._count("rx_frames")
        if self._lost("rx"):
            return
        if not self._hold("rx", msg, 1):
            self._queues["rx"].append((self._clock(), msg))   # due now, behind what is due

    def recv(self, timeout=None):
        queue = self._queues["rx"]
        if not self.effects and not queue:
            msg = self.bus.recv(timeout=timeout)
            if msg is not None:
                self._count("rx_frames")
            return msg
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                break
            self._take(msg)
        if not queue and timeout != 0:
            msg = self.bus.recv(timeout=timeout)
            if msg is not None:
                self._take(msg)
        if queue and queue[0][0] <= self._clock() + _EPS_S:
            return queue.popleft()[1]
        return None

    def shutdown(self) -> None:
        pass


# --- faults on the timeline ------------------------------------------------------------

@dataclass
class Fault:
    id: str
    kind: str
    params: tuple[tuple[str, object], ...]
    t_s: float                          # scheduled start (scenario) or submission time (runtime)
    origin: str = "scenario"
    started_t_s: float | None = None
    end_s: float | None = None          # when it ends (set at start); None: one-off or open-ended
    effects: list = field(default_factory=list)
    state: dict = field(default_factory=dict)

    def param(self, name, default=None):
        return dict(self.params).get(name, default)

    def record(self) -> dict:
        return {"fault": self.kind, "id": self.id, "params": dict(self.params), "origin": self.origin}


class FaultTimeline:
    """Starts and ends faults at tick boundaries; see the module docstring.

    events: (t_s, kind, params) with params a mapping or (name, value) pairs,
    checked with validate_fault (FaultError, before anything opens).
    log(kind, source, **fields): the rig's event log (simulation time is the rig's).
    """

    def __init__(self, events=(), *, seed: int = 0, log=None, bis_model=None, pump=None,
                 wait_limit_s: float = WAIT_LIMIT_S):
        self.seed = seed
        self._log = log or (lambda kind, source, **fields: None)
        self.bis_model = bis_model
        self.pump = pump
        self.wait_limit_s = wait_limit_s
        self.t_s = 0.0
        self.ports: dict[str, FaultyPort] = {}
        self.bus: FaultyBus | None = None
        self.faces: dict[str, object] = {}
        self.control: ControlEndpoint | None = None
        syringe_ml = pump.config.syringe_ml if pump is not None else None
        self._scheduled: list[Fault] = validate_schedule(events, syringe_ml)
        self._queued: list[Fault] = []       # run-time faults, started at the next tick
        self.active: list[Fault] = []
        self._runtime_count = 0
        self._wait: dict | None = None       # controller_kill: waiting for the session
        self._nurse: list[Fault] = []        # occlusions ended, alarm to acknowledge
        self._monitor = None                 # (kill, revive) from the rig: bis_monitor_killed
        self.stats = {"started": 0, "ended": 0, "skipped": 0, "refused": 0}

    # -- set-up: links and faces ---------------------------------------------------------
    def _clock(self) -> float:
        return self.t_s

    def wrap_port(self, name: str, port) -> FaultyPort:
        faulty = FaultyPort(port, name, self._clock)
        self.ports[name] = faulty
        return faulty

    def wrap_bus(self, bus) -> FaultyBus:
        self.bus = FaultyBus(bus, self._clock)
        return self.bus

    def bind_monitor(self, kill, revive) -> None:
        """The rig's hands for bis_monitor_killed: kill() closes the BIS monitor's port (the
        daemon died), revive() opens a new one at the same path (it was started again)."""
        self._monitor = (kill, revive)

    def bind_faces(self, bis=None, pump=None, can=None) -> None:
        """The faces behind the links: `bis` and `pump` (Asena) are serviced when held
        host input falls due; `can` is the CANopen face (power loss and boot-up)."""
        self.faces = {name: face for name, face in (("bis", bis), ("pump", pump), ("can", can))
                      if face is not None}

    @property
    def links(self) -> tuple[str, ...]:
        names = [n for n in ("bis", "pump") if n in self.ports]
        if self.bus is not None:
            names.append("can")
        return tuple(names)

    def open_control(self, host: str = "127.0.0.1", port: int = 0) -> ControlEndpoint:
        self.control = ControlEndpoint(self, host, port)
        return self.control

    # -- the tick --------------------------------------------------------------------------
    def tick(self, t_s: float) -> None:
        """At the start of tick t_s: end what is due, start what is due, release held data."""
        self.t_s = t_s
        for fault in [f for f in self.active if f.end_s is not None and f.end_s <= t_s + _EPS_S]:
            self._end(fault)
        while self._scheduled and self._scheduled[0].t_s <= t_s + _EPS_S:
            self._start(self._scheduled.pop(0))
        queued, self._queued = self._queued, []
        for fault in queued:
            self._start(fault)
        self._nurse_round()
        for name, port in self.ports.items():
            port.flush()
            face = self.faces.get(name)
            if face is not None and port.rx_due():
                face.service(t_s)
        if self.bus is not None:
            self.bus.flush()

    def measured(self, sample):
        """The patient's sample with the active noise bursts on its measured BIS."""
        bursts = [f for f in self.active if f.kind == "noise_burst"]
        if not bursts or not isinstance(sample.bis_measured, (int, float)):
            return sample
        bis = sample.bis_measured
        for fault in bursts:
            noise = fault.state["rng"].gauss(0.0, fault.param("std_bis"))
            fault.state["samples"] = fault.state.get("samples", 0) + 1
            bis += noise
        return replace(sample, bis_measured=min(100.0, max(0.0, bis)))

    def waiting(self) -> bool:
        """True while the clock must wait for the session (controller_kill); the rig
        keeps serving its ports meanwhile. Gives up after wait_limit_s of wall clock."""
        if self._wait is None:
            return False
        if time.monotonic() > self._wait["deadline"]:
            self._log("fault_wait_timeout", "faults", fault="controller_kill", id=self._wait["id"],
                      waiting_for=self._wait["for"], waited_s=self.wait_limit_s)
            self._wait = None
            return False
        return True

    @property
    def waiting_for(self) -> str | None:
        """What the clock waits for: "controller_killed", "controller_restarted" or None."""
        return self._wait["for"] if self._wait is not None else None

    def resume(self, by: str = "session") -> bool:
        """The session's `continue` (or the rig's, `by`); False if nothing was waiting."""
        if self._wait is None:
            return False
        self._log("session_continue", "faults", fault="controller_kill", id=self._wait["id"],
                  waited_for=self._wait["for"], by=by,
                  waited_s=round(time.monotonic() - self._wait["since"], 3))
        self._wait = None
        return True

    def finish(self, t_s: float | None = None) -> None:
        """End every fault still active (the run is over)."""
        if t_s is not None:
            self.t_s = t_s
        for fault in list(self.active):
            self._end(fault, ended_by="run_end")

    # -- run time --------------------------------------------------------------------------
    def submit(self, kind, params=None) -> str:
        """A run-time fault, started at the next tick; returns its id (FaultError if refused)."""
        syringe_ml = self.pump.config.syringe_ml if self.pump is not None else None
        try:
            checked = validate_fault(kind, params, links=self.links, syringe_ml=syringe_ml)
            self._check_device(kind)
        except FaultError as error:
            self.stats["refused"] += 1
            self._log("fault_refused", "faults", fault=str(kind)[:64], error=str(error))
            raise
        self._runtime_count += 1
        fault = Fault(f"r{self._runtime_count}", kind, checked, self.t_s, origin="runtime")
        self._queued.append(fault)
        return fault.id

    def status(self) -> dict:
        def brief(f: Fault) -> dict:
            return {**f.record(), "started_t_s": f.started_t_s, "end_s": f.end_s}
        return {"t_s": self.t_s, "active": [brief(f) for f in self.active],
                "queued": [f.record() for f in self._queued],
                "scheduled": len(self._scheduled), "waiting": self._wait is not None,
                "links": list(self.links)}

    def _check_device(self, kind: str) -> None:
        if kind in BIS_KINDS and kind != "bis_unplugged" and self.bis_model is None:
            raise FaultError(f"kind: {kind} needs the BIS monitor, which this rig does not run")
        if kind == "bis_monitor_killed" and self._monitor is None:
            raise FaultError(f"kind: {kind} needs a rig that can restart its BIS monitor")
        if kind == "bis_stale" and self.faces.get("bis") is None:
            raise FaultError(f"kind: {kind} needs the BIS monitor's face, which this rig does not run "
                             f"(or not now: its monitor is down)")
        if kind in PUMP_KINDS and (self.pump is None or not self.faces.keys() & {"pump", "can"}):
            raise FaultError(f"kind: {kind} needs a pump face, which this rig does not run")

    # -- start and end -----------------------------------------------------------------------
    def _start(self, fault: Fault) -> None:
        link = fault_link(fault.kind, dict(fault.params))
        missing = None
        if link is not None and link not in self.links:
            missing = f"no {link!r} link in this rig (it has: {', '.join(self.links) or 'none'})"
        else:
            try:
                self._check_device(fault.kind)
            except FaultError as error:
                missing = str(error)
        if missing:
            self.stats["skipped"] += 1
            self._log("fault_skipped", "faults", **fault.record(), reason=missing)
            return
        fault.started_t_s = self.t_s
        duration = fault.param("duration_s")
        if fault.kind == "controller_kill":
            duration = fault.param("restart_after_s")
        fault.end_s = None if duration is None else self.t_s + duration
        extra = {} if fault.origin != "scenario" or fault.t_s == self.t_s else {"scheduled_t_s": fault.t_s}
        self._log("fault_start", "faults", **fault.record(), end_s=fault.end_s, **extra)
        self.stats["started"] += 1
        getattr(self, f"_start_{fault.kind}")(fault)
        if fault.end_s is not None:
            self.active.append(fault)

    def _end(self, fault: Fault, ended_by: str = "duration") -> None:
        self.active.remove(fault)
        for link, effect in fault.effects:
            link.remove(effect)
        end = getattr(self, f"_end_{fault.kind}", None)
        if end is not None and ended_by == "duration":
            end(fault)
        counts = {}
        for _, effect in fault.effects:
            for key, n in effect.counts.items():
                counts[key] = counts.get(key, 0) + n
        counts.update(fault.state.get("counts", {}))
        if "samples" in fault.state:
            counts["samples"] = fault.state["samples"]
        self._log("fault_end", "faults", **fault.record(), started_t_s=fault.started_t_s,
                  counts=counts, **({} if ended_by == "duration" else {"ended_by": ended_by}))
        self.stats["ended"] += 1

    def _effect(self, fault: Fault, link: _Link, action: str, **values) -> None:
        effect = LinkEffect(fault.id, action, seed=f"{self.seed}/{fault.id}/{fault.kind}", **values)
        link.add(effect)
        fault.effects.append((link, effect))

    def _link(self, name: str) -> _Link:
        return self.bus if name == "can" else self.ports[name]

    # BIS
    def _start_bis_unplugged(self, fault):
        self._effect(fault, self.ports["bis"], "silent")

    def _start_bis_monitor_killed(self, fault):
        self._monitor[0]()

    def _end_bis_monitor_killed(self, fault):
        self._monitor[1]()

    def _start_bis_stale(self, fault):
        # the face counts what the frozen buffer did into this dict (fault_end's counts)
        face = self.faces["bis"]
        fault.state["face"] = face
        fault.state["counts"] = {}
        face.freeze_output(fault.state["counts"])

    def _end_bis_stale(self, fault):
        # the face frozen at the start (a monitor restarted meanwhile came back unfrozen)
        fault.state["face"].thaw_output(fault.state["counts"])

    def _start_sensor_off(self, fault):
        self.bis_model.set_sensor_off(True)

    def _end_sensor_off(self, fault):
        if not any(f.kind == "sensor_off" for f in self.active):
            self.bis_model.set_sensor_off(False)

    def _start_lead_off(self, fault):
        self.bis_model.set_lead_off(True, channel=1)

    def _end_lead_off(self, fault):
        if not any(f.kind == "lead_off" for f in self.active):
            self.bis_model.set_lead_off(False)

    def _start_artifact(self, fault):
        self.bis_model.set_artifact(fault.param("sqi_pct"))

    def _end_artifact(self, fault):
        others = [f for f in self.active if f.kind == "artifact"]
        self.bis_model.set_artifact(others[-1].param("sqi_pct") if others else False)

    def _start_noise_burst(self, fault):
        fault.state["rng"] = random.Random(f"{self.seed}/{fault.id}/noise_burst")

    # wires
    def _start_serial_corruption(self, fault):
        self._effect(fault, self.ports[fault.param("port")], "corruption", rate=fault.param("rate"))

    def _start_serial_loss(self, fault):
        self._effect(fault, self.ports[fault.param("port")], "loss", rate=fault.param("rate"))

    def _start_can_frame_loss(self, fault):
        self._effect(fault, self.bus, "loss", rate=fault.param("rate"))

    def _start_can_delay(self, fault):
        self._effect(fault, self.bus, "delay", delay_ms=fault.param("delay_ms"))

    def _start_latency(self, fault):
        self._effect(fault, self._link(fault.param("link")), "delay", delay_ms=fault.param("delay_ms"),
                     jitter_ms=fault.param("jitter_ms", 0.0))

    # pump
    def _start_pump_power_loss(self, fault):
        can_face = self.faces.get("can")
        if can_face is not None:
            can_face.power_loss()
        else:
            self.pump.power_loss()

    def _end_pump_power_loss(self, fault):
        if any(f.kind == "pump_power_loss" for f in self.active):
            return
        can_face = self.faces.get("can")
        if can_face is not None:
            can_face.power_on(self.t_s)
        else:
            self.pump.power_on()

    def _start_occlusion(self, fault):
        self.pump.set_occlusion(True)

    def _end_occlusion(self, fault):
        if any(f.kind == "occlusion" for f in self.active):
            return
        self.pump.set_occlusion(False)
        fault.state["nurse_tries"] = NURSE_ACK_TRIES
        self._nurse.append(fault)

    def _nurse_round(self) -> None:
        """After an occlusion: the nurse acknowledges the alarm once its cause is gone
        (the trapped volume has gone, the pressure is below the threshold)."""
        for fault in list(self._nurse):
            fault.state["nurse_tries"] -= 1
            pump = self.pump
            latched = Alarm.OCCLUSION in pump.alarms
            if not pump.powered or (latched and Alarm.OCCLUSION in pump.active_alarms):
                if fault.state["nurse_tries"] <= 0:
                    self._nurse.remove(fault)
                continue
            self._nurse.remove(fault)
            if latched:
                cleared = pump.acknowledge_alarms()
                self._log("alarm_acknowledged", "nurse", id=fault.id,
                          alarms=sorted(a.name for a in cleared))

    def _start_syringe_empty(self, fault):
        self.pump.set_remaining_ml(0.0)

    def _start_syringe_volume(self, fault):
        self.pump.set_remaining_ml(min(fault.param("volume_ml"), self.pump.config.syringe_ml))

    # the controller (the session does the killing)
    def _start_controller_kill(self, fault):
        self._wait_for_session(fault, "controller_killed")

    def _end_controller_kill(self, fault):
        self._wait_for_session(fault, "controller_restarted")

    def _wait_for_session(self, fault, what: str) -> None:
        now = time.monotonic()
        self._wait = {"id": fault.id, "for": what, "since": now, "deadline": now + self.wait_limit_s}


# --- run-time control -----------------------------------------------------------------

class ControlEndpoint:
    """The rig's run-time fault endpoint: UDP on 127.0.0.1, one JSON object a line.

    A face of the rig (fds, service, close): the rig's selector wakes it, and
    it answers at once; faults start at the next tick. Wire input never raises."""

    def __init__(self, timeline: FaultTimeline, host: str = "127.0.0.1", port: int = 0):
        self.timeline = timeline
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
            self.sock.setblocking(False)
        except OSError:
            self.sock.close()
            raise
        self.stats = {"datagrams": 0, "requests": 0, "accepted": 0, "refused": 0, "bad": 0}
        self._closed = False

    @property
    def address(self) -> dict:
        host, port = self.sock.getsockname()[:2]
        return {"host": host, "port": port, "transport": "udp"}

    def fds(self) -> list[int]:
        return [self.sock.fileno()]

    def publish(self, t_s: float) -> None:
        pass

    def service(self, t_s: float) -> None:
        while not self._closed:
            try:
                data, sender = self.sock.recvfrom(CONTROL_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.stats["datagrams"] += 1
            replies = [self._handle(line) for line in data.splitlines() if line.strip()]
            if not replies:
                replies = [{"ok": False, "error": "empty request: send one JSON object a line"}]
            try:
                self.sock.sendto(("\n".join(json.dumps(r, sort_keys=True) for r in replies)
                                  + "\n").encode(), sender)
            except OSError:
                pass

    def _handle(self, line: bytes) -> dict:
        self.stats["requests"] += 1
        try:
            request = json.loads(line)
        except (ValueError, UnicodeDecodeError) as error:
            self.stats["bad"] += 1
            return {"ok": False, "error": f"not JSON: {error}"}
        if not isinstance(request, dict):
            self.stats["bad"] += 1
            return {"ok": False, "error": 'a request is a JSON object: {"kind": ..., "params": {...}}'}
        if "command" in request:
            command = request.get("command")
            if command == "status":
                return {"ok": True, **self.timeline.status()}
            if command == "continue":
                return {"ok": True, "was_waiting": self.timeline.resume()}
            self.stats["bad"] += 1
            return {"ok": False, "error": f"command: must be one of 'status', 'continue', got {command!r}"}
        unknown = sorted(set(request) - {"kind", "params"})
        if unknown:
            self.stats["refused"] += 1
            return {"ok": False, "error": f"{unknown[0]}: unknown key; a fault is "
                                          '{"kind": ..., "params": {...}}'}
        try:
            fault_id = self.timeline.submit(request.get("kind"), request.get("params"))
        except FaultError as error:
            self.stats["refused"] += 1
            return {"ok": False, "error": str(error)}
        self.stats["accepted"] += 1
        return {"ok": True, "id": fault_id, "starts": "next tick", "t_s": self.timeline.t_s}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.sock.close()


def send_control(address: dict, message: dict, timeout_s: float = 2.0) -> dict:
    """Send one request to a rig's control endpoint and return its reply.
    Raises TimeoutError (no reply) or OSError."""
    host, port = address["host"], int(address["port"])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        sock.sendto((json.dumps(message) + "\n").encode(), (host, port))
        try:
            data, _ = sock.recvfrom(CONTROL_MAX_DATAGRAM)
        except socket.timeout:
            raise TimeoutError(f"no reply from the rig's control endpoint {host}:{port} "
                               f"within {timeout_s:g} s") from None
    return json.loads(data.splitlines()[0])
