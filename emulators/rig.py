"""The rig: the patient and the device emulators under one clock.

One process, one thread for the devices (the embedded CAN hub, when no bus
is configured, is served by the same loop). Simulation time advances in ticks of
Ts = 1 s. The order of a tick (see also ../shared/DESIGN.md, "Time"):

0. the clock channel's Time(t_k) goes to every participant (before any device
   output of the instant: see emulators/clock_server.py);
1. the fault timeline (emulators/faults.py) starts and ends faults and lets
   out what its links held (a controller_kill holds the clock here while
   the session acts);
2. the patient's state at t_k feeds the BIS monitor model;
3. the BIS face publishes its sample for t_k (when due and asked for);
4. CAN: TIME (at start and every TIME_PERIOD_TICKS) and SYNC (every tick; the
   rig's SYNC producer is a node on the bus like any other, and the pump,
   which shares the rig's bus connection, is handed it as a bus would hand it
   to another node), then the CAN pump face answers it with its TPDOs (and
   EMCY, heartbeat when due). With `sync_producer` off (`hil rig --no-sync`)
   another node produces SYNC: the pump answers each one when it arrives and
   applies the RPDO1 there, and the tick only reports alarm changes and runs
   the pump's timers;
5. lockstep: Outputs (what was written to each participant), then the
   barrier: the rig serves every port and the clock channel until every
   participant is idle until after t_k and every channel is drained; a
   participant's wake-up before t_k+1 is an instant of its own (Time, the
   exchanges it starts, Outputs, barrier again), and so is a timer of the CAN
   pump's (a heartbeat period that is not a whole number of ticks).
   Realtime: the rig serves until the wall clock reaches the next tick, and
   runs the CAN pump's timers when the wall clock reaches them;
6. the setpoint received in the tick is in force over [t_k, t_k+1) (CAN, the
   rig as SYNC producer: the cycle's RPDO1 is applied now, before the next
   SYNC);
7. the pump delivers, the trend row of t_k is taken, the patient steps.

The row of t_k is written by the first serve pass of tick k+1, once that tick's sample
and frames are out (the controller works on them meanwhile), or at the end of the run;
the hub's log lines of a pass likewise wait for the next pass's send.

In lockstep the first tick waits until a controller has taken the pump (NMT
operational or Asena remote control) and the barrier lets time move, so
start-up times never enter the record, and the same seed and commands give the
same record whatever the machine's load. A participant that stays connected but
lets no time move for `hang_guard_s` of wall clock ends the run (HangGuard,
naming it, the record complete up to that instant).

Serial lines: each serial face is a new pseudo-terminal or the serial device
the configuration names (`bis_port`, `pump_serial_port`; emulators/serial_device.py).
In realtime its bytes reach the host at the protocol's baud rate, 10 bits a
byte, in wall time / speed: a write hands over what the line has carried and
this loop pushes the rest as it falls due (`_serve` wakes for it, about once a
millisecond of line time while bytes wait; no thread, no sleep, so a frame on
one line never holds up another face). In lockstep the lines are not paced in
wall time: the instants are simulation time, and pacing a 142-byte frame a
simulated second would cap a session at about 40 simulated s per wall s.
"""
from __future__ import annotations

import datetime
import json
import logging
import os
import selectors
import signal
import socket
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import can

from emulators.bis_model import BisMonitorModel
from emulators.canbus import CanHub
from emulators.canbus_local import CountingBus, LocalCanBus, frame_sender
from emulators.clock_server import ClockServer, HangGuard, RigChannel
from emulators.disturbance import disturbance as disturbance_profile
from emulators.faults import FaultTimeline, validate_schedule
from emulators.patient import Patient
from emulators.pump_model import Alarm, PumpConfig, SyringePump
from emulators.record import EventLog, TrendWriter
from emulators.simulated_patient import SimulatedPatient, rate_at
from protocol import pump_profile
from protocol.asena import DEFAULT_DIALECT as ASENA_DEFAULT_DIALECT
from protocol.asena import DIALECTS as ASENA_DIALECTS
from protocol.links import open_can

log = logging.getLogger("hil.rig")

# Simulation time 0 is this instant on the bus's TIME (CANopen TIME_OF_DAY).
SIM_EPOCH = datetime.datetime(2026, 1, 1, 8, 0, 0)

TS_S = 1.0
TIME_PERIOD_TICKS = 60
# Lockstep: how long one wait of the barrier may block before the hang guard is checked (wall s).
HANG_CHECK_S = 0.5
# Lockstep: how long the barrier polls for a participant's answer before it sleeps (wall s).
LOCKSTEP_SPIN_S = 0.002
SPIN_BACKOFF = 20          # serve passes without polling after a poll that found nothing
# A realtime window's last part is polled, not slept: epoll rounds a timeout up to whole
# milliseconds, and waking an idle (virtual) CPU costs about as much again, so a tick that
# slept to its deadline started ~1 ms late (hil bench). 2 ms of polling a tick is 0.2 % of
# a core at speed 1.
REALTIME_POLL_S = 0.002
CLOCKS = ("lockstep", "realtime")
PUMP_FACES = ("can", "serial", "both", "none")
BIS_MODES = ("binary", "ascii")


