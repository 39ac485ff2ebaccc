"""The syringe pump's CANopen profile, by name.

The object dictionary itself is `pump.eds` (the single source: the emulator's
LocalNode and the controller's RemoteNode both load it). This module only names
what is in it, plus the bit meanings and codes that an EDS cannot express; the
tests check that the two agree. The specification is spec/canopen-pump.md.

Wire units: rates 0.01 ml/h, volumes 0.001 ml, concentration 0.001 mg/ml,
pressure mmHg, times ms of bus (simulation) time.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntFlag
from pathlib import Path

import canopen
from canopen.objectdictionary import datatypes as _dt

EDS_PATH = Path(__file__).resolve().with_name("pump.eds")

DEFAULT_NODE_ID = 0x10        # the pump
CONTROLLER_NODE_ID = 0x01     # whose heartbeat the pump watches by default (0x1016)

# CiA 301 data type codes used by the profile
BOOLEAN = _dt.BOOLEAN
INTEGER16 = _dt.INTEGER16
UNSIGNED8 = _dt.UNSIGNED8
UNSIGNED16 = _dt.UNSIGNED16
UNSIGNED32 = _dt.UNSIGNED32
VISIBLE_STRING = _dt.VISIBLE_STRING


@dataclass(frozen=True)
class Entry:
    """One variable of the object dictionary, as the EDS declares it."""

    index: int
    subindex: int
    data_type: int
    access: str                 # "ro", "rw", "wo" or "const"
    pdo_mappable: bool = False
    unit: str = ""
    scale: float = 1.0          # physical value = wire value * scale


# ---- communication profile area (CiA 301)
DEVICE_TYPE = Entry(0x1000, 0, UNSIGNED32, "ro")
ERROR_REGISTER = Entry(0x1001, 0, UNSIGNED8, "ro", True)
ERROR_HISTORY_COUNT = Entry(0x1003, 0, UNSIGNED8, "rw")   # write 0 to clear
ERROR_HISTORY_DEPTH = 8
ERROR_HISTORY = tuple(Entry(0x1003, n, UNSIGNED32, "ro") for n in range(1, ERROR_HISTORY_DEPTH + 1))
COB_ID_SYNC = Entry(0x1005, 0, UNSIGNED32, "rw")             # bit 30 (producer) refused: a consumer only
COMM_CYCLE_PERIOD_US = Entry(0x1006, 0, UNSIGNED32, "rw")    # expected SYNC period, us of bus time; 0 = none
DEVICE_NAME = Entry(0x1008, 0, VISIBLE_STRING, "const")
COB_ID_TIME = Entry(0x1012, 0, UNSIGNED32, "rw")
COB_ID_EMCY = Entry(0x1014, 0, UNSIGNED32, "rw")
CONSUMER_HEARTBEAT_COUNT = Entry(0x1016, 0, UNSIGNED8, "ro")
CONSUMER_HEARTBEAT_1 = Entry(0x1016, 1, UNSIGNED32, "rw")   # node id << 16 | time_ms
PRODUCER_HEARTBEAT_MS = Entry(0x1017, 0, UNSIGNED16, "rw")
IDENTITY_COUNT = Entry(0x1018, 0, UNSIGNED8, "ro")
VENDOR_ID = Entry(0x1018, 1, UNSIGNED32, "ro")
PRODUCT_CODE = Entry(0x1018, 2, UNSIGNED32, "ro")
REVISION_NUMBER = Entry(0x1018, 3, UNSIGNED32, "ro")
SERIAL_NUMBER = Entry(0x1018, 4, UNSIGNED32, "ro")

# PDO parameter records (sub 1 COB-ID, sub 2 transmission type; mapping static)
RPDO1_COMM = 0x1400
RPDO1_MAPPING = 0x1600
TPDO_COMM = (0x1800, 0x1801, 0x1802)
TPDO_MAPPING = (0x1A00, 0x1A01, 0x1A02)

# ---- manufacturer area: 0x20xx configuration (SDO), 0x21xx process data (PDO)
CONCENTRATION = Entry(0x2000, 0, UNSIGNED32, "rw", unit="mg/ml", scale=0.001)
SYRINGE_SIZE = Entry(0x2001, 0, UNSIGNED16, "rw", unit="ml")
SYRINGE_FILL_VOLUME = Entry(0x2002, 0, UNSIGNED32, "rw", unit="ml", scale=0.001)
RATE_MIN = Entry(0x2003, 0, UNSIGNED32, "rw", unit="ml/h", scale=0.01)
RATE_MAX = Entry(0x2004, 0, UNSIGNED32, "rw", unit="ml/h", scale=0.01)
NEAR_EMPTY_THRESHOLD = Entry(0x2005, 0, UNSIGNED32, "rw", unit="ml", scale=0.001)
OCCLUSION_LIMIT = Entry(0x2006, 0, INTEGER16, "rw", unit="mmHg")
HOST_LOSS_ACTION = Entry(0x2007, 0, UNSIGNED8, "rw")
COMMAND_WORD = Entry(0x2100, 0, UNSIGNED16, "rw", True)
RATE_SETPOINT = Entry(0x2101, 0, UNSIGNED32, "rw", True, unit="ml/h", scale=0.01)
STATUS_WORD = Entry(0x2110, 0, UNSIGNED16, "ro", True)
ACTUAL_RATE = Entry(0x2111, 0, UNSIGNED32, "ro", True, unit="ml/h", scale=0.01)
INFUSED_VOLUME = Entry(0x2112, 0, UNSIGNED32, "ro", True, unit="ml", scale=0.001)
REMAINING_VOLUME = Entry(0x2113, 0, UNSIGNED32, "ro", True, unit="ml", scale=0.001)
LINE_PRESSURE = Entry(0x2114, 0, INTEGER16, "ro", True, unit="mmHg")
ALARM_FLAGS = Entry(0x2115, 0, UNSIGNED32, "ro", True)

HOST_LOSS_STOP = 0        # values of HOST_LOSS_ACTION
HOST_LOSS_KEEP_RATE = 1

# Every named variable, for iteration (tests, tools)
ENTRIES: dict[str, Entry] = {
    name: value for name, value in globals().items() if isinstance(value, Entry)
}
ENTRIES.update({f"ERROR_HISTORY_{n}": e for n, e in enumerate(ERROR_HISTORY, start=1)})

# ---- default PDO layouts, in mapping order (all transmission type 1)
RPDO1_LAYOUT = (COMMAND_WORD, RATE_SETPOINT)
TPDO_LAYOUTS = (
    (STATUS_WORD, ACTUAL_RATE),               # TPDO1, 6 bytes
    (INFUSED_VOLUME, REMAINING_VOLUME),       # TPDO2, 8 bytes
    (ALARM_FLAGS, LINE_PRESSURE, ERROR_REGISTER),  # TPDO3, 7 bytes
)

# ---- COB-IDs (pre-defined connection set)
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080           # the default of 0x1005
TIME_COB_ID = 0x100
EMCY_COB_BASE = 0x080
RPDO1_COB_BASE = 0x200
TPDO_COB_BASES = (0x180, 0x280, 0x380)
SDO_RX_COB_BASE = 0x600       # requests to the pump
SDO_TX_COB_BASE = 0x580       # the pump's responses
HEARTBEAT_COB_BASE = 0x700

# NMT states as carried in heartbeat / boot-up frames
NMT_BOOTUP = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F


class Command(IntFlag):
    """Command word bits; each acts on its rising edge (0 -> 1)."""

    START = 1 << 0
    STOP = 1 << 1            # wins over START when both rise together
    ACK_ALARMS = 1 << 2
    CLEAR_VOLUME = 1 << 3


COMMAND_RESERVED_MASK = 0xFFFF & ~int(Command.START | Command.STOP | Command.ACK_ALARMS | Command.CLEAR_VOLUME)


class Status(IntFlag):
    """Status word bits."""

    INFUSING = 1 << 0
    STOPPED = 1 << 1          # always the complement of INFUSING
    ALARM_ACTIVE = 1 << 2     # any alarm flag set
    REMOTE_OK = 1 << 3        # NMT operational and controller heartbeat not lost
    SETPOINT_REFUSED = 1 << 4
    OCCLUSION = 1 << 5
    NEAR_EMPTY = 1 << 6
    EMPTY = 1 << 7
    COMMS_LOST = 1 << 8
    COMMAND_REFUSED = 1 << 9  # the last START edge was refused


class Alarm(IntFlag):
    """Alarm flags (0x2115) bits."""

    OCCLUSION = 1 << 0
    NEAR_EMPTY = 1 << 1
    EMPTY = 1 << 2
    COMMS_LOST = 1 << 3
    SETPOINT_REFUSED = 1 << 4
    AIR_IN_LINE = 1 << 5
    BATTERY_LOW = 1 << 6


# Alarms mirrored in the status word
ALARM_STATUS_BITS: dict[Alarm, Status] = {
    Alarm.OCCLUSION: Status.OCCLUSION,
    Alarm.NEAR_EMPTY: Status.NEAR_EMPTY,
    Alarm.EMPTY: Status.EMPTY,
    Alarm.COMMS_LOST: Status.COMMS_LOST,
    Alarm.SETPOINT_REFUSED: Status.SETPOINT_REFUSED,
}
# Alarms that stop the infusion (COMMS_LOST too when HOST_LOSS_ACTION is stop)
STOPPING_ALARMS = Alarm.OCCLUSION | Alarm.EMPTY | Alarm.AIR_IN_LINE
# Alarms that stay set until acknowledged after their cause has gone; the
# others follow their condition.
LATCHED_ALARMS = Alarm.OCCLUSION | Alarm.EMPTY | Alarm.AIR_IN_LINE | Alarm.COMMS_LOST

# ---- EMCY (CiA 301 codes where one fits, else the device-specific range 0xFF00..)
EMCY_ERROR_RESET = 0x0000       # sent when an alarm clears
EMCY_HEARTBEAT_LOST = 0x8130    # CiA 301: life guard / heartbeat error
EMCY_RPDO_LENGTH = 0x8210       # CiA 301: PDO not processed due to length error
EMCY_CODES: dict[Alarm, int] = {
    Alarm.OCCLUSION: 0xFF01,
    Alarm.NEAR_EMPTY: 0xFF02,
    Alarm.EMPTY: 0xFF03,
    Alarm.SETPOINT_REFUSED: 0xFF04,
    Alarm.AIR_IN_LINE: 0xFF05,
    Alarm.BATTERY_LOW: 0xFF06,
    Alarm.COMMS_LOST: EMCY_HEARTBEAT_LOST,
}

EMCY_SYNC_LOST = 0x8100         # CiA 301: communication, generic (no SYNC for 1.5 x 0x1006)

# Error register (0x1001) bits
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10
ERROR_REGISTER_MANUFACTURER = 0x80

# ---- SDO abort codes the pump answers with (CiA 301)
ABORT_READ_ONLY = 0x06010002
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_MAX_LESS_THAN_MIN = 0x06090036
ABORT_PARAMETER_INCOMPATIBLE = 0x06040043
ABORT_DEVICE_STATE = 0x08000022

# ---- SYNC (CiA 301): COB-ID bits of 0x1005, the optional counter byte
COB_ID_SYNC_PRODUCER = 1 << 30    # "gen": this node produces SYNC (the pump cannot: abort 0x06090030)
COB_ID_EXTENDED = 1 << 29         # 29-bit identifier (the pump has 11-bit ones only: abort 0x06090030)
SYNC_COUNTER_MAX = 240            # a SYNC counter runs 1..0x1019 of its producer, at most 240
SYNC_TIMEOUT_CYCLES = 1.5         # SYNC lost after this many communication cycle periods (0x1006)

RATE_WIRE_PER_ML_H = 100          # 1 = 0.01 ml/h
VOLUME_WIRE_PER_ML = 1000         # 1 = 0.001 ml
CONCENTRATION_WIRE_PER_MG_ML = 1000   # 1 = 0.001 mg/ml
RATE_LIMIT_ML_H = 1200.0          # the largest rate the profile carries (HighLimit)
_U32_MAX = 0xFFFFFFFF


def load_od(node_id: int = DEFAULT_NODE_ID) -> canopen.ObjectDictionary:
    """The pump's object dictionary, with $NODEID resolved for `node_id`."""
    return canopen.import_od(str(EDS_PATH), node_id)


