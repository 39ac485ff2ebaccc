"""What the virtual BIS monitor measures: pure, no I/O, one update per second.

`BisMonitorModel.update(sample)` takes the patient's state for one simulated
second (`PatientSample`; its `bis_measured` already carries the measurement
noise of MODEL.md) and returns the `BisReading` a monitor would report for it.
The device face turns readings into ASCII lines or binary PROCESSED_VARS.

## Processing of BIS

- `ideal`: BIS is the patient's `bis_measured`, at once, as the paper assumes.
  The other variables are the noise-free functions below.
- `realistic`: what a real monitor does. The BIS engine computes an index per
  second from the latest EEG epochs and displays the mean over the smoothing
  window, the "smoothing rate" setting of the A-2000 / Vista: 15 s (default) or
  30 s (`smoothing_s`). On top of that the computation itself lags by
  `computation_delay_s` (default 5 s: epoch buffering and artifact checks).
  So a step in the patient's BIS first shows `computation_delay_s` later, is
  half-way after about computation_delay_s + smoothing_s / 2 (12.5 s by
  default, 20 s with 30 s smoothing) and complete after
  computation_delay_s + smoothing_s - 1. These are this project's choices,
  consistent with the index delays reported for BIS (Pilge et al.,
  Anesthesiology 2006;104:488: from about 14 s up to minutes, depending on
  the transition). The other EEG variables go through
  the same delay; SR is the mean over 63 s (VSCaptureBISV's struct comment:
  "percent of suppressed seconds in last 63 sec"); SEF and total power through
  the smoothing window; EMG, SQI and impedance get a small seeded wander.
  Before the first update the monitor is taken to have been running on the
  same patient: the windows start filled with the first second's values, so
  BIS is there from t = 0.

## The other variables (plausible, documented models, not EEG physiology)

Written for the patient's hypnotic state b = `bis_true` (without the index's
measurement noise) and the stimulation d = `disturbance_bis`:
- SR (`suppression_ratio_pct`): 0 while b >= 40; 4 (40 - b) between 40 and 30
  (40 % at b = 30); below 30 the suppression regime of the BIS algorithm,
  BIS ~ 50 - SR / 2 (Rampil, Anesthesiology 1998;89:980), i.e. SR = 100 - 2 b.
- EMG low, 70-110 Hz power in dB (`emg_low_db`): 28 + 20 (b - 40) / 60 for
  b in [40, 100] (28 dB anaesthetised, 48 dB awake), + 0.3 dB per BIS point of
  stimulation, with a seeded wander of sd 1.5 dB in both processings (a live
  EMG never stands still; a reading whose BIS, SQI and EMG all stand still is
  what the controller takes for a frozen monitor). Range ~25-55 dB, as
  monitors show.
- SEF95 (`sef95_hz`): 2 + 0.3 b below b = 20, then 8 + 0.225 (b - 20)
  (26 Hz awake, ~15 Hz at BIS 50, ~11 Hz at BIS 36; real sample: BIS 36.2,
  SEF 10.1). Capped at the wire's 30 Hz.
- total power (`total_power_db`): 60 dB awake rising to 70 dB at b = 40 as slow
  waves grow, held below, minus 0.25 dB per % of suppression (isoelectric EEG
  has little power).
- SQI: 100 % (ideal) or 98 % with a wander of sd 1.5, at most 100 (realistic)
  while the signal is good.
- impedance, channels 1 and 2, kOhm: a seeded value in 1.5-4.5 kOhm per
  channel (a well-applied sensor: a couple of kOhm), with a slow wander of
  sd 0.1 kOhm (realistic).

## States (sensor_state; precedence sensor_off > lead_off > artifact > ok)

| state | bis | sqi_pct | SR, SEF, power, EMG | impedance (flags) | artifact_masks (ch1, ch2, ch12) | bisbits |
|---|---|---|---|---|---|---|
| ok | value | 100 (ideal), ~95-100 (realistic) | values | values (0) | 0, 0, 0 | 0 |
| artifact | value, None when SQI < `sqi_blank_pct` (15 %) | the set level | values | values (0x2 noise) | 0x88 each | 0 |
| lead_off (channel c) | None | 0 | None | channel c 1000 (0x5: high, lead off), the other a value (0) | c: 0x9010, other 0, ch12: 0x2000 | 0 |
| sensor_off | None | 0 | None | None, None (0) | 0x06001000 each | 0x8000 |

- SQI blanking: the BIS Vista shows BIS normally with SQI >= 50, as less
  reliable (hollow digits) between 15 and 50, and not at all below 15 (the
  operator manual's rule as commonly quoted; not checked against a copy here).
  The project follows it with `sqi_blank_pct` (a setting) and
  `BisReading.bis_reliable`. The per-second
  values of a blanked second are left out of the smoothing window, so BIS comes
  back through the window when the artifact ends.
- `set_artifact(True)` sets SQI 10 % (BIS blanked); `set_artifact(35.0)` sets
  SQI 35 % (BIS shown, unreliable); `set_artifact(False)` clears it.
- sensor off / lead off blank BIS at once and restart the computation: after
  reconnection BIS (and SQI, 0 until then) is back `computation_delay_s` later
  (realistic), then builds up through the smoothing window.
- Masks and bits, from the public captures: no sensor gives BISBIT 8000 and
  ARTF2 06001000 (PROTOCOLS.md); in the Vista captures (sensor off the patient)
  the channel at 1000 kOhm showed 00009010 and the combined channel 00002000;
  0x88 is a pair of bits seen while the sensor was handled. What each bit
  means is not public: these values are the project's reading.

## On the wire (for the device face)

None means "no valid value". The captures show a blanked BIS with a sensor
connected as `0.0` with SQI 0 (not -3276.8) in ASCII, and a missing sensor as
0.0 values with BISBIT 8000 (PROTOCOLS.md); binary mode carries the invalid
sentinel (-32768) for None. Impedance None is "not measured".
"""
from __future__ import annotations

