"""Broken devices for the BIS clauses tests/test_conformance_bis.py does not break (issue 7).

Each case serves the rig's BIS face subclassed to be wrong in one point, runs
that clause and asserts it fails with evidence naming the break, while the
rig keeps running and (where the break leaves it able to) still answers.
The harness (rig_with, Rewrite, pv_rewrite, reframe, ascii_rewrite, ...) is
imported from tests/test_conformance_bis.py.

Clauses BIS-3.1 (both modes) and BIS-4.3 (binary half; the ASCII half is in
tests/test_conformance_bis.py) need the sensor off: their own tests at the end.

Not broken here, and why:
- BIS-4.1 ASCII half: the rig's ASCII period is 1 s, so every TIME is a
  multiple of the period; an off-grid line cannot be produced without also
  changing the period (BIS-1.13's break). The binary half is broken below.
"""
from __future__ import annotations

import itertools
import re
import struct

import pytest

import emulators.bis_monitor as bis_monitor
from protocol import bis_binary as bb
from protocol.bis_binary import MessageId
from tools.conformance import Target, run_suite
from tools.conformance import bis

from tests.test_conformance_bis import QUICK, Rewrite, ascii_rewrite, is_pv, pv_rewrite, reframe, rig_with

PV_DATA = 20                    # frame offset of PROCESSED_VARS data (8 frame header + 12 payload header)
CH1 = PV_DATA + 48              # channel 1's trend block in the data
CH_SIZE = 24


# ----- binary breaks ---------------------------------------------------------------------------------
def _patch(frame: bytes, offset: int, fmt: str, value) -> bytes:
    """The frame with one field at `offset` (frame offset) replaced, its checksum made right."""
    data = bytearray(frame)
    struct.pack_into(fmt, data, offset, value)
    return reframe(frame, bytes(data[8:-2]))


def _bis_150(frame):
    return _patch(frame, CH1 + 6, "<h", 1500)           # BIS 150.0: above its 0-100 range


_samples_sent = itertools.count(1)


def _msg_seq_counts_samples(frame):
    """msg seq counts the samples sent (no jump across a stop), not the monitor's seconds."""
    return _patch(frame, 8 + 8, "<H", next(_samples_sent) % 65536)


class IgnoresRevisionRequest(bis_monitor.BisMonitorFace):
    def _binary_request(self, item, t_s):
        if getattr(item, "message_id", None) != MessageId.SEND_REVISION_INFO:
            super()._binary_request(item, t_s)


class IgnoresStart(bis_monitor.BisMonitorFace):
    def _set_output(self, on, **fields):
        if not on:
            super()._set_output(on, **fields)


class AcksRawEegSendsNothing(bis_monitor.BisMonitorFace):
    def _binary_request(self, item, t_s):
        if getattr(item, "message_id", None) == MessageId.SEND_RAW_EEG:
            self._reply(bb.Ack(item.frame_seq))
        else:
            super()._binary_request(item, t_s)


class RevisionAsText(Rewrite):
    """REVISION_INFO with its revisions as ASCII characters ('3', '3', '0', '0'), not digit bytes."""

    def rewrite(self, data):
        if data[:2] == bb.START and len(data) > 20 and struct.unpack_from("<I", data, 12)[0] == MessageId.REVISION_INFO:
            body = bytearray(data)
            for k in range(PV_DATA, PV_DATA + 24):
                body[k] = ord(str(body[k] % 10))
            return reframe(data, bytes(body[8:-2]))
        return data


class OutputStopsWhenReaderLeaves(bis_monitor.BisMonitorFace):
    def _note_reader(self):
        if getattr(self.port, "attached", None) is False:
            self._set_output(False)
        super()._note_reader()


# ----- ASCII breaks ----------------------------------------------------------------------------------
class IgnoresV(bis_monitor.BisMonitorFace):
    def _ascii_command(self, byte, t_s):
        if byte != ord("V"):
            super()._ascii_command(byte, t_s)


class NoFieldNamesOnD(Rewrite):
    """D answered with S_HDR3 only: the TIME header record is dropped."""

    def rewrite(self, data):
        return b"".join(r for r in re.findall(rb"\x00[^\x00]*?\r\n", data)
                        if bis.Record(r, 0.0).kind != "TIME")


class HeadersOnU(bis_monitor.BisMonitorFace):
    def _ascii_command(self, byte, t_s):
        if byte == ord("U"):
            super()._ascii_command(ord("D"), t_s)
        else:
            super()._ascii_command(byte, t_s)


class SwitchStartsOutput(bis_monitor.BisMonitorFace):
    def _ascii_command(self, byte, t_s):
        super()._ascii_command(byte, t_s)
        if byte == ord("E"):
            self._set_output(True, headers=False)


def _version_word_short(fields):
    return ["VERSION", *fields[1:]]                      # 7 wide, the spec says 8


def _label_renamed(fields):
    return [x.replace("Ch. 2", "Ch. 3") for x in fields]


def _bis_150_text(fields):
    return fields[:11] + ["   150.0"] + fields[12:]      # channel 1 BIS, above 100


