"""`hil bench`: print the rig's speed figures."""
from __future__ import annotations

import json
import platform
import os

from tools.bench import bench_patient


def register(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="measure the rig's speed and print the figures")
    parser.add_argument("--quick", action="store_true", help="fewer and shorter repeats")
    parser.add_argument("--json", action="store_true", help="one JSON object on standard output")
    parser.set_defaults(func=run)


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def run(args) -> int:
    repeats = 3 if args.quick else 7
    patient = bench_patient(repeats=repeats, steps=5000 if args.quick else 20000)
    figures = {"machine": machine(), **patient}
    if args.json:
        flat = {k: (v["median"] if isinstance(v, dict) else v) for k, v in figures.items()}
        flat["details"] = figures
        print(json.dumps(flat, indent=1))
        return 0
    p, pop = figures["patient_us_per_step"], figures["population_patient_s_per_s"]
    print(f"machine: {figures['machine']}")
    print(f"patient model, one patient:   {p['median']:8.2f} us per simulated second "
          f"(min {p['min']:.2f}, max {p['max']:.2f}, {p['runs']} runs)")
    print(f"patient model, {figures['population_size']} patients: {pop['median']:10.3g} patient-seconds "
          f"per wall second (min {pop['min']:.3g}, max {pop['max']:.3g}), "
          f"{1e6 / pop['median']:.3f} us per patient-second")
    return 0
