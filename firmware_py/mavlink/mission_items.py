"""Mission items as MISSION_ITEM_INT carries them: the encoding the autopilot and the ground station share.

:class:`MissionItem` is one stored item; :class:`MissionError` refuses one with the
MAV_MISSION_RESULT to NACK with. The items become Commander mission legs in
:mod:`firmware_py.navigation.mission_plan`, which also validates them. This module imports
only the dialect, so that a ground station can use it without loading the autopilot.

Supported items (see docs/gcs.md for the encoding):

* ``MAV_CMD_NAV_TAKEOFF`` (22): vertical climb to ``z`` (frames 3/6: above home; 0/5: AMSL).
* ``MAV_CMD_NAV_WAYPOINT`` (16): fly to x/y/z; param1 hold time (s), param4 yaw (deg,
  NaN keeps the yaw). From the ground the vehicle climbs vertically first.
* ``MAV_CMD_NAV_LOITER_TIME`` (19): fly to x/y/z (0/0 here), hold param1 seconds.
* ``MAV_CMD_NAV_LAND`` (21): fly to x/y (0/0 here) at the current altitude, land.
* ``MAV_CMD_NAV_RETURN_TO_LAUNCH`` (20): climb to RTL_RETURN_ALT, fly home, land.
* ``MAV_CMD_DO_CHANGE_SPEED`` (178): param2 horizontal speed (m/s) for the legs after it.
* ``MAV_CMD_DO_FIGURE_EIGHT`` (35): horizontal figure-8 about x/y/z; param1 major radius
  (negative: the other direction), param2 minor radius, param3 loops (0/NaN: until the
  next item is selected), param4 major-axis orientation from north (rad, NaN: north).
  The speed is the mission speed.
* :data:`MAV_CMD_MMC_FIGURE8` (31010, ``MAV_CMD_USER_1``): the paper's figure-8 with its
  timing, centred where the item starts: param1 omega (rad/s), param2 lateral amplitude,
  param3 second amplitude (m), param4 heading (deg, NaN: current yaw), x plane (0
  vertical, 1 horizontal), y loops, z ramp time (s, NaN: 3 periods, 0: abrupt start).
* Any other ``MAV_CMD_DO_*``: accepted and ignored (QGroundControl and MAVSDK insert
  gimbal and camera items).

Positional frames: 0 and 5 (global, AMSL), 3 and 6 (global, relative to home), 1 (local
NED: x/y in 1e-4 m, z down in m). ``x = y = 0`` (or INT32_MAX) means "here" where a
position is optional (take-off, land, loiter); ``z`` NaN keeps the altitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .dialect import mavlink

__all__ = [
    "COMMAND_NAMES", "GLOBAL_AMSL_FRAMES", "GLOBAL_RELATIVE_FRAMES", "INT32_MAX", "LOCAL_FRAMES", "MAV_CMD_MMC_FIGURE8",
    "MAX_ITEMS", "MIN_ALTITUDE_M", "MissionError", "MissionItem", "POSITIONAL_FRAMES",
    "UNLIMITED_LOOPS",
]

#: The paper's figure-8 with its timing (MAV_CMD_USER_1).
MAV_CMD_MMC_FIGURE8 = mavlink.MAV_CMD_USER_1
#: Largest mission accepted (MAV_MISSION_NO_SPACE above).
MAX_ITEMS = 500
#: Lowest waypoint allowed, above home (m).
MIN_ALTITUDE_M = 0.2
#: Loops flown by a DO_FIGURE_EIGHT without a loop count ("until the next item").
UNLIMITED_LOOPS = 1e6

#: Positional frames: global (AMSL), global relative to home, local NED.
GLOBAL_AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
GLOBAL_RELATIVE_FRAMES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED,)
POSITIONAL_FRAMES = GLOBAL_AMSL_FRAMES + GLOBAL_RELATIVE_FRAMES + LOCAL_FRAMES
#: x/y of an item that means "here" (besides 0/0), and the clamp of integer coordinates.
INT32_MAX = 2**31 - 1

#: MAV_CMD names by value.
COMMAND_NAMES = {value: entry.name for value, entry in mavlink.enums["MAV_CMD"].items()}


class MissionError(ValueError):
    """An item that cannot be accepted.

    Attributes
    ----------
    result : int
        The MAV_MISSION_RESULT to NACK with.
    seq : int
        The offending item.
    """

    def __init__(self, result: int, seq: int, text: str) -> None:
        super().__init__(f"item {seq}: {text}")
        self.result = result
        self.seq = seq


@dataclass(frozen=True)
class MissionItem:
    """One stored item, as MISSION_ITEM_INT carries it."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    @classmethod
    def from_message(cls, msg) -> "MissionItem":
        """From a MISSION_ITEM_INT, or a legacy MISSION_ITEM (float x/y are scaled)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.frame in GLOBAL_AMSL_FRAMES + GLOBAL_RELATIVE_FRAMES else (1e4 if msg.frame in LOCAL_FRAMES else 1.0)
            x, y = _to_int(x * scale), _to_int(y * scale)
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                   float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4), int(x), int(y),
                   float(msg.z), int(getattr(msg, "mission_type", 0)))

    def to_message(self, target_system: int, target_component: int, current: bool):
        """As MISSION_ITEM_INT to the given target."""
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, int(current), self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z, self.mission_type)


def _to_int(value: float) -> int:
    if not math.isfinite(value):
        return INT32_MAX
    return max(min(int(round(value)), INT32_MAX), -INT32_MAX - 1)
