"""The CANopen pump profile: the EDS, the names in pump_profile, open_can.

A stock canopen master (RemoteNode built from the EDS alone) talks to a stock
LocalNode built from the same EDS over python-can's virtual bus: no emulator
logic is involved, so these tests check the profile itself.
"""
import configparser
import re
import socket
import struct
import threading
import time
import uuid

import can
import canopen
import pytest
from canopen.emcy import EmcyError
from canopen.sdo import SdoAbortedError
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import pump_profile as pp
from protocol.links import LinkError, open_can

NODE_ID = pp.DEFAULT_NODE_ID
DATA_TYPE_BITS = {pp.BOOLEAN: 1, pp.UNSIGNED8: 8, pp.UNSIGNED16: 16, pp.INTEGER16: 16,
                  pp.UNSIGNED32: 32}


# ---------------------------------------------------------------- helpers

def read_eds() -> configparser.RawConfigParser:
    """The EDS read the way DS-306 tools read it, independently of canopen."""
    eds = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    eds.optionxform = str
    eds.read(pp.EDS_PATH)
    return eds


def index_sections(eds) -> list[int]:
    return [int(s, 16) for s in eds.sections() if re.fullmatch(r"[0-9A-Fa-f]{4}", s)]


def variables(od):
    """Every (index, subindex, ODVariable) of an object dictionary."""
    for index in od:
        obj = od[index]
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            yield index, 0, obj
        else:
            for sub in obj:
                yield index, sub, obj[sub]


def sdo_var(node, index, sub):
    obj = node.sdo[index]
    return obj if isinstance(node.object_dictionary[index], canopen.objectdictionary.ODVariable) \
        else obj[sub]


def connect(channel: str) -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.02      # fast shutdown of the notifier thread
    network.bus = open_can({"interface": "virtual", "channel": channel})
    network.connect()
    return network


@pytest.fixture
def pump_and_master():
    """A stock LocalNode (the pump's OD only) and a stock RemoteNode, same virtual channel."""
    channel = f"pump-profile-{uuid.uuid4().hex}"
    pump_net, master_net = connect(channel), connect(channel)
    pump = canopen.LocalNode(NODE_ID, pp.load_od(NODE_ID))
    pump_net.add_node(pump)
    master = master_net.add_node(NODE_ID, str(pp.EDS_PATH))   # RemoteNode from the EDS alone
    master.sdo.RESPONSE_TIMEOUT = 1.0
    yield pump, master, channel
    master_net.disconnect()
    pump_net.disconnect()


# ---------------------------------------------------------------- the EDS file

def test_eds_loads_in_canopen_with_node_id_resolved():
    od = pp.load_od(0x22)
    assert isinstance(od, canopen.ObjectDictionary)
    assert pp.EDS_PATH.is_absolute() and pp.EDS_PATH.name == "pump.eds"
    assert od[0x1014].default == 0x80 + 0x22
    assert od[0x1400][1].default == 0x200 + 0x22
    assert od[0x1800][1].default & 0x7FF == 0x180 + 0x22
    info = od.device_information
    assert (info.nr_of_RXPDO, info.nr_of_TXPDO) == (1, 3)
    assert info.product_number == od[0x1018][2].default
    assert info.revision_number == od[0x1018][3].default
    assert info.vendor_number == od[0x1018][1].default


def test_eds_object_lists_and_device_info_are_consistent():
    eds = read_eds()
    listed = {}
    for section in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        count = int(eds.get(section, "SupportedObjects"), 0)
        entries = [int(eds.get(section, str(n)), 0) for n in range(1, count + 1)]
        assert len([k for k in eds.options(section) if k != "SupportedObjects"]) == count
        listed[section] = entries
    assert listed["MandatoryObjects"] == [0x1000, 0x1001, 0x1018]
    assert all(0x1000 <= i < 0x2000 for i in listed["OptionalObjects"])
    assert all(0x2000 <= i < 0x6000 for i in listed["ManufacturerObjects"])
    every_listed = sum(listed.values(), [])
    assert sorted(every_listed) == sorted(index_sections(eds))   # each object listed exactly once

    rpdos = [i for i in index_sections(eds) if 0x1400 <= i < 0x1600]
    tpdos = [i for i in index_sections(eds) if 0x1800 <= i < 0x1A00]
    assert int(eds.get("DeviceInfo", "NrOfRXPDO"), 0) == len(rpdos) == 1
    assert int(eds.get("DeviceInfo", "NrOfTXPDO"), 0) == len(tpdos) == 3
    for comm in rpdos + tpdos:   # every communication record has its mapping record
        assert f"{comm + 0x200:04X}" in eds.sections()
    # static mapping: not granular, no dynamic channels
    assert int(eds.get("DeviceInfo", "Granularity"), 0) == 0
    assert int(eds.get("DeviceInfo", "DynamicChannelsSupported"), 0) == 0