def _to_wire(value: float, per_unit: int, what: str) -> int:
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{what} must be a finite number >= 0, got {value!r}")
    raw = round(value * per_unit)
    if raw > _U32_MAX:
        raise ValueError(f"{what} {value!r} does not fit an UNSIGNED32")
    return raw


def rate_ml_h_to_wire(rate_ml_h: float) -> int:
    return _to_wire(rate_ml_h, RATE_WIRE_PER_ML_H, "rate_ml_h")


def wire_to_rate_ml_h(raw: int) -> float:
    return raw / RATE_WIRE_PER_ML_H


def volume_ml_to_wire(volume_ml: float) -> int:
    return _to_wire(volume_ml, VOLUME_WIRE_PER_ML, "volume_ml")


def wire_to_volume_ml(raw: int) -> float:
    return raw / VOLUME_WIRE_PER_ML


def concentration_mg_ml_to_wire(concentration_mg_ml: float) -> int:
    return _to_wire(concentration_mg_ml, CONCENTRATION_WIRE_PER_MG_ML, "concentration_mg_ml")


def wire_to_concentration_mg_ml(raw: int) -> float:
    return raw / CONCENTRATION_WIRE_PER_MG_ML


def setpoint_acceptable(setpoint_raw: int, rate_min_raw: int, rate_max_raw: int) -> bool:
    """The refusal rule: 0 (no flow) or within [rate minimum, rate maximum]."""
    return setpoint_raw == 0 or rate_min_raw <= setpoint_raw <= rate_max_raw


