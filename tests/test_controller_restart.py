"""The controller killed (SIGKILL) at 450 s and restarted 10 s later, through the bus in
lockstep (issue 13): the patient must not notice.

Each code path once: both pump faces, AMCNFC and PID, patients 13 and 9, the state file
kept and deleted before the restart; the pump keeping its rate (`on_host_loss = "keep"`)
or stopping itself ("stop"); one Struys pair against the same session without the kill.
The whole matrix (28 sessions) is `python -m tools.restart_study` (README).
"""
from __future__ import annotations

import csv
import json

import pytest

from tools.restart_study import KILL_T_S, RESTART_AFTER_S, restart_scenario
from tools.scenario import PumpSpec
from tools.session import run_session

RESTART_T_S = KILL_T_S + RESTART_AFTER_S
MAINTENANCE_S = 650          # the window (600 s after the restart) and a little more
QUANTUM_ML_H = max(0.01, PumpSpec().rate_resolution_ml_h)   # the wire's, or the pump's if coarser


def _run(tmp_path, **kw):
    scenario = restart_scenario(maintenance_s=MAINTENANCE_S, **kw)
    folder = tmp_path / scenario.name
    result = run_session(scenario, folder, plots=False)
    assert result.status == "completed", result.problems
    return folder


def _trend(folder):
    with open(folder / "trend.csv", newline="") as f:
        return {float(r["t_s"]): r for r in csv.DictReader(f)}


def _second_process(folder) -> list[dict]:
    """The restarted process's records (after the second controller_start)."""
    records, starts = [], 0
    for line in (folder / "controller.jsonl").read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue           # the line the kill cut
        starts += r["kind"] == "controller_start"
        if starts == 2:
            records.append(r)
    assert starts == 2, "the controller was not restarted"
    return records


def _outside(trend, start_s, end_s):
    return sum(1 for t, r in trend.items() if start_s <= t < end_s and not 40 <= float(r["bis_true"]) <= 60)


@pytest.mark.parametrize("face, algorithm, patient, state_file", [
    ("can", "amcnfc", 13, "kept"), ("can", "pid", 9, "deleted"),
    ("serial", "amcnfc", 9, "truncated"), ("serial", "pid", 13, "kept")])
def test_a_restart_is_bumpless_and_the_patient_stays_in_the_band(tmp_path, face, algorithm, patient,
                                                                  state_file):
    folder = _run(tmp_path, face=face, algorithm=algorithm, patient=patient, state_file=state_file)
    trend = _trend(folder)
    records = _second_process(folder)
    start = next(r for r in records if r["kind"] == "start")
    state = next(r for r in records if r["kind"] == "state")
    first = next(r for r in records if r["kind"] == "command")
    assert state["taken"] is (state_file == "kept"), state["message"]
    if state_file == "truncated":       # said on stderr, and the process went on (exit 0)
        assert "is not JSON" in state["message"]
        assert "is not JSON" in (folder / "controller.stderr.log").read_text()
    # its log is on the rig's clock: it joins at the current instant, not at 0
    assert records[0]["t_s"] == RESTART_T_S and first["t_s"] >= RESTART_T_S
    before = float(trend[KILL_T_S - 1]["rate_mg_min"])
    assert before > 5.0                                   # maintenance: there is a rate to keep
    assert start["pump_infusing"] and abs(first["rate_mg_min"] - before) <= 0.10 * before
    concentration = 10.0                                  # the rig's default (mg/ml)
    assert abs(first["rate_mg_min"] - start["pump_rate_mg_min"]) <= QUANTUM_ML_H * concentration / 60 + 1e-9
    # the patient: BIS within 40-60 for the 10 minutes after the restart
    bis = [float(trend[t]["bis_true"]) for t in trend if RESTART_T_S <= t < RESTART_T_S + 600]
    assert len(bis) == 600 and all(40.0 <= b <= 60.0 for b in bis), (min(bis), max(bis))


def test_with_the_struys_profile_the_kill_costs_at_most_30_s_outside_the_band(tmp_path):
    killed = _trend(_run(tmp_path, face="can", algorithm="amcnfc", patient=13, disturbance="realistic"))
    plain = _trend(_run(tmp_path, face="can", algorithm="amcnfc", patient=13, disturbance="realistic",
                        kill=False))
    window = (RESTART_T_S, RESTART_T_S + 600)
    assert _outside(killed, *window) <= _outside(plain, *window) + 30


def test_a_pump_that_stopped_itself_is_restarted_at_the_saved_rate_and_said(tmp_path):
    folder = _run(tmp_path, face="can", algorithm="amcnfc", patient=13, on_host_loss="stop")
    trend = _trend(folder)
    records = _second_process(folder)
    start = next(r for r in records if r["kind"] == "start")
    assert not start["pump_infusing"] and "comms_lost" in start["pump_alarms"]
    saved = json.loads((folder / "controller-state.json").read_text())
    assert saved["format"] == "tiva-hil-controller-state"
    state = next(r for r in records if r["kind"] == "state")
    assert state["taken"]
    before = float(trend[KILL_T_S - 1]["rate_mg_min"])
    assert abs(state["saved_delivered_mg_min"] - before) <= QUANTUM_ML_H * 10.0 / 60 + 1e-9
    assert start["start_rate_mg_min"] == state["saved_delivered_mg_min"]
    alarms = [(r["name"], r["priority"]) for r in records if r["kind"] == "alarm" and r["state"] == "raised"]
    assert ("infusion_restarted", "medium") in alarms
    # the pump is infusing again at that rate within a few seconds (acknowledged, restarted)
    resumed = [t for t in trend if RESTART_T_S <= t < RESTART_T_S + 10
               and abs(float(trend[t]["rate_mg_min"]) - before) <= 0.10 * before]
    assert resumed, "the infusion was not restarted"
    bis = [float(trend[t]["bis_true"]) for t in trend if RESTART_T_S <= t < RESTART_T_S + 600]
    assert all(40.0 <= b <= 60.0 for b in bis)


def test_a_stopped_pump_and_no_state_ask_for_manual_control_and_no_guess(tmp_path):
    folder = _run(tmp_path, face="serial", algorithm="pid", patient=13, on_host_loss="stop",
                  state_file="deleted")
    trend = _trend(folder)
    records = _second_process(folder)
    alarms = [(r["name"], r["priority"]) for r in records if r["kind"] == "alarm" and r["state"] == "raised"]
    assert ("manual_control", "high") in alarms
    # it never starts the infusion on its own: nothing delivered after the restart
    assert all(float(trend[t]["rate_mg_min"]) == 0.0 for t in trend if t >= RESTART_T_S)
    assert all(r["rate_mg_min"] == 0.0 for r in records if r["kind"] == "command")
    stderr = (folder / "controller.stderr.log").read_text()
    assert "alarm high manual_control raised" in stderr and "--resume-rate" in stderr
