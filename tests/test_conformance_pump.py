"""Protocol conformance of the pump's two faces (tools/conformance/).

1. `hil pump` runs as a separate process (realtime, --speed 10) and
   `hil conformance pump-serial|pump-can --endpoints FILE` passes: every
   clause passes or is n/a with a reason, and the exit status is 0. So does
   pump-serial against `hil pump --dialect gh` (as a real GH: the project
   extensions' clauses n/a) and against the Asena face of `hil rig` on its
   defaults (the scenario's pump, not `hil pump`'s).
2. Broken devices: the rig runs in-process (a thread) with a face subclassed
   to be wrong in one point; the clause for that point fails, with evidence
   saying why, and the device still answers afterwards.
3. The framework: exceptions and timeouts become failed verdicts, the report,
   the command line's usage errors.
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest

import emulators.pump_can as pump_can_face
import emulators.pump_serial as pump_serial_face
from emulators.canbus import CanHub
from emulators.patient import NOMINAL_PATIENT, table_patient
from emulators.pump_model import PumpConfig, SyringePump
from emulators.rig import Rig, RigConfig
from protocol import asena as a
from protocol import pump_profile as pp
from protocol.links import open_can
from tools import cli
from tools.conformance import (
    ClauseContext, Suite, Target, get_suite, not_applicable, passed,
    run_suite, spec_sections,
)
from tools.conformance import pump_can, pump_serial

ROOT = Path(__file__).resolve().parents[1]
SPEED = 10
NO_ALARM_NO_SYRINGE = {"ASENA-6.8", "ASENA-6.9"}     # the wire cannot cause them
# the devices under test: (suite, the command that runs the device, clauses n/a)
DEVICES = {
    "serial": ("pump-serial", ("pump", "--face", "serial"), NO_ALARM_NO_SYRINGE),
    "can": ("pump-can", ("pump", "--face", "can"), set()),
    "serial-gh": ("pump-serial", ("pump", "--face", "serial", "--dialect", "gh"),
                  NO_ALARM_NO_SYRINGE | {"ASENA-7.1", "ASENA-7.2"}),        # no project extensions
    "rig-serial": ("pump-serial", ("rig", "--pump", "serial", "--duration", str(10**6)), NO_ALARM_NO_SYRINGE),
    "rig-can": ("pump-can", ("rig", "--pump", "can", "--duration", str(10**6)), set()),
}


# ----- 1. the suites pass against `hil pump` (and the rig's pump) -------------------------------------
def _start_daemon(command: tuple, run_dir: Path) -> tuple[subprocess.Popen, Path]:
    endpoints = run_dir / "endpoints.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", *command, "--clock", "realtime", "--speed", str(SPEED),
         "--endpoints", str(endpoints), "--run-dir", str(run_dir)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return proc, endpoints


def _wait_endpoints(proc: subprocess.Popen, path: Path, timeout_s: float = 20.0) -> Path:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"{' '.join(proc.args[3:])} ended ({proc.returncode}): {proc.stderr.read().decode()}")
        assert time.monotonic() < deadline, f"{' '.join(proc.args[3:])} wrote no endpoints file"
        time.sleep(0.05)
    return path


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    """Every device of DEVICES, each in its own process (started together)."""
    started = {name: _start_daemon(command, tmp_path_factory.mktemp(f"device-{name}"))
               for name, (_, command, _) in DEVICES.items()}
    try:
        yield {name: _wait_endpoints(proc, path) for name, (proc, path) in started.items()}
    finally:
        for proc, _ in started.values():
            proc.send_signal(signal.SIGTERM)
        for proc, _ in started.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.mark.parametrize("device", list(DEVICES))
def test_suite_passes_on_the_emulated_pump(daemons, device, tmp_path, capsys):
    suite, _, expected_na = DEVICES[device]
    report_path = tmp_path / "report.json"
    status = cli.main(["conformance", suite, "--endpoints", str(daemons[device]), "--json", str(report_path)])
    out = capsys.readouterr().out
    report = json.loads(report_path.read_text())
    bad = {c["id"]: c["evidence"] for c in report["clauses"] if c["status"] == "fail"}
    assert not bad, f"clauses failed on the emulator:\n{json.dumps(bad, indent=1)}"
    assert status == 0
    ids = [c["id"] for c in report["clauses"]]
    assert ids == [c.id for c in get_suite(suite).clauses]          # every clause ran, in order
    na = {c["id"] for c in report["clauses"] if c["status"] == "n/a"}
    assert na == expected_na
    assert all(c["evidence"] for c in report["clauses"])            # pass and n/a both say why
    assert all(set(c) >= {"id", "title", "spec_ref", "status", "evidence", "duration_s"} for c in report["clauses"])
    for clause_id in ids:                                           # the table has a row per clause
        assert re.search(rf"^{re.escape(clause_id)}\s+(pass|n/a)\s", out, re.M)
    assert f"{len(ids)} clauses: {len(ids) - len(na)} pass, 0 fail, {len(na)} n/a" in out
    if device == "serial-gh":                                       # n/a, with a note saying why
        evidence = {c["id"]: c["evidence"] for c in report["clauses"]}
        for clause_id, name in (("ASENA-7.1", "INF_CONC"), ("ASENA-7.2", "ALARM_ACK")):
            assert f"{name} -> !ERROR^{name}^UNKNOWN_COMMAND^" in evidence[clause_id]
            assert "does not have the project's extension" in evidence[clause_id]


# ----- 2. broken devices ----------------------------------------------------------------------------------
@contextmanager
def rig_with(tmp_path, monkeypatch, face: str, face_class, setup=None):
    """The rig in a thread (realtime, SPEED), its pump face replaced by `face_class`."""
    if face == "serial":
        monkeypatch.setattr(pump_serial_face, "AsenaPumpFace", face_class)
    else:
        monkeypatch.setattr(pump_can_face, "CanopenPumpFace", face_class)
    rig = Rig(RigConfig(patient=table_patient(NOMINAL_PATIENT), duration_s=10**6, pump_face=face,
                        bis_monitor=False, clock="realtime", speed=SPEED, run_dir=tmp_path,
                        wait_for_control=False))
    if setup is not None:
        setup(rig)
    endpoints = rig.open()
    thread = threading.Thread(target=rig.run, name="rig", daemon=True)
    thread.start()
    try:
        yield endpoints, thread
    finally:
        rig.stop()
        thread.join(5)
        rig.close()


class FilteredPort:
    """The face's pty with the bytes it reads and/or writes rewritten."""

    def __init__(self, port, rx=None, tx=None):
        self._port, self._rx, self._tx = port, rx, tx

    def read(self):
        data = self._port.read()
        return self._rx(data) if data and self._rx else data

    def write(self, data):
        return self._port.write(self._tx(data) if self._tx else data)

    def __getattr__(self, name):
        return getattr(self._port, name)