def setpoint_wire(rate_ml_h: float, rate_min_ml_h: float) -> int:
    """The setpoint a master sends for rate_ml_h: in wire units, and 0 (no flow)
    where the rate is below the pump's minimum, which the pump would refuse."""
    raw = rate_ml_h_to_wire(rate_ml_h)
    return 0 if raw < rate_ml_h_to_wire(rate_min_ml_h) else raw


def restricted_can_id(can_id: int) -> bool:
    """CiA 301's restricted CAN-IDs (NMT, reserved, TIME's neighbours, default SDO and
    NMT error control ranges): no COB-ID object may be set to one."""
    return (can_id <= 0x07F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF
            or 0x601 <= can_id <= 0x67F or 0x6E0 <= can_id <= 0x6FF or 0x701 <= can_id <= 0x7FF)


def sync_counter(data: bytes) -> int | None:
    """A SYNC frame's counter: 0 without one (DLC 0), 1..240 with one (DLC 1); None if the
    frame is malformed (a counter of 0 or above 240, or more than one data byte)."""
    if not data:
        return 0
    if len(data) == 1 and 1 <= data[0] <= SYNC_COUNTER_MAX:
        return data[0]
    return None


def rising_edges(previous_word: int, word: int) -> Command:
    """The command bits that went 0 -> 1; reserved bits are ignored."""
    return Command(word & ~previous_word & ~COMMAND_RESERVED_MASK & 0xFFFF)


