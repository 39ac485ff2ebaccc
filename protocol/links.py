"""Opening the rig's links from configuration: serial ports, CAN buses.

A port is always named by configuration (a path or a pyserial URL), never
chosen in code, so the same emulator or driver runs on a pseudo-terminal, a
`socket://` bridge, a `loop://` in a test, or a real RS-232 adapter.
"""
from __future__ import annotations

import serial

# Default line speeds of the real devices (all 8N1, no flow control).
BIS_ASCII_BAUD = 9600
BIS_BINARY_BAUD = 57600
ASENA_BAUD = 38400
DEFAULT_BAUD = {"bis-ascii": BIS_ASCII_BAUD, "bis-binary": BIS_BINARY_BAUD, "asena": ASENA_BAUD}

DEFAULT_TIMEOUT_S = 0.1     # read() returns what arrived within this; None blocks


class LinkError(ValueError):
    """A port or bus named in the configuration cannot be opened."""


def open_serial(url_or_path: str, baudrate: int, timeout_s: float | None = DEFAULT_TIMEOUT_S
                ) -> serial.SerialBase:
    """Open a serial port 8N1 without flow control.

    `url_or_path` is anything pyserial's `serial_for_url` takes: a device path
    (`/dev/ttyUSB0`, a pty such as `/dev/pts/3`, `COM3`) or a URL (`loop://`,
    `socket://127.0.0.1:7000`, `spy://PORT?file=log.txt`, `rfc2217://...`).
    Raises LinkError naming the port when it cannot be opened.
    """
    if not isinstance(url_or_path, str) or not url_or_path.strip():
        raise LinkError(f"serial port: expected a device path or pyserial URL, got {url_or_path!r}")
    if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
        raise LinkError(f"serial port {url_or_path}: baudrate must be a positive integer, "
                        f"got {baudrate!r} (the devices use {sorted(set(DEFAULT_BAUD.values()))})")
    if timeout_s is not None and not (isinstance(timeout_s, (int, float)) and timeout_s >= 0):
        raise LinkError(f"serial port {url_or_path}: timeout_s must be >= 0 or None, got {timeout_s!r}")
    try:
        return serial.serial_for_url(
            url_or_path, baudrate=baudrate, bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
            xonxoff=False, rtscts=False, timeout=timeout_s)
    except (serial.SerialException, OSError, ValueError) as error:
        raise LinkError(f"cannot open serial port {url_or_path}: {error}") from error


# --- CAN ----------------------------------------------------------------------
# Reserved for `open_can(config: dict)` (python-can configuration dict), added by
# the engineer who owns the CAN link; keep the serial part above unchanged.

import socket  # noqa: E402  (the CAN part of the module starts here)

import can  # noqa: E402

# The interfaces the rig is documented with; any other python-can interface works too.
DOCUMENTED_CAN_INTERFACES = ("virtual", "socketcand", "socketcan", "slcan")
SOCKETCAND_PROBE_TIMEOUT_S = 2.0


def open_can(config: dict) -> can.BusABC:
    """Open a CAN bus from a python-can configuration dict.

    Examples: `{"interface": "virtual", "channel": "rig"}` (one process only),
    `{"interface": "socketcand", "host": "127.0.0.1", "port": 29536,
    "channel": "can0"}` (the loopback hub, or a real socketcand daemon),
    `{"interface": "socketcan", "channel": "vcan0"}`,
    `{"interface": "slcan", "channel": "/dev/ttyACM0", "bitrate": 500000}`.
    The dict is the whole configuration: python-can's config files and
    environment variables are ignored, so a session runs the same everywhere.
    Raises LinkError naming the problem when the dict is wrong or the bus
    cannot be opened.
    """
    example = '{"interface": "socketcan", "channel": "can0"}'
    if not isinstance(config, dict):
        raise LinkError(f"CAN bus: expected a python-can configuration dict such as {example}, "
                        f"got {config!r}")
    if "interface" not in config:
        raise LinkError(f"CAN bus {config!r}: missing key 'interface' "
                        f"(e.g. {', '.join(DOCUMENTED_CAN_INTERFACES)}); for example {example}")
    interface = config["interface"]
    if not isinstance(interface, str) or interface not in can.interfaces.VALID_INTERFACES:
        raise LinkError(f"CAN bus {config!r}: unknown interface {interface!r}; python-can knows "
                        f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
    if interface == "socketcand":
        _probe_socketcand(config)
    try:
        return can.Bus(**{"ignore_config": True, **config})
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as error:
        raise LinkError(f"cannot open CAN bus {config!r}: {error}") from error


def _probe_socketcand(config: dict) -> None:
    # python-can's socketcand client retries a refused connection for 10 s,
    # logging every attempt; a quick probe gives one clear error instead.
    for key in ("host", "port", "channel"):
        if key not in config:
            raise LinkError(f"CAN bus {config!r}: interface 'socketcand' needs '{key}', e.g. "
                            '{"interface": "socketcand", "host": "127.0.0.1", "port": 29536, '
                            '"channel": "can0"}')
    host, port = config["host"], config["port"]
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise LinkError(f"CAN bus {config!r}: socketcand 'port' must be an integer 1-65535, "
                        f"got {port!r}")
    try:
        with socket.create_connection((host, port), timeout=SOCKETCAND_PROBE_TIMEOUT_S):
            pass
    except (OSError, TypeError, ValueError, OverflowError) as error:
        raise LinkError(f"cannot open CAN bus {config!r}: nothing answers at {host}:{port} "
                        f"({error}); start `hil canbus` or a socketcand daemon first") from error
