"""Scenarios: what one closed-loop session runs, as a strictly validated TOML file.

The schema, every key with its unit and default, is documented in
tools/scenarios/README.md; the built-in examples live next to it.

    load_scenario("nominal-induction")        # a built-in, by name
    load_scenario("my/scenario.toml")         # a file
    parse_scenario(text, source="<string>")   # text
    scenario_to_toml(scenario) -> str         # the scenario as run: every default explicit
    builtin_scenarios() -> list[str]

A scenario is a tree of frozen dataclasses. Every default and every derived
seed is resolved at load time, so `scenario_to_toml` writes the scenario as
run, and loading that text again gives an equal Scenario.

Mistakes (unknown key, bad type, value out of range, TOML syntax) raise
ScenarioError naming the file, the key path (e.g. `pump.face`,
`events[0].duration_s`) and what is accepted.
"""
from __future__ import annotations

import hashlib
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from emulators.disturbance import PROFILES
from emulators.faults import CAN_ONLY_KINDS, FAULT_KINDS, Param  # noqa: F401  (Param: re-exported)
from emulators.patient import (DEFAULT_CV, NOMINAL_PATIENT, PATIENTS, SEXES, Patient, PKParams,
                               table_patient, virtual_patients)
from protocol.asena import RATE_MAX_BY_SYRINGE_ML

BUILTIN_DIR = Path(__file__).parent / "scenarios"

PHASES = ("induction", "maintenance", "surgery")
ALGORITHM_NAMES = ("amcnfc", "pid", "event-pid")
PUMP_FACES = ("can", "serial")
HOST_LOSS = ("stop", "keep")
# The Asena pump's watchdog (COMMS_RESPONSE_MAX), ms. 4000 is what a real GH answers; the
# range is a guard against a unit slip (seconds written as ms, or ms as seconds), not a
# device limit.
WATCHDOG_MS_RANGE = (100, 60000)
DEFAULT_WATCHDOG_MS = 4000
BIS_MODES = ("binary", "ascii")
BIS_PROCESSING = ("ideal", "realistic")
ASCII_PERIODS_S = (1.0, 5.0)
CLOCK_MODES = ("lockstep", "realtime")
SYRINGES_ML = tuple(sorted(RATE_MAX_BY_SYRINGE_ML))
MAX_DURATION_S = 48 * 3600.0
DEFAULT_INDUCTION_S = 900.0
DEFAULT_MAINTENANCE_S = 3600.0  # the Struys profile lasts 56.5 min
LEAD_IN = "lead-in"             # the unscored induction before a maintenance-only window

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_BARE_KEY_RE = re.compile(r"^[A-Za-z0-9_-]+$")


class ScenarioError(ValueError):
    """A scenario that cannot be run: the message names the file, the key and what is accepted."""


