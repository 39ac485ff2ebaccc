"""The syringe pump model (emulators/pump_model.py): limits, exact volume, alarms, watchdog."""
import math
from decimal import Decimal
from fractions import Fraction

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emulators.pump_model import (BLOCKING_ALARMS, OCCLUSION_THRESHOLDS_MMHG, SYRINGE_RATE_MAX_ML_H,
                                  Alarm, PumpConfig, PumpRefusal, RefusalCode, SyringePump)


def run(pump, seconds, dt_s=1.0, alive=False):
    """Tick for `seconds`; the host sends a frame before every tick if alive."""
    ticks = []
    for _ in range(round(seconds / dt_s)):
        if alive:
            pump.host_alive(pump.t_s)
        ticks.append(pump.tick(pump.t_s, dt_s))
    return ticks


def refused(code, op, *args):
    with pytest.raises(PumpRefusal) as info:
        op(*args)
    assert info.value.code is code
    return info.value


# ----- configuration -----

@pytest.mark.parametrize("field, value", [
    ("concentration_mg_ml", 0), ("concentration_mg_ml", math.nan),
    ("syringe_ml", 15), ("syringe_ml", True),
    ("initial_volume_ml", 51.0), ("initial_volume_ml", -1.0),
    ("rate_step_ml_h", 0.05),
    ("rate_max_ml_h", 1300.0), ("rate_max_ml_h", 100.005), ("rate_max_ml_h", 0),
    ("rate_min_ml_h", 0.0), ("rate_min_ml_h", 0.105),
    ("startup_lag", "yes"), ("compliance_ml", -0.1),
    ("line_resistance_mmhg_per_ml_h", 0), ("line_compliance_ml_per_mmhg", math.inf),
    ("occlusion_threshold_mmhg", 475), ("occlusion_threshold_mmhg", 950),
    ("near_empty_ml", -1), ("near_empty_time_min", math.nan),
    ("watchdog_timeout_s", 0), ("watchdog_timeout_s", True), ("watchdog_timeout_s", math.inf),
    ("on_host_loss", "continue"),
    ("accuracy_pct", 6.0), ("accuracy_pct", 0.005),
])
def test_config_mistakes_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"PumpConfig.{field} must be"):
        PumpConfig(**{field: value})


def test_config_rate_min_must_be_on_the_coarser_step():
    PumpConfig(rate_step_ml_h=0.1, rate_min_ml_h=0.1)
    with pytest.raises(ValueError, match="rate_min_ml_h"):
        PumpConfig(rate_step_ml_h=0.1, rate_min_ml_h=0.15)


def test_config_defaults_and_syringe_limits():
    cfg = PumpConfig()
    assert (cfg.concentration_mg_ml, cfg.syringe_ml, cfg.initial_ml) == (10.0, 50, 50.0)
    assert cfg.rate_limit_ml_h == 1200.0 and cfg.on_host_loss == "stop"
    # smaller syringes allow less, increasing with the barrel
    limits = [PumpConfig(syringe_ml=s).rate_limit_ml_h for s in sorted(SYRINGE_RATE_MAX_ML_H)]
    assert limits == sorted(limits) and limits[-1] == 1200.0 and len(set(limits)) == len(limits)
    assert PumpConfig(syringe_ml=20, rate_max_ml_h=400.0).rate_limit_ml_h == 400.0


def test_mg_min_conversions_use_the_concentration():
    pump = SyringePump(PumpConfig(concentration_mg_ml=10.0))
    assert pump.mg_min_to_ml_h(10.0) == pytest.approx(60.0)  # 10 mg/min = 600 mg/h = 60 ml/h
    assert pump.ml_h_to_mg_min(60.0) == pytest.approx(10.0)
    assert SyringePump(PumpConfig(concentration_mg_ml=20.0)).mg_min_to_ml_h(10.0) == pytest.approx(30.0)


# ----- setpoints: quantization and refusal, never clamping -----

