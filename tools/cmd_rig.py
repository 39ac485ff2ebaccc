"""`hil rig`: the patient and both device emulators under one clock."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from emulators.clock_server import HangGuard
from emulators.rig import BIS_MODES, CLOCKS, PUMP_FACES, Rig
from emulators.serial_device import SerialLineError, SerialLineGone, protocol_baud
from protocol.links import LinkError
from protocol.asena import DEFAULT_DIALECT, DIALECT_HELP, DIALECTS
from tools.rig_setup import check_serial_ports, rig_config, serial_port_error
from tools.scenario import ScenarioError, load_scenario
from tools.usage import UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "rig", help="run the simulated patient, the BIS monitor and the syringe pump",
        description="Run the rig. The patient, noise, stimulation and seed come from a scenario "
                    "(--scenario) and the options below, which override it.")
    p.add_argument("--scenario", default="nominal-induction", metavar="NAME|FILE",
                   help="a built-in scenario name (hil scenarios) or a TOML file (default nominal-induction)")
    p.add_argument("--patient", type=int, metavar="N", help="table patient 1-13 (overrides the scenario's)")
    p.add_argument("--duration", type=int, metavar="SECONDS", help="simulation time, then the rig ends")
    p.add_argument("--clock", choices=CLOCKS)
    p.add_argument("--speed", type=float, help="realtime: simulated seconds per wall second")
    p.add_argument("--window-limit", type=float, metavar="SECONDS", help=argparse.SUPPRESS)
    p.add_argument("--hang-guard", type=float, metavar="SECONDS",
                   help="lockstep: end the run when a participant lets no time move for this long "
                        "(wall clock, default 60)")
    p.add_argument("--pump", choices=PUMP_FACES, default="both", help="the pump's wire face (default both)")
    dialect_argument(p)
    p.add_argument("--pump-port", metavar="PATH|URL",
                   help="the Asena face on an existing serial device (a path or a pyserial URL), 38400 baud "
                        "8N1, exclusive (default: a new pseudo-terminal); needs --pump serial or both")
    p.add_argument("--bis-mode", choices=BIS_MODES)
    p.add_argument("--bis-processing", choices=("ideal", "realistic"))
    p.add_argument("--bis-port", metavar="PATH|URL",
                   help="the BIS monitor on an existing serial device (a path or a pyserial URL), at the "
                        "mode's baud rate (57600 binary, 9600 ASCII) 8N1, exclusive (default: a new "
                        "pseudo-terminal)")
    p.add_argument("--noise", action="store_true", help="add BIS measurement noise (needs --seed)")
    p.add_argument("--seed", type=int, help="noise seed")
    p.add_argument("--can", metavar="JSON", help='a python-can configuration, e.g. '
                   '\'{"interface": "socketcan", "channel": "vcan0"}\' (default: an embedded loopback hub)')
    p.add_argument("--endpoints", metavar="FILE", help="write the ports and bus as JSON once open")
    p.add_argument("--record", metavar="DIR", help="write trend.csv, events.jsonl, can.log, serial captures")
    p.add_argument("--run-dir", metavar="DIR", help="where the port symlinks go (default: a new temp dir)")
    sync_argument(p, "--pump")
    p.add_argument("--no-wait", action="store_true",
                   help="lockstep: start ticking without waiting for a controller to take the pump")
    p.add_argument("--tick-log", action="store_true",
                   help="write ticks.csv in the record folder: each tick's wall-clock times (for hil bench)")
    p.set_defaults(func=run)


def dialect_argument(parser) -> None:
    """--dialect: the Asena face's dialect. Checked by dialect_option (one line, exit 2), not
    by argparse's choices (a usage block and an error line)."""
    parser.add_argument(
        "--dialect", metavar="{" + ",".join(DIALECTS) + "}",
        help="the Asena serial face's dialect: " + "; ".join(f"{k}, {v}" for k, v in DIALECT_HELP.items())
             + f" (default {DEFAULT_DIALECT}; protocol/spec/asena.md, Dialects)")


