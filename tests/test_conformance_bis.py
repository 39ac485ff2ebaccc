"""Protocol conformance of the BIS monitor's serial face, both modes (tools/conformance/bis.py).

1. `hil bis-monitor` runs as a separate process (binary; ASCII with a 1 s
   period), realtime at SPEED, and `hil conformance bis --endpoints FILE`
   passes: every clause passes or is n/a with a reason, exit status 0.
2. Broken devices: the rig runs in-process (a thread) with the BIS face
   subclassed to be wrong in one point; the clause for that point fails, with
   evidence saying why, while the device still runs (and, where the break
   leaves it able to, still answers a request).
3. The no-value clauses apply and pass when the sensor is off.
4. The command line: --bis-mode, --port, usage errors.
"""
from __future__ import annotations

import json
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

import emulators.bis_monitor as bis_monitor
from emulators.patient import NOMINAL_PATIENT, table_patient
from emulators.rig import Rig, RigConfig
from protocol import bis_binary as bb
from tools import cli
from tools.conformance import Target, get_suite, run_suite, spec_sections
from tools.conformance import bis

ROOT = Path(__file__).resolve().parents[1]
SPEED = 20
QUICK = {"reply_timeout_s": 0.2}    # broken devices: a missing reply need not be waited for long
ALL_IDS = [c.id for c in bis.SUITE.clauses]
ASCII_IDS = {i for i in ALL_IDS if i.startswith("BIS-1.")}
BINARY_IDS = {i for i in ALL_IDS if i.startswith("BIS-2.")}
NEEDS_A_FAULT = {"BIS-3.1", "BIS-4.3"}          # no sensor / no value: n/a on a healthy monitor
EXPECTED_NA = {"binary": ASCII_IDS | NEEDS_A_FAULT, "ascii": BINARY_IDS | NEEDS_A_FAULT}


# ----- 1. the suite passes against `hil bis-monitor` ---------------------------------------------------
def _start_daemon(run_dir: Path, *mode_args: str) -> tuple[subprocess.Popen, Path]:
    endpoints = run_dir / "endpoints.json"
    log = open(run_dir / "daemon.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "bis-monitor", *mode_args, "--clock", "realtime",
         "--speed", str(SPEED), "--endpoints", str(endpoints), "--run-dir", str(run_dir)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log)
    log.close()
    return proc, endpoints


def _wait_endpoints(proc: subprocess.Popen, path: Path, timeout_s: float = 20.0) -> Path:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            log = (path.parent / "daemon.log").read_text(errors="replace")
            raise AssertionError(f"hil bis-monitor ended ({proc.returncode}): {log}")
        assert time.monotonic() < deadline, "hil bis-monitor wrote no endpoints file"
        time.sleep(0.05)
    return path


@pytest.fixture(scope="module")
def daemons(tmp_path_factory):
    """Both modes, each in its own `hil bis-monitor` process (started together)."""
    started = {
        "binary": _start_daemon(tmp_path_factory.mktemp("bis-binary"), "--mode", "binary"),
        "ascii": _start_daemon(tmp_path_factory.mktemp("bis-ascii"), "--mode", "ascii", "--ascii-period", "1"),
    }
    try:
        yield {mode: _wait_endpoints(proc, path) for mode, (proc, path) in started.items()}
    finally:
        for proc, _ in started.values():
            proc.send_signal(signal.SIGTERM)
        for proc, _ in started.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture(scope="module")
def suite_runs(daemons, tmp_path_factory):
    """`hil conformance bis --endpoints FILE` against each daemon, both at once (separate processes)."""
    out_dir = tmp_path_factory.mktemp("bis-conformance")
    procs = {}
    for mode, endpoints in daemons.items():
        with open(out_dir / f"{mode}.out", "wb") as out:
            procs[mode] = subprocess.Popen(
                [sys.executable, "-m", "tools.cli", "conformance", "bis", "--endpoints", str(endpoints),
                 "--json", str(out_dir / f"{mode}.json")], cwd=ROOT, stdout=out, stderr=subprocess.DEVNULL)
    runs = {}
    for mode, proc in procs.items():
        status = proc.wait(90)
        report_path = out_dir / f"{mode}.json"
        report = json.loads(report_path.read_text()) if report_path.exists() else None
        runs[mode] = (status, (out_dir / f"{mode}.out").read_text(), report)
    return runs