def test_rate_is_quantized_half_up_on_its_decimal_value():
    pump = SyringePump()
    assert pump.set_rate(3.555) == 3.56        # float 3.555 is 3.55499..., the host meant 3.555
    assert pump.set_rate(3.554) == 3.55
    assert pump.set_rate(12) == 12.0
    assert pump.set_rate(Decimal("0.1")) == 0.1
    assert pump.set_rate(1200.0) == 1200.0
    assert pump.rate_set_ml_h == 1200.0 and pump.rate_actual_ml_h == 0.0   # not running yet
    pump.start()
    assert pump.rate_actual_ml_h == 1200.0


def test_coarser_mechanism_step():
    pump = SyringePump(PumpConfig(rate_step_ml_h=0.1))
    assert pump.set_rate(3.55) == 3.6
    assert pump.set_rate(3.54) == 3.5
    assert pump.set_rate(0.1) == 0.1


@pytest.mark.parametrize("rate, code, words", [
    (-1.0, RefusalCode.OUT_OF_RANGE, "negative"),
    (-0.0001, RefusalCode.OUT_OF_RANGE, "negative"),
    (0.05, RefusalCode.OUT_OF_RANGE, "below the minimum"),
    (0.004, RefusalCode.OUT_OF_RANGE, "below the minimum"),   # would round to 0: still refused
    (1200.004, RefusalCode.OUT_OF_RANGE, "pump's maximum"),   # would round to 1200: still refused
    (5000, RefusalCode.OUT_OF_RANGE, "pump's maximum"),
    (math.nan, RefusalCode.INVALID_VALUE, "finite"),
    (math.inf, RefusalCode.INVALID_VALUE, "finite"),
    ("12.0", RefusalCode.INVALID_VALUE, "finite"),
    (None, RefusalCode.INVALID_VALUE, "finite"),
    (True, RefusalCode.INVALID_VALUE, "finite"),
])
def test_out_of_range_and_invalid_rates_are_refused_and_change_nothing(rate, code, words):
    pump = SyringePump()
    pump.set_rate(7.5)
    error = refused(code, pump.set_rate, rate)
    assert words in error.message
    assert pump.rate_set_ml_h == 7.5


def test_syringe_limit_is_enforced_with_its_own_message():
    pump = SyringePump(PumpConfig(syringe_ml=10))
    assert pump.set_rate(300.0) == 300.0
    error = refused(RefusalCode.OUT_OF_RANGE, pump.set_rate, 300.01)
    assert "10 ml syringe" in error.message and pump.rate_set_ml_h == 300.0


def test_zero_is_a_setpoint_that_delivers_nothing_while_running():
    pump = SyringePump()
    pump.set_rate(100.0)
    pump.start()
    run(pump, 10)
    assert pump.set_rate(0) == 0.0
    before = pump.infused_ml
    ticks = run(pump, 10)
    assert pump.running and pump.infused_ml == before
    assert all(t.delivered_ml == 0.0 for t in ticks)
    assert pump.pressure_mmhg == pytest.approx(pump.config.venous_pressure_mmhg)


# ----- exact volume -----

def test_exact_volume_over_100000_ticks():
    pump = SyringePump()
    pump.set_rate(1.23)
    pump.start()
    per_tick = Fraction(123, 100) / 3600          # ml in one second
    expected_tick = float(per_tick)
    naive = 0.0
    for k in range(100_000):
        tick = pump.tick(float(k), 1.0)
        assert tick.delivered_ml == expected_tick
        naive += tick.delivered_ml
    exact_total = per_tick * 100_000
    assert pump.infused_ml == float(exact_total)
    assert pump.delivered_ml == float(exact_total)
    assert pump.remaining_ml == float(50 - exact_total)
    assert tick.mean_rate_ml_h == 1.23
    assert naive != float(exact_total)   # a float running sum drifts; the pump does not


def test_exact_volume_with_sub_second_ticks():
    pump = SyringePump()
    pump.set_rate(333.33)
    pump.start()
    for k in range(3000):
        pump.tick(k / 10, 0.1)
    assert pump.infused_ml == float(Fraction(33333, 100) * 300 / 3600)


