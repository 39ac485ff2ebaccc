"""`hil canbus`: the loopback CAN segment as a daemon (socketcand protocol on 127.0.0.1).

Runs until SIGINT or SIGTERM, then closes every connection and flushes the
log. Where it listens is printed on standard output and, with --endpoints,
written (atomically) as JSON: {"can": {"interface": "socketcand", "host": ...,
"port": ..., "channel": ...}}, the configuration a python-can client passes to
can.Bus(**config).
"""
from __future__ import annotations

import json
import os
import signal
import sys
import threading

from emulators.canbus import DEFAULT_CHANNEL, DEFAULT_QUEUE_LIMIT_FRAMES, CanHub, check_channel
from tools.usage import UsageError


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "canbus", help="the loopback CAN segment: a socketcand hub on 127.0.0.1 for python-can clients")
    parser.add_argument("--port", type=int, default=0,
                        help="TCP port on 127.0.0.1 (default 0: pick a free one and report it)")
    parser.add_argument("--channel", default=DEFAULT_CHANNEL,
                        help=f"bus name clients open (default {DEFAULT_CHANNEL})")
    parser.add_argument("--any-channel", action="store_true",
                        help="accept any bus name in '< open NAME >', not only --channel")
    parser.add_argument("--log", metavar="FILE.log",
                        help="write every frame to a candump .log file (python-can can.LogReader reads it)")
    parser.add_argument("--endpoints", metavar="FILE", help="write where the hub listens as JSON")
    parser.add_argument("--queue-limit", type=int, default=DEFAULT_QUEUE_LIMIT_FRAMES, metavar="FRAMES",
                        help="frames queued per client before its frames are dropped "
                             f"(default {DEFAULT_QUEUE_LIMIT_FRAMES})")
    parser.set_defaults(func=run)


def write_json_atomically(path: str, obj: dict) -> None:
    """Readers polling for the file never see half of it."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def run(args) -> int:
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be 0..65535 (0 = pick a free one), got {args.port}")
    try:
        check_channel(args.channel)
    except ValueError as error:
        raise UsageError(f"--{error}") from None
    if args.queue_limit < 1:
        raise UsageError(f"--queue-limit must be a positive number of frames, got {args.queue_limit}")
    if args.log is not None and not args.log.endswith(".log"):
        raise UsageError(f"--log must name a .log file (candump format), got {args.log!r}")
    hub = CanHub(port=args.port, channel=args.channel, log_path=args.log,
                 queue_limit_frames=args.queue_limit, any_channel=args.any_channel)
    try:
        hub.start()
    except OSError as error:
        where = f"log {args.log}" if error.filename else f"127.0.0.1:{args.port}"
        raise UsageError(f"cannot open {where}: {error.strerror or error}") from None

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    try:
        endpoints = {"can": hub.can_config}
        if args.endpoints:
            try:
                write_json_atomically(args.endpoints, endpoints)
            except OSError as error:
                raise UsageError(f"cannot write --endpoints {args.endpoints}: {error.strerror}") from None
        print(f"hil canbus: socketcand hub on 127.0.0.1:{hub.port}, channel {args.channel}"
              + (f", log {args.log}" if args.log else ""), flush=True)
        print(json.dumps(endpoints), flush=True)
        while not stop.wait(0.5):
            if not hub.running:
                print("hil canbus: the hub stopped unexpectedly", file=sys.stderr)
                return 1
    finally:
        hub.stop()
        s = hub.stats
        print(f"hil canbus: stopped; frames in {s.frames_in}, out {s.frames_out}, "
              f"dropped {s.frames_dropped}, malformed {s.malformed}, "
              f"connections {s.clients_total}", file=sys.stderr, flush=True)
    return 0