@pytest.mark.parametrize("mode", ["binary", "ascii"])
def test_suite_passes_on_hil_bis_monitor(suite_runs, mode):
    status, out, report = suite_runs[mode]
    assert report is not None, out
    bad = {c["id"]: c["evidence"] for c in report["clauses"] if c["status"] == "fail"}
    assert not bad, f"clauses failed on the emulator:\n{json.dumps(bad, indent=1)}"
    assert status == 0
    assert [c["id"] for c in report["clauses"]] == ALL_IDS              # every clause ran, in order
    na = {c["id"]: c["evidence"] for c in report["clauses"] if c["status"] == "n/a"}
    assert set(na) == EXPECTED_NA[mode]
    other = "ascii" if mode == "binary" else "binary"
    assert all(f"{other} mode only" in na[i] for i in EXPECTED_NA[mode] - NEEDS_A_FAULT)
    assert all(c["evidence"] for c in report["clauses"])                # pass and n/a both say why
    for clause_id in ALL_IDS:                                           # the table has a row per clause
        assert re.search(rf"^{re.escape(clause_id)}\s+(pass|n/a)\s", out, re.M)
    n_pass = len(ALL_IDS) - len(na)
    assert f"{len(ALL_IDS)} clauses: {n_pass} pass, 0 fail, {len(na)} n/a" in out
    assert f"{mode} mode" in report["target"] and f"speed {SPEED}" in report["target"]
    evidence = {c["id"]: c["evidence"] for c in report["clauses"]}
    if mode == "binary":                                                # measured against the speed
        assert f"expected 50.0 ms = 1 s / speed {SPEED}" in evidence["BIS-2.10"]
    else:
        assert "TIME advances by 1 s" in evidence["BIS-1.13"]


# ----- 2. broken devices ------------------------------------------------------------------------------------
@contextmanager
def rig_with(tmp_path, monkeypatch, mode: str, face_class=bis_monitor.BisMonitorFace, setup=None):
    """The rig in a thread (realtime, SPEED, BIS monitor only), its BIS face replaced by `face_class`."""
    monkeypatch.setattr(bis_monitor, "BisMonitorFace", face_class)
    rig = Rig(RigConfig(patient=table_patient(NOMINAL_PATIENT), duration_s=10**6, pump_face="none",
                        bis_mode=mode, bis_ascii_period_s=1, clock="realtime", speed=SPEED, run_dir=tmp_path,
                        wait_for_control=False, control=False))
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


class Rewrite(bis_monitor.BisMonitorFace):
    """Every write of the face goes through `rewrite` (whole frames / whole records)."""

    def rewrite(self, data: bytes) -> bytes:
        return data

    def _write(self, data: bytes, sample: bool = False) -> bool:
        return super()._write(self.rewrite(bytes(data)), sample)


def is_pv(frame: bytes) -> bool:
    return frame[:2] == bb.START and len(frame) > 20 and struct.unpack_from("<I", frame, 12)[0] == 52


def reframe(frame: bytes, payload: bytes, length: int | None = None) -> bytes:
    """The frame with a new payload (and length field), its checksum made right."""
    seq, _, frame_type = struct.unpack_from("<HHH", frame, 2)
    body = struct.pack("<HHH", seq, len(payload) if length is None else length, frame_type) + payload
    return bb.START + body + struct.pack("<H", bb.checksum(body))


def pv_rewrite(change):
    class PvRewrite(Rewrite):
        def rewrite(self, data):
            return change(data) if is_pv(data) else data
    return PvRewrite


