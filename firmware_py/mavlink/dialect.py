"""The MAVLink dialect the autopilot speaks: MAVLink 2 ``development`` (``common`` plus
AVAILABLE_MODES, which QGroundControl uses to name a generic autopilot's modes).

The module is imported directly, so no ``MAVLINK20`` environment variable is needed and
nothing global in pymavlink changes.
"""

from pymavlink.dialects.v20 import development as mavlink

__all__ = ["mavlink"]