def test_clear_volume_infused_keeps_the_syringe():
    pump = SyringePump()
    pump.set_rate(360.0)
    pump.start()
    run(pump, 10)
    assert pump.infused_ml == pytest.approx(1.0, abs=1e-12)
    pump.clear_volume_infused()
    assert pump.infused_ml == 0.0 and pump.remaining_ml == pytest.approx(49.0, abs=1e-12)
    run(pump, 10)
    assert pump.infused_ml == pytest.approx(1.0, abs=1e-12)
    assert pump.total_infused_ml == pytest.approx(2.0, abs=1e-12)


def test_accuracy_error_changes_what_reaches_the_patient_not_what_is_reported():
    pump = SyringePump(PumpConfig(accuracy_pct=1.0))
    pump.set_rate(100.0)
    pump.start()
    run(pump, 360)
    assert pump.infused_ml == pytest.approx(10.0, abs=1e-12)
    assert pump.delivered_ml == pytest.approx(10.1, abs=1e-12)


# ----- syringe alarms -----

def test_empty_stops_at_the_exact_instant_and_alarms():
    pump = SyringePump()
    pump.set_remaining_ml(0.105)
    pump.set_rate(36.0)            # 0.01 ml/s: empty after 10.5 s
    pump.start()
    ticks = run(pump, 15)
    assert Alarm.EMPTY in ticks[10].alarms_raised and not any(Alarm.EMPTY in t.alarms_raised for t in ticks[:10])
    assert ticks[10].delivered_ml == pytest.approx(0.005, abs=1e-12)
    assert ticks[10].mean_rate_ml_h == pytest.approx(18.0)
    assert all(t.delivered_ml == 0 for t in ticks[11:])
    assert not pump.running and pump.remaining_ml == 0.0
    assert math.fsum(t.delivered_ml for t in ticks) == pytest.approx(0.105, abs=1e-12)
    refused(RefusalCode.ALARM_ACTIVE, pump.start)
    refused(RefusalCode.ALARM_ACTIVE, pump.set_rate, 10.0)
    assert Alarm.EMPTY not in pump.acknowledge_alarms()   # still empty: stays latched
    assert Alarm.EMPTY in pump.alarms
    pump.load_syringe(50.0)
    assert Alarm.EMPTY in pump.acknowledge_alarms()
    pump.start()
    run(pump, 1)
    assert pump.running


def test_start_with_an_empty_syringe_is_refused():
    pump = SyringePump(PumpConfig(initial_volume_ml=0.0))
    refused(RefusalCode.SYRINGE_EMPTY, pump.start)


def test_near_empty_by_volume_is_advisory():
    pump = SyringePump()
    pump.set_remaining_ml(5.1)
    pump.set_rate(36.0)            # 0.1 ml in 10 s; time to empty stays > 5 min
    pump.start()
    ticks = run(pump, 12)
    raised_at = [i for i, t in enumerate(ticks) if Alarm.NEAR_EMPTY in t.alarms_raised]
    assert raised_at == [9]        # the tick ending at 10 s
    assert pump.running and pump.set_rate(40.0) == 40.0   # not blocking
    assert Alarm.NEAR_EMPTY in pump.active_alarms


def test_near_empty_by_time_to_empty_only_while_delivering():
    pump = SyringePump()
    pump.set_remaining_ml(10.0)    # above the 5 ml threshold
    pump.set_rate(600.0)           # 1 min to empty
    ticks = run(pump, 3)
    assert not any(t.alarms_raised for t in ticks)
    pump.start()
    assert Alarm.NEAR_EMPTY in run(pump, 1)[0].alarms_raised


# ----- pressure and occlusion -----

