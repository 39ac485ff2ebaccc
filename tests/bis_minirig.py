"""A small stand-in for the rig around the BIS monitor face, for the BIS tests
(tests/test_bis_monitor.py, tests/test_bis_client.py).

A thread services the face whenever its port may have input (as the rig's
selector loop does); simulation time advances only when a test calls
`tick()`: model.update on the scripted patient sample, then face.publish, as
in step 1-2 of the rig's tick. One lock keeps the face single-threaded.

With `faults` (a fault timeline, as RigConfig.events: (t_s, kind, params)),
the face sits behind the fault layer as in the rig (emulators/faults.py:
the port wrapped, the face bound) and each tick starts with timeline.tick;
what the timeline logs is in `fault_log` as (kind, fields).
"""
from __future__ import annotations

import select
import threading
import time

from emulators.bis_model import BisMonitorModel
from emulators.bis_monitor import BisMonitorFace
from emulators.faults import FaultTimeline
from emulators.pty_port import PtyPort
from emulators.simulated_patient import PatientSample


def patient_sample(t_s: float, bis: float) -> PatientSample:
    return PatientSample(t_s=t_s, cp_ug_ml=0.0, ce_ug_ml=0.0, bis_true=bis, bis_measured=bis,
                         disturbance_bis=0.0, ec50_ug_ml=6.0)


def script_bis(t_s: float) -> float:
    """The scripted patient: BIS 90 falling 1 per second, held at 40."""
    return max(40.0, 90.0 - t_s)


class RecordingLink:
    def __init__(self):
        self.events: list[tuple[str, dict]] = []

    def command_received(self):
        pass

    def host_took_control(self):
        pass

    def event(self, kind, **fields):
        self.events.append((kind, fields))

    def kinds(self) -> list[str]:
        return [k for k, _ in self.events]


class MiniRig:
    def __init__(self, path, mode: str = "binary", ascii_period_s: int = 5, t0_s: float = 0.0,
                 bis=script_bis, processing: str = "ideal", faults=None):
        self.path = path
        self.bis = bis
        self.t_s = t0_s
        self.port = PtyPort(path)
        self.model = BisMonitorModel(processing=processing, seed=0)
        self.link = RecordingLink()
        self.fault_log: list[tuple[str, dict]] = []
        self.timeline = None
        port = self.port
        if faults is not None:
            self.timeline = FaultTimeline(faults, seed=0, bis_model=self.model,
                                          log=lambda kind, source, **f: self.fault_log.append((kind, f)))
            port = self.timeline.wrap_port("bis", self.port)
        self.face = BisMonitorFace(port, self.model, mode=mode, ascii_period_s=ascii_period_s,
                                   link=self.link)
        if self.timeline is not None:
            self.timeline.bind_faces(bis=self.face)
        self.readings = []
        self.sent: list[bool] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._fd = self.port.fileno()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop.is_set():
            try:
                select.select([self._fd], [], [], 0.01)
            except (OSError, ValueError):
                return
            with self.lock:
                if self._stop.is_set():
                    return
                self.face.service(self.t_s)

    def tick(self, n: int = 1) -> list[bool]:
        """n ticks of 1 s: model.update, face.publish; what publish returned."""
        out = []
        with self.lock:
            for _ in range(n):
                if self.timeline is not None:
                    self.timeline.tick(self.t_s)
                reading = self.model.update(patient_sample(self.t_s, self.bis(self.t_s)))
                self.readings.append(reading)
                sent = self.face.publish(self.t_s, reading)
                out.append(sent)
                self.sent.append(sent)
                self.t_s += 1.0
        return out

    def serve_until(self, predicate, timeout_s: float = 3.0) -> None:
        """Service the face until predicate() holds (a client's request was answered)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self.lock:
                self.face.service(self.t_s)
                if predicate():
                    return
            assert time.monotonic() < deadline, "the face never got there"
            time.sleep(0.01)

    def output_on(self) -> None:
        self.serve_until(lambda: self.face.output_on)

    def close(self):
        self._stop.set()
        with self.lock:
            self.face.close()
        self._thread.join(timeout=1.0)