import enum
import math
import random
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from emulators.simulated_patient import PatientSample

PROCESSINGS = ("ideal", "realistic")
SMOOTHING_CHOICES_S = (15, 30)
DEFAULT_SMOOTHING_S = 15
DEFAULT_COMPUTATION_DELAY_S = 5
MAX_COMPUTATION_DELAY_S = 60
SR_WINDOW_S = 63
SQI_BLANK_PCT = 15.0            # BIS blanked below this SQI
SQI_UNRELIABLE_PCT = 50.0       # below this a real monitor marks BIS unreliable
ARTIFACT_DEFAULT_SQI_PCT = 10.0  # set_artifact(True)
SQI_GOOD_PCT = 98.0

IMPEDANCE_LEAD_OFF_KOHM = 1000.0
IMPEDANCE_HIGH_KOHM = 7.5       # above this the test result says "high"
IMP_HIGH = 0x1                  # impedance test result bits (PROTOCOLS.md)
IMP_NOISE = 0x2
IMP_LEAD_OFF = 0x4

ARTF_NONE = 0x00000000
ARTF_NO_SENSOR = 0x06001000
ARTF_LEAD_OFF = 0x00009010
ARTF_HIGH_IMPEDANCE = 0x00002000
ARTF_ARTIFACT = 0x00000088
BISBITS_NO_SENSOR = 0x8000


class SensorState(enum.StrEnum):
    OK = "ok"
    SENSOR_OFF = "sensor_off"
    LEAD_OFF = "lead_off"
    ARTIFACT = "artifact"


@dataclass(frozen=True)
class BisReading:
    t_s: float
    bis: float | None                  # None: not valid (blanked)
    sqi_pct: float
    emg_db: float | None               # EMG low, dB
    sr_pct: float | None               # suppression ratio
    sef_hz: float | None               # spectral edge frequency 95 %
    total_power_db: float | None
    impedance_kohm: tuple[float | None, float | None]   # channels 1, 2
    impedance_flags: tuple[int, int]   # IMP_* bits per channel
    artifact_masks: tuple[int, int, int]   # ARTF2 of Ch. 1, Ch. 2, Ch. 12
    sensor_state: SensorState
    bisbits: int

    @property
    def artifact_mask(self) -> int:
        """The combined channel's (Ch. 12) artifact mask."""
        return self.artifact_masks[2]

    @property
    def bis_reliable(self) -> bool:
        """BIS shown and SQI high enough for a real monitor to show it as reliable."""
        return self.bis is not None and self.sqi_pct >= SQI_UNRELIABLE_PCT


