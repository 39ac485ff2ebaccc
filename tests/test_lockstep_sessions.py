"""Lockstep as a time-advance barrier, end to end through the bus (issue 12).

The BIS cable is unplugged for 90 s at t = 450 s (patient 13, AMCNFC): on the
Asena pump as on the CAN pump, the controller keeps its own time, the pump never
loses remote control, and hold and fallback start at the same times. The same
session gives byte-identical records alone, beside CPU-bound processes and with
the controller stopped for a while; a controller stopped for longer than the
hang guard ends the session with an error naming it.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import multiprocessing
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from tools.records import PER_RUN_FIELDS
from tools.scenario import ClockSpec, load_scenario
from tools.session import run_session

FAULT = Path(__file__).parents[1] / "tools" / "scenarios" / "faults" / "bis-unplugged.toml"
LOSS_START_S, LOSS_S = 450, 90
HOLD_S, FALLBACK_AFTER_S = 15.0, 60.0


def scenario(face: str, bis_mode: str = "binary", **clock):
    base = load_scenario(FAULT)
    return dataclasses.replace(base, pump=dataclasses.replace(base.pump, face=face),
                               bis=dataclasses.replace(base.bis, mode=bis_mode),
                               clock=ClockSpec(**clock) if clock else base.clock)


def controller_events(out: Path) -> dict[str, float]:
    first = {}
    for line in (out / "controller.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record["kind"] == "event":
            first.setdefault(record["event"], record["t_s"])
    return first


def last_valid_sample_before(out: Path, t_s: float) -> float:
    last = None
    for line in (out / "controller.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record["kind"] == "sample" and record["fed"] and record["t_s"] < t_s:
            last = record["t_s"]
    return last


def trend(out: Path) -> list[dict]:
    with open(out / "trend.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def unplugged(tmp_path_factory):
    """The unplugged-cable session on each face and BIS mode, run once for the module."""
    root = tmp_path_factory.mktemp("unplugged")
    runs = {}
    for face, mode in (("can", "binary"), ("serial", "binary"), ("serial", "ascii")):
        out = root / f"{face}-{mode}"
        result = run_session(scenario(face, mode), out, plots=False)
        assert result.ok, result.problems
        runs[face, mode] = out
    return runs


@pytest.mark.parametrize("mode", ["binary", "ascii"])
def test_serial_pump_keeps_infusing_and_the_policy_runs_while_the_bis_cable_is_out(unplugged, mode):
    out = unplugged["serial", mode]
    rows = trend(out)
    during = [r for r in rows if LOSS_START_S <= int(r["t_s"]) < LOSS_START_S + LOSS_S]
    assert len(during) == LOSS_S
    assert all(float(r["rate_mg_min"]) > 0 for r in during)          # never a gap in delivery
    assert not any("COMMS_LOST" in r["alarms"] for r in rows)
    events = (out / "events.jsonl").read_text()
    assert "COMMS_LOST" not in events and "asena_remote_lost" not in events
    first = controller_events(out)
    last_valid = last_valid_sample_before(out, LOSS_START_S + 1)
    period = 1.0 if mode == "binary" else 5.0                         # one line period in ASCII
    assert abs(first["hold_started"] - (last_valid + HOLD_S)) <= period
    assert abs(first["fallback_started"] - first["hold_started"] - (FALLBACK_AFTER_S - HOLD_S)) <= 1.0


def test_hold_and_fallback_come_at_the_same_times_on_both_pumps(unplugged):
    can = controller_events(unplugged["can", "binary"])
    serial = controller_events(unplugged["serial", "binary"])
    for event in ("hold_started", "fallback_started", "bis_recovered"):
        assert abs(can[event] - serial[event]) <= 1.0, (event, can[event], serial[event])


def test_the_serial_pump_hears_a_keep_alive_every_second_without_bis(unplugged):
    out = unplugged["serial", "binary"]
    times = [json.loads(line)["t_s"] for line in (out / "controller.jsonl").read_text().splitlines()
             if '"keep_alive"' in line or ('"command"' in line and '"kept_alive": true' in line)]
    quiet = [t for t in times if LOSS_START_S + 2 <= t < LOSS_START_S + LOSS_S - 2]
    assert quiet, "no keep-alive while the BIS was out"
    gaps = [b - a for a, b in zip(quiet, quiet[1:])]
    assert max(gaps) <= 1.0 + 1e-9


def _burn(stop):
    while not stop.is_set():
        pass


def _comparable_events(out: Path) -> list[dict]:
    records = []
    for line in (out / "events.jsonl").read_text().splitlines():
        record = json.loads(line)
        for name in PER_RUN_FIELDS:
            record.pop(name, None)
        records.append(record)
    return records


def _controller_pid(log_path: Path) -> int | None:
    needle = str(log_path).encode()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmdline = Path("/proc", entry, "cmdline").read_bytes()
            except OSError:
                continue
            if needle in cmdline and b"controller" in cmdline:
                return int(entry)
    return None


def _stamps(text: str) -> list:
    """The t_s of every whole record in a piece of the controller's log (the first line may be
    cut by the piece, the last by a write in progress)."""
    out = []
    for line in text.splitlines()[1:]:
        try:
            out.append(json.loads(line).get("t_s"))
        except ValueError:
            continue
    return out


def _stop_controller_at(out: Path, t_s: float, stopped_s: float, done: list):
    """In a thread: once the controller's log passes t_s, SIGSTOP it for stopped_s."""
    log = out / "controller.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            tail = log.read_bytes()[-4000:].decode(errors="replace")
        except FileNotFoundError:
            tail = ""
        if any(isinstance(t, (int, float)) and t >= t_s for t in _stamps(tail)):
            pid = _controller_pid(log)
            if pid is not None:
                os.kill(pid, signal.SIGSTOP)
                time.sleep(stopped_s)
                os.kill(pid, signal.SIGCONT)
                done.append(pid)
            return
        time.sleep(0.002)