def derive_seed(master: int, label: str) -> int:
    """A 32-bit seed for one source of randomness, fixed by the master seed and its label.

    A hash rather than master + k, so that neighbouring master seeds do not
    share streams between sources."""
    digest = hashlib.sha256(f"tiva-hil/{master}/{label}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


# --- the scenario ------------------------------------------------------------

@dataclass(frozen=True)
class PKSpec:
    """Explicit three-compartment PK (replaces Schnider; virtual patients). l, l/min, 1/min."""

    v1_l: float
    v2_l: float
    v3_l: float
    cl1_l_min: float
    cl2_l_min: float
    cl3_l_min: float
    ke0_per_min: float


@dataclass(frozen=True)
class PopulationSpec:
    """A seeded virtual population around a table patient (emulators.patient.virtual_patients)."""

    count: int
    seed: int
    base: int = NOMINAL_PATIENT
    cv: tuple[tuple[str, float], ...] = ()  # overrides of DEFAULT_CV, in file order


@dataclass(frozen=True)
class DriftSpec:
    """Intra-patient EC50 drift (emulators.noise.Ec50Drift)."""

    seed: int
    cv: float = 0.10
    tau_s: float = 1800.0


@dataclass(frozen=True)
class PatientSpec:
    """Exactly one of: a table patient, custom demographics + PD, or a population."""

    table: int | None = None
    age_yr: float | None = None
    height_cm: float | None = None
    weight_kg: float | None = None
    sex: str | None = None
    ec50_ug_ml: float | None = None
    e0: float | None = None
    emax: float | None = None
    gamma: float | None = None
    name: str = ""
    pk: PKSpec | None = None
    population: PopulationSpec | None = None
    ec50_drift: DriftSpec | None = None

    @property
    def kind(self) -> str:
        if self.table is not None:
            return "table"
        return "population" if self.population is not None else "custom"

    def build(self) -> Patient:
        """The emulators' Patient. A population stands for several: expand the scenario first."""
        if self.kind == "table":
            return table_patient(self.table)
        if self.kind == "population":
            raise ValueError("a population scenario stands for several patients: use Scenario.expand()")
        pk = PKParams(**vars(self.pk)) if self.pk is not None else None
        return Patient(self.age_yr, self.height_cm, self.weight_kg, self.sex, self.ec50_ug_ml,
                       self.e0, self.emax, self.gamma, name=self.name or "custom", pk=pk)

    @staticmethod
    def custom(patient: Patient, ec50_drift: DriftSpec | None = None) -> PatientSpec:
        """A custom spec holding `patient` exactly (PK included when it has its own)."""
        pk = PKSpec(**vars(patient.pk)) if patient.pk is not None else None
        numbers = {k: float(getattr(patient, k)) for k in _CUSTOM_KEYS if k != "sex"}
        return PatientSpec(**numbers, sex=patient.sex, name=patient.name, pk=pk,
                           ec50_drift=ec50_drift)


@dataclass(frozen=True)
class NoiseSpec:
    enabled: bool = False
    seed: int = 0


@dataclass(frozen=True)
class AlgorithmSpec:
    name: str = "amcnfc"
    seed: int = 0
    # passed through to controller.algorithms.make_algorithm, which validates them;
    # arrays are stored as tuples so the scenario stays immutable
    settings: tuple[tuple[str, object], ...] = ()

    def settings_dict(self) -> dict[str, object]:
        return dict(self.settings)


@dataclass(frozen=True)
class PumpSpec:
    face: str = "can"
    concentration_mg_ml: float = 10.0
    syringe_ml: float = 50.0
    fill_ml: float = 50.0               # volume in the syringe at the start
    on_host_loss: str = "stop"
    watchdog_ms: int = DEFAULT_WATCHDOG_MS  # Asena face only (on CAN the host sets it: heartbeat time)
    rate_resolution_ml_h: float = 0.01  # the pump's quantization of a set rate
    startup_delay: bool = False         # syringe compliance delay at start and rate changes
    swap_below_ml: float = 5.0          # a nurse swaps in a full syringe below this (0: never)


@dataclass(frozen=True)
class BisSpec:
    mode: str = "binary"
    processing: str = "ideal"
    ascii_period_s: float = 5.0


@dataclass(frozen=True)
class ClockSpec:
    mode: str = "lockstep"
    speed: float = 1.0           # realtime only: simulated seconds per wall-clock second
    hang_guard_s: float = 60.0   # lockstep only: wall s a participant may hold time still


@dataclass(frozen=True)
class Expect:
    """The outcome written down for a fault, checked by the fault study (None = not checked)."""

    detected_by: str | None = None
    within_s: float | None = None
    decision: str | None = None
    pump_state: str | None = None
    alarms: tuple[str, ...] | None = None
    recovered_within_s: float | None = None
    record_complete: bool | None = None
    operator_alarms: tuple[str, ...] | None = None   # raised by the controller in the window
    loss_rate_bounded: bool | None = None   # a BIS loss: never above the rate of the minute before


@dataclass(frozen=True)
class Event:
    """One entry of the timeline: a fault `kind` at simulation time `t_s`."""

    t_s: float
    kind: str
    params: tuple[tuple[str, object], ...] = ()  # the kind's parameters, in EVENT_KINDS order
    expect: Expect | None = None
    note: str = ""

    def param(self, name: str, default=None):
        return dict(self.params).get(name, default)

    @property
    def end_s(self) -> float | None:
        """When a fault with a duration stops acting (None for one-off events)."""
        duration = self.param("duration_s")
        return None if duration is None else self.t_s + duration


@dataclass(frozen=True)
class PhaseWindow:
    """A span [start_s, end_s) of the session; `scored` ones get metrics."""

    name: str
    start_s: float
    end_s: float
    scored: bool


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    seed: int = 0
    target_bis: float = 50.0
    phase: str = "induction"
    induction_s: float = DEFAULT_INDUCTION_S
    maintenance_s: float = 0.0   # 0 for an induction-only scenario
    disturbance: str = "none"
    events_seed: int = 0         # randomness of the faults (e.g. which bytes are corrupted)
    patient: PatientSpec = field(default_factory=lambda: PatientSpec(table=NOMINAL_PATIENT))
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    algorithm: AlgorithmSpec = field(default_factory=AlgorithmSpec)
    pump: PumpSpec = field(default_factory=PumpSpec)
    bis: BisSpec = field(default_factory=BisSpec)
    clock: ClockSpec = field(default_factory=ClockSpec)
    events: tuple[Event, ...] = ()  # sorted by t_s (stable)
    source: str = field(default="", compare=False)  # where it was loaded from

    @property
    def duration_s(self) -> float:
        """Simulation time of the whole session."""
        return self.induction_s + self.maintenance_s

    @property
    def disturbance_start_s(self) -> float:
        """Time zero of the stimulation profile: the start of maintenance (0 for induction only)."""
        return 0.0 if self.phase == "induction" else self.induction_s

    def windows(self) -> tuple[PhaseWindow, ...]:
        """The session's spans in order. A maintenance-only scenario starts with an unscored
        lead-in: the same controller inducts the patient, as in a real surgery."""
        induction = PhaseWindow("induction", 0.0, self.induction_s, True)
        if self.phase == "induction":
            return (induction,)
        maintenance = PhaseWindow("maintenance", self.induction_s, self.duration_s, True)
        if self.phase == "maintenance":
            return (replace(induction, name=LEAD_IN, scored=False), maintenance)
        return (induction, maintenance)

    def phase_at(self, t_s: float) -> str:
        """The name of the window holding t_s (the trend's `phase` column)."""
        for window in self.windows():
            if window.start_s <= t_s < window.end_s:
                return window.name
        return ""

    def expand(self) -> list[Scenario]:
        """One scenario per patient: a population becomes `count` custom patients, each
        written out in full (PK included) so the record holds the patient as run."""
        population = self.patient.population
        if population is None:
            return [self]
        base = table_patient(population.base)
        patients = virtual_patients(population.count, population.seed, base,
                                    dict(population.cv) or None)
        width = len(str(population.count - 1))
        return [replace(self, name=f"{self.name}-v{i:0{width}d}",
                        patient=PatientSpec.custom(p, self.patient.ec50_drift))
                for i, p in enumerate(patients)]


# --- fault kinds: the parameters each takes -----------------------------------
# The schema lives with the fault layer (emulators/faults.py), so that the rig's
# run-time trigger checks a fault exactly as a scenario's event is checked.
EVENT_KINDS = FAULT_KINDS      # kind -> {parameter: Param}, in the order the writer emits them
_CAN_ONLY_KINDS = CAN_ONLY_KINDS  # kinds that act on the CAN bus, so need pump.face = "can"

EXPECT_KEYS = ("detected_by", "within_s", "decision", "pump_state", "alarms",
               "recovered_within_s", "record_complete", "operator_alarms", "loss_rate_bounded")


# --- reading and validating ---------------------------------------------------

class _Table:
    """One TOML table being read: every key must be taken, or it is refused as unknown."""

    def __init__(self, data, path: str, source: str):
        self.source = source
        self.path = path
        if not isinstance(data, dict):
            self.fail(path, f"must be a table, got {_show(data)}")
        self.data = data
        self.taken: list[str] = []

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def fail(self, key_path: str, message: str):
        where = key_path or "(top level)"
        raise ScenarioError(f"{self.source}: {where}: {message}")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default=None):
        self.taken.append(name)
        return self.data.get(name, default)

    def sub(self, name: str) -> _Table | None:
        if name not in self.data:
            self.taken.append(name)
            return None
        return _Table(self.raw(name), self.key(name), self.source)

    def string(self, name: str, default: str | None = None, pattern: re.Pattern | None = None,
               required: bool = False) -> str | None:
        if name not in self.data:
            if required:
                self.fail(self.key(name), "missing (a string)")
            self.taken.append(name)
            return default
        value = self.raw(name)
        if not isinstance(value, str):
            self.fail(self.key(name), f"must be a string, got {_show(value)}")
        if pattern is not None and not pattern.match(value):
            self.fail(self.key(name), f"must start with a letter or digit and hold only letters, "
                                      f"digits, '.', '_' or '-' (it names a folder), got {_show(value)}")
        return value

    def choice(self, name: str, choices, default=None, required: bool = False):
        if name not in self.data and not required:
            self.taken.append(name)
            return default
        value = self.raw(name)
        if value is None:
            self.fail(self.key(name), f"missing; accepted: {_choices(choices)}")
        if isinstance(value, bool) or value not in choices:
            self.fail(self.key(name), f"must be one of {_choices(choices)}, got {_show(value)}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            self.fail(self.key(name), f"must be true or false, got {_show(value)}")
        return value

    def integer(self, name: str, default: int | None, low: int, high: int,
                required: bool = False) -> int | None:
        if name not in self.data:
            if required:
                self.fail(self.key(name), f"missing (an integer from {low} to {high})")
            self.taken.append(name)
            return default
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            self.fail(self.key(name), f"must be an integer from {low} to {high}, got {_show(value)}")
        return value

    def number(self, name: str, default: float | None, low: float, high: float,
               low_open: bool = False, whole: bool = False, required: bool = False) -> float | None:
        if name not in self.data:
            if required:
                self.fail(self.key(name), f"missing ({_range(low, high, low_open)})")
            self.taken.append(name)
            return default
        value = self.raw(name)
        return _check_number(self, self.key(name), value, low, high, low_open, whole)

    def seed(self, name: str, master: int, label: str) -> int:
        value = self.integer(name, None, 0, 2**63 - 1)
        return derive_seed(master, label) if value is None else value

    def refuse(self, name: str, why: str):
        """A key of the schema that this table's other values make meaningless."""
        if name in self.data:
            self.fail(self.key(name), why)
        self.taken.append(name)  # still listed among the accepted keys

    def done(self):
        unknown = [k for k in self.data if k not in self.taken]
        if unknown:
            accepted = ", ".join(dict.fromkeys(self.taken))
            where = f"[{self.path}]" if self.path else "the top level"
            self.fail(self.key(unknown[0]), f"unknown key; accepted in {where}: {accepted}")


def _check_number(table: _Table, key_path: str, value, low, high, low_open=False, whole=False):
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
          and (not whole or float(value).is_integer()))
    if not ok:
        what = _range(low, high, low_open) + (", a whole number of seconds" if whole else "")
        table.fail(key_path, f"must be {what}, got {_show(value)}")
    return float(value)