@dataclass(frozen=True)
class RigConfig:
    patient: Patient
    duration_s: int
    patient_label: str = ""
    noise_seed: int | None = None          # None: no measurement noise
    disturbance: str = "none"              # stimulation profile, from disturbance_start_s
    disturbance_start_s: float | None = None  # None: no stimulation
    phases: tuple = ((0.0, "induction"),)  # (start_s, name) for the trend's phase column
    drift_seed: int | None = None          # None: no EC50 drift
    drift_cv: float = 0.10
    drift_tau_s: float = 1800.0
    pump_face: str = "both"
    # the Asena face's dialect (protocol.asena.DIALECTS): "hil" with the project's
    # extensions, "gh" as a real Alaris Asena GH (no extensions)
    pump_serial_dialect: str = ASENA_DEFAULT_DIALECT
    bis_mode: str = "binary"
    bis_processing: str = "ideal"
    bis_ascii_period_s: int = 5
    # A serial line's device end on an existing serial device (a path or pyserial URL, opened
    # at the protocol's baud rate, 8N1, exclusive: emulators/serial_device.py); None: a new
    # pseudo-terminal under run_dir
    bis_port: str | None = None
    pump_serial_port: str | None = None
    bis_seed: int = 0
    clock: str = "lockstep"
    speed: float = 1.0
    hang_guard_s: float = 60.0             # lockstep: wall s a participant may hold time still
    can: dict | None = None                # None: embed a loopback hub
    pump_node_id: int = pump_profile.DEFAULT_NODE_ID
    pump: PumpConfig = field(default_factory=PumpConfig)
    run_dir: Path | None = None            # where the port symlinks go
    record_dir: Path | None = None
    endpoints_path: Path | None = None
    wait_for_control: bool = True          # lockstep: the first tick waits for a controller
    # CAN: the rig produces SYNC every tick; False (`--no-sync`): another node does (the
    # controller, a real master); the pump answers every SYNC it receives either way
    sync_producer: bool = True
    bis_monitor: bool = True               # False: the pump alone (`hil pump`)
    # With no pump: the rate the patient receives, as (t_s, rate_mg_min) breakpoints.
    rate_profile: tuple = ((0.0, 0.0),)
    # A replayed BIS trend (one value a second, None = no value) instead of the patient.
    replay_bis: tuple | None = None
    # The nurse: swaps in a full syringe when the remaining volume falls below this.
    swap_below_ml: float | None = None
    # Fault timeline (emulators/faults.py): (t_s, kind, params) with params (name, value) pairs.
    events: tuple = ()
    events_seed: int = 0
    control: bool = True                   # run-time faults: UDP on 127.0.0.1 ("control" endpoint)
    # ticks.csv in record_dir: each tick's wall-clock times (hil bench: jitter, latency).
    tick_log: bool = False

    def __post_init__(self):
        def check(name, value, allowed):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(map(str, allowed))}, got {value!r}")
        check("clock", self.clock, CLOCKS)
        check("pump face", self.pump_face, PUMP_FACES)
        check("Asena dialect", self.pump_serial_dialect, ASENA_DIALECTS)
        check("BIS mode", self.bis_mode, BIS_MODES)
        check("BIS ASCII period", self.bis_ascii_period_s, (1, 5))
        if self.bis_port is not None and not self.bis_monitor:
            raise ValueError("a BIS serial port needs the BIS monitor")
        if self.pump_serial_port is not None and self.pump_face not in ("serial", "both"):
            raise ValueError(f"a pump serial port needs the Asena face (pump face serial or both, "
                             f"got {self.pump_face})")
        disturbance_profile(self.disturbance)  # raises on an unknown name
        if not (isinstance(self.duration_s, int) and self.duration_s > 0):
            raise ValueError(f"duration must be a positive whole number of seconds, got {self.duration_s!r}")
        if not self.speed > 0:
            raise ValueError(f"speed must be positive, got {self.speed!r}")
        if not (isinstance(self.hang_guard_s, (int, float)) and self.hang_guard_s > 0):
            raise ValueError(f"hang guard must be a positive number of wall seconds, got {self.hang_guard_s!r}")
        validate_schedule(self.events, self.pump.syringe_ml)  # FaultError (a ValueError) names the event
        if self.tick_log and self.record_dir is None:
            raise ValueError("the tick log needs a record folder (record_dir)")


