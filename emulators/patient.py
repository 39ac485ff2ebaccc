"""The simulated patient: Schnider propofol PK, effect site, Hill PD.

Everything here follows ../shared/MODEL.md. The PK model is linear, so one
sampling period is an exact zero-order-hold step x[k+1] = Ad x[k] + Bd u[k]
with Ad, Bd from one matrix exponential per patient and period: a step costs a
4x4 matrix-vector product, done in plain floats (faster than numpy at this size).

State x = [A1 mg, A2 mg, A3 mg, Ce ug/ml]: drug amounts in the central and the
two peripheral compartments, and the effect-site concentration. Cp = A1 / V1
(mg/l = ug/ml). The input is the infusion rate in mg/min.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

SEXES = ("F", "M")


@dataclass(frozen=True)
class PKParams:
    """Three-compartment PK parameters: volumes in l, clearances in l/min."""

    v1_l: float
    v2_l: float
    v3_l: float
    cl1_l_min: float
    cl2_l_min: float
    cl3_l_min: float
    ke0_per_min: float

    def __post_init__(self):
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"PK parameter {name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Patient:
    """Demographics and Hill PD parameters; PK from Schnider unless `pk` is given."""

    age_yr: float
    height_cm: float
    weight_kg: float
    sex: str  # "F" or "M"
    ec50_ug_ml: float
    e0: float
    emax: float
    gamma: float
    name: str = ""
    pk: PKParams | None = None  # overrides Schnider (virtual patients)

    def __post_init__(self):
        if self.sex not in SEXES:
            raise ValueError(f"sex must be one of {SEXES}, got {self.sex!r}")
        for field in ("age_yr", "height_cm", "weight_kg", "ec50_ug_ml", "e0", "emax", "gamma"):
            value = getattr(self, field)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"patient {field} must be a positive number, got {value!r}")
        if self.e0 > 100:
            raise ValueError(f"patient e0 must be at most 100 (BIS scale), got {self.e0!r}")

    @property
    def lbm_kg(self) -> float:
        return lean_body_mass_kg(self.sex, self.weight_kg, self.height_cm)

    @property
    def pk_params(self) -> PKParams:
        return self.pk if self.pk is not None else schnider(self)


def lean_body_mass_kg(sex: str, weight_kg: float, height_cm: float) -> float:
    """James formula, as the Schnider model uses it."""
    ratio = weight_kg / height_cm
    if sex == "M":
        return 1.1 * weight_kg - 128.0 * ratio**2
    return 1.07 * weight_kg - 148.0 * ratio**2


def schnider(patient: Patient) -> PKParams:
    """Schnider 1998/1999, published form (not the paper's eq. 6 and 8 misprints)."""
    age, weight, height, lbm = patient.age_yr, patient.weight_kg, patient.height_cm, patient.lbm_kg
    return PKParams(
        v1_l=4.27,
        v2_l=18.9 - 0.391 * (age - 53.0),
        v3_l=238.0,
        cl1_l_min=1.89 + 0.0456 * (weight - 77.0) - 0.0681 * (lbm - 59.0) + 0.0264 * (height - 177.0),
        cl2_l_min=1.29 - 0.024 * (age - 53.0),
        cl3_l_min=0.836,
        ke0_per_min=0.456,
    )


# The paper's Table 1 (after Ionescu 2008 / Nino 2009). Patient 13 is the nominal
# one. The public copy in wahlquisty/seamless-tci-mpc has EC50 = 12.00 for
# patient 6; the paper's 12.1 is kept (MODEL.md).
_TABLE = [
    # age, height, weight, sex, EC50, E0, Emax, gamma
    (40, 163, 54, "F", 6.33, 98.8, 94.1, 2.24),
    (36, 163, 50, "F", 6.76, 98.6, 86.0, 4.29),
    (28, 164, 52, "F", 8.44, 91.2, 80.7, 4.10),
    (50, 163, 83, "F", 6.44, 95.9, 102.0, 2.18),
    (28, 164, 60, "M", 4.93, 94.7, 85.3, 2.46),
    (43, 163, 59, "F", 12.1, 90.2, 147.0, 2.42),
    (37, 187, 75, "M", 8.02, 92.0, 104.0, 2.10),
    (38, 174, 80, "F", 6.56, 95.5, 76.4, 4.12),
    (41, 170, 70, "F", 6.15, 89.2, 63.8, 6.89),
    (37, 167, 58, "F", 13.7, 83.1, 151.0, 1.65),
    (42, 179, 78, "M", 4.82, 91.8, 77.9, 1.85),
    (34, 172, 58, "F", 4.95, 96.2, 90.8, 1.84),
    (38, 169, 65, "F", 7.42, 93.1, 96.6, 3.00),
]
NOMINAL_PATIENT = 13
PATIENTS: dict[int, Patient] = {
    number: Patient(age, height, weight, sex, ec50, e0, emax, gamma,
                    name="nominal" if number == NOMINAL_PATIENT else f"patient {number}")
    for number, (age, height, weight, sex, ec50, e0, emax, gamma) in enumerate(_TABLE, start=1)
}


def table_patient(number: int) -> Patient:
    try:
        return PATIENTS[number]
    except KeyError:
        raise ValueError(f"unknown patient {number!r}: the table has patients 1 to {len(PATIENTS)} "
                         f"({NOMINAL_PATIENT} is the nominal one)") from None


def hill_bis(ce_ug_ml: float, patient: Patient, ec50_ug_ml: float | None = None) -> float:
    """BIS = E0 - Emax Ce^g / (Ce^g + EC50^g), clipped to [0, 100]."""
    ec50 = patient.ec50_ug_ml if ec50_ug_ml is None else ec50_ug_ml
    if ce_ug_ml <= 0.0:
        bis = patient.e0
    else:
        ratio = (ce_ug_ml / ec50) ** patient.gamma
        bis = patient.e0 - patient.emax * ratio / (1.0 + ratio)
    return min(100.0, max(0.0, bis))


def continuous_matrices(pk: PKParams) -> tuple[np.ndarray, np.ndarray]:
    """dx/dt = A x + B u with t in s, x = [A1 mg, A2 mg, A3 mg, Ce ug/ml], u in mg/min."""
    k10 = pk.cl1_l_min / pk.v1_l
    k12 = pk.cl2_l_min / pk.v1_l
    k13 = pk.cl3_l_min / pk.v1_l
    k21 = pk.cl2_l_min / pk.v2_l
    k31 = pk.cl3_l_min / pk.v3_l
    ke0 = pk.ke0_per_min
    a_per_min = np.array([
        [-(k10 + k12 + k13), k21, k31, 0.0],
        [k12, -k21, 0.0, 0.0],
        [k13, 0.0, -k31, 0.0],
        [ke0 / pk.v1_l, 0.0, 0.0, -ke0],  # dCe/dt = ke0 (A1/V1 - Ce)
    ])
    b_per_min = np.array([1.0, 0.0, 0.0, 0.0])  # mg/min into A1
    return a_per_min / 60.0, b_per_min / 60.0


def discretise(pk: PKParams, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold Ad, Bd from the augmented matrix exponential."""
    if not (math.isfinite(ts_s) and ts_s > 0):
        raise ValueError(f"sampling period must be positive, got {ts_s!r}")
    a, b = continuous_matrices(pk)
    augmented = np.zeros((5, 5))
    augmented[:4, :4] = a
    augmented[:4, 4] = b
    phi = scipy.linalg.expm(augmented * ts_s)
    return phi[:4, :4], phi[:4, 4]


class PatientModel:
    """One patient, advanced one sampling period at a time.

    `step(rate_mg_min)` holds the rate over the period and returns the new
    BIS (without disturbance or noise; those are added by the caller, see
    emulators.world). `ec50_ug_ml` may be changed between steps (drift).
    """

    def __init__(self, patient: Patient, ts_s: float = 1.0):
        self.patient = patient
        self.ts_s = ts_s
        self.pk = patient.pk_params
        ad, bd = discretise(self.pk, ts_s)
        self._ad = tuple(tuple(float(v) for v in row) for row in ad)
        self._bd = tuple(float(v) for v in bd)
        # Ce does not act on the compartments, so column 3 of Ad is (0, 0, 0, a33): step()
        # leaves those zeros out and unpacks the 17 other numbers at once (hil bench: cost a step).
        (a00, a01, a02, _), (a10, a11, a12, _), (a20, a21, a22, _), (a30, a31, a32, a33) = self._ad
        self._coefficients = (a00, a01, a02, a10, a11, a12, a20, a21, a22, a30, a31, a32, a33) + self._bd
        self._inv_v1 = 1.0 / self.pk.v1_l
        self._e0, self._emax, self._gamma = patient.e0, patient.emax, patient.gamma
        self.ec50_ug_ml = patient.ec50_ug_ml
        # the state in plain attributes (cheaper than a list in step()): A1, A2, A3 mg, Ce ug/ml
        self._a1_mg = self._a2_mg = self._a3_mg = self._ce_ug_ml = 0.0
        self._steps = 0
        self._rate_sum_mg_min = 0.0

    @property
    def x(self) -> list[float]:
        """The state [A1 mg, A2 mg, A3 mg, Ce ug/ml]."""
        return [self._a1_mg, self._a2_mg, self._a3_mg, self._ce_ug_ml]

    @x.setter
    def x(self, state) -> None:
        self._a1_mg, self._a2_mg, self._a3_mg, self._ce_ug_ml = (float(v) for v in state)

    @property
    def t_s(self) -> float:
        return self._steps * self.ts_s

    @property
    def given_mg(self) -> float:
        return self._rate_sum_mg_min * self.ts_s / 60.0

    @property
    def cp_ug_ml(self) -> float:
        return self._a1_mg * self._inv_v1

    @property
    def ce_ug_ml(self) -> float:
        return self._ce_ug_ml

    @property
    def bis(self) -> float:
        return hill_bis(self._ce_ug_ml, self.patient, self.ec50_ug_ml)

    def step(self, rate_mg_min: float) -> float:
        # one chained comparison: NaN, infinities and negatives all fail it
        if not 0.0 <= rate_mg_min < math.inf:
            raise ValueError(f"infusion rate must be a finite non-negative number, got {rate_mg_min!r}")
        u = rate_mg_min
        x0, x1, x2 = self._a1_mg, self._a2_mg, self._a3_mg
        a00, a01, a02, a10, a11, a12, a20, a21, a22, a30, a31, a32, a33, b0, b1, b2, b3 = self._coefficients
        ce = self._ce_ug_ml = a30 * x0 + a31 * x1 + a32 * x2 + a33 * self._ce_ug_ml + b3 * u
        self._a1_mg = a00 * x0 + a01 * x1 + a02 * x2 + b0 * u
        self._a2_mg = a10 * x0 + a11 * x1 + a12 * x2 + b1 * u
        self._a3_mg = a20 * x0 + a21 * x1 + a22 * x2 + b2 * u
        self._steps += 1
        self._rate_sum_mg_min += u
        # hill_bis inlined (this is the hot path of every study)
        if ce <= 0.0:
            bis = self._e0
        else:
            ratio = (ce / self.ec50_ug_ml) ** self._gamma
            bis = self._e0 - self._emax * ratio / (1.0 + ratio)
        return 100.0 if bis > 100.0 else 0.0 if bis < 0.0 else bis


class PopulationModel:
    """N patients advanced together: one batched matrix-vector product a step."""

    def __init__(self, patients: list[Patient], ts_s: float = 1.0):
        if not patients:
            raise ValueError("a population needs at least one patient")
        self.patients = list(patients)
        self.ts_s = ts_s
        pks = [p.pk_params for p in patients]
        mats = [discretise(pk, ts_s) for pk in pks]
        self._ad = np.stack([m[0] for m in mats])          # (N, 4, 4)
        self._bd = np.stack([m[1] for m in mats])          # (N, 4)
        self._inv_v1 = np.array([1.0 / pk.v1_l for pk in pks])
        self.ec50_ug_ml = np.array([p.ec50_ug_ml for p in patients])
        self._e0 = np.array([p.e0 for p in patients])
        self._emax = np.array([p.emax for p in patients])
        self._gamma = np.array([p.gamma for p in patients])
        self.x = np.zeros((len(patients), 4))

    @property
    def cp_ug_ml(self) -> np.ndarray:
        return self.x[:, 0] * self._inv_v1

    @property
    def ce_ug_ml(self) -> np.ndarray:
        return self.x[:, 3]

    @property
    def bis(self) -> np.ndarray:
        ratio = (np.maximum(self.x[:, 3], 0.0) / self.ec50_ug_ml) ** self._gamma
        return np.clip(self._e0 - self._emax * ratio / (1.0 + ratio), 0.0, 100.0)

    def step(self, rates_mg_min) -> np.ndarray:
        rates = np.broadcast_to(np.asarray(rates_mg_min, dtype=float), (len(self.patients),))
        if not np.all(np.isfinite(rates)) or np.any(rates < 0):
            raise ValueError("infusion rates must be finite and non-negative")
        self.x = np.einsum("nij,nj->ni", self._ad, self.x) + self._bd * rates[:, None]
        return self.bis


# Inter-patient variability: log-normal spread around a base patient. The
# coefficients of variation are of the order reported for the Schnider model
# (Schnider 1998, Table 3: interindividual variability of V1, V2, Cl1, Cl2 of
# 4 to 40 %) and for propofol PD (EC50 and gamma, Ionescu 2008 / Eleveld 2018).
DEFAULT_CV = {
    "v1_l": 0.40, "v2_l": 0.35, "v3_l": 0.30,
    "cl1_l_min": 0.25, "cl2_l_min": 0.35, "cl3_l_min": 0.30, "ke0_per_min": 0.30,
    "ec50_ug_ml": 0.30, "gamma": 0.30, "emax": 0.10,
}


def virtual_patients(count: int, seed: int, base: Patient | None = None,
                     cv: dict[str, float] | None = None) -> list[Patient]:
    """`count` virtual patients around `base` (the nominal patient by default).

    Each parameter p becomes p * exp(sigma z - sigma^2 / 2) with z ~ N(0, 1)
    and sigma^2 = ln(1 + CV^2): a log-normal with the base value as mean and
    the given coefficient of variation. E0 is kept (the awake BIS is measured
    before induction in practice).
    """
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count!r}")
    base = base or PATIENTS[NOMINAL_PATIENT]
    spread = dict(DEFAULT_CV)
    if cv:
        unknown = set(cv) - set(DEFAULT_CV)
        if unknown:
            raise ValueError(f"unknown variability parameter(s) {sorted(unknown)}; known: {sorted(DEFAULT_CV)}")
        spread.update(cv)
    rng = np.random.default_rng(seed)
    names = list(DEFAULT_CV)
    sigma = np.sqrt(np.log1p(np.array([spread[n] for n in names]) ** 2))
    base_pk = vars(base.pk_params)
    out = []
    for i in range(count):
        factor = dict(zip(names, np.exp(sigma * rng.standard_normal(len(names)) - sigma**2 / 2)))
        pk = PKParams(**{k: v * float(factor[k]) for k, v in base_pk.items()})
        out.append(replace(
            base, pk=pk, name=f"virtual {seed}-{i}",
            ec50_ug_ml=base.ec50_ug_ml * float(factor["ec50_ug_ml"]),
            gamma=base.gamma * float(factor["gamma"]),
            emax=base.emax * float(factor["emax"]),
        ))
    return out
