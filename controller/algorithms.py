"""The control algorithms behind one small interface, and a registry.

Every algorithm is a pure object (no I/O, no clock, no globals):
- `update(bis, t_s) -> rate_mg_min`: a valid BIS sample (0 to 100) and its
  simulation time in s in, the rate to command in mg/min out. The caller feeds
  only valid samples, in time order; the algorithm computes dt itself, so a
  missing sample is simply a longer dt (capped by the algorithm's max_dt_s).
- `reset()`: back to the state after construction (same seed, same start).
- `.name`, `.settings` (a frozen dataclass with documented defaults),
  `.target_bis`, `.seed`, `.rate_mg_min` (the last output).

`make_algorithm("amcnfc" | "pid" | "event-pid", target_bis=50.0, seed=0,
**settings)` builds one; a setting is a field of that algorithm's settings
dataclass (AMCNFCSettings, PIDSettings, EventPIDSettings).
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

from controller.algorithm_common import check_finite
from controller.amcnfc import AMCNFC, AMCNFCSettings
from controller.pid import PID, EventPID, EventPIDSettings, PIDSettings

__all__ = ["Algorithm", "ALGORITHMS", "AMCNFC", "AMCNFCSettings", "PID", "PIDSettings",
           "EventPID", "EventPIDSettings", "make_algorithm", "settings_fields"]


class Algorithm(Protocol):
    name: str
    settings: object
    target_bis: float
    seed: int
    rate_mg_min: float

    def update(self, bis: float, t_s: float) -> float: ...

    def reset(self) -> None: ...


# name -> (class, settings dataclass)
ALGORITHMS = {
    AMCNFC.name: (AMCNFC, AMCNFCSettings),
    PID.name: (PID, PIDSettings),
    EventPID.name: (EventPID, EventPIDSettings),
}


def settings_fields(name: str) -> list[str]:
    """The setting names `make_algorithm(name, ...)` accepts."""
    return [f.name for f in dataclasses.fields(_lookup(name)[1])]


def make_algorithm(name: str, target_bis: float = 50.0, seed: int = 0, **settings) -> Algorithm:
    cls, settings_cls = _lookup(name)
    check_finite("target_bis", target_bis)
    if not 0 < target_bis < 100:
        raise ValueError(f"target_bis must be between 0 and 100 (exclusive), got {target_bis!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    known = settings_fields(name)
    unknown = sorted(set(settings) - set(known))
    if unknown:
        raise ValueError(f"unknown setting(s) {', '.join(unknown)} for algorithm {name!r}; "
                         f"accepted: {', '.join(known)}")
    return cls(settings_cls(**settings), target_bis=target_bis, seed=seed)


def _lookup(name: str):
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}") from None
