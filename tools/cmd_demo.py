"""`hil demo`: what `make demo` runs."""
from __future__ import annotations

from emulators.patient import NOMINAL_PATIENT, PATIENTS
from emulators.simulated_patient import SimulatedPatient


def register(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="a short demonstration run on the nominal patient")
    parser.set_defaults(func=run)


def run(args) -> int:
    patient = PATIENTS[NOMINAL_PATIENT]
    sim = SimulatedPatient(patient)
    print(f"Open-loop induction of the nominal patient ({patient.age_yr:g} y, {patient.height_cm:g} cm, "
          f"{patient.weight_kg:g} kg, {patient.sex}) at 50 mg/min of propofol for 4 minutes, then 10 mg/min.")
    print(f"{'t (min)':>8} {'rate mg/min':>12} {'Cp ug/ml':>9} {'Ce ug/ml':>9} {'BIS':>6}")
    for second in range(0, 10 * 60 + 1):
        rate = 50.0 if second < 240 else 10.0
        s = sim.sample()
        if second % 30 == 0:
            print(f"{second / 60:8.1f} {rate:12.1f} {s.cp_ug_ml:9.2f} {s.ce_ug_ml:9.2f} {s.bis_true:6.1f}")
        sim.step(rate)
    print("BIS 40 to 60 is the target band for general anesthesia.")
    return 0
