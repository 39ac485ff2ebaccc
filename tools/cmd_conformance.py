"""`hil conformance SUITE`: run a protocol conformance suite against a device.

    hil conformance pump-serial --endpoints run/endpoints.json
    hil conformance pump-serial --port /dev/ttyUSB0
    hil conformance pump-can --can '{"interface": "socketcan", "channel": "can0"}' --node-id 16
    hil conformance pump-can --endpoints run/endpoints.json --clause CAN-7.3 --json report.json
    hil conformance pump-serial --list

Prints a table (one row per clause: pass, fail or n/a, with the evidence);
exit status 0 when no clause failed, 1 when one did, 2 for a usage error.
The suites and their clauses are in tools/conformance/.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from protocol.links import LinkError
from tools.conformance import SUITE_MODULES, SuiteUnavailable, Target, TargetError, get_suite, run_suite
from tools.usage import UsageError


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "conformance", help="check a device (emulated or real) against the project's protocol specification")
    parser.add_argument("suite", choices=tuple(SUITE_MODULES), help="which device face to test")
    where = parser.add_argument_group("the device (one of)")
    where.add_argument("--endpoints", metavar="FILE", help="the endpoints JSON a rig or `hil pump` wrote")
    where.add_argument("--port", metavar="PATH", help="a serial port path or pyserial URL")
    where.add_argument("--can", metavar="JSON", help='a python-can configuration, e.g. '
                       '\'{"interface": "socketcan", "channel": "can0"}\'')
    parser.add_argument("--node-id", type=int, metavar="N", help="CANopen node id of the device (default 16)")
    parser.add_argument("--eds", metavar="FILE", help="the device's EDS (default: from the endpoints, else "
                        "protocol/pump.eds)")
    parser.add_argument("--speed", type=float, metavar="X",
                        help="simulated seconds per wall second of an emulated device (default: from the "
                             "endpoints, else 1)")
    parser.add_argument("--clause", action="append", metavar="ID", help="run only this clause (repeatable)")
    parser.add_argument("--list", action="store_true", help="list the suite's clauses and exit")
    parser.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    parser.add_argument("--clause-timeout", type=float, metavar="S", help="time limit per clause (wall s)")
    parser.add_argument("--max-wait", type=float, metavar="S", default=60.0,
                        help="clauses that would wait longer (e.g. a watchdog) are n/a (default 60)")
    parser.add_argument("--master-node-id", type=int, metavar="N", default=1,
                        help="CAN: the node id whose heartbeat the tester produces (default 1)")
    parser.add_argument("--sync-period", type=float, metavar="S", default=1.0,
                        help="CAN: period of the tester's own SYNC when none is on the bus (default 1.0)")
    parser.add_argument("--bis-mode", choices=("binary", "ascii"),
                        help="bis: the monitor's serial mode (default: from the endpoints)")
    parser.error = _one_line_error(parser.prog)
    parser.set_defaults(func=run)


def _one_line_error(prog: str):
    def error(message: str):
        print(f"{prog}: error: {message}", file=sys.stderr)
        sys.exit(2)
    return error


def _target(args) -> Target:
    given = [name for name in ("endpoints", "port", "can") if getattr(args, name)]
    if len(given) != 1:
        raise UsageError(f"name the device with exactly one of --endpoints FILE, --port PATH or --can JSON "
                         f"(got {', '.join('--' + g for g in given) or 'none'})")
    serial_suite = args.suite in ("pump-serial", "bis")
    if serial_suite and (args.can or args.node_id is not None or args.eds):
        raise UsageError(f"{args.suite} is a serial device: use --endpoints FILE or --port PATH "
                         f"(--can, --node-id and --eds are for pump-can)")
    if not serial_suite and args.port:
        raise UsageError("pump-can is a CAN device: use --endpoints FILE or --can JSON --node-id N")
    endpoints = can = None
    if args.endpoints:
        try:
            endpoints = json.loads(Path(args.endpoints).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as error:
            raise UsageError(f"cannot read --endpoints {args.endpoints}: {error}") from None
        if not isinstance(endpoints, dict):
            raise UsageError(f"--endpoints {args.endpoints}: expected a JSON object")
    if args.can:
        try:
            can = json.loads(args.can)
        except json.JSONDecodeError as error:
            raise UsageError(f"--can is not valid JSON: {error}") from None
        if not isinstance(can, dict):
            raise UsageError(f'--can must be a JSON object such as {{"interface": "socketcan", "channel": "can0"}}')
    if args.node_id is not None and not 1 <= args.node_id <= 127:
        raise UsageError(f"--node-id must be 1..127, got {args.node_id}")
    if not 1 <= args.master_node_id <= 127:
        raise UsageError(f"--master-node-id must be 1..127, got {args.master_node_id}")
    for name in ("speed", "clause_timeout", "max_wait", "sync_period"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be > 0, got {value:g}")
    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise UsageError(f"--json {args.json}: no such directory")
    if args.eds and not Path(args.eds).is_file():
        raise UsageError(f"--eds {args.eds}: no such file")
    options = {"max_wait_s": args.max_wait, "master_node_id": args.master_node_id,
               "sync_period_s": args.sync_period}
    if args.bis_mode:
        options["bis_mode"] = args.bis_mode
    return Target(endpoints=endpoints, port=args.port, can=can, node_id=args.node_id, eds=args.eds,
                  speed=args.speed, options=options)


def run(args) -> int:
    try:
        suite = get_suite(args.suite)
    except SuiteUnavailable as error:
        raise UsageError(str(error)) from None
    if args.list:
        print(suite.listing())
        return 0
    target = _target(args)
    try:
        suite.select(args.clause)
    except ValueError as error:
        raise UsageError(str(error)) from None
    try:
        report = run_suite(suite, target, args.clause, clause_timeout_s=args.clause_timeout,
                           on_result=lambda r: print(f"{r.id} {r.status}", file=sys.stderr, flush=True))
    except (TargetError, LinkError, OSError) as error:     # the device cannot be reached as named
        raise UsageError(str(error)) from None
    print(report.table())
    if args.json:
        try:
            report.write_json(args.json)
        except OSError as error:
            raise UsageError(f"cannot write --json {args.json}: {error}") from None
    return 0 if report.ok else 1