def test_every_eds_entry_is_complete_for_a_stock_tool():
    eds = read_eds()
    for index in index_sections(eds):
        section = f"{index:04X}"
        object_type = int(eds.get(section, "ObjectType"), 0)
        subs = [s for s in eds.sections() if s.upper().startswith(section + "SUB")]
        if object_type == 0x7:
            entries = [section]
            assert not subs
        else:
            assert object_type in (0x8, 0x9), section
            assert int(eds.get(section, "SubNumber"), 0) == len(subs), section
            entries = subs
            highest = int(eds.get(f"{section}sub0", "DefaultValue"), 0)
            if index != 0x1003:   # there sub 0 counts the errors recorded so far
                assert highest == len(subs) - 1, f"{section}sub0 must give the highest sub-index"
        for entry in entries:
            for key in ("ParameterName", "ObjectType", "DataType", "AccessType", "DefaultValue",
                        "PDOMapping"):
                assert eds.has_option(entry, key), f"[{entry}] lacks {key}"
            assert eds.get(entry, "AccessType") in ("ro", "rw", "wo", "const"), entry
            if eds.has_option(entry, "LowLimit"):
                low, high = (int(eds.get(entry, k), 0) for k in ("LowLimit", "HighLimit"))
                default = eds.get(entry, "DefaultValue")
                assert low <= int(default, 0) <= high, entry


def test_pdo_mappings_fit_and_point_at_mappable_objects():
    od = pp.load_od()
    for mapping in (pp.RPDO1_MAPPING, *pp.TPDO_MAPPING):
        count = od[mapping][0].default
        total_bits = 0
        for sub in range(1, count + 1):
            entry = od[mapping][sub].default
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            target = od[index] if subindex == 0 and isinstance(
                od[index], canopen.objectdictionary.ODVariable) else od[index][subindex]
            assert target.pdo_mappable, f"0x{index:04X} mapped but PDOMapping=0"
            assert bits == DATA_TYPE_BITS[target.data_type]
            total_bits += bits
        assert total_bits <= 64


# ---------------------------------------------------------------- names in pump_profile