def filtered_face(rx=None, tx=None):
    class Filtered(pump_serial_face.AsenaPumpFace):
        def __init__(self, port, *args, **kwargs):
            super().__init__(FilteredPort(port, rx, tx), *args, **kwargs)
    return Filtered


class ErrorRemap(pump_serial_face.AsenaPumpFace):
    """Sends `REMAP[code]` (an ErrorReply, or None: nothing) instead of the error reply `code`."""

    REMAP: dict = {}

    def _send(self, reply):
        code = getattr(getattr(reply, "code", None), "value", None)
        if code in self.REMAP:
            reply = self.REMAP[code](reply)
            if reply is None:
                return
        super()._send(reply)


def remap(code, make):
    return type(f"Remap{code}", (ErrorRemap,), {"REMAP": {code: make}})


class SlowReply(pump_serial_face.AsenaPumpFace):
    replies = 0

    def _send(self, reply):
        self.replies += 1
        if self.replies % 10 == 0:
            time.sleep(0.6)          # one reply in ten, past the host's 0.5 s
        super()._send(reply)


class Unprompted(pump_serial_face.AsenaPumpFace):
    def publish(self, t_s):
        super().publish(t_s)
        self.port.write(a.encode_reply(a.AlarmReply()))


class ChattyBeforeReplies(pump_serial_face.AsenaPumpFace):
    """An extra ALARM frame before every reply: a host must still find each answer."""

    def _answer(self, frame, t_s):
        self.port.write(a.encode_reply(a.AlarmReply()))
        return super()._answer(frame, t_s)


