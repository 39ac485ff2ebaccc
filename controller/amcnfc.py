"""AMCNFC: the adaptive multi-critic neuro-fuzzy controller of the paper
(Khodaei et al., section III, eqs. 13 to 23), with the gradient's sign derived
for propofol, which LOWERS BIS.

Structure (paper):
- input e = (Ed - E) / 100, Ed the target BIS, E the measured BIS;
- three triangular membership functions on e: Ne (1 for e <= -e_m, falling to
  0 at e = 0), Ze (peak 1 at 0, 0 at +-e_m), Po (0 at e = 0, rising to 1 at
  e >= +e_m); they sum to 1 everywhere;
- TSK rules C_i = a_i e + b_i; u = mu alpha X with alpha = [[a_i, b_i]] (3x2)
  and X = [e, 1]^T;
- critic r = e; cost J = k r^2 / 2 + K u^2 / 2;
- steepest descent d(alpha)/dt = -eta dJ/d(alpha), eta = 2; alpha initialised
  uniformly at random in [-2, 2] (seeded).

The sign. dJ/d(alpha) = (k r dr/du + K u) du/d(alpha), du/d(alpha) = mu^T X^T.
With r = (Ed - E) / 100, dr/du = -(1/100) dE/du, and the plant's dE/du is
NEGATIVE (more propofol, lower BIS), so dr/du > 0. Its magnitude is unknown
(the controller is model-free) and is absorbed into k, leaving

    d(alpha)/dt = -eta (k r + K u) mu^T X^T          (this module)

The paper's eq. 23 takes dE/du ~ +1 and writes -eta (-k r + K u) mu^T X^T: with
BIS above target (r < 0) that lowers u, and the rate goes to zero while the
patient is awake. `plant_sign=+1` reproduces the printed equation, only so
that tests and studies can show it fails.

Check with BIS above target: r < 0, so -eta k r > 0 and every b_i grows by
eta k |r| mu_i dt; u changes by mu (d alpha) X = -eta (k r + K u) |mu|^2 |X|^2
dt, i.e. opposite to (k r + K u): the rate rises while k |r| > K u.

Choices the paper leaves open (the trade-off table from tools/tune_amcnfc.py
is in controller/README.md):
- Output scaling: rate_mg_min = rate_scale_mg_min * u, default 1 mg/min per
  unit of u, so u is the rate in mg/min, as the paper's u is "the control
  signal". The random initial alpha in [-2, 2] then means a first rate of a few
  mg/min at most, which the adaptation soon outweighs. Only the start depends
  on the scaling (the loop gain goes with rate_scale * k): with 10 or 50 mg/min
  per unit (u in [0, 1] over the pump range) and k scaled down to match, the
  random start is anything from 0 to 50 mg/min, and the worst induction over
  the 13 patients and 3 seeds takes 7 and 13 min instead of 5.
- k (default 0.5): the learning speed. Near the target (Ze rule) the b_2
  update is an integrator of gain eta k rate_scale / 100 = 0.01 mg/min per
  BIS*s; during induction the Ne rule's b_1 climbs at about eta k |e| mu_Ne
  mg/min per s. Larger k: faster induction, deeper undershoot (with k = 1
  some patients go below BIS 40).
- K (default 3e-4): the weight of drug use. At rest k r + K u = 0, so BIS
  settles 100 K u / (k rate_scale) above the target (1.2 BIS at 20 mg/min
  with the defaults); larger K gives less drug and less undershoot but a
  lasting positive offset (MDPE).
- The output is an absolute rate (u, clipped to the pump range), not an
  increment: the b_i terms learn the offset that a steady BIS needs, which is
  what the adaptation is for (a fixed TSK map of e would need an error to
  give a rate).

Anti-windup: while the rate is clipped at a limit, an update that would push u
further past that limit is not applied (conditional adaptation, as the PID's
conditional integration); updates that bring u back are. The b_i would
otherwise grow for as long as the limit holds and keep the rate there after
BIS has crossed the target. In the table's inductions the rate sits at
50 mg/min only briefly and this changes little; with the pump limited to 30
or 20 mg/min the worst nadir is 46.7 and 48.6 with it, 43.6 and 44.6 without.

Time: the update is Euler over the time since the previous sample, capped at
max_dt_s (the error was not observed during a gap, so the learning does not
extrapolate it). The first sample only sets the clock.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

from controller.algorithm_common import check_finite, check_positive, check_rate_limits, clip
from controller.algorithm_common import finite as _finite

NAME = "amcnfc"


@dataclass(frozen=True)
class AMCNFCSettings:
    """AMCNFC settings (paper symbols in brackets)."""

    k: float = 0.5                     # [k] critic weight: learning speed on the BIS error
    K: float = 3e-4                    # [K] weight of the control effort (drug use)
    eta: float = 2.0                   # [eta] learning rate (paper: 2)
    e_m: float = 0.5                   # [e_m] membership function spread (paper: 0.5)
    rate_scale_mg_min: float = 1.0     # mg/min per unit of the TSK output u
    alpha_init_max: float = 2.0        # initial a_i, b_i uniform in [-max, max] (paper: 2)
    alpha_init: tuple[tuple[float, float], ...] | None = None  # explicit ((a1,b1),(a2,b2),(a3,b3))
    plant_sign: int = -1               # sign of dE/du: -1 propofol lowers BIS; +1 = paper's eq. 23
    rate_min_mg_min: float = 0.0
    rate_max_mg_min: float = 50.0
    max_dt_s: float = 5.0              # longest interval one update integrates over

    def __post_init__(self):
        for name in ("k", "eta", "e_m", "rate_scale_mg_min", "max_dt_s"):
            check_positive(name, getattr(self, name))
        check_finite("K", self.K)
        if self.K < 0:
            raise ValueError(f"K must be >= 0, got {self.K!r}")
        check_finite("alpha_init_max", self.alpha_init_max)
        if self.alpha_init_max < 0:
            raise ValueError(f"alpha_init_max must be >= 0, got {self.alpha_init_max!r}")
        if self.plant_sign not in (-1, 1):
            raise ValueError(f"plant_sign must be -1 or +1, got {self.plant_sign!r}")
        if self.alpha_init is not None:
            rows = tuple(tuple(float(v) for v in row) for row in self.alpha_init)
            if len(rows) != 3 or any(len(row) != 2 for row in rows) or not all(
                    math.isfinite(v) for row in rows for v in row):
                raise ValueError("alpha_init must be three finite (a_i, b_i) pairs, "
                                 f"got {self.alpha_init!r}")
            object.__setattr__(self, "alpha_init", rows)
        check_rate_limits(self.rate_min_mg_min, self.rate_max_mg_min)


def memberships(e: float, e_m: float) -> tuple[float, float, float]:
    """(Ne, Ze, Po) triangular memberships, saturating beyond +-e_m."""
    x = min(1.0, max(-1.0, e / e_m))
    return (max(0.0, -x), 1.0 - abs(x), max(0.0, x))


class AMCNFC:
    """update(bis, t_s) -> rate in mg/min; state: alpha (3x2) and the clock."""

    name = NAME

    def __init__(self, settings: AMCNFCSettings | None = None, target_bis: float = 50.0,
                 seed: int = 0):
        self.settings = settings or AMCNFCSettings()
        self.target_bis = float(target_bis)
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        s = self.settings
        if s.alpha_init is not None:
            alpha = s.alpha_init
        else:
            rng = random.Random(self.seed)
            alpha = tuple((rng.uniform(-s.alpha_init_max, s.alpha_init_max),
                           rng.uniform(-s.alpha_init_max, s.alpha_init_max)) for _ in range(3))
        self.alpha = [list(row) for row in alpha]
        self._t_prev_s: float | None = None
        self._e_last = 0.0    # the last error seen (track() shifts the output there)
        self.u = 0.0          # last TSK output (normalised)
        self.rate_mg_min = 0.0

    def error(self, bis: float) -> float:
        return (self.target_bis - bis) / 100.0

    def output(self, e: float, mu: tuple[float, float, float] | None = None) -> float:
        """u = mu alpha X, the TSK output before scaling and limits (mu: e's memberships,
        if the caller has them)."""
        if mu is None:
            mu = memberships(e, self.settings.e_m)
        return sum(m * (a * e + b) for m, (a, b) in zip(mu, self.alpha))

    def update(self, bis: float, t_s: float) -> float:
        s = self.settings
        e = self.error(bis)
        mu = memberships(e, s.e_m)      # once: the adaptation and the output both need them
        dt = 0.0 if self._t_prev_s is None else min(s.max_dt_s, max(0.0, t_s - self._t_prev_s))
        self._t_prev_s = t_s
        if dt > 0.0:
            self._adapt(e, dt, mu)
        self._e_last = e
        self.u = self.output(e, mu)
        self.rate_mg_min = clip(s.rate_scale_mg_min * self.u, s.rate_min_mg_min, s.rate_max_mg_min)
        return self.rate_mg_min

    def track(self, rate_mg_min: float) -> None:
        """The pump delivers rate_mg_min, not the last output (a cap, a restart): shift
        every b_i by the same amount so that the output at the last error is that rate
        (the memberships sum to 1). The slopes a_i, what was learnt about the patient's
        sensitivity, are kept."""
        s = self.settings
        target = clip(rate_mg_min, s.rate_min_mg_min, s.rate_max_mg_min) / s.rate_scale_mg_min
        shift = target - self.output(self._e_last)
        for row in self.alpha:
            row[1] += shift
        self.u = self.output(self._e_last)
        self.rate_mg_min = clip(s.rate_scale_mg_min * self.u, s.rate_min_mg_min, s.rate_max_mg_min)

    def state(self) -> dict:
        """What a restarted controller takes over (JSON-able); not the clock: the new
        process's first sample only sets it."""
        return {"alpha": [list(row) for row in self.alpha], "e_last": self._e_last, "u": self.u,
                "rate_mg_min": self.rate_mg_min}

    def restore(self, state: dict) -> None:
        alpha = state.get("alpha") if isinstance(state, dict) else None
        values = [state.get(k) for k in ("e_last", "u", "rate_mg_min")] if alpha is not None else []
        if not (isinstance(alpha, list) and len(alpha) == 3
                and all(isinstance(r, list) and len(r) == 2 and all(_finite(v) for v in r) for r in alpha)
                and all(_finite(v) for v in values)):
            raise ValueError("not an AMCNFC state (alpha: three finite (a_i, b_i) pairs)")
        self.alpha = [[float(a), float(b)] for a, b in alpha]
        self._e_last, self.u, self.rate_mg_min = (float(v) for v in values)
        self._t_prev_s = None

    def _adapt(self, e: float, dt: float, mu: tuple[float, float, float]) -> None:
        s = self.settings
        u = self.output(e, mu)
        r = e
        # dJ/du: k r dr/du + K u, with sign(dr/du) = -plant_sign (dr/dE = -1/100).
        dj_du = -s.plant_sign * s.k * r + s.K * u
        step = -s.eta * dj_du * dt
        # The resulting change of u is step * |mu|^2 * (e^2 + 1): same sign as step.
        rate = s.rate_scale_mg_min * u
        if (rate >= s.rate_max_mg_min and step > 0) or (rate <= s.rate_min_mg_min and step < 0):
            return  # conditional adaptation: don't wind further into the limit
        for row, m in zip(self.alpha, mu):
            row[0] += step * m * e
            row[1] += step * m
