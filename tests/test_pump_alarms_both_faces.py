"""Every pump alarm is seen on both wire faces of one pump: an EMCY with the
profile's code on CANopen, and the alarm code in the reply to ALARM on the
Asena line. (The communication watchdog's alarm, COMMS_LOST, needs a host
that goes quiet on each face: tests/test_pump_can.py and test_pump_serial.py.)
"""
from __future__ import annotations

import struct
import time
import uuid

import can
import pytest
import serial

from emulators.pump_can import CanopenPumpFace
from emulators.pump_model import Alarm, PumpConfig, SyringePump
from emulators.pump_serial import AsenaPumpFace
from emulators.pty_port import PtyPort
from protocol import asena
from protocol import pump_profile as pp

NODE = pp.DEFAULT_NODE_ID


class BothFaces:
    """One pump behind both faces, driven tick by tick in this thread."""

    def __init__(self, tmp_path, pump: SyringePump):
        self.pump, self.t_s = pump, 0.0
        channel = f"alarms-{uuid.uuid4().hex}"
        self.master = can.Bus(interface="virtual", channel=channel)
        self.can_face = CanopenPumpFace(can.Bus(interface="virtual", channel=channel), pump, node_id=NODE)
        self.port = PtyPort(tmp_path / "pump")
        self.serial_face = AsenaPumpFace(self.port, pump)
        self.host = serial.Serial(str(tmp_path / "pump"), 38400, timeout=0)
        self.master.send(can.Message(arbitration_id=0, data=[0x01, NODE], is_extended_id=False))
        self.frames: list[can.Message] = []
        self.serve()

    def serve(self):
        for _ in range(3):
            self.can_face.service(self.t_s)
            self.serial_face.service(self.t_s)
            time.sleep(0.002)

    def tick(self):
        self.serve()
        self.can_face.on_sync(self.t_s)
        self.serial_face.publish(self.t_s)
        self.pump.tick(self.t_s, 1.0)
        self.t_s += 1.0
        while (message := self.master.recv(0)) is not None:
            self.frames.append(message)

    def emcy_codes(self) -> list[int]:
        self.tick()   # EMCYs of alarms raised in the last tick go out at the next SYNC
        return [struct.unpack_from("<H", bytes(m.data))[0] for m in self.frames
                if m.arbitration_id == 0x80 + NODE]

    def asena_alarm(self) -> str:
        self.host.write(asena.encode_frame(("ALARM",)))
        decoder = asena.AsenaDecoder()
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:
            self.serial_face.service(self.t_s)
            for frame in decoder.feed(self.host.read(512)):
                if frame.command == "ALARM":
                    return frame.fields[1]
            time.sleep(0.005)
        raise AssertionError("no reply to ALARM")

    def close(self):
        self.host.close()
        self.serial_face.close()
        self.can_face.close()
        self.master.shutdown()


def occlusion(pump):
    pump.set_occlusion(True)


def near_empty(pump):
    pump.set_remaining_ml(4.0)


def empty(pump):
    pump.set_remaining_ml(0.01)


def device_fault(pump):
    pump.set_fault(True)


@pytest.mark.parametrize("cause, alarm, emcy_code, asena_code", [
    (occlusion, Alarm.OCCLUSION, pp.EMCY_CODES[pp.Alarm.OCCLUSION], asena.AsenaAlarm.OCCLUSION),
    (near_empty, Alarm.NEAR_EMPTY, pp.EMCY_CODES[pp.Alarm.NEAR_EMPTY], asena.AsenaAlarm.NEAR_EMPTY),
    (empty, Alarm.EMPTY, pp.EMCY_CODES[pp.Alarm.EMPTY], asena.AsenaAlarm.EMPTY),
    (device_fault, Alarm.FAULT, pp.EMCY_CODES[pp.Alarm.AIR_IN_LINE], asena.AsenaAlarm.FAULT),
])
def test_each_alarm_is_seen_on_both_faces(tmp_path, cause, alarm, emcy_code, asena_code):
    pump = SyringePump(PumpConfig())
    faces = BothFaces(tmp_path, pump)
    try:
        pump.start()
        pump.set_rate(100.0)
        faces.tick()
        assert faces.asena_alarm() == asena.AsenaAlarm.NONE.value and not faces.emcy_codes()
        cause(pump)
        for _ in range(120):
            faces.tick()
            if alarm in pump.alarms:
                break
        assert alarm in pump.alarms
        assert emcy_code in faces.emcy_codes()
        assert faces.asena_alarm() == asena_code.value
    finally:
        faces.close()
