"""Broken devices for the clauses tests/test_conformance_pump.py does not break
(issue 7: each clause is shown to fail when the emulator is wrong in that one point).

Same harness (imported from tests/test_conformance_pump.py): the rig in a thread,
its face subclassed to be wrong in one point; that clause fails with evidence
saying why, and a second clause shows the device still answers.

Most serial breaks rewrite the fields of one reply on its way out (re-framed with
a valid CRC, so only the point under test is wrong) or rewrite one command on its
way in. CAN breaks override one method of the face (or one object's SDO read/write).

With tests/test_conformance_pump.py, every clause of both suites has a broken
device except:
- ASENA-6.9 (INF_START without a syringe -> NO_SYRINGE): n/a on the emulator,
  which always has a confirmed syringe, so no break can make it fail.
"""
from __future__ import annotations

import re

import pytest

from canopen.objectdictionary import NUMBER_TYPES
from canopen.sdo.exceptions import SdoAbortedError

from protocol import asena as a
from protocol import pump_profile as pp
from tests import test_conformance_pump as base
from tests.test_conformance_pump import FilteredPort, filtered_face, pump_can_face, pump_serial_face, rig_with
from tools.conformance import Target, run_suite
from tools.conformance import pump_can, pump_serial

_FRAME = re.compile(rb"!([^|\r]*)\|[0-9A-Fa-f]{4}\r")


def reply_fields(rewrite):
    """A face whose replies pass through rewrite(fields) -> fields (re-framed, valid CRC)."""
    def tx(data: bytes) -> bytes:
        def one(m):
            fields = tuple(m.group(1).decode("latin-1").split("^"))
            return a.encode_frame(rewrite(fields))
        return _FRAME.sub(one, data)
    return filtered_face(tx=tx)


def when(head: tuple, change):
    """rewrite the reply whose first fields are `head` with change(list_of_fields)."""
    def rewrite(fields):
        if fields[:len(head)] != head:
            return fields
        f = list(fields)
        change(f)
        return tuple(f)
    return reply_fields(rewrite)


def _set(i, value):
    def change(f):
        f[i] = value
    return change


def command_rewrite(rewrite):
    """A face that reads each command frame as rewrite(frame) -> frame or a reply."""
    class Rewritten(pump_serial_face.AsenaPumpFace):
        def _answer(self, frame, t_s):
            got = rewrite(self, frame)
            if not isinstance(got, a.AsenaFrame):
                return got
            return super()._answer(got, t_s)
    return Rewritten


def _rx_replace(old: bytes, new: bytes):
    return filtered_face(rx=lambda d: d.replace(old, new))


def _crc_ignored(data: bytes) -> bytes:
    """Every incoming frame gets its CRC recomputed: the pump in effect checks none."""
    return _FRAME.sub(lambda m: a.encode_frame(m.group(1).decode("latin-1").split("^"))
                      if m.group(1) and m.group(1).isascii() and m.group(1).decode().isprintable()
                      and not m.group(1).startswith(b"^") else m.group(0), data)


class AnswersGarbage(pump_serial_face.AsenaPumpFace):
    """Replies BAD_FRAME to bytes that never started a frame (8-bit junk before any '!')."""

    def __init__(self, port, *args, **kwargs):
        def rx(data):
            if any(byte >= 0x80 for byte in data.split(b"!")[0]):
                port.write(a.encode_reply(a.error_reply("?", a.ErrorCode.BAD_FRAME)))
            return data
        super().__init__(FilteredPort(port, rx=rx), *args, **kwargs)


class KeepsRemote(pump_serial_face.AsenaPumpFace):
    def _answer(self, frame, t_s):
        reply = super()._answer(frame, t_s)
        if frame.command == "REMOTE_CTRL" and frame.args[:1] == ("DISABLED",):
            self.remote = True               # wrong: DISABLED must release
        return reply


def _refuse_rate(text, code):
    return command_rewrite(lambda face, fr: a.error_reply("INF_RATE", code)
                           if fr.command == "INF_RATE" and fr.args[:1] == (text,) else fr)


def _rate_arg(old, new):
    def rw(face, fr):
        if fr.command == "INF_RATE" and fr.args[:1] == (old,):
            return a.AsenaFrame(("INF_RATE", new, *fr.args[1:]))
        return fr
    return command_rewrite(rw)


def _unit_missing_ok(face, fr):
    if fr.command == "INF_RATE" and len(fr.args) == 1:
        return a.AsenaFrame(("INF_RATE", fr.args[0], "ml/h"))   # wrong: the unit is required
    return fr


