"""Plots of sessions and of the paper's study (PNG, no screen needed).

Figures are built with matplotlib's object API (matplotlib.figure.Figure, saved
through the Agg canvas), not pyplot: no global state, no display, and nothing
changes the backend of a program that imports this module. Each function saves
a PNG and returns the Figure, so tests and callers can look inside it.

- plot_session(trend, out_path): BIS (measured; true, lighter) with the 40-60
  band and the target, and the infusion rate (delivered; commanded when it
  differs), against time in minutes, phases marked, alarm onsets marked.
- plot_overlay(trends_by_patient, out_path, quantity="bis" | "rate"): all
  patients in one figure, patient 9 dashed (paper figs. 8 to 11, 13 to 16).
- plot_stimulation_profile(profile, out_path): the surgical stimulation
  profile (paper fig. 12) with the labels A to H.
- plot_fault_comparison(with_fault, without_fault, out_path, fault_spans=...):
  one session with a fault beside its fault-free baseline (the fault study):
  the patient's BIS and the delivered rate, both runs, the fault shaded, the
  window judged after its start marked.

A trend is read_trend's dict of columns, or a path to a trend.csv.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tools.records import Trend, read_trend

BAND = (40.0, 60.0)
BAND_COLOR = "tab:green"
DPI = 100
OVERLAY_QUANTITIES = ("bis", "rate")
NOMINAL_PATIENT = 13
# Thirteen colours that can be told apart; the nominal patient is drawn black.
PATIENT_COLORS = (
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
    "tab:pink", "tab:gray", "tab:olive", "tab:cyan", "navy", "darkgoldenrod", "lime",
)

# Paper fig. 12 after Struys et al. 2004: each label sits over its segment of
# the profile in MODEL.md (minutes from the start of maintenance).
STRUYS_LABELS: dict[str, tuple[float, str]] = {
    "A": (11.0, "arousal: laryngoscopy / intubation"),
    "B": (20.6, "incision, then no stimulation (e.g. waiting for pathology)"),
    "C": (26.5, "abrupt stimulus after low-level stimulation"),
    "D": (32.0, "onset of continuous normal surgical stimulation"),
    "E": (37.25, "short-lasting, larger stimulus"),
    "F": (41.75, "short-lasting, larger stimulus"),
    "G": (48.75, "short-lasting, larger stimulus"),
    "H": (56.25, "withdrawal of stimulation (closing)"),
}


def plot_session(trend: Trend | str | Path, out_path: str | Path, title: str | None = None,
                 target: float = 50.0) -> Figure:
    """BIS and infusion rate of one session against time, in two panels."""
    trend = _load(trend)
    t_min = np.asarray(trend["t_s"], dtype=float) / 60.0
    fig = _figure(10.0, 6.5)
    ax_bis, ax_rate = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})

    _band_and_target(ax_bis, target)
    if "bis_true" in trend:
        ax_bis.plot(t_min, trend["bis_true"], color="tab:blue", alpha=0.35, lw=1.0,
                    label="BIS true (patient)")
    if "bis_measured" in trend:
        # NaN (sensor off) leaves a gap in the line, which is what happened.
        ax_bis.plot(t_min, trend["bis_measured"], color="tab:blue", lw=1.3,
                    label="BIS measured (monitor)")
    _mark_alarms(ax_bis, t_min, trend.get("alarms"))
    ax_bis.set_ylim(0, 100)
    ax_bis.set_ylabel("BIS (0-100)")
    ax_bis.legend(loc="upper right", fontsize="small")
    ax_bis.grid(True, alpha=0.3)

    delivered = np.asarray(trend["rate_mg_min"], dtype=float)
    ax_rate.step(t_min, delivered, where="post", color="tab:orange", lw=1.3,
                 label="delivered by the pump")
    commanded = trend.get("rate_cmd_mg_min")
    if commanded is not None and _differs(np.asarray(commanded, dtype=float), delivered):
        ax_rate.step(t_min, commanded, where="post", color="black", lw=0.9, ls="--",
                     label="commanded by the controller")
    ax_rate.set_ylim(bottom=0)
    ax_rate.set_ylabel("Propofol rate (mg/min)")
    ax_rate.set_xlabel("Time (min)")
    ax_rate.legend(loc="upper right", fontsize="small")
    ax_rate.grid(True, alpha=0.3)

    _mark_phases((ax_bis, ax_rate), t_min, trend.get("phase"))
    fig.suptitle(title or "Closed-loop session: BIS and propofol infusion")
    _save(fig, out_path)
    return fig


def plot_overlay(trends_by_patient: Mapping[int, Trend | str | Path], out_path: str | Path,
                 quantity: str = "bis", title: str | None = None, target: float = 50.0,
                 phase: str | None = None, bis_column: str = "bis_measured",
                 dashed: Sequence[int] = (9,)) -> Figure:
    """All patients in one axes, one line each, labelled by patient number;
    the patients in `dashed` (the paper's most sensitive, 9) dashed.
    With `phase`, only that phase's rows, time from the phase's start."""
    if quantity not in OVERLAY_QUANTITIES:
        raise ValueError(
            f"quantity must be one of {', '.join(OVERLAY_QUANTITIES)}, got {quantity!r}"
        )
    fig = _figure(9.0, 5.0)
    ax = fig.subplots()
    if quantity == "bis":
        _band_and_target(ax, target)
        band_legend = ax.legend(loc="lower left", fontsize="small")
    patients = sorted(trends_by_patient)
    patient_lines = []
    for i, number in enumerate(patients):
        trend = _load(trends_by_patient[number])
        t_min, rows = _window(trend, phase)
        nominal = number == NOMINAL_PATIENT
        style = {"color": "black" if nominal else PATIENT_COLORS[i % len(PATIENT_COLORS)],
                 "lw": 1.8 if nominal else 1.2, "ls": "--" if number in dashed else "-",
                 "label": f"{number} (nominal)" if nominal else str(number)}
        if quantity == "bis":
            lines = ax.plot(t_min, np.asarray(trend[bis_column], dtype=float)[rows], **style)
        else:
            lines = ax.step(t_min, np.asarray(trend["rate_mg_min"], dtype=float)[rows],
                            where="post", **style)
        patient_lines += lines
    if quantity == "bis":
        ax.set_ylim(0, 100)
        ax.set_ylabel("BIS (0-100)" + (" measured" if bis_column == "bis_measured" else " true"))
    else:
        ax.set_ylim(bottom=0)
        ax.set_ylabel("Propofol rate delivered (mg/min)")
    ax.set_xlabel(f"Time from the start of {phase} (min)" if phase else "Time (min)")
    ax.grid(True, alpha=0.3)
    ax.legend(handles=patient_lines, title="patient", loc="center left",
              bbox_to_anchor=(1.01, 0.5), fontsize="small")
    if quantity == "bis":
        ax.add_artist(band_legend)  # a second legend replaces the first unless kept
    default = "BIS of all patients" if quantity == "bis" else "Propofol infusion of all patients"
    dashed_note = ", ".join(str(p) for p in dashed if p in trends_by_patient)
    if dashed_note:
        default += f" (patient {dashed_note}: dashed)"
    ax.set_title(title or default)
    _save(fig, out_path)
    return fig


def plot_stimulation_profile(profile: Sequence[tuple[float, float]] | Callable[[float], float],
                             out_path: str | Path, title: str | None = None,
                             labels: Mapping[str, tuple[float, str]] | None = STRUYS_LABELS,
                             duration_min: float | None = None) -> Figure:
    """The stimulation added to BIS against time. `profile` is a list of
    (t_min, delta_bis) breakpoints (drawn as the straight lines between them)
    or a callable t_s -> delta_bis (sampled every second). `labels` maps a
    letter to (t_min, meaning); the default is the Struys profile's A to H;
    pass None for another profile."""
    if callable(profile):
        end_min = duration_min if duration_min is not None else 60.0
        t_min = np.arange(0.0, end_min * 60.0 + 1.0, 1.0) / 60.0
        delta = np.array([float(profile(t * 60.0)) for t in t_min])
    else:
        points = np.asarray(profile, dtype=float)
        if points.ndim != 2 or points.shape[1] != 2 or not len(points):
            raise ValueError("profile must be (t_min, delta_bis) points or a callable t_s -> delta")
        t_min, delta = points[:, 0], points[:, 1]
        end_min = duration_min if duration_min is not None else max(60.0, float(t_min[-1]))
        if t_min[-1] < end_min:  # the profile holds its last value
            t_min, delta = np.append(t_min, end_min), np.append(delta, delta[-1])

    fig = _figure(9.0, 5.0)
    ax = fig.subplots()
    ax.plot(t_min, delta, color="tab:red", lw=1.5, label="stimulation added to BIS")
    ax.axhline(0.0, color="gray", lw=0.8)
    if labels:
        for letter, (at_min, _meaning) in labels.items():
            near = (t_min >= at_min - 0.5) & (t_min <= at_min + 0.5)
            y = float(np.max(delta[near])) if near.any() else float(np.interp(at_min, t_min, delta))
            ax.text(at_min, y + 1.5, letter, ha="center", va="bottom", fontweight="bold")
        # The key under the axes, in two columns.
        lines = [f"{letter}: {meaning}" for letter, (_, meaning) in labels.items()]
        half = (len(lines) + 1) // 2
        for column, x in ((lines[:half], 0.06), (lines[half:], 0.53)):
            fig.text(x, 0.02, "\n".join(column), fontsize="small", va="bottom", ha="left")
        fig.subplots_adjust(bottom=0.12 + 0.045 * half)
    low, high = float(np.min(delta)), float(np.max(delta))
    ax.set_ylim(min(-5.0, low - 5.0), high + 8.0)
    ax.set_xlim(0.0, end_min)
    ax.set_xlabel("Time from the start of maintenance (min)")
    ax.set_ylabel("Added to BIS (BIS units)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    ax.set_title(title or "Surgical stimulation profile (after Struys et al. 2004)")
    _save(fig, out_path)
    return fig


def plot_fault_comparison(with_fault: Trend | str | Path, without_fault: Trend | str | Path | None,
                          out_path: str | Path, fault_spans: Sequence[tuple[float, float]] = (),
                          window: tuple[float, float] | None = None, title: str | None = None,
                          target: float = 50.0, bis_column: str = "bis_true",
                          from_s: float | None = None) -> Figure:
    """BIS (`bis_column`, default the patient's) and delivered rate of a session with a
    fault and of the same session without it (None: not drawn), against time in s.
    `fault_spans` [(t0, t1)] are shaded; `window` (start, end) is the span judged after
    the fault, marked by its edges; `from_s` is where the time axis starts (default: 300 s
    before the first fault, or 0)."""
    fault = _load(with_fault)
    baseline = _load(without_fault) if without_fault is not None else None
    fig = _figure(10.0, 6.5)
    ax_bis, ax_rate = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    _band_and_target(ax_bis, target)
    who = "patient" if bis_column == "bis_true" else "measured"
    for trend, style in ((baseline, {"color": "black", "ls": "--", "lw": 1.2, "label": "without the fault"}),
                         (fault, {"color": "tab:blue", "lw": 1.5, "label": "with the fault"})):
        if trend is None:
            continue
        t_s = np.asarray(trend["t_s"], dtype=float)
        ax_bis.plot(t_s, np.asarray(trend[bis_column], dtype=float),
                    **dict(style, label=f"BIS ({who}) {style['label']}"))
        ax_rate.step(t_s, np.asarray(trend["rate_mg_min"], dtype=float), where="post",
                     **dict(style, label=f"delivered {style['label']}"))
    for i, (t0, t1) in enumerate(fault_spans):
        for ax in (ax_bis, ax_rate):
            ax.axvspan(t0, t1, color="tab:red", alpha=0.15, lw=0, label="fault" if i == 0 and ax is ax_bis else None)
    if window is not None:
        for ax in (ax_bis, ax_rate):
            for edge in window:
                ax.axvline(edge, color="tab:red", ls=":", lw=1.0)
        ax_bis.text(window[0], 1.01, " window judged", transform=ax_bis.get_xaxis_transform(),
                    ha="left", va="bottom", fontsize="small", color="tab:red")
    t_all = np.asarray(fault["t_s"], dtype=float)
    if t_all.size:
        start = from_s
        if start is None:
            first = min((t0 for t0, _ in fault_spans), default=None)
            start = 0.0 if first is None else max(0.0, first - 300.0)
        ax_rate.set_xlim(start, float(t_all[-1]))
    ax_bis.set_ylim(0, 100)
    ax_bis.set_ylabel("BIS (0-100)")
    ax_bis.legend(loc="lower left", fontsize="small")
    ax_bis.grid(True, alpha=0.3)
    ax_rate.set_ylim(bottom=0)
    ax_rate.set_ylabel("Propofol rate (mg/min)")
    ax_rate.set_xlabel("Time (s)")
    ax_rate.legend(loc="lower left", fontsize="small")
    ax_rate.grid(True, alpha=0.3)
    fig.suptitle(title or "BIS with and without the fault")
    _save(fig, out_path)
    return fig


# --- helpers -------------------------------------------------------------------

def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, out_path: str | Path) -> None:
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, format="png", dpi=DPI, bbox_inches="tight")


def _load(trend: Trend | str | Path) -> Trend:
    return read_trend(trend) if isinstance(trend, (str, Path)) else trend


def _band_and_target(ax, target: float) -> None:
    ax.axhspan(*BAND, color=BAND_COLOR, alpha=0.12, lw=0, label="40-60 band")
    ax.axhline(target, color="gray", ls="--", lw=1.0, label=f"target {target:g}")


def _differs(a: np.ndarray, b: np.ndarray) -> bool:
    both = np.isfinite(a) & np.isfinite(b)
    return bool(np.any(np.abs(a[both] - b[both]) > 1e-9) or np.any(np.isfinite(a) != np.isfinite(b)))


def _window(trend: Trend, phase: str | None) -> tuple[np.ndarray, np.ndarray]:
    t_s = np.asarray(trend["t_s"], dtype=float)
    if phase is None:
        return t_s / 60.0, np.ones(t_s.size, dtype=bool)
    if "phase" not in trend:
        raise ValueError(f"phase {phase!r} asked for, but the trend has no phase column")
    rows = np.char.strip(np.asarray(trend["phase"], dtype=str)) == phase
    t0 = t_s[rows][0] if rows.any() else 0.0
    return (t_s[rows] - t0) / 60.0, rows


def _mark_phases(axes, t_min: np.ndarray, phases) -> None:
    if phases is None or not len(phases):
        return
    phases = np.char.strip(np.asarray(phases, dtype=str))
    starts = [0] + [i for i in range(1, len(phases)) if phases[i] != phases[i - 1]]
    for i in starts:
        if not phases[i]:
            continue
        if i > 0:
            for ax in axes:
                ax.axvline(t_min[i], color="dimgray", ls=":", lw=1.2)
        axes[0].text(t_min[i], 1.01, f" {phases[i]}", transform=axes[0].get_xaxis_transform(),
                     ha="left", va="bottom", fontsize="small", color="dimgray")


def _mark_alarms(ax, t_min: np.ndarray, alarms) -> None:
    if alarms is None:
        return
    active = np.char.strip(np.asarray(alarms, dtype=str)) != ""
    onsets = np.flatnonzero(active & ~np.concatenate(([False], active[:-1])))
    if onsets.size:
        ax.plot(t_min[onsets], np.full(onsets.size, 97.0), "v", color="tab:red",
                ls="none", label="alarm raised")