def test_every_named_entry_exists_in_the_eds_as_declared():
    od = pp.load_od()
    assert len(pp.ENTRIES) >= 35
    for name, entry in pp.ENTRIES.items():
        obj = od[entry.index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[entry.subindex]
        assert var.data_type == entry.data_type, name
        assert var.access_type == entry.access, name
        assert var.pdo_mappable == entry.pdo_mappable, name
        assert var.unit == entry.unit, name
        assert var.factor == pytest.approx(entry.scale), name
        if entry.scale != 1:   # the unit is stated in the name a stock tool shows
            assert f"[{entry.scale:g} {entry.unit}]" in var.name, name


def test_every_eds_object_is_named_in_pump_profile():
    named = {e.index for e in pp.ENTRIES.values()}
    named |= {pp.RPDO1_COMM, pp.RPDO1_MAPPING, *pp.TPDO_COMM, *pp.TPDO_MAPPING}
    assert set(pp.load_od()) == named


def test_limits_carry_the_documented_range():
    od = pp.load_od()
    setpoint = od[pp.RATE_SETPOINT.index]
    assert setpoint.max == pp.rate_ml_h_to_wire(1200.0) == 120000   # 1200.00 ml/h fits
    assert od[pp.RATE_MAX.index].max == setpoint.max
    assert od[pp.RATE_MAX.index].default == setpoint.max
    assert pp.wire_to_rate_ml_h(od[pp.RATE_MIN.index].default) == pytest.approx(0.1)
    assert pp.wire_to_concentration_mg_ml(od[pp.CONCENTRATION.index].default) == 10.0  # 1 %
    assert od[pp.SYRINGE_SIZE.index].default == 50
    assert od[pp.SYRINGE_FILL_VOLUME.index].default == pp.volume_ml_to_wire(50)
    assert od[pp.HOST_LOSS_ACTION.index].default == pp.HOST_LOSS_STOP
    assert (od[pp.HOST_LOSS_ACTION.index].min, od[pp.HOST_LOSS_ACTION.index].max) == (
        pp.HOST_LOSS_STOP, pp.HOST_LOSS_KEEP_RATE)
    heartbeat = od[0x1016][1].default
    assert (heartbeat >> 16) & 0xFF == pp.CONTROLLER_NODE_ID and heartbeat & 0xFFFF > 1000
    assert od[pp.STATUS_WORD.index].default == pp.Status.STOPPED


def test_emcy_codes_are_distinct_and_in_the_right_cia301_classes():
    assert set(pp.EMCY_CODES) == set(pp.Alarm)
    assert len(set(pp.EMCY_CODES.values())) == len(pp.Alarm)
    assert pp.EMCY_CODES[pp.Alarm.COMMS_LOST] == 0x8130
    stamp = 0.0
    for alarm, code in pp.EMCY_CODES.items():
        desc = EmcyError(code, 0, b"", stamp).get_desc()
        assert desc == ("Monitoring" if alarm is pp.Alarm.COMMS_LOST else "Device Specific")
    assert EmcyError(pp.EMCY_ERROR_RESET, 0, b"", stamp).get_desc() == "Error Reset / No Error"
    assert EmcyError(pp.EMCY_RPDO_LENGTH, 0, b"", stamp).get_desc() == "Monitoring"
    assert pp.error_register(0) == 0
    assert pp.error_register(pp.Alarm.COMMS_LOST) == 0x11
    assert pp.error_register(pp.Alarm.OCCLUSION | pp.Alarm.EMPTY) == 0x81
    # every alarm in the status word sits on its own bit
    assert len({int(b) for b in pp.ALARM_STATUS_BITS.values()}) == len(pp.ALARM_STATUS_BITS)


def test_command_edges():
    S, P, A = pp.Command.START, pp.Command.STOP, pp.Command.ACK_ALARMS
    assert pp.rising_edges(0, S) == S
    assert pp.rising_edges(S, S) == 0                     # held: no new edge
    assert pp.rising_edges(S, S | P) == P
    assert pp.rising_edges(0, 0xFFF0 | A) == A            # reserved bits ignored
    assert pp.setpoint_acceptable(0, 10, 120000)          # 0 = no flow, always accepted
    assert not pp.setpoint_acceptable(5, 10, 120000)      # below minimum: refused, not clamped
    assert pp.setpoint_acceptable(120000, 10, 120000)
    assert not pp.setpoint_acceptable(120001, 10, 120000)


def test_scaling_helpers():
    assert pp.rate_ml_h_to_wire(12.34) == 1234
    assert pp.wire_to_rate_ml_h(120000) == 1200.0
    assert pp.volume_ml_to_wire(0.001) == 1
    assert pp.concentration_mg_ml_to_wire(10) == 10000
    for bad in (-0.01, float("nan"), float("inf"), 1e8):
        with pytest.raises(ValueError, match="rate_ml_h"):
            pp.rate_ml_h_to_wire(bad)


@settings(max_examples=100, deadline=None)
@given(st.floats(min_value=0, max_value=1200))
def test_rate_round_trip_within_resolution(rate_ml_h):
    assert abs(pp.wire_to_rate_ml_h(pp.rate_ml_h_to_wire(rate_ml_h)) - rate_ml_h) <= 0.005 + 1e-9


class _Capture:
    def __init__(self):
        self.frames = []

    def send_message(self, can_id, data, remote=False):
        self.frames.append((can_id, bytes(data)))


def test_time_of_day_matches_canopen_time_producer():
    t_unix_s = 1_700_000_123.456
    capture = _Capture()
    canopen.timestamp.TimeProducer(capture).transmit(t_unix_s)
    (cob_id, data), = capture.frames
    assert cob_id == pp.TIME_COB_ID
    assert pp.encode_time_of_day(t_unix_s) == data
    assert pp.decode_time_of_day(data) == pytest.approx(t_unix_s, abs=1e-3)
    # 1984-01-01 00:00 is day 0, ms 0
    assert pp.encode_time_of_day(441763200) == bytes(6)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=10))