def _wrong_key(face, fr):
    if fr.command == "REMOTE_CTRL" and fr.args[:1] == ("ENABLED",):
        return a.AsenaFrame(("REMOTE_CTRL", "ENABLED", "0000"))  # wrong: refuses the right key
    return fr


def _two_decimals(f):
    f[1] = f"{float(f[1]):.2f}"


def _lower_limit(f):
    f[1] = f"{float(f[1]) - 1:.2f}"


SERIAL_BREAKS = [
    # (clause, the broken face, words in the failing evidence)
    ("ASENA-1.1", when(("INST_SERIALNO",), _set(0, "INST_SERIAL")), "INST_SERIALNO -> !INST_SERIAL"),
    ("ASENA-2.2", when(("COMMS_PROTOCOL",), _set(0, "COMMS_PROTO")), "COMMS_PROTOCOL -> COMMS_PROTO"),
    ("ASENA-2.3", _rx_replace(b"!INF|4961\r", b"!INF|4962\r"), "!INF|4961<CR> -> !ERROR^?^BAD_CRC"),
    ("ASENA-2.6", _rx_replace(b"!INF_RA!", b"!INF_RA" + a.encode_frame(("INF_RATE",)) + b"!"),
     "the INF reply only"),
    ("ASENA-2.7", _rx_replace(b"!" + b"A" * 300 + b"|0000\r", b""), "0 replies"),
    ("ASENA-2.8", AnswersGarbage, "then INF -> replies ['ERROR', 'INF'] (expected INF only)"),
    ("ASENA-2.9", filtered_face(rx=_crc_ignored), "(byte 1 bit 0) -> ['!ERROR^HNF^UNKNOWN_COMMAND"),
    ("ASENA-3.3", reply_fields(lambda f: ("INF",) if f[:2] == ("ERROR", "NO_SUCH_COMMAND") else f),
     "replies for ['COMMS_PROTOCOL', 'INF_RATE', 'INF'"),
    ("ASENA-3.4", command_rewrite(_wrong_key), "BAD_KEY^wrong remote control key|"),
    ("ASENA-3.6", KeepsRemote, "expected ERROR^INF_RATE^NOT_REMOTE"),
    ("ASENA-4.1", when(("INST_SERIALNO",), lambda f: f.append("X")), "^X|"),
    ("ASENA-4.2", when(("COMMS_PROTOCOL",), _set(1, "Asena Rev 2.1.4")), "expected COMMS_PROTOCOL^Asena Rev 2.1.5"),
    ("ASENA-4.3", when(("COMMS_RESPONSE_MAX",), _set(2, "s")), "COMMS_RESPONSE_MAX^4000^s|"),
    ("ASENA-4.4", when(("REMOTE_CTRL", "ENABLED"), _set(2, "KEY1")), "ENABLED^KEY1"),
    ("ASENA-4.5", when(("REMOTE_CFG", "ENABLED"), lambda f: f.pop()), "^PERMIT^0|"),
    ("ASENA-4.6", when(("INF_RATE",), _set(2, "ml/hr")), "ml/hr"),
    ("ASENA-4.8", _refuse_rate("0.1", a.ErrorCode.OUT_OF_RANGE), "expected INF_RATE^0.10^ml/h"),
    ("ASENA-4.9", when(("INF",), lambda f: f.__setitem__(3, "SET") if f[3] == "HLD" else None), "HLD 0.00"),
    ("ASENA-4.10", when(("INF_VI",), _two_decimals), "expected INF_VI^0.000^ml"),
    ("ASENA-4.11", when(("SYRINGE_STATUS",), lambda f: f.__setitem__(2, f[2].strip())), "SYRINGE_STATUS -> !SYRINGE_STATUS^BD PLASTIPAK^50^CONF"),
    ("ASENA-4.12", when(("INF_RATE_MAX_SYRINGE",), _lower_limit), "limit 1199.00 (spec table 1200.00)"),
    ("ASENA-4.14", when(("ERROR", "INF_BOLUS"), _set(2, "NOT_REMOTE")), "expected ERROR^INF_BOLUS^UNKNOWN_COMMAND"),
    ("ASENA-4.15", _rate_arg("+5", "5"), "expected ERROR^INF_RATE^BAD_ARGUMENT"),
    ("ASENA-5.1", when(("INF",), _set(10, "mmhg")), "FAILED: pressure '8.00' 'mmhg'"),
    ("ASENA-5.2", when(("ALARM", "AL_NOALM"), _set(3, "-")), "extra '-'"),
    ("ASENA-6.4", command_rewrite(_unit_missing_ok), "expected ERROR^INF_RATE^BAD_ARGUMENT"),
    ("ASENA-7.1", when(("INF_CONC",), _two_decimals), "INF_CONC -> !INF_CONC^10.00^mg/ml"),
    ("ASENA-7.2", reply_fields(lambda f: ("ALARM_ACK",) if f[:2] == ("ERROR", "ALARM_ACK") else f),
     "expected ERROR^ALARM_ACK^NOT_REMOTE"),
]


