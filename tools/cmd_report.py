"""`hil report DIR`: rebuild a study's report.md and figures from its records alone."""
from __future__ import annotations

from pathlib import Path

from tools.usage import UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="rebuild a study's report.md from its records")
    p.add_argument("dir", metavar="DIR", help="a study folder (hil study ... --out DIR)")
    p.set_defaults(func=run)


def run(args) -> int:
    from tools.report import build_report
    folder = Path(args.dir)
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such folder")
    if not (folder / "sessions").is_dir() and not (folder / "study.json").exists():
        raise UsageError(f"{folder}: not a study folder (no sessions/ and no study.json)")
    print(build_report(folder))
    return 0
