"""Small helpers shared by the control algorithms (validation, limits)."""
from __future__ import annotations

import math


def clip(value: float, low: float, high: float) -> float:
    return min(high, max(low, value))


def finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_finite(name: str, value) -> None:
    if not finite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def check_positive(name: str, value) -> None:
    check_finite(name, value)
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def check_rate_limits(rate_min_mg_min: float, rate_max_mg_min: float) -> None:
    check_finite("rate_min_mg_min", rate_min_mg_min)
    check_finite("rate_max_mg_min", rate_max_mg_min)
    if not 0 <= rate_min_mg_min < rate_max_mg_min:
        raise ValueError("rate limits must satisfy 0 <= rate_min_mg_min < rate_max_mg_min, "
                         f"got {rate_min_mg_min!r} and {rate_max_mg_min!r}")
