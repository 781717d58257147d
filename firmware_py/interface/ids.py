"""Numbers both ends of every link agree on: addresses, ports, ids, exit statuses, wire layout.

PX4's port scheme: the vehicle binds the sim link at 4560 + N, the autopilot serves the
offboard API at 14540 + N and QGroundControl at 14550; instance N is system id 1 + N.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "API_LOCAL_PORT", "API_PORT", "AUTOPILOT_COMPONENT", "CH_CHI", "CH_ROTOR1", "CH_ROTOR2", "CH_UPSILON", "ID_COMMAND_LONG",
    "EXIT_ERROR", "EXIT_OK", "EXIT_PEER_ABORTED", "EXIT_PEER_TIMEOUT", "EXIT_USAGE", "FB_CHI", "FB_ROTOR1",
    "FB_ROTOR2", "FB_UPSILON", "FEEDBACK_ACTIVE", "FIELDS_BARO", "FIELDS_IMU", "FIELDS_MAG", "GCS_LOCAL_PORT",
    "GCS_PORT", "HOST", "ID_ACTUATOR_OUTPUT_STATUS", "ID_ATT_POS_MOCAP", "ID_HEARTBEAT", "ID_HIL_ACTUATOR_CONTROLS",
    "ID_HIL_GPS", "ID_HIL_SENSOR", "ID_HIL_STATE_QUATERNION", "ID_STATUSTEXT", "SIM_PORT", "VEHICLE_COMPONENT",
    "api_port", "sim_port", "system_id",
]

#: Every socket of the project binds and sends on loopback only.
HOST = "127.0.0.1"
#: Sim-link UDP port of instance 0 (the vehicle binds it, as PX4's simulator does 4560).
SIM_PORT = 4560
#: Component id of the autopilot (both ends share the system id 1 + instance).
AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1
#: Component id of the simulated vehicle hardware (a peripheral without parameters).
VEHICLE_COMPONENT = mavlink2.MAV_COMP_ID_PERIPHERAL

#: Ground-station ports: QGroundControl's (one for all instances, as PX4's), and the offboard
#: API's of instance 0 (MAVSDK's default, + N per instance).
GCS_PORT = 14550
API_PORT = 14540
#: Local ports the autopilot binds, as PX4 SITL does: GCS link 18570 + N, API link 14580 + N.
GCS_LOCAL_PORT = 18570
API_LOCAL_PORT = 14580

#: Process exit statuses shared by mmc-vehicle, mmc-autopilot and mmc-sitl.
EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_PEER_TIMEOUT = 3
EXIT_PEER_ABORTED = 4

#: HIL_SENSOR.fields_updated bits.
FIELDS_IMU = 0x3F  # accelerometer and gyroscope, x y z
FIELDS_MAG = 0x1C0
FIELDS_BARO = 0x200 | 0x800 | 0x1000  # abs_pressure, pressure_alt, temperature

#: HIL_ACTUATOR_CONTROLS.controls channels (see docs/protocol.md).
CH_ROTOR1, CH_ROTOR2, CH_CHI, CH_UPSILON = 0, 1, 2, 3
#: ACTUATOR_OUTPUT_STATUS.actuator entries of the feedback (SI units).
FB_ROTOR1, FB_ROTOR2, FB_CHI, FB_UPSILON = 0, 1, 2, 3
FEEDBACK_ACTIVE = 0b1111


ID_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
ID_STATUSTEXT = mavlink2.MAVLINK_MSG_ID_STATUSTEXT
ID_HIL_SENSOR = mavlink2.MAVLINK_MSG_ID_HIL_SENSOR
ID_HIL_GPS = mavlink2.MAVLINK_MSG_ID_HIL_GPS
ID_ATT_POS_MOCAP = mavlink2.MAVLINK_MSG_ID_ATT_POS_MOCAP
ID_ACTUATOR_OUTPUT_STATUS = mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
ID_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
ID_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
#: Carries the failure injections the autopilot forwards to the vehicle (MAV_CMD_INJECT_FAILURE).
ID_COMMAND_LONG = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG


def sim_port(instance: int) -> int:
    """Sim-link UDP port of an instance (4560 + N)."""
    return SIM_PORT + instance


def system_id(instance: int) -> int:
    """MAVLink system id of an instance (1 + N)."""
    if not 0 <= instance <= 253:
        raise ValueError(f"instance must be within [0, 253], got {instance!r}")
    return 1 + instance




def api_port(instance: int) -> int:
    """Offboard-API UDP port of an instance (14540 + N)."""
    return API_PORT + instance
