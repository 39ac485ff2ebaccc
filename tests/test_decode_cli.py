"""`hil decode FORMAT FILE` on real captures and on captures made here."""
import csv
import io
import re
from pathlib import Path

import pytest

from protocol import bis_binary as bb
from tools.cli import main

FIXTURES = Path(__file__).parent / "fixtures" / "bis-vista-ascii"
CAPTURES = sorted(FIXTURES.glob("*.txt"))
# An intact record: NUL, a time and 34 more fields each closed by '|', CR LF.
INTACT_RE = re.compile(rb"\x00(\d\d)/(\d\d)/(\d{4}) (\d\d):(\d\d):(\d\d)((?:\|[^|\r\n\x00]*){34})\|\r\n")


def decode(capsys, fmt, path):
    status = main(["decode", fmt, str(path)])
    out, err = capsys.readouterr()
    return status, list(csv.DictReader(io.StringIO(out))), err


def test_captures_are_byte_identical_copies():
    assert len(CAPTURES) == 3
    shared = Path("/work/shared/captures/bis-vista-ascii")
    if shared.is_dir():
        for path in CAPTURES:
            assert path.read_bytes() == (shared / path.name).read_bytes()


@pytest.mark.parametrize("path", CAPTURES, ids=lambda p: p.name)
def test_bis_ascii_recovers_every_intact_record_of_the_real_captures(capsys, path):
    raw = path.read_bytes()
    intact = list(INTACT_RE.finditer(raw))
    status, rows, err = decode(capsys, "bis-ascii", path)
    assert status == 0
    data = [r for r in rows if r["record"] == "data"]
    assert len(data) == len(intact)
    for row, m in zip(data, intact):
        month, day, year, hh, mm, ss = (g.decode() for g in m.groups()[:6])
        assert row["time"] == f"{year}-{month}-{day}T{hh}:{mm}:{ss}"
        fields = [f.strip().decode() for f in m.group(7).split(b"|")[1:]]   # fields 1..34
        ch1 = fields[7:16]             # SR, SEF, BISBIT, BIS, TOTPOW, EMGLOW, SQI, IMPEDNCE, ARTF2
        assert float(row["sr"]) == float(ch1[0]) and float(row["sef"]) == float(ch1[1])
        assert row["bisbits"] == ch1[2] and row["artifact"] == ch1[8]
        assert float(row["bis"]) == float(ch1[3]) and float(row["totpow"]) == float(ch1[4])
        assert float(row["emg"]) == float(ch1[5]) and float(row["sqi"]) == float(ch1[6])
        assert int(row["impedance"]) == int(ch1[7])
        assert float(row["ch2_emg"]) == float(fields[16 + 5])
        assert row["ch12_artifact"] == fields[25 + 8]
    # every other line of the capture is either a decoded header or counted as rejected
    assert "rejected" in err and re.search(r"[1-9]\d* rejected", err)


def test_the_capture_with_headers_yields_its_two_intact_records(capsys):
    status, rows, _ = decode(capsys, "bis-ascii", FIXTURES / "COM1_02.07.2015_12.08.53.txt")
    assert [r["time"] for r in rows if r["record"] == "data"] == [
        "2015-07-02T12:23:53", "2015-07-02T12:23:58"]
    assert [r["record"] for r in rows].count("field_names") == 2


def test_bis_binary_capture(capsys, tmp_path):
    values = [dict(bis=45.3, sqi_pct=98.5, emglow_db=30.12, sr_pct=0.0),
              {}]                                             # second second: nothing valid
    frames = [bb.encode(bb.packet(bb.HostRequest.send_processed_vars()))]
    for i, v in enumerate(values):
        trend = bb.TrendBlock.from_values(**v)
        frames.append(bb.encode(bb.packet(bb.ProcessedVars(channels=(trend,) * 3), msg_seq=i)))
    broken = bytearray(frames[-1])
    broken[20] ^= 0x10
    capture = frames[0] + b"junk" + frames[1] + bytes(broken) + frames[2] + bb.encode(bb.Ack(9))
    path = tmp_path / "bis.bin"
    path.write_bytes(capture)
    status, rows, err = decode(capsys, "bis-binary", path)
    assert status == 0
    assert [r["record"] for r in rows] == [
        "request:SEND_PROCESSED_VARS", "processed_vars", "processed_vars", "ack"]
    first, second = rows[1], rows[2]
    assert (float(first["bis"]), float(first["sqi"]), float(first["emg"]), float(first["sr"])) == (
        45.3, 98.5, 30.12, 0.0)
    assert first["time"] == "" and (first["seq"], second["seq"]) == ("0", "1")
    assert (second["bis"], second["sqi"], second["emg"], second["sr"]) == ("", "", "", "")
    assert rows[3]["seq"] == "9"
    assert "1 rejected" in err


def test_asena_capture(capsys, tmp_path):
    pytest.importorskip("protocol.asena")
    # frames published in PROTOCOLS.md (CRCs checked there), with noise between them
    path = tmp_path / "asena.bin"
    path.write_bytes(b"!INF_START|38F3\r" + b"xx" + b"!INF_RATE^0.10^ml/h|D407\r"
                     + b"!INF_STOP|0000\r")
    status, rows, err = decode(capsys, "asena", path)
    assert status == 0
    assert rows == [{"index": "0", "command": "INF_START", "fields": "INF_START"},
                    {"index": "1", "command": "INF_RATE", "fields": "INF_RATE^0.10^ml/h"}]
    assert "1 rejected" in err


@pytest.mark.parametrize("args, message", [
    (["decode", "bis-morse", "x"], "bis-ascii, bis-binary, asena"),
    (["decode", "bis-ascii", "/nonexistent/capture.txt"], "cannot read"),
])
def test_usage_errors_name_the_problem_and_exit_2(capsys, args, message):
    assert main(args) == 2
    out, err = capsys.readouterr()
    assert out == "" and message in err
