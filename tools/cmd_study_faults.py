"""`hil study faults [--out DIR] [--jobs N] [--quick]`: each fault against each controller.

Registered in the `study` group by tools/cmd_study.py (STUDY_MODULES). The study
itself is tools/fault_study.py; its scenarios are tools/scenarios/faults/*.toml.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from tools.usage import UsageError


def register_study(studies) -> None:
    p = studies.add_parser(
        "faults", help="every fault scenario x AMCNFC/PID/event-PID x patients 13 and 9, each a "
                       "lockstep bus session; then report.md with each expected outcome checked",
        description="Run each fault scenario of tools/scenarios/faults/ (or --scenarios DIR) with "
                    "each controller on each patient (a BIS-loss fault on both pump faces, CAN and "
                    "Asena serial), in parallel, then write report.md in the "
                    "output folder: per fault, who detected it and after how long, the supervisor's "
                    "decisions, BIS and rate during and after, recovery, alarms, whether the record "
                    "is complete, PASS/FAIL for each expectation written in the scenario, for BIS "
                    "loss the hold and fallback times on both faces side by side, and the patient "
                    "in the 10 min from the fault's start (BIS outside 40-60, nadir, peak, drug) "
                    "beside a fault-free baseline session (one per timeline, controller, patient "
                    "and face), with a figure per fault; the controller's operator alarms. Exit "
                    "status: 0 when every session completed (failed expectations are reported, not "
                    "an error; see --strict), 1 if a session did not complete.")
    p.add_argument("--out", metavar="DIR", help="the study folder (default studies/faults-YYYYmmdd-HHMMSS)")
    p.add_argument("--jobs", metavar="N", type=int, default=None,
                   help=f"sessions run at once (default: the machine's CPUs, {os.cpu_count()})")
    p.add_argument("--quick", action="store_true",
                   help="a few faults on patient 13 with the three controllers, bis-unplugged on "
                        "both pump faces (for tests)")
    p.add_argument("--scenarios", metavar="DIR",
                   help="a folder of fault scenarios (*.toml) instead of tools/scenarios/faults")
    p.add_argument("--no-baselines", action="store_true",
                   help="run no fault-free baselines (the patient tables then have no numbers "
                        "without the fault)")
    p.add_argument("--strict", action="store_true", help="exit 1 also when an expectation failed")
    p.add_argument("--rebuild", action="store_true",
                   help="run nothing: rebuild report.md of the study in --out from its records")
    p.add_argument("--no-progress", action="store_true", help="no progress output on stderr")
    p.set_defaults(func=run_faults)


def run_faults(args) -> int:
    from tools.fault_study import (build_fault_report, fault_study_scenarios, is_baseline,
                                   load_fault_study, run_fault_study, summarize_study)
    from tools.scenario import ScenarioError
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    if args.rebuild:
        if not args.out:
            raise UsageError("--rebuild needs --out DIR, the study folder to rebuild")
        out = Path(args.out)
        if not (out / "sessions").is_dir():
            raise UsageError(f"--out {out}: not a study folder (no sessions/)")
        report = build_fault_report(out)
        summary = summarize_study(load_fault_study(out)[1])
        failed_sessions: list[dict] = []
    else:
        out = Path(args.out) if args.out else Path("studies") / f"faults-{time.strftime('%Y%m%d-%H%M%S')}"
        if (out / "study.json").exists():
            raise UsageError(f"{out} already holds a study (study.json): choose another --out, "
                             f"or rebuild its report with `hil study faults --rebuild --out {out}`")
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out}: exists and is not a folder")
        if args.scenarios is not None and not Path(args.scenarios).is_dir():
            raise UsageError(f"--scenarios {args.scenarios}: no such folder")
        try:
            scenarios = fault_study_scenarios(quick=args.quick, folder=args.scenarios)
        except ScenarioError as error:
            raise UsageError(str(error)) from None
        result = run_fault_study(scenarios, out, jobs=args.jobs, progress=not args.no_progress,
                                 quick=args.quick, baselines=not args.no_baselines)
        report, summary, failed_sessions = result.report, result.summary, result.failed_sessions
    baselines = sum(1 for p in (out / "sessions").iterdir() if p.is_dir() and is_baseline(p.name))
    print(f"study faults: {summary.sessions} sessions (and {baselines} fault-free baselines), "
          f"{summary.passed} of {summary.checks} expectations passed, {len(summary.failed)} failed; "
          f"report: {report}")
    for row, check in summary.failed:
        print(f"  FAIL {row.session}: {check.check} expected {check.expected!r}, observed "
              f"{check.observed!r}" + (f" ({check.detail})" if check.detail else ""))
    incomplete = sorted({e["name"] for e in failed_sessions} | set(summary.incomplete_sessions))
    for name in incomplete:
        print(f"  session did not complete: {name}")
    if incomplete:
        return 1
    return 1 if args.strict and summary.failed else 0
