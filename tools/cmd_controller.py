"""`hil controller`: the closed loop (the device under test), in front of the rig's devices
or of real ones.

    hil controller --endpoints run/endpoints.json --algorithm amcnfc [--pump can|serial]
                   [--target 50] [--seed N] [--setting KEY=VALUE ...] [--log FILE]
                   [--state FILE] [--resume-rate MG_MIN] [--wait-endpoints SECONDS]
    hil controller --bis /dev/ttyUSB0 [--bis-mode binary|ascii] --pump-serial /dev/ttyUSB1
                   --concentration 10 [--syringe 50] --algorithm pid ...
    hil controller --bis /dev/ttyUSB0 --can '{"interface": "socketcan", "channel": "can0"}'
                   [--node-id 16] [--eds FILE] [--sync-producer] --algorithm amcnfc ...

Everything is checked before anything starts (one error line, exit 2): the
algorithm and its settings, the supervisor's (`--setting supervisor.hold_s=20`)
and loop's (`--setting loop.rig_gone_after_s=60`) settings, the devices (the
endpoints file, waited for: the rig writes it once its ports are open; or the
device options, which need no file and win over it: a serial port must be a
character device or a pyserial URL, the CAN configuration JSON with an
interface python-can accepts). The configuration is read once, at start.
The drug concentration (and the syringe size) come from `--concentration`
(`--syringe`) when given, as a real pump cannot tell them; a pump that reports
other values is refused; without them the pump is asked (the emulated one
answers). With the rig's endpoints the controller joins the rig's clock
(lockstep or realtime, protocol/spec/clock.md) and keeps every timer on it;
without one it keeps its own monotonic clock, as in front of real devices.
Ends with exit 0 on SIGINT/SIGTERM or when the rig has gone
(controller/loop.py), 1 when a device cannot be brought up or the loop fails.
"""
from __future__ import annotations

import ast
import dataclasses
import json
import math
import os
import stat
import sys
import time

from controller.algorithms import ALGORITHMS, make_algorithm, settings_fields
from controller.loop import ControlLog, ControlLoop, LoopSettings
from controller.state_file import StateFile
from controller.supervisor import Supervisor, SupervisorSettings, supervisor_settings_fields
from protocol import pump_profile
from protocol.clock import ClockError, join_clock
from protocol.links import LinkError
from tools.usage import UsageError

