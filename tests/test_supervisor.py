"""The safety supervisor's rules, one by one, with hand-made sample sequences."""
from __future__ import annotations

import json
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
    decisions = []
    for t in range(12, 20):              # the pump stopped itself: its samples are not fed
        assert sup.check_sample(good(t), t).reasons == (() if t == 12 else ("pump_stopped",))
        decisions.append(sup.decide(t, None, heard(t, alarms={"occlusion"})))
    assert not any(d.acknowledge for d in decisions) and all(d.rate_mg_min == 0.0 for d in decisions)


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


# -- freshness (rule 1, issue 13) -------------------------------------------------------------

def arrived(t_s, arrival_t_s, **kw):
    from dataclasses import replace
    return replace(good(t_s, **kw), arrival_t_s=arrival_t_s)


@pytest.mark.parametrize("mode, limit", [("binary", 5.0), ("ascii", 10.0)])
def test_a_sample_exactly_max_sample_age_s_old_is_fed_a_moment_older_is_not(mode, limit):
    sup = Supervisor(bis_mode=mode)
    assert sup.max_sample_age_s == limit
    check = sup.check_samples([arrived(1, arrival_t_s=100.0)], 100.0 + limit)[0]
    assert check.fed and check.age_s == limit
    check = sup.check_samples([arrived(2, arrival_t_s=200.0)], 200.0 + limit + 0.001)[0]
    assert not check.fed and check.reasons == ("stale",)


def test_a_backlog_is_judged_by_its_own_stamps_against_the_newest():
    # four frames read at once (the line stalled): the oldest are 7 and 6 s behind
    sup = Supervisor()
    batch = [arrived(t, arrival_t_s=50.0) for t in (43, 44, 47, 50)]
    checks = sup.check_samples(batch, 50.0)
    assert [c.fed for c in checks] == [False, False, True, True]
    assert [c.age_s for c in checks] == [7.0, 6.0, 3.0, 0.0]


def test_a_repeated_stamp_or_sequence_is_not_fed_and_raises_bis_stale():
    sup = Supervisor()
    assert sup.check_sample(good(10, source_seq=7), 10).fed
    check = sup.check_sample(good(10, source_seq=7), 11)          # the same frame again
    assert not check.fed and "repeated" in check.reasons
    assert "repeated" in sup.check_sample(good(12, source_seq=7), 12).reasons   # the sequence alone
    d = sup.decide(12)
    assert [(a.name, a.priority, a.state) for a in d.operator_alarms] == [("bis_stale", "medium", "raised")]
    assert sup.check_sample(good(13, source_seq=8), 13).fed
    assert [(a.name, a.state) for a in sup.decide(13, 5.0).operator_alarms] == [("bis_stale", "cleared")]


def test_frozen_values_for_frozen_after_s_are_not_fed_and_a_change_in_emg_unfreezes():
    sup = Supervisor(SupervisorSettings(frozen_after_s=30))
    fed = {t: sup.check_sample(good(t, bis=55.0, emg_db=30.0), t).fed for t in range(0, 35)}
    assert all(fed[t] for t in range(30)) and not any(fed[t] for t in range(30, 35))
    assert "frozen" in sup.check_sample(good(35, bis=55.0, emg_db=30.0), 35).reasons
    assert sup.check_sample(good(36, bis=55.0, emg_db=30.1), 36).fed


# -- the BIS-loss policy (rule 2, issue 13) -------------------------------------------------

def test_a_loss_shorter_than_hold_s_changes_nothing():
    sup = Supervisor(SupervisorSettings(hold_s=15))
    for t in range(10):
        feed_tick(sup, t, 20.0)
    kinds = [idle_tick(sup, t).kind for t in range(10, 23)]       # last valid at 9: gap up to 13
    assert set(kinds) == {"keep"}
    d = feed_tick(sup, 23, 21.0)
    assert (d.kind, d.rate_mg_min, d.changes, d.operator_alarms) == ("feed", 21.0, (), ())