def test_time_of_day_decoder_never_raises(data):
    t = pp.decode_time_of_day(data)
    assert t is None or t >= 441763200
    assert pp.alarms_from_emcy_data(data) is None or len(data) >= 4


# ---------------------------------------------------------------- a stock master on the bus

def test_master_reads_every_object_over_sdo(pump_and_master):
    pump, master, _ = pump_and_master
    checked = 0
    for index, sub, var in variables(master.object_dictionary):
        value = sdo_var(master, index, sub).raw
        assert value == var.default, f"0x{index:04X}:{sub:02X}"
        checked += 1
    assert checked == sum(1 for _ in variables(pp.load_od()))
    assert master.sdo[0x1008].raw == "HIL syringe pump"   # segmented upload


def _new_value(var):
    if (var.index, var.subindex) == (0x1003, 0):
        return 0                                          # the only value 0x1003:00 takes
    if var.data_type == pp.VISIBLE_STRING:
        return None
    high = var.max if var.max is not None else (1 << DATA_TYPE_BITS[var.data_type]) - 1
    return var.default + 1 if var.default < high else var.default - 1


def test_master_writes_every_writable_object_and_is_refused_read_only(pump_and_master):
    pump, master, _ = pump_and_master
    written = refused = 0
    for index, sub, var in variables(master.object_dictionary):
        target = sdo_var(master, index, sub)
        if var.writable:
            value = _new_value(var)
            target.raw = value
            assert target.raw == value, f"0x{index:04X}:{sub:02X}"
            written += 1
        elif var.data_type != pp.VISIBLE_STRING:
            with pytest.raises(SdoAbortedError) as abort:
                target.raw = var.default
            assert abort.value.code == pp.ABORT_READ_ONLY
            refused += 1
    writable = [e for e in pp.ENTRIES.values() if e.access == "rw"]
    assert written >= len(writable) and refused > 0
    # the pump's OD now holds what the master wrote
    assert pump.sdo[pp.RATE_SETPOINT.index].raw == 1
    master.sdo[pp.PRODUCER_HEARTBEAT_MS.index].raw = 0     # stop canopen's wall-clock heartbeat


def test_master_pdo_configuration_from_the_eds_maps_the_documented_variables(pump_and_master):
    _, master, _ = pump_and_master
    master.tpdo.read(from_od=True)
    master.rpdo.read(from_od=True)
    sizes = {1: 6, 2: 8, 3: 7}     # bytes, as the spec's PDO table says
    for n, layout in enumerate(pp.TPDO_LAYOUTS, start=1):
        pdo = master.tpdo[n]
        assert pdo.enabled and pdo.trans_type == 1
        assert pdo.cob_id == pp.TPDO_COB_BASES[n - 1] + NODE_ID
        assert not pdo.rtr_allowed
        assert [(v.index, v.subindex) for v in pdo.map] == [(e.index, e.subindex) for e in layout]
        assert len(pdo.data) == sizes[n]
    rpdo = master.rpdo[1]
    assert rpdo.enabled and rpdo.trans_type == 1 and rpdo.cob_id == 0x200 + NODE_ID
    assert [(v.index, v.subindex) for v in rpdo.map] == [
        (e.index, e.subindex) for e in pp.RPDO1_LAYOUT]
    assert [v.offset for v in rpdo.map] == [0, 16]


def test_rpdo_from_the_master_arrives_in_the_pump_od(pump_and_master):
    pump, master, channel = pump_and_master
    sniffer = open_can({"interface": "virtual", "channel": channel})
    try:
        arrived = threading.Event()

        def store(pdo_map):   # what the emulator does on SYNC: copy the RPDO into its OD
            for var in pdo_map.map:
                pump.set_data(var.index, var.subindex, var.get_data())
            arrived.set()

        pump.rpdo.read(from_od=True)
        pump.rpdo[1].add_callback(store)
        master.rpdo.read(from_od=True)
        master.rpdo[1][pp.COMMAND_WORD.index].raw = pp.Command.START | pp.Command.ACK_ALARMS
        master.rpdo[1][pp.RATE_SETPOINT.index].raw = pp.rate_ml_h_to_wire(1200.0)
        master.rpdo[1].transmit()
        assert arrived.wait(2.0)
        frame = sniffer.recv(1.0)
        # the byte layout of the spec, independently of canopen
        assert frame.arbitration_id == 0x200 + NODE_ID
        assert bytes(frame.data) == struct.pack("<HI", 0x0005, 120000)
        assert pump.sdo[pp.RATE_SETPOINT.index].raw == 120000
        assert master.sdo[pp.COMMAND_WORD.index].raw == 0x0005
    finally:
        sniffer.shutdown()


