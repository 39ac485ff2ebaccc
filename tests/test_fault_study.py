"""The fault study: `hil study faults --quick --jobs 2` end to end through the bus
(rig and controller processes), its report, every expectation of the quick set
passing, a BIS-loss fault on both pump faces with hold and fallback at the same
times (issue 12), a wrong expectation reported FAIL when the report is rebuilt
from the records; the fault-free baselines and the patient in the 10 min after
each fault, and the operator alarms."""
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
from tools.fault_study import (BASELINE_PREFIX, CONTROLLERS, FAULTS_DIR, PATIENTS, QUICK_FAULTS,
                               baseline_scenarios, baseline_session, bis_loss_scenario,
                               build_fault_report, fault_scenario_files, fault_study_scenarios,
                               load_fault_scenario, quick_timeline, study_session)
from tools.faults_check import check_expectations
from tools.records import TREND_COLUMNS, read_trend
from tools.scenario import builtin_scenarios, load_scenario, parse_scenario, scenario_to_toml

ROOT = Path(__file__).resolve().parents[1]
LABELS = {"amcnfc": "AMCNFC", "pid": "PID", "event-pid": "event-PID"}
# issue 12: every fault that silences the BIS monitor runs on both pump faces
BIS_LOSS_FILES = {"bis-unplugged", "sensor-off", "lead-off", "bis-line-dead", "bis-monitor-killed", "bis-stale",
                  "bis-unplugged-long"}
BIS_HEADING = "## BIS loss on both pump faces"
PATIENT_TABLE = "Patient, 10 min from the fault's start"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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
        assert scenario.clock.mode == "lockstep" and scenario.duration_s <= 1100
        assert scenario.duration_s >= max(e.t_s for e in scenario.events) + 600   # the patient window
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
    # a fault file named like the study's fault-free baselines
    (folder / "sensor-off-serial.toml").unlink()
    (folder / "baseline-x.toml").write_text(text.replace('name = "sensor-off"', 'name = "baseline-x"'))
    assert main(["study", "faults", "--scenarios", str(folder), "--out", str(tmp_path / "s")]) == 2
    assert "baseline-x.toml" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


# --- the fault-free baselines (no sessions) ----------------------------------------------

def _fault_free(scenario):
    """What a session runs without its fault, in the test's own terms: the scenario as
    written (scenario.toml) but for its name, description and events."""
    return scenario_to_toml(replace(scenario, name="x", description="", events=()))


@pytest.mark.parametrize("quick", [True, False])
def test_one_baseline_per_distinct_fault_free_session(quick):
    scenarios = fault_study_scenarios(quick=quick)
    baselines = baseline_scenarios(scenarios)
    distinct = {_fault_free(s) for s in scenarios}
    assert len(baselines) == len(distinct) < len(scenarios)
    assert {_fault_free(b) for b in baselines} == distinct
    names = [b.name for b in baselines]
    assert len(set(names)) == len(names) and not set(names) & {s.name for s in scenarios}
    for b in baselines:
        assert b.name.startswith(BASELINE_PREFIX) and b.events == ()
        assert b.name.endswith(f"-{b.pump.face}-{b.algorithm.name}-p{b.patient.table:02d}")
        # the same Scenario as its fault sessions', seeds and all, without the events
        twins = [s for s in scenarios if _fault_free(s) == _fault_free(b)]
        assert all(replace(s, name=b.name, description=b.description, events=()) == b for s in twins)
        assert parse_scenario(scenario_to_toml(b)) == b
    if quick:
        # the quick study's faults share one timeline: one baseline per controller and pump face
        faces = {s.pump.face for s in scenarios}
        assert len(baselines) == len(CONTROLLERS) * len(faces) * len({s.patient.table for s in scenarios})
    assert baseline_scenarios(scenarios) == baselines           # the same study, the same baselines


# --- the patient's window, on a synthetic record ---------------------------------------------

def _synthetic_trend(duration_s: int, phase_shift: float, level: float) -> dict:
    t = np.arange(duration_s, dtype=float)
    bis = np.round(level + 14.0 * np.sin(2 * np.pi * (t + phase_shift) / 97.0), 1)
    bis[455], bis[456] = 40.0, 60.0                                # the band's edges are inside
    rate = np.round(20.0 + 9.0 * np.cos(t / 50.0 + phase_shift), 3)
    return {"t_s": t, "bis_true": bis, "rate_mg_min": rate}


