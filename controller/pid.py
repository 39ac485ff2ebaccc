"""PID (Padula et al. 2017 style) and event-based PID (Merigo et al. 2017).

PID: u = Kp (e + (1/Ti) integral(e dt) + Td de/dt), e = BIS - target (positive
e: too awake, more drug), in mg/min.
- derivative filtered by a first-order lag of time constant Td / N, taken on
  the measured BIS (same as on e for a fixed target, but a change of target
  gives no derivative kick);
- anti-windup by conditional integration: while the output is at a limit, the
  integral is not advanced in the direction that pushes further past it;
- output clipped to [rate_min_mg_min, rate_max_mg_min], the pump range.

Gains. The public retuned gains for the Schnider model (Kp = 0.0375 mg/s per
BIS, Ti = 300 s, Td = 13.5 s: BobAubouin/TIVA_Drug_Control, induction) are
Kp = 2.25 mg/min per BIS in mg/min. Under the paper's 50 mg/min cap they
already keep all 13 patients of the paper's table above BIS 40 during
induction (nadir 49.9 without noise): the cap, not the gains, limits the
induction, and conditional integration keeps the integral empty while the rate
is at 50 mg/min. A scan of Kp 1.5 to 4.5, Ti 150 to 600 s and Td 0 to 30 s
found none below BIS 46; a shorter Ti settles a little faster, a larger Kp
passes more noise to the pump. The published values are kept as defaults
(N = 5, not published, is the usual choice); see controller/README.md.

Time: the integral and the derivative use the time since the previous sample,
capped at max_dt_s (a gap is not extrapolated). The first sample sets the
clock and the derivative's reference.

Event-based PID: the PID runs on every sample (its state keeps going), but its
output is passed on only when it differs from the last value passed on by more
than threshold_mg_min; otherwise the last value passed on is returned. Fewer
rate changes reach the pump (lower TV).
"""
from __future__ import annotations

from dataclasses import dataclass

from controller.algorithm_common import check_finite, check_positive, check_rate_limits, clip, finite

PID_NAME = "pid"
EVENT_PID_NAME = "event-pid"


@dataclass(frozen=True)
class PIDSettings:
    """PID settings; rate in mg/min, times in s."""

    kp_mg_min_per_bis: float = 2.25    # public 0.0375 mg/s per BIS x 60
    ti_s: float = 300.0                # public value, kept (controller/README.md)
    td_s: float = 13.5                 # public value, kept
    n: float = 5.0                     # derivative filter: time constant td_s / n
    rate_min_mg_min: float = 0.0
    rate_max_mg_min: float = 50.0
    max_dt_s: float = 5.0              # longest interval one update integrates over

    def __post_init__(self):
        for name in ("kp_mg_min_per_bis", "ti_s", "n", "max_dt_s"):
            check_positive(name, getattr(self, name))
        check_finite("td_s", self.td_s)
        if self.td_s < 0:
            raise ValueError(f"td_s must be >= 0, got {self.td_s!r}")
        check_rate_limits(self.rate_min_mg_min, self.rate_max_mg_min)


@dataclass(frozen=True)
class EventPIDSettings(PIDSettings):
    """PID settings plus the send-on-delta threshold."""

    threshold_mg_min: float = 5.0      # pass the PID output on when it moved by more than this

    def __post_init__(self):
        super().__post_init__()
        check_finite("threshold_mg_min", self.threshold_mg_min)
        if self.threshold_mg_min < 0:
            raise ValueError(f"threshold_mg_min must be >= 0, got {self.threshold_mg_min!r}")


