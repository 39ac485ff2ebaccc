"""`hil bench [--quick] [--json]`: the rig's speed figures, with medians and spreads.

The figures (see tools/bench.py): the patient model and its peer simulator,
lockstep bus sessions with either pump face and the paper study's projected
wall time, the in-process runner, realtime jitter and control latency, and
the processes' peak memory. --quick runs the same with fewer and shorter
repeats (about a minute); it uses the peer's virtualenv only if a full run
already made it.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from tools.bench import FULL, QUICK, run_all


def register(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="measure the rig's speed and print the figures")
    parser.add_argument("--quick", action="store_true", help="fewer and shorter repeats (about a minute)")
    parser.add_argument("--json", action="store_true", help="one JSON object on standard output")
    parser.add_argument("--keep", metavar="DIR", help="keep the benchmark sessions' records in DIR")
    parser.set_defaults(func=run)


def run(args) -> int:
    plan = getattr(args, "plan", None) or (QUICK if args.quick else FULL)   # tests pass a smaller plan
    progress = (lambda message: print(f"bench: {message} ...", file=sys.stderr, flush=True))
    result = run_all(plan, work_dir=Path(args.keep) if args.keep else None, progress=progress)
    if args.json:
        print(json.dumps({**result["figures"], "details": result["details"]}, indent=1))
    else:
        for line in report_lines(result["details"]):
            print(line)
    return 0


def _s(spread: dict | None, fmt: str = ".3g", unit: str = "") -> str:
    """median (min - max, N runs)"""
    if not spread:
        return "-"
    return (f"{spread['median']:{fmt}}{unit} ({spread['min']:{fmt}} - {spread['max']:{fmt}}, "
            f"{spread['runs']} run{'s' if spread['runs'] != 1 else ''})")


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def report_lines(d: dict) -> list[str]:
    m = d["machine"]
    lines = [f"machine: {m['processor']}, {m['cpus']} cores, Python {m['python']}, {m['system']}; "
             f"load average at start {', '.join(map(str, m['load_average_at_start']))}",
             "figures: median (min - max, runs); wall times across processes: time.time()", ""]
    p, peer = d["patient"], d["peer"]
    lines.append(f"patient model, one patient:      {_s(p['patient_us_per_step'], '.3g', ' us')} per simulated second")
    lines.append(f"patient model, {p['population_size']} patients:   "
                 f"{_s(p['population_patient_s_per_s'], '.3g')} patient-seconds per wall second")
    if peer.get("available"):
        lines.append(f"peer {peer_name(peer)}: {_s(peer['peer_us_per_step'], '.3g', ' us')} per step; "
                     f"ours in the same seconds {_s(peer['ours_us_per_step'], '.3g', ' us')}")
        lines.append(f"  -> ours is {_s(peer['ratio'], '.0f', ' x')} faster (run by run)")
    else:
        lines.append(f"peer: not available ({peer['reason']})")
    lines.append("")
    for face in ("can", "serial"):
        run = d["lockstep"][face]
        lines.append(f"lockstep session, {face} pump ({run['sim_s']:g} s simulated, AMCNFC, nominal patient):")
        lines.append(f"  rig loop:      {_s(run['loop_sim_s_per_s'], '.0f')} simulated s per wall s")
        lines.append(f"  whole session: {_s(run['session_sim_s_per_s'], '.0f')} simulated s per wall s "
                     f"(wall {_s(run['session_wall_s'], '.2f', ' s')}; start-up and stop {run['overhead_s']['median']:.2f} s; "
                     f"{run['cores_busy']['median']:.2f} cores busy)")
        if run["instants"]:
            lines.append(f"  ({run['instants']} instants within ticks: a participant's own timers)")
        study = d["study"][face]
        lines.append(f"  paper study with this pump: {study['sessions']} sessions, {study['simulated_s'] / 3600:.1f} h "
                     f"simulated -> {_minutes(study['wall_s'])} with {study['jobs']} jobs "
                     f"({_minutes(study['one_job_s'])} with one)")
    inproc = d["inprocess"]
    lines.append(f"in-process runner ({inproc['sim_s']:g} s): {_s(inproc['sim_s_per_s'], '.0f')} simulated s per wall s")
    lines.append("")
    floor = d.get("floor")
    if floor:
        jitter, stall = floor["jitter_ms"], floor["stall_ms"]
        lines.append(f"the machine's floor: a bare loop with the rig's realtime wait, {floor['ticks']} ticks of "
                     f"{floor['period_s'] * 1e3:g} ms: period jitter p50 / p99 / max "
                     f"{jitter['p50']:.2f} / {jitter['p99']:.2f} / {jitter['max']:.2f} ms")
        lines.append(f"  a process that never sleeps lost its CPU over 1 ms {floor['stalls_per_s']:.1f} times a second"
                     + (f" (p50 / p99 / max {stall['p50']:.1f} / {stall['p99']:.1f} / {stall['max']:.1f} ms)"
                        if stall else "") + f" over {floor['spin_s']:g} s")
    for run in d["realtime"]:
        runs = len(run["runs"])
        lines.append(f"realtime, {run['face']} pump, speed {run['speed']:g} ({run['sim_s']:g} s simulated, "
                     f"{runs} run{'s' if runs != 1 else ''}; p50 / p99 / max):")
        for label, key in (("tick period jitter", "jitter"), ("control latency, BIS frame -> pump", "latency")):
            pooled = run.get(f"{key}_pooled_ms")
            text = " / ".join(f"{pooled[stat]:.2f}" for stat in ("p50", "p99", "max")) if pooled else "-"
            lines.append(f"  {label + ':':46s} {text} ms (the {pooled['count'] if pooled else 0} ticks of all runs)")
        for label, key in (("tick lateness (start - ideal time)", "lateness"),
                           ("  of which BIS frame -> controller's decision", "bis_to_decision")):
            cells = [run.get(f"{key}_{stat}_ms") for stat in ("p50", "p99", "max")]
            text = " / ".join(f"{c['median']:.2f}" if c else "-" for c in cells)
            lines.append(f"  {label + ':':46s} {text} ms (median over runs)")
        first = run.get("first_cycle_latency_ms")
        if first:
            lines.append(f"  (steady state: from the second closed-loop tick; the first cycle, during the "
                         f"controller's start-up, took {first['median']:.1f} ms)")
    lines.append("")
    for face, mem in d["memory"].items():
        lines.append(f"peak memory, {face} pump, {mem['sim_s']:g} s lockstep session: rig {mem['rig_peak_rss_mb']:.1f} MB, "
                     f"controller {mem['controller_peak_rss_mb']:.1f} MB "
                     f"(loop {mem['loop_sim_s_per_s']:.0f} simulated s per wall s)")
    return lines


def peer_name(peer: dict) -> str:
    return f"python-anesthesia-simulator {peer.get('version', '')}".strip()
