"""Benchmarks of the whole stack (never asserted: the machine is shared).

Each benchmark returns a dict of named figures; a figure measured over
repeated runs is a spread {"median", "min", "max", "runs"}, so `hil bench`
can print them or emit JSON. What is measured (issue 8):

1. the patient model: us per simulated second (one patient), patient-seconds
   per wall second (a population on the vectorised path), and beside them the
   peer package python-anesthesia-simulator in its own virtualenv (PEER_VENV),
   timed in the same run on the same patient;
2. lockstep bus sessions (rig and controller as processes, tools.session):
   simulated seconds per wall second of the rig's loop (its `rig_end.wall_s`)
   and of the whole session with process start-up, and the paper study's
   projected wall time;
3. the in-process runner (tools.inprocess) on the same scenario;
4. realtime sessions: tick jitter and control latency from the rig's tick log
   (`hil rig --tick-log`, ticks.csv) and the controller's log;
5. peak memory (max RSS, from os.wait4) of the rig and the controller in a
   one-hour lockstep session.

Wall times compared across processes are all time.time() (the rig's
ticks.csv and the controller's `wall_s`).
"""
from __future__ import annotations

import bisect
import csv
import dataclasses
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from emulators.patient import NOMINAL_PATIENT, PATIENTS, PatientModel, PopulationModel, virtual_patients

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "nominal-induction"       # AMCNFC, nominal patient, CAN pump, binary BIS, 900 s
PEER_PACKAGE = "python-anesthesia-simulator"
# control 0.9.4 (which the peer pins) imports numpy.linalg.linalg, gone in numpy 2.4.
PEER_REQUIREMENTS = (PEER_PACKAGE, "numpy<2.4")
PEER_VENV = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tiva-hil" / "peer-venv"
PEER_INSTALL_TIMEOUT_S = 900.0
# The paper study when tools.study cannot say (13 patients x 2 phases x 2 noise x 3 controllers).
STUDY_FALLBACK = ((78, 900.0), (78, 900.0 + 3600.0))    # (sessions, simulated s each)
STUDY_JOBS = 2


def _spread(values: list[float]) -> dict:
    ordered = sorted(values)
    return {"median": statistics.median(ordered), "min": ordered[0], "max": ordered[-1],
            "runs": len(ordered)}


def percentiles_ms(values_s: list[float]) -> dict | None:
    """p50, p99 and max in ms (nearest-rank percentiles); None with no values."""
    if not values_s:
        return None
    ordered = sorted(values_s)

    def rank(q: float) -> float:
        return ordered[min(len(ordered) - 1, max(0, int(np.ceil(q * len(ordered))) - 1))] * 1e3
    return {"p50": rank(0.50), "p99": rank(0.99), "max": ordered[-1] * 1e3, "count": len(ordered)}


# --- 1. the patient model and its peer --------------------------------------------------

def bench_patient(repeats: int = 7, steps: int = 20000, population: int = 1000,
                  population_steps: int = 600) -> dict:
    """One patient: us per simulated second; population: patient-seconds per wall second."""
    single = []
    for _ in range(repeats):
        model = PatientModel(PATIENTS[NOMINAL_PATIENT])
        step = model.step
        start = time.perf_counter()
        for _ in range(steps):
            step(20.0)
        single.append((time.perf_counter() - start) / steps * 1e6)
    patients = virtual_patients(population, seed=0)
    rates = np.full(population, 20.0)
    batched = []
    for _ in range(repeats):
        model = PopulationModel(patients)
        start = time.perf_counter()
        for _ in range(population_steps):
            model.step(rates)
        batched.append(population * population_steps / (time.perf_counter() - start))
    return {"patient_us_per_step": _spread(single),
            "population_patient_s_per_s": _spread(batched),
            "population_size": population}


