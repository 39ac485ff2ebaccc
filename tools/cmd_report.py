"""`hil report DIR`: rebuild a study's report.md and figures from its records alone, or a
session's report.md (a session folder: scenario.toml, no sessions/)."""
from __future__ import annotations

import json
from pathlib import Path

from tools.usage import UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="rebuild a study's or a session's report.md from its records")
    p.add_argument("dir", metavar="DIR", help="a study folder (hil study ... --out DIR) or a session "
                                              "folder (hil session ... --out DIR)")
    p.set_defaults(func=run)


def run(args) -> int:
    from tools.report import build_report
    folder = Path(args.dir)
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such folder")
    if not (folder / "sessions").is_dir() and not (folder / "study.json").exists():
        if (folder / "scenario.toml").exists():
            from tools.report import build_session_report
            print(build_session_report(folder))
            return 0
        raise UsageError(f"{folder}: not a study folder (no sessions/ and no study.json) nor a "
                         f"session folder (no scenario.toml)")
    if _study_kind(folder) == "faults":
        from tools.fault_study import build_fault_report
        print(build_fault_report(folder))
    else:
        print(build_report(folder))
    return 0


def _study_kind(folder: Path) -> str:
    """"paper" or "faults", from study.json (a folder without one is a paper study)."""
    try:
        return json.loads((folder / "study.json").read_text()).get("study", "paper")
    except (OSError, ValueError, AttributeError):
        return "paper"
