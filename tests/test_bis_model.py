"""The virtual BIS monitor's measurement model (emulators/bis_model.py)."""
from __future__ import annotations

import dataclasses
import random
import statistics

import pytest

from emulators import bis_model as bm
from emulators.bis_model import BisMonitorModel, SensorState
from emulators.patient import NOMINAL_PATIENT, table_patient
from emulators.simulated_patient import PatientSample, SimulatedPatient


def sample(t_s: float, bis_true: float, bis_measured: float | None = None,
           disturbance_bis: float = 0.0) -> PatientSample:
    measured = bis_true if bis_measured is None else bis_measured
    return PatientSample(t_s, 0.0, 0.0, bis_true, measured, disturbance_bis, 6.0)


def run(model: BisMonitorModel, bis_values, start_s: int = 0, **kw) -> list[bm.BisReading]:
    return [model.update(sample(start_s + i, b, **kw)) for i, b in enumerate(bis_values)]


def step_response(model: BisMonitorModel, before: float, after: float, step_at: int, total: int):
    return run(model, [before if t < step_at else after for t in range(total)])


# -- processing ------------------------------------------------------------------------------
def test_ideal_passes_the_measured_bis_through_unchanged():
    rng = random.Random(3)
    model = BisMonitorModel("ideal")
    values = [80.0] * 20 + [40.0] * 20 + [rng.uniform(20, 90) for _ in range(40)]
    measured = [v + rng.gauss(0, 2) for v in values]
    readings = [model.update(sample(t, v, m)) for t, (v, m) in enumerate(zip(values, measured))]
    assert [r.bis for r in readings] == measured          # no delay, no smoothing
    assert all(r.t_s == t for t, r in enumerate(readings))


@pytest.mark.parametrize("smoothing_s,delay_s", [(15, 5), (30, 5), (15, 8), (30, 10)])
def test_realistic_delays_and_smooths_a_step(smoothing_s, delay_s):
    step_at, before, after = 100, 80.0, 40.0
    model = BisMonitorModel("realistic", smoothing_s=smoothing_s, computation_delay_s=delay_s)
    bis = [r.bis for r in step_response(model, before, after, step_at, step_at + 80)]
    assert all(b == pytest.approx(before) for b in bis[:step_at + delay_s])   # pure delay first
    assert bis[step_at + delay_s] < before                                     # then it moves
    # a moving average over the window: a ramp, monotone, complete after the window
    moving = bis[step_at + delay_s: step_at + delay_s + smoothing_s]
    assert all(b2 < b1 for b1, b2 in zip(moving, moving[1:]))
    done = step_at + delay_s + smoothing_s - 1
    assert bis[done] == pytest.approx(after)
    assert bis[done - 1] > after
    t50 = next(t for t, b in enumerate(bis) if b <= (before + after) / 2) - step_at
    assert abs(t50 - (delay_s + smoothing_s / 2)) <= 1


def test_default_realistic_lag_is_within_the_documented_figures():
    model = BisMonitorModel("realistic")
    assert (model.smoothing_s, model.computation_delay_s) == (15, 5)
    bis = [r.bis for r in step_response(model, 90.0, 50.0, 50, 120)]
    t50 = next(t for t, b in enumerate(bis) if b <= 70.0) - 50
    assert 10 <= t50 <= 15                                   # about 12.5 s to half-way
    slow = BisMonitorModel("realistic", smoothing_s=30)
    bis30 = [r.bis for r in step_response(slow, 90.0, 50.0, 50, 120)]
    assert next(t for t, b in enumerate(bis30) if b <= 70.0) - 50 > t50   # 30 s smoothing is slower


def test_realistic_smoothing_reduces_noise_ideal_keeps_it():
    rng = random.Random(11)
    measured = [50.0 + rng.gauss(0, 3) for _ in range(600)]
    out = {}
    for processing in ("ideal", "realistic"):
        model = BisMonitorModel(processing)
        readings = [model.update(sample(t, 50.0, m)) for t, m in enumerate(measured)]
        out[processing] = statistics.pstdev(r.bis for r in readings[60:])
    spread_in = statistics.pstdev(measured[60:])
    assert out["ideal"] == pytest.approx(spread_in, rel=0.05)
    assert out["realistic"] < spread_in / 2.5                 # ~1/sqrt(15) of white noise


def test_feeds_from_a_simulated_patient():
    patient = SimulatedPatient(table_patient(NOMINAL_PATIENT), noise_seed=4)
    model = BisMonitorModel("ideal")
    for _ in range(300):
        s = patient.step(50.0)
        reading = model.update(s)
        assert reading.bis == s.bis_measured
    assert reading.bis < 80                                  # the drug took effect