def test_the_fallback_rate_is_the_recent_mean_never_above_its_highest_nor_the_cap():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_lookback_s=60,
                                        fallback_max_mg_min=10.0))
    for t in range(0, 30):
        feed_tick(sup, t, 4.0)
    for t in range(30, 60):
        feed_tick(sup, t, 6.0)                                      # last valid at 59
    out = {t: idle_tick(sup, t) for t in range(60, 80)}
    fallback = out[69]
    assert fallback.kind == "fallback" and "fallback_started" in fallback.changes
    assert fallback.rate_mg_min == pytest.approx(5.0, abs=0.05)      # mean of 4 and 6 over the minute
    assert fallback.rate_mg_min <= 6.0
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_max_mg_min=10.0))
    for t in range(0, 60):
        feed_tick(sup, t, 30.0)
    assert [idle_tick(sup, t) for t in range(60, 70)][-1].rate_mg_min == 10.0   # the cap


def test_a_return_during_fallback_waits_resume_after_s_of_valid_bis_then_starts_bumpless():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, resume_after_s=15,
                                        fallback_max_mg_min=8.0))
    checks = {}
    for t in range(0, 10):
        feed_tick(sup, t, 20.0)
    for t in range(10, 30):
        idle_tick(sup, t)                                            # fallback from 19
    for t in range(30, 50):                                          # valid BIS back at 30
        checks[t] = sup.check_sample(good(t), t)
        d = delivered(sup, sup.decide(t, 25.0 if checks[t].fed else None, heard(t)))
        if t == 30:
            assert "bis_returned" in d.changes
        if t < 45:
            assert (d.kind, d.rate_mg_min, checks[t].reasons) == ("resuming", 8.0, ("resuming",)), t
    assert checks[45].fed and checks[45].start_from_mg_min == 8.0    # bumpless from the fallback rate
    assert all(checks[t].fed and checks[t].start_from_mg_min is None for t in range(46, 50))


def test_manual_control_at_manual_after_s_keeps_the_rate_and_a_return_resumes_after_resume_after_s():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, manual_after_s=30, resume_after_s=5,
                                        fallback_max_mg_min=8.0))
    for t in range(0, 10):
        feed_tick(sup, t, 20.0)                                      # last valid at 9
    out = {t: idle_tick(sup, t) for t in range(10, 60)}
    assert out[38].kind == "fallback" and out[39].kind == "manual"  # 9 + 30
    assert "manual_started" in out[39].changes
    raised = [(a.name, a.priority) for t in out for a in out[t].operator_alarms if a.state == "raised"]
    assert raised == [("bis_lost", "high"), ("manual_control", "high")]
    assert all(out[t].rate_mg_min == 8.0 for t in range(39, 60))    # no new rate: the last one kept
    fed = {}
    for t in range(60, 70):
        check = sup.check_sample(good(t), t)
        d = delivered(sup, sup.decide(t, 12.0 if check.fed else None, heard(t)))
        fed[t] = (check.fed, check.start_from_mg_min, d.kind, d.rate_mg_min)
    assert [fed[t][2] for t in range(60, 65)] == ["resuming"] * 5
    assert fed[65][:2] == (True, 8.0)                                 # bumpless from the kept rate
    cleared = [a.name for a in sup.decide(70, 12.0).operator_alarms if a.state == "cleared"]
    assert fed[65][2] == "feed" and "manual_control" not in sup.active_alarms and cleared == []


def test_a_return_that_does_not_last_goes_back_to_the_fallback():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, resume_after_s=15,
                                        fallback_max_mg_min=8.0))
    for t in range(0, 10):
        feed_tick(sup, t, 20.0)
    for t in range(10, 30):
        idle_tick(sup, t)
    for t in range(30, 33):
        sup.check_sample(good(t), t)
        idle_tick(sup, t)                                            # resuming
    out = [idle_tick(sup, t) for t in range(33, 45)]
    assert out[-1].kind == "fallback" and out[-1].rate_mg_min == 8.0
    assert any("bis_lost_again" in d.changes for d in out)


# -- start and restart (issue 13) ---------------------------------------------------------------

def test_a_start_on_an_infusing_pump_keeps_its_rate_and_starts_the_algorithm_from_it():
    sup = Supervisor()
    sup.start(0.0, pump_rate_mg_min=26.0, pump_infusing=True)
    d = sup.decide(0.0)
    assert (d.kind, d.rate_mg_min) == ("wait_bis", 26.0)
    assert sup.check_sample(good(1), 1).start_from_mg_min == 26.0
    assert sup.check_sample(good(2), 2).start_from_mg_min is None