def test_the_record_is_the_same_alone_under_load_and_with_the_controller_stopped(tmp_path):
    s = scenario("serial")
    alone = run_session(s, tmp_path / "alone", plots=False)
    stop = multiprocessing.Event()
    burners = [multiprocessing.Process(target=_burn, args=(stop,)) for _ in range(2)]
    for p in burners:
        p.start()
    try:
        loaded = run_session(s, tmp_path / "loaded", plots=False)
    finally:
        stop.set()
        for p in burners:
            p.join()
    done: list = []
    stopper = threading.Thread(target=_stop_controller_at, args=(tmp_path / "stopped", 300.0, 5.0, done))
    stopper.start()
    stopped = run_session(s, tmp_path / "stopped", plots=False)
    stopper.join()
    assert done, "the controller was never stopped"
    assert alone.ok and loaded.ok and stopped.ok, (alone.problems, loaded.problems, stopped.problems)
    assert stopped.wall_s > 5.0
    reference = (tmp_path / "alone" / "trend.csv").read_bytes()
    for run in ("loaded", "stopped"):
        assert (tmp_path / run / "trend.csv").read_bytes() == reference, run
        assert _comparable_events(tmp_path / run) == _comparable_events(tmp_path / "alone"), run


def test_a_controller_stopped_longer_than_the_hang_guard_ends_the_session_naming_it(tmp_path):
    s = scenario("can", hang_guard_s=2.0)
    done: list = []
    stopper = threading.Thread(target=_stop_controller_at, args=(tmp_path / "hung", 200.0, 4.0, done))
    stopper.start()
    result = run_session(s, tmp_path / "hung", plots=False)
    stopper.join()
    assert done
    assert result.status == "rig failed"
    assert any("hang guard" in p and "controller" in p for p in result.problems), result.problems
    events = [json.loads(x) for x in (tmp_path / "hung" / "events.jsonl").read_text().splitlines()]
    guard = [e for e in events if e["kind"] == "hang_guard"]
    assert len(guard) == 1 and "controller (participant 1)" in guard[0]["error"]
    rows = trend(tmp_path / "hung")
    times = [int(r["t_s"]) for r in rows]
    assert times == list(range(len(times)))                   # complete up to the stall
    assert 200 <= guard[0]["t_s"] <= times[-1] + 1 < s.duration_s
