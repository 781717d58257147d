"""The ground-station session's errors: each message is meant for the user."""

from __future__ import annotations

from firmware_py.mavlink.dialect import mavlink

__all__ = [
    "CommandFailed", "FlightAborted", "GcsError", "MissionTransferError", "ParamError", "VehicleLost",
    "VehicleNotFound", "WaitTimeout", "enum_name",
]


def enum_name(enum: str, value: int) -> str:
    """The dialect's name of ``value`` in MAVLink enum ``enum`` (e.g. ``MAV_RESULT_DENIED``), for messages."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum} {value}"


class GcsError(Exception):
    """Base of the ground-station errors; the message is meant for the user."""


class VehicleNotFound(GcsError):
    """No autopilot heartbeat arrived in time (SITL not running, wrong port)."""


class VehicleLost(GcsError):
    """The vehicle stopped talking (SITL killed, crashed or ended) during the session."""


class WaitTimeout(GcsError):
    """A wait's condition did not hold within its vehicle-time timeout."""


class FlightAborted(GcsError):
    """A wait gave up because the vehicle did something else (e.g. a failsafe left the mission)."""


class CommandFailed(GcsError):
    """A command was refused or never acknowledged.

    Attributes
    ----------
    command : int
    result : int or None
        The MAV_RESULT, None if no ack came.
    """

    def __init__(self, message: str, command: int, result: int | None) -> None:
        super().__init__(message)
        self.command = command
        self.result = result


class MissionTransferError(GcsError):
    """A mission upload, download or clear failed.

    Attributes
    ----------
    result : int or None
        The MAV_MISSION_RESULT of the vehicle's NACK, None on a timeout.
    """

    def __init__(self, message: str, result: int | None = None) -> None:
        super().__init__(message)
        self.result = result


class ParamError(GcsError):
    """A parameter is unknown, or a PARAM_SET was refused or not confirmed."""
