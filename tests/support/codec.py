"""Sensor frames to encode and pymavlink as the reference encoder: what the codec tests of the
framing (test_framing) and of the sim link (test_lockstep) check against."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.interface.framing import pymavlink_message
from firmware_py.interface.messages import ActuatorCommand
from sitl.plant import Plant
from sitl.sensors import SensorSuite

__all__ = ["frames", "pymavlink_pack"]


def frames(preset: str, n: int, seed: int = 3):
    """``n`` sensor frames of the ``preset`` sensors, from a plant flown by a varying command."""
    plant = Plant(on_ground=False, position_ned_m=(1.0, -2.0, -3.0))
    sensors = SensorSuite(preset, seed=seed)
    hover = plant.airframe.hover_rotor_speed_rad_s
    out = []
    for k in range(n):
        out.append(sensors.sample(plant.truth))
        plant.step(ActuatorCommand((hover + (k % 7), hover), (0.001 * (k % 5), -0.002)), 0.004)
    return out


def pymavlink_pack(system: int, component: int, messages, seq: int = 0, **options) -> bytes:
    """The reference encoder: pymavlink packs ``(id, wire values)`` messages or pymavlink objects."""
    mav = mavlink2.MAVLink(None, system, component)
    mav.seq = seq
    out = b""
    for m in messages:
        out += (m if isinstance(m, mavlink2.MAVLink_message) else pymavlink_message(*m)).pack(mav, **options)
        mav.seq = (mav.seq + 1) & 0xFF
    return out
