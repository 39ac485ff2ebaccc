"""Benchmarks that print figures (never asserted: the machine is shared).

Each benchmark returns a dict of named figures with medians and spreads
over repeated runs, so `hil bench` can print them or emit JSON.
"""
from __future__ import annotations

import statistics
import time

import numpy as np

from emulators.patient import NOMINAL_PATIENT, PATIENTS, PatientModel, PopulationModel, virtual_patients


def _spread(values: list[float]) -> dict:
    ordered = sorted(values)
    return {"median": statistics.median(ordered), "min": ordered[0], "max": ordered[-1],
            "runs": len(ordered)}


def bench_patient(repeats: int = 7, steps: int = 20000, population: int = 1000,
                  population_steps: int = 600) -> dict:
    """One patient: us per simulated second; population: patient-seconds per wall second."""
    single = []
    for _ in range(repeats):
        model = PatientModel(PATIENTS[NOMINAL_PATIENT])
        step = model.step
        start = time.perf_counter()
        for _ in range(steps):
            step(20.0)
        single.append((time.perf_counter() - start) / steps * 1e6)
    patients = virtual_patients(population, seed=0)
    rates = np.full(population, 20.0)
    batched = []
    for _ in range(repeats):
        model = PopulationModel(patients)
        start = time.perf_counter()
        for _ in range(population_steps):
            model.step(rates)
        batched.append(population * population_steps / (time.perf_counter() - start))
    return {"patient_us_per_step": _spread(single),
            "population_patient_s_per_s": _spread(batched),
            "population_size": population}
