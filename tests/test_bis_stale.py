"""The `bis_stale` fault (emulators/faults.py, emulators/bis_monitor.py
`freeze_output`): the monitor goes on at its pace but every frame is the exact
bytes of the last one it sent before the fault, stamp and all; then fresh
frames, numbered as if it had counted all along. Driven as the rig drives it
(tests/bis_minirig.py with a fault timeline) and read on the wire by a raw
pyserial host; and the fault's schema (tools/scenario.py, validate_fault)."""
from __future__ import annotations

import datetime
import struct
import time
from pathlib import Path

import pytest
import serial

from bis_minirig import MiniRig, script_bis
from emulators.bis_monitor import DEFAULT_EPOCH
from emulators.faults import FaultError, FaultTimeline, validate_fault
from protocol import bis_ascii as ba
from protocol import bis_binary as bb
from tools.scenario import ScenarioError, load_scenario, parse_scenario

FAULTS_DIR = Path(__file__).resolve().parents[1] / "tools" / "scenarios" / "faults"


# -- a raw host ----------------------------------------------------------------------------
def open_host(path) -> serial.Serial:
    return serial.Serial(str(path), 57600, timeout=0)


def read_quiet(ser: serial.Serial, first_wait_s: float = 0.3, quiet_s: float = 0.05) -> bytes:
    """Everything that arrives until the line has been quiet for quiet_s."""
    data = b""
    deadline = time.monotonic() + first_wait_s
    last = None
    while True:
        chunk = ser.read(4096)
        now = time.monotonic()
        if chunk:
            data += chunk
            last = now
        elif (last is not None and now - last >= quiet_s) or (last is None and now >= deadline):
            return data
        time.sleep(0.005)


def frames_by_hand(raw: bytes) -> list[bytes]:
    """Split binary monitor output into frames by the length field; assert every checksum."""
    frames, i = [], 0
    while i < len(raw):
        assert raw[i:i + 2] == b"\xba\xab", f"frame start expected at {i}"
        n = struct.unpack_from("<H", raw, i + 4)[0]
        frame = raw[i:i + 10 + n]
        assert len(frame) == 10 + n
        assert sum(frame[2:-2]) & 0xFFFF == struct.unpack_from("<H", frame, len(frame) - 2)[0]
        frames.append(frame)
        i += 10 + n
    return frames


def decode_one(frame: bytes):
    decoder = bb.BisBinaryDecoder()
    (item,) = decoder.feed(frame)
    assert decoder.stats.rejected == 0 and decoder.stats.skipped_bytes == 0
    return item


def pv(frame: bytes) -> bb.DataPacket:
    item = decode_one(frame)
    assert isinstance(item, bb.DataPacket) and isinstance(item.message, bb.ProcessedVars)
    return item


def ascii_records(raw: bytes) -> list[bytes]:
    """ASCII monitor output split into records, each NUL, text, CR LF, as sent."""
    assert raw.startswith(b"\x00") and raw.endswith(b"\r\n")
    return [b"\x00" + chunk for chunk in raw.split(b"\x00")[1:]]


def fault_entries(rig, kind: str) -> list[dict]:
    return [fields for k, fields in rig.fault_log if k == kind]


@pytest.fixture
def make_rig(tmp_path):
    made = []

    def make(faults, **kwargs):
        rig = MiniRig(tmp_path / f"bis{len(made)}", faults=faults, **kwargs)
        host = open_host(rig.path)
        made.append((rig, host))
        return rig, host

    yield make
    for rig, host in made:
        host.close()
        rig.close()


# -- binary --------------------------------------------------------------------------------
def test_binary_stale_repeats_the_last_frame_byte_for_byte_at_the_usual_pace(make_rig):
    rig, host = make_rig([(10, "bis_stale", {"duration_s": 5})], mode="binary")
    host.write(bb.encode(bb.packet(bb.HostRequest.send_processed_vars(), frame_seq=7, msg_seq=7)))
    assert decode_one(read_quiet(host)) == bb.Ack(7)
    per_tick = []
    for t in range(20):
        if t == 12:   # a request in the window: obeyed, but its ACK is not sent (the buffer is frozen)
            host.write(bb.encode(bb.packet(bb.HostRequest.send_processed_vars(), frame_seq=8, msg_seq=8)))
            rig.serve_until(lambda: rig.face.counters()["requests"] == 2)
        assert rig.tick() == [True]
        frames = frames_by_hand(read_quiet(host))
        assert len(frames) == 1, f"t = {t}: one frame a second, got {len(frames)}"
        per_tick.append(frames[0])

    last = per_tick[9]                              # the last frame before the fault (t = 9)
    for t in range(10, 15):                         # the fault: from the tick 10 to the tick 15
        assert per_tick[t] == last, f"t = {t}: not the frozen frame"
    packets = {t: pv(per_tick[t]) for t in (*range(10), *range(15, 20))}
    assert len({per_tick[t] for t in packets}) == len(packets), "outside the window every frame is new"
    for t, p in packets.items():
        assert p.msg_seq == t                                   # the monitor's second count, all along
        assert p.message.channels[2].bis == pytest.approx(script_bis(t))   # fresh values
    # the frame sequence counts every frame the monitor composed, the frozen seconds too
    assert [packets[t].frame_seq - packets[0].frame_seq for t in packets] == [*range(10), *range(15, 20)]

    (start,) = fault_entries(rig, "fault_start")
    (end,) = fault_entries(rig, "fault_end")
    assert start["fault"] == end["fault"] == "bis_stale" and start["id"] == "e0"
    assert start["params"] == {"duration_s": 5.0} and start["end_s"] == 15.0 and end["started_t_s"] == 10.0
    assert end["counts"] == {"samples_repeated": 5, "samples_withheld": 0, "replies_withheld": 1}
    assert not rig.face.frozen and rig.face.counters()["samples_repeated"] == 5