def test_occlusion_builds_pressure_stops_and_gives_a_bolus_when_cleared():
    cfg = PumpConfig()
    pump = SyringePump(cfg)
    pump.set_rate(100.0)
    pump.start()
    run(pump, 10)
    flowing = pump.pressure_mmhg
    assert flowing == pytest.approx(cfg.venous_pressure_mmhg + 0.1 * 100.0)
    pump.set_occlusion(True)
    # trapped volume to reach 500 mmHg: (500 - 8) * 0.001 ml, pushed at 100 ml/h
    trap_ml = (500 - cfg.venous_pressure_mmhg) * cfg.line_compliance_ml_per_mmhg
    to_alarm_s = trap_ml / 100.0 * 3600.0            # 17.7 s
    infused_before = pump.infused_ml
    pressures, ticks = [], []
    while pump.running:
        ticks.append(pump.tick(pump.t_s, 1.0))
        pressures.append(pump.pressure_mmhg)
        assert len(ticks) < 60
    assert len(ticks) == math.ceil(to_alarm_s)
    assert Alarm.OCCLUSION in ticks[-1].alarms_raised
    assert all(t.delivered_ml == 0 for t in ticks)   # nothing reaches the patient
    assert pressures == sorted(pressures) and pressures[-1] == pytest.approx(500.0, abs=1e-6)
    assert pump.infused_ml - infused_before == pytest.approx(trap_ml, abs=1e-9)   # the pump thinks it infused
    # blocked while the pressure stays up
    run(pump, 30)
    assert pump.pressure_mmhg == pytest.approx(500.0, abs=1e-6)
    refused(RefusalCode.ALARM_ACTIVE, pump.set_rate, 50.0)
    refused(RefusalCode.ALARM_ACTIVE, pump.start)
    assert pump.acknowledge_alarms() == frozenset() and Alarm.OCCLUSION in pump.alarms
    # cleared: the trapped volume reaches the patient, the pressure falls, ack works
    pump.set_occlusion(False)
    bolus = math.fsum(t.delivered_ml for t in run(pump, 5))
    assert bolus == pytest.approx(trap_ml, rel=1e-3)
    assert pump.pressure_mmhg < 10.0
    assert pump.acknowledge_alarms() == {Alarm.OCCLUSION}
    assert Alarm.OCCLUSION in run(pump, 1)[0].alarms_cleared
    pump.start()
    assert run(pump, 1)[0].delivered_ml == pytest.approx(100.0 / 3600)


def test_lower_threshold_alarms_sooner_and_thresholds_are_checked():
    def time_to_alarm(threshold):
        pump = SyringePump()
        assert pump.set_occlusion_threshold_mmhg(threshold) == threshold
        pump.set_rate(100.0)
        pump.start()
        pump.set_occlusion(True)
        for i in range(100):
            if Alarm.OCCLUSION in pump.tick(pump.t_s, 1.0).alarms_raised:
                return i + 1
    assert time_to_alarm(200) < time_to_alarm(500) < time_to_alarm(900)
    pump = SyringePump()
    for bad in (75, 275, 950):
        refused(RefusalCode.OUT_OF_RANGE, pump.set_occlusion_threshold_mmhg, bad)
    refused(RefusalCode.INVALID_VALUE, pump.set_occlusion_threshold_mmhg, math.nan)
    assert pump.occlusion_threshold_mmhg == 500
    assert OCCLUSION_THRESHOLDS_MMHG[0] == 100 and OCCLUSION_THRESHOLDS_MMHG[-1] == 900


def test_high_flow_into_a_low_threshold_alarms_without_occlusion():
    pump = SyringePump(PumpConfig(occlusion_threshold_mmhg=100))
    pump.set_rate(1200.0)          # 8 + 0.1 * 1200 = 128 mmHg
    pump.start()
    assert Alarm.OCCLUSION in run(pump, 1)[0].alarms_raised
    assert not pump.running


def test_occlusion_at_low_rate_takes_long():
    pump = SyringePump()
    pump.set_rate(1.0)
    pump.start()
    pump.set_occlusion(True)
    ticks = run(pump, 3600, dt_s=60.0)
    raised = [i for i, t in enumerate(ticks) if Alarm.OCCLUSION in t.alarms_raised]
    assert raised == [29]   # 0.492 ml at 1 ml/h = 29.5 min