@pytest.mark.parametrize("clause_id, face_class, why", SERIAL_BREAKS, ids=[b[0] for b in SERIAL_BREAKS])
def test_broken_serial_face_fails_its_clause(tmp_path, monkeypatch, clause_id, face_class, why):
    alive = "ASENA-4.2" if clause_id == "ASENA-7.1" else "ASENA-7.1"
    if clause_id == "ASENA-4.2":
        alive = "ASENA-4.6"
    with rig_with(tmp_path, monkeypatch, "serial", face_class) as (endpoints, rig_thread):
        report = run_suite(pump_serial.SUITE, Target(endpoints=endpoints), [clause_id, alive])
        results = {r.id: r for r in report.results}
        assert results[clause_id].status == "fail", results[clause_id].evidence
        assert why in results[clause_id].evidence, results[clause_id].evidence
        assert results[alive].status == "pass", results[alive].evidence          # still serving
        assert rig_thread.is_alive()


# ----- CAN ---------------------------------------------------------------------------------------
# the class itself: rig_with() monkeypatches the module's name with the broken one
_CanFace = pump_can_face.CanopenPumpFace


def can_face(name, **methods):
    return type(name, (_CanFace,), methods)


def reads(key_index, key_subindex, value_of):
    """index:subindex reads as value_of(face) (over SDO and for the node itself)."""
    key = (key_index, key_subindex)

    def _on_read(self, index, subindex, od, **kw):
        if (index, subindex) == key:
            return value_of(self)
        return _CanFace._on_read(self, index, subindex, od, **kw)
    return can_face(f"Reads{key_index:04X}", _on_read=_on_read)


def read_aborts(aborted_index):
    def _on_read(self, index, subindex, od, **kw):
        if index == aborted_index:
            raise SdoAbortedError(0x06020000)
        return _CanFace._on_read(self, index, subindex, od, **kw)
    return can_face(f"ReadAborts{aborted_index:04X}", _on_read=_on_read)


def write_accepted(accept):
    """An SDO write for which accept(face, index, sub, data) holds is taken without any check."""
    def _on_write(self, index, subindex, od, data, **kw):
        if accept(self, index, subindex, data):
            return
        return _CanFace._on_write(self, index, subindex, od, data, **kw)
    return can_face("WriteAccepted", _on_write=_on_write)


def write_refused(refused_index):
    def _on_write(self, index, subindex, od, data, **kw):
        if index == refused_index:
            raise SdoAbortedError(pp.ABORT_DEVICE_STATE)
        return _CanFace._on_write(self, index, subindex, od, data, **kw)
    return can_face("WriteRefused", _on_write=_on_write)


def word_filter(change):
    def _apply_command_word(self, word):
        _CanFace._apply_command_word(self, change(self, word))
    return can_face("WordFilter", _apply_command_word=_apply_command_word)


def sends(change):
    """Frames pass through change(face, can_id, data) -> data or None (not sent)."""
    def _send(self, can_id, data):
        data = change(self, can_id, bytes(data))
        if data is not None:
            _CanFace._send(self, can_id, data)
    return can_face("Sends", _send=_send)


_START, _STOP = int(pp.Command.START), int(pp.Command.STOP)


def _stop_loses_to_start(face, word):
    return word & ~_STOP if word & _START and word & _STOP else word


class StartNeverRefused(_CanFace):
    def _apply_command_word(self, word):
        super()._apply_command_word(word)
        self._command_refused = False        # wrong: a refused START sets COMMAND_REFUSED


class KeepsInfusingOutsideOperational(_CanFace):
    def _leave_operational(self):
        self._pending = None                 # wrong: leaving OPERATIONAL stops the pump