# -- the other variables ---------------------------------------------------------------------------
def test_suppression_ratio_rises_only_at_deep_hypnosis():
    levels = [100 - 0.5 * i for i in range(201)]            # 100 down to 0
    model = BisMonitorModel("ideal")
    sr = {b: model.update(sample(i, b)).sr_pct for i, b in enumerate(levels)}
    assert all(sr[b] == 0.0 for b in levels if b >= 40)
    assert all(sr[b] > 0.0 for b in levels if b < 40)
    deep_to_light = [sr[b] for b in sorted(levels)]
    assert all(a >= b for a, b in zip(deep_to_light, deep_to_light[1:]))   # more with depth
    assert sr[30.0] == pytest.approx(40.0)                  # documented knee
    assert sr[10.0] == pytest.approx(2 * (50 - 10))         # BIS ~ 50 - SR/2 (Rampil)
    assert sr[0.0] == pytest.approx(100.0)


def test_realistic_suppression_ratio_follows_a_63_s_window():
    model = BisMonitorModel("realistic")
    anaesthetised = run(model, [45.0] * 300)
    assert all(r.sr_pct == 0.0 for r in anaesthetised)     # BIS 45: never suppressed
    target = bm.suppression_ratio_pct(20.0)
    deep = run(model, [20.0] * 120, start_s=300)
    delay = model.computation_delay_s
    assert deep[delay - 1].sr_pct == 0.0
    halfway = deep[delay + 31].sr_pct
    assert 0.3 * target < halfway < 0.7 * target            # still filling the window
    assert deep[delay + bm.SR_WINDOW_S].sr_pct == pytest.approx(target)


def test_emg_sqi_sef_power_impedance_in_plausible_ranges():
    for seed in range(4):
        model = BisMonitorModel("realistic", seed=seed)
        awake = run(model, [95.0] * 300)
        asleep = run(model, [45.0] * 300, start_s=300)
        stimulated = run(model, [45.0] * 300, start_s=600, disturbance_bis=20.0)
        every = awake + asleep + stimulated
        assert all(25.0 <= r.emg_db <= 55.0 for r in every)
        assert statistics.mean(r.emg_db for r in awake[30:]) > 40.0
        assert statistics.mean(r.emg_db for r in asleep[30:]) < 34.0
        assert (statistics.mean(r.emg_db for r in stimulated[30:])
                > statistics.mean(r.emg_db for r in asleep[30:]) + 3.0)
        assert all(90.0 <= r.sqi_pct <= 100.0 for r in every)
        assert all(0.0 <= r.sef_hz <= 30.0 for r in every)
        assert statistics.mean(r.sef_hz for r in awake) > statistics.mean(r.sef_hz for r in asleep) + 5
        assert all(40.0 <= r.total_power_db <= 80.0 for r in every)
        for r in every:
            assert all(1.0 <= z <= 6.0 for z in r.impedance_kohm)   # a couple of kOhm
            assert r.impedance_flags == (0, 0)
            assert r.sensor_state == SensorState.OK and r.artifact_masks == (0, 0, 0)
            assert r.bisbits == 0


# -- states ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("processing", ["ideal", "realistic"])
def test_sensor_off_reads_like_a_monitor_without_sensor(processing):
    model = BisMonitorModel(processing)
    run(model, [60.0] * 30)
    model.set_sensor_off(True)
    off = run(model, [60.0] * 10, start_s=30)
    for r in off:
        assert r.sensor_state == SensorState.SENSOR_OFF
        assert r.bis is None and r.sqi_pct == 0.0
        assert (r.emg_db, r.sr_pct, r.sef_hz, r.total_power_db) == (None, None, None, None)
        assert r.bisbits == 0x8000
        assert r.artifact_masks == (0x06001000,) * 3
        assert r.impedance_kohm == (None, None)
    model.set_sensor_off(False)
    back = run(model, [60.0] * 30, start_s=40)
    first_bis = next(i for i, r in enumerate(back) if r.bis is not None)
    expected = 0 if processing == "ideal" else model.computation_delay_s
    assert first_bis == expected                      # realistic: the engine restarts
    assert all(r.sqi_pct == 0.0 for r in back[:first_bis])
    assert back[-1].bis == pytest.approx(60.0) and back[-1].sensor_state == SensorState.OK


