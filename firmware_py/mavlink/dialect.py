"""The MAVLink dialect the autopilot speaks: MAVLink 2 ``development`` (``common`` plus
AVAILABLE_MODES, which QGroundControl uses to name a generic autopilot's modes).

The module is imported directly, so no ``MAVLINK20`` environment variable is needed and
nothing global in pymavlink changes. It also holds what both ends of a ground-station
link need beyond the generated dialect (the ground station imports only this module and
:mod:`.mission_items` of the flight software's MAVLink package).
"""

from pymavlink.dialects.v20 import development as mavlink

__all__ = ["FORCE_MAGIC", "mavlink", "reset_parser"]

#: MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (arm without checks, disarm in flight).
FORCE_MAGIC = 21196


def reset_parser(parser: mavlink.MAVLink) -> None:
    """Make a pymavlink parser forget any partial frame, so that the next datagram parses from its start.

    UDP carries whole frames: a datagram's unparsed tail (a truncated frame) must not be
    glued to the next datagram's bytes. pymavlink has no public call for this, so the
    parser's buffer state is set as its constructor leaves it.
    """
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
