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


# --- --dialect: the Asena face's (protocol/spec/asena.md, "Dialects") ---------------------------
DIALECT_ERROR = ("--dialect must be one of hil, gh (hil, the project's own, with its extensions INF_CONC "
                 "and ALARM_ACK; gh, as a real Alaris Asena GH, no extensions (they get UNKNOWN_COMMAND)), "
                 "got {value!r}")


@pytest.mark.parametrize("command", [["pump", "--face", "serial"], ["rig", "--clock", "realtime", "--pump", "serial"]],
                         ids=["pump", "rig"])
@pytest.mark.parametrize("value", ["nonsense", "GH", "", "hil "])
def test_an_unknown_dialect_is_one_line_naming_the_option_exit_2(capsys, tmp_path, command, value):
    # --duration: were the value let through, the command would run (and end) instead
    assert main([*command, "--duration", "1", "--run-dir", str(tmp_path), "--dialect", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hil {command[0]}: error: " + DIALECT_ERROR.format(value=value)]
    assert not list(tmp_path.iterdir())                       # nothing started


@pytest.mark.parametrize("command, face_option", [(["pump", "--face", "can"], "--face"),
                                                  (["rig", "--pump", "can"], "--pump"),
                                                  (["rig", "--pump", "none"], "--pump")])
def test_a_dialect_without_the_serial_face_is_refused(capsys, tmp_path, command, face_option):
    assert main([*command, "--duration", "1", "--run-dir", str(tmp_path), "--dialect", "gh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hil {command[0]}: error: --dialect is the Asena serial face's: it needs {face_option} "
                   f"serial or both (got {face_option} {command[-1]})"]


def test_a_missing_dialect_value_is_argparses_error_naming_the_option(capsys):
    with pytest.raises(SystemExit) as info:
        main(["pump", "--dialect"])
    assert info.value.code == 2
    assert "argument --dialect: expected one argument" in capsys.readouterr().err


@pytest.mark.parametrize("command", [("pump", "--face", "serial", "--clock", "realtime"),
                                     ("rig", "--pump", "serial", "--clock", "realtime")], ids=["pump", "rig"])
@pytest.mark.parametrize("options, dialect", [((), "hil"), (("--dialect", "gh"), "gh"), (("--dialect", "hil"), "hil")],
                         ids=["default", "gh", "hil"])
def test_the_dialect_reaches_the_asena_face_and_the_endpoints(tmp_path, command, options, dialect):
    daemon = start_daemon(tmp_path, *command, *options)
    try:
        assert daemon.endpoints["pump_serial_dialect"] == dialect
        with serial.Serial(daemon.endpoints["pump_serial"], ASENA_BAUD, timeout=0.05) as port:
            answer = ask(port, "INF_CONC")
            if dialect == "gh":
                assert answer == a.ErrorReply("INF_CONC", a.ErrorCode.UNKNOWN_COMMAND, "unknown command")
            else:
                assert answer == a.ConcentrationReply(10.0)
            assert ask(port, "COMMS_PROTOCOL") == a.CommsProtocolReply()     # the rest as before
    finally:
        assert daemon.stop() == 0


@pytest.mark.parametrize("argv", [["pump", "--face", "can"], ["rig", "--pump", "can", "--no-wait", "--duration", "2"]])
@pytest.mark.parametrize("config", ['{"interface": "nope"}', '{"interface": "socketcan", "channel": "no-such-can9"}'])
def test_a_can_configuration_python_can_refuses_is_one_line_naming_can_exit_2(capsys, argv, config):
    status = main([*argv, "--can", config])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and err and err[-1].split(": error: ")[-1].startswith("--can: ")
