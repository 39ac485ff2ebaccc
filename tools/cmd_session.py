"""`hil session SCENARIO [--out DIR]`: one closed-loop session through the bus."""
from __future__ import annotations

import time
from pathlib import Path

from tools.scenario import ScenarioError, load_scenario
from tools.session import run_session, summary_lines
from tools.usage import UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser("session", help="run a scenario: rig and controller as separate processes")
    p.add_argument("scenario", metavar="SCENARIO", help="a built-in name (hil scenarios) or a TOML file")
    p.add_argument("--out", metavar="DIR", help="the session folder (default sessions/NAME-YYYYmmdd-HHMMSS)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as error:
        raise UsageError(str(error)) from None
    if scenario.patient.population is not None:
        raise UsageError(f"{args.scenario} is a population ({scenario.patient.population.count} patients): "
                         f"run it with `hil study` or pick one patient")
    out = Path(args.out) if args.out else Path("sessions") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    result = run_session(scenario, out, plots=not args.no_plots)
    for line in summary_lines(scenario, result):
        print(line)
    if (out / "session.png").exists():
        print(f"  plot: {out / 'session.png'}")
    if (out / "report.md").exists():
        print(f"  report: {out / 'report.md'}")
    return 0 if result.ok else 1