def dialect_option(dialect: str | None, face: str, face_option: str) -> str | None:
    """--dialect checked against the choices and the pump face (`face_option` names the
    option that chose the face); None when not given (the default)."""
    if dialect is None:
        return None
    if dialect not in DIALECTS:
        raise UsageError(f"--dialect must be one of {', '.join(DIALECTS)} "
                         f"({'; '.join(f'{k}, {v}' for k, v in DIALECT_HELP.items())}), got {dialect!r}")
    if face not in ("serial", "both"):
        raise UsageError(f"--dialect is the Asena serial face's: it needs {face_option} serial or both "
                         f"(got {face_option} {face})")
    return dialect


def sync_argument(parser, face_option: str) -> None:
    parser.add_argument("--no-sync", action="store_true",
                        help="CAN: produce no SYNC, another node does (the controller, a real master); "
                             f"the pump answers every SYNC it receives (needs {face_option} can or both)")


def sync_option(no_sync: bool, face: str, face_option: str) -> bool | None:
    """--no-sync checked against the pump face: False (no SYNC producer), or None (the default)."""
    if not no_sync:
        return None
    if face not in ("can", "both"):
        raise UsageError(f"--no-sync is the CAN face's: it needs {face_option} can or both "
                         f"(got {face_option} {face})")
    return False


def can_option(text: str | None) -> dict | None:
    """--can JSON: a python-can configuration (protocol.links.open_can checks its contents)."""
    if not text:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise UsageError(f"--can is not valid JSON: {error}") from None


def run(args) -> int:
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as error:
        raise UsageError(str(error)) from None
    if args.window_limit is not None:
        raise UsageError("--window-limit is gone: lockstep is a time-advance barrier now (time moves when "
                         "every participant is idle and every channel drained); a stalled participant "
                         "is caught by --hang-guard SECONDS (wall clock, default 60)")
    overrides = dict(duration_s=args.duration, clock=args.clock, speed=args.speed,
                     hang_guard_s=args.hang_guard, pump_face=args.pump, bis_mode=args.bis_mode,
                     bis_processing=args.bis_processing,
                     pump_serial_dialect=dialect_option(args.dialect, args.pump, "--pump"),
                     bis_port=args.bis_port, pump_serial_port=args.pump_port)
    if args.pump_port is not None and args.pump not in ("serial", "both"):
        raise UsageError(f"--pump-port is the Asena serial face's: it needs --pump serial or both "
                         f"(got --pump {args.pump})")
    if args.patient is not None:
        from emulators.patient import table_patient
        try:
            overrides["patient"] = table_patient(args.patient)
        except ValueError as error:
            raise UsageError(str(error)) from None
        overrides["patient_label"] = str(args.patient)
    if args.noise:
        if args.seed is None:
            raise UsageError("--noise needs --seed S (every random choice takes a seed)")
        overrides["noise_seed"] = args.seed
    if args.no_wait:
        overrides["wait_for_control"] = False
    overrides["sync_producer"] = sync_option(args.no_sync, args.pump, "--pump")
    if args.tick_log:
        if not args.record:
            raise UsageError("--tick-log needs --record DIR (ticks.csv goes into the record folder)")
        overrides["tick_log"] = True
    can = can_option(args.can)
    try:
        config = rig_config(scenario, record_dir=Path(args.record) if args.record else None,
                            endpoints_path=Path(args.endpoints) if args.endpoints else None,
                            run_dir=Path(args.run_dir) if args.run_dir else None, can=can, **overrides)
    except ValueError as error:
        raise UsageError(str(error)) from None
    port_options = {"bis": "--bis-port", "pump": "--pump-port"}
    check_serial_ports(config, port_options)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    rig = Rig(config)
    rig.install_signal_handlers()
    try:
        try:
            endpoints = rig.open()
        except SerialLineError as error:   # taken between the check and now
            raise UsageError(serial_port_error(error, port_options[error.line],
                                               protocol_baud(error.line, config.bis_mode))) from None
        except LinkError as error:         # the CAN configuration python-can refused
            if config.can is None:
                raise
            raise UsageError(f"--can: {error}") from None
        print(f"rig: {config.clock} clock, patient {config.patient_label}, {config.duration_s} s; "
              f"endpoints: {json.dumps(endpoints)}", file=sys.stderr, flush=True)
        rig.run()
    except (HangGuard, SerialLineGone) as error:
        print(f"rig: error: {error}", file=sys.stderr)
        return 1
    finally:
        rig.close()
    print(f"rig: ended after {rig.stats['ticks']} ticks ({rig.stats['instants']} instants within ticks)",
          file=sys.stderr)
    return 0
