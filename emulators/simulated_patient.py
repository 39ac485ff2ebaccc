"""A patient as the rig sees it: PK/PD plus stimulation, noise and drift.

bis_true is the Hill output plus the surgical stimulation, clipped to
[0, 100]; bis_measured adds the measurement noise (what a monitor shows
before its own processing).
"""
from __future__ import annotations

from dataclasses import dataclass

from emulators.disturbance import Disturbance
from emulators.noise import BisNoise, Ec50Drift
from emulators.patient import Patient, PatientModel, hill_bis


@dataclass(frozen=True)
class PatientSample:
    t_s: float
    cp_ug_ml: float
    ce_ug_ml: float
    bis_true: float
    bis_measured: float
    disturbance_bis: float
    ec50_ug_ml: float


class SimulatedPatient:
    def __init__(self, patient: Patient, ts_s: float = 1.0, noise_seed: int | None = None,
                 disturbance: Disturbance | None = None, disturbance_start_s: float = 0.0,
                 drift_seed: int | None = None, drift_cv: float = 0.10,
                 drift_tau_s: float = 1800.0):
        self.model = PatientModel(patient, ts_s)
        self.noise = BisNoise(noise_seed, ts_s) if noise_seed is not None else None
        self.disturbance = disturbance
        self.disturbance_start_s = disturbance_start_s
        self.drift = (Ec50Drift(patient.ec50_ug_ml, drift_seed, cv=drift_cv, tau_s=drift_tau_s, ts_s=ts_s)
                      if drift_seed is not None else None)
        self._sample = self._observe()

    @property
    def t_s(self) -> float:
        return self.model.t_s

    def sample(self) -> PatientSample:
        """The state now (t_s = 0 is the state before any drug)."""
        return self._sample

    def step(self, rate_mg_min: float) -> PatientSample:
        """Hold `rate_mg_min` over one period; return the state at its end."""
        self.model.step(rate_mg_min)
        if self.drift is not None:
            self.model.ec50_ug_ml = self.drift.sample()
        self._sample = self._observe()
        return self._sample

    def _observe(self) -> PatientSample:
        model = self.model
        t = model.t_s
        delta = 0.0
        if self.disturbance is not None and t >= self.disturbance_start_s:
            delta = self.disturbance(t - self.disturbance_start_s)
        bis_true = min(100.0, max(0.0, hill_bis(model.ce_ug_ml, model.patient, model.ec50_ug_ml) + delta))
        bis_measured = bis_true
        if self.noise is not None:
            bis_measured = min(100.0, max(0.0, bis_true + self.noise.sample()))
        return PatientSample(t, model.cp_ug_ml, model.ce_ug_ml, bis_true, bis_measured, delta,
                             model.ec50_ug_ml)


def rate_at(profile, t_s: float) -> float:
    """A piecewise-constant rate profile, (t_s, rate_mg_min) breakpoints in time
    order: the rate of the last breakpoint at or before t_s, 0 before the first."""
    rate = 0.0
    for start_s, value in profile:
        if start_s > t_s:
            break
        rate = value
    return rate
