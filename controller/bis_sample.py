"""One BIS reading as the controller sees it, whatever the monitor's serial mode.

The BIS client (controller/bis_client.py) builds these from the monitor's
frames (binary PROCESSED_VARS, one a second; ASCII data lines); the safety
supervisor decides from them whether the reading may reach the algorithm.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class BisSample:
    """A processed-variables reading; None where the monitor sent no value.

    t_s comes from the frames, never from the wall clock: binary mode counts
    PROCESSED_VARS (one a second; the frame sequence counts seconds), ASCII mode
    reads the line's TIME field (seconds since the first line, or any other
    origin: only differences are used). A frame the monitor repeats (same
    sequence number, or the same TIME) has the same t_s: the supervisor sees a
    stamp that does not advance. It should not go back in time across a
    reopen of the port; the loop copes if it does (a monitor restart).
    """

    t_s: float
    bis: float | None
    sqi_pct: float | None
    emg_db: float | None = None
    sr_pct: float | None = None
    sensor_ok: bool = True        # a sensor is connected and BIS is computed (binary: no NO_BIS flag)
    artifact: bool = False        # the monitor flags an artifact on the channel used
    lead_off: bool = False        # an electrode reports lead off (binary impedance test result)
    source_seq: int | None = None  # the device's sequence (binary payload sequence; ASCII: line count)
    arrival_t_s: float | None = None  # clock time the client decoded it (None: unknown, "now")

    def record(self) -> dict:
        return dataclasses.asdict(self)
