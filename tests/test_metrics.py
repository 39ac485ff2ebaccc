"""Figures of merit against values worked out by hand in the comments."""
import csv
import json
import math

import numpy as np
import pytest

from tools.metrics import (
    drug_mg, iae, mdape, mdpe, metrics_from_trend, performance_errors, phase_metrics,
    sampling_period_s, settling_time, summarize, time_below, time_to_reach,
    total_variation, window_metrics, wobble,
)

# A 5-sample BIS sequence, target 50:
#   BIS        50   55   45   60   52
#   PE %        0   10  -10   20    4      PE = (BIS - 50) / 50 * 100
#   sorted PE: -10 0 4 10 20                 -> MDPE = 4
#   |PE|:       0   10   10   20    4, sorted 0 4 10 10 20 -> MDAPE = 10
#   |PE-MDPE|:  4    6   14   16    0, sorted 0 4 6 14 16  -> WOBBLE = 6
#   (the paper's misprinted eq. 29, |PE - MDAPE| = 10 0 20 10 6 -> 10)
#   |50 - BIS|: 0 5 5 10 2, sum 22           -> IAE = 22 BIS*s at 1 s, 44 at 2 s
BIS5 = [50.0, 55.0, 45.0, 60.0, 52.0]


def test_performance_errors_and_medians_on_a_known_sequence():
    np.testing.assert_allclose(performance_errors(BIS5, 50), [0, 10, -10, 20, 4])
    assert mdpe(BIS5, 50) == pytest.approx(4.0)
    assert mdape(BIS5, 50) == pytest.approx(10.0)
    assert wobble(BIS5, 50) == pytest.approx(6.0)  # Varvel's, not the misprint's 10


def test_iae_uses_the_sampling_period():
    assert iae(BIS5, 50, dt_s=1.0) == pytest.approx(22.0)
    assert iae(BIS5, 50, dt_s=2.0) == pytest.approx(44.0)
    # window_metrics takes dt from the time stamps: t = 0 2 4 6 8 -> dt = 2 s.
    m = window_metrics([0, 2, 4, 6, 8], BIS5, [0] * 5)
    assert m["IAE"] == pytest.approx(44.0)
    assert sampling_period_s([0, 2, 4, 6, 8]) == 2.0
    assert sampling_period_s([5]) == 1.0  # one sample: the rig's Ts


def test_total_variation_and_drug():
    # rates 0 10 10 4 6: |10-0| + |10-10| + |4-10| + |6-4| = 10 + 0 + 6 + 2 = 18 mg/min
    rates = [0.0, 10.0, 10.0, 4.0, 6.0]
    assert total_variation(rates) == pytest.approx(18.0)
    # Q = sum(rate) * dt / 60 = 30 mg/min * 1 s / 60 = 0.5 mg; at dt = 60 s, 30 mg
    assert drug_mg(rates, dt_s=1.0) == pytest.approx(0.5)
    assert drug_mg(rates, dt_s=60.0) == pytest.approx(30.0)
    # 50 mg/min for 10 minutes is 500 mg.
    assert drug_mg(np.full(600, 50.0), dt_s=1.0) == pytest.approx(500.0)


# A constructed induction, t = 0..11 s:
#   index:  0   1   2   3   4   5   6   7   8   9  10  11
#   BIS:   95  80  62  54  44  39  41  47  52  56  50  51
# TT: first BIS < 55 at index 3 -> 3 s. Nadir 39 -> US = 45 - 39 = 6, below 40 by 1.
# First in 40-60: index 3 (54) -> 3 s. Last outside 40-60: index 5 (39) -> ST20 = 6 s.
# Outside 45-55: 0 1 2, 4 5 6, 9 (56) -> ST10 = 10 s (index 10).
TRAJ = [95, 80, 62, 54, 44, 39, 41, 47, 52, 56, 50, 51]


def test_times_and_depths_on_a_constructed_trajectory():
    t = np.arange(12.0)
    m = window_metrics(t, TRAJ, np.zeros(12))
    assert m["TT"] == 3.0
    assert m["BIS_NADIR"] == 39.0
    assert m["US"] == 6.0
    assert m["OVERSHOOT_40"] == 1.0
    assert m["T_REACH_40_60"] == 3.0
    assert m["ST20"] == 6.0
    assert m["T_SETTLE_40_60"] == 6.0
    assert m["ST10"] == 10.0
    # The same trajectory starting at t = 100 s gives the same times (from its start).
    shifted = window_metrics(t + 100.0, TRAJ, np.zeros(12))
    assert (shifted["TT"], shifted["ST10"], shifted["ST20"]) == (3.0, 10.0, 6.0)