# Run by the peer venv's python: times Patient.one_step (its cheapest path: no
# data frame, no noise) for the nominal patient at 20 mg/min of propofol, one
# run of `steps` steps for each line read, so that the bench can alternate its
# runs with those of our model (the machine's load changes from second to second).
PEER_SCRIPT = r"""
import json, sys, time
import importlib.metadata
import python_anesthesia_simulator as pas
args = json.loads(sys.argv[1])
p = args["patient"]
rate_mg_s = args["rate_mg_min"] / 60.0
print(json.dumps({"version": importlib.metadata.version(args["package"])}), flush=True)
for _ in sys.stdin:
    patient = pas.Patient([p["age_yr"], p["height_cm"], p["weight_kg"], 1 if p["sex"] == "M" else 0],
                          model_propo="Schnider", model_remi="Minto", ts=1,
                          hill_param=[p["ec50_ug_ml"], 12.5, p["gamma"], 0.0, p["e0"], p["emax"]],
                          save_data_bool=False)
    step = patient.one_step
    start = time.perf_counter()
    for _ in range(args["steps"]):
        step(u_propo=rate_mg_s, noise=False)
    us = (time.perf_counter() - start) / args["steps"] * 1e6
    ce = patient.c_es_propo
    print(json.dumps({"us_per_step": us, "ce_ug_ml": float(ce[0] if hasattr(ce, "__len__") else ce)}), flush=True)
"""


def peer_python(create: bool, venv: Path = PEER_VENV) -> tuple[Path | None, str]:
    """The peer venv's python, creating the venv (once) when asked; (None, why not) otherwise."""
    python = venv / "bin" / "python"
    ready = venv / ".installed"
    if ready.exists() and python.exists():
        return python, ""
    if not create:
        return None, f"no peer environment at {venv} yet (a full `hil bench` creates it)"
    try:
        if not python.exists():
            subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True,
                           text=True, timeout=120)
        out = subprocess.run([str(python), "-m", "pip", "install", "--quiet", *PEER_REQUIREMENTS],
                             capture_output=True, text=True, timeout=PEER_INSTALL_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError) as error:
        return None, f"could not create {venv}: {error}"
    if out.returncode != 0:
        tail = [line for line in out.stderr.splitlines() if "ERROR" in line or "error" in line][-1:]
        return None, f"pip could not install {PEER_PACKAGE}: {tail[0] if tail else 'exit ' + str(out.returncode)}"
    ready.write_text(" ".join(PEER_REQUIREMENTS) + "\n")
    return python, ""


def _our_us_per_step(steps: int) -> float:
    model = PatientModel(PATIENTS[NOMINAL_PATIENT])
    step = model.step
    start = time.perf_counter()
    for _ in range(steps):
        step(20.0)
    return (time.perf_counter() - start) / steps * 1e6


