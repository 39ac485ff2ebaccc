"""Seeded randomness of the patient: BIS measurement noise and EC50 drift."""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

# MODEL.md, after the Python Anesthesia Simulator: white Gaussian noise of
# std 3 through (0.1 s + 1) / (s^2/w^2 + 2 xi s/w + 1).
NOISE_WHITE_STD = 3.0
NOISE_XI = 0.2
NOISE_W_RAD_S = 0.03 * 2.0 * math.pi / math.sqrt(1.0 - 2.0 * NOISE_XI**2)


class BisNoise:
    """Band-limited noise added to the measured BIS, one sample per period.

    The filter is a 2-state system discretised with zero-order hold at the
    sampling period (the white sample is held over the period).
    """

    def __init__(self, seed: int, ts_s: float = 1.0, white_std: float = NOISE_WHITE_STD,
                 xi: float = NOISE_XI, w_rad_s: float = NOISE_W_RAD_S):
        w2 = w_rad_s**2
        a = np.array([[0.0, 1.0], [-w2, -2.0 * xi * w_rad_s]])
        b = np.array([0.0, 1.0])
        augmented = np.zeros((3, 3))
        augmented[:2, :2] = a
        augmented[:2, 2] = b
        phi = scipy.linalg.expm(augmented * ts_s)
        self._ad = phi[:2, :2].tolist()
        self._bd = phi[:2, 2].tolist()
        self._c = (w2, 0.1 * w2)  # numerator w^2 (0.1 s + 1) in controllable form
        self._z = [0.0, 0.0]
        self._std = white_std
        self._rng = np.random.default_rng(seed)

    def sample(self) -> float:
        z0, z1 = self._z
        out = self._c[0] * z0 + self._c[1] * z1
        w = self._std * float(self._rng.standard_normal())
        a, b = self._ad, self._bd
        self._z = [a[0][0] * z0 + a[0][1] * z1 + b[0] * w, a[1][0] * z0 + a[1][1] * z1 + b[1] * w]
        return out


class Ec50Drift:
    """Intra-patient variability: EC50 follows a log-space Ornstein-Uhlenbeck walk.

    log(EC50 / EC50_0) reverts to 0 with time constant `tau_s` and has a
    stationary standard deviation `cv` (a 10 % drift by default), so the
    patient's sensitivity wanders slowly during a run.
    """

    def __init__(self, ec50_ug_ml: float, seed: int, cv: float = 0.10, tau_s: float = 1800.0,
                 ts_s: float = 1.0):
        if cv < 0 or tau_s <= 0:
            raise ValueError("EC50 drift needs cv >= 0 and tau_s > 0")
        self._base = ec50_ug_ml
        self._phi = math.exp(-ts_s / tau_s)
        self._innovation_std = cv * math.sqrt(1.0 - self._phi**2)
        self._log = 0.0
        self._rng = np.random.default_rng(seed)

    def sample(self) -> float:
        self._log = self._phi * self._log + self._innovation_std * float(self._rng.standard_normal())
        return self._base * math.exp(self._log)
