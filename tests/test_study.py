"""The paper's study: `hil study paper --quick --jobs 2` end to end through the bus
(rig and controller processes, CAN pump, binary BIS), and `hil report DIR`
rebuilding report.md from the records alone."""
import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tools import metrics
from tools.cli import main
from tools.scenario import parse_scenario
from tools.records import AlarmEpisode, alarm_episodes
from tools.report import build_report, operator_alarms_section
from tools.study import paper_study_scenarios, run_study

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
LABELS = ("AMCNFC", "PID", "event-based PID")
# The paper's Table 2 as MODEL.md transcribes it: each controller's published
# figures must stand beside our rows.
PUBLISHED = {
    "AMCNFC": ("2918.9", "2215.9", "0.3 ± 0.09", "0.1 ± 0.05", "13.8 ± 3.88", "120.67 ± 24.38"),
    "PID": ("3499", "0.46 ± 1.16", "1.21 ± 1.33", "1.21 ± 0.56", "60.97 ± 2.53", "317.71 ± 51.84"),
    "event-based PID": ("3932", "0.61 ± 0.51", "1.44 ± 0.71", "2.34 ± 0.95", "4.3 ± 0.74",
                        "308.12 ± 50.25"),
}


def hil(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "quick"
    proc = hil("study", "paper", "--quick", "--jobs", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, proc


def table(report: str, title: str) -> list[list[str]]:
    """The rows (cells) of the markdown table under the heading `title`."""
    lines = report.splitlines()
    start = lines.index(title)
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("### ") or line.startswith("## "):
            break
        if line.startswith("|") and not line.startswith("|---"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def section(report: str, heading: str) -> str:
    start = report.index(heading)
    end = report.find("\n## ", start + len(heading))
    return report[start:] if end < 0 else report[start:end]


def test_every_session_ran_through_the_bus_and_left_its_record(study):
    out, proc = study
    scenarios = paper_study_scenarios(quick=True)
    assert len(scenarios) == 24
    info = json.loads((out / "study.json").read_text())
    assert info["runner"] == "bus" and info["jobs"] == 2 and info["quick"] is True
    assert info["start"] and info["end"] and info["wall_s"] > 0 and info["machine"]["cpus"]
    statuses = {s["name"]: s["status"] for s in info["sessions"]}
    assert statuses == {s.name: "completed" for s in scenarios}
    for scenario in scenarios:
        folder = out / "sessions" / scenario.name
        assert parse_scenario((folder / "scenario.toml").read_text()) == scenario
        with open(folder / "trend.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == scenario.duration_s
        # through the processes and the wire: the CAN traffic and the controller's own log
        assert (folder / "can.log").stat().st_size > 0
        kinds = {json.loads(line)["kind"] for line in (folder / "controller.jsonl").read_text().splitlines()}
        assert {"controller_start", "command"} <= kinds
    # stderr is not a terminal here: the progress is plain lines, no carriage returns
    assert "\r" not in proc.stderr
    assert "24/24 done, 0 failed" in proc.stderr
    assert "report:" in proc.stdout


def test_report_has_table2_with_a_row_per_controller_beside_the_papers(study):
    out, _ = study
    report = (out / "report.md").read_text()
    assert any(line.startswith("## Table 2") for line in report.splitlines())
    for title in ("### Induction, without noise", "### Induction, with noise",
                  "### Maintenance, without noise", "### Maintenance, with noise"):
        rows = table(section(report, "## Table 2"), title)
        for label in LABELS:
            mine = [r for r in rows if r[0] == label]
            stats = [r[1] for r in mine]
            assert any(s.startswith("mean ± std") for s in stats), (title, label)
            assert "worst case" in stats and "nominal patient 13" in stats
            published = [r for r in mine if r[1].startswith("*published")]
            assert len(published) == 1
            for figure in PUBLISHED[label]:
                assert figure in " | ".join(published[0]), (title, label, figure)
            # the published row sits right after our rows for the same controller
            assert rows.index(published[0]) == rows.index(mine[0]) + 3
    # the induction set, and a findings paragraph built from the numbers
    assert "## The induction set" in report
    for metric in ("TT (s)", "BIS_NADIR", "ST10 (s)", "ST20 (s)", "US (BIS)"):
        assert metric in report
    findings = section(report, "## Where the results agree")
    assert "against the paper's" in findings and "**In short.**" in findings
    assert "## Known differences of setup" in report and "12.1" in report


def test_report_figures_exist_and_are_valid_pngs(study):
    out, _ = study
    from matplotlib.image import imread
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    # 3 controllers x 2 phases x 2 noise settings x (BIS, rate), and the stimulation profile
    assert len(links) == 25 and len(set(links)) == 25
    assert "figures/stimulation-profile.png" in links
    for link in links:
        assert not Path(link).is_absolute()
        path = out / link
        data = path.read_bytes()
        assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
        image = imread(path)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300


def test_a_report_number_matches_an_independent_recomputation(study):
    out, _ = study
    report = (out / "report.md").read_text()
    with open(out / "sessions" / "induction-clean-amcnfc-p13" / "trend.csv", newline="") as f:
        bis = np.array([float(r["bis_measured"]) for r in csv.DictReader(f) if r["phase"] == "induction"])
    iae = float(np.sum(np.abs(50.0 - bis)))          # 1 s samples
    mdape = float(np.median(np.abs((bis - 50.0) / 50.0 * 100.0)))
    assert metrics.iae(bis, 50.0, 1.0) == pytest.approx(iae)
    rows = table(section(report, "## Table 2"), "### Induction, without noise")
    nominal = next(r for r in rows if r[:2] == ["AMCNFC", "nominal patient 13"])
    assert float(nominal[2]) == pytest.approx(iae, abs=0.5)      # IAE, printed to 1 BIS*s
    assert float(nominal[4]) == pytest.approx(mdape, abs=0.005)  # MDAPE, printed to 0.01 %
    # and the same IAE, rounded, in the findings' sentence on the nominal patient
    assert f"and {iae:.0f} for the nominal patient" in report


def test_hil_report_rebuilds_the_same_report_from_the_records_alone(study, tmp_path):
    out, _ = study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    original = (copy / "report.md").read_bytes()
    shutil.rmtree(copy / "figures")
    # metrics.json is not read: wrong numbers in it change nothing
    for path in (copy / "sessions").glob("*/metrics.json"):
        path.write_text(json.dumps({"induction": {"IAE": -1.0}, "maintenance": {"IAE": -1.0}}))
    assert main(["report", str(copy)]) == 0
    assert (copy / "report.md").read_bytes() == original
    assert len(list((copy / "figures").glob("*.png"))) == 25


def test_missing_trends_and_broken_loops_are_reported_not_dropped(study, tmp_path):
    out, _ = study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "sessions" / "induction-clean-pid-p09" / "trend.csv").unlink()
    # a pump that refused a setpoint at t = 30 s and then delivered the same rate to the end
    stuck = copy / "sessions" / "induction-noise-amcnfc-p09"
    with open(stuck / "events.jsonl", "a") as f:
        f.write(json.dumps({"t_s": 30.0, "kind": "can_setpoint_refused", "source": "pump-can",
                            "reason": "outside 0 or [10, 120000] x 0.01 ml/h", "setpoint_raw": 6}) + "\n")
    with open(stuck / "trend.csv", newline="") as f:
        rows = list(csv.reader(f))
    rate = rows[0].index("rate_mg_min")
    for row in rows[1:]:
        if float(row[0]) >= 30:
            row[rate] = "0"
    with open(stuck / "trend.csv", "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)

    build_report(copy, draw=False)  # the text only (the drawing is tested above)
    report = (copy / "report.md").read_text()
    assert "**1 session(s) did not complete**" in report
    assert "`induction-clean-pid-p09`: incomplete record (no trend.csv)" in report
    rows = table(section(report, "## Table 2"), "### Induction, without noise")
    assert ["PID", "mean ± std, patients 1-12 (n = 0)"] == next(r for r in rows if r[0] == "PID")[:2]
    assert "| induction-clean-pid-p09 | incomplete record |" in report
    # the broken loop: listed, marked in its table, and named first in the findings
    faults = section(report, "## Faults in completed sessions")
    assert ("| induction-noise-amcnfc-p09 | 1 | 30 | can_setpoint_refused: outside 0 or [10, 120000] "
            "x 0.01 ml/h | stuck at 0.00 mg/min for the last 90 s* |") in faults
    rows = table(section(report, "## Table 2"), "### Induction, with noise")
    assert next(r for r in rows if r[0] == "AMCNFC")[1] == "mean ± std, patients 1-12 (n = 1; 1 stuck*)"
    assert "AMCNFC in induction with noise: patient 9" in section(report, "## Where the results")


def _alarm(t_s, name, state, priority="high"):
    return json.dumps({"kind": "alarm", "name": name, "priority": priority, "state": state, "t_s": t_s,
                       "wall_s": 0.0, "text": f"{name} {state}"}) + "\n"


def test_the_report_counts_operator_alarms_per_session_and_study_wide(study, tmp_path):
    out, _ = study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    sessions = copy / "sessions"
    with open(sessions / "induction-clean-pid-p09" / "controller.jsonl", "a") as f:
        f.write(_alarm(10.0, "bis_lost", "raised") + _alarm(20.0, "bis_lost", "cleared")
                + _alarm(30.0, "bis_lost", "raised") + _alarm(40.0, "sqi_low", "raised", "low"))
    with open(sessions / "maintenance-noise-amcnfc-p13" / "controller.jsonl", "a") as f:
        f.write(_alarm(50.0, "pump_lost", "raised", "medium") + _alarm(55.0, "pump_lost", "cleared", "medium"))
    (sessions / "induction-noise-pid-p13" / "controller.jsonl").unlink()
    build_report(copy, draw=False)
    report = section((copy / "report.md").read_text(), "## Operator alarms")
    names = sorted(p.name for p in sessions.iterdir())
    episodes = {n: alarm_episodes(sessions / n / "controller.jsonl") for n in names
                if (sessions / n / "controller.jsonl").exists()}
    rows = table(report, "Alarms by session:")
    header = rows[0]
    body = {r[0]: dict(zip(header, r)) for r in rows[1:rows.index(["alarm", "priority", "raised", "sessions",
                                                                   "still active at end"])]}
    assert set(body) == set(names)
    assert body["induction-noise-pid-p13"]["raised"] == "no controller.jsonl"
    for name, found in episodes.items():
        for priority in ("high", "medium", "low"):
            assert int(body[name][priority]) == sum(e.priority == priority for e in found), name
        assert body[name]["raised"] == (str(len(found)) if found else "no operator alarms")
        assert int(body[name]["still active at end"]) == sum(e.cleared_t_s is None for e in found)
    injected = [e for e in episodes["induction-clean-pid-p09"] if e.text.endswith("raised")]
    assert [(e.name, e.raised_t_s, e.cleared_t_s) for e in injected] == [
        ("bis_lost", 10.0, 20.0), ("bis_lost", 30.0, None), ("sqi_low", 40.0, None)]
    wide_rows = table(report, "Alarms study-wide:")
    start = wide_rows.index(["alarm", "priority", "raised", "sessions", "still active at end"])
    wide = {r[0]: r for r in wide_rows[start + 1:]}
    every = [e for found in episodes.values() for e in found]
    assert set(wide) == {e.name for e in every}
    for alarm, row in wide.items():
        assert int(row[2]) == sum(e.name == alarm for e in every)
        assert int(row[3]) == sum(any(e.name == alarm for e in found) for found in episodes.values())
    assert wide["pump_lost"][1] == "medium" and wide["sqi_low"][1] == "low"


def test_a_study_without_operator_alarms_says_so():
    lines = operator_alarms_section([("a", [], False), ("b", [], True), ("c", None, False)])
    text = "\n".join(lines)
    assert lines[0] == "## Operator alarms"
    assert "**No operator alarms** in any of the 2 sessions with a controller.jsonl" in text
    assert "1 without one: c" in text and "| session |" not in text
    # a priority the controller may add later gets its own column; baselines their own count
    lines = operator_alarms_section([("a", [AlarmEpisode("x", "urgent", 1.0, None, "")], False),
                                     ("b", [AlarmEpisode("x", "high", 2.0, 3.0, "")], True)])
    rows = table("\n".join(lines), "Alarms by session:")
    assert rows[0] == ["session", "high", "medium", "low", "urgent", "raised", "still active at end"]
    assert rows[1] == ["a", "0", "0", "0", "1", "1", "1"]
    assert rows[2] == ["b (baseline)", "1", "0", "0", "0", "1", "0"]
    assert rows[3] == ["alarm", "priority", "raised in fault sessions", "raised in baselines", "sessions",
                       "still active at end"]
    assert rows[4] == ["x", "high, urgent", "1", "1", "2", "1"]


def test_a_failing_session_is_recorded_as_failed(tmp_path, monkeypatch):
    """run_study keeps going when a session breaks, and says so in study.json and the report."""
    import tools.study as study_module
    scenarios = [s for s in paper_study_scenarios(quick=True)
                 if s.phase == "induction" and not s.noise.enabled and s.algorithm.name == "amcnfc"]
    broken = scenarios[0].name

    def runner(scenario, out_dir, wall_limit_s=None, plots=True):
        if scenario.name == broken:
            raise RuntimeError("the rig would not start")
        return study_module.run_inprocess_session(scenario, out_dir, plots=False)

    monkeypatch.setattr(study_module, "_runner", lambda name: runner)
    result = run_study(scenarios, tmp_path / "s", jobs=2, progress=False)
    assert [e["name"] for e in result.failed] == [broken]
    entry = next(e for e in json.loads((tmp_path / "s" / "study.json").read_text())["sessions"]
                 if e["name"] == broken)
    assert entry["status"] == "failed" and "the rig would not start" in entry["problems"][0]
    report = result.report.read_text()
    assert f"`{broken}`: failed (the session raised RuntimeError: the rig would not start)" in report


def test_study_design():
    full = paper_study_scenarios()
    assert len(full) == 13 * 2 * 2 * 3 and len({s.name for s in full}) == len(full)
    assert paper_study_scenarios() == full                      # deterministic
    by_name = {s.name: s for s in full}
    s = by_name["induction-noise-amcnfc-p09"]
    assert (s.patient.table, s.phase, s.noise.enabled, s.algorithm.name) == (9, "induction", True, "amcnfc")
    assert s.duration_s == 900 and s.disturbance == "none"
    m = by_name["maintenance-clean-pid-p13"]
    assert (m.induction_s, m.maintenance_s, m.disturbance) == (900, 3600, "realistic")
    assert [w.scored for w in m.windows()] == [False, True]
    for s in full:
        assert (s.pump.face, s.bis.mode, s.clock.mode) == ("can", "binary", "lockstep")
        assert s.pump.swap_below_ml > 0  # a 75 min session needs more than one syringe
    # a patient's noise and AMCNFC start are the same for every controller and phase
    p3 = [s for s in full if s.patient.table == 3]
    assert len({s.noise.seed for s in p3}) == 1 and len({s.algorithm.seed for s in p3}) == 1
    assert len({s.noise.seed for s in full}) == 13
    quick = paper_study_scenarios(quick=True)
    assert len(quick) == 24 and {s.patient.table for s in quick} == {9, 13}
    assert all(q.duration_s < 900 for q in quick)


def test_cli_mistakes_are_refused(tmp_path, capsys):
    assert main(["study", "paper", "--jobs", "0", "--out", str(tmp_path / "x")]) == 2
    assert "--jobs must be at least 1" in capsys.readouterr().err
    (tmp_path / "done").mkdir()
    (tmp_path / "done" / "study.json").write_text("{}")
    assert main(["study", "paper", "--out", str(tmp_path / "done")]) == 2
    assert "already holds a study" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "no such folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["study"])  # a study must be named (paper; faults to come)