@pytest.mark.parametrize("channel", [1, 2])
def test_lead_off(channel):
    model = BisMonitorModel("realistic", seed=2)
    run(model, [55.0] * 30)
    model.set_lead_off(True, channel=channel)
    r = model.update(sample(30, 55.0))
    other = 2 - channel                                  # index of the other channel
    assert r.sensor_state == SensorState.LEAD_OFF
    assert r.bis is None and r.sqi_pct == 0.0 and r.sr_pct is None and r.emg_db is None
    assert r.impedance_kohm[channel - 1] >= 100.0
    assert r.impedance_flags[channel - 1] & bm.IMP_LEAD_OFF
    assert r.impedance_kohm[other] < 10.0 and not r.impedance_flags[other] & bm.IMP_LEAD_OFF
    assert r.artifact_masks[channel - 1] == bm.ARTF_LEAD_OFF and r.artifact_masks[2] != 0
    assert r.bisbits == 0                                 # a sensor is there (captures)
    model.set_sensor_off(True)                            # precedence: no sensor wins
    assert model.update(sample(31, 55.0)).sensor_state == SensorState.SENSOR_OFF
    model.set_sensor_off(False)
    model.set_lead_off(False)
    later = run(model, [55.0] * 30, start_s=32)
    assert later[-1].bis == pytest.approx(55.0) and later[-1].sensor_state == SensorState.OK


@pytest.mark.parametrize("processing", ["ideal", "realistic"])
def test_artifact_lowers_sqi_sets_flags_and_blanks_bis_below_threshold(processing):
    model = BisMonitorModel(processing, seed=5)
    run(model, [50.0] * 40)
    model.set_artifact(35.0)                      # poor signal, BIS still shown
    poor = run(model, [50.0] * 10, start_s=40)
    for r in poor:
        assert r.sensor_state == SensorState.ARTIFACT
        assert 28.0 <= r.sqi_pct <= 42.0
        assert r.bis is not None and not r.bis_reliable
        assert r.artifact_masks == (bm.ARTF_ARTIFACT,) * 3 and r.artifact_mask != 0
        assert all(f & bm.IMP_NOISE for f in r.impedance_flags)
    model.set_artifact(True)                      # bad enough to blank BIS
    bad = run(model, [50.0] * 40, start_s=50)
    assert all(r.bis is None and r.sqi_pct < model.sqi_blank_pct for r in bad)
    assert all(r.emg_db is not None and r.sef_hz is not None for r in bad)   # still reported
    model.set_artifact(False)
    good = run(model, [50.0] * 30, start_s=90)
    assert all(r.sensor_state == SensorState.OK and r.artifact_masks == (0, 0, 0) for r in good)
    assert all(r.sqi_pct >= 90.0 for r in good)
    first_bis = next(i for i, r in enumerate(good) if r.bis is not None)
    # realistic: the blanked seconds are out of the window; BIS returns through the delay
    assert first_bis == (0 if processing == "ideal" else model.computation_delay_s)
    assert good[-1].bis == pytest.approx(50.0) and good[-1].bis_reliable


def test_blank_threshold_is_a_setting():
    model = BisMonitorModel("ideal", sqi_blank_pct=40.0)
    model.set_artifact(35.0)
    assert model.update(sample(0, 50.0)).bis is None
    model = BisMonitorModel("ideal")
    model.set_artifact(bm.SQI_BLANK_PCT)                  # at the threshold: shown
    assert model.update(sample(0, 50.0)).bis == 50.0


# -- determinism and configuration --------------------------------------------------------------------
def _scripted(seed: int) -> list[bm.BisReading]:
    model = BisMonitorModel("realistic", seed=seed)
    rng = random.Random(99)
    out = []
    for t in range(400):
        if t == 100:
            model.set_artifact(30.0)
        if t == 150:
            model.set_artifact(False)
            model.set_lead_off(True)
        if t == 170:
            model.set_lead_off(False)
        b = 90.0 - 0.1 * t
        out.append(model.update(sample(t, b, b + rng.gauss(0, 2), disturbance_bis=0.0)))
    return out


def test_same_seed_same_readings_other_seed_differs():
    a, b, c = _scripted(7), _scripted(7), _scripted(8)
    assert a == b
    assert [r.emg_db for r in a] != [r.emg_db for r in c]
    assert [r.impedance_kohm for r in a] != [r.impedance_kohm for r in c]


def test_reading_is_frozen():
    reading = BisMonitorModel().update(sample(0, 50.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        reading.bis = 10.0


@pytest.mark.parametrize("kwargs,field", [
    ({"processing": "smooth"}, "processing"),
    ({"smoothing_s": 20}, "smoothing_s"),
    ({"computation_delay_s": -1}, "computation_delay_s"),
    ({"computation_delay_s": 2.5}, "computation_delay_s"),
    ({"sqi_blank_pct": 120.0}, "sqi_blank_pct"),
    ({"seed": "x"}, "seed"),
])
def test_configuration_mistakes_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        BisMonitorModel(**kwargs)


def test_state_setter_mistakes_name_the_field():
    model = BisMonitorModel()
    with pytest.raises(ValueError, match="artifact"):
        model.set_artifact(150.0)
    with pytest.raises(ValueError, match="artifact"):
        model.set_artifact("yes")
    with pytest.raises(ValueError, match="channel"):
        model.set_lead_off(True, channel=3)
