"""`hil fault`: inject a fault into a running rig, at run time.

    hil fault --endpoints /tmp/hil-x/endpoints.json sensor_off --param duration_s=30
    hil fault --endpoints FILE serial_loss --param port=bis --param rate=0.05 --param duration_s=20
    hil fault --endpoints FILE status        # the rig's active and queued faults

The fault is checked here and again by the rig exactly as a scenario's event
(emulators/faults.py `validate_fault`), sent to the rig's control endpoint
(UDP on 127.0.0.1, the endpoints file's "control"), and starts at the rig's
next tick; the rig writes its start and end to the event log.
"""
from __future__ import annotations

import json
from pathlib import Path

from emulators.faults import FAULT_KINDS, FaultError, describe_params, send_control, validate_fault
from tools.usage import UsageError

COMMANDS = ("status", "continue")


def register(subparsers) -> None:
    kinds = "; ".join(f"{kind}: {describe_params(kind)}" for kind in FAULT_KINDS)
    p = subparsers.add_parser(
        "fault", help="inject a fault into a running rig",
        description="Send one fault to a running rig (hil rig, hil session); it starts at the "
                    "rig's next tick. Kinds and their parameters: " + kinds)
    p.add_argument("--endpoints", required=True, metavar="FILE", help="the endpoints file the rig wrote")
    p.add_argument("kind", metavar="KIND", help=f"a fault kind, or {' / '.join(COMMANDS)}")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of the fault (repeat); VALUE is a number or a name")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait this long for the reply")
    p.set_defaults(func=run)


def parse_params(items: list[str]) -> dict:
    params = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--param {item!r}: expected KEY=VALUE")
        try:
            value = json.loads(text)
        except ValueError:
            value = text          # a name: port=bis
        params[key] = value
    return params


def control_address(endpoints: Path) -> dict:
    try:
        data = json.loads(endpoints.read_text())
    except OSError as error:
        raise UsageError(f"--endpoints {str(endpoints)!r}: cannot read it ({error.strerror}); "
                         "is the rig running?") from None
    except ValueError as error:
        raise UsageError(f"--endpoints {str(endpoints)!r}: not JSON ({error})") from None
    address = data.get("control") if isinstance(data, dict) else None
    if not isinstance(address, dict) or "port" not in address:
        raise UsageError(f"--endpoints {str(endpoints)!r}: no \"control\" endpoint (a rig run "
                         "with its control endpoint off, or an older rig)")
    return address


def run(args) -> int:
    if args.kind in COMMANDS:
        if args.param:
            raise UsageError(f"{args.kind} takes no --param")
        message = {"command": args.kind}
    else:
        params = parse_params(args.param)
        try:
            validate_fault(args.kind, params)
        except FaultError as error:
            raise UsageError(str(error)) from None
        message = {"kind": args.kind, "params": params}
    address = control_address(Path(args.endpoints))
    try:
        reply = send_control(address, message, timeout_s=args.timeout)
    except (OSError, ValueError) as error:
        print(f"hil fault: no answer from the rig: {error}")
        return 1
    if not reply.get("ok"):
        raise UsageError(f"the rig refused it: {reply.get('error')}")
    if "id" in reply:
        print(f"fault {reply['id']} ({args.kind}) accepted; it starts at the rig's next tick "
              f"(rig at t = {reply.get('t_s'):g} s)")
    else:
        print(json.dumps(reply, indent=1, sort_keys=True))
    return 0