def _checksum_plus_one(frame):
    return frame[:-2] + struct.pack("<H", (struct.unpack("<H", frame[-2:])[0] + 1) & 0xFFFF)


def _length_field_plus_one(frame):
    return reframe(frame, frame[8:-2], length=len(frame) - 10 + 1)


def _data_length_121(frame):
    payload = bytearray(frame[8:-2])
    struct.pack_into("<H", payload, 10, 121)
    return reframe(frame, bytes(payload))


def _msg_seq_stuck(frame):
    payload = bytearray(frame[8:-2])
    struct.pack_into("<H", payload, 8, 7)
    return reframe(frame, bytes(payload))


class EveryTwoSeconds(bis_monitor.BisMonitorFace):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.period_s = 2


class StopIgnored(bis_monitor.BisMonitorFace):
    def _set_output(self, on, **fields):
        if on:
            super()._set_output(on, **fields)


class AcksWhatItRefuses(bis_monitor.BisMonitorFace):
    def _reply(self, message):
        super()._reply(bb.Ack(message.seq) if isinstance(message, bb.Nak) else message)


class NoNak(bis_monitor.BisMonitorFace):
    def _reply(self, message):
        if not isinstance(message, bb.Nak):
            super()._reply(message)


class FixChecksumPort:
    """The face's port, with the checksum of the frame at the start of each read made right."""

    def __init__(self, port):
        self._port = port

    def read_available(self, *args):
        data = bytearray(self._port.read_available(*args))
        if data[:2] == bb.START and len(data) >= 10:
            n = struct.unpack_from("<H", data, 4)[0]
            if len(data) >= 10 + n:
                struct.pack_into("<H", data, 8 + n, bb.checksum(bytes(data[2:8 + n])))
        return bytes(data)

    read = read_available

    def __getattr__(self, name):
        return getattr(self._port, name)


class ServesBadChecksums(bis_monitor.BisMonitorFace):
    def __init__(self, port, *args, **kwargs):
        super().__init__(FixChecksumPort(port), *args, **kwargs)


class DeafAfterBadFrame(bis_monitor.BisMonitorFace):
    """Garbage kills it: after the first bad frame it reads on but answers nothing, sends nothing."""

    def service(self, t_s):
        if self.decoder.stats.rejected:
            self.output_on = False
            self.port.read_available()
            return
        super().service(t_s)


def ascii_rewrite(change, kinds=("data",)):
    """A face whose records of `kinds` have their fields (list, trailing bar dropped) changed;
    `change` returns the new fields, or (fields, trailing_bar)."""
    class AsciiRewrite(Rewrite):
        def rewrite(self, data):
            out = []
            for raw in re.findall(rb"\x00[^\x00]*?\r\n", data):
                record = bis.Record(raw, 0.0)
                if record.kind in kinds:
                    result = change(record.fields)
                    fields, bar = result if isinstance(result, tuple) else (result, True)
                    raw = b"\x00" + "|".join(fields).encode() + (b"|" if bar else b"") + b"\r\n"
                out.append(raw)
            return b"".join(out)
    return AsciiRewrite


class GarbageStopsOutput(bis_monitor.BisMonitorFace):
    def _ascii_command(self, byte, t_s):
        if bytes([byte]) not in bis.ASCII_COMMANDS:
            self._set_output(False)
        super()._ascii_command(byte, t_s)


class IgnoresC(bis_monitor.BisMonitorFace):
    def _ascii_command(self, byte, t_s):
        if byte != ord("C"):
            super()._ascii_command(byte, t_s)


