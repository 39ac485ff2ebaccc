"""The AMCNFC's open choices (k, K, output scaling) against speed, undershoot
and drug use, on the 13 patients of the paper's table, in process.

    .venv/bin/python -m tools.tune_amcnfc [--seeds 3] [--induction-min 15]
                                          [--maintenance-min 60] [--noise-seed 1]

Two runs per patient and seed (the seed is the AMCNFC's random initial alpha):
- induction: from the awake state, no noise, no stimulation, `--induction-min`;
  the columns IND_* are over this window (BIS is the patient's);
- maintenance: the same start, with measurement noise (`--noise-seed`) and the
  Struys 2004 stimulation profile from the end of the induction window; the
  columns MNT_* are over the `--maintenance-min` after it, on the patient's
  true BIS (the band is a statement about the patient, not the noise).
Rates are limited to [0, 50] mg/min, as the algorithms deliver them. PID and
event-based PID as delivered are printed for reference. The table goes in
controller/README.md.

`--baselines` prints instead the PID gain scan (induction only) and the
event-based PID's threshold against the number of rate changes (maintenance
run), the tables behind the PID defaults.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from controller.algorithms import make_algorithm
from emulators.disturbance import disturbance
from emulators.patient import PATIENTS
from emulators.simulated_patient import SimulatedPatient
from tools.metrics import window_metrics

TARGET_BIS = 50.0

# (label, algorithm, settings); the first AMCNFC row is the paper's printed sign.
CONFIGS = [
    ("AMCNFC paper's sign (plant_sign=+1)", "amcnfc", {"plant_sign": 1}),
    ("AMCNFC k=0.25", "amcnfc", {"k": 0.25}),
    ("AMCNFC k=0.5 K=0", "amcnfc", {"K": 0.0}),
    ("AMCNFC k=0.5 K=3e-4 (default)", "amcnfc", {}),
    ("AMCNFC k=0.5 K=1e-3", "amcnfc", {"K": 1e-3}),
    ("AMCNFC k=1", "amcnfc", {"k": 1.0}),
    ("AMCNFC k=2", "amcnfc", {"k": 2.0}),
    ("AMCNFC scale=10 k=0.05", "amcnfc", {"rate_scale_mg_min": 10.0, "k": 0.05}),
    ("AMCNFC scale=50 k=0.01", "amcnfc", {"rate_scale_mg_min": 50.0, "k": 0.01}),
    ("PID (delivered)", "pid", {}),
    ("event-PID (delivered)", "event-pid", {}),
]


def closed_loop(algorithm, patient, duration_s: int, noise_seed: int | None = None,
                stimulation_start_s: float | None = None) -> dict[str, np.ndarray]:
    """Each second: rate = algorithm.update(BIS measured, t); patient.step(rate)."""
    sim = SimulatedPatient(patient, noise_seed=noise_seed,
                           disturbance=None if stimulation_start_s is None else disturbance("realistic"),
                           disturbance_start_s=stimulation_start_s or 0.0)
    sample = sim.sample()
    t = np.empty(duration_s)
    bis = np.empty(duration_s)
    rate = np.empty(duration_s)
    for i in range(duration_s):
        # One row as a trend has it: the time, the patient's BIS then, the rate chosen.
        t[i], bis[i] = sample.t_s, sample.bis_true
        rate[i] = algorithm.update(sample.bis_measured, sample.t_s)
        sample = sim.step(rate[i])
    return {"t_s": t, "bis": bis, "rate_mg_min": rate}


def evaluate(name: str, settings: dict, seeds, induction_s: int, maintenance_s: int,
             noise_seed: int) -> dict:
    ind, mnt = [], []
    for seed in seeds:
        for patient in PATIENTS.values():
            run = closed_loop(make_algorithm(name, TARGET_BIS, seed, **settings), patient, induction_s)
            ind.append(window_metrics(run["t_s"], run["bis"], run["rate_mg_min"], TARGET_BIS, 1.0))
            run = closed_loop(make_algorithm(name, TARGET_BIS, seed, **settings), patient,
                              induction_s + maintenance_s, noise_seed, stimulation_start_s=induction_s)
            window = slice(induction_s, None)
            m = window_metrics(run["t_s"][window], run["bis"][window], run["rate_mg_min"][window],
                               TARGET_BIS, 1.0)
            band = run["bis"][window]
            m["IN_BAND"] = float(np.mean((band >= 40) & (band <= 60)) * 100)
            mnt.append(m)

    def values(rows, key):
        return [np.inf if r[key] is None else r[key] for r in rows]

    return {
        "IND_IAE": float(np.mean(values(ind, "IAE"))),
        "IND_IAE_WORST": float(np.max(values(ind, "IAE"))),
        "IND_T40_60_WORST": float(np.max(values(ind, "T_REACH_40_60"))),
        "IND_NADIR_WORST": float(np.min(values(ind, "BIS_NADIR"))),
        "IND_US": float(np.mean(values(ind, "US"))),
        "IND_Q": float(np.mean(values(ind, "Q"))),
        "MNT_IN_BAND": float(np.mean(values(mnt, "IN_BAND"))),
        "MNT_IN_BAND_WORST": float(np.min(values(mnt, "IN_BAND"))),
        "MNT_MDPE": float(np.mean(values(mnt, "MDPE"))),
        "MNT_IAE": float(np.mean(values(mnt, "IAE"))),
        "MNT_TV": float(np.mean(values(mnt, "TV"))),
        "MNT_Q": float(np.mean(values(mnt, "Q"))),
    }


COLUMNS = [
    ("IND_IAE", "ind IAE mean", "{:.0f}"),
    ("IND_IAE_WORST", "ind IAE worst", "{:.0f}"),
    ("IND_T40_60_WORST", "ind T 40-60 worst s", "{:.0f}"),
    ("IND_NADIR_WORST", "ind nadir worst", "{:.1f}"),
    ("IND_US", "ind US mean", "{:.1f}"),
    ("IND_Q", "ind Q mg", "{:.0f}"),
    ("MNT_IN_BAND", "mnt % in 40-60", "{:.1f}"),
    ("MNT_IN_BAND_WORST", "mnt % worst", "{:.1f}"),
    ("MNT_MDPE", "mnt MDPE %", "{:.2f}"),
    ("MNT_IAE", "mnt IAE", "{:.0f}"),
    ("MNT_TV", "mnt TV", "{:.0f}"),
    ("MNT_Q", "mnt Q mg", "{:.0f}"),
]


def markdown_table(rows: list[tuple[str, dict]]) -> str:
    lines = ["| setting | " + " | ".join(title for _, title, _ in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 1) + "|"]
    for label, result in rows:
        cells = [("never" if not np.isfinite(result[key]) else fmt.format(result[key]))
                 for key, _, fmt in COLUMNS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


PID_SCAN = [(kp, ti, td) for kp in (1.5, 2.25, 3.0, 4.5) for ti in (150.0, 300.0, 600.0)
            for td in (0.0, 13.5, 30.0)]
EVENT_THRESHOLDS = (0.0, 1.0, 2.0, 3.0, 5.0, 8.0)


def baselines(induction_s: int, maintenance_s: int, noise_seed: int) -> str:
    lines = ["PID gains (mg/min per BIS, s, s), induction, 13 patients, no noise:",
             "| Kp | Ti s | Td s | ind IAE mean | ind T 40-60 worst s | ind nadir worst | ind Q mg |",
             "|---|---|---|---|---|---|---|"]
    for kp, ti, td in PID_SCAN:
        rows = [window_metrics(**closed_loop(
                    make_algorithm("pid", TARGET_BIS, kp_mg_min_per_bis=kp, ti_s=ti, td_s=td),
                    patient, induction_s), target=TARGET_BIS, dt_s=1.0)
                for patient in PATIENTS.values()]
        reach = [r["T_REACH_40_60"] for r in rows]
        worst_reach = "never" if None in reach else f"{max(reach):.0f}"
        lines.append(f"| {kp:g} | {ti:g} | {td:g} | {np.mean([r['IAE'] for r in rows]):.0f} | "
                     f"{worst_reach} | "
                     f"{min(r['BIS_NADIR'] for r in rows):.1f} | {np.mean([r['Q'] for r in rows]):.0f} |")
    lines += ["", "event-based PID threshold (0 = PID), induction + maintenance with noise and "
              "Struys stimulation, 13 patients:",
              "| threshold mg/min | rate changes mean | TV mean | mnt % in 40-60 |", "|---|---|---|---|"]
    for threshold in EVENT_THRESHOLDS:
        changes, tv, band = [], [], []
        for patient in PATIENTS.values():
            run = closed_loop(make_algorithm("event-pid", TARGET_BIS, threshold_mg_min=threshold), patient,
                              induction_s + maintenance_s, noise_seed, stimulation_start_s=induction_s)
            steps = np.diff(run["rate_mg_min"])
            changes.append(np.count_nonzero(steps))
            tv.append(np.abs(steps).sum())
            b = run["bis"][induction_s:]
            band.append(np.mean((b >= 40) & (b <= 60)) * 100)
        lines.append(f"| {threshold:g} | {np.mean(changes):.0f} | {np.mean(tv):.0f} | {np.mean(band):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.tune_amcnfc", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="AMCNFC initialisations per patient (seeds 0..N-1)")
    parser.add_argument("--induction-min", type=float, default=15.0)
    parser.add_argument("--maintenance-min", type=float, default=60.0)
    parser.add_argument("--noise-seed", type=int, default=1)
    parser.add_argument("--baselines", action="store_true", help="the PID gain and event threshold tables")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    if args.induction_min <= 0 or args.maintenance_min <= 0:
        parser.error("--induction-min and --maintenance-min must be positive")
    induction_s, maintenance_s = int(args.induction_min * 60), int(args.maintenance_min * 60)
    start = time.perf_counter()
    if args.baselines:
        print(baselines(induction_s, maintenance_s, args.noise_seed))
        print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
        return 0
    rows = []
    for label, name, settings in CONFIGS:
        seeds = range(args.seeds) if name == "amcnfc" else range(1)  # PID has nothing random
        rows.append((label, evaluate(name, settings, seeds, induction_s, maintenance_s, args.noise_seed)))
    print(f"13 patients; AMCNFC seeds 0..{args.seeds - 1}; induction {args.induction_min:g} min "
          f"(no noise); maintenance {args.maintenance_min:g} min, Struys 2004 stimulation, "
          f"noise seed {args.noise_seed}; rate in [0, 50] mg/min")
    print(markdown_table(rows))
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
