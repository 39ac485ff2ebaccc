"""Sessions end to end through the processes, and the in-process runner beside them."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import can
import pytest

from tools.cli import main
from tools.inprocess import run_inprocess
from tools.records import alarm_episodes, read_trend
from tools.report import build_session_report
from tools.scenario import parse_scenario, scenario_to_toml
from tools.session import run_session

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def short_scenario(face: str, bis_mode: str = "binary", seconds: int = 300, extra: str = "") -> object:
    return parse_scenario(f"""
name = "short-{face}-{bis_mode}"
seed = 11
phase = "induction"
induction_s = {seconds}
[patient]
table = 9
[noise]
enabled = true
[algorithm]
name = "amcnfc"
[pump]
face = "{face}"
[bis]
mode = "{bis_mode}"
{extra}
""")


@pytest.mark.parametrize("face, bis_mode", [("can", "binary"), ("serial", "ascii")])
def test_a_short_session_leaves_a_complete_record(tmp_path, face, bis_mode):
    scenario = short_scenario(face, bis_mode)
    result = run_session(scenario, tmp_path / "s")
    assert result.ok, result.problems
    out = result.out_dir
    assert parse_scenario((out / "scenario.toml").read_text()) == scenario   # as run
    trend = read_trend(out / "trend.csv")
    assert list(trend["t_s"]) == list(range(300))
    for column in ("bis_true", "bis_measured", "rate_mg_min"):
        assert column in trend
    assert trend["rate_mg_min"].max() > 10 and trend["bis_true"][-1] < trend["bis_true"][0] - 20
    assert not any(trend["alarms"]), set(trend["alarms"])   # no setpoint refused, no alarm
    log = [json.loads(line) for line in (out / "controller.jsonl").read_text().splitlines()]
    kinds = {entry["kind"] for entry in log}
    assert {"sample", "decision", "command"} <= kinds
    samples = [e for e in log if e["kind"] == "sample"]
    assert len(samples) == (300 if bis_mode == "binary" else 60)   # every 1 s / every 5 s
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"induction"}
    assert {"IAE", "MDPE", "MDAPE", "WOBBLE", "TV", "Q"} <= set(metrics["induction"])
    assert metrics["induction"]["Q"] == pytest.approx(trend["rate_mg_min"].sum() / 60, rel=1e-6)
    assert (out / "session.png").read_bytes()[:8] == PNG_SIGNATURE
    # the session's report: its figures of merit and its operator alarms, one row per episode
    report = (out / "report.md").read_text()
    assert report.startswith(f"# Session {scenario.name}") and "- Status: completed" in report
    assert "| induction |" in report and "](session.png)" in report
    alarms = report[report.index("## Operator alarms"):]
    episodes = alarm_episodes(out / "controller.jsonl")
    if episodes:
        rows = [line for line in alarms.splitlines() if line.startswith("| ") and not line.startswith("| alarm ")]
        assert [r.split(" | ")[0][2:] for r in rows] == [e.name for e in episodes]
    else:
        assert "No operator alarms" in alarms
    if face == "can":
        frames = list(can.LogReader(str(out / "can.log")))
        ids = {m.arbitration_id for m in frames}
        assert {0x080, 0x190, 0x210, 0x701} <= ids        # SYNC, TPDO1, RPDO1, controller heartbeat
        assert len([m for m in frames if m.arbitration_id == 0x080]) == 300
    else:
        assert not (out / "can.log").exists()
        assert (out / "pump-serial.bin").stat().st_size > 0


@pytest.mark.parametrize("face", ["can", "serial"])
def test_bus_session_and_in_process_run_give_the_same_trajectory(tmp_path, face):
    scenario = short_scenario(face, seconds=400)
    result = run_session(scenario, tmp_path / "s", plots=False)
    assert result.ok, result.problems
    bus = read_trend(tmp_path / "s" / "trend.csv")
    local = run_inprocess(scenario)
    assert len(local) == len(bus["t_s"]) == 400
    for k, row in enumerate(local):
        # the trend file keeps 6 significant digits
        assert bus["bis_true"][k] == pytest.approx(row["bis_true"], abs=1e-3), k
        assert bus["rate_mg_min"][k] == pytest.approx(row["rate_mg_min"], abs=1e-3), k


def test_interrupted_session_still_leaves_a_readable_record(tmp_path):
    path = tmp_path / "slow.toml"
    path.write_text("""