BREAKS = [
    # (mode, clause, the broken face, words in the failing evidence, a clause that must still pass or None)
    ("binary", "BIS-2.2", pv_rewrite(_checksum_plus_one), "the 16-bit sum gives", "BIS-2.9"),
    ("binary", "BIS-2.2", pv_rewrite(_length_field_plus_one), "the checksum fits a 132-byte payload", "BIS-2.9"),
    ("binary", "BIS-2.3", pv_rewrite(_data_length_121), "frame length 132 != 12 + 121", "BIS-2.9"),
    ("binary", "BIS-2.10", EveryTwoSeconds, "(expected 50.0 ms = 1 s / speed 20", "BIS-2.9"),
    ("binary", "BIS-2.11", pv_rewrite(_msg_seq_stuck), "FAILED: PROCESSED_VARS msg seqs [7, 7", "BIS-2.9"),
    ("binary", "BIS-2.5", StopIgnored, "PROCESSED_VARS in the 0.30 s after STOP_PROCESSED_VARS", "BIS-2.9"),
    ("binary", "BIS-2.6", AcksWhatItRefuses, "unknown message 4242 (seq", "BIS-2.9"),
    ("binary", "BIS-2.6", NoNak, "-> no reply (expected NAK", "BIS-2.9"),
    ("binary", "BIS-2.12", ServesBadChecksums, "checksum + 1, then SEND_REVISION_INFO: answered; the bad frame "
                                               "got ACK", "BIS-2.9"),
    ("binary", "BIS-2.12", DeafAfterBadFrame, "then SEND_REVISION_INFO: NOT answered", None),
    ("ascii", "BIS-1.11", ascii_rewrite(lambda f: [f[0], f[1][1:], *f[2:]]),
     "data field 1 '      10' is 8 wide (expected 9)", "BIS-1.1"),
    ("ascii", "BIS-1.8", ascii_rewrite(lambda f: (f, False)), "the last field is not followed by '|'", "BIS-1.1"),
    ("ascii", "BIS-1.11", ascii_rewrite(lambda f: f + ["       1"]), "36 fields (expected 35)", "BIS-1.1"),
    ("ascii", "BIS-1.10", ascii_rewrite(lambda f: f[:-1], kinds=("TIME",)), "34 field names (expected 35)",
     "BIS-1.1"),
    ("ascii", "BIS-1.13", EveryTwoSeconds, "FAILED: TIME advances by 2 s", "BIS-1.1"),
    ("ascii", "BIS-1.7", GarbageStopsOutput, "FAILED: output on, 256 non-command bytes: 0 data lines", "BIS-1.1"),
    ("ascii", "BIS-1.5", IgnoresC, "data lines from 0.1 s", "BIS-1.1"),
]


@pytest.mark.parametrize("mode, clause_id, face_class, why, still", BREAKS,
                         ids=[f"{b[1]}-{b[2].__name__}-{k}" for k, b in enumerate(BREAKS)])
def test_broken_face_fails_its_clause(tmp_path, monkeypatch, mode, clause_id, face_class, why, still):
    with rig_with(tmp_path, monkeypatch, mode, face_class) as (endpoints, rig_thread):
        report = run_suite(bis.SUITE, Target(endpoints=endpoints, options=QUICK),
                           [clause_id] + ([still] if still else []))
        results = {r.id: r for r in report.results}
        assert results[clause_id].status == "fail", results[clause_id].evidence
        assert why in results[clause_id].evidence
        if still:
            assert results[still].status == "pass", results[still].evidence     # still serving
        assert rig_thread.is_alive()                                             # still running
        assert not report.ok


# ----- 3. the no-value clauses apply when the device is in that state ----------------------------------------
@pytest.mark.parametrize("mode, marker", [("binary", "-32768"), ("ascii", "BISBIT 8000")])
def test_no_sensor_clauses_apply_and_pass(tmp_path, monkeypatch, mode, marker):
    def sensor_off(rig):
        rig.bis_model.set_sensor_off(True)
    with rig_with(tmp_path, monkeypatch, mode, setup=sensor_off) as (endpoints, _):
        report = run_suite(bis.SUITE, Target(endpoints=endpoints), ["BIS-3.1", "BIS-4.3"])
    status = {r.id: (r.status, r.evidence) for r in report.results}
    assert status["BIS-3.1"][0] == "pass" and "06001000" in status["BIS-3.1"][1], status
    assert status["BIS-4.3"][0] == "pass" and marker in status["BIS-4.3"][1], status


