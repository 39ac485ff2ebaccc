"""What the rig expects of a device's wire face, and what a face may tell the rig.

The rig owns one clock (emulators/clock_server.py) and one single-threaded event loop. A face never
starts a thread and never sleeps: the rig waits on its file descriptors and
calls `service` whenever input may be there, and `publish` at every tick.
See the order of a tick in emulators/rig.py.
"""
from __future__ import annotations

from typing import Protocol


class RigLink(Protocol):
    """Callbacks from a face to the rig."""

    def command_received(self) -> None:
        """A rate command arrived (the rig's tick log notes when)."""

    def host_took_control(self) -> None:
        """A controller took the pump (NMT operational, Asena remote enabled)."""

    def event(self, kind: str, **fields) -> None:
        """Something worth the session's event log (stamped with simulation time)."""


class Face(Protocol):
    def fds(self) -> list[int]:
        """File descriptors the rig waits on for this face's input."""

    def service(self, t_s: float) -> None:
        """Handle all input available now, without blocking; answer at once."""

    def publish(self, t_s: float) -> None:
        """Tick boundary: send the periodic outputs for simulation time t_s."""

    def close(self) -> None:
        """Release ports; idempotent."""


class NullLink:
    """A RigLink for a face running without a rig (daemons, tests)."""

    def __init__(self):
        self.commands = 0
        self.in_control = False
        self.events: list[tuple[str, dict]] = []

    def command_received(self) -> None:
        self.commands += 1

    def host_took_control(self) -> None:
        self.in_control = True

    def event(self, kind: str, **fields) -> None:
        self.events.append((kind, fields))
