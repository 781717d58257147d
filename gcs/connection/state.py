"""What a ground-station session knows about its vehicle, kept from the vehicle's messages.

:class:`VehicleState` is the snapshot a mission script reads (and every wait's predicate
gets); :class:`StateTracker` updates it from each message of the target autopilot. Both
are plain data and logic (no socket, no thread, no clock): the session calls
:meth:`StateTracker.update` under its lock.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from firmware_py.mavlink.dialect import mavlink

from .errors import enum_name

__all__ = ["MODES", "StateTracker", "VehicleState"]

vehicle_log = logging.getLogger("gcs.vehicle")

#: Mode name -> PX4 (main, sub) mode, as the autopilot encodes HEARTBEAT.custom_mode (docs/gcs.md).
MODES: dict[str, tuple[int, int]] = {
    "ready": (4, 1),
    "takeoff": (4, 2),
    "hold": (4, 3),
    "mission": (4, 4),
    "return": (4, 5),
    "land": (4, 6),
    "offboard": (6, 0),
}
_MODE_NAMES = {v: k for k, v in MODES.items()}

#: STATUSTEXTs kept in :attr:`VehicleState.texts` (the newest).
_TEXTS_KEPT = 500


@dataclass
class VehicleState:
    """What the session knows about the vehicle (updated by the reader thread).

    Positions are the vehicle's estimate: ``local_ned_m`` from LOCAL_POSITION_NED,
    ``relative_alt_m`` (above home) from GLOBAL_POSITION_INT, ``home_ned_m`` from
    HOME_POSITION. ``time_s`` is the vehicle time of the newest timed message.
    """

    time_s: float | None = None
    heartbeats: int = 0
    custom_mode: int | None = None
    base_mode: int = 0
    system_status: int | None = None
    landed_state: int | None = None
    relative_alt_m: float | None = None
    local_ned_m: tuple[float, float, float] | None = None
    home_ned_m: tuple[float, float, float] | None = None
    prearm_ok: bool = False
    mission_seq: int | None = None
    mission_total: int | None = None
    mission_state: int | None = None
    reached: dict[int, float] = field(default_factory=dict)
    seq_started: dict[int, float] = field(default_factory=dict)
    texts: list[tuple[float, int, str]] = field(default_factory=list)
    messages: int = 0
    truth_messages: int = 0

    @property
    def armed(self) -> bool:
        """SAFETY_ARMED in the last heartbeat."""
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str | None:
        """Mode name (a key of :data:`MODES`), ``custom 0x…`` if unknown, None before a heartbeat."""
        if self.custom_mode is None:
            return None
        key = ((self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF)
        return _MODE_NAMES.get(key, f"custom 0x{self.custom_mode:08x}")

    @property
    def landed(self) -> bool:
        """EXTENDED_SYS_STATE says on the ground."""
        return self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


class StateTracker:
    """Keeps a :class:`VehicleState` from the target autopilot's messages.

    Parameters
    ----------
    target_component : int
        The autopilot's component id: only its heartbeats count.

    Attributes
    ----------
    state : VehicleState
    lost : str or None
        Set when the vehicle announces its end (POWEROFF, FLIGHT_TERMINATION).
    """

    def __init__(self, target_component: int) -> None:
        self.target_component = target_component
        self.state = VehicleState()
        self.lost: str | None = None
        self._text_chunks: dict[int, list[str]] = {}

    def update(self, msg) -> bool:
        """Take in one message of the target system; return True if it advanced the vehicle clock.

        STATUSTEXTs (reassembled from their 50-character chunks) are kept and logged on the
        ``gcs.vehicle`` logger (warnings and worse at WARNING, the rest at INFO).
        """
        mtype = msg.get_type()
        s = self.state
        s.messages += 1
        advanced = False
        t = None
        ms = getattr(msg, "time_boot_ms", None)
        if ms is not None:
            t = ms * 1e-3
        elif mtype == "HIL_STATE_QUATERNION":
            t = msg.time_usec * 1e-6
        if t is not None and (s.time_s is None or t > s.time_s):
            s.time_s = t
            advanced = True
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component:
                return advanced
            s.heartbeats += 1
            s.custom_mode, s.base_mode, s.system_status = int(msg.custom_mode), int(msg.base_mode), int(msg.system_status)
            if s.system_status in (mavlink.MAV_STATE_POWEROFF, mavlink.MAV_STATE_FLIGHT_TERMINATION):
                self.lost = f"the vehicle announced {enum_name('MAV_STATE', s.system_status)}"
        elif mtype == "EXTENDED_SYS_STATE":
            s.landed_state = int(msg.landed_state)
        elif mtype == "GLOBAL_POSITION_INT":
            s.relative_alt_m = msg.relative_alt * 1e-3
        elif mtype == "LOCAL_POSITION_NED":
            s.local_ned_m = (msg.x, msg.y, msg.z)
        elif mtype == "HOME_POSITION":
            s.home_ned_m = (msg.x, msg.y, msg.z)
        elif mtype == "SYS_STATUS":
            s.prearm_ok = bool(msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        elif mtype == "MISSION_CURRENT":
            if (msg.seq != s.mission_seq or msg.seq not in s.seq_started) and s.time_s is not None:
                s.seq_started[int(msg.seq)] = s.time_s
            s.mission_seq, s.mission_total = int(msg.seq), int(msg.total)
            s.mission_state = int(getattr(msg, "mission_state", 0))
        elif mtype == "MISSION_ITEM_REACHED":
            s.reached.setdefault(int(msg.seq), s.time_s if s.time_s is not None else math.nan)
        elif mtype == "STATUSTEXT":
            self._on_text(msg)
        elif mtype == "HIL_STATE_QUATERNION":
            s.truth_messages += 1
        return advanced

    def _on_text(self, msg) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        text = text.rstrip("\x00")
        text_id = int(getattr(msg, "id", 0))
        if text_id:
            parts = self._text_chunks.setdefault(text_id, [])
            parts.append(text)
            if len(text) == 50:
                return
            text = "".join(self._text_chunks.pop(text_id))
        t = self.state.time_s if self.state.time_s is not None else 0.0
        self.state.texts.append((t, int(msg.severity), text))
        del self.state.texts[:-_TEXTS_KEPT]
        level = logging.WARNING if msg.severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
        vehicle_log.log(level, "vehicle t=%.2f s: %s", t, text)
