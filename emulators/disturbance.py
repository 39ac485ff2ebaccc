"""Surgical stimulation profiles, additive to BIS (MODEL.md).

A profile is a function of the time since the start of the maintenance phase
(s) returning the change in BIS. Profiles are piecewise linear between
breakpoints given in (minutes, delta BIS); after the last breakpoint the last
value holds.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass

# Struys et al. 2004, as the Python Anesthesia Simulator encodes it ('realistic').
STRUYS_2004 = (
    (0, 0), (9.9, 0), (10, 20), (12, 20), (13, 0), (19.9, 0), (20.2, 20), (21, 20), (21.5, 0),
    (26, -20), (27, 20), (28, 10), (36, 10), (37, 30), (37.5, 30), (38, 10), (41, 10), (41.5, 30),
    (42, 30), (43, 10), (47, 10), (47.5, 30), (50, 30), (51, 10), (56, 10), (56.5, 0),
)
# Dumont 2009: +20 at 20 min, decaying linearly to 0 at 50 min.
SIMPLE = ((0, 0), (19.99, 0), (20, 20), (50, 0))
# A +10 step at 10 min (a test of disturbance rejection).
STEP = ((0, 0), (9.99, 0), (10, 10))
NONE = ((0, 0),)

PROFILES = {"realistic": STRUYS_2004, "simple": SIMPLE, "step": STEP, "none": NONE}


@dataclass(frozen=True)
class Disturbance:
    """A piecewise-linear profile; call it with seconds since the profile's start."""

    name: str
    points_min: tuple[tuple[float, float], ...]

    def __post_init__(self):
        times = [t for t, _ in self.points_min]
        if not times or any(b < a for a, b in zip(times, times[1:])):
            raise ValueError(f"disturbance {self.name!r}: breakpoints must be in increasing time")
        object.__setattr__(self, "_times_s", [t * 60.0 for t in times])
        object.__setattr__(self, "_values", [float(v) for _, v in self.points_min])

    def __call__(self, t_s: float) -> float:
        times, values = self._times_s, self._values
        if t_s <= times[0]:
            return values[0] if t_s == times[0] else 0.0
        i = bisect.bisect_right(times, t_s)
        if i >= len(times):
            return values[-1]
        t0, t1, v0, v1 = times[i - 1], times[i], values[i - 1], values[i]
        return v0 + (v1 - v0) * (t_s - t0) / (t1 - t0)


def disturbance(name: str) -> Disturbance:
    try:
        return Disturbance(name, PROFILES[name])
    except KeyError:
        raise ValueError(f"unknown disturbance {name!r}; known: {', '.join(PROFILES)}") from None