def error_register(alarms: int) -> int:
    """0x1001 for a set of active alarm flags."""
    if not alarms:
        return 0
    register = ERROR_REGISTER_GENERIC
    if alarms & Alarm.COMMS_LOST:
        register |= ERROR_REGISTER_COMMUNICATION
    if alarms & ~Alarm.COMMS_LOST:
        register |= ERROR_REGISTER_MANUFACTURER
    return register


def emcy_data(alarms: int) -> bytes:
    """The 5 manufacturer bytes of an EMCY frame: alarm flags (u32 LE) after the change, 0."""
    return struct.pack("<IB", alarms & _U32_MAX, 0)


def alarms_from_emcy_data(data: bytes) -> int | None:
    """Alarm flags from an EMCY frame's manufacturer bytes; None if too short."""
    if len(data) < 4:
        return None
    return struct.unpack_from("<I", data)[0]


# ---- TIME (TIME_OF_DAY): ms after midnight (28 bits) + days since 1984-01-01
_TIME_EPOCH_UNIX_S = 441763200
_DAY_S = 86400


def encode_time_of_day(t_unix_s: float) -> bytes:
    days, rest_s = divmod(t_unix_s - _TIME_EPOCH_UNIX_S, _DAY_S)
    if days < 0 or days > 0xFFFF:
        raise ValueError(f"time {t_unix_s!r} is outside the TIME_OF_DAY range (1984-2163)")
    ms = min(int(round(rest_s * 1000)), _DAY_S * 1000 - 1)
    return struct.pack("<IH", ms, int(days))


def decode_time_of_day(data: bytes) -> float | None:
    """Unix time in seconds from a TIME frame; None if malformed (never raises)."""
    if len(data) < 6:
        return None
    ms, days = struct.unpack_from("<IH", data)
    ms &= 0x0FFFFFFF   # the top 4 bits are reserved
    if ms >= _DAY_S * 1000:
        return None
    return _TIME_EPOCH_UNIX_S + days * _DAY_S + ms / 1000