def test_tpdo_from_the_pump_reaches_the_master(pump_and_master):
    pump, master, _ = pump_and_master
    pump.tpdo.read(from_od=True)
    master.tpdo.read(from_od=True)
    status = pp.Status.INFUSING | pp.Status.REMOTE_OK
    pump.tpdo[1][pp.STATUS_WORD.index].raw = status
    pump.tpdo[1][pp.ACTUAL_RATE.index].raw = pp.rate_ml_h_to_wire(250.5)
    pump.tpdo[1].transmit()
    assert master.tpdo[1].wait_for_reception(2.0) is not None
    assert master.tpdo[1][pp.STATUS_WORD.index].raw == status
    assert master.tpdo[1][pp.ACTUAL_RATE.index].phys == pytest.approx(250.5)   # Factor from EDS


def test_emcy_and_nmt_with_stock_services(pump_and_master):
    pump, master, _ = pump_and_master
    alarms = pp.Alarm.OCCLUSION | pp.Alarm.NEAR_EMPTY
    code = pp.EMCY_CODES[pp.Alarm.OCCLUSION]
    pump.emcy.send(code, pp.error_register(alarms), pp.emcy_data(alarms))
    error = master.emcy.wait(code, timeout=2.0)
    assert error is not None and error.register == 0x81
    assert pp.alarms_from_emcy_data(error.data) == alarms
    master.nmt.state = "OPERATIONAL"
    deadline = time.monotonic() + 2.0
    while pump.nmt.state != "OPERATIONAL" and time.monotonic() < deadline:
        time.sleep(0.005)
    assert pump.nmt.state == "OPERATIONAL"


# ---------------------------------------------------------------- open_can

def test_open_can_virtual_config_exchanges_frames():
    config = {"interface": "virtual", "channel": f"open-can-{uuid.uuid4().hex}"}
    a, b = open_can(config), open_can(config)
    try:
        assert isinstance(a, can.BusABC)
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        frame = b.recv(1.0)
        assert frame is not None and frame.arbitration_id == 0x080
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("config, words", [
    (None, ["dict"]),
    ("virtual", ["dict"]),
    ({"channel": "can0"}, ["interface", "socketcan"]),
    ({"interface": "vcan", "channel": "x"}, ["unknown interface", "'vcan'", "virtual", "socketcand"]),
    ({"interface": 3}, ["unknown interface"]),
    ({"interface": "socketcand", "channel": "can0"}, ["host"]),
    ({"interface": "socketcand", "host": "127.0.0.1", "port": "29536", "channel": "can0"},
     ["port"]),
])
def test_open_can_bad_config_names_the_problem(config, words):
    with pytest.raises(LinkError) as error:
        open_can(config)
    for word in words:
        assert word in str(error.value)
    assert isinstance(error.value, ValueError)


def test_open_can_socketcand_with_nobody_listening_fails_fast():
    with socket.socket() as probe:      # a port that was free a moment ago
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    started = time.monotonic()
    with pytest.raises(LinkError, match=f"127.0.0.1:{port}"):
        open_can({"interface": "socketcand", "host": "127.0.0.1", "port": port, "channel": "can0"})
    assert time.monotonic() - started < 3.0


def test_a_master_sends_no_flow_below_the_pump_minimum_rather_than_a_refused_setpoint():
    assert pp.setpoint_wire(0.06, 0.1) == 0            # would be refused: below the minimum
    assert pp.setpoint_wire(0.1, 0.1) == 10
    assert pp.setpoint_wire(120.004, 0.1) == 12000
    assert all(pp.setpoint_acceptable(pp.setpoint_wire(r / 1000, 0.1), 10, 120000) for r in range(0, 1000))
