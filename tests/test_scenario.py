"""Scenarios: built-ins, strict validation, the as-run writer, seeds, `hil scenarios`."""
import dataclasses
import hashlib
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from emulators.patient import table_patient, virtual_patients
from tools.cli import main
from tools.rig_setup import pump_config, rig_config
from tools.scenario import (EVENT_KINDS, ScenarioError, builtin_scenarios, derive_seed,
                            load_scenario, parse_scenario, scenario_to_toml)

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "tools" / "scenarios"
REQUIRED = ["nominal-induction", "nominal-surgery", "nominal-induction-serial",
            "nominal-induction-ascii", "pid-induction", "event-pid-induction", "noisy-surgery",
            "fault-sensor-off"]


def parse(text, source="case.toml"):
    return parse_scenario('name = "case"\n' + text, source=source)


def refused(text):
    with pytest.raises(ScenarioError) as info:
        parse(text)
    return str(info.value)


# --- built-ins -----------------------------------------------------------------

def test_builtins_are_the_files_of_the_folder_and_include_the_required_ones():
    files = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    assert builtin_scenarios() == files
    assert set(REQUIRED) <= set(files)


@pytest.mark.parametrize("name", sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
def test_every_builtin_loads_and_round_trips(name):
    scenario = load_scenario(name)
    assert scenario.name == name
    text = scenario_to_toml(scenario)
    again = parse_scenario(text, source="as-run.toml")
    assert again == scenario
    assert scenario_to_toml(again) == text           # the writer is stable
    tomllib.loads(text)                              # and writes valid TOML
    for expanded in scenario.expand():               # each session of it too
        assert parse_scenario(scenario_to_toml(expanded)) == expanded


def test_builtins_say_what_their_names_say():
    ind = load_scenario("nominal-induction")
    assert (ind.patient.table, ind.phase, ind.algorithm.name, ind.pump.face, ind.bis.mode,
            ind.clock.mode) == (13, "induction", "amcnfc", "can", "binary", "lockstep")
    assert ind.target_bis == 50 and ind.disturbance == "none" and not ind.noise.enabled
    surgery = load_scenario("nominal-surgery")
    assert [(w.name, w.scored) for w in surgery.windows()] == [("induction", True), ("maintenance", True)]
    assert surgery.disturbance == "realistic"
    assert surgery.disturbance_start_s == surgery.induction_s
    assert surgery.maintenance_s >= 56.5 * 60          # the whole Struys profile
    assert load_scenario("nominal-induction-serial").pump.face == "serial"
    assert load_scenario("nominal-induction-ascii").bis.mode == "ascii"
    assert load_scenario("pid-induction").algorithm.name == "pid"
    assert load_scenario("event-pid-induction").algorithm.name == "event-pid"
    assert load_scenario("noisy-surgery").noise.enabled
    fault = load_scenario("fault-sensor-off")
    assert [e.kind for e in fault.events] == ["sensor_off"]
    assert fault.events[0].expect.within_s > 0 and fault.events[0].end_s > fault.events[0].t_s


def test_the_pump_watchdog_defaults_to_a_real_gh_and_reaches_the_pump_model():
    assert parse("").pump.watchdog_ms == 4000
    assert pump_config(parse("")).watchdog_timeout_s == 4.0
    scenario = parse('[pump]\nface = "serial"\nwatchdog_ms = 2500\n')
    assert scenario.pump.watchdog_ms == 2500
    assert "watchdog_ms = 2500" in scenario_to_toml(scenario)                 # the as-run file says it
    assert parse_scenario(scenario_to_toml(scenario)) == scenario
    assert pump_config(scenario).watchdog_timeout_s == 2.5                    # what the rig's pump gets
    assert rig_config(scenario).pump.watchdog_timeout_s == 2.5


def test_a_file_path_loads_and_its_name_defaults_to_the_file_name(tmp_path):
    path = tmp_path / "my-run.toml"
    path.write_text('phase = "surgery"\nmaintenance_s = 60\n[pump]\nface = "serial"\n')
    scenario = load_scenario(path)
    assert scenario.name == "my-run" and scenario.pump.face == "serial"
    assert scenario.duration_s == 900 + 60


def test_unknown_name_and_missing_file_are_refused_naming_them(tmp_path):
    with pytest.raises(ScenarioError, match="no-such-scenario.*nominal-induction"):
        load_scenario("no-such-scenario")
    with pytest.raises(ScenarioError, match="absent.toml"):
        load_scenario(tmp_path / "absent.toml")


# --- validation -----------------------------------------------------------------

@pytest.mark.parametrize("text, key_path, accepted", [
    ("bogus = 1", "bogus", "target_bis"),                                  # top level
    ("[pump]\nface = \"usb\"", "pump.face", '"can", "serial"'),
    ("[pump]\nfaces = \"can\"", "pump.faces", "face"),
    ("[pump]\nsyringe_ml = 45", "pump.syringe_ml", "5, 10, 20, 30, 50"),
    ("[pump]\non_host_loss = \"pause\"", "pump.on_host_loss", '"stop", "keep"'),
    ("[pump]\nwatchdog_ms = 99", "pump.watchdog_ms", "integer from 100 to 60000"),
    ("[pump]\nwatchdog_ms = 60001", "pump.watchdog_ms", "integer from 100 to 60000"),
    ("[pump]\nwatchdog_ms = 2500.0", "pump.watchdog_ms", "integer from 100 to 60000"),   # ms, whole
    ("[pump]\nwatchdog_ms = 2.5", "pump.watchdog_ms", "integer from 100 to 60000"),      # seconds?
    ("[pump]\nwatchdog_ms = true", "pump.watchdog_ms", "integer from 100 to 60000"),
    ("[bis]\nmode = \"hex\"", "bis.mode", '"binary", "ascii"'),
    ("[bis]\nascii_period_s = 2", "bis.ascii_period_s", "1, 5"),
    ("[clock]\nmode = \"realtime\"\nspeed = 0", "clock.speed", "> 0"),
    ("[clock]\nmode = \"realtime\"\nspeed = -2.5", "clock.speed", "> 0"),
    ("[clock]\nspeed = 10", "clock.speed", "realtime"),                   # lockstep has no speed
    ("[clock]\nmode = \"realtime\"\nhang_guard_s = 1", "clock.hang_guard_s", "lockstep"),
    ("[clock]\nwindow_limit_s = 1", "clock.window_limit_s", "hang_guard_s"),
    ("[algorithm]\nname = \"mpc\"", "algorithm.name", '"amcnfc", "pid", "event-pid"'),
    ("[algorithm.settings]\nk = {a = 1}", "algorithm.settings.k", "a number"),
    ("[algorithm.settings]\nalpha_init = [\"x\"]", "algorithm.settings.alpha_init", "numbers"),
    ("[noise]\nenabled = 1", "noise.enabled", "true or false"),
    ("[noise]\nseed = -1", "noise.seed", "integer from 0"),
    ("phase = \"emergence\"", "phase", '"induction", "maintenance", "surgery"'),
    ("induction_s = 0", "induction_s", "> 0"),
    ("phase = \"surgery\"\ninduction_s = 90.5", "induction_s", "whole number"),
    ("maintenance_s = 600", "maintenance_s", "surgery"),                  # no effect in induction
    ("disturbance = \"earthquake\"", "disturbance", '"realistic"'),
    ("target_bis = 95", "target_bis", "<= 80"),
    ("target_bis = nan", "target_bis", ">= 20"),
    ("seed = true", "seed", "integer"),
    ("[patient]\ntable = 14", "patient.table", "1 to 13"),
    ("[patient]\ntable = 3\nage_yr = 40", "patient", "table and custom demographics"),
    ("[patient]\ntable = 3\n[patient.population]\ncount = 2", "patient", "table and population"),
    ("[patient]\nage_yr = 40", "patient.height_cm", "needs all of"),
    ("[patient.population]\ncount = 0", "patient.population.count", "1 to 10000"),
    ("[patient.population]\nseed = 4", "patient.population.count", "missing"),
    ("[patient.population]\ncount = 3\ncv = {ec50 = 0.1}", "patient.population.cv.ec50", "ec50_ug_ml"),
    ("[patient.ec50_drift]\ntau_s = 0", "patient.ec50_drift.tau_s", "> 0"),
    ("[[events]]\nt_s = 10\nkind = \"meteor\"", "events[0].kind", '"sensor_off"'),
    ("[[events]]\nt_s = 10\nkind = \"sensor_off\"", "events[0].duration_s", "missing"),
    ("[[events]]\nt_s = 10\nkind = \"sensor_off\"\nduration_s = -1", "events[0].duration_s", "> 0"),
    ("[[events]]\nt_s = 10\nkind = \"sensor_off\"\nduration_s = 5\nsqi_pct = 3",
     "events[0].sqi_pct", "duration_s"),                                  # a parameter of another kind
    ("[[events]]\nt_s = 10\nkind = \"artifact\"\nduration_s = 5\nsqi_pct = 101",
     "events[0].sqi_pct", "<= 100"),
    ("[[events]]\nt_s = 10\nkind = \"serial_loss\"\nport = \"usb\"\nrate = 0.1\nduration_s = 5",
     "events[0].port", '"bis", "pump"'),
    ("[[events]]\nt_s = 10\nkind = \"can_frame_loss\"\nrate = 1.5\nduration_s = 5",
     "events[0].rate", "<= 1"),
    ("[[events]]\nt_s = 900\nkind = \"syringe_empty\"", "events[0].t_s", "< 900"),
    ("[[events]]\nkind = \"syringe_empty\"", "events[0].t_s", "missing"),
    ("[[events]]\nt_s = 1\nkind = \"syringe_volume\"\nvolume_ml = 60", "events[0].volume_ml", "50"),
    ("[[events]]\nt_s = 1\nkind = \"occlusion\"\nduration_s = 5\n[events.expect]\nwho = 1",
     "events[0].expect.who", "detected_by"),
    ("[[events]]\nt_s = 1\nkind = \"occlusion\"\nduration_s = 5\n[events.expect]\nwithin_s = 0",
     "events[0].expect.within_s", "> 0"),
    ("events = 3", "events", "[[events]]"),
    ("[[events]]\nt_s = 1\nkind = \"syringe_empty\"\n[[events]]\nt_s = 2\nkind = \"lead_off\"",
     "events[1].duration_s", "missing"),                                  # the index is the file's
])
def test_bad_keys_and_values_are_refused_naming_file_key_and_accepted(text, key_path, accepted):
    message = refused(text)
    assert message.startswith(f"case.toml: {key_path}: "), message
    assert accepted in message, message


@pytest.mark.parametrize("text, key_path", [
    ("[[events]]\nt_s = 1\nkind = \"can_delay\"\ndelay_ms = 5\nduration_s = 5\n[pump]\nface = \"serial\"",
     "events[0].kind"),
    ("[[events]]\nt_s = 1\nkind = \"serial_corruption\"\nport = \"pump\"\nrate = 0.1\nduration_s = 5",
     "events[0].port"),
    ("[[events]]\nt_s = 1\nkind = \"latency\"\nlink = \"can\"\ndelay_ms = 5\nduration_s = 5\n"
     "[pump]\nface = \"serial\"", "events[0].link"),
])
def test_a_fault_on_a_wire_the_session_does_not_have_is_refused(text, key_path):
    message = refused(text)
    assert message.startswith(f"case.toml: {key_path}: ") and "pump.face" in message


def test_every_kind_accepts_exactly_its_parameters():
    values = {"duration_s": 5, "sqi_pct": 20, "std_bis": 4, "port": "bis", "rate": 0.1,
              "delay_ms": 50, "link": "bis", "jitter_ms": 5, "volume_ml": 3, "restart_after_s": 10,
              "state_file": "deleted"}
    for kind, params in EVENT_KINDS.items():
        body = "".join(f"{k} = {values[k]!r}\n".replace("'", '"') for k in params)
        event = parse(f"[[events]]\nt_s = 1\nkind = \"{kind}\"\n{body}").events[0]
        assert event.kind == kind and [k for k, _ in event.params] == list(params)
        others = sorted(set(values) - set(params))
        if others:
            message = refused(f"[[events]]\nt_s = 1\nkind = \"{kind}\"\n{body}"
                              f"{others[0]} = {values[others[0]]!r}\n".replace("'", '"'))
            assert f"events[0].{others[0]}: unknown key" in message


def test_optional_parameters_may_be_omitted():
    kill = parse("[[events]]\nt_s = 1\nkind = \"controller_kill\"").events[0]
    assert kill.param("restart_after_s") is None
    latency = parse("[[events]]\nt_s = 1\nkind = \"latency\"\nlink = \"bis\"\ndelay_ms = 20\n"
                    "duration_s = 5").events[0]
    assert latency.param("jitter_ms") is None and latency.end_s == 6


def test_toml_syntax_errors_name_the_file_and_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('name = "x"\nseed = 1\n[pump\nface = "can"\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message and "line 3" in message


def test_custom_patient_with_bad_physiology_is_refused():
    base = ("[patient]\nage_yr = 40\nheight_cm = 170\nweight_kg = 70\nsex = \"F\"\n"
            "ec50_ug_ml = 5\nemax = 90\ngamma = 2\n")
    assert refused(base + "e0 = 0") .startswith("case.toml: patient.e0: ")
    assert refused(base + "e0 = 90\nsex2 = 1").startswith("case.toml: patient.sex2: unknown key")
    assert refused(base.replace('"F"', '"X"') + "e0 = 90").startswith("case.toml: patient.sex: ")
    patient = parse(base + "e0 = 90\nname = \"mine\"").patient.build()
    assert (patient.age_yr, patient.sex, patient.e0, patient.name) == (40, "F", 90, "mine")


# --- phases, patients, events ------------------------------------------------------

def test_maintenance_only_scores_the_window_after_an_unscored_lead_in():
    s = parse('phase = "maintenance"\ninduction_s = 600\nmaintenance_s = 1200')
    lead_in, maintenance = s.windows()
    assert (lead_in.scored, maintenance.scored) == (False, True)
    assert (lead_in.start_s, lead_in.end_s, maintenance.end_s) == (0, 600, 1800)
    assert s.disturbance == "realistic" and s.disturbance_start_s == 600
    assert [s.phase_at(t) for t in (0, 599, 600, 1799, 1800)] == [
        lead_in.name, lead_in.name, "maintenance", "maintenance", ""]
    assert parse("").disturbance_start_s == 0 and parse("").duration_s == 900


def test_a_population_expands_into_its_virtual_patients():
    s = parse('seed = 5\n[patient.population]\ncount = 3\nbase = 9\ncv = {ec50_ug_ml = 0.5}\n'
              '[patient.ec50_drift]\ncv = 0.05')
    with pytest.raises(ValueError, match="expand"):
        s.patient.build()
    sessions = s.expand()
    expected = virtual_patients(3, s.patient.population.seed, table_patient(9), {"ec50_ug_ml": 0.5})
    assert [x.patient.build() for x in sessions] == expected
    assert len({x.name for x in sessions}) == 3
    assert all(x.patient.ec50_drift == s.patient.ec50_drift for x in sessions)
    assert parse("").expand() == [parse("")]


def test_events_are_kept_in_time_order_with_their_expectations():
    s = parse('phase = "surgery"\n'
              '[[events]]\nt_s = 2000\nkind = "occlusion"\nduration_s = 60\n'
              '[events.expect]\ndetected_by = "pump"\nalarms = ["occlusion"]\nrecord_complete = true\n'
              '[[events]]\nt_s = 100.5\nkind = "syringe_empty"\nnote = "early"\n')
    assert [(e.t_s, e.kind) for e in s.events] == [(100.5, "syringe_empty"), (2000, "occlusion")]
    expect = s.events[1].expect
    assert (expect.detected_by, expect.alarms, expect.record_complete, expect.within_s) == (
        "pump", ("occlusion",), True, None)
    assert s.events[0].note == "early" and s.events[0].expect is None


def test_algorithm_settings_pass_through_with_their_types():
    s = parse('[algorithm]\nname = "amcnfc"\n[algorithm.settings]\nk = 2\nK = 1e-4\n'
              'plant_sign = -1\nalpha_init = [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]\nflag = true\n'
              'label = "x"')
    settings_ = s.algorithm.settings_dict()
    assert settings_ == {"k": 2, "K": 1e-4, "plant_sign": -1, "flag": True, "label": "x",
                         "alpha_init": ((0.1, 0.2), (0.3, 0.4), (0.5, 0.6))}
    assert isinstance(settings_["k"], int)
    assert parse_scenario(scenario_to_toml(s)).algorithm == s.algorithm


# --- seeds -------------------------------------------------------------------------

def test_seeds_derive_from_the_master_seed_as_documented():
    def documented(master, label):
        return int.from_bytes(hashlib.sha256(f"tiva-hil/{master}/{label}".encode()).digest()[:4], "little")

    text = 'seed = 11\n[patient.population]\ncount = 2\n[patient.ec50_drift]\ncv = 0.1'
    s = parse(text)
    seeds = {"noise": s.noise.seed, "algorithm": s.algorithm.seed,
             "population": s.patient.population.seed, "ec50_drift": s.patient.ec50_drift.seed,
             "events": s.events_seed}
    assert seeds == {label: documented(11, label) for label in seeds}
    assert len(set(seeds.values())) == len(seeds)         # one stream each
    assert parse(text) == s                               # deterministic
    other = parse(text.replace("seed = 11", "seed = 12"))
    assert other.noise.seed != s.noise.seed and other.algorithm.seed != s.algorithm.seed


def test_a_given_seed_pins_its_stream_only_and_the_as_run_file_writes_all_seeds():
    s = parse('seed = 3\n[noise]\nenabled = true\nseed = 42')
    assert s.noise.seed == 42 and s.algorithm.seed == derive_seed(3, "algorithm")
    written = tomllib.loads(scenario_to_toml(s))
    assert written["noise"]["seed"] == 42
    assert written["algorithm"]["seed"] == s.algorithm.seed
    assert written["events_seed"] == s.events_seed
    # the as-run file keeps its seeds even if the master seed is then changed
    rerun = parse_scenario(scenario_to_toml(s).replace("seed = 3\n", "seed = 4\n", 1))
    assert rerun.seed == 4 and rerun.algorithm.seed == s.algorithm.seed


# --- the writer ----------------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(description=st.text(max_size=40),
       target=st.floats(20, 80, allow_nan=False),
       window=st.floats(0.001, 600, allow_nan=False),
       t_s=st.floats(0, 899.999, allow_nan=False),
       note=st.text(max_size=20))
def test_any_description_and_number_survive_the_writer(description, target, window, t_s, note):
    s = dataclasses.replace(parse('[[events]]\nt_s = 1\nkind = "syringe_empty"'),
                            description=description, target_bis=target)
    s = dataclasses.replace(s, clock=dataclasses.replace(s.clock, hang_guard_s=window),
                            events=(dataclasses.replace(s.events[0], t_s=t_s, note=note),))
    assert parse_scenario(scenario_to_toml(s)) == s


# --- hil scenarios ---------------------------------------------------------------------

def test_hil_scenarios_prints_exactly_the_builtin_names(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr()
    assert out.out.splitlines() == sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    assert out.out.endswith("\n")


def test_hil_scenarios_show_prints_the_file(capsys):
    assert main(["scenarios", "--show", "nominal-surgery"]) == 0
    assert capsys.readouterr().out == (SCENARIO_DIR / "nominal-surgery.toml").read_text()
    assert main(["scenarios", "--show", "nope"]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and "nominal-induction" in err


def test_hil_scenarios_check_validates_files(tmp_path, capsys):
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text('phase = "surgery"\n')
    bad.write_text('[pump]\nface = "usb"\n')
    assert main(["scenarios", "--check", str(good), "nominal-induction"]) == 0
    assert capsys.readouterr().out.count(": ok: ") == 2
    assert main(["scenarios", "--check", str(bad)]) == 2
    assert "pump.face" in capsys.readouterr().err