class QueriesFeedWatchdog(pump_serial_face.AsenaPumpFace):
    def _answer(self, frame, t_s):
        if self.remote:
            self.pump.host_alive(t_s)     # wrong: only REMOTE_CTRL^ENABLED^key keeps alive
        return super()._answer(frame, t_s)


class IgnoresExtraFields(pump_serial_face.AsenaPumpFace):
    def _answer(self, frame, t_s):
        if frame.command in ("INST_SERIALNO", "INF", "ALARM", "INF_START", "INF_VI") and frame.args:
            frame = a.AsenaFrame((frame.command,))
        return super()._answer(frame, t_s)


class ClampsRate(pump_serial_face.AsenaPumpFace):
    def _answer(self, frame, t_s):
        parsed = a.parse_command(frame, self.pump.rate_limit_ml_h)
        if self.remote and isinstance(parsed, a.ErrorReply) and parsed.code == a.ErrorCode.OUT_OF_RANGE:
            value = a.parse_decimal(frame.args[0], 2)
            clamped = min(max(value, a.RATE_MIN_ML_H), self.pump.rate_limit_ml_h)
            return a.RateReply(self.pump.set_rate(clamped))
        return super()._answer(frame, t_s)


class NoRemoteNeeded(pump_serial_face.AsenaPumpFace):
    def _answer(self, frame, t_s):
        if frame.command in ("REMOTE_CTRL", "REMOTE_CFG") or self.remote:
            return super()._answer(frame, t_s)
        self.remote = True
        try:
            return super()._answer(frame, t_s)
        finally:
            self.remote = False


class AnyKey(pump_serial_face.AsenaPumpFace):
    def _answer(self, frame, t_s):
        if frame.command == "REMOTE_CTRL" and frame.args[:1] == ("ENABLED",) and len(frame.args) == 2:
            frame = a.AsenaFrame(("REMOTE_CTRL", "ENABLED", self.key))
        return super()._answer(frame, t_s)


class OneDecimalRate(pump_serial_face.AsenaPumpFace):
    def _send(self, reply):
        if isinstance(reply, a.RateReply):
            self.port.write(a.encode_frame(("INF_RATE", f"{reply.rate_ml_h:.1f}", "ml/h")))
            return
        super()._send(reply)


def _lower_crc(data: bytes) -> bytes:
    return re.sub(rb"\|([0-9A-F]{4})\r", lambda m: b"|" + m.group(1).lower() + b"\r", data)


def _upper_crc(data: bytes) -> bytes:
    return re.sub(rb"\|([0-9A-Fa-f]{4})\r", lambda m: b"|" + m.group(1).upper() + b"\r", data)


def _pump_fault(rig):
    rig.pump.set_fault(True)         # AL_FAULT at the first tick: a stopping alarm


