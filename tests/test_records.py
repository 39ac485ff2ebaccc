"""read_trend: typing of columns, empty cells, a crashed writer's last line; the
operator alarm episodes of a controller.jsonl."""
import json
import math

import numpy as np
import pytest

from tools.records import (AlarmEpisode, alarm_episodes, columns_from_rows, parse_alarm_episodes,
                           parse_trend, read_trend)

HEADER = "t_s,bis_true,bis_measured,rate_mg_min,alarms,phase\n"


def test_reads_columns_with_types_and_empty_cells(tmp_path):
    path = tmp_path / "trend.csv"
    path.write_text(
        HEADER
        + "0,97.5,97.1,50,,induction\n"
        + "1,96.0,,50,BIS_NO_SIGNAL,induction\n"   # sensor off: empty BIS cell
        + "2,95.0,94.8,48.5,,maintenance\n"
    )
    trend = read_trend(path)
    assert list(trend) == ["t_s", "bis_true", "bis_measured", "rate_mg_min", "alarms", "phase"]
    assert trend["t_s"].dtype == float
    np.testing.assert_array_equal(trend["t_s"], [0.0, 1.0, 2.0])
    assert trend["bis_measured"][0] == 97.1
    assert math.isnan(trend["bis_measured"][1])
    assert trend["bis_measured"][2] == 94.8
    assert list(trend["alarms"]) == ["", "BIS_NO_SIGNAL", ""]
    assert list(trend["phase"]) == ["induction", "induction", "maintenance"]
    assert trend["phase"].dtype.kind == "U"


def test_truncated_last_line_is_dropped(tmp_path):
    path = tmp_path / "trend.csv"
    # The writer died in the middle of row t=2 ("94." of "94.8", no newline).
    path.write_text(HEADER + "0,97.5,97.1,50,,induction\n1,96,95.9,50,,induction\n2,95.0,94.")
    trend = read_trend(path)
    np.testing.assert_array_equal(trend["t_s"], [0.0, 1.0])
    np.testing.assert_array_equal(trend["bis_measured"], [97.1, 95.9])


def test_truncated_last_line_with_all_fields_is_dropped_too():
    # Every field is there but the number may be cut short: still incomplete.
    trend = parse_trend(HEADER + "0,97.5,97.1,50,,induction\n1,96,95.9,50,,induct")
    assert trend["t_s"].tolist() == [0.0]
    assert trend["phase"].tolist() == ["induction"]


def test_header_only_gives_empty_columns():
    trend = parse_trend(HEADER)
    assert set(trend) == {"t_s", "bis_true", "bis_measured", "rate_mg_min", "alarms", "phase"}
    assert all(len(column) == 0 for column in trend.values())


def test_crash_before_the_header_was_complete_is_a_clear_error():
    with pytest.raises(ValueError, match="no header"):
        parse_trend("t_s,bis_tr")
    with pytest.raises(ValueError, match="no header"):
        parse_trend("")


def test_damaged_middle_row_names_the_line():
    with pytest.raises(ValueError, match="line 3 has 2 fields"):
        parse_trend(HEADER + "0,97.5,97.1,50,,induction\n1,96\n2,95,94,50,,induction\n")


def test_crlf_line_ends_and_unknown_text_column():
    # csv.writer ends rows with \r\n; a column the rig may add with text stays text.
    trend = parse_trend("t_s,bis_measured,note\r\n0,50,start\r\n1,,\r\n")
    assert trend["t_s"].tolist() == [0.0, 1.0]
    assert trend["note"].tolist() == ["start", ""]
    assert math.isnan(trend["bis_measured"][1])


def test_columns_from_rows_matches_the_file_reader(tmp_path):
    rows = [
        {"t_s": 0, "bis_measured": 60.0, "rate_mg_min": 50, "phase": "induction", "alarms": ""},
        {"t_s": 1, "bis_measured": None, "rate_mg_min": "", "phase": "induction", "alarms": "X"},
    ]
    columns = columns_from_rows(rows)
    assert columns["t_s"].tolist() == [0.0, 1.0]
    assert math.isnan(columns["bis_measured"][1]) and math.isnan(columns["rate_mg_min"][1])
    assert columns["alarms"].tolist() == ["", "X"]
    # A mapping of columns is accepted as well.
    again = columns_from_rows({"t_s": [0, 1], "phase": ["induction", "maintenance"]})
    assert again["t_s"].tolist() == [0.0, 1.0]
    assert again["phase"].tolist() == ["induction", "maintenance"]


