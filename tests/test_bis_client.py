"""The controller's BIS client (controller/bis_client.py): first against a bare
pty that the test writes frames into, then against the emulated monitor
(emulators/bis_monitor.py) driven by a small rig (tests/bis_minirig.py)."""
from __future__ import annotations

import datetime
import os
import threading
import time

import pytest

from bis_minirig import MiniRig, script_bis
from controller.bis_client import BisClient, BisPortLost
from protocol import bis_ascii as ba
from protocol import bis_binary as bb


# -- a bare pty: the test is the monitor -------------------------------------------------
class BarePty:
    """os.openpty behind a symlink; the test writes monitor bytes to the master."""

    def __init__(self, link):
        self.link = link
        self.master, self.slave = os.openpty()
        import tty
        tty.setraw(self.master)
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        if os.path.islink(link):
            os.unlink(link)
        os.symlink(os.ttyname(self.slave), link)

    def write(self, data: bytes):
        os.write(self.master, data)

    def read(self) -> bytes:
        try:
            return os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return b""

    def close(self):
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if os.path.islink(self.link):
            os.unlink(self.link)


def wait_for(predicate, timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def pv_frame(seq: int, bis: float | None = 50.0, sqi: float | None = 95.0, bits: int = 0,
             masks=(0, 0, 0), impedance_tests=(0, 0)) -> bytes:
    blocks = tuple(bb.TrendBlock.from_values(bis=bis, sqi_pct=sqi, sr_pct=0.0, emglow_db=30.0,
                                             bis_bits=bits, artifact_mask=m) for m in masks)
    imp = tuple(bb.ImpedanceBlock(30, t) for t in impedance_tests)
    return bb.encode(bb.packet(bb.ProcessedVars(impedance=imp, channels=blocks),
                               frame_seq=seq, msg_seq=seq))


def data_line(when: datetime.datetime, bis: float | None = 50.0, sqi: float = 95.0) -> bytes:
    ch = ba.ChannelValues(sr_pct=0.0, sef_hz=12.0, bisbits=0, bis=bis, totpow_db=60.0,
                          emglow_db=30.0, sqi_pct=sqi, impedance_kohm=3, artifact_mask=0)
    return ba.encode(ba.DataLine(when, 10, 27, True, "None", None, None, False, ch, ch, ch))


@pytest.fixture
def bare(tmp_path):
    pty = BarePty(str(tmp_path / "bis"))
    yield pty
    pty.close()


def test_connect_sends_the_start_request_binary_and_ascii(bare):
    with BisClient(bare.link, mode="binary") as client:
        client.connect(revision_info=True)
        time.sleep(0.02)
        items = bb.BisBinaryDecoder().feed(bare.read())
        assert [p.message for p in items] == [bb.HostRequest.send_processed_vars(),
                                              bb.HostRequest.send_revision_info()]
    assert [p.message for p in bb.BisBinaryDecoder().feed(bare.read())] == [
        bb.HostRequest.stop_processed_vars()]            # close() stops the output
    with BisClient(bare.link, mode="ascii") as client:
        client.connect()
        time.sleep(0.02)
        assert bare.read() == b"D"
    assert bare.read() == b"C"


def test_binary_time_counts_sequence_numbers_lost_frames_and_wrap(bare):
    client = BisClient(bare.link, mode="binary")
    client.connect()
    seqs = [65533, 65534, 65535, 0, 3, 4]      # wraps, then 1 and 2 lost on the line
    for s in seqs:
        bare.write(pv_frame(s, bis=40.0 + s % 10))
    got = []
    deadline = time.monotonic() + 2
    while len(got) < len(seqs) and time.monotonic() < deadline:
        got += client.read_samples(0.5)
    assert [s.t_s for s in got] == [0.0, 1.0, 2.0, 3.0, 6.0, 7.0]
    assert [s.source_seq for s in got] == seqs
    assert [s.bis for s in got] == [40.0 + s % 10 for s in seqs]
    assert client.counters.lost_samples == 2
    bare.write(pv_frame(2))                      # the counter went back: monitor restarted
    (s,) = client.read_samples(1.0)
    assert s.t_s == 8.0 and client.counters.resyncs == 1
    client.close()


def test_ascii_time_from_the_time_field(bare):
    client = BisClient(bare.link, mode="ascii")
    client.connect()
    t0 = datetime.datetime(2015, 7, 3, 13, 39, 45)
    offsets = [0, 5, 15, 20]                    # the line at 10 s was lost
    bare.write(ba.encode(ba.HeaderLine("3.21")) + ba.encode(ba.FieldNamesLine()))
    for dt in offsets:
        bare.write(data_line(t0 + datetime.timedelta(seconds=dt), bis=30.0 + dt))
    got = []
    deadline = time.monotonic() + 2
    while len(got) < 4 and time.monotonic() < deadline:
        got += client.read_samples(0.5)
    assert [s.t_s for s in got] == [0.0, 5.0, 15.0, 20.0]
    assert [s.bis for s in got] == [30.0 + dt for dt in offsets]
    assert client.software_version == "3.21"
    bare.write(data_line(t0))                    # the clock went back: one interval on
    (s,) = client.read_samples(1.0)
    assert s.t_s == 25.0 and client.counters.resyncs == 1
    client.close()


def test_flags_and_no_value_mapping_binary(bare):
    client = BisClient(bare.link, mode="binary")
    client.connect()
    bare.write(pv_frame(1, bis=None, sqi=None, bits=bb.NO_BIS_FLAG, masks=(0x06001000,) * 3)
               + pv_frame(2, bis=None, sqi=0.0, masks=(0, 0x9010, 0x2000), impedance_tests=(0, 5))
               + pv_frame(3, bis=0.0, sqi=0.0)
               + pv_frame(4, bis=55.0, sqi=35.0, masks=(0x88,) * 3)
               + pv_frame(5, bis=0.0, sqi=90.0))
    off, lead, nothing, artifact, flat = client.read_samples(1.0)
    assert (off.sensor_ok, off.bis, off.lead_off, off.artifact) == (False, None, False, False)
    assert (lead.sensor_ok, lead.bis, lead.lead_off, lead.artifact, lead.sqi_pct) == (True, None, True, False, 0.0)
    assert nothing.bis is None                   # 0.0 with SQI 0: nothing computed
    assert (artifact.bis, artifact.sqi_pct, artifact.artifact) == (55.0, 35.0, True)
    assert flat.bis == 0.0                       # a real 0 (isoelectric EEG) stays
    client.close()


def test_garbage_and_bad_frames_are_counted_never_raised(bare):
    client = BisClient(bare.link, mode="binary")
    client.connect()
    bad = bytearray(pv_frame(1))
    bad[30] ^= 0x40
    bare.write(b"\xba\xab\xff\xff junk " + bytes(bad) + pv_frame(2) + b"\x00" * 50 + pv_frame(3))
    got = client.read_samples(1.0)
    while len(got) < 2:
        more = client.read_samples(0.5)
        assert more
        got += more
    assert [s.source_seq for s in got] == [2, 3]
    assert client.stats.rejected >= 1 and client.stats.skipped_bytes >= len(bad) + 50
    client.close()


def test_read_samples_never_blocks_past_its_timeout(bare):
    client = BisClient(bare.link, mode="binary")
    client.connect()
    start = time.monotonic()
    assert client.read_samples(0) == []
    assert time.monotonic() - start < 0.1
    start = time.monotonic()
    assert client.read_samples(0.3) == []
    assert 0.29 <= time.monotonic() - start < 0.55
    # returns as soon as a sample is there, not at the timeout
    threading.Timer(0.1, bare.write, args=(pv_frame(1),)).start()
    start = time.monotonic()
    assert len(client.read_samples(3.0)) == 1
    assert time.monotonic() - start < 1.0
    # half a frame: no sample, and still no blocking past the timeout
    frame = pv_frame(2)
    bare.write(frame[:50])
    start = time.monotonic()
    assert client.read_samples(0.2) == []
    assert 0.19 <= time.monotonic() - start < 0.45
    bare.write(frame[50:])
    assert len(client.read_samples(1.0)) == 1
    client.close()


def test_port_lost_then_reopen_on_a_new_pty(tmp_path):
    link = str(tmp_path / "bis")
    first = BarePty(link)
    client = BisClient(link, mode="binary")
    client.connect()
    first.write(pv_frame(10))
    assert len(client.read_samples(1.0)) == 1
    first.close()                                # the monitor went away
    with pytest.raises(BisPortLost):
        client.read_samples(1.0)
    with pytest.raises(BisPortLost):
        client.reopen(wait_s=0)                  # nothing there yet: one attempt, refused
    second = None

    def restart():
        nonlocal second
        second = BarePty(link)
    threading.Timer(0.2, restart).start()
    client.reopen(wait_s=3.0)                    # retries until the path is back
    wait_for(lambda: second is not None)
    time.sleep(0.02)
    assert [p.message for p in bb.BisBinaryDecoder().feed(second.read())] == [
        bb.HostRequest.send_processed_vars()]
    second.write(pv_frame(12))                   # the monitor kept counting: 1 s lost
    (s,) = client.read_samples(1.0)
    assert s.t_s == 2.0 and client.counters.reopens == 1
    client.close()
    second.close()


def test_bad_configuration_is_refused_clearly():
    with pytest.raises(ValueError, match="binary, ascii"):
        BisClient("/dev/null", mode="text")
    with pytest.raises(ValueError, match="ch1, ch2, ch12"):
        BisClient("/dev/null", channel="left")
    with pytest.raises(BisPortLost, match="/nonexistent/bis"):
        BisClient("/nonexistent/bis").connect()


# -- against the emulated monitor ---------------------------------------------------------
def collect(client, rig, ticks: int) -> list:
    out = []
    for _ in range(ticks):
        sent = rig.tick()[0]
        if sent:
            got = client.read_samples(1.0)
            assert len(got) == 1
            out += got
        else:
            assert client.read_samples(0) == []
    return out


@pytest.mark.parametrize("mode,period", [("binary", 1), ("ascii", 1), ("ascii", 5)])
def test_client_against_the_monitor_times_values_and_flags(tmp_path, mode, period):
    rig = MiniRig(tmp_path / "bis", mode=mode, ascii_period_s=period)
    client = BisClient(str(rig.path), mode=mode)
    try:
        client.connect()
        rig.output_on()
        samples = collect(client, rig, 10)
        assert [s.t_s for s in samples] == [float(t) for t in range(0, 10, period)]
        assert [s.bis for s in samples] == [pytest.approx(script_bis(t), abs=0.05)
                                            for t in range(0, 10, period)]
        assert all(s.sensor_ok and not s.lead_off and not s.artifact and s.sqi_pct == 100.0
                   for s in samples)

        rig.face.lose_next_samples(1)            # one lost on the line: no shift after it
        samples = collect(client, rig, 2 * period)
        assert [s.t_s for s in samples] == [10.0 + period]
        assert samples[0].bis == pytest.approx(script_bis(10 + period), abs=0.05)

        def next_sample():
            (s,) = collect(client, rig, period)
            return s
        rig.model.set_sensor_off(True)
        s = next_sample()
        assert (s.sensor_ok, s.bis, s.lead_off) == (False, None, False)
        rig.model.set_sensor_off(False)
        rig.model.set_lead_off(True, channel=1)
        s = next_sample()
        assert (s.sensor_ok, s.bis, s.lead_off, s.sqi_pct) == (True, None, True, 0.0)
        rig.model.set_lead_off(False)
        rig.model.set_artifact(10.0)
        s = next_sample()
        assert (s.bis, s.artifact, s.sqi_pct) == (None, True, 10.0)
        rig.model.set_artifact(False)
        t = rig.t_s
        s = next_sample()
        assert (s.bis, s.artifact, s.t_s) == (pytest.approx(script_bis(t), abs=0.05), False, t)
    finally:
        client.close()
        rig.close()


@pytest.mark.parametrize("mode", ["binary", "ascii"])
def test_client_survives_a_monitor_restart(tmp_path, mode):
    path = tmp_path / "bis"
    rig = MiniRig(path, mode=mode, ascii_period_s=1)
    client = BisClient(str(path), mode=mode)
    client.connect()
    rig.output_on()
    assert [s.t_s for s in collect(client, rig, 3)] == [0.0, 1.0, 2.0]
    t_next = rig.t_s
    rig.close()                                  # the device restarts: port and symlink gone
    with pytest.raises(BisPortLost):
        client.read_samples(1.0)
    holder = {}

    def restart():                               # same simulation clock, new pty
        holder["rig"] = MiniRig(path, mode=mode, ascii_period_s=1, t0_s=t_next + 2)
    threading.Timer(0.2, restart).start()
    client.reopen(wait_s=3.0)
    wait_for(lambda: "rig" in holder)            # the symlink appears inside MiniRig()
    rig = holder["rig"]
    try:
        rig.output_on()                          # the start request was sent again
        samples = collect(client, rig, 2)
        assert [s.t_s for s in samples] == [t_next + 2, t_next + 3]   # the gap is kept
        assert [s.bis for s in samples] == [pytest.approx(script_bis(t), abs=0.05)
                                            for t in (t_next + 2, t_next + 3)]
    finally:
        client.close()
        rig.close()


def test_client_read_timeout_holds_against_a_silent_monitor(tmp_path):
    rig = MiniRig(tmp_path / "bis", mode="binary")
    client = BisClient(str(rig.path), mode="binary")
    try:
        client.open()                            # no start request: the monitor stays silent
        assert rig.tick(2) == [False, False]
        start = time.monotonic()
        assert client.read_samples(0.25) == []
        assert 0.24 <= time.monotonic() - start < 0.5
    finally:
        client.close()
        rig.close()
