"""Two checkouts of the project, the same lockstep sessions, in turn: the rig loop's speed of
each and their ratio, measured in one run (this machine's speed moves during the day, so only
a ratio measured in one run compares two versions).

    git worktree add /tmp/base <commit>
    python -m tools.bench_ab --base /tmp/base --runs 5

Each run is `hil session SCENARIO` from the checkout (its own code: `python -m tools.cli` with
the checkout as the working directory), the speed the rig's `rig_end` event gives: ticks per
wall second of its loop (simulated s per wall s).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SCENARIOS = ("nominal-induction", "nominal-induction-serial")
HERE = Path(__file__).resolve().parents[1]


def rig_loop_speed(checkout: Path, scenario: str) -> float:
    """One session from `checkout`: simulated s per wall s of the rig's loop."""
    with tempfile.TemporaryDirectory(prefix="hil-ab-") as out:
        done = subprocess.run([sys.executable, "-m", "tools.cli", "session", scenario, "--out", out,
                               "--no-plots"], cwd=checkout, capture_output=True, text=True, timeout=600)
        for line in (Path(out) / "events.jsonl").read_text().splitlines():
            event = json.loads(line)
            if event.get("kind") == "rig_end":
                return event["ticks"] / event["wall_s"]
    raise RuntimeError(f"{checkout}: {scenario} left no rig_end event:\n{done.stdout[-2000:]}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.bench_ab", description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, type=Path, help="the other checkout (a git worktree)")
    parser.add_argument("--new", type=Path, default=HERE, help="this checkout (default: the one of this file)")
    parser.add_argument("--runs", type=int, default=5, help="sessions per version and scenario (default 5)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    for path in (args.base, args.new):
        if not (path / "tools" / "cli.py").is_file():
            parser.error(f"{path} is not a checkout of this project (no tools/cli.py)")
    for scenario in SCENARIOS:
        base, new = [], []
        for _ in range(args.runs):          # in turn, so both meet the same machine
            base.append(rig_loop_speed(args.base, scenario))
            new.append(rig_loop_speed(args.new, scenario))
        b, n = statistics.median(base), statistics.median(new)
        print(f"{scenario}: base {b:.0f} {[round(x) for x in base]}, new {n:.0f} {[round(x) for x in new]}, "
              f"ratio {n / b:.2f} (simulated s per wall s of the rig loop, medians of {args.runs})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
