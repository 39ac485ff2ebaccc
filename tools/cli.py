"""The `hil` command line.

Each sub-command lives in its own module under `tools/` and exposes
`register(subparsers)`, which adds its parser and sets `func` (called with the
parsed arguments; returns the exit status). Adding a command is one line in
COMMAND_MODULES.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from tools.usage import UsageError  # noqa: F401  (re-exported for the commands)

COMMAND_MODULES = [
    "tools.cmd_patient",
    "tools.cmd_bench",
    "tools.cmd_demo",
    "tools.cmd_canbus",
    "tools.cmd_decode",
    "tools.cmd_scenarios",
    "tools.cmd_rig",
    "tools.cmd_daemons",
    "tools.cmd_session",
    "tools.cmd_study",
    "tools.cmd_report",
    "tools.cmd_conformance",
    "tools.cmd_controller",
    "tools.cmd_fault",
    "tools.nullmodem",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop rig for closed-loop propofol anesthesia.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except UsageError as error:
        print(f"hil {args.command}: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `hil patient simulate ... | head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