def _write_session(study_dir: Path, scenario, trend: dict) -> Path:
    folder = study_dir / "sessions" / scenario.name
    folder.mkdir(parents=True)
    (folder / "scenario.toml").write_text(scenario_to_toml(scenario))
    columns = list(TREND_COLUMNS)
    lines = [",".join(columns)]
    for i in range(len(trend["t_s"])):
        row = {"t_s": f"{trend['t_s'][i]:g}", "bis_true": f"{trend['bis_true'][i]:g}",
               "bis_measured": "" if 450 <= i < 480 else f"{trend['bis_true'][i]:g}",
               "rate_mg_min": f"{trend['rate_mg_min'][i]:g}",
               "rate_cmd_mg_min": f"{trend['rate_mg_min'][i]:g}", "phase": scenario.phase_at(i)}
        lines.append(",".join(row.get(c, "0" if c not in ("alarms",) else "") for c in columns))
    (folder / "trend.csv").write_text("\n".join(lines) + "\n")
    events = [{"kind": "fault_start", "id": f"e{i}", "fault": e.kind, "t_s": e.t_s}
              for i, e in enumerate(scenario.events)]
    events += [{"kind": "fault_end", "id": f"e{i}", "fault": e.kind, "t_s": e.end_s}
               for i, e in enumerate(scenario.events) if e.end_s is not None]
    events += [{"kind": "rig_end", "t_s": scenario.duration_s},
               {"kind": "session_end", "status": "completed", "problems": []}]
    (folder / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    (folder / "controller.jsonl").write_text(json.dumps({"kind": "controller_start", "t_s": 0.0}) + "\n")
    return folder


def _expected(trend: dict, start: float, end: float) -> dict:
    """The window's numbers as the issue defines them, computed here from the arrays."""
    rows = (trend["t_s"] >= start) & (trend["t_s"] < end)
    bis, rate = trend["bis_true"][rows], trend["rate_mg_min"][rows]
    return {"outside": int(np.sum((bis < 40) | (bis > 60))), "nadir": float(bis.min()),
            "peak": float(bis.max()), "drug": float(rate.sum() / 60.0)}    # 1 s rows, mg/min


def test_the_patient_window_numbers_are_the_trends(tmp_path):
    study_dir = tmp_path / "study"
    # occlusion as the file is (the whole 600 s); sensor-off and can-frame-loss as the quick
    # study cuts them (570 s)
    cases = {"occlusion": (study_session(load_fault_scenario(FAULTS_DIR / "occlusion.toml"), "occlusion",
                                         "amcnfc", 13), 450.0, 1050.0),
             "sensor-off": (study_session(quick_timeline(load_fault_scenario(FAULTS_DIR / "sensor-off.toml")),
                                          "sensor-off", "pid", 9), 450.0, 570.0),
             "can-frame-loss": (study_session(quick_timeline(load_fault_scenario(
                 FAULTS_DIR / "can-frame-loss.toml")), "can-frame-loss", "event-pid", 9), 450.0, 570.0)}
    expected = {}
    for fault, (scenario, start, end) in cases.items():
        with_fault = _synthetic_trend(int(scenario.duration_s), 0.0, 50.0)
        _write_session(study_dir, scenario, with_fault)
        numbers = {"with": _expected(with_fault, start, end)}
        if fault != "can-frame-loss":   # no baseline in the study for event-PID on patient 9
            without = _synthetic_trend(int(scenario.duration_s), 11.0, 47.0)
            _write_session(study_dir, baseline_session(scenario), without)
            numbers["without"] = _expected(without, start, end)
        expected[fault] = numbers
    assert expected["occlusion"]["with"]["outside"] > 0 and expected["occlusion"]["without"]["outside"] > 0
    report = build_fault_report(study_dir).read_text()
    # the baselines are not faults
    assert "3 sessions: 3 faults" in report and "2 fault-free baseline sessions" in report
    assert f"## {BASELINE_PREFIX}" not in report
    for fault, (scenario, start, end) in cases.items():
        rows = tables(report, f"## {fault}")[PATIENT_TABLE]
        assert rows[0][:8] == ["controller", "patient", "window s", "outside 40-60 s", "BIS nadir",
                               "BIS peak", "drug mg", "drug without the fault mg"]
        assert len(rows) == 2
        row = dict(zip(rows[0], rows[1]))
        assert row["window s"] == f"{start:g}–{end:g}"
        got, want = expected[fault]["with"], expected[fault].get("without")
        assert int(row["outside 40-60 s"]) == got["outside"]
        assert float(row["BIS nadir"]) == pytest.approx(got["nadir"], abs=0.05)
        assert float(row["BIS peak"]) == pytest.approx(got["peak"], abs=0.05)
        assert float(row["drug mg"]) == pytest.approx(got["drug"], abs=0.05)
        if want is None:
            assert row["drug without the fault mg"] == "no baseline"
            continue
        assert float(row["drug without the fault mg"]) == pytest.approx(want["drug"], abs=0.05)
        assert float(row["Δ drug mg"]) == pytest.approx(got["drug"] - want["drug"], abs=0.06)
        assert int(row["outside 40-60 without the fault s"]) == want["outside"]
    section = report[report.index("## occlusion"):report.index("## sensor-off")]
    assert "the 600 s from the fault's start" in section and "so the window is" not in section
    section = report[report.index("## sensor-off"):]
    assert "the session ends 120 s after the fault's start, so the window is 120 s of the 600 s" in section
    # one figure per fault with a baseline, linked from the report
    for fault in ("occlusion", "sensor-off"):
        png = study_dir / "figures" / f"fault-{fault}.png"
        assert png.read_bytes().startswith(PNG_SIGNATURE)
        assert f"![{fault}: the patient's BIS with and without the fault](figures/fault-{fault}.png)" in report
    assert not (study_dir / "figures" / "fault-can-frame-loss.png").exists()
    # no alarm records: the section says so
    assert "**No operator alarms** in any of the 5 sessions" in report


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
    baselines = baseline_scenarios(scenarios)
    assert {s["name"]: s["status"] for s in info["sessions"]} == {
        s.name: "completed" for s in scenarios + baselines}
    report = (out / "report.md").read_text()
    faults = list(QUICK_FAULTS) + [f"{f}-serial" for f in QUICK_FAULTS if f in BIS_LOSS_FILES]
    # the paper study's figures are gone; one figure per fault
    assert sorted(p.name for p in (out / "figures").iterdir()) == sorted(f"fault-{f}.png" for f in faults)
    for fault in faults:
        found = tables(report, f"## {fault}")
        observed, checked = found["Observed"], found["Checked"]
        runs = [s for s in scenarios if re.fullmatch(re.escape(fault) + r"-(amcnfc|pid|event-pid)-p13", s.name)]
        assert len(runs) == len(CONTROLLERS)
        assert [r[:2] for r in observed[1:]] == [[LABELS[s.algorithm.name], "13"] for s in runs]
        assert [r[:2] for r in checked[1:]] == [[LABELS[s.algorithm.name], "13"] for s in runs]
    assert f"study faults: {len(scenarios)} sessions (and {len(baselines)} fault-free baselines)" in proc.stdout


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


def test_the_patient_tables_are_the_records_and_the_baseline_is_the_session_without_its_fault(study):
    out, _ = study
    report = (out / "report.md").read_text()
    sessions = out / "sessions"
    by_name = {s.name: s for s in fault_study_scenarios(quick=True)}
    baselines = {_fault_free(b): b.name for b in baseline_scenarios(list(by_name.values()))}
    for name, scenario in by_name.items():
        baseline = baselines[_fault_free(scenario)]
        with_fault, without = read_trend(sessions / name / "trend.csv"), read_trend(sessions / baseline / "trend.csv")
        t0 = scenario.events[0].t_s
        # lockstep and seeded: before the fault the two sessions are the same, row for row
        before = with_fault["t_s"] < t0
        for column, values in with_fault.items():
            assert np.array_equal(values[before], without[column][before],
                                  equal_nan=values.dtype.kind == "f"), (name, column)
        assert not np.array_equal(with_fault["rate_mg_min"], without["rate_mg_min"]) or \
            not np.array_equal(with_fault["bis_measured"], without["bis_measured"], equal_nan=True), name
    for fault in ("occlusion", "bis-unplugged-serial"):
        rows = tables(report, f"## {fault}")[PATIENT_TABLE]
        body = {r[0]: dict(zip(rows[0], r)) for r in rows[1:]}
        for algorithm in CONTROLLERS:
            scenario = by_name[f"{fault}-{algorithm}-p13"]
            t0, end = scenario.events[0].t_s, scenario.duration_s        # 120 s: cut at the end
            got = _expected(read_trend(sessions / scenario.name / "trend.csv"), t0, end)
            want = _expected(read_trend(sessions / baselines[_fault_free(scenario)] / "trend.csv"), t0, end)
            row = body[LABELS[algorithm]]
            assert row["window s"] == f"{t0:g}–{end:g}"
            assert int(row["outside 40-60 s"]) == got["outside"]
            assert row["BIS nadir"] == f"{got['nadir']:.1f}" and row["BIS peak"] == f"{got['peak']:.1f}"
            assert float(row["drug mg"]) == pytest.approx(got["drug"], abs=0.05)
            assert float(row["drug without the fault mg"]) == pytest.approx(want["drug"], abs=0.05)
            assert int(row["outside 40-60 without the fault s"]) == want["outside"]
        assert "so the window is 120 s of the 600 s" in report[report.index(f"## {fault}"):]
    # the occlusion stops the pump for most of its 30 s; the controller keeps its state while
    # the pump is stopped and goes on from it: the patient stays in the band, the drug close
    # to the baseline's (the line's release gives back some of what was held)
    occlusion = {r[0]: r for r in tables(report, "## occlusion")[PATIENT_TABLE][1:]}
    assert all(int(occlusion[LABELS[a]][3]) == 0 and abs(float(occlusion[LABELS[a]][8])) < 5.0
               for a in CONTROLLERS)
    png = out / "figures" / "fault-occlusion.png"
    assert png.read_bytes().startswith(PNG_SIGNATURE)
    assert "(`occlusion-amcnfc-p13` and `" in report       # the representative session


def _raised(log: Path) -> list[tuple[str, str]]:
    """(name, priority) of each raise of an alarm not already active, read here line by line."""
    active, raised = set(), []
    text = log.read_text()
    for line in text.splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        record = json.loads(line)
        if record.get("kind") != "alarm":
            continue
        if record["state"] == "raised" and record["name"] not in active:
            active.add(record["name"])
            raised.append((record["name"], record["priority"]))
        elif record["state"] == "cleared":
            active.discard(record["name"])
    return raised


def test_the_operator_alarms_are_counted_per_session_and_study_wide(study):
    out, _ = study
    report = (out / "report.md").read_text()
    names = sorted(p.name for p in (out / "sessions").iterdir())
    raised = {n: _raised(out / "sessions" / n / "controller.jsonl") for n in names}
    if not any(raised.values()):       # a controller that writes no alarm records
        assert f"**No operator alarms** in any of the {len(names)} sessions" in report
        return
    rows = table_rows(report, "## Operator alarms", "Alarms by session")
    assert rows[0] == ["session", "high", "medium", "low", "raised", "still active at end"]
    body = {r[0].removesuffix(" (baseline)"): dict(zip(rows[0], r)) for r in rows[1:]}
    assert set(body) == set(names)
    for name in names:
        for priority in ("high", "medium", "low"):
            assert int(body[name][priority]) == sum(p == priority for _, p in raised[name]), (name, priority)
        assert body[name]["raised"] == (str(len(raised[name])) if raised[name] else "no operator alarms")
        assert body[name]["session"].endswith(" (baseline)") == name.startswith(BASELINE_PREFIX)
    rows = table_rows(report, "## Operator alarms", "Alarms study-wide")
    wide = {r[0]: dict(zip(rows[0], r)) for r in rows[1:]}
    every = {a for v in raised.values() for a, _ in v}
    assert set(wide) == every
    for alarm in every:
        faults = sum(a == alarm for n, v in raised.items() if not n.startswith(BASELINE_PREFIX) for a, _ in v)
        bases = sum(a == alarm for n, v in raised.items() if n.startswith(BASELINE_PREFIX) for a, _ in v)
        assert (int(wide[alarm]["raised in fault sessions"]), int(wide[alarm]["raised in baselines"])) == (faults, bases)
    # each session's own report lists its episodes
    name = next(n for n in names if raised[n])
    session_report = (out / "sessions" / name / "report.md").read_text()
    assert "## Operator alarms" in session_report
    assert sum(line.startswith(f"| {a} |") for line in session_report.splitlines()
               for a in {a for a, _ in raised[name]}) == len(raised[name])


def table_rows(report: str, heading: str, title: str) -> list[list[str]]:
    """The rows of the table introduced by `title:` in the section `heading`."""
    return tables(report, heading)[title]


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
