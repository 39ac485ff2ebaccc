"""`hil demo` (what `make demo` runs): a closed-loop session through the bus on
the nominal patient, induction then the maintenance stimulation profile."""
from __future__ import annotations

from pathlib import Path

from tools.scenario import load_scenario
from tools.session import run_session, summary_lines

DEMO_SCENARIO = "nominal-surgery"


def register(subparsers) -> None:
    parser = subparsers.add_parser("demo", help=f"run the {DEMO_SCENARIO} session and show its results")
    parser.add_argument("--out", default="sessions/demo", metavar="DIR", help="the session folder")
    parser.set_defaults(func=run)


def run(args) -> int:
    scenario = load_scenario(DEMO_SCENARIO)
    print(f"Closed-loop propofol anesthesia: {scenario.description}.")
    print("The rig (patient, BIS monitor, syringe pump) and the controller run as two processes;\n"
          "the controller reads BIS frames from a pseudo-terminal and commands the pump over CANopen.\n"
          f"Simulating {scenario.duration_s / 60:.0f} minutes in lockstep...", flush=True)
    result = run_session(scenario, Path(args.out))
    for line in summary_lines(scenario, result):
        print(line)
    print("IAE in BIS*s; MDPE, MDAPE, WOBBLE in %; TV in mg/min; Q in mg; TT, ST20 in s (time to BIS < 55, "
          "to settle in 40-60).")
    plot = Path(args.out) / "session.png"
    if plot.exists():
        print(f"Plot of BIS and infusion rate: {plot}")
    print(f"Everything the session recorded is in {args.out}/ (trend.csv, can.log, controller.jsonl, ...).")
    return 0 if result.ok else 1