def can_time_message(t_s: float) -> can.Message:
    """CANopen TIME (TIME_OF_DAY: ms after midnight u28, days since 1984-01-01 u16)."""
    now = SIM_EPOCH + datetime.timedelta(seconds=t_s)
    midnight = now.replace(hour=0, minute=0, second=0, microsecond=0)
    ms = int((now - midnight).total_seconds() * 1000)
    days = (now.date() - datetime.date(1984, 1, 1)).days
    return can.Message(arbitration_id=pump_profile.TIME_COB_ID, is_extended_id=False,
                       data=ms.to_bytes(4, "little") + days.to_bytes(2, "little"))


class TickBatch:
    """A tick's frames (TIME, SYNC, TPDOs, heartbeat) kept together. On the embedded hub's
    local bus (LocalCanBus) they are held and then stamped, formatted and forwarded in one
    pass, not one call each. On a bus that is python-can's socketcand client (a configured
    hub, e.g. `hil canbus`), one TCP segment: TCP_CORK while they are sent, so the hub and
    the controller wake once a tick instead of once a frame. The frames and their order are
    unchanged; any other bus is left alone. The embedded hub sends what it holds at the
    rig's next serve pass either way."""

    def __init__(self, bus):
        self._local = bus if hasattr(bus, "hold_frames") else None
        # python-can keeps the socket in a name-mangled attribute (as pump_can.bus_fds reads it)
        sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
        self._sock = sock if isinstance(sock, socket.socket) and hasattr(socket, "TCP_CORK") else None

    def _cork(self, on: int) -> None:
        if self._sock is not None:
            try:
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, on)
            except OSError:   # the bus went away: its own send reports that
                self._sock = None

    def __enter__(self):
        self._cork(1)
        if self._local is not None:
            self._local.hold_frames()

    def __exit__(self, *exc) -> None:
        if self._local is not None:
            self._local.release_frames()
        self._cork(0)


def simulated_patient(config: RigConfig) -> SimulatedPatient:
    stimulated = config.disturbance_start_s is not None
    return SimulatedPatient(
        config.patient, TS_S, noise_seed=config.noise_seed,
        disturbance=disturbance_profile(config.disturbance) if stimulated else None,
        disturbance_start_s=config.disturbance_start_s or 0.0, drift_seed=config.drift_seed,
        drift_cv=config.drift_cv, drift_tau_s=config.drift_tau_s)


def swap_syringe_if_low(pump: SyringePump, below_ml: float | None) -> bool:
    """The nurse's part of a long surgery: when the near-empty alarm sounds (or the
    syringe holds less than below_ml), a full syringe goes in and the alarm is
    acknowledged. Loading a syringe stops the pump; the controller restarts it."""
    if not below_ml:
        return False
    if pump.remaining_ml >= below_ml and Alarm.NEAR_EMPTY not in pump.alarms:
        return False
    pump.load_syringe(pump.config.syringe_ml)
    pump.acknowledge_alarms()
    return True


def phase_at(phases, t_s: float) -> str:
    name = ""
    for start_s, phase in phases:
        if t_s >= start_s:
            name = phase
    return name


def trend_row(phase: str, sample, reading, pump: SyringePump, rate_mg_min: float) -> dict:
    """One row of trend.csv: the state at t_s and the rate delivered over [t_s, t_s + Ts)."""
    concentration = pump.config.concentration_mg_ml
    return dict(
        t_s=int(sample.t_s), phase=phase, bis_true=sample.bis_true, bis_measured=reading.bis,
        sqi_pct=reading.sqi_pct, ce_ug_ml=sample.ce_ug_ml, cp_ug_ml=sample.cp_ug_ml,
        disturbance_bis=sample.disturbance_bis, rate_cmd_mg_min=pump.rate_set_ml_h * concentration / 60.0,
        rate_mg_min=rate_mg_min, infused_ml=pump.infused_ml, remaining_ml=pump.remaining_ml,
        pressure_mmhg=pump.pressure_mmhg, alarms="|".join(sorted(a.name for a in pump.alarms)))


class TickLog:
    """ticks.csv: per tick k, the wall-clock times (time.time(), the clock of the
    controller's log `wall_s`) when the tick started, its BIS sample went to the port
    (stamped as the write begins: a host may read it before the write returns), and
    the cycle's rate command reached the pump face (empty: none). Buffered,
    not flushed per row: a benchmark record, kept out of the loop's cost."""

    def __init__(self, path: Path):
        self._file = open(path, "w")
        self._file.write("k,start_wall_s,bis_wall_s,command_wall_s\n")
        self.k, self.start_s, self.bis_s, self.command_s = 0, 0.0, None, None

    def begin(self, k: int) -> None:
        self.k, self.start_s, self.bis_s, self.command_s = k, time.time(), None, None

    def sample_written(self, wall_s: float) -> None:
        self.bis_s = wall_s

    def command_received(self) -> None:
        if self.command_s is None:
            self.command_s = time.time()

    def end(self) -> None:
        cells = (f"{v:.6f}" if v is not None else "" for v in (self.start_s, self.bis_s, self.command_s))
        self._file.write(f"{self.k},{','.join(cells)}\n")

    def close(self) -> None:
        self._file.close()