# ----- communication watchdog -----

def test_watchdog_is_off_until_armed():
    pump = SyringePump()
    pump.set_rate(10.0)
    pump.start()
    assert not any(t.alarms_raised for t in run(pump, 100))
    assert pump.running


def test_watchdog_stop_alarms_stops_refuses_then_acknowledges_once_host_is_back():
    pump = SyringePump()
    pump.arm_watchdog()            # default 4 s, the Asena face's (as a real GH)
    pump.set_rate(36.0)
    pump.start()
    ticks = run(pump, 10, alive=True)   # last frame at t = 9
    assert not any(t.alarms_raised for t in ticks)
    ticks = run(pump, 10)
    raised_at = [pump.t_s - 10 + i + 1 for i, t in enumerate(ticks) if Alarm.COMMS_LOST in t.alarms_raised]
    assert raised_at == [13.0]     # 4 s of simulation time after the frame at 9
    assert not pump.running
    assert pump.infused_ml == pytest.approx(36.0 * 13 / 3600, abs=1e-12)   # delivered up to 13 s
    refused(RefusalCode.ALARM_ACTIVE, pump.set_rate, 20.0)
    assert pump.acknowledge_alarms() == frozenset()     # host still away
    pump.host_alive(pump.t_s)
    assert pump.acknowledge_alarms() == {Alarm.COMMS_LOST}
    assert pump.set_rate(20.0) == 20.0
    pump.start()
    assert run(pump, 1, alive=True)[0].delivered_ml == pytest.approx(20.0 / 3600)


def test_watchdog_expiry_inside_a_long_tick_stops_at_its_instant():
    pump = SyringePump()
    pump.arm_watchdog(2.5)
    pump.set_rate(360.0)
    pump.start()
    tick = pump.tick(0.0, 10.0)
    assert Alarm.COMMS_LOST in tick.alarms_raised
    assert tick.delivered_ml == pytest.approx(0.25, abs=1e-12)   # 0.1 ml/s for 2.5 s


def test_watchdog_keep_setting_keeps_the_last_rate_but_refuses_changes():
    pump = SyringePump(PumpConfig(on_host_loss="keep"))
    pump.arm_watchdog(1.5)         # e.g. a CANopen consumer heartbeat time
    pump.set_rate(72.0)
    pump.start()
    ticks = run(pump, 5)
    assert Alarm.COMMS_LOST in ticks[1].alarms_raised
    assert pump.running and all(t.delivered_ml == pytest.approx(0.02) for t in ticks)
    refused(RefusalCode.ALARM_ACTIVE, pump.set_rate, 10.0)
    assert pump.rate_set_ml_h == 72.0
    pump.host_alive()
    assert pump.acknowledge_alarms() == {Alarm.COMMS_LOST}
    assert pump.set_rate(10.0) == 10.0
    pump.stop()                    # stop is never refused
    assert not pump.running


def test_disarmed_watchdog_stops_watching():
    pump = SyringePump()
    pump.arm_watchdog(2.0)
    run(pump, 1)
    pump.disarm_watchdog()
    assert not any(t.alarms_raised for t in run(pump, 20))
    refused(RefusalCode.OUT_OF_RANGE, pump.arm_watchdog, 0.0)
    refused(RefusalCode.INVALID_VALUE, pump.arm_watchdog, math.nan)
    assert not pump.watchdog_armed


# ----- start-up delay -----

