"""Figures of merit of a session, per phase (MODEL.md "Figures of merit";
paper eqs. 24 to 29; the Python Anesthesia Simulator's induction set).

Pure functions over numpy arrays, then `phase_metrics(trend)` and
`metrics_from_trend(path_or_rows)` that split a trend by its `phase` column,
and `summarize(list_of_metric_dicts)` for Table 2 style reports.

Choices, stated once:
- BIS: `bis_measured` by default, the BIS the controller sees, as the paper
  computes its indices; pass `bis_column="bis_true"` for the patient's BIS.
- Rate: `rate_mg_min`, the rate the pump delivered, for TV and Q; TV_CMD is the
  TV of the commanded rate (`rate_cmd_mg_min`) when the record has it.
- Sampling period dt: the median step of the record's `t_s` (1 s on the rig);
  a record of one sample is taken at Ts = 1 s. Each sample stands for dt
  seconds (zero-order hold, as the controller and pump see it): IAE = dt * sum
  |target - BIS_j|, Q = dt * sum rate_j / 60.
- Missing samples (empty cell -> NaN: sensor off, pump silent) are left out:
  every BIS index is computed over the samples that have a BIS, at their own
  times, so a gap neither breaks nor confirms a stay in a band, and IAE counts
  only the seconds with a BIS (N_BIS_MISSING says how many had none). A missing
  rate adds nothing to Q, and TV is taken between the valid rates on either
  side of the gap.
- Windows: a phase is the rows with that `phase` label; times (TT, ST10, ...)
  are seconds from the phase's first row. TV sums changes inside the phase
  only (not the step from the previous phase, nor from 0 before the first
  sample).
- Bands are closed: 45 and 55 are inside 45-55.
- Output is JSON-safe: Python floats and ints, None where an index is
  undefined (no BIS in the window; an event that never happened).

Keys of one phase (units in METRIC_UNITS):
IAE, MDPE, MDAPE, WOBBLE, TV, TV_CMD, Q, TT (first BIS < 55), BIS_NADIR,
ST10 (enter and stay in 45-55 to the phase's end), ST20 (the same, 40-60),
US (undershoot below 45: 45 - nadir, or 0), T_REACH_40_60 (first BIS in
40-60), T_SETTLE_40_60 (= ST20 by definition; under the issue's name too),
OVERSHOOT_40 (below 40: 40 - nadir, or 0), and the window's T_START_S,
DURATION_S, N_SAMPLES, N_BIS_MISSING.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from tools.records import Trend, columns_from_rows, read_trend

DEFAULT_TS_S = 1.0

METRIC_UNITS = {
    "IAE": "BIS*s", "MDPE": "%", "MDAPE": "%", "WOBBLE": "%",
    "TV": "mg/min", "TV_CMD": "mg/min", "Q": "mg",
    "TT": "s", "BIS_NADIR": "BIS", "ST10": "s", "ST20": "s", "US": "BIS",
    "T_REACH_40_60": "s", "T_SETTLE_40_60": "s", "OVERSHOOT_40": "BIS",
    "T_START_S": "s", "DURATION_S": "s", "N_SAMPLES": "", "N_BIS_MISSING": "",
}

# Worst case over patients, per metric, for summarize():
#   "max": the largest value is worst (more error, more drug, more rate changes,
#          slower, deeper below the band);
#   "min": the smallest is worst (BIS_NADIR: the deepest BIS);
#   "absmax": the value farthest from 0, sign kept (MDPE: bias either way);
#   "max_none": a time to an event; the largest is worst, and "never" (None)
#          is worse than any time.
# Metrics not listed (window bookkeeping) have no worst case.
WORST = {
    "IAE": "max", "MDPE": "absmax", "MDAPE": "max", "WOBBLE": "max",
    "TV": "max", "TV_CMD": "max", "Q": "max", "BIS_NADIR": "min",
    "US": "max", "OVERSHOOT_40": "max",
    "TT": "max_none", "ST10": "max_none", "ST20": "max_none",
    "T_REACH_40_60": "max_none", "T_SETTLE_40_60": "max_none",
}


# --- indices over arrays ----------------------------------------------------

def sampling_period_s(t_s) -> float:
    """Median step of the time stamps; Ts = 1 s when there is no step."""
    t_s = np.asarray(t_s, dtype=float)
    t_s = t_s[np.isfinite(t_s)]
    steps = np.diff(t_s)
    steps = steps[steps > 0]
    return float(np.median(steps)) if steps.size else DEFAULT_TS_S


def performance_errors(bis, target: float = 50.0) -> np.ndarray:
    """PE_j = (BIS_j - target) / target * 100, over the samples that have a BIS."""
    _check_target(target)
    bis = _valid(bis)
    return (bis - target) / target * 100.0


def iae(bis, target: float = 50.0, dt_s: float = DEFAULT_TS_S) -> float | None:
    """Integral of |target - BIS| dt in BIS*s; None without any BIS."""
    bis = _valid(bis)
    if not bis.size:
        return None
    return float(np.sum(np.abs(target - bis)) * dt_s)


def mdpe(bis, target: float = 50.0) -> float | None:
    pe = performance_errors(bis, target)
    return float(np.median(pe)) if pe.size else None


def mdape(bis, target: float = 50.0) -> float | None:
    pe = performance_errors(bis, target)
    return float(np.median(np.abs(pe))) if pe.size else None


def wobble(bis, target: float = 50.0) -> float | None:
    """Varvel et al. 1992: median |PE_j - MDPE| (the paper's eq. 29 misprints
    MDAPE for MDPE)."""
    pe = performance_errors(bis, target)
    if not pe.size:
        return None
    return float(np.median(np.abs(pe - np.median(pe))))


def total_variation(rate_mg_min) -> float | None:
    """Sum of |u_k - u_(k-1)| in mg/min over the valid rates; None without any."""
    rate = _valid(rate_mg_min)
    if not rate.size:
        return None
    return float(np.sum(np.abs(np.diff(rate))))


def drug_mg(rate_mg_min, dt_s: float = DEFAULT_TS_S) -> float | None:
    """Q: propofol given in mg, each rate held for dt_s seconds."""
    rate = _valid(rate_mg_min)
    if not rate.size:
        return None
    return float(np.sum(rate) * dt_s / 60.0)


def time_below(t_s, bis, level: float = 55.0, t0_s: float | None = None) -> float | None:
    """Seconds from t0_s (default: the first time stamp) to the first BIS < level."""
    t, bis, t0_s = _pairs(t_s, bis, t0_s)
    hits = np.flatnonzero(bis < level)
    return float(t[hits[0]] - t0_s) if hits.size else None


def time_to_reach(t_s, bis, low: float, high: float, t0_s: float | None = None) -> float | None:
    """Seconds from t0_s to the first BIS inside [low, high]."""
    t, bis, t0_s = _pairs(t_s, bis, t0_s)
    hits = np.flatnonzero((bis >= low) & (bis <= high))
    return float(t[hits[0]] - t0_s) if hits.size else None


def settling_time(t_s, bis, low: float, high: float, t0_s: float | None = None) -> float | None:
    """Seconds from t0_s to the sample from which BIS stays inside [low, high]
    until the last sample; None if the last BIS is outside (never settled)."""
    t, bis, t0_s = _pairs(t_s, bis, t0_s)
    if not bis.size:
        return None
    outside = np.flatnonzero((bis < low) | (bis > high))
    if not outside.size:
        return float(t[0] - t0_s)
    last_out = outside[-1]
    if last_out == bis.size - 1:
        return None
    return float(t[last_out + 1] - t0_s)


def depth_below(bis, level: float) -> float | None:
    """How far BIS went below level: level - nadir if positive, else 0."""
    bis = _valid(bis)
    if not bis.size:
        return None
    return float(max(0.0, level - float(np.min(bis))))


def window_metrics(t_s, bis, rate_mg_min, target: float = 50.0,
                   dt_s: float | None = None, rate_cmd_mg_min=None) -> dict:
    """Every index over one window (the arrays are that window's rows).
    Times are from the window's first time stamp; dt_s defaults to the
    window's sampling period (pass the record's when the window is short)."""
    _check_target(target)
    t_s = np.asarray(t_s, dtype=float)
    bis = np.asarray(bis, dtype=float)
    rate = np.asarray(rate_mg_min, dtype=float)
    if not (t_s.shape == bis.shape == rate.shape):
        raise ValueError(
            f"t_s, bis and rate_mg_min must have the same length "
            f"(got {t_s.size}, {bis.size}, {rate.size})"
        )
    if dt_s is None:
        dt_s = sampling_period_s(t_s)
    t0 = float(t_s[0]) if t_s.size else 0.0
    nadir = _valid(bis)
    st20 = settling_time(t_s, bis, 40.0, 60.0, t0)
    result = {
        "IAE": iae(bis, target, dt_s),
        "MDPE": mdpe(bis, target),
        "MDAPE": mdape(bis, target),
        "WOBBLE": wobble(bis, target),
        "TV": total_variation(rate),
        "TV_CMD": None if rate_cmd_mg_min is None else total_variation(rate_cmd_mg_min),
        "Q": drug_mg(rate, dt_s),
        "TT": time_below(t_s, bis, 55.0, t0),
        "BIS_NADIR": float(np.min(nadir)) if nadir.size else None,
        "ST10": settling_time(t_s, bis, 45.0, 55.0, t0),
        "ST20": st20,
        "US": depth_below(bis, 45.0),
        "T_REACH_40_60": time_to_reach(t_s, bis, 40.0, 60.0, t0),
        "T_SETTLE_40_60": st20,
        "OVERSHOOT_40": depth_below(bis, 40.0),
        "T_START_S": t0,
        "DURATION_S": float(t_s[-1] - t_s[0] + dt_s) if t_s.size else 0.0,
        "N_SAMPLES": int(t_s.size),
        "N_BIS_MISSING": int(np.count_nonzero(~np.isfinite(bis))),
    }
    return _json_safe(result)


# --- per phase, from a record -------------------------------------------------

def phase_metrics(trend: Trend, target: float = 50.0, bis_column: str = "bis_measured",
                  rate_column: str = "rate_mg_min") -> dict[str, dict]:
    """{phase: window_metrics} for each phase label in the trend, in order of
    first appearance (a record without maintenance has no "maintenance" key).
    Rows with an empty phase belong to no phase. A trend without a `phase`
    column is one window named "session"."""
    for name in ("t_s", bis_column, rate_column):
        if name not in trend:
            raise ValueError(
                f"trend has no column {name!r} (columns: {', '.join(sorted(trend))})"
            )
    t_s = np.asarray(trend["t_s"], dtype=float)
    n = t_s.size
    phases = np.asarray(trend["phase"], dtype=str) if "phase" in trend else np.full(n, "session")
    dt_s = sampling_period_s(t_s)
    rate_cmd = trend.get("rate_cmd_mg_min")
    result: dict[str, dict] = {}
    for name in dict.fromkeys(p.strip() for p in phases):
        if not name:
            continue
        rows = (np.char.strip(phases) == name) & np.isfinite(t_s)
        result[name] = window_metrics(
            t_s[rows],
            np.asarray(trend[bis_column], dtype=float)[rows],
            np.asarray(trend[rate_column], dtype=float)[rows],
            target=target,
            dt_s=dt_s,
            rate_cmd_mg_min=None if rate_cmd is None else np.asarray(rate_cmd, dtype=float)[rows],
        )
    return result


def metrics_from_trend(path_or_rows: str | Path | Trend | Iterable[Mapping],
                       target: float = 50.0, bis_column: str = "bis_measured",
                       rate_column: str = "rate_mg_min") -> dict[str, dict]:
    """phase_metrics of a trend given as a CSV path, as columns (a dict of
    arrays, e.g. read_trend's), or as rows (dicts with the trend's columns)."""
    if isinstance(path_or_rows, (str, Path)):
        trend = read_trend(path_or_rows)
    elif isinstance(path_or_rows, Mapping):
        trend = columns_from_rows(path_or_rows)
    else:
        trend = columns_from_rows(list(path_or_rows))
    return phase_metrics(trend, target=target, bis_column=bis_column, rate_column=rate_column)


# --- over patients ------------------------------------------------------------

def summarize(metric_dicts: Sequence[Mapping]) -> dict:
    """Mean, standard deviation and worst case of each metric over sessions.

    Takes a list of one phase's metric dicts -> {metric: {"mean", "std",
    "worst", "worst_index", "n", "n_none"}}; or a list of per-phase dicts
    (metrics_from_trend's) -> {phase: {metric: ...}} for each phase found.
    - mean and std over the values that are not None; std is the sample
      standard deviation (ddof=1, the spread over a sample of patients), None
      for fewer than two values;
    - worst follows WORST (largest IAE, MDAPE, WOBBLE, TV, Q, US, OVERSHOOT_40,
      times; lowest BIS_NADIR; MDPE farthest from 0, sign kept); for a time to
      an event, a session where it never happened (None) is the worst: worst is
      then None and worst_index that session's; worst_index is the position in
      the input list (to name the patient);
    - n counts the values present, n_none the sessions without one.
    """
    dicts = list(metric_dicts)
    if dicts and all(_is_per_phase(d) for d in dicts):
        phases = list(dict.fromkeys(p for d in dicts for p in d))
        # Keep the input positions so worst_index still names the session.
        return {p: _summarize_flat([d.get(p, {}) for d in dicts]) for p in phases}
    return _summarize_flat(dicts)


def _summarize_flat(dicts: list[Mapping]) -> dict:
    names = list(dict.fromkeys(k for d in dicts for k in d))
    out = {}
    for name in names:
        values = [d.get(name) if name in d else None for d in dicts]
        present = [(i, float(v)) for i, v in enumerate(values)
                   if v is not None and math.isfinite(float(v))]
        xs = np.array([v for _, v in present], dtype=float)
        entry = {
            "mean": float(np.mean(xs)) if xs.size else None,
            "std": float(np.std(xs, ddof=1)) if xs.size >= 2 else None,
            "worst": None,
            "worst_index": None,
            "n": int(xs.size),
            "n_none": len(dicts) - int(xs.size),
        }
        rule = WORST.get(name)
        missing = [i for i, d in enumerate(dicts) if name in d and d[name] is None]
        if rule == "max_none" and missing:
            entry["worst_index"] = missing[0]
        elif rule and xs.size:
            key = {"max": xs, "max_none": xs, "min": -xs, "absmax": np.abs(xs)}[rule]
            pick = int(np.argmax(key))
            entry["worst"] = float(xs[pick])
            entry["worst_index"] = present[pick][0]
        out[name] = entry
    return out


# --- helpers -------------------------------------------------------------------

def _valid(values) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return values[np.isfinite(values)]


def _pairs(t_s, bis, t0_s):
    t_s = np.asarray(t_s, dtype=float)
    bis = np.asarray(bis, dtype=float)
    if t0_s is None:
        t0_s = float(t_s[0]) if t_s.size else 0.0
    keep = np.isfinite(t_s) & np.isfinite(bis)
    return t_s[keep], bis[keep], t0_s


def _check_target(target: float) -> None:
    ok = isinstance(target, numbers.Real) and not isinstance(target, bool)
    if not (ok and math.isfinite(target) and target > 0):
        raise ValueError(f"target must be a positive BIS value (0 to 100), got {target!r}")


def _is_per_phase(d: Mapping) -> bool:
    return bool(d) and all(isinstance(v, Mapping) for v in d.values())


def _json_safe(result: dict) -> dict:
    out = {}
    for key, value in result.items():
        if isinstance(value, (float, np.floating)):
            value = float(value)
            out[key] = value if math.isfinite(value) else None
        elif isinstance(value, np.integer):
            out[key] = int(value)
        else:
            out[key] = value
    return out
