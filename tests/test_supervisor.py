"""The safety supervisor's rules, one by one, with hand-made sample sequences."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings, strategies as st

from controller.bis_sample import BisSample
from controller.supervisor import (KINDS, Decision, PumpObservation, Supervisor,
                                   SupervisorSettings, supervisor_settings_fields)


_VARYING = object()


def good(t_s, bis=_VARYING, **kw):
    """A valid sample; BIS moves a little with t_s, as a live EEG's does (a value unchanged
    for frozen_after_s is a frozen monitor)."""
    fields = dict(sqi_pct=95.0)
    fields.update(kw)
    if bis is _VARYING:
        bis = 60.0 + 0.1 * (t_s % 5) if isinstance(t_s, (int, float)) and math.isfinite(t_s) else 60.0
    return BisSample(t_s=t_s, bis=bis, **fields)


def heard(t_s, alarms=(), emcy_alarms=(), emcy_codes=(), last_heard=None):
    return PumpObservation(t_s, t_s if last_heard is None else last_heard,
                           frozenset(alarms), frozenset(emcy_alarms), tuple(emcy_codes))


def feed_tick(sup, t_s, rate, pump=None, sample=None):
    """One tick with a valid sample: check, the 'algorithm' says `rate`, decide; the pump
    takes the rate (as the loop tells the supervisor)."""
    check = sup.check_sample(sample or good(t_s), t_s)
    assert check.fed
    return delivered(sup, sup.decide(t_s, rate, pump if pump is not None else heard(t_s)))


def delivered(sup, decision):
    sup.delivered(decision.t_s, decision.rate_mg_min)
    return decision


def idle_tick(sup, t_s, pump=None):
    return delivered(sup, sup.decide(t_s, None, pump if pump is not None else heard(t_s)))


# -- rule 1: what reaches the algorithm --------------------------------------------------

@pytest.mark.parametrize("sample, reason", [
    (good(0, bis=None), "bis_invalid"),
    (good(0, bis=float("nan")), "bis_invalid"),
    (good(0, bis=101.0), "bis_invalid"),
    (good(0, bis=-0.1), "bis_invalid"),
    (good(0, sensor_ok=False), "sensor_off"),
    (good(0, lead_off=True), "lead_off"),
    (good(0, artifact=True), "artifact"),
    (good(0, sqi_pct=49.9), "sqi_low"),
    (good(0, sqi_pct=None), "sqi_low"),
    (good(float("nan")), "time_invalid"),
])
def test_a_bad_sample_is_not_fed_and_says_why(sample, reason):
    check = Supervisor().check_sample(sample)
    assert not check.fed
    assert reason in check.reasons


def test_a_good_sample_is_fed_including_the_limits():
    sup = Supervisor()
    assert sup.check_sample(good(0, bis=0.0, sqi_pct=50.0)).fed
    assert sup.check_sample(good(1, bis=100.0, sqi_pct=100.0)).fed


def test_every_reason_is_listed():
    check = Supervisor().check_sample(good(0, bis=None, sqi_pct=10.0, sensor_ok=False, lead_off=True))
    assert set(check.reasons) == {"bis_invalid", "sqi_low", "sensor_off", "lead_off"}


def test_sqi_threshold_and_artifact_are_settings():
    sup = Supervisor(SupervisorSettings(min_sqi_pct=30.0, reject_artifact=False))
    assert sup.check_sample(good(0, sqi_pct=35.0, artifact=True)).fed
    assert not sup.check_sample(good(1, sqi_pct=29.0)).fed


# -- rule 2: no valid BIS: keep, hold, fallback ---------------------------------------------

def test_nothing_before_the_first_valid_sample():
    # a new anaesthetic: no drug without a monitor, however long (the loss counts from the start)
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_max_mg_min=8,
                                        manual_after_s=20))
    kinds = {}
    for t in range(30):
        sup.check_sample(good(t, sensor_ok=False), t)
        d = idle_tick(sup, t)
        assert d.rate_mg_min == 0.0
        kinds[t] = d.kind
    assert [kinds[t] for t in (0, 4, 5, 9, 10, 19, 20, 29)] == [
        "wait_bis", "wait_bis", "hold", "hold", "fallback", "fallback", "manual", "manual"]
    assert "sensor_off" in d.reason


def run_gap(sup, bad_sample=None, until=40):
    """Valid samples at rate 20 up to t=10, then invalid ones (or none) until `until`."""
    out = {}
    for t in range(0, 11):
        out[t] = feed_tick(sup, t, 20.0)
    for t in range(11, until):
        if bad_sample is not None:
            assert not sup.check_sample(bad_sample(t), t).fed
        out[t] = idle_tick(sup, t)
    return out


@pytest.mark.parametrize("bad_sample", [None, lambda t: good(t, sensor_ok=False),
                                        lambda t: good(t, sqi_pct=20.0)],
                         ids=["frames_stopped", "sensor_off", "sqi_low"])
def test_hold_then_fallback_to_the_configured_rate(bad_sample):
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=12, fallback="rate",
                                        fallback_max_mg_min=8.0))
    out = run_gap(sup, bad_sample)
    # last valid at t=10: keep up to t=14, hold from 15 (gap 5), fallback from 22 (gap 12)
    for t in range(11, 15):
        assert (out[t].kind, out[t].rate_mg_min) == ("keep", 20.0), t
    for t in range(15, 22):
        assert (out[t].kind, out[t].rate_mg_min) == ("hold", 20.0), t
    for t in range(22, 40):
        assert (out[t].kind, out[t].rate_mg_min) == ("fallback", 8.0), t
    assert out[15].changes == ("hold_started",)
    assert out[22].changes == ("fallback_started",)
    assert all(not out[t].changes for t in list(range(16, 22)) + list(range(23, 40)))
    if bad_sample is not None:
        assert "last sample" in out[15].reason


def test_fallback_stop_commands_zero_and_a_valid_sample_recovers():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=12, fallback="stop", resume_after_s=0))
    out = run_gap(sup, until=30)
    assert out[29].kind == "fallback" and out[29].rate_mg_min == 0.0
    d = feed_tick(sup, 30, 17.0)
    assert (d.kind, d.rate_mg_min) == ("feed", 17.0)
    assert "bis_recovered" in d.changes


def test_the_gap_counts_from_the_arrival_time_given():
    # with the CAN pump the loop passes SYNC time as arrival time; the sample's
    # own clock (another origin) must not matter
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=12))
    assert sup.check_sample(good(1000.0), 3).fed
    sup.decide(3, 20.0, heard(3))
    assert sup.decide(7, None, heard(7)).kind == "keep"
    assert sup.decide(8, None, heard(8)).kind == "hold"


def test_a_clock_that_goes_back_is_rebased():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=12))
    feed_tick(sup, 100, 20.0)
    d = sup.decide(102, None, heard(102))
    assert d.kind == "keep"
    d = sup.decide(2, None, heard(2))       # the source restarted: 100 s went missing
    assert any(c.startswith("clock_went_back") for c in d.changes)
    assert d.kind == "keep"                  # the gap is still 2 s, not -98 or +98
    assert sup.decide(5, None, heard(5)).kind == "hold"


# -- rule 3: pump alarms and EMCY -----------------------------------------------------------

def test_an_alarm_caps_the_rate_at_the_last_accepted_rate():
    sup = Supervisor()
    for t in range(5):
        feed_tick(sup, t, 10.0 + t)           # 10 .. 14
    d = feed_tick(sup, 5, 30.0, heard(5, alarms={"setpoint_refused"}))
    assert (d.kind, d.rate_mg_min) == ("alarm_cap", 14.0)
    assert "alarm_raised:setpoint_refused" in d.changes
    d = feed_tick(sup, 6, 8.0, heard(6, alarms={"setpoint_refused"}))
    assert d.rate_mg_min == 8.0               # decreases pass
    d = feed_tick(sup, 7, 16.0, heard(7, alarms={"setpoint_refused"}))
    assert d.rate_mg_min == 14.0              # the cap stays the rate accepted before the alarm
    d = feed_tick(sup, 8, 30.0, heard(8))
    assert (d.kind, d.rate_mg_min) == ("feed", 30.0)
    assert "alarm_cleared:setpoint_refused" in d.changes


@pytest.mark.parametrize("alarm", ["occlusion", "empty", "air_in_line", "fault"])
def test_a_stopping_alarm_caps_at_zero(alarm):
    sup = Supervisor()
    feed_tick(sup, 0, 20.0)
    d = feed_tick(sup, 1, 25.0, heard(1, alarms={alarm}))
    assert (d.kind, d.rate_mg_min) == ("alarm_cap", 0.0)
    assert "stopping alarm" in d.reason
    assert d.alarms == (alarm,)


def test_an_emcy_alone_stops_increases_and_is_reported():
    sup = Supervisor()
    feed_tick(sup, 0, 20.0)
    d = feed_tick(sup, 1, 40.0, heard(1, emcy_alarms={"emcy_0x8210"}, emcy_codes=(0x8210,)))
    assert d.kind == "alarm_cap" and d.rate_mg_min == 20.0
    assert "emcy:0x8210" in d.changes


def test_alarm_cap_applies_to_the_fallback_rate_too():
    sup = Supervisor(SupervisorSettings(hold_s=2, fallback_after_s=4, fallback_max_mg_min=10.0))
    feed_tick(sup, 0, 5.0)
    for t in range(1, 10):
        d = idle_tick(sup, t, heard(t, alarms={"setpoint_refused"} if t >= 2 else ()))
    assert d.conditions == ("fallback", "alarm_cap") and d.kind == "alarm_cap"
    assert d.rate_mg_min == 5.0


def test_the_controller_acknowledges_its_own_comms_alarm_not_an_occlusion():
    sup = Supervisor(SupervisorSettings(acknowledge_every_s=5))
    feed_tick(sup, 0, 20.0)
    acks = [feed_tick(sup, t, 20.0, heard(t, alarms={"comms_lost"})).acknowledge for t in range(1, 12)]
    assert acks == [True, False, False, False, False, True, False, False, False, False, True]
    assert not any(feed_tick(sup, t, 20.0, heard(t, alarms={"occlusion"})).acknowledge
                   for t in range(12, 20))


# -- rule 4: a silent pump ---------------------------------------------------------------------

def test_a_silent_pump_is_detected_within_the_stated_time_and_reinitialised():
    sup = Supervisor(SupervisorSettings(pump_silent_after_s=3, reinitialise_every_s=5))
    for t in range(11):
        feed_tick(sup, t, 10.0 + t)            # last heard at t=10, rate 20
    out = {t: feed_tick(sup, t, 45.0, heard(t, last_heard=10)) for t in range(11, 25)}
    assert [out[t].kind for t in (11, 12)] == ["feed", "feed"]
    assert out[13].kind == "pump_silent"       # 3 s after the pump was last heard
    assert "pump_silent" in out[13].changes
    # no increase while silent: the cap is the rate decided when the pump was last heard
    assert all(out[t].rate_mg_min == 20.0 for t in range(13, 25))
    assert [t for t in out if out[t].reinitialise] == [13, 18, 23]
    d = feed_tick(sup, 25, 45.0, heard(25))
    assert (d.kind, d.rate_mg_min) == ("feed", 45.0) and "pump_heard_again" in d.changes


def test_a_pump_never_heard_is_silent_from_the_start():
    sup = Supervisor(SupervisorSettings(pump_silent_after_s=3))
    kinds = [feed_tick(sup, t, 10.0, PumpObservation(t, None)).kind for t in range(5)]
    assert kinds == ["feed", "feed", "feed", "pump_silent", "pump_silent"]


def test_silence_is_measured_up_to_the_last_exchange():
    # Asena: the observation comes from the last cycle (5 s ago with ASCII
    # lines); a pump that answered it is not silent.
    sup = Supervisor(SupervisorSettings(pump_silent_after_s=3))
    feed_tick(sup, 0, 10.0, PumpObservation(0, 0))
    d = feed_tick(sup, 5, 10.0, PumpObservation(0, 0))
    assert d.kind == "feed"
    d = feed_tick(sup, 10, 10.0, PumpObservation(5, 0))   # the cycle at 5 went unanswered
    assert d.kind == "pump_silent"


# -- rule 5: bound the output ------------------------------------------------------------------

@pytest.mark.parametrize("proposed, expected", [(75.0, 50.0), (-3.0, 0.0), (1e300, 50.0)])
def test_out_of_range_output_is_bounded(proposed, expected):
    sup = Supervisor()
    d = feed_tick(sup, 0, proposed)
    assert (d.kind, d.rate_mg_min, d.algorithm_rate_mg_min) == ("bounded", expected, proposed)


@pytest.mark.parametrize("proposed", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_output_keeps_the_rate(proposed):
    sup = Supervisor()
    feed_tick(sup, 0, 12.0)
    d = feed_tick(sup, 1, proposed)
    assert (d.kind, d.rate_mg_min) == ("bounded", 12.0)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(
    st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),   # algorithm output
    st.booleans(),                                                          # sample valid
    st.sampled_from([(), ("near_empty",), ("occlusion",)]),                 # alarms
    st.booleans()), min_size=1, max_size=60))                               # pump heard
def test_the_rate_leaving_is_always_finite_and_in_range(ticks):
    sup = Supervisor(SupervisorSettings(rate_max_mg_min=50.0, hold_s=3, fallback_after_s=6))
    last_heard = None
    for t, (proposed, valid, alarms, is_heard) in enumerate(ticks):
        sample = good(t) if valid else good(t, sensor_ok=False)
        fed = sup.check_sample(sample, t).fed
        if is_heard:
            last_heard = t
        d = sup.decide(t, proposed if fed else None, PumpObservation(t, last_heard, frozenset(alarms)))
        assert isinstance(d, Decision) and d.kind in KINDS
        assert math.isfinite(d.rate_mg_min) and 0.0 <= d.rate_mg_min <= 50.0
        if "occlusion" in alarms:
            assert d.rate_mg_min == 0.0


# -- settings ------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("hold_s", 0), ("fallback_after_s", -1), ("fallback", "pause"), ("min_sqi_pct", 120),
    ("fallback_max_mg_min", 60.0), ("rate_max_mg_min", float("nan")), ("pump_silent_after_s", 0),
    ("reject_artifact", "yes"), ("zero_rate_alarms", "occlusion"),
])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SupervisorSettings(**{field: value})


def test_fallback_must_not_come_before_hold():
    with pytest.raises(ValueError, match="fallback_after_s"):
        SupervisorSettings(hold_s=30, fallback_after_s=20)


def test_settings_fields_lists_the_names():
    assert {"hold_s", "fallback_after_s", "min_sqi_pct", "pump_silent_after_s"} <= set(
        supervisor_settings_fields())
