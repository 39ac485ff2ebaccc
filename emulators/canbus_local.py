"""The embedding rig's own node on the loopback hub, as a python-can bus.

`LocalCanBus(hub)` is what the rig (and through it the CAN pump face and the
fault layer's FaultyBus) uses when it embeds the hub (emulators/canbus.py) in
its own loop: `send(msg)` puts the frame straight into the hub's forwarding
(to the TCP clients, and into the hub's can.log), and `recv()` returns what
the TCP clients sent, as a raw-mode socketcand client would receive it: never
its own frames back. No text, no socket, no thread in between.

It lives apart from canbus.py so that the hub (and `hil canbus`) keeps to the
standard library: only this adapter needs python-can.

Differences from python-can's socketcand client, all on the side of a real
CAN node: remote frames are sent as remote frames (the stock client cannot
send them) and received as `is_remote_frame` messages (it drops them). The
bus has no file descriptor (`fileno()` raises NotImplementedError): the
embedding loop waits on the hub's sockets and then polls `recv(timeout=0)`.
With the hub embedded, `recv` never waits (the loop that would have to serve
the hub is the caller's); with the hub in its own thread (`start()`), it
waits up to `timeout` like any bus.
"""
from __future__ import annotations

import can

from emulators.canbus import CanHub
from emulators.clock_server import RigChannel


class LocalCanBus(can.BusABC):
    """An in-process python-can bus on `hub` (embedded or started), named `channel_info`."""

    def __init__(self, hub: CanHub, can_filters=None, name: str = "local", **kwargs):
        self._port = hub.local_port(name)
        self.channel = hub.channel
        self.channel_info = f"in-process node '{name}' on the loopback hub's {hub.channel}"
        self.counts = RigChannel("can")     # frames sent and received, for the clock's barrier
        super().__init__(channel=hub.channel, can_filters=can_filters, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("the local CAN bus is shut down")
        if msg.is_error_frame or msg.is_fd:
            raise can.CanOperationError("the loopback hub carries classic data and remote frames only")
        try:
            if msg.is_remote_frame:
                self._port.send_rtr(msg.arbitration_id, msg.dlc, msg.is_extended_id)
            else:
                self._port.send_frame(msg.arbitration_id, bytes(msg.data[:msg.dlc]), msg.is_extended_id)
        except (ValueError, OSError) as error:
            raise can.CanOperationError(f"cannot send {msg}: {error}") from error
        self.counts.written += 1

    def send_frame(self, can_id: int, data: bytes) -> None:
        """An 11-bit data frame: what send(can.Message(arbitration_id=can_id, data=data)) does,
        without the Message (see frame_sender)."""
        if self._is_shutdown:
            raise can.CanOperationError("the local CAN bus is shut down")
        try:
            self._port.send_frame(can_id, data, False)
        except (ValueError, OSError) as error:
            raise can.CanOperationError(f"cannot send frame 0x{can_id:X}: {error}") from error
        self.counts.written += 1

    def hold_frames(self) -> None:
        """What is sent until release_frames() is forwarded then, in one run (LocalPort.hold)."""
        self._port.hold()

    def release_frames(self) -> None:
        self._port.release()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        rx = self._port.rx
        while True:
            while rx:
                msg = _message(rx.popleft())
                self.counts.read += 1
                if self._filters is None or self._matches_filters(msg):
                    return msg
            if timeout == 0 or not self._port.wait(timeout):
                return None

    def _recv_internal(self, timeout):   # recv is overridden; BusABC still names this one
        return self.recv(timeout), True

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._port.close()
        super().shutdown()


class CountingBus:
    """Any python-can bus with the frames it sends and receives counted (`counts`), for the
    clock's barrier; everything else is the bus's own."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.counts = RigChannel("can")

    def __getattr__(self, name):
        return getattr(self.bus, name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        self.counts.written += 1

    def recv(self, timeout: float | None = None):
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.counts.read += 1
        return msg

    def shutdown(self) -> None:
        self.bus.shutdown()


def frame_sender(bus: can.BusABC):
    """A function (can_id, data) sending an 11-bit data frame on `bus`: its own send_frame if it
    has one (LocalCanBus, the fault layer's FaultyBus), else send() of a can.Message. On the
    embedded hub building the Message cost more than forwarding the frame (the CAN pump face
    sends four or five frames a tick)."""
    raw = getattr(bus, "send_frame", None)
    if raw is not None:
        return raw
    return lambda can_id, data: bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))


def _message(item: tuple) -> can.Message:
    kind, can_id, extended, value, t_s = item
    if kind == "frame":
        return can.Message(timestamp=t_s, arbitration_id=can_id, data=value, is_extended_id=extended,
                           is_rx=True)
    if kind == "rtr":
        return can.Message(timestamp=t_s, arbitration_id=can_id, is_remote_frame=True, dlc=value,
                           is_extended_id=extended, is_rx=True)
    return can.Message(timestamp=t_s, arbitration_id=can_id & 0x1FFFFFFF, is_error_frame=True,
                       data=value, is_extended_id=True, is_rx=True)