# -- the variables as functions of the hypnotic state ------------------------------------
def _clip(x: float, lo: float, hi: float) -> float:
    return min(hi, max(lo, x))


def suppression_ratio_pct(bis: float) -> float:
    """Fraction of suppressed EEG, %: 0 above BIS 40, 40 % at 30, 100 % at 0."""
    if bis >= 40.0:
        return 0.0
    if bis >= 30.0:
        return 4.0 * (40.0 - bis)
    return _clip(100.0 - 2.0 * bis, 0.0, 100.0)


def emg_low_db(bis: float, disturbance_bis: float = 0.0) -> float:
    """EMG low, dB: 28 anaesthetised, 48 awake, more under stimulation."""
    depth = _clip((bis - 40.0) / 60.0, 0.0, 1.0)
    return 28.0 + 20.0 * depth + 0.3 * max(0.0, disturbance_bis)


def sef95_hz(bis: float) -> float:
    """Spectral edge frequency 95 %, Hz."""
    bis = _clip(bis, 0.0, 100.0)
    sef = 2.0 + 0.3 * bis if bis < 20.0 else 8.0 + 0.225 * (bis - 20.0)
    return min(30.0, sef)


def total_power_db(bis: float, sr_pct: float) -> float:
    """Total EEG power, dB re 0.01 uV rms."""
    slow_waves = _clip((100.0 - bis) / 60.0, 0.0, 1.0)
    return 60.0 + 10.0 * slow_waves - 0.25 * sr_pct


class _Wander:
    """First-order autoregressive noise: standard deviation sd, time constant tau_s."""

    def __init__(self, rng: random.Random, sd: float, tau_s: float):
        self._rng = rng
        self._a = math.exp(-1.0 / tau_s)
        self._b = sd * math.sqrt(1.0 - self._a**2)
        self.value = rng.gauss(0.0, sd)

    def step(self) -> float:
        self.value = self._a * self.value + self._b * self._rng.gauss(0.0, 1.0)
        return self.value


@dataclass(frozen=True)
class _Second:
    """One second of EEG as the engine sees it, before delay and smoothing."""
    bis: float | None      # None: this second does not count towards BIS
    sr_pct: float
    sef_hz: float
    total_power_db: float
    emg_db: float


def _mean(values) -> float | None:
    good = [v for v in values if v is not None]
    return sum(good) / len(good) if good else None