def test_startup_lag_at_low_rate_follows_the_compliance_volume():
    cfg = PumpConfig(syringe_ml=10, startup_lag=True)
    assert cfg.slack_ml == 0.06
    pump = SyringePump(cfg)
    pump.set_rate(1.0)
    pump.start()
    tau_s = cfg.slack_ml / 1.0 * 3600                 # 216 s = 3.6 min (Neff 2007)
    run(pump, tau_s)
    pumped = pump.infused_ml
    expected = 1.0 * tau_s / 3600 - cfg.slack_ml * (1 - math.exp(-1))
    assert pump.delivered_ml == pytest.approx(expected, rel=1e-6)
    assert pump.delivered_ml < 0.5 * pumped
    run(pump, 30 * 60, dt_s=10.0)
    assert pump.infused_ml - pump.delivered_ml == pytest.approx(cfg.slack_ml, rel=1e-3)
    # taken up once: a stop and a restart deliver at once
    pump.stop()
    run(pump, 60)
    pump.start()
    assert run(pump, 1)[0].delivered_ml == pytest.approx(1.0 / 3600, rel=1e-3)
    # a new syringe is slack again
    pump.load_syringe(10.0)
    pump.start()
    assert run(pump, 1)[0].delivered_ml < 0.01 / 3600


def test_startup_lag_is_negligible_at_induction_rates():
    pump = SyringePump(PumpConfig(startup_lag=True))
    pump.set_rate(1200.0)
    pump.start()
    ticks = run(pump, 10)
    lag_s = (pump.infused_ml - pump.delivered_ml) / 1200.0 * 3600
    assert lag_s == pytest.approx(0.2 / 1200.0 * 3600, rel=1e-3)   # 0.6 s behind, against minutes above
    assert ticks[0].delivered_ml > 0.5 * 1200.0 / 3600
    assert ticks[-1].mean_rate_ml_h == pytest.approx(1200.0, rel=1e-4)


def test_no_lag_by_default():
    pump = SyringePump(PumpConfig(syringe_ml=10))
    pump.set_rate(1.0)
    pump.start()
    assert run(pump, 1)[0].delivered_ml == float(Fraction(1, 3600))


# ----- power -----

def test_power_loss_and_fresh_boot():
    pump = SyringePump()
    pump.set_rate(360.0)
    pump.arm_watchdog()
    pump.start()
    run(pump, 3, alive=True)
    pump.set_remaining_ml(4.0)
    assert Alarm.NEAR_EMPTY in run(pump, 1, alive=True)[0].alarms_raised
    pump.power_loss()
    assert not pump.powered and not pump.running
    refused(RefusalCode.POWERED_OFF, pump.start)
    refused(RefusalCode.POWERED_OFF, pump.host_alive)
    ticks = run(pump, 60)
    assert all(t.delivered_ml == 0 and not t.alarms_raised for t in ticks)   # no comms alarm while off
    pump.power_on()
    assert pump.powered and not pump.running and pump.rate_set_ml_h == 0.0
    assert not pump.watchdog_armed and pump.alarms == frozenset()
    assert pump.infused_ml == pytest.approx(0.4, abs=1e-12)    # VI kept
    tick = run(pump, 1)[0]
    assert Alarm.NEAR_EMPTY in tick.alarms_cleared and Alarm.NEAR_EMPTY in tick.alarms_raised
    assert pump.remaining_ml == pytest.approx(3.9)   # 0.1 ml in the tick before the loss


def test_fault_stops_and_blocks_until_gone():
    pump = SyringePump()
    pump.set_rate(10.0)
    pump.start()
    pump.set_fault(True)
    assert Alarm.FAULT in run(pump, 1)[0].alarms_raised and not pump.running
    assert pump.acknowledge_alarms() == frozenset()
    pump.set_fault(False)
    assert pump.acknowledge_alarms() == {Alarm.FAULT}
    pump.start()


def test_tick_time_must_follow():
    pump = SyringePump(t0_s=100.0)
    pump.tick(100.0, 1.0)
    with pytest.raises(ValueError, match="does not start"):
        pump.tick(100.0, 1.0)
    with pytest.raises(ValueError, match="dt_s"):
        pump.tick(101.0, 0.0)
    assert pump.tick(101.0, 1.0).t_s == 102.0


# ----- invariants under random operations -----