class PID:
    """update(bis, t_s) -> rate in mg/min; state: integral, filtered derivative, clock."""

    name = PID_NAME

    def __init__(self, settings: PIDSettings | None = None, target_bis: float = 50.0,
                 seed: int = 0):
        self.settings = settings or PIDSettings()
        self.target_bis = float(target_bis)
        self.seed = seed  # nothing random; kept for the common interface
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0        # (1/Ti) integral(e dt), in BIS
        self.derivative = 0.0      # filtered Td de/dt, in BIS
        self._bis_prev: float | None = None
        self._t_prev_s: float | None = None
        self._e_last = 0.0         # the last error (track() works from it)
        self.rate_mg_min = 0.0

    def update(self, bis: float, t_s: float) -> float:
        s = self.settings
        e = bis - self.target_bis
        if self._t_prev_s is None:
            dt = 0.0
        else:
            dt = min(s.max_dt_s, max(0.0, t_s - self._t_prev_s))
        if dt > 0.0:
            tf = s.td_s / s.n
            # Backward Euler of tf dD/dt + D = Td dBIS/dt.
            self.derivative = (tf * self.derivative + s.td_s * (bis - self._bis_prev)) / (tf + dt)
        self._t_prev_s, self._bis_prev = t_s, bis

        integral = self.integral + dt * e / s.ti_s
        raw = s.kp_mg_min_per_bis * (e + integral + self.derivative)
        winding_up = (raw > s.rate_max_mg_min and e > 0) or (raw < s.rate_min_mg_min and e < 0)
        if not winding_up:
            self.integral = integral
        else:
            raw = s.kp_mg_min_per_bis * (e + self.integral + self.derivative)
        self._e_last = e
        self.rate_mg_min = clip(raw, s.rate_min_mg_min, s.rate_max_mg_min)
        return self.rate_mg_min

    def track(self, rate_mg_min: float) -> None:
        """The pump delivers rate_mg_min, not the last output (a cap, a restart): the
        integral is set so that the last output is that rate (back-calculation), so the
        next update moves on from what was delivered."""
        s = self.settings
        rate = clip(rate_mg_min, s.rate_min_mg_min, s.rate_max_mg_min)
        self.integral = rate / s.kp_mg_min_per_bis - self._e_last - self.derivative
        self.rate_mg_min = rate

    def state(self) -> dict:
        """What a restarted controller takes over (JSON-able); not the clock."""
        return {"integral": self.integral, "derivative": self.derivative, "bis_prev": self._bis_prev,
                "e_last": self._e_last, "rate_mg_min": self.rate_mg_min}

    def restore(self, state: dict) -> None:
        keys = ("integral", "derivative", "e_last", "rate_mg_min")
        if not (isinstance(state, dict) and all(finite(state.get(k)) for k in keys)
                and (state.get("bis_prev") is None or finite(state.get("bis_prev")))):
            raise ValueError("not a PID state (integral, derivative, e_last, rate_mg_min)")
        self.integral, self.derivative, self._e_last, self.rate_mg_min = (float(state[k]) for k in keys)
        self._bis_prev = state.get("bis_prev")
        self._t_prev_s = None


class EventPID:
    """A PID whose output is passed on only when it moved by more than a threshold."""

    name = EVENT_PID_NAME

    def __init__(self, settings: EventPIDSettings | None = None, target_bis: float = 50.0,
                 seed: int = 0):
        self.settings = settings or EventPIDSettings()
        self.target_bis = float(target_bis)
        self.seed = seed
        self.pid = PID(self.settings, target_bis, seed)
        self.reset()

    def reset(self) -> None:
        self.pid.reset()
        self.sent_mg_min: float | None = None
        self.events = 0            # number of values passed on

    @property
    def rate_mg_min(self) -> float:
        return 0.0 if self.sent_mg_min is None else self.sent_mg_min

    def update(self, bis: float, t_s: float) -> float:
        proposed = self.pid.update(bis, t_s)
        if self.sent_mg_min is None or abs(proposed - self.sent_mg_min) > self.settings.threshold_mg_min:
            self.sent_mg_min = proposed
            self.events += 1
        return self.sent_mg_min

    def track(self, rate_mg_min: float) -> None:
        self.pid.track(rate_mg_min)
        self.sent_mg_min = self.pid.rate_mg_min

    def state(self) -> dict:
        return {"pid": self.pid.state(), "sent_mg_min": self.sent_mg_min, "events": self.events}

    def restore(self, state: dict) -> None:
        if not isinstance(state, dict):
            raise ValueError("not an event-PID state")
        sent, events = state.get("sent_mg_min"), state.get("events")
        if not ((sent is None or finite(sent)) and isinstance(events, int) and not isinstance(events, bool)):
            raise ValueError("not an event-PID state (sent_mg_min, events)")
        self.pid.restore(state.get("pid"))
        self.sent_mg_min, self.events = (None if sent is None else float(sent)), events