def _range(low, high, low_open) -> str:
    return f"a number {'>' if low_open else '>='} {low:g} and <= {high:g}"


def _show(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return _toml_string(value) if isinstance(value, str) else str(value)


def _choices(choices) -> str:
    return ", ".join(f'"{c}"' if isinstance(c, str) else f"{c:g}" for c in choices)


def load_scenario(path_or_name) -> Scenario:
    """A scenario from a TOML file, or a built-in by name (tools/scenarios/NAME.toml)."""
    text_path = str(path_or_name)
    path = Path(text_path)
    if not path.exists() and not text_path.endswith(".toml") and "/" not in text_path:
        if text_path not in builtin_scenarios():
            raise ScenarioError(f"unknown scenario {text_path!r}: not a file, and not a built-in "
                                f"({', '.join(builtin_scenarios())})")
        path = BUILTIN_DIR / f"{text_path}.toml"
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ScenarioError(f"{text_path}: cannot read the scenario: {error.strerror}") from None
    except UnicodeDecodeError as error:
        raise ScenarioError(f"{text_path}: not UTF-8 text ({error.reason})") from None
    return parse_scenario(text, source=str(path), default_name=path.stem)


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def builtin_path(name: str) -> Path:
    if name not in builtin_scenarios():
        raise ScenarioError(f"unknown built-in scenario {name!r}; known: {', '.join(builtin_scenarios())}")
    return BUILTIN_DIR / f"{name}.toml"


def parse_scenario(text: str, source: str = "<string>", default_name: str | None = None) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{source}: TOML syntax error: {error}") from None
    top = _Table(data, "", source)

    if default_name is not None and not _NAME_RE.match(default_name):
        default_name = None
    name = top.string("name", default_name, pattern=_NAME_RE, required=default_name is None)
    description = top.string("description", "")
    seed = top.integer("seed", 0, 0, 2**63 - 1)
    target_bis = top.number("target_bis", 50.0, 20.0, 80.0)
    phase = top.choice("phase", PHASES, "induction")
    induction_s = top.number("induction_s", DEFAULT_INDUCTION_S, 0.0, MAX_DURATION_S,
                             low_open=True, whole=True)
    if phase == "induction":
        top.refuse("maintenance_s", 'has no effect when phase = "induction"; '
                                    'use phase = "surgery" or "maintenance"')
        maintenance_s = 0.0
    else:
        maintenance_s = top.number("maintenance_s", DEFAULT_MAINTENANCE_S, 0.0, MAX_DURATION_S,
                                   low_open=True, whole=True)
    disturbance = top.choice("disturbance", tuple(PROFILES),
                             "none" if phase == "induction" else "realistic")
    events_seed = top.seed("events_seed", seed, "events")

    patient = _read_patient(top.sub("patient"), seed)
    noise = _read_noise(top.sub("noise"), seed)
    algorithm = _read_algorithm(top.sub("algorithm"), seed)
    pump = _read_pump(top.sub("pump"))
    bis = _read_bis(top.sub("bis"))
    clock = _read_clock(top.sub("clock"))

    scenario = Scenario(name=name, description=description, seed=seed, target_bis=target_bis,
                        phase=phase, induction_s=induction_s, maintenance_s=maintenance_s,
                        disturbance=disturbance, events_seed=events_seed, patient=patient,
                        noise=noise, algorithm=algorithm, pump=pump, bis=bis, clock=clock,
                        source=source)
    events = _read_events(top, scenario)
    top.done()
    return replace(scenario, events=tuple(sorted(events, key=lambda e: e.t_s)))


_CUSTOM = {  # key: (low, high, low_open)
    "age_yr": (1.0, 120.0, False),
    "height_cm": (50.0, 250.0, False),
    "weight_kg": (10.0, 300.0, False),
    "ec50_ug_ml": (0.0, 100.0, True),
    "e0": (0.0, 100.0, True),
    "emax": (0.0, 200.0, True),
    "gamma": (0.0, 20.0, True),
}
_CUSTOM_KEYS = ("age_yr", "height_cm", "weight_kg", "sex", "ec50_ug_ml", "e0", "emax", "gamma")
_PK_KEYS = tuple(PKSpec.__dataclass_fields__)


def _read_patient(table: _Table | None, master: int) -> PatientSpec:
    if table is None:
        return PatientSpec(table=NOMINAL_PATIENT)
    custom_keys = [k for k in _CUSTOM_KEYS + ("name", "pk") if table.has(k)]
    forms = []
    if table.has("table"):
        forms.append("table")
    if custom_keys:
        forms.append(f"custom demographics ({', '.join(custom_keys)})")
    if table.has("population"):
        forms.append("population")
    if len(forms) > 1:
        table.fail(table.path, f"give one of table, custom demographics or population, "
                               f"not {' and '.join(forms)}")
    drift_table = table.sub("ec50_drift")
    drift = None
    if drift_table is not None:
        drift = DriftSpec(seed=drift_table.seed("seed", master, "ec50_drift"),
                          cv=drift_table.number("cv", 0.10, 0.0, 1.0),
                          tau_s=drift_table.number("tau_s", 1800.0, 0.0, MAX_DURATION_S, low_open=True))
        drift_table.done()

    if table.has("population"):
        pop = table.sub("population")
        count = pop.integer("count", None, 1, 10000, required=True)
        pop_seed = pop.seed("seed", master, "population")
        base = pop.integer("base", NOMINAL_PATIENT, 1, len(PATIENTS))
        cv_table = pop.sub("cv")
        cv = ()
        if cv_table is not None:
            values = [(k, cv_table.number(k, None, 0.0, 2.0)) for k in DEFAULT_CV]
            cv = tuple((k, v) for k, v in values if v is not None)
            cv_table.done()
        pop.done()
        spec = PatientSpec(population=PopulationSpec(count, pop_seed, base, cv), ec50_drift=drift)
    elif table.has("table") or not forms:
        number = table.integer("table", NOMINAL_PATIENT, 1, len(PATIENTS))
        spec = PatientSpec(table=number, ec50_drift=drift)
    else:
        missing = [k for k in _CUSTOM_KEYS if not table.has(k)]
        if missing:
            table.fail(table.key(missing[0]), f"missing: a custom patient needs all of "
                                              f"{', '.join(_CUSTOM_KEYS)} (or give table = 1..{len(PATIENTS)})")
        values = {}
        for key in _CUSTOM_KEYS:
            if key == "sex":
                values[key] = table.choice("sex", SEXES, required=True)
            else:
                low, high, low_open = _CUSTOM[key]
                values[key] = table.number(key, None, low, high, low_open=low_open)
        name = table.string("name", "")
        pk = None
        pk_table = table.sub("pk")
        if pk_table is not None:
            pk = PKSpec(**{k: pk_table.number(k, None, 0.0, 1e4, low_open=True, required=True)
                           for k in _PK_KEYS})
            pk_table.done()
        spec = PatientSpec(**values, name=name, pk=pk, ec50_drift=drift)
        try:
            spec.build()
        except ValueError as error:
            table.fail(table.path, str(error))
    table.done()
    return spec


def _read_noise(table: _Table | None, master: int) -> NoiseSpec:
    if table is None:
        return NoiseSpec(seed=derive_seed(master, "noise"))
    spec = NoiseSpec(enabled=table.boolean("enabled", False), seed=table.seed("seed", master, "noise"))
    table.done()
    return spec


def _read_algorithm(table: _Table | None, master: int) -> AlgorithmSpec:
    if table is None:
        return AlgorithmSpec(seed=derive_seed(master, "algorithm"))
    name = table.choice("name", ALGORITHM_NAMES, "amcnfc")
    seed = table.seed("seed", master, "algorithm")
    settings = ()
    settings_table = table.sub("settings")
    if settings_table is not None:
        items = []
        for key, value in settings_table.data.items():
            key_path = settings_table.key(key)
            if not _BARE_KEY_RE.match(key):
                table.fail(key_path, "a setting's name must be letters, digits, '_' or '-'")
            items.append((key, _setting_value(settings_table, key_path, value)))
            settings_table.taken.append(key)
        settings = tuple(items)
    table.done()
    return AlgorithmSpec(name=name, seed=seed, settings=settings)


def _setting_value(table: _Table, key_path: str, value):
    """Numbers, booleans and strings, or arrays (nested) of numbers, e.g. AMCNFC's alpha_init."""
    if isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        if not math.isfinite(value):
            table.fail(key_path, f"must be a finite number, got {value}")
        return value
    if isinstance(value, list) and value:
        return tuple(_setting_array_item(table, key_path, v) for v in value)
    table.fail(key_path, f"must be a number, a boolean, a string or an array of numbers, "
                         f"got {_show(value)}")


def _setting_array_item(table, key_path, value):
    if isinstance(value, list) and value:
        return tuple(_setting_array_item(table, key_path, v) for v in value)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return value
    table.fail(key_path, f"an array setting must hold finite numbers (or arrays of them), "
                         f"got {_show(value)}")


def _read_pump(table: _Table | None) -> PumpSpec:
    if table is None:
        return PumpSpec()
    face = table.choice("face", PUMP_FACES, "can")
    concentration = table.number("concentration_mg_ml", 10.0, 0.0, 100.0, low_open=True)
    syringe = table.choice("syringe_ml", SYRINGES_ML, 50)
    fill = table.number("fill_ml", float(syringe), 0.0, float(syringe))
    spec = PumpSpec(face=face, concentration_mg_ml=concentration, syringe_ml=float(syringe),
                    fill_ml=fill, on_host_loss=table.choice("on_host_loss", HOST_LOSS, "stop"),
                    watchdog_ms=table.integer("watchdog_ms", DEFAULT_WATCHDOG_MS, *WATCHDOG_MS_RANGE),
                    rate_resolution_ml_h=table.number("rate_resolution_ml_h", 0.01, 0.0, 10.0,
                                                      low_open=True),
                    startup_delay=table.boolean("startup_delay", False),
                    swap_below_ml=table.number("swap_below_ml", 5.0, 0.0, float(syringe)))
    table.done()
    return spec


def _read_bis(table: _Table | None) -> BisSpec:
    if table is None:
        return BisSpec()
    spec = BisSpec(mode=table.choice("mode", BIS_MODES, "binary"),
                   processing=table.choice("processing", BIS_PROCESSING, "ideal"),
                   ascii_period_s=float(table.choice("ascii_period_s", ASCII_PERIODS_S, 5.0)))
    table.done()
    return spec


WINDOW_LIMIT_GONE = ("is gone: lockstep is a time-advance barrier now (time moves when every participant "
                     "is idle and every channel drained; no wall-clock window decides anything); a "
                     "participant that stalls is caught by clock.hang_guard_s (wall s, default 60)")


def _read_clock(table: _Table | None) -> ClockSpec:
    if table is None:
        return ClockSpec()
    mode = table.choice("mode", CLOCK_MODES, "lockstep")
    if mode == "lockstep":
        table.refuse("speed", 'applies to mode = "realtime" only (lockstep runs as fast as it can)')
        table.refuse("window_limit_s", WINDOW_LIMIT_GONE)
        spec = ClockSpec(mode=mode, hang_guard_s=table.number("hang_guard_s", 60.0, 0.0, 3600.0,
                                                              low_open=True))
    else:
        table.refuse("window_limit_s", WINDOW_LIMIT_GONE)
        table.refuse("hang_guard_s", 'applies to mode = "lockstep" only (in realtime time follows '
                                     'the wall clock)')
        spec = ClockSpec(mode=mode, speed=table.number("speed", 1.0, 0.0, 1000.0, low_open=True))
    table.done()
    return spec


def _read_events(top: _Table, scenario: Scenario) -> list[Event]:
    raw = top.raw("events", [])
    if not isinstance(raw, list):
        top.fail("events", "must be an array of tables: write each event as [[events]]")
    events = []
    for i, item in enumerate(raw):
        table = _Table(item, f"events[{i}]", top.source)
        t_s = table.raw("t_s")
        ok = (isinstance(t_s, (int, float)) and not isinstance(t_s, bool) and math.isfinite(t_s)
              and 0 <= t_s < scenario.duration_s)
        if not ok:
            table.fail(table.key("t_s"), ("missing; give" if t_s is None else "must be")
                       + f" a time within the session, >= 0 and < {scenario.duration_s:g} s"
                       + ("" if t_s is None else f", got {_show(t_s)}"))
        t_s = float(t_s)
        kind = table.choice("kind", tuple(EVENT_KINDS), required=True)
        if kind in _CAN_ONLY_KINDS and scenario.pump.face != "can":
            table.fail(table.key("kind"), f'"{kind}" needs the CAN bus, but pump.face = '
                                          f'"{scenario.pump.face}"')
        params = []
        for pname, spec in EVENT_KINDS[kind].items():
            key_path = table.key(pname)
            if not table.has(pname):
                table.taken.append(pname)
                if spec.required:
                    table.fail(key_path, f'missing: "{kind}" takes {_describe_params(kind)}')
                continue
            if spec.kind == "choice":
                value = table.choice(pname, spec.choices)
            else:
                value = table.number(pname, None, spec.low, spec.high, low_open=spec.low_open)
            params.append((pname, value))
        _check_wire(table, kind, dict(params), scenario)
        if kind == "syringe_volume" and dict(params)["volume_ml"] > scenario.pump.syringe_ml:
            table.fail(table.key("volume_ml"), f"must be at most the syringe's "
                                               f"{scenario.pump.syringe_ml:g} ml")
        note = table.string("note", "")
        expect_table = table.sub("expect")
        expect = _read_expect(expect_table) if expect_table is not None else None
        unknown = [k for k in table.data if k not in table.taken]
        if unknown:
            table.fail(table.key(unknown[0]), f'unknown key; "{kind}" takes {_describe_params(kind)} '
                                              f'(besides t_s, kind, note, expect)')
        events.append(Event(t_s=t_s, kind=kind, params=tuple(params), expect=expect, note=note))
    return events


def _check_wire(table: _Table, kind: str, params: dict, scenario: Scenario) -> None:
    """A fault on the pump's serial line needs the serial face; one on the bus, the CAN face."""
    face = scenario.pump.face
    key = "port" if "port" in params else "link"
    wire = params.get(key)
    if wire == "pump" and face != "serial":
        table.fail(table.key(key), f'"pump" is the Asena serial line, but pump.face = "{face}"'
                                   + (' (use link = "can")' if key == "link" else ""))
    if wire == "can" and face != "can":
        table.fail(table.key(key), f'"can" needs the CAN bus, but pump.face = "{face}"')


def _describe_params(kind: str) -> str:
    params = EVENT_KINDS[kind]
    if not params:
        return "no parameters"
    parts = []
    for name, p in params.items():
        what = _choices(p.choices) if p.kind == "choice" else _range(p.low, p.high, p.low_open)[2:]
        extra = (f", {p.note}" if p.note else "") + ("" if p.required else ", optional")
        parts.append(f"{name} ({what}{extra})")
    return ", ".join(parts)


def _read_expect(table: _Table) -> Expect:
    values = {}
    for name in EXPECT_KEYS:
        value = table.raw(name)
        key_path = table.key(name)
        if value is None:
            continue
        if name in ("within_s", "recovered_within_s"):
            value = _check_number(table, key_path, value, 0.0, MAX_DURATION_S, low_open=True)
        elif name in ("alarms", "operator_alarms"):
            if not isinstance(value, list) or not all(isinstance(a, str) and a for a in value):
                table.fail(key_path, f"must be an array of alarm names (strings), got {_show(value)}")
            value = tuple(value)
        elif name in ("record_complete", "loss_rate_bounded"):
            if not isinstance(value, bool):
                table.fail(key_path, f"must be true or false, got {_show(value)}")
        elif not isinstance(value, str) or not value.strip():
            table.fail(key_path, f"must be a non-empty string, got {_show(value)}")
        values[name] = value
    table.done()
    return Expect(**values)


# --- writing -------------------------------------------------------------------

def scenario_to_toml(scenario: Scenario) -> str:
    """The scenario as run, every default and derived seed explicit; parse_scenario of this
    text gives an equal Scenario."""
    s = scenario
    out = [f"# Scenario as run: every default and derived seed written out (tools/scenario.py).",
           ""]
    top = [("name", s.name), ("description", s.description), ("seed", s.seed),
           ("target_bis", s.target_bis), ("phase", s.phase), ("induction_s", s.induction_s)]
    if s.phase != "induction":
        top.append(("maintenance_s", s.maintenance_s))
    top += [("disturbance", s.disturbance), ("events_seed", s.events_seed)]
    _write_pairs(out, top)

    p = s.patient
    out.append("\n[patient]")
    if p.kind == "table":
        _write_pairs(out, [("table", p.table)])
    elif p.kind == "custom":
        _write_pairs(out, [(k, getattr(p, k)) for k in _CUSTOM_KEYS])
        if p.name:
            _write_pairs(out, [("name", p.name)])
        if p.pk is not None:
            out.append("\n[patient.pk]")
            _write_pairs(out, list(vars(p.pk).items()))
    else:
        pop = p.population
        out.append("\n[patient.population]")
        _write_pairs(out, [("count", pop.count), ("seed", pop.seed), ("base", pop.base)])
        if pop.cv:
            out.append("\n[patient.population.cv]")
            _write_pairs(out, list(pop.cv))
    if p.ec50_drift is not None:
        out.append("\n[patient.ec50_drift]")
        d = p.ec50_drift
        _write_pairs(out, [("cv", d.cv), ("tau_s", d.tau_s), ("seed", d.seed)])

    out.append("\n[noise]")
    _write_pairs(out, [("enabled", s.noise.enabled), ("seed", s.noise.seed)])
    out.append("\n[algorithm]")
    _write_pairs(out, [("name", s.algorithm.name), ("seed", s.algorithm.seed)])
    if s.algorithm.settings:
        out.append("\n[algorithm.settings]")
        _write_pairs(out, list(s.algorithm.settings))
    out.append("\n[pump]")
    _write_pairs(out, list(vars(s.pump).items()))
    out.append("\n[bis]")
    _write_pairs(out, list(vars(s.bis).items()))
    out.append("\n[clock]")
    c = s.clock
    _write_pairs(out, [("mode", c.mode), ("speed", c.speed) if c.mode == "realtime"
                       else ("hang_guard_s", c.hang_guard_s)])
    for event in s.events:
        out.append("\n[[events]]")
        pairs = [("t_s", event.t_s), ("kind", event.kind), *event.params]
        if event.note:
            pairs.append(("note", event.note))
        _write_pairs(out, pairs)
        if event.expect is not None:
            out.append("[events.expect]")
            _write_pairs(out, [(k, v) for k, v in vars(event.expect).items() if v is not None])
    return "\n".join(out) + "\n"


def _write_pairs(out: list[str], pairs) -> None:
    for key, value in pairs:
        out.append(f"{_toml_key(key)} = {_toml_value(value)}")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY_RE.match(key) else _toml_string(key)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write a non-finite number {value!r} to a scenario")
        return repr(value)  # shortest text that reads back as the same float
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a scenario")


def _toml_string(text: str) -> str:
    escapes = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
               "\r": "\\r"}
    parts = []
    for ch in text:
        if ch in escapes:
            parts.append(escapes[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            parts.append(f"\\u{ord(ch):04X}")
        else:
            parts.append(ch)
    return '"' + "".join(parts) + '"'
