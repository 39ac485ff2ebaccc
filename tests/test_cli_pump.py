"""`hil pump` (tools/cmd_daemons.py): a bad --watchdog-ms is refused before
anything starts (one line naming the option, exit 2), and a good one reaches
the Asena face of the running daemon, whose COMMS_RESPONSE_MAX says it (the
face's watchdog timing itself is tested in tests/test_pump_serial.py)."""
from __future__ import annotations

import time

import pytest
import serial

from live_daemons import start_daemon
from protocol import asena as a
from protocol.links import ASENA_BAUD
from tools.cli import main


@pytest.mark.parametrize("value", ["99", "60001", "0", "-4000"])
def test_a_watchdog_out_of_range_is_one_line_exit_2(capsys, tmp_path, value):
    # --duration: were the value let through, the daemon would end instead of serving forever
    assert main(["pump", "--face", "serial", "--duration", "1", "--run-dir", str(tmp_path),
                 "--watchdog-ms", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hil pump: error: --watchdog-ms must be an integer from 100 to 60000 (ms), got {int(value)}"]


@pytest.mark.parametrize("value", ["2.5", "4s", ""])
def test_a_watchdog_that_is_not_whole_ms_is_refused_naming_the_option(capsys, value):
    with pytest.raises(SystemExit) as info:
        main(["pump", "--face", "serial", "--watchdog-ms", value])
    assert info.value.code == 2
    assert "argument --watchdog-ms: invalid int value" in capsys.readouterr().err


def ask(port: serial.Serial, text: str) -> a.AsenaReply:
    port.write(b"!" + text.encode() + b"|" + a.crc_text(text).encode() + b"\r")
    decoder = a.AsenaDecoder()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        frames = decoder.feed(port.read(port.in_waiting or 1))
        if frames:
            return a.parse_reply(frames[0])
    raise AssertionError(f"no reply to {text} within 5 s")


@pytest.mark.parametrize("options, watchdog_ms", [((), 4000), (("--watchdog-ms", "2500"), 2500)])
def test_the_daemons_asena_face_reports_the_watchdog_in_force(tmp_path, options, watchdog_ms):
    daemon = start_daemon(tmp_path, "pump", "--face", "serial", "--clock", "realtime", *options)
    try:
        with serial.Serial(daemon.endpoints["pump_serial"], ASENA_BAUD, timeout=0.05) as port:
            assert ask(port, "COMMS_RESPONSE_MAX") == a.CommsResponseMaxReply(watchdog_ms)
    finally:
        assert daemon.stop() == 0