class Rig:
    """Open with `open()`, run with `run()`; `stop()` ends it at the next tick."""

    def __init__(self, config: RigConfig):
        self.config = config
        self.t_s = 0.0
        self.tick = 0
        self.faces: list = []
        self.bis_face = None
        self.can_face = None
        self.serial_face = None
        self.hub = None
        self.bus = None
        self._stopping = False
        self._in_control = False
        self._controlled_by: set[str] = set()   # which faces' hosts took the pump
        self._selector = selectors.DefaultSelector()
        self._spin_misses = 0
        self._lines: list = []                  # [port, face, watching for writable] per serial line
        self._realtime_tick: tuple[int, float] | None = None   # realtime: (k, wall_start) in a window
        self.stats = {"ticks": 0, "instants": 0}
        # the rig's end of each device channel, counted for the clock's barrier
        self.channels: dict[str, RigChannel] = {}
        self.clock_server: ClockServer | None = None
        self.record_dir = Path(config.record_dir) if config.record_dir else None
        if self.record_dir:
            self.record_dir.mkdir(parents=True, exist_ok=True)
        self.events = EventLog(self.record_dir / "events.jsonl" if self.record_dir else None)
        self.trend = TrendWriter(self.record_dir / "trend.csv") if self.record_dir else None
        self._trend_row: dict | None = None     # the last tick's row, until _serve writes it
        self.tick_log = TickLog(self.record_dir / "ticks.csv") if config.tick_log else None
        self.pump = SyringePump(config.pump)
        self.patient = simulated_patient(config)
        self.bis_model = BisMonitorModel(processing=config.bis_processing, seed=config.bis_seed)
        self.faults = FaultTimeline(config.events, seed=config.events_seed, log=self.event,
                                    bis_model=self.bis_model if config.bis_monitor else None, pump=self.pump)
        self.endpoints: dict = {}

    # -- RigLink: what faces tell the rig -------------------------------------------------
    def command_received(self) -> None:
        if self.tick_log is not None:
            self.tick_log.command_received()

    def host_took_control(self, source: str = "rig") -> None:
        if source not in self._controlled_by:
            self._controlled_by.add(source)
            self.event("host_took_control", source)
        self._in_control = True

    def event(self, kind: str, source: str = "rig", **fields) -> None:
        self.events.write(self.t_s, kind, source, **fields)

    def face_link(self, source: str):
        rig = self

        class Link:
            def command_received(self):
                rig.command_received()

            def host_took_control(self):
                rig.host_took_control(source)

            def event(self, kind, **fields):
                rig.event(kind, source, **fields)
        return Link()

    # -- set-up -------------------------------------------------------------------------
    def open(self) -> dict:
        """Open every port and bus; write the endpoints file; return the endpoints."""
        from emulators.bis_monitor import BisMonitorFace

        cfg = self.config
        run_dir = Path(cfg.run_dir) if cfg.run_dir else Path(tempfile.mkdtemp(prefix="hil-rig-"))
        run_dir.mkdir(parents=True, exist_ok=True)
        capture = (lambda name: self.record_dir / f"{name}.bin") if self.record_dir else (lambda name: None)
        self.endpoints = {"clock": cfg.clock, "speed": cfg.speed}
        if cfg.bis_monitor:
            bis_pty = self._open_line("bis", cfg.bis_port, run_dir / "bis", capture("bis-serial"))
            self.channels["bis"] = bis_pty.counts("bis")
            bis_port = self.faults.wrap_port("bis", bis_pty)
            self.bis_face = BisMonitorFace(bis_port, self.bis_model, mode=cfg.bis_mode,
                                           ascii_period_s=cfg.bis_ascii_period_s, link=self.face_link("bis"))
            self.faces.append(self.bis_face)
            self._lines.append([bis_pty, self.bis_face, False])
            self.endpoints.update(self._line_endpoints("bis", cfg.bis_port, run_dir / "bis"),
                                  bis_mode=cfg.bis_mode)
        if cfg.pump_face != "none":
            self.endpoints.update(pump_node_id=cfg.pump_node_id, pump_eds=str(pump_profile.EDS_PATH),
                                  concentration_mg_ml=cfg.pump.concentration_mg_ml)
        if cfg.pump_face in ("serial", "both"):
            from emulators.pump_serial import AsenaPumpFace
            pump_pty = self._open_line("pump", cfg.pump_serial_port, run_dir / "pump", capture("pump-serial"))
            self.channels["pump"] = pump_pty.counts("pump")
            pump_port = self.faults.wrap_port("pump", pump_pty)
            self.serial_face = AsenaPumpFace(pump_port, self.pump, link=self.face_link("pump-serial"),
                                             dialect=cfg.pump_serial_dialect)
            self.faces.append(self.serial_face)
            self._lines.append([pump_pty, self.serial_face, False])
            self.endpoints.update(self._line_endpoints("pump_serial", cfg.pump_serial_port, run_dir / "pump"),
                                  pump_serial_dialect=cfg.pump_serial_dialect)
        if cfg.pump_face in ("can", "both"):
            from emulators.pump_can import CanopenPumpFace
            can_config = cfg.can
            if can_config is None:
                # the hub in this loop (see _serve), stamping with simulation time; the rig's
                # own node is in-process, the controller connects over TCP (socketcand)
                log_path = self.record_dir / "can.log" if self.record_dir else None
                self.hub = CanHub(log_path=log_path, clock=self._bus_time).open()
                self.hub.register(self._selector)
                can_config = dict(self.hub.can_config, tcp_tune=True)
                self.bus = LocalCanBus(self.hub, name="rig")
            else:
                self.bus = CountingBus(open_can(can_config))
            self.channels["can"] = self.bus.counts
            self._tick_batch = TickBatch(self.bus)
            self._send_frame = frame_sender(self.bus)
            # the face gets the bus through the fault layer (its drop cable); SYNC/TIME do not
            self.can_face = CanopenPumpFace(self.faults.wrap_bus(self.bus), self.pump,
                                            node_id=cfg.pump_node_id, link=self.face_link("pump-can"))
            self.faces.append(self.can_face)
            self.endpoints["can"] = can_config
        self.faults.bind_faces(bis=self.bis_face, pump=self.serial_face, can=self.can_face)
        if self.bis_face is not None:
            self._bis_port_args = (run_dir / "bis", capture("bis-serial"))
            self.faults.bind_monitor(self._kill_bis_monitor, self._revive_bis_monitor)
        # the clock channel: first of the faces, so a participant's Open is read before the
        # bytes it sends on the channel it opens
        self.clock_server = ClockServer(run_dir / "clock.sock", mode=cfg.clock, speed=cfg.speed, tick_s=TS_S,
                                        channels=self.channels, log=lambda kind, **f: self.event(kind, "clock", **f))
        self.faces.insert(0, self.clock_server)
        self.endpoints["clock"] = self.clock_server.path
        if cfg.control:
            control = self.faults.open_control()
            self.faces.append(control)     # a face: the selector wakes it, _serve answers it
            self.endpoints["control"] = control.address
        for face in self.faces:
            if face is self.clock_server:
                face.register(self._selector)     # its participants' sockets join as they connect
                continue
            for fd in face.fds():
                self._selector.register(fd, selectors.EVENT_READ, face)
        if cfg.endpoints_path:
            path = Path(cfg.endpoints_path)
            tmp = path.with_suffix(path.suffix + ".tmp")
            tmp.write_text(json.dumps(self.endpoints, indent=1) + "\n")
            os.replace(tmp, path)  # readers never see half a file
        self.event("rig_open", endpoints=self.endpoints)
        return self.endpoints

    def _bus_time(self) -> float:
        return self.t_s

    def _line_baud(self, line: str) -> int:
        from emulators.serial_device import protocol_baud
        return protocol_baud(line, self.config.bis_mode)

    def _open_line(self, line: str, device: str | None, link_path: Path, capture_path):
        """A serial line's device end (a new pty, or the configured serial device), paced at
        the protocol's baud rate in realtime (wall time / speed); not paced in lockstep, whose
        instants are simulation time. Raises SerialLineError (naming `line`)."""
        from emulators.serial_device import open_serial_line
        speed = self.config.speed if self.config.clock == "realtime" else None
        return open_serial_line(line, device, link_path, self._line_baud(line), speed=speed,
                                capture_path=capture_path)

    def _line_endpoints(self, key: str, device: str | None, link_path: Path) -> dict:
        """A pty's path is where a host connects (`bis`, `pump_serial`); a serial device is the
        rig's end of a cable whose far end it cannot name (`bis_device`, `pump_serial_device`)."""
        line = "pump" if key == "pump_serial" else "bis"
        if device is None:
            return {key: str(link_path), f"{key}_baud": self._line_baud(line)}
        return {f"{key}_device": device, f"{key}_baud": self._line_baud(line)}

    def _serve_lines(self) -> float | None:
        """Push the serial ports' bytes that are due. Returns the wall seconds until a paced
        line's next piece is (None: none waits for its line). Bytes that wait for room in the
        kernel's queue (a reader not reading, a hardware UART's output buffer full: in
        lockstep, the line paces the session) wake the loop when the port is writable."""
        due = None
        for line in self._lines:
            port = line[0]
            if not port.pending_bytes:
                if not line[2]:
                    continue            # the usual case: nothing waits
                queued = False
            else:
                port.service()
                left = port.tx_due_s()
                if left is not None and (due is None or left < due):
                    due = left
                queued = left is None and port.pending_bytes > 0
            if queued != line[2]:
                line[2] = queued
                events = selectors.EVENT_READ | selectors.EVENT_WRITE if queued else selectors.EVENT_READ
                self._selector.modify(port.fileno(), events, line[1])
        return due

    # -- the loop -----------------------------------------------------------------------
    def stop(self) -> None:
        self._stopping = True

    def install_signal_handlers(self) -> None:
        def handler(signum, frame):
            self.event("signal", signal=signal.Signals(signum).name)
            self.stop()
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def _serve(self, timeout_s: float | None, spin_s: float = 0.0) -> bool:
        """Wait up to timeout_s for input (polling for spin_s first), then let every face
        handle what is there. Returns whether any input was there."""
        hub = self.hub
        if hub is not None:
            hub.flush(log=False)   # what was queued since the last pass (a tick's frames) goes out together
            hold_s = hub.timeout()
            if hold_s is not None and (timeout_s is None or hold_s < timeout_s):
                timeout_s = hold_s
        if self._lines:             # the lines' bytes that are due go; wake for the next (realtime)
            line_s = self._serve_lines()
            if line_s is not None and (timeout_s is None or line_s < timeout_s):
                timeout_s = line_s
        select = self._selector.select
        ready = select(0)
        if not ready and timeout_s != 0:
            # Nothing yet: the controller works on what went out (on the other core) while the
            # rig writes the record (the tick before's trend row, the hub's log lines).
            self._write_trend_row()
            if hub is not None:
                hub.flush()
            if spin_s and self._spin_misses:
                self._spin_misses -= 1
            elif spin_s:
                # lockstep: the answer usually comes within a few hundred microseconds; polling
                # for it saves waking an idle CPU (about 0.1 ms each time, several times a
                # tick). When it did not come (a machine shared with other work), sleep for a
                # while instead.
                end = time.perf_counter() + spin_s
                while not ready and time.perf_counter() < end:
                    ready = select(0)
                if not ready:
                    self._spin_misses = SPIN_BACKOFF
            if not ready:
                ready = select(timeout_s)
        faces = {key.data for key, _ in ready} if ready else ()
        if hub is not None and ready:
            hub.service(ready)      # the controller's frames reach the face's bus before it looks
        for face in self.faces:
            if face is self.can_face:  # every pass: python-can buffers frames itself
                face.service(self._can_time())
            elif face in faces:
                face.service(self.t_s)
        if hub is not None:
            hub.flush(log=False)    # the faces' answers, in one send per client; logged next pass
        return bool(ready)

    def _wait_for_control(self) -> None:
        # Until a host takes the pump, or every participant of the clock waits for time (a
        # controller that waits for the pump's first heartbeat before it configures it).
        server = self.clock_server
        while not self._in_control and not self._stopping:
            self._serve(0.05)
            if server.participants and server.ready(self.t_s) and self._ports_idle():
                break
        # The host's start-up exchanges that follow its taking control (canopen: a read-back
        # of the status word after NMT start) run to their end before tick 0: the barrier.
        self._barrier(0.0, start=True)

    def run(self) -> None:
        cfg = self.config
        lockstep = cfg.clock == "lockstep"
        server = self.clock_server
        if lockstep and cfg.wait_for_control and cfg.pump_face != "none":
            self._wait_for_control()
        wall_start = time.monotonic()
        failure = None
        try:
            for k in range(cfg.duration_s):
                if self._stopping:
                    break
                self.tick = k
                self.t_s = k * TS_S
                if server is not None:
                    server.time(self.t_s)     # before any device output of the instant
                self.faults.tick(self.t_s)   # faults start and end; held bytes and frames go out
                if self.faults.waiting():    # controller_kill: the session acts, the clock waits
                    paused_s = time.monotonic()
                    joined = server.stats["joined"] if server is not None else 0
                    while self.faults.waiting() and not self._stopping:
                        self._serve(0.05)
                        if lockstep and self._restarted_controller_waits(joined):
                            self.faults.resume(by="rig: the restarted controller joined the clock "
                                                  "and waits for time")
                    if server is not None:
                        server.time(self.t_s, newcomers_only=True)   # a restarted controller
                    if cfg.clock == "realtime":
                        wall_start += time.monotonic() - paused_s   # a pause is no lateness
                if self.tick_log is not None:
                    self.tick_log.begin(k)
                sample = self.faults.measured(self._patient_sample(k))
                reading = self.bis_model.update(sample)
                publish_wall_s = time.time() if self.tick_log is not None else 0.0
                sample_sent = self.bis_face.publish(self.t_s, reading) if self.bis_face else False
                if sample_sent and self.tick_log is not None:
                    self.tick_log.sample_written(publish_wall_s)
                if self.can_face is not None:
                    with self._tick_batch:
                        if k % TIME_PERIOD_TICKS == 0:
                            self.bus.send(can_time_message(self.t_s))
                        if cfg.sync_producer:
                            self._send_frame(pump_profile.SYNC_COB_ID, b"")
                            # the pump shares our bus connection, which does not echo our own frames
                            self.can_face.on_sync(self.t_s)
                        else:
                            self.can_face.tick(self.t_s)
                if self.serial_face is not None:
                    self.serial_face.publish(self.t_s)
                if lockstep:
                    self._outputs_done()
                    self._barrier((k + 1) * TS_S)
                else:
                    self._window(k, wall_start)
                self.t_s = k * TS_S              # intra-tick instants are over: the tick's own time
                if self.can_face is not None and cfg.sync_producer:
                    self.can_face.apply_pending(self.t_s)
                delivered = self.pump.tick(self.t_s, TS_S)
                # sorted: a frozenset's order changes with PYTHONHASHSEED, the record must not
                for alarm in sorted(delivered.alarms_raised, key=lambda a: a.name):
                    self.event("alarm_raised", "pump", alarm=alarm.name)
                for alarm in sorted(delivered.alarms_cleared, key=lambda a: a.name):
                    self.event("alarm_cleared", "pump", alarm=alarm.name)
                rate_mg_min = delivered.mean_rate_ml_h * self.pump.config.concentration_mg_ml / 60.0
                if swap_syringe_if_low(self.pump, cfg.swap_below_ml):
                    self.event("syringe_swapped", "nurse", volume_ml=self.pump.remaining_ml)
                if cfg.pump_face == "none":
                    rate_mg_min = rate_at(cfg.rate_profile, self.t_s)
                self._hold_trend_row(sample, reading, rate_mg_min)
                self.patient.step(rate_mg_min)
                self.stats["ticks"] += 1
                if self.tick_log is not None:
                    self.tick_log.end()
        except HangGuard as error:
            failure = error
            self.event("hang_guard", error=str(error), hang_guard_s=cfg.hang_guard_s)
            raise
        finally:
            self._write_trend_row()
            self.faults.finish(self.t_s)
            self.event("rig_end", ticks=self.stats["ticks"], instants=self.stats["instants"],
                       ended_by="hang guard" if failure is not None else "run",
                       wall_s=round(time.monotonic() - wall_start, 3))

    def _kill_bis_monitor(self) -> None:
        """bis_monitor_killed: the monitor's process died: its port closes, its path goes."""
        face = self.bis_face
        for fd in face.fds():
            self._selector.unregister(fd)
        self.faces.remove(face)
        self._lines = [line for line in self._lines if line[1] is not face]
        face.close()
        self.bis_face = None
        self.faults.faces.pop("bis", None)
        self.clock_server.channel_gone("bis")

    def _revive_bis_monitor(self) -> None:
        """It was started again: a new port at the same path, output off until asked."""
        from emulators.bis_monitor import BisMonitorFace
        cfg = self.config
        path, capture_path = self._bis_port_args
        pty = self._open_line("bis", cfg.bis_port, path, capture_path)
        self.channels["bis"] = pty.counts("bis")
        port = self.faults.ports["bis"]
        port.port = pty                      # the fault layer stays in front of the new port
        self.bis_face = BisMonitorFace(port, self.bis_model, mode=cfg.bis_mode,
                                       ascii_period_s=cfg.bis_ascii_period_s, link=self.face_link("bis"))
        self.faces.append(self.bis_face)
        self._lines.append([pty, self.bis_face, False])
        for fd in self.bis_face.fds():
            self._selector.register(fd, selectors.EVENT_READ, self.bis_face)
        self.faults.faces["bis"] = self.bis_face

    def _restarted_controller_waits(self, joined_before: int) -> bool:
        """A controller restart's hold can end: a participant joined during it and everyone
        now waits for time (the newcomer has opened its ports and asked for what it needs),
        so the instant goes on the same however long the process took to start."""
        server = self.clock_server
        return (self.faults.waiting_for == "controller_restarted" and server.stats["joined"] > joined_before
                and server.ready(self.t_s) and self._ports_idle())

    def _outputs_done(self) -> None:
        """Lockstep: the instant's device outputs are out (the hub's queue sent; its log lines
        are written while the rig waits): Outputs."""
        if self.hub is not None:
            self.hub.flush(log=False)
        if self.clock_server is not None:
            self.clock_server.outputs()

    def _ports_idle(self) -> bool:
        """No byte of the rig's waits in a port for a slow reader."""
        return not any(getattr(face, "pending_bytes", 0) for face in self.faults.ports.values())

    def _barrier(self, t_next_s: float, start: bool = False) -> None:
        """Lockstep: serve until the clock may move to t_next_s: every participant idle until
        after now and every channel drained. A participant's wake-up before t_next_s is an
        instant of its own (Time, its exchanges, Outputs). `start`: before tick 0 (no wake-up
        there: a participant's first instant is tick 0)."""
        server = self.clock_server
        served = False
        while not self._stopping:
            if served and server.ready(self.t_s) and self._ports_idle():
                wake_s = server.next_wake_s()
                timer_s = self._can_timer_s()
                if timer_s is not None and timer_s < wake_s:
                    wake_s = timer_s
                if start or wake_s >= t_next_s - 1e-9:
                    return
                self.t_s = wake_s
                self.stats["instants"] += 1
                server.time(wake_s)
                if timer_s is not None and timer_s <= wake_s + 1e-9:
                    self.can_face.timers(wake_s)     # the rig's own output of this instant
                self._outputs_done()
                continue
            if self._serve(0 if not served else HANG_CHECK_S, 0 if not served else LOCKSTEP_SPIN_S):
                server.progressed()
            elif served and server.quiet_wall_s() > self.config.hang_guard_s:
                who = server.blocking(self.t_s) or ["the rig's own ports (bytes pending)"]
                raise HangGuard(f"lockstep hang guard: no progress for {self.config.hang_guard_s:g} s of "
                                f"wall clock at t = {self.t_s:g} s; waiting for " + "; ".join(who))
            served = True

    def _patient_sample(self, k: int):
        sample = self.patient.sample()
        replay = self.config.replay_bis
        if replay is not None:
            bis = replay[min(k, len(replay) - 1)]
            sample = replace(sample, bis_true=bis, bis_measured=bis)
        return sample

    def _window(self, k: int, wall_start: float) -> None:
        """Realtime: serve until the wall clock reaches the next tick; the CAN pump's timers
        run when the wall clock reaches them."""
        speed = self.config.speed
        deadline = wall_start + (k + 1) * TS_S / speed
        self._realtime_tick = (k, wall_start)
        try:
            while not self._stopping:
                now = time.monotonic()
                left = deadline - now
                if left <= 0:
                    break
                timer_s = self._can_timer_s()
                if timer_s is not None and timer_s < (k + 1) * TS_S:
                    timer_left = wall_start + timer_s / speed - now
                    if timer_left <= 0:
                        self.can_face.timers(self._can_time())
                        continue
                    left = min(left, timer_left)
                self._serve(left - REALTIME_POLL_S if left > REALTIME_POLL_S else 0)
        finally:
            self._realtime_tick = None

    def _can_time(self) -> float:
        """The CAN pump's bus time now: the instant's in lockstep; in a realtime tick's window,
        the wall clock's (times the speed), within the tick."""
        if self._realtime_tick is None:
            return self.t_s
        k, wall_start = self._realtime_tick
        t_s = (time.monotonic() - wall_start) * self.config.speed
        return min(max(t_s, k * TS_S), (k + 1) * TS_S - 1e-6)

    def _can_timer_s(self) -> float | None:
        """When the CAN pump's next timer is due (bus s), if after now; None if none."""
        if self.can_face is None:
            return None
        timer_s = self.can_face.next_timer_s()
        return timer_s if timer_s is not None and timer_s > self.t_s + 1e-9 else None

    def _hold_trend_row(self, sample, reading, rate_mg_min: float) -> None:
        """The tick's trend row, as the state is now; written by the next serve pass (or at the
        end of run), after the next tick's frames went out."""
        if self.trend is not None:
            self._write_trend_row()     # a tick with no serve pass (stopping, a late realtime tick)
            self._trend_row = trend_row(phase_at(self.config.phases, sample.t_s), sample, reading,
                                        self.pump, rate_mg_min)

    def _write_trend_row(self) -> None:
        row, self._trend_row = self._trend_row, None
        if row is not None:
            self.trend.write(**row)

    def close(self) -> None:
        for face in self.faces:
            try:
                face.close()
            except Exception:  # closing must go on for every face
                log.exception("closing a face")
        if self.bus is not None:
            self.bus.shutdown()
        if self.hub is not None:
            self.hub.stop()
        if self.clock_server is not None:
            self.clock_server.close()
        if self.trend is not None:
            self.trend.close()
        if self.tick_log is not None:
            self.tick_log.close()
        self.events.close()
        if self.config.endpoints_path:
            Path(self.config.endpoints_path).unlink(missing_ok=True)