def test_never_reached_or_never_settled_is_none():
    t = [0.0, 1.0, 2.0]
    assert settling_time(t, [60, 50, 70], 40, 60) is None     # ends outside
    assert settling_time(t, [50, 50, 50], 40, 60) == 0.0      # inside from the start
    assert settling_time(t, [61, 60, 40], 40, 60) == 1.0      # band edges are inside
    assert time_below(t, [90, 80, 70]) is None
    assert time_to_reach(t, [90, 80, 70], 40, 60) is None
    m = window_metrics(t, [90, 80, 70], [1, 1, 1])
    assert m["TT"] is None and m["ST10"] is None and m["ST20"] is None
    assert m["US"] == 0.0 and m["OVERSHOOT_40"] == 0.0


def test_missing_bis_samples_are_left_out():
    # BIS 50, -, 60, -, 40: valid 50 60 40 -> |e| 0 10 10 -> IAE 20 (2 s missing);
    # PE 0 20 -20 -> MDPE 0, MDAPE 20, WOBBLE median(0, 20, 20) = 20.
    nan = math.nan
    m = window_metrics([0, 1, 2, 3, 4], [50, nan, 60, nan, 40], [0] * 5)
    assert m["IAE"] == pytest.approx(20.0)
    assert m["MDPE"] == pytest.approx(0.0)
    assert m["MDAPE"] == pytest.approx(20.0)
    assert m["WOBBLE"] == pytest.approx(20.0)
    assert m["N_BIS_MISSING"] == 2
    assert m["N_SAMPLES"] == 5
    # A gap neither breaks nor confirms a stay in a band: settled at t = 1 both ways.
    assert settling_time([0, 1, 2, 3], [70, 50, nan, 52], 40, 60) == 1.0
    assert settling_time([0, 1, 2, 3], [70, 50, 52, nan], 40, 60) == 1.0
    # A gap at the first sample: times still count from the window's start.
    assert time_below([10, 11, 12], [nan, 80, 50], t0_s=10) == 2.0


def test_missing_rates_add_nothing_to_q_and_tv_spans_the_gap():
    # rates 10, -, 20: TV = |20 - 10| = 10; Q = (10 + 20) * 1 / 60 = 0.5 mg
    m = window_metrics([0, 1, 2], [50, 50, 50], [10, math.nan, 20])
    assert m["TV"] == pytest.approx(10.0)
    assert m["Q"] == pytest.approx(0.5)


def test_no_bis_at_all_gives_none_and_json_safe_output():
    nan = math.nan
    m = window_metrics([0, 1, 2], [nan, nan, nan], [nan, nan, nan])
    for key in ("IAE", "MDPE", "MDAPE", "WOBBLE", "TV", "Q", "TT", "BIS_NADIR", "ST10",
                "ST20", "US", "T_REACH_40_60", "OVERSHOOT_40"):
        assert m[key] is None, key
    json.dumps(m, allow_nan=False)  # raises if a NaN slipped through
    assert all(type(v) in (float, int, type(None)) for v in m.values())


def test_bad_target_is_refused_with_its_name():
    with pytest.raises(ValueError, match="target"):
        window_metrics([0, 1], [50, 50], [0, 0], target=0)
    with pytest.raises(ValueError, match="target"):
        mdpe([50], target=math.nan)


def _two_phase_trend():
    # induction t = 0..4, maintenance t = 5..9, one sample a second, target 50.
    #   induction BIS 90 70 55 50 48 -> |e| 40 20 5 0 2 -> IAE 67; TT: 55 is not < 55,
    #     first < 55 is 50 at t = 3 -> 3 s; rates 50 50 50 40 30 -> TV 20, Q 220/60 mg.
    #   maintenance BIS 50 62 58 50 50 -> |e| 0 12 8 0 0 -> IAE 20; PE 0 24 16 0 0 ->
    #     MDPE 0, MDAPE 0, WOBBLE 0; last outside 45-55 is t = 7 -> ST10 = 8 - 5 = 3 s;
    #     rates 10 10 12 12 12 -> TV 2 (the boundary step 30 -> 10 is in no phase),
    #     Q 56/60 mg.
    #   bis_true differs (a constant 50) to show which column is used.
    return {
        "t_s": np.arange(10.0),
        "bis_measured": np.array([90, 70, 55, 50, 48, 50, 62, 58, 50, 50], dtype=float),
        "bis_true": np.full(10, 50.0),
        "rate_mg_min": np.array([50, 50, 50, 40, 30, 10, 10, 12, 12, 12], dtype=float),
        "rate_cmd_mg_min": np.array([50, 50, 50, 40, 30, 10, 10, 12, 12, 13], dtype=float),
        "phase": np.array(["induction"] * 5 + ["maintenance"] * 5),
    }


