"""read_trend: typing of columns, empty cells, a crashed writer's last line."""
import math

import numpy as np
import pytest

from tools.records import columns_from_rows, parse_trend, read_trend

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
