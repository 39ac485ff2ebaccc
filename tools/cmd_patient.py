"""`hil patients` and `hil patient simulate`: the patient model in open loop."""
from __future__ import annotations

import csv
import math
import sys

from emulators.disturbance import PROFILES, disturbance
from emulators.patient import NOMINAL_PATIENT, PATIENTS, table_patient
from emulators.simulated_patient import SimulatedPatient, rate_at
from tools.cli import UsageError


def register(subparsers) -> None:
    table = subparsers.add_parser("patients", help="print the 13-patient table")
    table.set_defaults(func=run_table)

    patient = subparsers.add_parser("patient", help="the patient model in open loop")
    actions = patient.add_subparsers(dest="action", metavar="ACTION")
    actions.required = True
    sim = actions.add_parser("simulate", help="simulate a rate profile; CSV to standard output")
    sim.add_argument("--patient", type=int, required=True, help=f"table number 1-{len(PATIENTS)}")
    rate = sim.add_mutually_exclusive_group(required=True)
    rate.add_argument("--rate", type=float, metavar="MG_PER_MIN", help="a constant infusion rate")
    rate.add_argument("--rates", metavar="FILE.csv",
                      help="piecewise-constant rates: CSV with columns t_s, rate_mg_min")
    sim.add_argument("--duration", type=float, required=True, metavar="SECONDS")
    sim.add_argument("--noise", action="store_true", help="add BIS measurement noise")
    sim.add_argument("--seed", type=int, default=None, help="seed of the noise (required with --noise)")
    sim.add_argument("--disturbance", default="none", metavar="NAME",
                     help=f"surgical stimulation profile from t = 0: {', '.join(PROFILES)}")
    sim.set_defaults(func=run_simulate)


def run_table(args) -> int:
    out = sys.stdout
    out.write(f"{'#':>3} {'age':>4} {'height_cm':>9} {'weight_kg':>9} {'sex':>3} {'lbm_kg':>6} "
              f"{'EC50':>6} {'E0':>5} {'Emax':>6} {'gamma':>5}  {'V2_l':>5} {'Cl1_l_min':>9}\n")
    for number, p in PATIENTS.items():
        pk = p.pk_params
        mark = "  (nominal)" if number == NOMINAL_PATIENT else ""
        out.write(f"{number:>3} {p.age_yr:>4g} {p.height_cm:>9g} {p.weight_kg:>9g} {p.sex:>3} "
                  f"{p.lbm_kg:>6.1f} {p.ec50_ug_ml:>6g} {p.e0:>5g} {p.emax:>6g} {p.gamma:>5g}  "
                  f"{pk.v2_l:>5.2f} {pk.cl1_l_min:>9.3f}{mark}\n")
    return 0


def read_rates(path: str) -> list[tuple[float, float]]:
    """Breakpoints (t_s, rate_mg_min), sorted, validated; the rate holds until the next one."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as error:
        raise UsageError(f"cannot read rates file {path}: {error.strerror}") from None
    if not rows or [c.strip() for c in rows[0]][:2] != ["t_s", "rate_mg_min"]:
        raise UsageError(f"{path}: the first row must be the header 't_s,rate_mg_min'")
    points = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            t_s, rate = float(row[0]), float(row[1])
        except (ValueError, IndexError):
            raise UsageError(f"{path} line {line_no}: expected two numbers t_s, rate_mg_min, got {row!r}") from None
        if not (math.isfinite(t_s) and math.isfinite(rate)) or t_s < 0 or rate < 0:
            raise UsageError(f"{path} line {line_no}: t_s and rate_mg_min must be finite and non-negative")
        if points and t_s <= points[-1][0]:
            raise UsageError(f"{path} line {line_no}: t_s must increase ({t_s:g} after {points[-1][0]:g})")
        points.append((t_s, rate))
    if not points:
        raise UsageError(f"{path}: no rates after the header")
    return points


def run_simulate(args) -> int:
    try:
        patient = table_patient(args.patient)
        profile = disturbance(args.disturbance)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {args.duration:g}")
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate >= 0):
        raise UsageError(f"--rate must be a non-negative number of mg/min, got {args.rate:g}")
    if args.noise and args.seed is None:
        raise UsageError("--noise needs --seed S (every random choice takes a seed)")
    points = read_rates(args.rates) if args.rates else [(0.0, args.rate)]

    sim = SimulatedPatient(patient, noise_seed=args.seed if args.noise else None,
                           disturbance=profile)
    out = sys.stdout
    out.write("t_s,rate_mg_min,cp_ug_ml,ce_ug_ml,bis,bis_true\n")
    for second in range(int(args.duration) + 1):
        s = sim.sample()
        rate = rate_at(points, s.t_s)
        out.write(f"{second},{rate:.4f},{s.cp_ug_ml:.6f},{s.ce_ug_ml:.6f},"
                  f"{s.bis_measured:.3f},{s.bis_true:.3f}\n")
        sim.step(rate)
    return 0