OPS = st.one_of(
    st.tuples(st.just("set_rate"), st.one_of(
        st.floats(-10, 1300), st.sampled_from([0, 0.1, 0.09, 1200, 1200.01, math.nan, -0.0]))),
    st.tuples(st.just("tick"), st.sampled_from([0.1, 0.5, 1.0, 7.0, 60.0])),
    st.tuples(st.sampled_from(["start", "stop", "ack", "clear_vi", "host_alive", "arm", "disarm",
                               "power_loss", "power_on"]), st.none()),
    st.tuples(st.just("occlusion"), st.booleans()),
    st.tuples(st.just("fault"), st.booleans()),
    st.tuples(st.just("remaining"), st.floats(0, 50)),
    st.tuples(st.just("load"), st.floats(0, 50)),
)

CONFIGS = st.builds(PumpConfig, syringe_ml=st.sampled_from(sorted(SYRINGE_RATE_MAX_ML_H)),
                    startup_lag=st.booleans(), on_host_loss=st.sampled_from(["stop", "keep"]),
                    accuracy_pct=st.sampled_from([0.0, -1.0, 1.0]),
                    watchdog_timeout_s=st.sampled_from([1.0, 5.0]),
                    initial_volume_ml=st.sampled_from([None, 0.2, 3.0]))


def snapshot(pump):
    return (pump.status(), pump.total_infused_ml, pump.loaded_ml, pump.delivered_ml)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(CONFIGS, st.lists(OPS, max_size=40))
def test_random_operations_keep_the_invariants(cfg, ops):
    pump = SyringePump(cfg)
    gain = 1 + cfg.accuracy_pct / 100
    travel_ml = 0.0
    delivered_sum = []
    for name, arg in ops:
        before = snapshot(pump)
        total_before = pump.total_infused_ml
        try:
            if name == "set_rate":
                pump.set_rate(arg)
            elif name == "tick":
                tick = pump.tick(pump.t_s, arg)
                assert tick.delivered_ml >= 0
                assert tick.alarms_raised <= pump.alarms
                delivered_sum.append(tick.delivered_ml)
                travel_ml += pump.total_infused_ml - total_before
                if pump.powered:
                    assert pump.active_alarms <= pump.alarms
                    if pump.running:
                        assert pump.remaining_ml > 0
                        assert not pump.active_alarms & {Alarm.OCCLUSION, Alarm.EMPTY, Alarm.FAULT}
                        if cfg.on_host_loss == "stop":
                            assert Alarm.COMMS_LOST not in pump.active_alarms
            elif name == "start":
                pump.start()
                assert not pump.alarms & BLOCKING_ALARMS
            elif name == "stop":
                pump.stop()
            elif name == "ack":
                pump.acknowledge_alarms()
            elif name == "clear_vi":
                pump.clear_volume_infused()
            elif name == "host_alive":
                pump.host_alive()
            elif name == "arm":
                pump.arm_watchdog()
            elif name == "disarm":
                pump.disarm_watchdog()
            elif name == "power_loss":
                pump.power_loss()
            elif name == "power_on":
                pump.power_on()
            elif name == "occlusion":
                pump.set_occlusion(arg)
            elif name == "fault":
                pump.set_fault(arg)
            elif name == "remaining":
                pump.set_remaining_ml(min(arg, cfg.syringe_ml))
            elif name == "load":
                pump.load_syringe(min(arg, cfg.syringe_ml))
        except PumpRefusal:
            assert snapshot(pump) == before      # a refusal changes nothing
        # invariants
        assert abs(pump.total_infused_ml + pump.remaining_ml - pump.loaded_ml) < 1e-9
        assert 0 <= pump.remaining_ml <= cfg.syringe_ml + 1e-12
        assert pump.infused_ml >= -1e-12
        rate = pump.rate_set_ml_h
        assert rate == 0 or cfg.rate_min_ml_h <= rate <= cfg.rate_limit_ml_h
        assert pump.pressure_mmhg >= cfg.venous_pressure_mmhg
        if pump.running:
            assert pump.powered
    assert math.fsum(delivered_sum) == pytest.approx(pump.delivered_ml, abs=1e-9)
    assert pump.delivered_ml <= gain * travel_ml + 1e-9