BREAKS = [
    # (mode, clause, the broken face, words in the failing evidence, a clause that must still pass or None)
    ("binary", "BIS-2.1", IgnoresRevisionRequest, "SEND_REVISION_INFO -> no frame within", "BIS-2.4"),
    ("binary", "BIS-2.4", IgnoresStart, "SEND_PROCESSED_VARS: no PROCESSED_VARS within", "BIS-2.9"),
    ("binary", "BIS-2.7", AcksRawEegSendsNothing, "FAILED: 0 raw EEG messages in", "BIS-2.9"),
    ("binary", "BIS-2.8", pv_rewrite(_bis_150), "Ch. 1 BIS raw 1500 outside 0-1000", "BIS-2.9"),
    ("binary", "BIS-2.9", RevisionAsText, "revisions are digit bytes: 33333030", "BIS-2.4"),
    ("binary", "BIS-4.1", pv_rewrite(_msg_seq_counts_samples), "(+1) across", "BIS-2.9"),
    ("binary", "BIS-4.2", OutputStopsWhenReaderLeaves, "reopened without a request", "BIS-2.9"),
    ("ascii", "BIS-1.1", IgnoresV, "V -> nothing within", "BIS-1.4"),
    ("ascii", "BIS-1.2", ascii_rewrite(_version_word_short, kinds=("VERSION",)), "first field 'VERSION' (expected 'VERSION ', 8 wide)", "BIS-1.1"),
    ("ascii", "BIS-1.3", NoFieldNamesOnD, "['S_HDR3', 'data'] (expected ['S_HDR3', 'TIME'])", "BIS-1.1"),
    ("ascii", "BIS-1.4", HeadersOnU, "after U: ['S_HDR3', 'TIME'", "BIS-1.1"),
    ("ascii", "BIS-1.6", SwitchStartsOutput, "data lines after ENZX enzx (expected none", "BIS-1.1"),
    ("ascii", "BIS-1.9", ascii_rewrite(_label_renamed, kinds=("S_HDR3",)), "'Ch. 3   ' (expected 'Ch. 2'", "BIS-1.1"),
    ("ascii", "BIS-1.12", ascii_rewrite(_bis_150_text), "Ch. 1 BIS '150.0' outside 0-100", "BIS-1.1"),
    ("ascii", "BIS-4.2", OutputStopsWhenReaderLeaves, "reopened without a command", "BIS-1.1"),
]


@pytest.mark.parametrize("mode, clause_id, face_class, why, still", BREAKS,
                         ids=[f"{b[1]}-{b[2].__name__}-{k}" for k, b in enumerate(BREAKS)])
def test_broken_face_fails_its_clause(tmp_path, monkeypatch, mode, clause_id, face_class, why, still):
    with rig_with(tmp_path, monkeypatch, mode, face_class) as (endpoints, rig_thread):
        report = run_suite(bis.SUITE, Target(endpoints=endpoints, options=QUICK),
                           [clause_id] + ([still] if still else []))
        results = {r.id: r for r in report.results}
        assert results[clause_id].status == "fail", results[clause_id].evidence
        assert why in results[clause_id].evidence, results[clause_id].evidence
        if still:
            assert results[still].status == "pass", results[still].evidence     # still serving
        assert rig_thread.is_alive()                                             # still running
        assert not report.ok


# ----- BIS-3.1: sensor off, but channel 1's artifact mask lacks the no-sensor bit 0x1000 -----------------
def _mask_without_1000_binary(frame):
    return _patch(frame, CH1 + 20, "<I", 0x06000000)


def _mask_without_1000_ascii(fields):
    return fields[:16] + ["06000000"] + fields[17:]      # channel 1 ARTF


@pytest.mark.parametrize("mode, face_class", [("binary", pv_rewrite(_mask_without_1000_binary)),
                                              ("ascii", ascii_rewrite(_mask_without_1000_ascii))])
def test_no_sensor_clause_fails_on_a_wrong_mask(tmp_path, monkeypatch, mode, face_class):
    def sensor_off(rig):
        rig.bis_model.set_sensor_off(True)
    with rig_with(tmp_path, monkeypatch, mode, face_class, sensor_off) as (endpoints, rig_thread):
        still = "BIS-2.9" if mode == "binary" else "BIS-1.1"
        report = run_suite(bis.SUITE, Target(endpoints=endpoints, options=QUICK), ["BIS-3.1", still])
        results = {r.id: r for r in report.results}
        assert results["BIS-3.1"].status == "fail", results["BIS-3.1"].evidence
        assert "'06000000'" in results["BIS-3.1"].evidence and "06001000 each" in results["BIS-3.1"].evidence
        assert results[still].status == "pass", results[still].evidence
        assert rig_thread.is_alive()


def _bis_wrong_sentinel(frame):
    return _patch(frame, CH1 + 6, "<h", -4000)          # a no-value BIS, but not the sentinel -32768


def test_no_value_clause_fails_on_a_wrong_binary_sentinel(tmp_path, monkeypatch):
    def sensor_off(rig):
        rig.bis_model.set_sensor_off(True)
    with rig_with(tmp_path, monkeypatch, "binary", pv_rewrite(_bis_wrong_sentinel), sensor_off) as (endpoints, thread):
        report = run_suite(bis.SUITE, Target(endpoints=endpoints, options=QUICK), ["BIS-4.3", "BIS-2.9"])
        results = {r.id: r for r in report.results}
        assert results["BIS-4.3"].status == "fail", results["BIS-4.3"].evidence
        assert "Ch. 1 BIS raw -4000 (expected the sentinel -32768)" in results["BIS-4.3"].evidence
        assert results["BIS-2.9"].status == "pass", results["BIS-2.9"].evidence
        assert thread.is_alive()