class SdoSetpointNotAborted(_CanFace):
    def _on_write(self, index, subindex, od, data, **kw):
        if index == pp.RATE_SETPOINT.index:
            self._apply_setpoint(od.decode_raw(data))     # wrong: a refusal must abort
            return
        return super()._on_write(index, subindex, od, data, **kw)


class ShortRpdoSilent(_CanFace):
    def _on_rpdo(self, can_id, data, timestamp):
        if len(data) < 6:
            return                           # wrong: a short RPDO sends EMCY 0x8210
        super()._on_rpdo(can_id, data, timestamp)


class TransmissionTypeIgnored(_CanFace):
    def _od_raw(self, index, subindex):
        if index in pp.TPDO_COMM and subindex == 2:
            return 1                         # wrong: every SYNC whatever 0x180x:02 says
        return super()._od_raw(index, subindex)


class ResetCommunicationResetsAll(_CanFace):
    def _reset(self, node):
        super()._reset(node=True)            # wrong: reset communication keeps the configuration


class TpdoInPreOperational(_CanFace):
    def on_sync(self, t_s):
        super().on_sync(t_s)
        if self.state == pp.NMT_PRE_OPERATIONAL:
            self._send(pp.TPDO_COB_BASES[0] + self.node_id, bytes(6))


class SyncCounterIgnored(_CanFace):
    def _on_sync_frame(self, can_id, data, timestamp):
        super()._on_sync_frame(can_id, b"", timestamp)    # wrong: every SYNC as one without a counter


class NmtForAnyNode(_CanFace):
    def _on_nmt(self, can_id, data, timestamp):
        if len(data) >= 2 and data[1] not in (0, self.node_id):
            data = bytes([data[0], self.node_id])
        super()._on_nmt(can_id, data, timestamp)


class MonitorsFromTheStart(_CanFace):
    def _enter(self, state):
        super()._enter(state)
        time_ms = self._od_raw(pp.CONSUMER_HEARTBEAT_1.index, 1) & 0xFFFF
        if state == pp.NMT_OPERATIONAL and time_ms and not self._monitoring:
            self._model(self.pump.arm_watchdog, time_ms / 1000, self._now_s)   # wrong: before a heartbeat
            self._monitoring = True


class ShortNmtObeyed(_CanFace):
    def _on_nmt(self, can_id, data, timestamp):
        if len(data) == 1:
            data = bytes(data) + b"\x00"     # wrong: an NMT frame without a node byte is malformed
        super()._on_nmt(can_id, data, timestamp)


