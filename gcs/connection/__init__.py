"""A MAVLink 2 ground-station session with one vehicle over UDP.

:class:`Connection` binds (``udpin``) or sends to (``udpout``) a UDP port, finds the
autopilot by its HEARTBEAT, heartbeats as a ground station once per second of wall clock,
and offers what a mission script needs: commands with retries and ack matching
(COMMAND_LONG), modes, arming, mission upload / download / clear, parameters, and waits
in the style of ArduPilot's autotest (``wait_altitude``, ``wait_mode``,
``wait_mission_item``, ``wait_landed``, ``wait_disarmed``) whose timeouts are in
*vehicle* time (``time_boot_ms``), so a test means the same at any speed-up.

A background thread reads the socket continuously (a lockstep SITL at full speed sends
several hundred messages per second of wall clock), hands every message to an optional
:class:`gcs.recorder.Recorder` and keeps the vehicle's latest state. Every wait also
watches the link: no telemetry for ``stall_timeout_s`` seconds of wall clock, a vehicle
that announces its power-off, or an ``alive`` callback reporting a dead SITL process
raise :class:`VehicleLost` at once instead of waiting for the vehicle-time timeout.
Protocol retries (commands, missions, parameters) are timed in wall clock, as in MAVSDK.

The package, one job per module:

========== ================================================================================
errors     :class:`GcsError` and its kinds
endpoint   :class:`Endpoint`, :func:`parse_endpoint`
state      :class:`VehicleState`, :data:`MODES`, the state kept from the vehicle's messages
reader     the receive thread (datagrams to messages)
session    the core: socket, lifecycle, sending, link checks, request/reply plumbing
waits      waits in vehicle time
commands   COMMAND_LONG and the named commands
params     the parameter protocol
missions   the mission protocol
========== ================================================================================

:class:`Connection` joins the protocol classes, each a subclass of the session core.
Importing this package loads only the dialect and the mission encoding of the flight
software (no estimator, control law, commander or simulator).
"""

from __future__ import annotations

import logging

from firmware_py.mavlink.dialect import mavlink

from .commands import Commands
from .endpoint import Endpoint, parse_endpoint
from .errors import (
    CommandFailed, FlightAborted, GcsError, MissionTransferError, ParamError, VehicleLost, VehicleNotFound,
    WaitTimeout,
)
from .missions import Missions
from .params import Params
from .session import GCS_COMPONENT_ID, GCS_SYSTEM_ID
from .state import MODES, VehicleState
from .waits import Waits

__all__ = [
    "GCS_COMPONENT_ID",
    "GCS_SYSTEM_ID",
    "MODES",
    "CommandFailed",
    "Connection",
    "Endpoint",
    "FlightAborted",
    "GcsError",
    "MissionTransferError",
    "ParamError",
    "VehicleLost",
    "VehicleNotFound",
    "VehicleState",
    "WaitTimeout",
    "parse_endpoint",
]

log = logging.getLogger(__name__)

#: The rate a recording session asks for the SITL's ground truth at (HIL_STATE_QUATERNION, not
#: sent unless asked): the recorder's table rate, and the vehicle's default ``--truth-rate``.
TRUTH_RATE_HZ = 50.0


class Connection(Waits, Commands, Params, Missions):
    """A ground-station session with one autopilot.

    Parameters
    ----------
    endpoint : str or Endpoint
        Default ``udpin:127.0.0.1:14540`` (the autopilot's API link sends there first).
    recorder : gcs.recorder.Recorder, optional
        Gets every received message and every message sent. If it fails (disk full), the
        next wait or request raises its error once; the session then goes on unrecorded.
    sock : socket.socket, optional
        An already bound UDP socket to use instead of opening ``endpoint`` (the session
        owns it from then on).
    source_system, source_component : int
        This ground station's identity.
    target_system : int, optional
        Talk only to this system id (default: the first autopilot heard).
    stall_timeout_s : float
        Wall-clock seconds without any vehicle message (or, in a wait, without the vehicle
        clock advancing) before :class:`VehicleLost`.
    heartbeat_period_s : float
        Wall-clock period of this ground station's HEARTBEAT.
    alive : callable, optional
        Returns None while the vehicle's process is healthy, else a description of its
        end (e.g. ``"SITL exited with status 3"``); checked by every wait.

    Raises
    ------
    GcsError
        If the port cannot be bound.
    """

    def connect(self, timeout_s: float = 10.0) -> "Connection":
        """Start reading and wait (wall clock) for the autopilot's HEARTBEAT; when recording, ask
        for the SITL's ground truth (:data:`TRUTH_RATE_HZ`; a vehicle that refuses it is recorded
        without, as a real one).

        Raises
        ------
        VehicleNotFound
            If no HEARTBEAT arrives within ``timeout_s``.
        """
        super().connect(timeout_s)
        if self.recorder is not None:
            try:
                self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
                                  1e6 / TRUTH_RATE_HZ, retry_s=0.5, retries=1)
            except CommandFailed as exc:
                log.info("no ground truth from this vehicle (%s): the recording has no truth columns", exc)
        return self