SERIAL_BREAKS = [
    # (clause, the broken face, words in the failing evidence, rig set-up)
    ("ASENA-2.1", filtered_face(tx=_lower_crc), "is not upper case", None),
    ("ASENA-2.4", filtered_face(rx=_upper_crc), "expected ERROR^?^BAD_FRAME", None),
    ("ASENA-2.5", filtered_face(rx=lambda d: d.replace(b"\x1b", b"")), "(expected none)", None),
    ("ASENA-3.1", SlowReply, "FAILED: 20 requests", None),
    ("ASENA-3.2", Unprompted, "!ALARM^AL_NOALM", None),
    ("ASENA-3.5", QueriesFeedWatchdog, "FAILED: AL_COMTO within", None),
    ("ASENA-4.7", OneDecimalRate, "expected INF_RATE^12.00^ml/h", None),
    ("ASENA-4.13", IgnoresExtraFields, "expected ERROR^INF^BAD_ARGUMENT", None),
    ("ASENA-6.1", remap("BAD_CRC", lambda r: None), "0 replies", None),
    ("ASENA-6.2", remap("BAD_FRAME", lambda r: a.error_reply("?", a.ErrorCode.BAD_CRC)), "BAD_CRC", None),
    ("ASENA-6.3", remap("UNKNOWN_COMMAND", lambda r: replace(r, command="?")), "expected ERROR^FOO^UNKNOWN", None),
    ("ASENA-6.5", ClampsRate, "changed", None),
    ("ASENA-6.6", NoRemoteNeeded, "expected ERROR^INF_RATE^NOT_REMOTE", None),
    ("ASENA-6.7", AnyKey, "expected ERROR^REMOTE_CTRL^BAD_KEY", None),
    ("ASENA-6.8", remap("ALARM_ACTIVE", lambda r: a.error_reply(r.command, a.ErrorCode.BAD_ARGUMENT)),
     "expected ERROR^INF_START^ALARM_ACTIVE", _pump_fault),
]


def test_a_request_finds_its_answer_past_frames_that_do_not_answer_it(tmp_path, monkeypatch):
    """The tester matches replies to commands (as a driver does): a pump that sends an extra
    frame before every reply fails 'one reply per command' and nothing else."""
    with rig_with(tmp_path, monkeypatch, "serial", ChattyBeforeReplies, None) as (endpoints, rig_thread):
        report = run_suite(pump_serial.SUITE, Target(endpoints=endpoints), ["ASENA-3.3", "ASENA-7.1", "ASENA-1.1"])
        results = {r.id: r for r in report.results}
        assert results["ASENA-3.3"].status == "fail" and "ALARM" in results["ASENA-3.3"].evidence
        assert results["ASENA-7.1"].status == "pass", results["ASENA-7.1"].evidence
        assert results["ASENA-1.1"].status == "pass", results["ASENA-1.1"].evidence
        assert rig_thread.is_alive()


@pytest.mark.parametrize("clause_id, face_class, why, setup", SERIAL_BREAKS, ids=[b[0] for b in SERIAL_BREAKS])
def test_broken_serial_face_fails_its_clause(tmp_path, monkeypatch, clause_id, face_class, why, setup):
    with rig_with(tmp_path, monkeypatch, "serial", face_class, setup) as (endpoints, rig_thread):
        report = run_suite(pump_serial.SUITE, Target(endpoints=endpoints), [clause_id, "ASENA-7.1"])
        results = {r.id: r for r in report.results}
        assert results[clause_id].status == "fail", results[clause_id].evidence
        assert why in results[clause_id].evidence
        assert results["ASENA-7.1"].status == "pass", results["ASENA-7.1"].evidence   # still serving
        assert rig_thread.is_alive()
        assert not report.ok


def test_alarm_active_clause_applies_and_passes_with_a_stopping_alarm(tmp_path, monkeypatch):
    with rig_with(tmp_path, monkeypatch, "serial", pump_serial_face.AsenaPumpFace, _pump_fault) as (endpoints, _):
        time.sleep(2.5 / SPEED)            # the fault is latched at the first ticks
        result = run_suite(pump_serial.SUITE, Target(endpoints=endpoints), ["ASENA-6.8"]).results[0]
    assert result.status == "pass", result.evidence
    assert "AL_FAULT" in result.evidence