def test_a_start_on_an_idle_pump_is_a_new_anaesthetic():
    sup = Supervisor()
    sup.start(0.0)
    assert sup.decide(0.0).rate_mg_min == 0.0
    assert sup.check_sample(good(1), 1).start_from_mg_min is None


def test_a_pump_that_stopped_itself_with_no_rate_known_is_left_to_a_person():
    sup = Supervisor()
    sup.start(0.0, pump_stopped_by_alarm=True)
    d = sup.decide(0.0, None, heard(0, alarms={"comms_lost"}))
    assert d.rate_mg_min == 0.0 and d.conditions == ("manual", "alarm_cap")
    assert ("manual_control", "high", "raised") in [(a.name, a.priority, a.state) for a in d.operator_alarms]
    for t in range(1, 400):                                          # BIS, however long: no guess
        check = sup.check_sample(good(t), t)
        assert not check.fed and check.reasons == ("manual",)
        assert idle_tick(sup, t).rate_mg_min == 0.0


def test_a_stopped_pump_is_restarted_at_the_resume_rate_once_it_takes_it():
    sup = Supervisor()
    sup.start(0.0, pump_stopped_by_alarm=True, resume_rate_mg_min=12.0)
    d = delivered(sup, sup.decide(0.0, None, heard(0, alarms={"comms_lost"})))
    assert (d.kind, d.rate_mg_min) == ("alarm_cap", 0.0)              # the alarm first (acknowledged)
    assert ("infusion_restarted", "medium") in [(a.name, a.priority) for a in d.operator_alarms]
    assert not sup.check_sample(good(1), 1).fed                      # restarting: not yet the algorithm's
    d = delivered(sup, sup.decide(1.0, None, heard(1)))
    assert (d.kind, d.rate_mg_min) == ("restarting", 12.0)
    check = sup.check_sample(good(2), 2)
    assert check.fed and check.start_from_mg_min == 12.0


def test_every_rate_is_capped_at_the_pumps_own_maximum():
    sup = Supervisor()
    notes = sup.start(0.0, pump_rate_max_mg_min=20.0)
    assert any("20" in n for n in notes)
    d = feed_tick(sup, 1, 45.0)
    assert (d.kind, d.rate_mg_min) == ("bounded", 20.0)


# -- state that survives the process (issue 13) ----------------------------------------------------

def test_the_state_carries_the_loss_timers_and_the_delivered_rates_across_a_restart():
    sup = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_max_mg_min=30.0))
    for t in range(0, 20):
        feed_tick(sup, t, 18.0)
    idle_tick(sup, 20)
    saved = json.loads(json.dumps(sup.state(20.0)))                  # through JSON, as the file
    again = Supervisor(SupervisorSettings(hold_s=5, fallback_after_s=10, fallback_max_mg_min=30.0))
    again.restore(saved, t_s=1000.0, elapsed_s=6.0)                  # a new clock, 6 s later
    again.start(1000.0, pump_rate_mg_min=18.0, pump_infusing=True)
    d = idle_tick(again, 1000.0)
    assert d.kind == "hold"                                          # 7 s since the last valid sample
    d = [idle_tick(again, 1000.0 + k) for k in range(1, 5)][-1]
    assert d.kind == "fallback" and d.rate_mg_min == pytest.approx(18.0)


@pytest.mark.parametrize("state", [None, {}, {"format": "x"}, {"format": "tiva-hil-supervisor-state", "version": 9},
                                   {"format": "tiva-hil-supervisor-state", "version": 1, "bis_state": "ok",
                                    "bis_rate_mg_min": "a lot", "rate_mg_min": 1, "delivered_mg_min": 1,
                                    "delivered": []}])
def test_a_state_that_is_not_one_is_refused_and_changes_nothing(state):
    sup = Supervisor()
    before = sup.state(0.0)
    with pytest.raises(ValueError):
        sup.restore(state, 0.0, 1.0)
    assert sup.state(0.0) == before