def test_no_value_clause_fails_on_a_wrong_marker(tmp_path, monkeypatch):
    """Sensor off, but the face writes -3276.8 where the spec says 0.0 (a channel without BIS)."""
    def invalid_text(fields):
        return fields[:8] + [" -3276.8" if x.strip() == "0.0" else x for x in fields[8:]]

    def sensor_off(rig):
        rig.bis_model.set_sensor_off(True)
    with rig_with(tmp_path, monkeypatch, "ascii", ascii_rewrite(invalid_text), sensor_off) as (endpoints, _):
        result = run_suite(bis.SUITE, Target(endpoints=endpoints), ["BIS-4.3"]).results[0]
    assert result.status == "fail" and "(no BIS) with values" in result.evidence, result.evidence


# ----- 4. the suite's registration and the command line ------------------------------------------------------
def test_suite_is_registered_and_cites_the_spec():
    assert get_suite("bis") is bis.SUITE
    sections = spec_sections(ROOT / bis.SUITE.spec_path)
    for c in bis.SUITE.clauses:
        number = c.spec_ref.split("§")[1].split(" ")[0]
        assert c.id.split("-")[1].split(".")[0] == number.split(".")[0]
        assert c.spec_ref.endswith(sections[number])


def test_cli_port_with_bis_mode(daemons, capsys):
    port = json.loads(daemons["ascii"].read_text())["bis"]
    status = cli.main(["conformance", "bis", "--port", port, "--bis-mode", "ascii", "--speed", str(SPEED),
                       "--clause", "BIS-1.1", "--clause", "BIS-1.11"])
    out = capsys.readouterr().out
    assert status == 0, out
    assert "2 clauses: 2 pass, 0 fail, 0 n/a" in out


@pytest.mark.parametrize("argv, message", [
    (("bis", "--port", "/dev/null"), "--bis-mode binary|ascii"),
    (("bis", "--port", "/dev/null", "--node-id", "3"), "bis is a serial device"),
    (("bis", "--port", "/a", "--clause", "BIS-9.1"), "unknown clause BIS-9.1"),
])
def test_cli_usage_errors_exit_2_with_one_line(capsys, argv, message):
    status = cli.main(["conformance", *argv])
    err = capsys.readouterr().err
    assert status == 2
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_cli_refuses_a_mode_the_endpoints_contradict(tmp_path, capsys):
    path = tmp_path / "endpoints.json"
    path.write_text(json.dumps({"clock": "realtime", "speed": 1, "bis": str(tmp_path / "bis"), "bis_mode": "binary"}))
    status = cli.main(["conformance", "bis", "--endpoints", str(path), "--bis-mode", "ascii"])
    err = capsys.readouterr().err
    assert status == 2 and "the endpoints say the monitor speaks binary" in err


def test_cli_bis_mode_choices(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["conformance", "bis", "--port", "/a", "--bis-mode", "hex"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--bis-mode" in err and len(err.strip().splitlines()) == 1


def test_suite_passes_on_the_rigs_defaults(tmp_path):
    """`hil rig` as a session starts it (both pump faces, binary BIS, realtime here), not
    only the monitor's own daemon: the same clauses pass."""
    from live_daemons import start_daemon
    daemon = start_daemon(tmp_path, "rig", "--clock", "realtime", "--speed", str(SPEED), "--no-wait")
    try:
        report_path = tmp_path / "bis.json"
        proc = subprocess.run([sys.executable, "-m", "tools.cli", "conformance", "bis", "--endpoints",
                               str(tmp_path / "endpoints.json"), "--json", str(report_path)],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        assert daemon.stop() == 0, daemon.log()[-3000:]
    report = json.loads(report_path.read_text())
    bad = {c["id"]: c["evidence"] for c in report["clauses"] if c["status"] == "fail"}
    assert not bad and proc.returncode == 0, (bad, proc.stdout[-2000:])
    assert {c["id"] for c in report["clauses"] if c["status"] == "n/a"} == EXPECTED_NA["binary"]