class StatusWordWritable(pump_can_face.CanopenPumpFace):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.od[pp.STATUS_WORD.index].access_type = "rw"


class ConfigClamps(pump_can_face.CanopenPumpFace):
    def _on_write(self, index, subindex, od, data, **kw):
        if index in range(0x2000, 0x2008) and od.max is not None:
            value = od.decode_raw(data)
            data = od.encode_raw(min(max(value, od.min), od.max))
        return super()._on_write(index, subindex, od, data, **kw)


class RpdoSetpointClamped(pump_can_face.CanopenPumpFace):
    def _apply_setpoint(self, raw):
        top = round(self.pump.rate_limit_ml_h * pp.RATE_WIRE_PER_ML_H)
        return super()._apply_setpoint(min(raw, top))


class RpdoAppliedAtOnce(pump_can_face.CanopenPumpFace):
    def _on_rpdo(self, can_id, data, timestamp):
        super()._on_rpdo(can_id, data, timestamp)
        self.apply_pending(self._now_s)      # wrong: a synchronous RPDO waits for the SYNC


class NoBootUp(pump_can_face.CanopenPumpFace):
    def _send(self, can_id, data):
        if can_id == pp.HEARTBEAT_COB_BASE + self.node_id and bytes(data) == b"\x00":
            return
        super()._send(can_id, data)


class IgnoresNmtStop(pump_can_face.CanopenPumpFace):
    def _on_nmt(self, can_id, data, timestamp):
        if len(data) >= 2 and data[0] == 0x02:
            return
        super()._on_nmt(can_id, data, timestamp)


class HeartbeatEverySync(pump_can_face.CanopenPumpFace):
    def _od_raw(self, index, subindex):
        if index == pp.PRODUCER_HEARTBEAT_MS.index:
            return 1000                      # wrong: ignores what 0x1017 holds
        return super()._od_raw(index, subindex)


class IgnoresConsumerHeartbeat(pump_can_face.CanopenPumpFace):
    def _on_consumer_heartbeat(self, can_id, data, timestamp):
        pass


class NoEmcy(pump_can_face.CanopenPumpFace):
    def _emcy(self, code, flags):
        pass


class VarSubindexAnswered(pump_can_face.CanopenPumpFace):
    def _check_subindex(self, index, subindex):
        pass                                 # the LocalNode behaviour before the fix


CAN_BREAKS = [
    ("CAN-2.2", StatusWordWritable, "FAILED: 0x2110:00 (Status word, ro) written: written"),
    ("CAN-2.6", ConfigClamps, "FAILED: 0x2000 = 100001: written"),
    ("CAN-4.1", RpdoSetpointClamped, "expected SETPOINT_REFUSED, INFUSING at 200"),
    ("CAN-5.3", RpdoAppliedAtOnce, "expected STOPPED: not applied before the SYNC"),
    ("CAN-6.1", NoBootUp, "FAILED: boot-up missing"),
    ("CAN-6.5", IgnoresNmtStop, "FAILED: heartbeat 04 within"),
    ("CAN-7.1", HeartbeatEverySync, "FAILED: 0x1017 = 2000: "),
    ("CAN-7.3", IgnoresConsumerHeartbeat, "FAILED: EMCY 0x8130 within"),
    ("CAN-8.1", NoEmcy, "FAILED: EMCY 0xFF04 after a refused setpoint"),
    ("CAN-10.1", VarSubindexAnswered, "FAILED: read 0x2000:01: written"),
]


@pytest.mark.parametrize("clause_id, face_class, why", CAN_BREAKS, ids=[b[0] for b in CAN_BREAKS])
def test_broken_can_face_fails_its_clause(tmp_path, monkeypatch, clause_id, face_class, why):
    with rig_with(tmp_path, monkeypatch, "can", face_class) as (endpoints, rig_thread):
        report = run_suite(pump_can.SUITE, Target(endpoints=endpoints), [clause_id, "CAN-10.3"])
        results = {r.id: r for r in report.results}
        assert results[clause_id].status == "fail", results[clause_id].evidence
        assert why in results[clause_id].evidence
        assert results["CAN-10.3"].status == "pass", results["CAN-10.3"].evidence    # still serving
        assert rig_thread.is_alive()


