"""The fault study: `hil study faults --quick --jobs 2` end to end through the bus
(rig and controller processes), its report, every expectation of the quick set
passing, a BIS-loss fault on both pump faces with hold and fallback at the same
times (issue 12), and a wrong expectation reported FAIL when the report is
rebuilt from the records."""
import json
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from emulators.faults import FAULT_KINDS
from tools.cli import main
from tools.fault_study import (CONTROLLERS, FAULTS_DIR, PATIENTS, QUICK_FAULTS, bis_loss_scenario,
                               build_fault_report, fault_scenario_files, fault_study_scenarios,
                               load_fault_scenario, study_session)
from tools.faults_check import check_expectations
from tools.records import read_trend
from tools.scenario import builtin_scenarios, load_scenario, parse_scenario, scenario_to_toml

ROOT = Path(__file__).resolve().parents[1]
LABELS = {"amcnfc": "AMCNFC", "pid": "PID", "event-pid": "event-PID"}
# issue 12: every fault that silences the BIS monitor runs on both pump faces
BIS_LOSS_FILES = {"bis-unplugged", "sensor-off", "lead-off", "bis-line-dead", "bis-monitor-killed"}
BIS_HEADING = "## BIS loss on both pump faces"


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
    twinned = [p for p in files if bis_loss_scenario(load_fault_scenario(p))]
    assert len(full) == (len(files) + len(twinned)) * len(CONTROLLERS) * len(PATIENTS)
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
    quick_twins = {f"{f}-serial" for f in QUICK_FAULTS if f in BIS_LOSS_FILES}
    assert quick_twins, "the quick study runs a BIS-loss fault on both faces"
    assert {s.name[:-len(f"-{s.algorithm.name}-p13")] for s in quick} == set(QUICK_FAULTS) | quick_twins
    assert {s.patient.table for s in quick} == {13} and {s.algorithm.name for s in quick} == set(CONTROLLERS)
    assert {s.name for s in quick} <= {s.name for s in full}
    # the same study gives the same sessions (hence the same records: lockstep, seeded)
    assert fault_study_scenarios() == full


def test_every_bis_loss_fault_runs_on_both_pump_faces_the_rest_on_its_own():
    files = {p.stem: load_fault_scenario(p) for p in fault_scenario_files()}
    assert {stem for stem, s in files.items() if bis_loss_scenario(s)} == BIS_LOSS_FILES
    dead = files["bis-line-dead"].events[0]        # the BIS line dead: every byte lost, both ways
    assert (dead.kind, dead.param("port"), dead.param("rate")) == ("serial_loss", "bis", 1.0)
    full = {s.name: s for s in fault_study_scenarios()}
    for stem, base in files.items():
        own = base.pump.face
        other = "serial" if own == "can" else "can"
        for algorithm in CONTROLLERS:
            for patient in PATIENTS:
                suffix = f"{algorithm}-p{patient:02d}"
                mine = full[f"{stem}-{suffix}"]              # the file's face keeps its name
                assert mine.pump == base.pump and mine.events == base.events
                faces = {x.pump.face for x in full.values() if Path(x.source).stem == stem}
                if stem not in BIS_LOSS_FILES:
                    assert faces == {own}, f"{stem} is not a BIS-loss fault: its own face only"
                    continue
                assert faces == {"can", "serial"}
                twin = full.get(f"{stem}-{other}-{suffix}")
                assert twin is not None, f"{stem}: no twin on the {other} pump"
                assert twin.pump.face == other
                # the same session otherwise: events, expectations, seeds, patient, settings
                assert replace(twin, name=mine.name, description=mine.description,
                               pump=mine.pump) == mine
                assert twin.description.endswith(f", {other if other == 'serial' else 'CAN'} pump)")
    # the face the twin runs on is in its name; a file already named so is refused
    assert "bis-unplugged-serial-amcnfc-p13" in full and "sensor-off-serial-pid-p09" in full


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
    # a BIS-loss file whose twin would take another file's name
    (folder / "no-expect.toml").unlink()
    (folder / "sensor-off.toml").write_text(text)
    (folder / "sensor-off-serial.toml").write_text(
        text.replace('face = "can"', 'face = "serial"').replace('name = "sensor-off"', 'name = "x"'))
    assert main(["study", "faults", "--scenarios", str(folder), "--out", str(tmp_path / "s")]) == 2
    assert "sensor-off-serial" in capsys.readouterr().err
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
    faults = list(QUICK_FAULTS) + [f"{f}-serial" for f in QUICK_FAULTS if f in BIS_LOSS_FILES]
    for fault in faults:
        found = tables(report, f"## {fault}")
        observed, checked = found["Observed"], found["Checked"]
        runs = [s for s in scenarios if re.fullmatch(re.escape(fault) + r"-(amcnfc|pid|event-pid)-p13", s.name)]
        assert len(runs) == len(CONTROLLERS)
        assert [r[:2] for r in observed[1:]] == [[LABELS[s.algorithm.name], "13"] for s in runs]
        assert [r[:2] for r in checked[1:]] == [[LABELS[s.algorithm.name], "13"] for s in runs]
    assert f"study faults: {len(scenarios)} sessions" in proc.stdout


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


