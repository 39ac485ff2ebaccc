"""`hil scenarios`: the built-in scenarios (names, one a line), one shown, or files checked."""
from __future__ import annotations

import sys

from tools.cli import UsageError
from tools.scenario import ScenarioError, builtin_path, builtin_scenarios, load_scenario


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "scenarios", help="list the built-in scenarios (see tools/scenarios/README.md)",
        description="Without options, print the built-in scenario names, one a line.")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--show", metavar="NAME", help="print a built-in scenario's file")
    group.add_argument("--check", metavar="FILE_OR_NAME", nargs="+",
                       help="validate scenario files (or built-in names); print each one's "
                            "name and duration")
    parser.set_defaults(func=run)


def run(args) -> int:
    out = sys.stdout
    if args.show is not None:
        try:
            path = builtin_path(args.show)
        except ScenarioError as error:
            raise UsageError(str(error)) from None
        out.write(path.read_text(encoding="utf-8"))
        return 0
    if args.check is not None:
        for item in args.check:
            try:
                scenario = load_scenario(item)
            except ScenarioError as error:
                raise UsageError(str(error)) from None
            sessions = len(scenario.expand())
            out.write(f"{item}: ok: {scenario.name}, {scenario.phase}, {scenario.duration_s:g} s"
                      + (f", {sessions} sessions" if sessions > 1 else "") + "\n")
        return 0
    for name in builtin_scenarios():
        out.write(name + "\n")
    return 0