PUMPS = ("can", "serial")
BIS_MODES = ("binary", "ascii")
DEFAULT_WAIT_ENDPOINTS_S = 30.0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "controller", help="run a controller (AMCNFC, PID, event-PID) against the rig's devices or real ones")
    parser.add_argument("--endpoints", metavar="FILE",
                        help="the endpoints JSON the rig writes (hil rig --endpoints FILE); or give the "
                             "devices: --bis and --pump-serial or --can (these win over the file)")
    parser.add_argument("--bis", metavar="PORT", help="the BIS monitor's serial port (path or pyserial URL)")
    parser.add_argument("--bis-mode", choices=BIS_MODES, help="the monitor's serial mode (default binary)")
    parser.add_argument("--pump-serial", metavar="PORT", help="an Alaris Asena pump's serial port")
    parser.add_argument("--can", metavar="JSON",
                        help='a CANopen pump\'s bus, as a python-can configuration, e.g. '
                             '\'{"interface": "socketcan", "channel": "can0"}\'')
    parser.add_argument("--node-id", type=int, metavar="N",
                        help=f"the CANopen pump's node id (default {pump_profile.DEFAULT_NODE_ID})")
    parser.add_argument("--eds", metavar="FILE", help="the CANopen pump's EDS (default the project's)")
    parser.add_argument("--concentration", type=float, metavar="MG_ML",
                        help="the drug concentration in the syringe (a real pump cannot tell it; "
                             "without it the pump is asked, which only the emulated one answers)")
    parser.add_argument("--syringe", type=float, metavar="ML",
                        help="the syringe size: the pump must report the same")
    parser.add_argument("--sync-producer", action="store_true",
                        help="CANopen: produce the SYNC (period from the pump's 0x1006, default 1 s), "
                             "when no other node does")
    parser.add_argument("--algorithm", required=True, metavar="NAME",
                        help=f"one of {', '.join(ALGORITHMS)}")
    parser.add_argument("--pump", choices=PUMPS,
                        help="which pump face to drive (default: can if the endpoints name a CAN bus, "
                             "else serial)")
    parser.add_argument("--target", type=float, default=50.0, metavar="BIS", help="target BIS (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="the algorithm's seed (default 0)")
    parser.add_argument("--setting", action="append", default=[], metavar="KEY=VALUE",
                        help="an algorithm setting (e.g. k=0.5), or supervisor.KEY / loop.KEY; "
                             "VALUE is JSON (numbers, true, [..]) or text; repeatable")
    parser.add_argument("--log", metavar="FILE", help="JSON-lines log (appended; default: standard output)")
    parser.add_argument("--state", metavar="FILE",
                        help="keep the algorithm's and the supervisor's state in FILE (written atomically "
                             "each second of the clock) and take it over at start: a restart carries on. "
                             "A missing, corrupt or foreign file is said and ignored")
    parser.add_argument("--resume-rate", type=float, metavar="MG_MIN",
                        help="if the pump stopped itself while no controller ran and no state says at what "
                             "rate, restart the infusion at this rate (otherwise the controller asks for "
                             "manual control and does not start it)")
    parser.add_argument("--wait-endpoints", type=float, default=DEFAULT_WAIT_ENDPOINTS_S, metavar="SECONDS",
                        help=f"how long to wait for the endpoints file (default {DEFAULT_WAIT_ENDPOINTS_S:g})")
    parser.set_defaults(func=run)


# --- validation (no I/O on devices) -----------------------------------------------------

def parse_value(text: str):
    """JSON first (numbers, true/false, null, lists), then a Python literal, else the text."""
    try:
        return json.loads(text)
    except ValueError:
        pass
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_settings(items: list[str], algorithm: str) -> tuple[dict, dict, dict]:
    """(algorithm settings, supervisor settings, loop settings) from KEY=VALUE items."""
    groups = {"": {}, "supervisor": {}, "loop": {}}
    known = {"": settings_fields(algorithm), "supervisor": supervisor_settings_fields(),
             "loop": [f.name for f in dataclasses.fields(LoopSettings)]}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(f"--setting expects KEY=VALUE, got {item!r}")
        prefix, dot, name = key.partition(".")
        group, name = (prefix, name) if dot and prefix in ("supervisor", "loop") else ("", key)
        if name not in known[group]:
            what = f"{group} setting {name!r}" if group else f"setting {name!r} for algorithm {algorithm!r}"
            raise UsageError(f"--setting: unknown {what}; accepted: {', '.join(known[group])}"
                             + ("" if group else " (and supervisor.KEY, loop.KEY)"))
        groups[group][name] = parse_value(value.strip())
    return groups[""], groups["supervisor"], groups["loop"]


def wait_for_endpoints(path: str, wait_s: float) -> dict:
    deadline = time.monotonic() + wait_s
    while not os.path.exists(path):
        if time.monotonic() >= deadline:
            raise UsageError(f"--endpoints: {path} did not appear within {wait_s:g} s "
                             "(is `hil rig --endpoints` running?)")
        time.sleep(0.1)
    try:
        with open(path, encoding="utf-8") as f:
            endpoints = json.load(f)
    except (OSError, ValueError) as error:
        raise UsageError(f"--endpoints: cannot read {path}: {error}") from None
    if not isinstance(endpoints, dict):
        raise UsageError(f"--endpoints: {path} must hold a JSON object, got {type(endpoints).__name__}")
    return endpoints


def check_endpoints(endpoints: dict, pump: str | None, path: str, need_bis: bool = True) -> dict:
    """The fields the controller uses, checked; returns them with defaults filled in."""
    def bad(field, message):
        raise UsageError(f"--endpoints {path}: field {field!r} {message}")

    bis = endpoints.get("bis")
    if need_bis and (not isinstance(bis, str) or not bis):
        bad("bis", f"must name the BIS monitor's port, got {bis!r}")
    mode = endpoints.get("bis_mode", "binary")
    if mode not in BIS_MODES:
        bad("bis_mode", f"must be one of {', '.join(BIS_MODES)}, got {mode!r}")
    if pump is None:
        pump = "can" if "can" in endpoints else "serial" if "pump_serial" in endpoints else None
        if pump is None:
            raise UsageError(f"--endpoints {path}: names no pump (neither 'can' nor 'pump_serial')")
    out = {"bis": bis, "bis_mode": mode, "pump": pump}
    if pump == "can":
        can_config = endpoints.get("can")
        if not isinstance(can_config, dict) or "interface" not in can_config:
            bad("can", f"must be a python-can configuration with 'interface' for --pump can, got {can_config!r}")
        node_id = endpoints.get("pump_node_id", pump_profile.DEFAULT_NODE_ID)
        if isinstance(node_id, bool) or not isinstance(node_id, int) or not 1 <= node_id <= 127:
            bad("pump_node_id", f"must be an integer 1..127, got {node_id!r}")
        eds = endpoints.get("pump_eds", str(pump_profile.EDS_PATH))
        if not isinstance(eds, str) or not os.path.isfile(eds):
            bad("pump_eds", f"must name an existing EDS file, got {eds!r}")
        out.update(can=can_config, pump_node_id=node_id, pump_eds=eds)
    else:
        port = endpoints.get("pump_serial")
        if not isinstance(port, str) or not port:
            bad("pump_serial", f"must name the pump's serial port for --pump serial, got {port!r}")
        out["pump_serial"] = port
    clock = endpoints.get("clock")
    if clock is not None and (not isinstance(clock, str) or not clock):
        bad("clock", f"must name the rig's clock socket (or be absent: the wall clock), got {clock!r}")
    out["clock"] = clock
    return out


def _serial_port(option: str, port: str) -> str:
    """A serial device path (a character device) or a pyserial URL, else a usage error."""
    if "://" in port:
        return port
    try:
        mode = os.stat(port).st_mode
    except OSError as error:
        raise UsageError(f"{option}: {port}: {error.strerror or error}") from None
    if not stat.S_ISCHR(mode):
        raise UsageError(f"{option}: {port} is not a serial device")
    return port


def _positive(option: str, value: float | None, high: float) -> float | None:
    if value is not None and not (math.isfinite(value) and 0 < value <= high):
        raise UsageError(f"{option} must be a number > 0 and <= {high:g}, got {value}")
    return value


def device_config(args) -> dict:
    """What to connect to, checked (no device opened): the endpoints file (a rig), then the
    device options over it (real devices need no file)."""
    given = {"--bis": args.bis, "--pump-serial": args.pump_serial, "--can": args.can}
    if args.endpoints is None and args.bis is None:
        raise UsageError("give --endpoints FILE (a rig) or the devices: --bis PORT and "
                         "--pump-serial PORT or --can JSON")
    if args.pump_serial is not None and args.can is not None:
        raise UsageError("--pump-serial and --can: give one pump")
    pump = args.pump
    if args.pump_serial is not None or args.can is not None:
        chosen = "serial" if args.pump_serial is not None else "can"
        if pump is not None and pump != chosen:
            raise UsageError(f"--pump {pump} contradicts {'--pump-serial' if chosen == 'serial' else '--can'}")
        pump = chosen
    if args.endpoints is not None:
        config = check_endpoints(wait_for_endpoints(args.endpoints, args.wait_endpoints), pump, args.endpoints,
                                 need_bis=args.bis is None)
    else:
        if pump is None:
            raise UsageError("--bis without a pump: give --pump-serial PORT or --can JSON")
        config = {"pump": pump, "clock": None, "bis_mode": "binary"}
    if args.bis is not None:
        config["bis"] = _serial_port("--bis", args.bis)
    if args.bis_mode is not None:
        config["bis_mode"] = args.bis_mode
    if config["pump"] == "serial":
        if args.pump_serial is not None:
            config["pump_serial"] = _serial_port("--pump-serial", args.pump_serial)
        if "pump_serial" not in config:
            raise UsageError("--pump serial: give --pump-serial PORT")
    else:
        if args.can is not None:
            try:
                can_config = json.loads(args.can)
            except ValueError as error:
                raise UsageError(f"--can: not JSON ({error}); e.g. "
                                 '\'{"interface": "socketcan", "channel": "can0"}\'') from None
            if not isinstance(can_config, dict) or not isinstance(can_config.get("interface"), str):
                raise UsageError(f"--can: must be a JSON object with \"interface\", got {args.can}")
            config["can"] = can_config
        if "can" not in config:
            raise UsageError("--pump can: give --can JSON")
        config.setdefault("pump_node_id", pump_profile.DEFAULT_NODE_ID)
        config.setdefault("pump_eds", str(pump_profile.EDS_PATH))
        if args.node_id is not None:
            if not 1 <= args.node_id <= 127:
                raise UsageError(f"--node-id must be 1..127, got {args.node_id}")
            config["pump_node_id"] = args.node_id
        if args.eds is not None:
            if not os.path.isfile(args.eds):
                raise UsageError(f"--eds: {args.eds} is not a file")
            config["pump_eds"] = args.eds
    if args.sync_producer and config["pump"] != "can":
        raise UsageError("--sync-producer is for a CANopen pump (--can)")
    config["concentration_mg_ml"] = _positive("--concentration", args.concentration, 100.0)
    config["syringe_ml"] = _positive("--syringe", args.syringe, 100.0)
    config["sync_producer"] = args.sync_producer
    config["from_options"] = [option for option, value in given.items() if value is not None]
    return config


# --- running ---------------------------------------------------------------------------

def _open_clients(config: dict, clock):
    """The drivers, from the checked endpoints, on `clock`. Raises on a device that cannot
    be opened."""
    from controller.bis_client import BisClient
    bis = BisClient(config["bis"], mode=config["bis_mode"], clock=clock)
    try:
        if config["pump"] == "can":
            from controller.pump_can_client import CanopenPumpClient
            try:
                pump = CanopenPumpClient(config["can"], config["pump_node_id"], config["pump_eds"], clock=clock,
                                         concentration_mg_ml=config["concentration_mg_ml"],
                                         syringe_ml=config["syringe_ml"], sync_producer=config["sync_producer"])
            except LinkError as error:        # the configuration python-can refused
                if "--can" in config["from_options"]:
                    raise UsageError(f"--can: {error}") from None
                raise
        else:
            from controller.pump_serial_client import AsenaPumpClient
            pump = AsenaPumpClient(config["pump_serial"], clock=clock,
                                   concentration_mg_ml=config["concentration_mg_ml"],
                                   syringe_ml=config["syringe_ml"])
    except BaseException:
        bis.close()
        raise
    return bis, pump


def run(args) -> int:
    if args.algorithm not in ALGORITHMS:
        raise UsageError(f"--algorithm: unknown {args.algorithm!r}; known: {', '.join(ALGORITHMS)}")
    alg_settings, sup_settings, loop_settings = parse_settings(args.setting, args.algorithm)
    try:
        algorithm = make_algorithm(args.algorithm, target_bis=args.target, seed=args.seed, **alg_settings)
        supervisor_settings = SupervisorSettings(**sup_settings)
        settings = LoopSettings(**loop_settings)
    except (ValueError, TypeError) as error:
        raise UsageError(str(error)) from None
    if args.resume_rate is not None and not (
            math.isfinite(args.resume_rate) and 0 <= args.resume_rate <= supervisor_settings.rate_max_mg_min):
        raise UsageError(f"--resume-rate must be a rate in mg/min from 0 to "
                         f"{supervisor_settings.rate_max_mg_min:g}, got {args.resume_rate}")
    state_file = None
    if args.state is not None:
        folder = os.path.dirname(os.path.abspath(args.state))
        if os.path.isdir(args.state) or not os.path.isdir(folder):
            raise UsageError(f"--state: {args.state} must be a file in an existing folder")
        state_file = StateFile(args.state, every_s=settings.state_every_s, max_age_s=settings.state_max_age_s)
    if not (math.isfinite(args.wait_endpoints) and args.wait_endpoints >= 0):
        raise UsageError(f"--wait-endpoints must be a number of seconds >= 0, got {args.wait_endpoints}")
    config = device_config(args)
    supervisor = Supervisor(supervisor_settings, bis_mode=config["bis_mode"])
    try:
        log = ControlLog(args.log)
    except OSError as error:
        raise UsageError(f"--log: cannot open {args.log}: {error.strerror or error}") from None
    try:
        try:
            clock = join_clock(config["clock"], name="controller")
        except ClockError as error:
            log.write("error", None, error=f"joining the clock: {error}")
            print(f"hil controller: error: {error}", file=sys.stderr)
            return 1
        try:
            bis, pump = _open_clients(config, clock)
        except UsageError:
            clock.close()
            raise
        except Exception as error:   # a port or bus that cannot be opened: one line, exit 1
            log.write("error", None, error=f"opening the devices: {error}")
            print(f"hil controller: error: cannot open the devices: {error}", file=sys.stderr)
            clock.close()
            return 1
        loop = ControlLoop(bis, pump, algorithm, supervisor, log, settings=settings,
                           endpoints_path=args.endpoints, clock=clock, state_file=state_file,
                           resume_rate_mg_min=args.resume_rate)
        loop.install_signal_handlers()
        try:
            reason = loop.run()
        except Exception as error:   # logged by the loop with its traceback
            print(f"hil controller: error: {error}", file=sys.stderr)
            return 1
        print(f"hil controller: ended: {reason}", file=sys.stderr)
        return 0
    finally:
        log.close()