def controller_first(session: Path, event: str, after_s: float) -> float | None:
    """The first supervisor change `event` at or after after_s in controller.jsonl."""
    for line in (session / "controller.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record.get("kind") == "event" and record.get("event") == event and record["t_s"] >= after_s:
            return record["t_s"]
    return None


def test_the_quick_study_runs_a_bis_loss_fault_on_both_faces_with_hold_and_fallback_in_step(study):
    out, _ = study
    report = (out / "report.md").read_text()
    rows = tables(report, BIS_HEADING)["Hold and fallback"]
    header, body = rows[0], [dict(zip(rows[0], r)) for r in rows[1:]]
    assert header[:3] == ["fault", "controller", "patient"]
    fault = next(f for f in QUICK_FAULTS if f in BIS_LOSS_FILES)
    expected = [(fault, LABELS[a], "13") for a in CONTROLLERS]
    assert [(r["fault"], r["controller"], r["patient"]) for r in body] == expected
    base = load_fault_scenario(FAULTS_DIR / f"{fault}.toml")
    t0 = base.events[0].t_s
    for algorithm, row in zip(CONTROLLERS, body):
        sessions = {"can": out / "sessions" / f"{fault}-{algorithm}-p13",
                    "serial": out / "sessions" / f"{fault}-serial-{algorithm}-p13"}
        for face, session in sessions.items():       # each face ran on its own pump
            assert parse_scenario((session / "scenario.toml").read_text()).pump.face == face
        for event, column in (("hold_started", "hold"), ("fallback_started", "fallback")):
            times = {face: controller_first(session, event, t0) for face, session in sessions.items()}
            assert None not in times.values(), (algorithm, event, times)   # hold, then fallback, on both
            # the numbers are the records'
            assert row[f"{column} CAN s"] == f"{times['can']:g}"
            assert row[f"{column} serial s"] == f"{times['serial']:g}"
            assert row[f"Δ {column} s"] == f"{times['serial'] - times['can']:+g}"
            assert abs(times["serial"] - times["can"]) <= 1.0, (algorithm, event, times)
        # hold 15 s after the last valid sample, fallback 45 s after that, on both faces
        assert 14 <= float(row["hold CAN s"]) - t0 <= 16
        assert float(row["fallback CAN s"]) - float(row["hold CAN s"]) == 45
        assert row["within one tick"] == "yes"
    assert f"**{len(body)} of {len(body)} agree within one tick (1 s).**" in report


def _synthetic_session(study_dir: Path, base, face: str | None, hold_s: float, fallback_s: float | None):
    """A session folder as the study leaves it, with only what the section reads."""
    scenario = study_session(base, base.name, "amcnfc", 13, face)
    folder = study_dir / "sessions" / scenario.name
    folder.mkdir(parents=True)
    (folder / "scenario.toml").write_text(scenario_to_toml(scenario))
    t0, t1 = scenario.events[0].t_s, scenario.events[0].end_s
    events = [{"kind": "fault_start", "id": "e0", "fault": "bis_unplugged", "t_s": t0},
              {"kind": "fault_end", "id": "e0", "fault": "bis_unplugged", "t_s": t1},
              {"kind": "rig_end", "t_s": scenario.duration_s},
              {"kind": "session_end", "status": "completed", "problems": []}]
    (folder / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    log = [{"kind": "controller_start", "t_s": 0.0},
           {"kind": "event", "t_s": 12.0, "event": "hold_started"},      # before the fault: not it
           {"kind": "event", "t_s": hold_s, "event": "hold_started"}]
    if fallback_s is not None:
        log.append({"kind": "event", "t_s": fallback_s, "event": "fallback_started"})
    log.append({"kind": "event", "t_s": t1, "event": "bis_recovered"})
    (folder / "controller.jsonl").write_text("".join(json.dumps(e) + "\n" for e in log))
    return scenario.name


def test_the_bis_loss_section_says_when_the_faces_do_not_agree(tmp_path):
    unplugged = load_fault_scenario(FAULTS_DIR / "bis-unplugged.toml")
    sensor = load_fault_scenario(FAULTS_DIR / "sensor-off.toml")
    study_dir = tmp_path / "study"
    # bis-unplugged: the serial pump's fallback 3 s after the CAN pump's
    assert _synthetic_session(study_dir, unplugged, None, 464.0, 509.0) == "bis-unplugged-amcnfc-p13"
    assert _synthetic_session(study_dir, unplugged, "serial", 464.5, 512.0) == \
        "bis-unplugged-serial-amcnfc-p13"
    # sensor-off: in step (half a tick apart), no fallback on either face (30 s < 60 s)
    _synthetic_session(study_dir, sensor, None, 464.0, None)
    _synthetic_session(study_dir, sensor, "serial", 464.5, None)
    report = build_fault_report(study_dir).read_text()
    rows = tables(report, BIS_HEADING)["Hold and fallback"]
    body = {r[0]: dict(zip(rows[0], r)) for r in rows[1:]}
    assert set(body) == {"bis-unplugged", "sensor-off"}
    bad, good = body["bis-unplugged"], body["sensor-off"]
    assert (bad["hold CAN s"], bad["hold serial s"], bad["Δ hold s"]) == ("464", "464.5", "+0.5")
    assert (bad["fallback CAN s"], bad["fallback serial s"], bad["Δ fallback s"]) == ("509", "512", "+3")
    assert bad["within one tick"] == "**no**: fallback 3 s apart"
    assert (good["fallback CAN s"], good["fallback serial s"], good["Δ fallback s"]) == ("-", "-", "-")
    assert good["within one tick"] == "yes"
    assert "**1 of 2 agree within one tick (1 s); 1 do not:** bis-unplugged AMCNFC p13." in report
    # one face without a fallback the other has does not agree either
    log = study_dir / "sessions" / "sensor-off-serial-amcnfc-p13" / "controller.jsonl"
    log.write_text(log.read_text() + json.dumps({"kind": "event", "t_s": 470.0,
                                                 "event": "fallback_started"}) + "\n")
    report = build_fault_report(study_dir).read_text()
    rows = tables(report, BIS_HEADING)["Hold and fallback"]
    good = {r[0]: dict(zip(rows[0], r)) for r in rows[1:]}["sensor-off"]
    assert good["within one tick"] == "**no**: fallback on serial only"
    assert "**0 of 2 agree within one tick (1 s); 2 do not:**" in report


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
