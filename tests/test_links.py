"""Opening serial links from configuration (paths and pyserial URLs)."""
from __future__ import annotations

import os
import socket

import pytest
import serial

from protocol import links
from protocol.links import LinkError, open_serial


def test_default_baud_rates_of_the_devices():
    assert links.BIS_ASCII_BAUD == 9600
    assert links.BIS_BINARY_BAUD == 57600
    assert links.ASENA_BAUD == 38400
    assert links.DEFAULT_BAUD == {"bis-ascii": 9600, "bis-binary": 57600, "asena": 38400}


def test_loop_url_echoes_and_is_configured_8n1():
    port = open_serial("loop://", links.ASENA_BAUD, timeout_s=0.5)
    try:
        assert port.is_open
        assert (port.baudrate, port.bytesize, port.parity, port.stopbits) == (
            38400, serial.EIGHTBITS, serial.PARITY_NONE, serial.STOPBITS_ONE)
        assert not port.xonxoff and not port.rtscts
        assert port.timeout == 0.5
        port.write(b"!INF|4961\r")
        assert port.read(10) == b"!INF|4961\r"
    finally:
        port.close()


def test_default_timeout_does_not_block_forever():
    port = open_serial("loop://", links.BIS_ASCII_BAUD)
    try:
        assert port.timeout == links.DEFAULT_TIMEOUT_S
        assert port.read(1) == b""          # returns after the timeout with nothing
    finally:
        port.close()


def test_pseudo_terminal_path():
    master, slave = os.openpty()
    try:
        port = open_serial(os.ttyname(slave), links.ASENA_BAUD, timeout_s=1.0)
        try:
            os.write(master, b"!INF|4961\r")
            assert port.read(10) == b"!INF|4961\r"     # raw mode: CR arrives as CR
            port.write(b"!INF_START|38F3\r")
            port.flush()
            assert os.read(master, 100) == b"!INF_START|38F3\r"
        finally:
            port.close()
    finally:
        os.close(master)
        os.close(slave)


def test_socket_url():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    try:
        port = open_serial(f"socket://127.0.0.1:{server.getsockname()[1]}", 9600, timeout_s=1.0)
        peer, _ = server.accept()
        try:
            peer.sendall(b"abc")
            assert port.read(3) == b"abc"
        finally:
            port.close()
            peer.close()
    finally:
        server.close()


def test_missing_path_is_a_clear_error_naming_the_port(tmp_path):
    missing = str(tmp_path / "ttyNOPE0")
    with pytest.raises(LinkError) as error:
        open_serial(missing, links.ASENA_BAUD)
    assert missing in str(error.value)
    assert isinstance(error.value, ValueError)


@pytest.mark.parametrize("url", ["nonsense://x", "socket://127.0.0.1:notaport"])
def test_bad_url_is_a_clear_error(url):
    with pytest.raises(LinkError, match="cannot open serial port"):
        open_serial(url, 9600)


@pytest.mark.parametrize("baudrate", [0, -9600, 9600.0, "9600", True, None])
def test_bad_baudrate_names_the_field(baudrate):
    with pytest.raises(LinkError, match="baudrate"):
        open_serial("loop://", baudrate)


@pytest.mark.parametrize("url", ["", "   ", None])
def test_empty_port_name(url):
    with pytest.raises(LinkError, match="serial port"):
        open_serial(url, 9600)


def test_bad_timeout_names_the_field():
    with pytest.raises(LinkError, match="timeout_s"):
        open_serial("loop://", 9600, timeout_s=-1)
