"""The fault study: `hil study faults --quick --jobs 2` end to end through the bus
(rig and controller processes), its report, every expectation of the quick set
passing, and a wrong expectation reported FAIL when the report is rebuilt from
the records."""
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from emulators.faults import FAULT_KINDS
from tools.cli import main
from tools.fault_study import (CONTROLLERS, FAULTS_DIR, PATIENTS, QUICK_FAULTS, build_fault_report,
                               fault_scenario_files, fault_study_scenarios, load_fault_scenario)
from tools.faults_check import check_expectations
from tools.records import read_trend
from tools.scenario import builtin_scenarios, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
LABELS = {"amcnfc": "AMCNFC", "pid": "PID", "event-pid": "event-PID"}


def hil(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def tables(report: str, heading: str) -> dict[str, list[list[str]]]:
    """The tables of a `## heading` section, by the line that introduces each ("Observed:")."""
    lines = report.splitlines()
    start = lines.index(heading)
    found, current = {}, None
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.endswith(":") and not line.startswith("|"):
            current = line[:-1]
            found[current] = []
        elif line.startswith("|") and not line.startswith("|---") and current is not None:
            found[current].append([c.strip() for c in line.strip("|").split("|")])
    return found


# --- the scenarios (no sessions) ---------------------------------------------------------

def test_every_fault_kind_has_a_fault_scenario_with_its_expected_outcome():
    files = fault_scenario_files()
    kinds = set()
    for path in files:
        scenario = load_fault_scenario(path)
        text = path.read_text()
        assert "# Expected:" in text, f"{path.name}: the expected outcome is explained in a comment"
        assert scenario.clock.mode == "lockstep" and scenario.duration_s <= 600
        for event in scenario.events:
            kinds.add(event.kind)
            assert event.expect.record_complete is True
            assert event.t_s >= 300, "the fault hits after an induction (maintenance-like state)"
    assert kinds == set(FAULT_KINDS)
    # not built-ins: `hil scenarios` lists the top folder only
    assert not {p.stem for p in files} & set(builtin_scenarios())
    assert load_scenario(FAULTS_DIR / "occlusion.toml").name == "occlusion"


def test_the_study_runs_each_fault_with_each_controller_on_each_patient():
    files = fault_scenario_files()
    full = fault_study_scenarios()
    assert len(full) == len(files) * len(CONTROLLERS) * len(PATIENTS)
    assert len({s.name for s in full}) == len(full)
    assert {(s.algorithm.name, s.patient.table) for s in full} == {(a, p) for a in CONTROLLERS for p in PATIENTS}
    base = load_fault_scenario(FAULTS_DIR / "occlusion.toml")
    runs = [s for s in full if s.name.startswith("occlusion-")]
    assert len(runs) == 6 and all(s.events == base.events and s.pump == base.pump for s in runs)
    # the controllers meet the fault on equal terms: one algorithm seed per patient
    seeds = {(s.patient.table, s.algorithm.seed) for s in runs}
    assert len(seeds) == len(PATIENTS)
    assert all(s.algorithm.settings for s in runs), "settings written out in full"
    quick = fault_study_scenarios(quick=True)
    assert {s.name[:-len(f"-{s.algorithm.name}-p13")] for s in quick} == set(QUICK_FAULTS)
    assert {s.patient.table for s in quick} == {13} and {s.algorithm.name for s in quick} == set(CONTROLLERS)
    assert {s.name for s in quick} <= {s.name for s in full}


def test_bad_input_is_refused_with_one_line_before_anything_runs(tmp_path, capsys):
    folder = tmp_path / "faults"
    folder.mkdir()
    text = (FAULTS_DIR / "sensor-off.toml").read_text()
    (folder / "no-expect.toml").write_text(text.split("[events.expect]")[0])
    assert main(["study", "faults", "--scenarios", str(folder), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "no-expect.toml" in err and "[events.expect]" in err
    assert main(["study", "faults", "--jobs", "0"]) == 2
    assert main(["study", "faults", "--rebuild"]) == 2
    assert main(["study", "faults", "--scenarios", str(tmp_path / "nowhere")]) == 2
    assert not (tmp_path / "s").exists()


# --- the quick study through the bus -----------------------------------------------------

@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("fault-study") / "quick"
    proc = hil("study", "faults", "--quick", "--jobs", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, proc


def test_every_session_ran_and_has_its_rows_in_the_report(study):
    out, proc = study
    scenarios = fault_study_scenarios(quick=True)
    info = json.loads((out / "study.json").read_text())
    assert info["study"] == "faults" and info["quick"] is True and info["jobs"] == 2
    assert {s["name"]: s["status"] for s in info["sessions"]} == {s.name: "completed" for s in scenarios}
    report = (out / "report.md").read_text()
    assert not (out / "figures").exists()
    for fault in QUICK_FAULTS:
        found = tables(report, f"## {fault}")
        observed, checked = found["Observed"], found["Checked"]
        runs = [s for s in scenarios if s.name.startswith(fault + "-")]
        assert [r[:2] for r in observed[1:]] == [[LABELS[s.algorithm.name], "13"] for s in runs]
        assert [r[:2] for r in checked[1:]] == [[LABELS[s.algorithm.name], "13"] for s in runs]
    assert "study faults: 9 sessions" in proc.stdout


def test_every_expectation_of_the_quick_set_passes(study):
    out, proc = study
    total = 0
    for scenario in fault_study_scenarios(quick=True):
        results = check_expectations(scenario, out / "sessions" / scenario.name)
        failed = [r.line() for r in results if not r.passed]
        assert results and not failed, f"{scenario.name}: " + "\n".join(failed)
        total += len(results)
    report = (out / "report.md").read_text()
    assert f"**{total} of {total} expectations passed, 0 failed.**" in report
    assert "**FAIL**" not in report
    assert f"{total} of {total} expectations passed, 0 failed" in proc.stdout


def test_the_reported_numbers_are_the_records(study):
    out, _ = study
    report = (out / "report.md").read_text()
    rows = {r[0]: r for r in tables(report, "## occlusion")["Observed"][1:]}
    for algorithm in CONTROLLERS:
        trend = read_trend(out / "sessions" / f"occlusion-{algorithm}-p13" / "trend.csv")
        t, bis = trend["t_s"], trend["bis_true"]
        during = (t >= 450) & (t < 480)
        row = rows[LABELS[algorithm]]
        assert row[5] == f"{bis[during].min():.0f}–{bis[during].max():.0f}"
        assert row[2].startswith("pump: alarm occlusion") and row[10].split(", ")[0] == "occlusion"
        events = [json.loads(line) for line in
                  (out / "sessions" / f"occlusion-{algorithm}-p13" / "events.jsonl").read_text().splitlines()]
        raised = next(e["t_s"] for e in events if e.get("alarm") == "OCCLUSION" and e["kind"] == "alarm_raised")
        assert row[3] == f"{raised - 450:g}"
        # the pump stops once the pressure passes its threshold
        assert np.all(trend["rate_mg_min"][(t >= raised + 1) & (t < 480)] == 0)


def test_a_wrong_expectation_is_reported_fail_when_rebuilt_from_the_records(study, tmp_path):
    out, _ = study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # rebuilding untouched records gives the same report, byte for byte
    build_fault_report(copy)
    assert (copy / "report.md").read_bytes() == (out / "report.md").read_bytes()
    path = copy / "sessions" / "occlusion-pid-p13" / "scenario.toml"
    text = path.read_text()
    wrong = re.sub(r"^within_s = [0-9.]+$", "within_s = 1.0", text, flags=re.M)          # the pump needs ~10 s
    wrong = wrong.replace('pump_state = "stopped"', 'pump_state = "infusing"')
    assert wrong != text and parse_scenario(wrong).events[0].expect.within_s == 1.0
    path.write_text(wrong)
    proc = hil("study", "faults", "--rebuild", "--out", str(copy))
    assert proc.returncode == 0, proc.stderr           # a study reports; --strict makes it an error
    assert "2 failed" in proc.stdout and "FAIL occlusion-pid-p13: within_s" in proc.stdout
    report = (copy / "report.md").read_text()
    checked = {r[0]: r for r in tables(report, "## occlusion")["Checked"]}
    header = checked["controller"]
    pid = dict(zip(header, checked["PID"]))
    assert pid["within"].startswith("**FAIL**: observed") and pid["pump"].startswith("**FAIL**: observed stopped")
    assert pid["detected by"] == pid["decision"] == pid["alarms"] == pid["recovery"] == "PASS"
    assert all(c == "PASS" for c in checked["AMCNFC"][2:])
    assert "- occlusion-pid-p13: e0 occlusion: within_s expected 1" in report
    passed = int(re.search(r"\*\*(\d+) of (\d+) expectations passed, 2 failed", report).group(1))
    total = int(re.search(r"\*\*(\d+) of (\d+) expectations passed", report).group(2))
    assert passed == total - 2
    assert hil("study", "faults", "--rebuild", "--strict", "--out", str(copy)).returncode == 1
