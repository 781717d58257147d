"""Commands: COMMAND_LONG with retries and ack matching, and the named commands a mission script uses.

Retries are timed in wall clock (as MAVSDK's) and carry an increasing ``confirmation``;
an IN_PROGRESS ack is waited through; a refusal raises
:class:`~gcs.connection.errors.CommandFailed` with the vehicle's STATUSTEXT reason.
"""

from __future__ import annotations

import math

from firmware_py.mavlink.dialect import FORCE_MAGIC, mavlink

from .errors import CommandFailed, enum_name
from .session import Session
from .state import MODES

__all__ = ["Commands"]


class Commands(Session):
    """The commands of a session."""

    def command_long(self, command: int, *params: float, retry_s: float = 1.0, retries: int = 3) -> int:
        """Send COMMAND_LONG, retrying until its COMMAND_ACK; return the MAV_RESULT.

        Retries carry an increasing ``confirmation``; IN_PROGRESS acks are waited through.

        Raises
        ------
        CommandFailed
            If the result is not ACCEPTED (with the vehicle's STATUSTEXT reason), or no ack
            came after the retries.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")
        name = enum_name("MAV_CMD", command)
        texts_before = len(self.state.texts)

        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_command_long_message(self.target_system, self.target_component, command,
                                                           min(attempt, 255), *p))

        def match(m) -> bool:
            return m.get_type() == "COMMAND_ACK" and m.command == command and self._from_target(m) and self._for_us(m)

        with self._subscribe(match) as box:
            ack = self._exchange(send, box, lambda m: m.result != mavlink.MAV_RESULT_IN_PROGRESS, name, retry_s,
                                 retries)
        if ack is None:
            raise CommandFailed(f"{name}: no COMMAND_ACK after {retries + 1} tries", command, None)
        if ack.result != mavlink.MAV_RESULT_ACCEPTED:
            reason = self._reason(texts_before)
            raise CommandFailed(f"{name} refused: {enum_name('MAV_RESULT', ack.result)}"
                                f"{': ' + reason if reason else ''}", command, int(ack.result))
        return int(ack.result)

    def arm(self, force: bool = False) -> None:
        """Arm (``force``: skip the pre-arm checks)."""
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE_MAGIC if force else 0.0)

    def disarm(self, force: bool = False) -> None:
        """Disarm (``force``: also in flight)."""
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_MAGIC if force else 0.0)

    def takeoff(self, altitude_m: float = math.nan) -> None:
        """Take off to ``altitude_m`` above home (NaN: the MIS_TAKEOFF_ALT parameter)."""
        self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, altitude_m)

    def land(self) -> None:
        """Land here."""
        self.command_long(mavlink.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)

    def return_to_launch(self) -> None:
        """Return to launch: climb to RTL_RETURN_ALT, fly home, land."""
        self.command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def set_mode(self, mode: str) -> None:
        """Select ``mode`` (a key of :data:`~gcs.connection.MODES`) with MAV_CMD_DO_SET_MODE."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        main, sub = MODES[mode]
        self.command_long(mavlink.MAV_CMD_DO_SET_MODE, float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main),
                          float(sub))

    def hold(self) -> None:
        """Hold position (AUTO.LOITER)."""
        self.set_mode("hold")

    def set_message_rate(self, message: str | int, rate_hz: float) -> None:
        """Stream ``message`` (name or id) at ``rate_hz`` of vehicle time (0: off) with SET_MESSAGE_INTERVAL."""
        msg_id = message if isinstance(message, int) else getattr(mavlink, f"MAVLINK_MSG_ID_{message}")
        interval = -1.0 if rate_hz <= 0.0 else 1e6 / rate_hz
        self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval)

    def start_mission(self, first: int = 0) -> None:
        """MAV_CMD_MISSION_START from item ``first`` (forgets the items reached before)."""
        with self._cond:
            self.state.reached.clear()
            self.state.seq_started = {k: v for k, v in self.state.seq_started.items() if k == first}
        self.command_long(mavlink.MAV_CMD_MISSION_START, float(first), 0.0)
