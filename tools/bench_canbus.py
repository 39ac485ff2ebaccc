"""Benchmark of the loopback CAN segment: round-trip latency and frames/s (printed, never asserted).

    .venv/bin/python -m tools.bench_canbus [--rounds 2000] [--frames 50000] [--embedded]

The hub runs as `hil canbus` in its own process (or, with --embedded, in a
thread of this one); a peer process echoes frames and counts them. Figures:
- round trip: python-can client -> hub -> peer (python-can) -> hub -> client
- python-can one way: frames/s one stock client can push through to another
- hub capacity: frames/s with raw TCP clients on both sides (no python-can
  overhead), i.e. what the hub itself forwards
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
READY, PING, PONG, DATA, DATA_END, COUNT, QUIT = 0x001, 0x100, 0x101, 0x200, 0x2FF, 0x201, 0x3FF


def peer(config: dict) -> None:
    """Echo PING as PONG; count DATA; answer DATA_END with the count; stop on QUIT."""
    bus = can.Bus(**config)
    bus.send(can.Message(arbitration_id=READY, is_extended_id=False))
    count = 0
    try:
        while True:
            msg = bus.recv(10.0)
            if msg is None or msg.arbitration_id == QUIT:
                return
            if msg.arbitration_id == PING:
                bus.send(can.Message(arbitration_id=PONG, data=msg.data, is_extended_id=False))
            elif msg.arbitration_id == DATA:
                count += 1
            elif msg.arbitration_id == DATA_END:
                bus.send(can.Message(arbitration_id=COUNT, data=count.to_bytes(4, "little"),
                                     is_extended_id=False))
                count = 0
    finally:
        bus.shutdown()


def wait_for_id(bus, can_id: int, timeout_s: float = 10.0) -> can.Message:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = bus.recv(0.5)
        if msg is not None and msg.arbitration_id == can_id:
            return msg
    raise TimeoutError(f"no frame {can_id:#x} within {timeout_s} s")


def round_trips(bus, rounds: int) -> list[float]:
    times = []
    for seq in range(rounds):
        data = seq.to_bytes(4, "little")
        start = time.perf_counter()
        bus.send(can.Message(arbitration_id=PING, data=data, is_extended_id=False))
        while True:
            msg = bus.recv(2.0)
            if msg is None:
                raise TimeoutError("the echo peer stopped answering")
            if msg.arbitration_id == PONG and bytes(msg.data) == data:
                break
        times.append(time.perf_counter() - start)
    return times


def python_can_one_way(bus, frames: int) -> tuple[float, int]:
    msg = can.Message(arbitration_id=DATA, data=bytes(8), is_extended_id=False)
    start = time.perf_counter()
    for _ in range(frames):
        bus.send(msg)
    bus.send(can.Message(arbitration_id=DATA_END, is_extended_id=False))
    count = int.from_bytes(wait_for_id(bus, COUNT, 30.0).data, "little")
    return time.perf_counter() - start, count


def raw_client(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port))
    for command in (None, b"< open can0 >", b"< rawmode >"):
        if command:
            sock.sendall(command)
        sock.recv(256)
    return sock


def hub_capacity(port: int, frames: int) -> tuple[float, int]:
    """Raw TCP sender and receiver: the hub's own forwarding rate."""
    rx, tx = raw_client(port), raw_client(port)
    time.sleep(0.2)  # past the hub's hold after `< rawmode >`
    got = [0]

    def receive():
        rx.settimeout(2.0)
        tail = b""
        try:
            while got[0] < frames:
                chunk = rx.recv(1 << 20)
                if not chunk:
                    return
                got[0] += (tail + chunk).count(b"< frame")
                tail = chunk[-8:] if b"<" in chunk[-8:] else b""  # a mark split across reads
                if tail:
                    got[0] -= tail.count(b"< frame")
        except socket.timeout:
            pass

    thread = threading.Thread(target=receive)
    thread.start()
    line = b"< send 200 8 0 1 2 3 4 5 6 7 >"
    block = line * 1000
    start = time.perf_counter()
    for _ in range(frames // 1000):
        tx.sendall(block)
    thread.join()
    elapsed = time.perf_counter() - start
    rx.close()
    tx.close()
    return elapsed, got[0]


def start_hub(embedded: bool, tmp: str):
    if embedded:
        from emulators.canbus import CanHub
        hub = CanHub(queue_limit_frames=200_000).start()
        return hub.can_config, hub.stop
    endpoints = os.path.join(tmp, "endpoints.json")
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "canbus", "--port", "0",
                             "--queue-limit", "200000", "--endpoints", endpoints],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 15
    while not os.path.exists(endpoints):
        if proc.poll() is not None or time.monotonic() > end:
            raise RuntimeError(f"hil canbus did not start: {proc.stderr.read()}")
        time.sleep(0.02)
    config = json.load(open(endpoints))["can"]

    def stop():
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        print(f"hub: {err.strip().splitlines()[-1] if err.strip() else '(no summary)'}")
    return config, stop


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2000, help="round trips to time")
    parser.add_argument("--frames", type=int, default=50_000, help="frames per throughput run")
    parser.add_argument("--embedded", action="store_true", help="run the hub in a thread of this process")
    parser.add_argument("--peer", metavar="CONFIG_JSON", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.peer:
        peer(json.loads(args.peer))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        config, stop_hub = start_hub(args.embedded, tmp)
        bus = can.Bus(**config)
        helper = subprocess.Popen([sys.executable, "-m", "tools.bench_canbus", "--peer", json.dumps(config)],
                                  cwd=ROOT)
        try:
            wait_for_id(bus, READY, 15.0)
            round_trips(bus, 50)  # warm up
            times = sorted(round_trips(bus, args.rounds))
            us = [t * 1e6 for t in times]
            print(f"round trip through the hub (python-can both ends, {args.rounds} rounds): "
                  f"median {statistics.median(us):.0f} us, p90 {us[int(0.9 * len(us))]:.0f} us, "
                  f"p99 {us[int(0.99 * len(us))]:.0f} us, max {us[-1]:.0f} us")
            elapsed, count = python_can_one_way(bus, args.frames)
            print(f"python-can to python-can: {args.frames / elapsed:,.0f} frames/s "
                  f"({count} of {args.frames} received in {elapsed:.2f} s)")
            bus.send(can.Message(arbitration_id=QUIT, is_extended_id=False))
            helper.wait(10)
            frames = max(1000, args.frames // 1000 * 1000)
            elapsed, count = hub_capacity(config["port"], frames)
            print(f"hub capacity (raw TCP both ends): {count / elapsed:,.0f} frames/s "
                  f"({count} of {frames} received in {elapsed:.2f} s)")
        finally:
            if helper.poll() is None:
                helper.kill()
            bus.shutdown()
            stop_hub()
    return 0


if __name__ == "__main__":
    sys.exit(main())