name = "slow"
seed = 1
phase = "induction"
induction_s = 600
[patient]
table = 13
[clock]
mode = "realtime"
speed = 20
""")
    out = tmp_path / "session"
    # SIGINT back to its default in the child: a test run started in the background (`make test &`)
    # inherits it ignored, and Python then never turns it into KeyboardInterrupt.
    process = subprocess.Popen([sys.executable, "-m", "tools.cli", "session", str(path), "--out", str(out),
                                "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        trend = out / "trend.csv"
        if trend.exists() and len(trend.read_text().splitlines()) > 40:
            break
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    stdout, _ = process.communicate(timeout=60)
    assert process.returncode == 1 and "interrupted" in stdout
    rows = read_trend(out / "trend.csv")
    assert 40 <= len(rows["t_s"]) < 600
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert events[-1]["kind"] == "session_end" and events[-1]["status"] == "interrupted"
    assert json.loads((out / "metrics.json").read_text())["induction"]["N_SAMPLES"] == len(rows["t_s"])


def test_hil_session_refuses_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[pump]\nface = "usb"\n')
    out = subprocess.run([sys.executable, "-m", "tools.cli", "session", str(bad)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "pump.face" in out.stderr


def _alarm(t_s, name, state, priority, text):
    return json.dumps({"kind": "alarm", "name": name, "priority": priority, "state": state,
                       "t_s": t_s, "wall_s": 1.7e9 + t_s, "text": text}) + "\n"


def test_the_session_report_lists_each_operator_alarm_episode(tmp_path):
    scenario = short_scenario("can", seconds=120)
    folder = tmp_path / "session"
    folder.mkdir()
    (folder / "scenario.toml").write_text(scenario_to_toml(scenario))
    (folder / "trend.csv").write_text("t_s,phase,bis_true,bis_measured,rate_mg_min\n"
                                      + "".join(f"{t},induction,{90 - t / 4:g},{90 - t / 4:g},20\n"
                                                for t in range(120)))
    (folder / "events.jsonl").write_text(json.dumps({"kind": "session_end", "status": "completed",
                                                     "wall_s": 3.2, "problems": []}) + "\n")
    log = folder / "controller.jsonl"
    log.write_text(json.dumps({"kind": "controller_start", "t_s": 0.0}) + "\n")
    report = build_session_report(folder).read_text()
    assert "No operator alarms (controller.jsonl has no `alarm` record)." in report
    assert "- Status: completed, 3.2 s wall." in report and "| induction |" in report
    log.write_text(log.read_text()
                   + _alarm(30.0, "bis_lost", "raised", "high", "no valid BIS for 15 s: rate held")
                   + _alarm(31.0, "sqi_low", "cleared", "low", "a clear without a raise")
                   + _alarm(45.5, "bis_lost", "cleared", "high", "cleared")
                   + _alarm(60.0, "syringe_near_empty", "raised", "low", "5 ml | left")
                   + _alarm(70.0, "bis_lost", "raised", "high", "no valid BIS again")
                   + _alarm(80.0, "bis_lost", "cleared", "high", "cleared")
                   + '{"kind": "alarm", "name": "pump_lost", "priority": "hi')    # cut mid-line
    # `hil report SESSION_DIR` rebuilds it
    assert main(["report", str(folder)]) == 0
    report = (folder / "report.md").read_text()
    section = report[report.index("## Operator alarms"):]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|") and not line.startswith("|---")]
    assert rows == [
        ["alarm", "priority", "raised at s", "cleared at s", "duration s", "text"],
        ["bis_lost", "high", "30", "45.5", "15.5", "no valid BIS for 15 s: rate held"],
        ["syringe_near_empty", "low", "60", "still active at end", "≥ 60 (to the end)", "5 ml / left"],
        ["bis_lost", "high", "70", "80", "10", "no valid BIS again"],
    ]
    log.unlink()
    assert "No controller.jsonl" in build_session_report(folder).read_text()