# --- operator alarms (controller.jsonl) ---------------------------------------------

def _alarm(t_s, name, state, priority="high", text=None):
    record = {"kind": "alarm", "t_s": t_s, "wall_s": 1.7e9 + t_s, "name": name, "priority": priority,
              "state": state}
    if text is not None:
        record["text"] = text
    return json.dumps(record) + "\n"


def test_alarm_episodes_pair_raises_and_clears(tmp_path):
    log = tmp_path / "controller.jsonl"
    log.write_text(
        json.dumps({"kind": "controller_start", "t_s": 0.0}) + "\n"
        + _alarm(5.0, "sqi_low", "cleared", "low")                      # a clear without a raise: ignored
        + _alarm(10.0, "bis_lost", "raised", "high", "no valid BIS for 15 s: rate held")
        + json.dumps({"kind": "sample", "t_s": 11.0, "bis": 50}) + "\n"
        + "not json at all\n"                                             # a damaged line: skipped
        + _alarm(12.0, "bis_lost", "raised", "high", "a second raise while active")   # part of it
        + _alarm(20.0, "pump_lost", "raised", "medium", "no pump status")
        + _alarm(25.0, "bis_lost", "cleared", "high", "cleared: no valid BIS")
        + _alarm(30.0, "pump_lost", "cleared", "medium")
        + _alarm(40.0, "bis_lost", "raised", "high", "no valid BIS again")   # a second episode
        + _alarm(55.5, "bis_lost", "cleared")
        + _alarm(60.0, "syringe_near_empty", "raised", "low", "5 ml left")  # never cleared
        + _alarm(70.0, "manual_control", "raised", "medium", "tru")[:-20])   # the writer died mid-line
    episodes = alarm_episodes(log)
    assert [(e.name, e.priority, e.raised_t_s, e.cleared_t_s, e.text) for e in episodes] == [
        ("bis_lost", "high", 10.0, 25.0, "no valid BIS for 15 s: rate held"),
        ("pump_lost", "medium", 20.0, 30.0, "no pump status"),
        ("bis_lost", "high", 40.0, 55.5, "no valid BIS again"),
        ("syringe_near_empty", "low", 60.0, None, "5 ml left"),
    ]
    assert [e.duration_s() for e in episodes] == [15.0, 10.0, 15.5, None]
    assert episodes[3].active_at_end and not episodes[0].active_at_end
    assert episodes[3].duration_s(end_s=100.0) == 40.0


def test_alarm_episodes_of_a_log_without_alarms_and_of_no_log(tmp_path):
    log = tmp_path / "controller.jsonl"
    log.write_text(json.dumps({"kind": "controller_start", "t_s": 0.0}) + "\n")
    assert alarm_episodes(log) == []
    log.write_text("")
    assert alarm_episodes(log) == []
    # the last line complete (with its newline) is read, however it ends
    assert parse_alarm_episodes(_alarm(1.0, "pump_alarm", "raised", "high", "occlusion")) == [
        AlarmEpisode("pump_alarm", "high", 1.0, None, "occlusion")]
    # an unterminated last line is incomplete by definition (the trend's rule), even if it parses
    assert parse_alarm_episodes(_alarm(1.0, "pump_alarm", "raised").rstrip("\n")) == []
    # a record without a time or a name is not an alarm the table can place
    assert parse_alarm_episodes(json.dumps({"kind": "alarm", "name": "x", "state": "raised"}) + "\n"
                                + json.dumps({"kind": "alarm", "t_s": 3, "state": "raised"}) + "\n") == []
    with pytest.raises(OSError):
        alarm_episodes(tmp_path / "missing.jsonl")