class BenchPump(pump_can_face.CanopenPumpFace):
    """A pump on a bench bus, on its own clock: each SYNC it receives, in frame
    order, applies the cycle's RPDO and advances its clock; the face then answers
    that SYNC (TPDOs) and runs its tick (EMCY, heartbeat) at the new time."""

    PERIOD_S = 0.1
    ticks = 0

    @property
    def bench_t_s(self) -> float:
        return self.ticks * self.PERIOD_S

    def _on_sync_frame(self, can_id, data, timestamp):
        self.apply_pending(self.bench_t_s)
        self.pump.tick(self.bench_t_s, self.PERIOD_S)
        self.ticks += 1
        self._now_s = self.bench_t_s
        super()._on_sync_frame(can_id, data, timestamp)
        self.tick(self.bench_t_s)


def test_can_tester_produces_sync_on_a_bus_without_one():
    """No rig, no SYNC producer on the bus: the tester finds no SYNC, sends its
    own, and times the clauses by it."""
    period_s = BenchPump.PERIOD_S
    hub = CanHub().start()
    bus = open_can(dict(hub.can_config))
    pump = SyringePump(PumpConfig())
    face = BenchPump(bus, pump)
    stop = threading.Event()

    def device():
        while not stop.is_set():
            face.service(face.bench_t_s)
            time.sleep(0.001)
    thread = threading.Thread(target=device, daemon=True)
    thread.start()
    try:
        target = Target(can=dict(hub.can_config), node_id=pp.DEFAULT_NODE_ID,
                        options={"sync_wait_s": 0.3, "sync_period_s": period_s})
        report = run_suite(pump_can.SUITE, target, ["CAN-5.3", "CAN-6.4", "CAN-7.1"])
    finally:
        stop.set()
        thread.join(5)
        bus.shutdown()
        hub.stop()
    assert "the tester sends SYNC every 0.1 s" in report.target
    assert [r.status for r in report.results] == ["pass"] * 3, [r.evidence for r in report.results]
    assert face.stats["sync_rx"] >= 10
    assert "0x1017 = 200: 2 heartbeats in 4 SYNCs" in report.results[2].evidence   # 2 ticks of 100 ms


# ----- 3. the framework and the command line ------------------------------------------------------------------
class FakeContext(ClauseContext):
    pass


@contextmanager
def _fake_connect(target):
    yield FakeContext()


def _fake_suite() -> Suite:
    suite = Suite("fake", "a test suite", "protocol/spec/asena.md", _fake_connect, default_timeout_s=0.3)
    suite.add("ASENA-1.1", "raises", "1", lambda ctx: {}["missing"])
    suite.add("ASENA-1.2", "waits past its deadline", "1", lambda ctx: ctx.sleep(5))
    suite.add("ASENA-2.1", "returns no verdict", "2.1", lambda ctx: None)
    suite.add("ASENA-2.2", "not applicable", "2.2", lambda ctx: not_applicable("no such thing here"))
    suite.add("ASENA-2.3", "passes", "2", lambda ctx: passed("fine"))
    return suite


