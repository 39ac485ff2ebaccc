"""`hil pump` and `hil bis-monitor`: one device alone, as a daemon, for driver
work and conformance tests. Both are the rig with the other device left out,
so they behave on the wire exactly as in a session."""
from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path

from emulators.patient import NOMINAL_PATIENT, table_patient
from emulators.pump_model import PumpConfig
from emulators.rig import CLOCKS, Rig, RigConfig
from emulators.serial_device import SerialLineError, SerialLineGone, protocol_baud
from protocol.links import LinkError
from tools.cmd_patient import read_rates
from tools.cmd_rig import can_option, dialect_argument, dialect_option, sync_argument, sync_option
from tools.records import read_trend
from tools.rig_setup import check_serial_ports, serial_port_error
from tools.scenario import DEFAULT_WATCHDOG_MS, WATCHDOG_MS_RANGE
from tools.usage import UsageError

FOREVER_S = 10**9  # a daemon runs until it is stopped


def _common(parser) -> None:
    parser.add_argument("--clock", choices=CLOCKS, default="realtime")
    parser.add_argument("--speed", type=float, default=1.0, help="realtime: simulated seconds per wall second")
    parser.add_argument("--duration", type=int, default=FOREVER_S, metavar="SECONDS",
                        help="simulation time, then the daemon ends (default: until stopped)")
    parser.add_argument("--endpoints", metavar="FILE", help="write the ports and bus as JSON once open")
    parser.add_argument("--record", metavar="DIR", help="write the device's record (trend, events, captures)")
    parser.add_argument("--run-dir", metavar="DIR", help="where the port symlinks go (default: a new temp dir)")


def register(subparsers) -> None:
    pump = subparsers.add_parser("pump", help="the virtual syringe pump alone (CANopen and/or Asena serial)")
    pump.add_argument("--face", choices=("can", "serial", "both"), default="both")
    pump.add_argument("--can", metavar="JSON", help="a python-can configuration (default: an embedded loopback hub)")
    pump.add_argument("--node-id", type=int, default=None, help="CANopen node id of the pump")
    pump.add_argument("--concentration", type=float, default=10.0, metavar="MG_PER_ML")
    pump.add_argument("--syringe", type=int, default=50, metavar="ML")
    pump.add_argument("--on-host-loss", choices=("stop", "keep"), default="stop")
    pump.add_argument("--watchdog-ms", type=int, default=DEFAULT_WATCHDOG_MS, metavar="MS",
                      help="Asena face: the remote-control watchdog, simulation ms without a REMOTE_CTRL "
                           "keep-alive before AL_COMTO, reported by COMMS_RESPONSE_MAX; "
                           f"{WATCHDOG_MS_RANGE[0]}..{WATCHDOG_MS_RANGE[1]} (default {DEFAULT_WATCHDOG_MS}, "
                           "as a real GH). On CAN the host sets it (consumer heartbeat time)")
    dialect_argument(pump)
    pump.add_argument("--serial-port", metavar="PATH|URL",
                      help="the Asena face on an existing serial device (a path such as /dev/ttyUSB0 or one "
                           "end of a null-modem pair, or a pyserial URL), opened at 38400 baud 8N1, "
                           "exclusive (default: a new pseudo-terminal); needs --face serial or both")
    sync_argument(pump, "--face")
    _common(pump)
    pump.set_defaults(func=run_pump)

    bis = subparsers.add_parser("bis-monitor", help="the virtual BIS monitor alone, fed by a scripted patient")
    bis.add_argument("--mode", choices=("binary", "ascii"), default="binary")
    bis.add_argument("--ascii-period", type=int, choices=(1, 5), default=5, metavar="SECONDS")
    bis.add_argument("--processing", choices=("ideal", "realistic"), default="ideal")
    bis.add_argument("--patient", type=int, default=NOMINAL_PATIENT, metavar="N")
    source = bis.add_mutually_exclusive_group()
    source.add_argument("--rate", type=float, metavar="MG_PER_MIN", help="a constant infusion into the patient")
    source.add_argument("--rates", metavar="FILE.csv", help="piecewise-constant rates (columns t_s, rate_mg_min)")
    source.add_argument("--replay", metavar="TREND.csv", help="replay the bis_measured column of a session trend")
    bis.add_argument("--noise", action="store_true")
    bis.add_argument("--seed", type=int)
    bis.add_argument("--port", metavar="PATH|URL",
                     help="the monitor on an existing serial device (a path such as /dev/ttyUSB0 or one end "
                          "of a null-modem pair, or a pyserial URL), opened at the mode's baud rate (57600 "
                          "binary, 9600 ASCII) 8N1, exclusive (default: a new pseudo-terminal)")
    _common(bis)
    bis.set_defaults(func=run_bis_monitor)


