"""`hil controller`: everything is validated before anything starts (one line, exit 2)."""
from __future__ import annotations

import json

import pytest

from tools.cli import main
from tools.cmd_controller import check_endpoints, parse_settings, parse_value
from tools.usage import UsageError


def run_cli(capsys, *argv):
    status = main(["controller", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    return status, err


def write_endpoints(tmp_path, **fields):
    path = tmp_path / "endpoints.json"
    path.write_text(json.dumps(fields))
    return str(path)


GOOD_CAN = {"bis": "/tmp/x/bis", "bis_mode": "binary", "can": {"interface": "virtual", "channel": "t"},
            "pump_node_id": 16}


@pytest.mark.parametrize("argv, words", [
    (["--algorithm", "mpc"], ["--algorithm", "mpc", "amcnfc"]),
    (["--algorithm", "pid", "--setting", "nope=1"], ["nope", "kp_mg_min_per_bis"]),
    (["--algorithm", "pid", "--setting", "ti_s"], ["KEY=VALUE"]),
    (["--algorithm", "pid", "--setting", "ti_s=-5"], ["ti_s"]),
    (["--algorithm", "amcnfc", "--setting", "supervisor.fallback=pause"], ["fallback", "rate, stop"]),
    (["--algorithm", "amcnfc", "--setting", "supervisor.bogus=1"], ["bogus", "hold_s"]),
    (["--algorithm", "event-pid", "--setting", "loop.rig_gone_after_s=0"], ["rig_gone_after_s"]),
    (["--algorithm", "pid", "--target", "0"], ["target_bis"]),
])
def test_bad_algorithm_or_setting_is_one_line_exit_2(capsys, tmp_path, argv, words):
    status, err = run_cli(capsys, "--endpoints", write_endpoints(tmp_path, **GOOD_CAN), *argv)
    assert status == 2 and len(err) == 1
    assert err[0].startswith("hil controller: error:")
    for word in words:
        assert word in err[0]


def test_missing_endpoints_file_after_waiting(capsys, tmp_path):
    status, err = run_cli(capsys, "--endpoints", str(tmp_path / "none.json"), "--algorithm", "pid",
                          "--wait-endpoints", "0.2")
    assert status == 2 and "did not appear within 0.2 s" in err[0]


@pytest.mark.parametrize("fields, pump, words", [
    ({"bis_mode": "binary", "can": GOOD_CAN["can"]}, None, ["'bis'"]),
    ({**GOOD_CAN, "bis_mode": "hex"}, None, ["bis_mode", "binary, ascii"]),
    ({"bis": "/b"}, None, ["names no pump"]),
    ({**GOOD_CAN, "can": "can0"}, None, ["'can'", "interface"]),
    ({**GOOD_CAN, "pump_node_id": 200}, None, ["pump_node_id", "1..127"]),
    ({**GOOD_CAN, "pump_eds": "/no/such.eds"}, None, ["pump_eds"]),
    (GOOD_CAN, "serial", ["pump_serial"]),
    ({**GOOD_CAN, "clock": 7}, None, ["clock", "socket"]),
])
def test_bad_endpoints_name_the_field(tmp_path, fields, pump, words):
    path = write_endpoints(tmp_path, **fields)
    with pytest.raises(UsageError) as info:
        check_endpoints(json.loads(open(path).read()), pump, path)
    for word in words:
        assert word in str(info.value)


def test_endpoints_that_are_not_json_exit_2(capsys, tmp_path):
    path = tmp_path / "endpoints.json"
    path.write_text("{half")
    status, err = run_cli(capsys, "--endpoints", str(path), "--algorithm", "pid")
    assert status == 2 and "cannot read" in err[0]


def test_pump_defaults_to_can_when_the_rig_has_both():
    config = check_endpoints({**GOOD_CAN, "pump_serial": "/tmp/x/pump"}, None, "e.json")
    assert config["pump"] == "can" and config["pump_node_id"] == 16
    assert check_endpoints({**GOOD_CAN, "pump_serial": "/p"}, "serial", "e.json")["pump_serial"] == "/p"
    assert "concentration_mg_ml" not in config     # the controller reads it from the pump


def test_settings_are_split_and_typed():
    alg, sup, loop = parse_settings(["k=0.25", "supervisor.fallback=stop", "supervisor.hold_s=20",
                                     "loop.rig_gone_after_s=60", "alpha_init=[[0,1],[0,2],[0,3]]"],
                                    "amcnfc")
    assert alg == {"k": 0.25, "alpha_init": [[0, 1], [0, 2], [0, 3]]}
    assert sup == {"fallback": "stop", "hold_s": 20}
    assert loop == {"rig_gone_after_s": 60}
    assert parse_value("true") is True and parse_value("stop") == "stop"


# --- in front of real devices: the device options (no endpoints file) -------------------

@pytest.fixture
def tty(tmp_path):
    """A real character device standing for a serial port (a pseudo-terminal)."""
    import os
    import pty
    master, slave = pty.openpty()
    yield os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_devices_without_an_endpoints_file_are_checked_one_line_exit_2(capsys, tmp_path, tty):
    cases = [
        ([], ["--endpoints", "--bis", "--pump-serial", "--can"]),
        (["--bis", tty], ["--pump-serial", "--can"]),
        (["--bis", str(tmp_path / "none"), "--pump-serial", tty], ["--bis", "No such file"]),
        (["--bis", str(tmp_path), "--pump-serial", tty], ["--bis", "not a serial device"]),
        (["--bis", tty, "--pump-serial", "/etc/hostname"], ["--pump-serial", "not a serial device"]),
        (["--bis", tty, "--pump-serial", tty, "--can", '{"interface": "virtual"}'], ["one pump"]),
        (["--bis", tty, "--can", "can0"], ["--can", "not JSON"]),
        (["--bis", tty, "--can", '{"channel": "can0"}'], ["--can", "interface"]),
        (["--bis", tty, "--can", '{"interface": "nonsense"}'], ["--can", "unknown interface 'nonsense'"]),
        (["--bis", tty, "--can", '{"interface": "virtual"}', "--node-id", "200"], ["--node-id", "1..127"]),
        (["--bis", tty, "--pump-serial", tty, "--concentration", "0"], ["--concentration"]),
        (["--bis", tty, "--pump-serial", tty, "--syringe", "-5"], ["--syringe"]),
        (["--bis", tty, "--pump-serial", tty, "--sync-producer"], ["--sync-producer", "CANopen"]),
        (["--bis", tty, "--pump-serial", tty, "--bis-mode", "hex"], ["--bis-mode"]),
        (["--bis", tty, "--pump-serial", tty, "--pump", "can"], ["--pump can", "--pump-serial"]),
        (["--bis", tty, "--pump-serial", tty, "--resume-rate", "80"], ["--resume-rate", "0 to 50"]),
        (["--bis", tty, "--pump-serial", tty, "--state", str(tmp_path / "no" / "dir" / "s.json")],
         ["--state", "existing folder"]),
    ]
    for argv, words in cases:
        try:
            status, err = run_cli(capsys, "--algorithm", "pid", *argv)
        except SystemExit as error:        # argparse's own refusals (a bad choice)
            status, err = error.code, capsys.readouterr().err.strip().splitlines()
        assert status == 2, (argv, err)
        assert err and all(word in err[-1] for word in words), (argv, err)
