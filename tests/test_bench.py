"""hil bench: the figures' arithmetic, the rig's tick log, and one small run of everything.

No timing is asserted (the machine is shared): only that each figure is
measured, is a number, and comes from the records as documented.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import subprocess
import sys

import pytest

from tools import bench, cmd_bench

REQUIRED_KEYS = ("patient_us_per_step", "population_patient_s_per_s", "lockstep_can_sim_s_per_s",
                 "lockstep_serial_sim_s_per_s", "inprocess_sim_s_per_s", "realtime_latency_p99_ms",
                 "realtime_jitter_p99_ms", "rig_peak_rss_mb", "controller_peak_rss_mb")


def tick(k, start, bis=None, command=None):
    return {"k": k, "start_wall_s": start, "bis_wall_s": bis, "command_wall_s": command}


def test_percentiles_are_nearest_rank_in_ms():
    values = [i / 1000 for i in range(1, 101)]          # 1 .. 100 ms
    figures = bench.percentiles_ms(values)
    assert figures["p50"] == pytest.approx(50.0)
    assert figures["p99"] == pytest.approx(99.0)
    assert figures["max"] == pytest.approx(100.0)
    assert figures["count"] == 100
    assert bench.percentiles_ms([]) is None


def test_realtime_figures_measure_from_the_ideal_tick_times_in_steady_state():
    # speed 2: ticks every 0.5 s from tick 0's start; the controller's first command is at tick 2
    t0 = 1000.0
    ticks = [tick(0, t0), tick(1, t0 + 0.5, t0 + 0.5001),
             tick(2, t0 + 1.0, t0 + 1.0001, t0 + 1.0901),                   # first cycle: 90 ms, left out
             tick(3, t0 + 1.5 + 0.002, t0 + 1.502 + 0.0001, t0 + 1.502 + 0.0041),   # 2 ms late, 4 ms latency
             tick(4, t0 + 2.0 + 0.001, t0 + 2.001 + 0.0001, t0 + 2.001 + 0.0061)]   # 1 ms late, 6 ms latency
    controller = {"sample": [t0 + 1.5031, t0 + 2.0021], "decision": [t0 + 1.5041, t0 + 2.0032]}
    figures = bench.realtime_figures(ticks, speed=2.0, controller=controller)
    assert figures["closed_loop_ticks"] == 2
    assert figures["first_cycle_latency_ms"] == pytest.approx(90.0, abs=1e-6)
    # period jitter: tick 3 came 0.502 s after tick 2, tick 4 0.499 s after tick 3
    assert figures["jitter_ms"]["max"] == pytest.approx(2.0, abs=1e-6)
    assert figures["jitter_ms"]["p50"] == pytest.approx(1.0, abs=1e-6)
    assert sorted(figures["values"]["jitter"]) == pytest.approx([0.001, 0.002], abs=1e-9)
    # lateness: 2 ms and 1 ms behind tick 0 + k Ts / speed
    assert figures["lateness_ms"]["max"] == pytest.approx(2.0, abs=1e-6)
    assert figures["lateness_ms"]["p50"] == pytest.approx(1.0, abs=1e-6)
    assert figures["latency_ms"]["max"] == pytest.approx(6.0, abs=1e-6)
    assert figures["latency_ms"]["p50"] == pytest.approx(4.0, abs=1e-6)
    # the controller's records are matched to the tick by wall time
    assert figures["bis_to_controller_sample_ms"]["p50"] == pytest.approx(1.0, abs=1e-6)
    assert figures["bis_to_decision_ms"]["max"] == pytest.approx(2.1, abs=1e-6)


def test_realtime_figures_without_a_closed_loop_say_so():
    figures = bench.realtime_figures([tick(0, 5.0), tick(1, 6.0, 6.001)], speed=1.0)
    assert figures["latency_ms"] is None and figures["jitter_ms"] is None


def test_study_projection_adds_the_overhead_and_is_bounded_by_the_cores():
    lockstep = {"loop_sim_s_per_s": {"median": 1000.0}, "overhead_s": {"median": 2.0},
                "cores_busy": {"median": 1.5}}
    projection = bench.project_study(lockstep, jobs=2, cores=2)
    durations, _ = bench.study_sessions()
    one_job = sum(2.0 + d / 1000.0 for d in durations)
    assert projection["sessions"] == len(durations) == 156
    assert projection["one_job_s"] == pytest.approx(one_job)
    # two sessions of 1.5 cores each do not fit on 2 cores: 2 / 1.5 faster, not 2
    assert projection["wall_s"] == pytest.approx(one_job / (2 / 1.5))


def test_tick_log_needs_a_record_folder(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tools.cli", "rig", "--tick-log", "--duration", "5"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--tick-log" in out.stderr


TINY = bench.BenchPlan(patient_repeats=2, patient_steps=300, peer="skip", lockstep_repeats=1, lockstep_s=40.0,
                       inprocess_repeats=1, realtime=(("can", 10.0, 60.0),), realtime_repeats=1,
                       memory_faces=("can",), memory_s=60.0, headline_speed=10.0, floor=(0.05, 20, 1.0))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("bench")
    args = argparse.Namespace(quick=True, json=True, keep=str(work), plan=TINY)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert cmd_bench.run(args) == 0
    return json.loads(out.getvalue()), work


def test_bench_json_has_every_required_figure_as_a_number(tiny_run):
    figures, _ = tiny_run
    for key in REQUIRED_KEYS:
        assert isinstance(figures[key], (int, float)) and not isinstance(figures[key], bool), key
        assert math.isfinite(figures[key]) and figures[key] > 0, key
    assert "peer_us_per_step" not in figures          # skipped: no figure, and the reason is given
    assert figures["details"]["peer"]["reason"]
    details = figures["details"]
    assert details["lockstep"]["can"]["instants"] == 0     # no timer of the controller between ticks
    assert details["lockstep"]["serial"]["runs"][0]["sim_s"] == 40.0


def test_the_machines_floor_is_measured_beside_the_rig(tiny_run):
    floor = tiny_run[0]["details"]["floor"]
    assert floor["jitter_ms"]["count"] == 19                # 20 ticks: 19 periods
    assert 0 <= floor["jitter_ms"]["p50"] <= floor["jitter_ms"]["max"]
    assert floor["stalls_per_s"] >= 0 and floor["spin_s"] == 1.0


def test_the_tick_log_and_the_figures_agree(tiny_run):
    figures, work = tiny_run
    ticks = bench.read_ticks(work / "realtime-can-x10-0" / "ticks.csv")
    assert [row["k"] for row in ticks] == list(range(60))
    closed = [row for row in ticks if row["command_wall_s"] is not None]
    assert closed, "no command reached the pump in the realtime run"
    # the command of a tick answers that tick's BIS frame, and (but for a stall of a loaded
    # host: realtime does not wait) within the tick
    assert all(row["bis_wall_s"] <= row["command_wall_s"] for row in closed[1:])
    within = [row["command_wall_s"] < row["start_wall_s"] + 0.1 for row in closed[1:]]
    assert sum(within) >= 0.9 * len(within), f"{len(within) - sum(within)} of {len(within)} commands late"
    run = figures["details"]["realtime"][0]
    assert figures["realtime_latency_p99_ms"] == run["latency_pooled_ms"]["p99"] <= run["latency_pooled_ms"]["max"]
    assert run["latency_pooled_ms"]["count"] == sum(r["latency_ms"]["count"] for r in run["runs"])
    # a lockstep session's loop is at least as fast as the whole session with its start-up
    lockstep = figures["details"]["lockstep"]["can"]
    assert figures["lockstep_can_sim_s_per_s"] > lockstep["session_sim_s_per_s"]["median"]


def test_bench_text_report_names_every_part(tiny_run):
    figures, _ = tiny_run
    text = "\n".join(cmd_bench.report_lines(figures["details"]))
    for words in ("patient model, one patient", "peer: not available", "lockstep session, can pump",
                  "lockstep session, serial pump", "paper study", "in-process runner", "realtime, can pump, speed 10",
                  "tick period jitter", "tick lateness", "the machine's floor", "control latency", "peak memory"):
        assert words in text, words


def test_peer_is_reported_unavailable_when_its_venv_cannot_be_made(tmp_path):
    result = bench.bench_peer(create=False, venv=tmp_path / "no-venv")
    assert result["available"] is False and "no peer environment" in result["reason"]