def test_phase_metrics_split_by_phase():
    result = phase_metrics(_two_phase_trend())
    assert list(result) == ["induction", "maintenance"]
    ind, mnt = result["induction"], result["maintenance"]
    assert ind["IAE"] == pytest.approx(67.0)
    assert ind["TT"] == 3.0
    assert ind["TV"] == pytest.approx(20.0)
    assert ind["Q"] == pytest.approx(220.0 / 60.0)
    assert ind["T_START_S"] == 0.0 and ind["DURATION_S"] == 5.0
    assert mnt["IAE"] == pytest.approx(20.0)
    assert (mnt["MDPE"], mnt["MDAPE"], mnt["WOBBLE"]) == (0.0, 0.0, 0.0)
    assert mnt["ST10"] == 3.0
    assert mnt["TT"] == 0.0
    assert mnt["TV"] == pytest.approx(2.0)
    assert mnt["TV_CMD"] == pytest.approx(3.0)  # commanded 10 10 12 12 13
    assert mnt["Q"] == pytest.approx(56.0 / 60.0)
    assert mnt["T_START_S"] == 5.0


def test_true_bis_on_request():
    result = phase_metrics(_two_phase_trend(), bis_column="bis_true")
    assert result["induction"]["IAE"] == 0.0
    assert result["induction"]["TT"] == 0.0


def test_record_without_maintenance_has_only_induction():
    trend = {k: v[:5] for k, v in _two_phase_trend().items()}
    assert list(phase_metrics(trend)) == ["induction"]


def test_missing_column_is_named():
    trend = _two_phase_trend()
    del trend["rate_mg_min"]
    with pytest.raises(ValueError, match="rate_mg_min"):
        phase_metrics(trend)


def test_metrics_from_a_csv_path_and_from_rows_agree(tmp_path):
    trend = _two_phase_trend()
    names = list(trend)
    rows = [{name: trend[name][i] for name in names} for i in range(10)]
    rows[6]["bis_measured"] = ""  # sensor off at t = 6 (the 62)
    path = tmp_path / "trend.csv"
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    from_file = metrics_from_trend(path)
    from_rows = metrics_from_trend(rows)
    assert from_file == from_rows
    # Without the 62: maintenance |e| 0 8 0 0 -> IAE 8, one BIS missing.
    assert from_file["maintenance"]["IAE"] == pytest.approx(8.0)
    assert from_file["maintenance"]["N_BIS_MISSING"] == 1
    json.dumps(from_file, allow_nan=False)


def test_summarize_mean_std_worst():
    # IAE 10 20 60: mean 30; deviations -20 -10 30 -> (400 + 100 + 900) / (3 - 1) = 700,
    #   std sqrt(700); worst the largest, 60 (session 2).
    # MDPE -3 1 2: mean 0; worst farthest from 0, -3 (session 0).
    # BIS_NADIR 40 35 45: worst the lowest, 35 (session 1).
    # TT 100, never, 200: mean 150, std sqrt((50^2 + 50^2) / 1) = 70.71;
    #   worst is "never" (None), session 1.
    dicts = [
        {"IAE": 10.0, "MDPE": -3.0, "BIS_NADIR": 40.0, "TT": 100.0},
        {"IAE": 20.0, "MDPE": 1.0, "BIS_NADIR": 35.0, "TT": None},
        {"IAE": 60.0, "MDPE": 2.0, "BIS_NADIR": 45.0, "TT": 200.0},
    ]
    s = summarize(dicts)
    assert s["IAE"]["mean"] == pytest.approx(30.0)
    assert s["IAE"]["std"] == pytest.approx(math.sqrt(700.0))
    assert (s["IAE"]["worst"], s["IAE"]["worst_index"]) == (60.0, 2)
    assert s["MDPE"]["mean"] == pytest.approx(0.0)
    assert (s["MDPE"]["worst"], s["MDPE"]["worst_index"]) == (-3.0, 0)
    assert (s["BIS_NADIR"]["worst"], s["BIS_NADIR"]["worst_index"]) == (35.0, 1)
    assert s["TT"]["mean"] == pytest.approx(150.0)
    assert s["TT"]["std"] == pytest.approx(math.sqrt(5000.0))
    assert (s["TT"]["n"], s["TT"]["n_none"]) == (2, 1)
    assert (s["TT"]["worst"], s["TT"]["worst_index"]) == (None, 1)
    json.dumps(s, allow_nan=False)


def test_summarize_per_phase_and_single_session():
    a = phase_metrics(_two_phase_trend())
    b = phase_metrics(_two_phase_trend(), bis_column="bis_true")
    s = summarize([a, b])
    assert set(s) == {"induction", "maintenance"}
    # induction IAE 67 (measured) and 0 (true): mean 33.5, worst 67 from session 0.
    assert s["induction"]["IAE"]["mean"] == pytest.approx(33.5)
    assert (s["induction"]["IAE"]["worst"], s["induction"]["IAE"]["worst_index"]) == (67.0, 0)
    one = summarize([{"IAE": 5.0}])
    assert one["IAE"]["mean"] == 5.0 and one["IAE"]["std"] is None
    assert summarize([]) == {}