def test_runner_turns_exceptions_and_timeouts_into_failures(tmp_path):
    suite = _fake_suite()
    report = run_suite(suite, Target(port="nowhere"))
    got = {r.id: (r.status, r.evidence) for r in report.results}
    assert got["ASENA-1.1"][0] == "fail" and "KeyError" in got["ASENA-1.1"][1] and "test_conformance_pump.py" in got["ASENA-1.1"][1]
    assert got["ASENA-1.2"][0] == "fail" and "time limit (0.3 s) passed" in got["ASENA-1.2"][1]
    assert got["ASENA-2.1"][0] == "fail" and "instead of a Verdict" in got["ASENA-2.1"][1]
    assert got["ASENA-2.2"] == ("n/a", "no such thing here")
    assert got["ASENA-2.3"] == ("pass", "fine")
    assert [r.id for r in report.results] == [c.id for c in suite.clauses]
    assert not report.ok and report.counts() == {"pass": 1, "fail": 3, "n/a": 1}
    report.write_json(tmp_path / "r.json")
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["counts"]["fail"] == 3 and data["clauses"][4]["spec_ref"] == "asena.md §2 Frame"
    only = run_suite(suite, Target(port="nowhere"), ["asena-2.3"])
    assert [r.id for r in only.results] == ["ASENA-2.3"] and only.ok


def test_clause_registration_checks_ids_and_spec_sections():
    suite = _fake_suite()
    with pytest.raises(ValueError, match="section 9"):
        suite.add("ASENA-9.1", "x", "9", lambda ctx: passed())          # no §9 in asena.md
    with pytest.raises(ValueError, match="the id's section"):
        suite.add("ASENA-3.9", "x", "4", lambda ctx: passed())
    with pytest.raises(ValueError, match="registered twice"):
        suite.add("ASENA-2.3", "x", "2", lambda ctx: passed())
    with pytest.raises(ValueError, match="PREFIX"):
        suite.add("asena 1", "x", "1", lambda ctx: passed())
    with pytest.raises(ValueError, match="unknown clause ASENA-7.7"):
        suite.select(["ASENA-7.7"])


@pytest.mark.parametrize("suite_name", ["pump-serial", "pump-can"])
def test_every_clause_cites_an_existing_spec_section(suite_name):
    suite = get_suite(suite_name)
    sections = spec_sections(ROOT / suite.spec_path)
    for c in suite.clauses:
        number = c.spec_ref.split("§")[1].split(" ")[0]
        assert c.id.split("-")[1].split(".")[0] == number.split(".")[0]
        assert c.spec_ref.endswith(sections[number])


def _cli(capsys, *argv):
    status = cli.main(["conformance", *argv])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_cli_list_needs_no_device(capsys):
    status, out, _ = _cli(capsys, "pump-can", "--list")
    assert status == 0
    assert all(c.id in out for c in pump_can.SUITE.clauses)


@pytest.mark.parametrize("argv, message", [
    (("pump-serial",), "exactly one of --endpoints"),
    (("pump-serial", "--port", "/a", "--can", "{}"), "exactly one of"),
    (("pump-can", "--port", "/dev/ttyS0"), "pump-can is a CAN device"),
    (("pump-serial", "--port", "/nonexistent/port"), "cannot open serial port /nonexistent/port"),
    (("pump-can", "--can", "[1]"), "--can must be a JSON object"),
    (("pump-can", "--can", '{"interface": "nope"}'), "unknown interface 'nope'"),
    (("pump-can", "--can", '{"interface": "virtual"}', "--node-id", "200"), "--node-id must be 1..127"),
    (("pump-serial", "--port", "/a", "--clause", "ASENA-99.1"), "unknown clause ASENA-99.1"),
    (("pump-serial", "--endpoints", "/nonexistent.json"), "cannot read --endpoints"),
])
def test_cli_usage_errors_exit_2_with_one_line(capsys, argv, message):
    status, _, err = _cli(capsys, *argv)
    assert status == 2
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_cli_refuses_a_lockstep_device(tmp_path, capsys):
    path = tmp_path / "endpoints.json"
    path.write_text(json.dumps({"clock": "lockstep", "pump_serial": str(tmp_path / "pump")}))
    status, _, err = _cli(capsys, "pump-serial", "--endpoints", str(path))
    assert status == 2 and "lockstep" in err


def test_cli_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["conformance", "pump-can", "--speed", "fast"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1 and "--speed" in err