class BisMonitorModel:
    """The measuring part of a BIS monitor, fed once per simulated second."""

    def __init__(self, processing: str = "ideal", seed: int = 0, *,
                 smoothing_s: int = DEFAULT_SMOOTHING_S,
                 computation_delay_s: int = DEFAULT_COMPUTATION_DELAY_S,
                 sqi_blank_pct: float = SQI_BLANK_PCT):
        if processing not in PROCESSINGS:
            raise ValueError(f"processing must be one of {', '.join(PROCESSINGS)}; got {processing!r}")
        if smoothing_s not in SMOOTHING_CHOICES_S:
            raise ValueError(f"smoothing_s must be one of {', '.join(map(str, SMOOTHING_CHOICES_S))} "
                             f"(seconds); got {smoothing_s!r}")
        if (not isinstance(computation_delay_s, int) or isinstance(computation_delay_s, bool)
                or not 0 <= computation_delay_s <= MAX_COMPUTATION_DELAY_S):
            raise ValueError(f"computation_delay_s must be an integer from 0 to {MAX_COMPUTATION_DELAY_S} "
                             f"(seconds); got {computation_delay_s!r}")
        if not 0.0 <= sqi_blank_pct <= 100.0:
            raise ValueError(f"sqi_blank_pct must be within 0 to 100 (%); got {sqi_blank_pct!r}")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ValueError(f"seed must be an integer; got {seed!r}")
        self.processing = processing
        self.seed = seed
        self.smoothing_s = smoothing_s
        self.computation_delay_s = computation_delay_s
        self.sqi_blank_pct = float(sqi_blank_pct)
        self._realistic = processing == "realistic"

        rng = random.Random(seed)
        self._impedance_base_kohm = (rng.uniform(1.5, 4.5), rng.uniform(1.5, 4.5))
        # One generator, always drawn in the same order every second, whatever the state.
        self._wander_sqi = _Wander(rng, 1.5, 10.0)
        self._wander_emg = _Wander(rng, 1.5, 20.0)
        self._wander_sef = _Wander(rng, 0.6, 10.0)
        self._wander_power = _Wander(rng, 1.0, 30.0)
        self._wander_imp = (_Wander(rng, 0.1, 120.0), _Wander(rng, 0.1, 120.0))

        self._sensor_off = False
        self._lead_off_channel: int | None = None
        self._artifact_sqi_pct: float | None = None
        self._started = False
        self._delay: deque[_Second | None] = deque(maxlen=computation_delay_s + 1)
        self._bis_window: deque[float | None] = deque(maxlen=smoothing_s)
        self._sr_window: deque[float | None] = deque(maxlen=SR_WINDOW_S)
        self._sef_window: deque[float | None] = deque(maxlen=smoothing_s)
        self._power_window: deque[float | None] = deque(maxlen=smoothing_s)

    # -- states a real monitor has ------------------------------------------------------
    def set_sensor_off(self, off: bool) -> None:
        """No sensor connected (or the sensor cable unplugged)."""
        off = bool(off)
        if off and not self._sensor_off:
            self._restart()
        self._sensor_off = off

    def set_lead_off(self, off: bool, channel: int = 1) -> None:
        """One electrode lost contact; `channel` (1 or 2) is the one that reads it."""
        if channel not in (1, 2):
            raise ValueError(f"channel must be 1 or 2; got {channel!r}")
        if off:
            if self._lead_off_channel is None:
                self._restart()
            self._lead_off_channel = channel
        else:
            self._lead_off_channel = None

    def set_artifact(self, artifact: bool | float) -> None:
        """Artifacts in the signal: True (SQI 10 %), an SQI level in %, or False."""
        if artifact is None or artifact is False:
            self._artifact_sqi_pct = None
        elif artifact is True:
            self._artifact_sqi_pct = ARTIFACT_DEFAULT_SQI_PCT
        elif isinstance(artifact, (int, float)) and 0.0 <= artifact <= 100.0:
            self._artifact_sqi_pct = float(artifact)
        else:
            raise ValueError("artifact must be True, False or an SQI level within 0 to 100 (%); "
                             f"got {artifact!r}")

    @property
    def sensor_state(self) -> SensorState:
        if self._sensor_off:
            return SensorState.SENSOR_OFF
        if self._lead_off_channel is not None:
            return SensorState.LEAD_OFF
        if self._artifact_sqi_pct is not None:
            return SensorState.ARTIFACT
        return SensorState.OK

    def _restart(self) -> None:
        """The engine starts over (no EEG): realistic BIS returns only through the delay."""
        for buf in (self._delay, self._bis_window, self._sr_window, self._sef_window,
                    self._power_window):
            buf.clear()
        self._started = True  # no pre-filling after a restart

    # -- one second -----------------------------------------------------------------------
    def update(self, sample: PatientSample) -> BisReading:
        state = self.sensor_state
        if self._realistic:
            wander_sqi = self._wander_sqi.step()
            wander_emg = self._wander_emg.step()
            wander_sef = self._wander_sef.step()
            wander_power = self._wander_power.step()
            wander_imp = (self._wander_imp[0].step(), self._wander_imp[1].step())
        else:
            # EMG wanders in both processings: a live EMG never stands still to the last
            # digit (the controller takes BIS, SQI and EMG all unchanged for 30 s as a
            # frozen monitor), and the controller does not use it otherwise
            wander_emg = self._wander_emg.step()
            wander_sqi = wander_sef = wander_power = 0.0
            wander_imp = (0.0, 0.0)

        eeg = state in (SensorState.OK, SensorState.ARTIFACT)
        if not eeg:
            sqi = 0.0
        elif state == SensorState.ARTIFACT:
            sqi = self._artifact_sqi_pct + (wander_sqi if 0.0 < self._artifact_sqi_pct < 100.0 else 0.0)
        else:
            sqi = SQI_GOOD_PCT + wander_sqi if self._realistic else 100.0
        sqi = _clip(sqi, 0.0, 100.0)
        blanked = not eeg or sqi < self.sqi_blank_pct

        bis = sr = sef = power = emg = None
        if eeg:
            b = sample.bis_true
            sr_now = suppression_ratio_pct(b)
            second = (None if blanked else sample.bis_measured, sr_now, sef95_hz(b),
                      total_power_db(b, sr_now), emg_low_db(b, sample.disturbance_bis))
            if self._realistic:
                bis, sr, sef, power, emg = self._process(_Second(*second))
                if sr is None:   # restarted, no EEG through the delay yet: no signal quality
                    sqi = 0.0
                if sef is not None:
                    sef = _clip(sef + wander_sef, 0.0, 30.0)
                if power is not None:
                    power = _clip(power + wander_power, 0.0, 100.0)
                if emg is not None:
                    emg = _clip(emg + wander_emg, 0.0, 100.0)
            else:       # what the engine computed this second, as it is
                bis, sr, sef, power, emg = second
                emg = _clip(emg + wander_emg, 0.0, 100.0)
            if blanked:
                bis = None
        elif self._realistic:
            self._process(None)  # the engine's time goes on without EEG

        impedance, flags = self._impedance(state, wander_imp)
        return BisReading(
            t_s=sample.t_s, bis=bis, sqi_pct=sqi, emg_db=emg, sr_pct=sr, sef_hz=sef,
            total_power_db=power, impedance_kohm=impedance, impedance_flags=flags,
            artifact_masks=self._artifact_masks(state), sensor_state=state,
            bisbits=BISBITS_NO_SENSOR if state == SensorState.SENSOR_OFF else 0)

    def _process(self, second: _Second | None):
        """Delay, then smoothing windows; returns (bis, sr, sef, power, emg)."""
        if not self._started:
            self._started = True
            if second is not None:  # the monitor ran before t = 0 on the same patient
                for _ in range(SR_WINDOW_S):
                    self._push_window(second)
                for _ in range(self._delay.maxlen - 1):
                    self._delay.append(second)
        self._delay.append(second)
        delayed = self._delay[0] if len(self._delay) == self._delay.maxlen else None
        self._push_window(delayed)
        if delayed is None:   # just restarted: nothing has come through the delay yet
            return None, None, None, None, None
        return (_mean(self._bis_window), _mean(self._sr_window), _mean(self._sef_window),
                _mean(self._power_window), delayed.emg_db)

    def _push_window(self, second: _Second | None) -> None:
        if second is None:
            for w in (self._bis_window, self._sr_window, self._sef_window, self._power_window):
                w.append(None)
            return
        self._bis_window.append(second.bis)
        self._sr_window.append(second.sr_pct)
        self._sef_window.append(second.sef_hz)
        self._power_window.append(second.total_power_db)

    def _impedance(self, state: SensorState, wander: tuple[float, float]):
        if state == SensorState.SENSOR_OFF:
            return (None, None), (0, 0)
        values = [round(max(0.1, base + w), 2) for base, w in zip(self._impedance_base_kohm, wander)]
        flags = [IMP_HIGH if v > IMPEDANCE_HIGH_KOHM else 0 for v in values]
        if state == SensorState.LEAD_OFF:
            i = self._lead_off_channel - 1
            values[i] = IMPEDANCE_LEAD_OFF_KOHM
            flags[i] = IMP_HIGH | IMP_LEAD_OFF
        elif state == SensorState.ARTIFACT:
            flags = [f | IMP_NOISE for f in flags]
        return tuple(values), tuple(flags)

    def _artifact_masks(self, state: SensorState) -> tuple[int, int, int]:
        if state == SensorState.SENSOR_OFF:
            return (ARTF_NO_SENSOR,) * 3
        if state == SensorState.LEAD_OFF:
            masks = [ARTF_NONE, ARTF_NONE, ARTF_HIGH_IMPEDANCE]
            masks[self._lead_off_channel - 1] = ARTF_LEAD_OFF
            return tuple(masks)
        if state == SensorState.ARTIFACT:
            return (ARTF_ARTIFACT,) * 3
        return (ARTF_NONE,) * 3
