"""`hil study paper [--out DIR] [--jobs N] [--quick]`: the paper's study through the bus.

`study` is a group of studies, one sub-command each. A study module adds its
own parser with `register_study(study_subparsers)`; list it in STUDY_MODULES
(the paper study is registered here).
"""
from __future__ import annotations

import importlib
import os
import time
from pathlib import Path

from tools.usage import UsageError

STUDY_MODULES: list[str] = ["tools.cmd_study_faults"]   # hil study faults


def register(subparsers) -> None:
    p = subparsers.add_parser("study", help="run a study (many sessions) and write its report")
    studies = p.add_subparsers(dest="study", metavar="STUDY")
    studies.required = True
    register_paper(studies)
    for name in STUDY_MODULES:
        importlib.import_module(name).register_study(studies)


def register_paper(studies) -> None:
    p = studies.add_parser(
        "paper", help="the paper's study: 13 patients x induction/maintenance x noise off/on x "
                      "AMCNFC/PID/event-PID, each a lockstep bus session; then report.md",
        description="Every combination of the 13 table patients, induction and maintenance "
                    "(Struys profile), noise off and on, and the three controllers, each a full "
                    "bus session in lockstep, run in parallel; then report.md in the output folder.")
    p.add_argument("--out", metavar="DIR", help="the study folder (default studies/paper-YYYYmmdd-HHMMSS)")
    p.add_argument("--jobs", metavar="N", type=int, default=None,
                   help=f"sessions run at once (default: the machine's CPUs, {os.cpu_count()})")
    p.add_argument("--quick", action="store_true",
                   help="patients 9 and 13, short windows (24 sessions; for tests)")
    p.add_argument("--inprocess", action="store_true",
                   help="run the sessions in process (no processes, no bus): fast, for checking "
                        "the study; the report says so")
    p.add_argument("--no-progress", action="store_true", help="no progress output on stderr")
    p.set_defaults(func=run_paper)


def run_paper(args) -> int:
    from tools.study import paper_study_scenarios, run_study
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    out = Path(args.out) if args.out else Path("studies") / f"paper-{time.strftime('%Y%m%d-%H%M%S')}"
    if (out / "study.json").exists():
        raise UsageError(f"{out} already holds a study (study.json): choose another --out, "
                         f"or rebuild its report with `hil report {out}`")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    result = run_study(paper_study_scenarios(quick=args.quick), out, jobs=args.jobs,
                       progress=not args.no_progress, runner="inprocess" if args.inprocess else "bus",
                       session_plots=not args.quick, study="paper", quick=args.quick)
    failed = result.failed
    print(f"study paper: {len(result.sessions)} sessions, {len(failed)} failed, "
          f"{result.wall_s:.1f} s wall; report: {result.report}")
    for entry in failed:
        print(f"  failed: {entry['name']}: {entry['status']}"
              + (f" ({'; '.join(entry['problems'])})" if entry["problems"] else ""))
    return 0 if not failed else 1