def test_binary_overlapping_stale_faults_thaw_when_the_last_ends(make_rig):
    rig, host = make_rig([(3, "bis_stale", {"duration_s": 4}), (5, "bis_stale", {"duration_s": 4})],
                         mode="binary")
    host.write(bb.encode(bb.packet(bb.HostRequest.send_processed_vars(), frame_seq=1, msg_seq=1)))
    assert decode_one(read_quiet(host)) == bb.Ack(1)
    frames = []
    for _ in range(12):
        rig.tick()
        frames += frames_by_hand(read_quiet(host))
    assert len(frames) == 12
    assert all(f == frames[2] for f in frames[3:9])             # frozen from 3 to the end of the second, 9
    assert [pv(f).msg_seq for f in frames[9:]] == [9, 10, 11]
    counts = [e["counts"]["samples_repeated"] for e in fault_entries(rig, "fault_end")]
    assert counts == [4, 4]                                   # each fault counts its own seconds


def test_binary_stale_with_nothing_sent_before_sends_nothing_then_fresh_frames(make_rig):
    rig, host = make_rig([(0, "bis_stale", {"duration_s": 3})], mode="binary")
    rig.tick()                                               # t = 0: frozen, output still off
    host.write(bb.encode(bb.packet(bb.HostRequest.send_processed_vars(), frame_seq=4, msg_seq=4)))
    rig.output_on()                                          # obeyed, the ACK withheld
    assert rig.tick(2) == [False, False]                     # nothing to repeat: nothing goes out
    assert read_quiet(host, first_wait_s=0.1) == b""
    assert rig.tick() == [True]
    (frame,) = frames_by_hand(read_quiet(host))
    assert pv(frame).msg_seq == 3
    (end,) = fault_entries(rig, "fault_end")
    assert end["counts"] == {"samples_repeated": 0, "samples_withheld": 2, "replies_withheld": 1}


# -- ASCII ---------------------------------------------------------------------------------
def test_ascii_stale_repeats_the_last_line_with_its_time_every_period(make_rig):
    rig, host = make_rig([(12, "bis_stale", {"duration_s": 10})], mode="ascii", ascii_period_s=5)
    host.write(b"U")                                         # data lines, no headers
    rig.output_on()
    lines = {}
    for t in range(30):
        if t == 17:                                          # a VERSION request in the window: withheld
            host.write(b"V")
            rig.serve_until(lambda: rig.face.counters()["requests"] == 2)
        rig.tick()
        raw = read_quiet(host, first_wait_s=0.1)
        if t % 5:
            assert raw == b"", f"t = {t}: a line only every 5 s"
            continue
        (lines[t],) = ascii_records(raw)
    assert sorted(lines) == [0, 5, 10, 15, 20, 25]
    assert lines[15] == lines[20] == lines[10]               # the fault, from 12 to 22: the 10 s line again
    assert len({lines[t] for t in (0, 5, 10, 25)}) == 4
    decoder = ba.BisAsciiDecoder()
    decoded = {t: decoder.feed(lines[t])[0] for t in (0, 5, 10, 25)}
    for t, line in decoded.items():
        assert isinstance(line, ba.DataLine)
        assert line.time == DEFAULT_EPOCH + datetime.timedelta(seconds=t)   # the monitor's clock
        assert line.ch12.bis == pytest.approx(script_bis(t))
    (end,) = fault_entries(rig, "fault_end")
    assert end["counts"] == {"samples_repeated": 2, "samples_withheld": 0, "replies_withheld": 1}
    assert end["started_t_s"] == 12.0