def _serve(config: RigConfig, what: str, port_options: dict[str, str]) -> int:
    """Run the daemon; `port_options`: the rig's serial line -> the option naming its device."""
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    check_serial_ports(config, port_options)
    rig = Rig(config)
    rig.install_signal_handlers()
    try:
        try:
            endpoints = rig.open()
        except SerialLineError as error:   # taken between the check and now
            raise UsageError(serial_port_error(error, port_options.get(error.line, error.line),
                                               protocol_baud(error.line, config.bis_mode))) from None
        except LinkError as error:         # the CAN configuration python-can refused
            if config.can is None:
                raise
            raise UsageError(f"--can: {error}") from None
        print(f"{what}: {json.dumps(endpoints)}", file=sys.stderr, flush=True)
        rig.run()
    except SerialLineGone as error:
        print(f"hil {what}: error: {error}", file=sys.stderr)
        return 1
    finally:
        rig.close()
    return 0


def _paths(args) -> dict:
    return dict(record_dir=Path(args.record) if args.record else None,
                endpoints_path=Path(args.endpoints) if args.endpoints else None,
                run_dir=Path(args.run_dir) if args.run_dir else None,
                clock=args.clock, speed=args.speed, duration_s=args.duration, wait_for_control=False)


def run_pump(args) -> int:
    can = can_option(args.can)
    dialect = dialect_option(args.dialect, args.face, "--face")
    no_sync = sync_option(args.no_sync, args.face, "--face")
    low_ms, high_ms = WATCHDOG_MS_RANGE
    if not low_ms <= args.watchdog_ms <= high_ms:
        raise UsageError(f"--watchdog-ms must be an integer from {low_ms} to {high_ms} (ms), "
                         f"got {args.watchdog_ms}")
    try:
        pump = PumpConfig(concentration_mg_ml=args.concentration, syringe_ml=args.syringe,
                          on_host_loss=args.on_host_loss, watchdog_timeout_s=args.watchdog_ms / 1000)
        extra = {"pump_node_id": args.node_id} if args.node_id is not None else {}
        if dialect is not None:
            extra["pump_serial_dialect"] = dialect
        if args.serial_port is not None:
            if args.face not in ("serial", "both"):
                raise UsageError(f"--serial-port is the Asena serial face's: it needs --face serial or both "
                                 f"(got --face {args.face})")
            extra["pump_serial_port"] = args.serial_port
        if no_sync is False:
            extra["sync_producer"] = False
        config = RigConfig(patient=table_patient(NOMINAL_PATIENT), pump_face=args.face, pump=pump, can=can,
                           bis_monitor=False, **extra, **_paths(args))
    except ValueError as error:
        raise UsageError(str(error)) from None
    return _serve(config, "pump", {"pump": "--serial-port"})


def run_bis_monitor(args) -> int:
    if args.noise and args.seed is None:
        raise UsageError("--noise needs --seed S (every random choice takes a seed)")
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate >= 0):
        raise UsageError(f"--rate must be a non-negative number of mg/min, got {args.rate:g}")
    profile = ((0.0, args.rate or 0.0),)
    if args.rates:
        profile = tuple(read_rates(args.rates))
    replay = None
    if args.replay:
        try:
            trend = read_trend(args.replay)
            replay = tuple(None if math.isnan(v) else float(v) for v in trend["bis_measured"])
        except (OSError, ValueError, KeyError) as error:
            raise UsageError(f"cannot replay {args.replay}: {error}") from None
        if not replay:
            raise UsageError(f"cannot replay {args.replay}: the trend has no rows")
    try:
        config = RigConfig(patient=table_patient(args.patient), pump_face="none", rate_profile=profile,
                           replay_bis=replay, noise_seed=args.seed if args.noise else None,
                           bis_mode=args.mode, bis_ascii_period_s=args.ascii_period,
                           bis_processing=args.processing, bis_port=args.port, **_paths(args))
    except ValueError as error:
        raise UsageError(str(error)) from None
    return _serve(config, "bis-monitor", {"bis": "--port"})