def bench_peer(repeats: int = 5, steps: int = 2000, create: bool = True, venv: Path = PEER_VENV,
               our_steps: int = 20000) -> dict:
    """The peer simulator's cost per step on the nominal patient, in its own venv, each
    of its runs right after one of ours: the ratio is taken pair by pair."""
    python, reason = peer_python(create, venv)
    if python is None:
        return {"available": False, "reason": reason}
    patient = dataclasses.asdict(PATIENTS[NOMINAL_PATIENT])
    patient.pop("pk", None)
    args = {"patient": patient, "rate_mg_min": 20.0, "steps": steps, "package": PEER_PACKAGE}
    try:
        peer = subprocess.Popen([str(python), "-c", PEER_SCRIPT, json.dumps(args)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    except OSError as error:
        return {"available": False, "reason": f"the peer did not start: {error}"}
    ours, theirs, ce = [], [], None
    try:
        version = json.loads(peer.stdout.readline() or "{}").get("version")
        for _ in range(repeats if version else 0):
            ours.append(_our_us_per_step(our_steps))
            peer.stdin.write("run\n")
            peer.stdin.flush()
            line = peer.stdout.readline()
            if not line:
                break
            result = json.loads(line)
            theirs.append(result["us_per_step"])
            ce = result["ce_ug_ml"]
    except (OSError, ValueError) as error:
        reason = f"the peer failed: {error}"
    finally:
        try:
            _, err = peer.communicate(timeout=30)      # closes its stdin: it ends
        except subprocess.TimeoutExpired:
            peer.kill()
            _, err = peer.communicate()
    if not theirs:
        last = (err.strip().splitlines() or ["no output"])[-1]
        return {"available": False, "reason": f"the peer failed: {last}"}
    model = PatientModel(PATIENTS[NOMINAL_PATIENT])
    for _ in range(steps):
        model.step(20.0)
    return {"available": True, "version": version, "python": str(python), "steps": steps,
            "peer_us_per_step": _spread(theirs), "ours_us_per_step": _spread(ours[:len(theirs)]),
            "ratio": _spread([t / o for t, o in zip(theirs, ours)]),
            # the same patient after the same infusion: both are Schnider + Hill
            "ce_ug_ml_after": {"peer": ce, "ours": model.ce_ug_ml}}


# --- process sessions -----------------------------------------------------------------

def bench_scenario(face: str = "can", duration_s: float | None = None, clock: str = "lockstep",
                   speed: float = 1.0):
    """The benchmark's scenario (nominal-induction) with a pump face, length and clock."""
    from tools.scenario import ClockSpec, load_scenario
    scenario = load_scenario(SCENARIO)
    changes = {"pump": dataclasses.replace(scenario.pump, face=face),
               "clock": ClockSpec(mode=clock, speed=speed) if clock == "realtime" else scenario.clock}
    if duration_s is not None:
        changes["induction_s"] = float(duration_s)
    return dataclasses.replace(scenario, **changes)


def rig_end(out_dir: Path) -> dict:
    """The rig's last word in events.jsonl (ticks, instants, wall_s of its loop)."""
    path = Path(out_dir) / "events.jsonl"
    for line in reversed(path.read_text().splitlines() if path.exists() else []):
        event = json.loads(line)
        if event.get("kind") == "rig_end":
            return event
    raise RuntimeError(f"no rig_end event in {path} (see rig.log there)")


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def lockstep_session(face: str, duration_s: float, out_dir: Path) -> dict:
    """One lockstep session through tools.session.run_session (as the study runs them)."""
    from tools.session import run_session
    scenario = bench_scenario(face, duration_s)
    cpu_before = _children_cpu_s()
    result = run_session(scenario, out_dir, plots=False)
    cpu_s = _children_cpu_s() - cpu_before
    if not result.ok:
        raise RuntimeError(f"the {face} lockstep session {result.status}: {'; '.join(result.problems)}")
    end = rig_end(out_dir)
    return {"sim_s": scenario.duration_s, "loop_wall_s": end["wall_s"], "session_wall_s": result.wall_s,
            "instants": end["instants"], "cpu_s": cpu_s}


def bench_lockstep(face: str, repeats: int, duration_s: float, work_dir: Path) -> dict:
    runs = [lockstep_session(face, duration_s, Path(work_dir) / f"lockstep-{face}-{i}") for i in range(repeats)]
    return {"face": face, "sim_s": duration_s, "runs": runs,
            "loop_sim_s_per_s": _spread([r["sim_s"] / r["loop_wall_s"] for r in runs]),
            "session_sim_s_per_s": _spread([r["sim_s"] / r["session_wall_s"] for r in runs]),
            "session_wall_s": _spread([r["session_wall_s"] for r in runs]),
            # wall time a session costs besides its ticks: process start-up, connect, stop
            "overhead_s": _spread([r["session_wall_s"] - r["loop_wall_s"] for r in runs]),
            # CPU of both processes over the session's wall time: cores one session keeps busy
            "cores_busy": _spread([r["cpu_s"] / r["session_wall_s"] for r in runs]),
            "instants": sum(r["instants"] for r in runs)}


def study_sessions() -> tuple[list[float], str]:
    """Simulated seconds of each session of the paper study, and where that came from."""
    try:
        from tools.study import paper_study_scenarios
        return [s.duration_s for s in paper_study_scenarios()], "tools.study.paper_study_scenarios()"
    except Exception:   # the study module is not there (yet): the numbers of issue 8
        return [d for n, d in STUDY_FALLBACK for _ in range(n)], "13 x 2 x 2 x 3 sessions (issue 8)"


def project_study(lockstep: dict, jobs: int = STUDY_JOBS, cores: int | None = None) -> dict:
    """The paper study's wall time from one face's per-session figures.

    Each session costs its overhead plus its ticks at the loop's rate. `jobs`
    sessions run at once, but no faster than the cores allow: a lockstep
    session keeps `cores_busy` cores busy (rig and controller take turns)."""
    durations, source = study_sessions()
    rate = lockstep["loop_sim_s_per_s"]["median"]
    overhead = lockstep["overhead_s"]["median"]
    serial_s = sum(overhead + d / rate for d in durations)
    cores = cores or os.cpu_count() or 1
    parallel = max(1.0, min(jobs, cores / max(lockstep["cores_busy"]["median"], 1e-9)))
    return {"sessions": len(durations), "simulated_s": sum(durations), "source": source, "jobs": jobs,
            "one_job_s": serial_s, "parallel_speedup": parallel, "wall_s": serial_s / parallel}


def vm_hwm_kb(pid: int) -> int:
    """A running process's peak resident memory (VmHWM, KiB); 0 once it has exited."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def run_processes(scenario, out_dir: Path, rig_args: tuple = (), wall_limit_s: float | None = None,
                  prefix: tuple = ()) -> dict:
    """Rig and controller as processes, as tools.session does, with extra rig options
    (and a command prefix for both). Peak memory: each one's VmHWM, read from /proc
    while it runs (ru_maxrss from wait4 would count this process's RSS at the fork:
    Linux keeps the pre-exec memory's high-water mark); CPU: os.wait4's rusage."""
    from tools.scenario import scenario_to_toml
    from tools.session import controller_command, rig_command, session_wall_limit_s
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("trend.csv", "events.jsonl", "controller.jsonl", "can.log", "ticks.csv"):
        (out_dir / stale).unlink(missing_ok=True)
    scenario_path = out_dir / "scenario.toml"
    scenario_path.write_text(scenario_to_toml(scenario))
    run_dir = Path(tempfile.mkdtemp(prefix="hil-bench-"))
    endpoints = run_dir / "endpoints.json"
    if wall_limit_s is None:
        wall_limit_s = session_wall_limit_s(scenario)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    commands = {"rig": [*prefix, *rig_command(scenario, scenario_path, out_dir, endpoints, run_dir), *rig_args],
                "controller": [*prefix, *controller_command(scenario, endpoints, out_dir / "controller.jsonl")]}
    procs, usage, status, peak_kb = {}, {}, {}, {}
    start = time.monotonic()
    rig_done_at = terminated_at = None
    try:
        for name, command in commands.items():
            with open(out_dir / f"{name}.log", "w") as log:
                procs[name] = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
                                               start_new_session=True)
        while len(usage) < len(procs):
            for name, proc in procs.items():
                if name not in usage:
                    peak_kb[name] = max(peak_kb.get(name, 0), vm_hwm_kb(proc.pid))
                    pid, code, ru = os.wait4(proc.pid, os.WNOHANG)
                    if pid:
                        proc.returncode = status[name] = os.waitstatus_to_exitcode(code)
                        usage[name] = ru
            now = time.monotonic()
            if "rig" in usage and rig_done_at is None:
                rig_done_at = now
            # the controller ends by itself within a second or so of the rig (endpoints file gone)
            stuck = (now - start > wall_limit_s or (rig_done_at is not None and now - rig_done_at > 10.0)
                     or ("rig" not in usage and status.get("controller", 0) != 0))
            if stuck and terminated_at is None:
                terminated_at = now
                for name, proc in procs.items():
                    if name not in usage:
                        proc.terminate()
            elif terminated_at is not None and now - terminated_at > 5.0:
                for name, proc in procs.items():
                    if name not in usage:
                        proc.kill()
            time.sleep(0.01)
    finally:
        for name, proc in procs.items():
            if name not in usage and proc.poll() is None:
                proc.kill()
                proc.wait()
        shutil.rmtree(run_dir, ignore_errors=True)
    wall_s = time.monotonic() - start
    if status.get("rig") != 0:
        raise RuntimeError(f"the rig exited with status {status.get('rig')} (see {out_dir / 'rig.log'})")
    return {"wall_s": wall_s, "status": status,
            "peak_rss_mb": {name: kb / 1024.0 for name, kb in peak_kb.items()},
            "cpu_s": {name: ru.ru_utime + ru.ru_stime for name, ru in usage.items()}}


# --- 4. realtime: jitter and latency from the records -------------------------------------

def read_ticks(path: Path) -> list[dict]:
    """ticks.csv (emulators.rig.TickLog) as dicts of k and floats (None where empty)."""
    with open(path, newline="") as f:
        return [{key: (int(value) if key == "k" else float(value) if value else None)
                 for key, value in row.items()} for row in csv.DictReader(f)]


def controller_times(path: Path) -> dict[str, list[float]]:
    """The wall times (time.time(), as the tick log) of the controller's `sample` and
    `decision` records, sorted. Matched to the rig's ticks by wall time, not by t_s:
    in realtime the controller's bus time starts when it joins, not at the rig's tick 0."""
    times: dict[str, list[float]] = {"sample": [], "decision": []}
    if not Path(path).exists():
        return times
    for line in Path(path).read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue        # a line cut short at the end
        if record.get("kind") in times:
            times[record["kind"]].append(record["wall_s"])
    for walls in times.values():
        walls.sort()
    return times


def _first_between(walls: list[float], low: float, high: float) -> float | None:
    i = bisect.bisect_left(walls, low)
    return walls[i] if i < len(walls) and walls[i] < high else None


def realtime_figures(ticks: list[dict], speed: float, controller: dict | None = None) -> dict:
    """Tick jitter and control latency in the closed loop's steady state: from the tick
    after the first one whose command reached the pump (before it the controller was
    still starting; its first cycle overlaps its own start-up and is reported apart).

    jitter (period jitter): how far each tick's period, from the previous tick's start
    to its own, is from Ts / speed; lateness: each tick's start minus its ideal wall
    time (tick 0's start + k Ts / speed), which also holds the rig's constant work
    between a window's end and the next tick; latency: the pump face receiving the
    tick's rate command minus the tick's BIS frame written; the controller's part from
    its log: the BIS frame to the controller's first sample record after it, and to its
    first decision after it (within the tick). `values` keeps the raw seconds, so that
    runs can be pooled."""
    closed = [row for row in ticks if row["command_wall_s"] is not None]
    figures = {"ticks": len(ticks), "closed_loop_ticks": 0, "jitter_ms": None, "lateness_ms": None,
               "latency_ms": None, "bis_to_controller_sample_ms": None, "bis_to_decision_ms": None,
               "first_cycle_latency_ms": None, "values": {"jitter": [], "latency": []}}
    if not ticks or not closed:
        return figures
    t0, period_s = ticks[0]["start_wall_s"], 1.0 / speed
    first = closed[0]
    if first["bis_wall_s"] is not None:
        figures["first_cycle_latency_ms"] = (first["command_wall_s"] - first["bis_wall_s"]) * 1e3
    loop = [row for row in ticks if row["k"] > first["k"]]
    by_k = {row["k"]: row for row in ticks}
    figures["closed_loop_ticks"] = len(loop)
    jitter = [abs(row["start_wall_s"] - by_k[row["k"] - 1]["start_wall_s"] - period_s)
              for row in loop if row["k"] - 1 in by_k]
    latency = [row["command_wall_s"] - row["bis_wall_s"] for row in loop
               if row["bis_wall_s"] is not None and row["command_wall_s"] is not None]
    figures["values"] = {"jitter": jitter, "latency": latency}
    figures["jitter_ms"] = percentiles_ms(jitter)
    figures["lateness_ms"] = percentiles_ms([row["start_wall_s"] - (t0 + row["k"] * period_s) for row in loop])
    figures["latency_ms"] = percentiles_ms(latency)
    if controller:
        for name, kind in (("bis_to_controller_sample_ms", "sample"), ("bis_to_decision_ms", "decision")):
            parts = []
            for row in loop:
                if row["bis_wall_s"] is None:
                    continue
                wall = _first_between(controller[kind], row["bis_wall_s"], row["bis_wall_s"] + period_s)
                if wall is not None:
                    parts.append(wall - row["bis_wall_s"])
            figures[name] = percentiles_ms(parts)
    return figures


def realtime_session(face: str, speed: float, duration_s: float, out_dir: Path) -> dict:
    scenario = bench_scenario(face, duration_s, clock="realtime", speed=speed)
    run = run_processes(scenario, out_dir, rig_args=("--tick-log",))
    figures = realtime_figures(read_ticks(Path(out_dir) / "ticks.csv"), speed,
                               controller_times(Path(out_dir) / "controller.jsonl"))
    return {**figures, "wall_s": run["wall_s"]}


def bench_realtime(face: str, speed: float, duration_s: float, repeats: int, work_dir: Path) -> dict:
    runs = [realtime_session(face, speed, duration_s, Path(work_dir) / f"realtime-{face}-x{speed:g}-{i}")
            for i in range(repeats)]
    out = {"face": face, "speed": speed, "sim_s": duration_s}
    for name in ("jitter_ms", "lateness_ms", "latency_ms", "bis_to_controller_sample_ms", "bis_to_decision_ms"):
        for stat in ("p50", "p99", "max"):
            values = [r[name][stat] for r in runs if r[name]]
            out[f"{name[:-3]}_{stat}_ms"] = _spread(values) if values else None
    # the ticks of all runs together: a p99 of a few hundred ticks rather than of each run's few dozen
    for name in ("jitter", "latency"):
        out[f"{name}_pooled_ms"] = percentiles_ms([v for r in runs for v in r["values"][name]])
    first = [r["first_cycle_latency_ms"] for r in runs if r["first_cycle_latency_ms"] is not None]
    out["first_cycle_latency_ms"] = _spread(first) if first else None
    out["runs"] = [{k: v for k, v in r.items() if k != "values"} for r in runs]
    return out


# The machine's own floor for realtime figures, in a process of its own: what a loop that
# does nothing but the rig's realtime wait (select until REALTIME_POLL_S before each
# deadline, then poll) sees, and how often a process that never sleeps loses its CPU for
# over 1 ms (a virtual machine's host taking the core away). No rig can do better.
FLOOR_SCRIPT = r"""
import json, selectors, socket, sys, time
args = json.loads(sys.argv[1])
period_s, ticks, poll_s = args["period_s"], args["ticks"], args["poll_s"]
selector = selectors.DefaultSelector()
idle, _ = socket.socketpair()
selector.register(idle, selectors.EVENT_READ)
start = time.monotonic()
starts = []
for k in range(1, ticks + 1):
    deadline = start + k * period_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        selector.select(left - poll_s if left > poll_s else 0)
    starts.append(time.monotonic())
jitter = [abs(b - a - period_s) for a, b in zip(starts, starts[1:])]
gaps, end = [], time.monotonic() + args["spin_s"]
last = time.monotonic()
while last < end:
    now = time.monotonic()
    if now - last > 0.001:
        gaps.append(now - last)
    last = now
print(json.dumps({"jitter": jitter, "stalls": gaps}))
"""


def bench_floor(period_s: float, ticks: int, spin_s: float) -> dict:
    """Period jitter of a bare loop with the rig's realtime wait, and the CPU stalls a
    busy process sees (count per second over 1 ms, p50/p99/max), in one subprocess."""
    from emulators.rig import REALTIME_POLL_S
    args = {"period_s": period_s, "ticks": ticks, "poll_s": REALTIME_POLL_S, "spin_s": spin_s}
    out = subprocess.run([sys.executable, "-c", FLOOR_SCRIPT, json.dumps(args)], capture_output=True, text=True,
                         timeout=period_s * ticks + spin_s + 60)
    if out.returncode != 0:
        raise RuntimeError(f"the floor benchmark failed: {out.stderr.strip().splitlines()[-1:]}")
    result = json.loads(out.stdout)
    return {"period_s": period_s, "ticks": ticks, "jitter_ms": percentiles_ms(result["jitter"]),
            "spin_s": spin_s, "stalls_per_s": len(result["stalls"]) / spin_s,
            "stall_ms": percentiles_ms(result["stalls"])}


# --- 5. memory --------------------------------------------------------------------------

def bench_memory(face: str, duration_s: float, work_dir: Path) -> dict:
    """Peak RSS of the rig and the controller over one lockstep session of duration_s."""
    scenario = bench_scenario(face, duration_s)
    out_dir = Path(work_dir) / f"memory-{face}"
    run = run_processes(scenario, out_dir)
    end = rig_end(out_dir)
    return {"face": face, "sim_s": duration_s, "rig_peak_rss_mb": run["peak_rss_mb"]["rig"],
            "controller_peak_rss_mb": run["peak_rss_mb"]["controller"], "session_wall_s": run["wall_s"],
            "loop_wall_s": end["wall_s"], "loop_sim_s_per_s": duration_s / end["wall_s"]}


# --- 3. in-process ----------------------------------------------------------------------

def bench_inprocess(repeats: int, duration_s: float | None = None) -> dict:
    from tools.inprocess import run_inprocess
    scenario = bench_scenario("can", duration_s)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        run_inprocess(scenario)
        rates.append(scenario.duration_s / (time.perf_counter() - start))
    return {"sim_s": scenario.duration_s, "sim_s_per_s": _spread(rates)}


# --- everything -------------------------------------------------------------------------

def machine() -> dict:
    from tools.study import machine_description
    info = machine_description()
    info["load_average_at_start"] = [round(v, 2) for v in os.getloadavg()]
    return info


@dataclasses.dataclass(frozen=True)
class BenchPlan:
    """How much to run: repeat counts and lengths (simulated seconds)."""

    patient_repeats: int = 7
    patient_steps: int = 20000
    peer: str = "create"                # "create": make the venv if missing; "existing": only if there; "skip"
    peer_repeats: int = 5
    peer_steps: int = 2000
    lockstep_repeats: int = 3
    lockstep_s: float = 900.0
    inprocess_repeats: int = 5
    # (face, speed, simulated s): at speed 1, 2 x 60 ticks pooled for the p99s
    realtime: tuple = (("can", 1.0, 60.0), ("can", 10.0, 300.0), ("serial", 1.0, 60.0), ("serial", 10.0, 300.0))
    realtime_repeats: int = 2
    memory_faces: tuple = ("can", "serial")
    memory_s: float = 3600.0
    floor: tuple = (0.1, 300, 20.0)     # the machine's floor: period s, ticks, busy-loop s
    headline_speed: float = 1.0         # the realtime run (CAN pump) of the realtime_* figures


FULL = BenchPlan()
QUICK = BenchPlan(patient_repeats=3, patient_steps=5000, peer="existing", peer_repeats=3, peer_steps=1000,
                  lockstep_repeats=1, inprocess_repeats=2, realtime=(("can", 1.0, 10.0), ("can", 10.0, 60.0)),
                  realtime_repeats=1, memory_faces=("can",), floor=(0.1, 50, 5.0))


def run_all(plan: BenchPlan = FULL, work_dir: Path | None = None, progress=None) -> dict:
    """Every benchmark in the plan; returns {"figures": medians by name, "details": ...}."""
    say = progress or (lambda message: None)
    own_dir = work_dir is None
    work_dir = Path(work_dir or tempfile.mkdtemp(prefix="hil-bench-"))
    details: dict = {"machine": machine(), "plan": dataclasses.asdict(plan),
                     "clock": "wall times across processes: time.time()"}
    try:
        say("patient model")
        details["patient"] = bench_patient(repeats=plan.patient_repeats, steps=plan.patient_steps)
        say("peer simulator")
        details["peer"] = (bench_peer(plan.peer_repeats, plan.peer_steps, create=plan.peer == "create")
                           if plan.peer != "skip" else {"available": False, "reason": "skipped by the plan"})
        details["lockstep"] = {}
        for face in ("can", "serial"):
            say(f"lockstep sessions, {face} pump")
            details["lockstep"][face] = bench_lockstep(face, plan.lockstep_repeats, plan.lockstep_s, work_dir)
        details["study"] = {face: project_study(details["lockstep"][face]) for face in ("can", "serial")}
        say("the machine's floor for realtime (a bare loop, a busy loop)")
        details["floor"] = bench_floor(*plan.floor)
        say("in-process runner")
        details["inprocess"] = bench_inprocess(plan.inprocess_repeats, plan.lockstep_s)
        details["realtime"] = []
        for face, speed, sim_s in plan.realtime:
            say(f"realtime, {face} pump, speed {speed:g}, {sim_s:g} s")
            details["realtime"].append(bench_realtime(face, speed, sim_s, plan.realtime_repeats, work_dir))
        details["memory"] = {}
        for face in plan.memory_faces:
            say(f"memory, {face} pump, {plan.memory_s:g} s lockstep")
            details["memory"][face] = bench_memory(face, plan.memory_s, work_dir)
    finally:
        if own_dir:
            shutil.rmtree(work_dir, ignore_errors=True)
    return {"figures": headline(details, plan.headline_speed), "details": details}


def headline(details: dict, realtime_speed: float = 1.0) -> dict:
    """The required figures (medians), by their JSON names."""
    patient, peer = details["patient"], details["peer"]
    figures = {"patient_us_per_step": patient["patient_us_per_step"]["median"],
               "population_patient_s_per_s": patient["population_patient_s_per_s"]["median"]}
    if peer.get("available"):
        figures["peer_us_per_step"] = peer["peer_us_per_step"]["median"]
        figures["peer_ratio"] = peer["ratio"]["median"]     # pair by pair, in the same seconds
    for face in ("can", "serial"):
        run = details["lockstep"][face]
        figures[f"lockstep_{face}_sim_s_per_s"] = run["loop_sim_s_per_s"]["median"]
        figures[f"lockstep_{face}_session_sim_s_per_s"] = run["session_sim_s_per_s"]["median"]
    figures["study_wall_s"] = details["study"]["can"]["wall_s"]
    figures["inprocess_sim_s_per_s"] = details["inprocess"]["sim_s_per_s"]["median"]
    run = next(r for r in details["realtime"] if r["face"] == "can" and r["speed"] == realtime_speed)
    for name, key in (("realtime_latency_p99_ms", "latency_pooled_ms"), ("realtime_jitter_p99_ms", "jitter_pooled_ms")):
        if not run[key]:
            raise RuntimeError(f"realtime at speed {realtime_speed:g}: no {key} (no command reached the pump "
                               f"after the first; see the records)")
        figures[name] = run[key]["p99"]
    memory = details["memory"]["can"]
    figures["rig_peak_rss_mb"] = memory["rig_peak_rss_mb"]
    figures["controller_peak_rss_mb"] = memory["controller_peak_rss_mb"]
    return figures