# -- the schema, the timeline --------------------------------------------------------------
def scenario_text(event: str) -> str:
    return 'name = "x"\ninduction_s = 60\n[[events]]\nt_s = 10\nkind = "bis_stale"\n' + event


def test_a_bis_stale_event_needs_duration_s_and_takes_nothing_else():
    with pytest.raises(ScenarioError) as info:
        parse_scenario(scenario_text(""), source="x.toml")
    message = str(info.value)
    assert message.startswith("x.toml: events[0].duration_s: missing"), message
    assert "duration_s" in message.split("takes", 1)[1]
    with pytest.raises(ScenarioError, match=r"events\[0\]\.rate: unknown key"):
        parse_scenario(scenario_text("duration_s = 5\nrate = 0.5\n"), source="x.toml")
    with pytest.raises(ScenarioError, match=r"events\[0\]\.duration_s: .*> 0"):
        parse_scenario(scenario_text("duration_s = 0\n"), source="x.toml")
    event = parse_scenario(scenario_text("duration_s = 5\n"), source="x.toml").events[0]
    assert (event.kind, event.params, event.end_s) == ("bis_stale", (("duration_s", 5.0),), 15.0)
    # the run-time trigger checks it the same way
    with pytest.raises(FaultError, match=r"^params\.duration_s: missing"):
        validate_fault("bis_stale", {})
    with pytest.raises(FaultError, match=r"^params\.sqi_pct: unknown"):
        validate_fault("bis_stale", {"duration_s": 5, "sqi_pct": 3})
    with pytest.raises(FaultError, match=r"^kind: the rig has no 'bis' link"):
        validate_fault("bis_stale", {"duration_s": 5}, links=("pump",))


def test_a_timeline_without_a_bis_monitor_face_skips_bis_stale():
    log = []
    timeline = FaultTimeline([(1, "bis_stale", {"duration_s": 2})], bis_model=object(),
                             log=lambda kind, source, **f: log.append((kind, f)))

    class Port:
        def write(self, data):
            return len(data)

        def read_available(self, max_bytes=65536):
            return b""

    timeline.wrap_port("bis", Port())
    for t in range(4):
        timeline.tick(float(t))
    assert [k for k, _ in log] == ["fault_skipped"]
    assert "needs the BIS monitor's face" in log[0][1]["reason"]
    with pytest.raises(FaultError, match="^kind: bis_stale needs the BIS monitor's face"):
        timeline.submit("bis_stale", {"duration_s": 1})


def test_the_bis_stale_fault_file_writes_down_its_outcome():
    scenario = load_scenario(FAULTS_DIR / "bis-stale.toml")
    (event,) = scenario.events
    assert (event.kind, event.t_s, event.end_s) == ("bis_stale", 450.0, 570.0)
    assert (scenario.patient.table, scenario.induction_s, scenario.duration_s) == (13, 420, 1050)
    x = event.expect
    assert (x.detected_by, x.within_s, x.decision, x.pump_state, x.recovered_within_s, x.record_complete) == (
        "controller", 15, "fallback", "infusing", 20, True)


@pytest.mark.parametrize("face, mode", [("can", "binary"), ("serial", "ascii")])
def test_the_controller_feeds_nothing_of_a_stale_window_and_holds_falls_back_and_alarms(tmp_path, face, mode):
    # the whole loop through the bus: the monitor repeats its last frame for 120 s
    import json
    from dataclasses import replace
    from tools.faults_check import check_expectations
    from tools.session import run_session
    base = load_scenario(Path(__file__).resolve().parents[1] / "tools" / "scenarios" / "faults" / "bis-stale.toml")
    scenario = replace(base, name=f"stale-{face}-{mode}", pump=replace(base.pump, face=face),
                       bis=replace(base.bis, mode=mode))
    folder = tmp_path / scenario.name
    assert run_session(scenario, folder, plots=False).status == "completed"
    start = scenario.events[0].t_s
    end = start + scenario.events[0].param("duration_s")
    records = [json.loads(line) for line in (folder / "controller.jsonl").read_text().splitlines()]
    fed = [r for r in records if r["kind"] == "decision" and r["decision"] == "feed" and start + 1 <= r["t_s"] < end]
    assert fed == []                                   # no sample of the window reached the algorithm
    refused = [r for r in records if r["kind"] == "sample" and start + 1 <= r["t_s"] < end]
    assert refused and all("repeated" in r["reasons"] for r in refused)
    events = {r["event"] for r in records if r["kind"] == "event" and start <= r["t_s"] < end}
    assert {"hold_started", "fallback_started"} <= events
    alarms = {r["name"] for r in records if r["kind"] == "alarm" and r["state"] == "raised"}
    assert {"bis_stale", "bis_lost"} <= alarms
    failed = [c.line() for c in check_expectations(scenario, folder) if not c.passed]
    assert failed == []
