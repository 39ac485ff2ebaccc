"""The pump's rate step (emulators/pump_model.py, "Resolution"): 0.01 ml/h by
default, the resolution of both wires (Asena: 2 decimals; CANopen 0x2101: U32
in 0.01 ml/h) and a real GH's, so a rate goes through either face unchanged;
0.1 ml/h when configured, and then both faces read back the same rounded
value, since they sit on one model.

A standard CANopen master (the `canopen` package, with nothing but the EDS)
on one face, a host writing Asena frames on the other, one pump behind both.
"""
from __future__ import annotations

import uuid

import canopen
import pytest

from emulators.faces import NullLink
from emulators.pump_can import CanopenPumpFace
from emulators.pump_model import PumpConfig, SyringePump
from emulators.pump_serial import DEFAULT_SERIAL, AsenaPumpFace
from protocol import asena as a
from protocol import pump_profile as pp
from protocol.links import open_can
from tests.test_asena_dialects import MemoryPort, frame
from tests.test_pump_can import NODE, RigHarness
from tools.rig_setup import pump_config
from tools.scenario import load_scenario

KEY = a.remote_key(DEFAULT_SERIAL)


@pytest.fixture
def both_faces():
    made = []

    def make(config: PumpConfig):
        channel = f"resolution-{uuid.uuid4().hex}"
        rig_bus = open_can({"interface": "virtual", "channel": channel})
        pump = SyringePump(config)
        link = NullLink()
        can_face = CanopenPumpFace(rig_bus, pump, node_id=NODE, link=link)
        rig = RigHarness(rig_bus, pump, can_face, link, window_s=0.05)
        port = MemoryPort()
        serial_face = AsenaPumpFace(port, pump)
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.1
        network.bus = open_can({"interface": "virtual", "channel": channel})
        network.connect()
        node = network.add_node(NODE, str(pp.EDS_PATH))
        node.sdo.RESPONSE_TIMEOUT = 0.5
        made.append((rig, network, rig_bus))

        def ask(text: str) -> bytes:      # in the rig's thread, which owns the pump
            def exchange():
                port.inbox += frame(text)
                serial_face.service(rig.t_s)
                return port.take()
            return rig.call(exchange)
        return pump, node.sdo, ask
    yield make
    for rig, network, rig_bus in made:
        rig.stop()
        network.disconnect()
        rig_bus.shutdown()


def test_the_default_step_is_the_wires_in_the_model_the_daemon_and_the_rig():
    assert PumpConfig().rate_step_ml_h == 0.01
    # `hil rig` and `hil session` take the pump from the scenario ([pump] rate_resolution_ml_h)
    assert pump_config(load_scenario("nominal-induction")).rate_step_ml_h == 0.01, (
        "the scenario default of [pump] rate_resolution_ml_h (tools/scenario.py PumpSpec and _read_pump) "
        "should be 0.01 ml/h, a real GH's resolution (conformance clause ASENA-4.7)")


@pytest.mark.parametrize("step, sent_c, taken_c, asena_sent, asena_taken", [
    (0.01, 12345, 12345, "3.456", "3.46"),
    (0.1, 12345, 12350, "3.456", "3.50"),       # 123.45 -> 123.5, half-up on the decimal value
    (0.1, 12344, 12340, "0.14", "0.10"),
])
def test_both_faces_take_and_read_back_the_same_rate(both_faces, step, sent_c, taken_c, asena_sent, asena_taken):
    pump, sdo, ask = both_faces(PumpConfig(rate_step_ml_h=step))
    sdo[pp.RATE_SETPOINT.index].raw = sent_c                        # CANopen 0x2101, 0.01 ml/h
    assert sdo[pp.RATE_SETPOINT.index].raw == taken_c
    assert pump.rate_set_ml_h == taken_c / 100
    assert ask("INF_RATE") == frame(f"INF_RATE^{taken_c / 100:.2f}^ml/h")   # the Asena face reads the same
    assert ask(f"REMOTE_CTRL^ENABLED^{KEY}").startswith(b"!REMOTE_CTRL^ENABLED^")
    assert ask(f"INF_RATE^{asena_sent}^ml/h") == frame(f"INF_RATE^{asena_taken}^ml/h")
    taken_wire = round(float(asena_taken) * 100)
    assert sdo[pp.RATE_SETPOINT.index].raw == taken_wire            # and CANopen reads that back
    assert pump.rate_set_ml_h == float(asena_taken)
