"""What the BIS monitor's status bits and artifact masks mean, in both serial modes.

The same 16-bit status word (ASCII `BISBIT`, binary `bis_bits`) and 32-bit
artifact mask (ASCII `ARTF2`, binary `artifact_mask`) travel in both modes.
The vendor does not publish their meaning; the values below are the patterns
seen in real captures (protocol/spec/bis.md, "Status bits and artifact
masks"), and reading them as sensor off / lead off / artifact is this
project's choice. The emulated monitor (emulators/bis_model.py) writes these
patterns; the controller's client (controller/bis_client.py) reads them.
"""
from __future__ import annotations

NO_BIS = 0x8000                 # status bit 15: no BIS computed on the channel (no sensor)

# Artifact-mask patterns (whole patterns: a mask "has" one when all its bits are set).
ARTF_NO_SENSOR = 0x06001000     # no sensor connected (all channels), with NO_BIS
ARTF_LEAD_OFF = 0x00009010      # the channel whose electrode reads ~1000 kOhm (lead off)
ARTF_HIGH_IMPEDANCE = 0x00002000  # the combined channel while a lead is off
ARTF_ARTIFACT = 0x00000088      # seen while the sensor was being handled: an artifact

# Bits that say something about the sensor rather than about the signal.
SENSOR_BITS = ARTF_NO_SENSOR | ARTF_LEAD_OFF | ARTF_HIGH_IMPEDANCE

# Binary impedance test result bits (ImpedanceBlock.test_result).
IMPEDANCE_HIGH = 0x1
IMPEDANCE_NOISE = 0x2
IMPEDANCE_LEAD_OFF = 0x4


def has(mask: int | None, pattern: int) -> bool:
    return mask is not None and (mask & pattern) == pattern


def lead_off(mask: int | None) -> bool:
    """The channel's mask has the lead-off pattern."""
    return has(mask, ARTF_LEAD_OFF)


def artifact(mask: int | None) -> bool:
    """Any bit other than the sensor patterns' is an artifact flag."""
    return mask is not None and bool(mask & ~SENSOR_BITS)