class WrongLengthTaken(_CanFace):
    """SDO writes of a number are fitted to the type's size instead of aborted 0x06070010."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        set_data, node = self.node.set_data, self.node

        def fitted(index, subindex, data, check_writable=False):
            var = node._find_object(index, subindex)
            if var.data_type in NUMBER_TYPES:
                data = (bytes(data) + bytes(8))[:len(var) // 8]
            return set_data(index, subindex, data, check_writable)
        self.node.set_data = fitted


def _tpdo2_dropped(face, can_id, data):
    return None if can_id == pp.TPDO_COB_BASES[1] + face.node_id else data


def _operational_beat_wrong(face, can_id, data):
    return b"\x7f" if can_id == pp.HEARTBEAT_COB_BASE + face.node_id and data == b"\x05" else data


CAN_BREAKS = [
    ("CAN-1.1", reads(0x1005, 0, lambda f: 0x81), "0x1005:00 = 0x00000081"),
    ("CAN-2.1", read_aborts(pp.NEAR_EMPTY_THRESHOLD.index), "FAILED: 0x2005:00 (Near-empty threshold [0.001 ml]): abort"),
    ("CAN-2.3", write_refused(pp.OCCLUSION_LIMIT.index), "FAILED: 0x2006:00 (Occlusion pressure limit [mmHg]) = F4 01: abort 0x08000022"),
    ("CAN-2.4", reads(0x1018, 1, lambda f: f.od[0x1018][1].default + 1), "FAILED: 0x1018:01 = 1 (expected 0 (EDS))"),
    ("CAN-2.5", write_accepted(lambda f, i, s, d: (i, s) == (0x1003, 0) and d == b"\x00"), "FAILED: then 0x1003:00 = 1 (expected 0)"),
    ("CAN-2.7", write_accepted(lambda f, i, s, d: i == pp.RATE_MIN.index), "0x2003 = 0x2004 = 120000: written (expected abort 0x06090036)"),
    ("CAN-2.8", write_accepted(lambda f, i, s, d: i == pp.CONCENTRATION.index and f.pump.running),
     "0x2000 = 10000 while infusing: written (expected abort 0x08000022)"),
    ("CAN-2.9", write_accepted(lambda f, i, s, d: (i, s) == (0x1400, 2)), "0x1400:02 = 0xF1: written (expected abort 0x06090030)"),
    ("CAN-3.1", word_filter(_stop_loses_to_start), "FAILED: START and STOP rise together"),
    ("CAN-3.2", StartNeverRefused, "(expected STOPPED|COMMAND_REFUSED)"),
    ("CAN-3.3", KeepsInfusingOutsideOperational, "FAILED: NMT enter pre-operational: 0x0001 (INFUSING)"),
    ("CAN-3.4", word_filter(lambda f, w: w & ~int(pp.Command.CLEAR_VOLUME)), "FAILED: CLEAR_VOLUME edge: infused"),
    ("CAN-4.2", SdoSetpointNotAborted, "0x2101 = 120001: written (expected abort 0x06090031)"),
    ("CAN-5.1", reads(pp.RPDO1_COMM, 2, lambda f: 255), "transmission type 255 (expected 2 and 1)"),
    ("CAN-5.2", sends(_tpdo2_dropped), "(expected [('0x190', 6), ('0x290', 8)"),
    ("CAN-5.4", ShortRpdoSilent, "FAILED: 4-byte RPDO1: no EMCY 0x8210"),
    ("CAN-5.5", TransmissionTypeIgnored, "FAILED: TPDO1 with type 2: 6 in 6 SYNCs (expected 3)"),
    ("CAN-6.2", ResetCommunicationResetsAll, "(expected 600 (kept))"),
    ("CAN-6.3", TpdoInPreOperational, "TPDOs over 3 SYNCs (expected none)"),
    ("CAN-6.4", sends(_operational_beat_wrong), "FAILED: heartbeat 05 missing"),
    ("CAN-6.6", NmtForAnyNode, "FAILED: NMT pre-operational to node 17"),
    ("CAN-7.2", MonitorsFromTheStart, "EMCY 0x8130"),
    ("CAN-9.1", write_accepted(lambda f, i, s, d: i == pp.COB_ID_SYNC.index and d[3] & 0x40),
     "0x1005 = 0x40000080, bit 30 (produce): written (expected abort 0x06090030)"),
    ("CAN-9.2", SyncCounterIgnored, "(expected none (malformed))"),
    ("CAN-10.2", WrongLengthTaken, "0x2000 written 2 bytes: written (expected abort 0x06070010)"),
    ("CAN-10.3", ShortNmtObeyed, "(expected still OPERATIONAL)"),
]


@pytest.mark.parametrize("clause_id, face_class, why", CAN_BREAKS, ids=[b[0] for b in CAN_BREAKS])
def test_broken_can_face_fails_its_clause(tmp_path, monkeypatch, clause_id, face_class, why):
    # CAN-10.3 checks the operational heartbeat and REMOTE_OK too: a break of the heartbeat, or
    # of the consumer watchdog (armed before the host's first heartbeat, it can trip in 10.3's
    # own NMT start), uses CAN-2.4
    alive = "CAN-2.4" if clause_id in ("CAN-10.3", "CAN-6.4", "CAN-7.2") else "CAN-10.3"
    with rig_with(tmp_path, monkeypatch, "can", face_class) as (endpoints, rig_thread):
        report = run_suite(pump_can.SUITE, Target(endpoints=endpoints), [clause_id, alive])
        results = {r.id: r for r in report.results}
        assert results[clause_id].status == "fail", results[clause_id].evidence
        assert why in results[clause_id].evidence, results[clause_id].evidence
        assert results[alive].status == "pass", results[alive].evidence          # still serving
        assert rig_thread.is_alive()


NOT_BROKEN = {"ASENA-6.9"}     # see the module docstring


@pytest.mark.parametrize("suite, here, there", [
    (pump_serial.SUITE, SERIAL_BREAKS, base.SERIAL_BREAKS), (pump_can.SUITE, CAN_BREAKS, base.CAN_BREAKS)])
def test_every_clause_has_one_broken_device(suite, here, there):
    ids_here, ids_there = [b[0] for b in here], [b[0] for b in there]
    assert not set(ids_here) & set(ids_there)                   # one test per clause
    assert len(set(ids_here)) == len(ids_here)
    uncovered = {c.id for c in suite.clauses} - set(ids_here) - set(ids_there)
    assert uncovered == NOT_BROKEN & {c.id for c in suite.clauses}
