"""Flight-mode encoding on the wire: PX4 main/sub modes in HEARTBEAT.custom_mode.

MAVSDK decodes ``custom_mode`` the PX4 way for every autopilot that is not ArduPilot, so
this autopilot reports ``custom_mode = main << 16 | sub << 24`` although it announces
itself as ``MAV_AUTOPILOT_GENERIC``. The same table decodes mode requests
(MAV_CMD_DO_SET_MODE, the SET_MODE message, MAV_CMD_DO_SET_STANDARD_MODE) and feeds
AVAILABLE_MODES, from which QGroundControl names the modes of a generic autopilot.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.commander import Mode

__all__ = [
    "ModeInfo",
    "MODES",
    "custom_mode_of",
    "decode_custom_mode",
    "decode_standard_mode",
    "mode_info",
    "mode_name",
    "PX4_MAIN_AUTO",
    "PX4_MAIN_OFFBOARD",
]

PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION = 1, 2, 3, 4
PX4_SUB_RTL, PX4_SUB_LAND = 5, 6

# MAV_STANDARD_MODE values (common.xml).
_STD_NONE, _STD_HOLD, _STD_SAFE_RECOVERY, _STD_MISSION, _STD_LAND, _STD_TAKEOFF = 0, 1, 5, 6, 7, 8


@dataclass(frozen=True)
class ModeInfo:
    """One selectable mode as the ground station sees it.

    Attributes
    ----------
    name : str
        Display name (AVAILABLE_MODES.mode_name).
    main, sub : int
        PX4 main and sub mode.
    standard : int
        MAV_STANDARD_MODE, 0 if none.
    selectable : bool
        False for modes only the autopilot enters (reported with
        MAV_MODE_PROPERTY_NOT_USER_SELECTABLE).
    """

    name: str
    main: int
    sub: int
    standard: int
    selectable: bool = True

    @property
    def custom_mode(self) -> int:
        """The PX4-encoded HEARTBEAT.custom_mode."""
        return (self.main << 16) | (self.sub << 24)


#: Every mode in AVAILABLE_MODES order (index 1 is the first).
MODES: tuple[ModeInfo, ...] = (
    ModeInfo("Ready", PX4_MAIN_AUTO, PX4_SUB_READY, _STD_NONE, selectable=False),
    ModeInfo("Takeoff", PX4_MAIN_AUTO, PX4_SUB_TAKEOFF, _STD_TAKEOFF),
    ModeInfo("Hold", PX4_MAIN_AUTO, PX4_SUB_LOITER, _STD_HOLD),
    ModeInfo("Mission", PX4_MAIN_AUTO, PX4_SUB_MISSION, _STD_MISSION),
    ModeInfo("Return", PX4_MAIN_AUTO, PX4_SUB_RTL, _STD_SAFE_RECOVERY),
    ModeInfo("Land", PX4_MAIN_AUTO, PX4_SUB_LAND, _STD_LAND),
    ModeInfo("Offboard", PX4_MAIN_OFFBOARD, 0, _STD_NONE),
)

_BY_MODE = {
    Mode.DISARMED: MODES[0],
    Mode.IDLE: MODES[0],
    Mode.TAKEOFF: MODES[1],
    Mode.HOLD: MODES[2],
    Mode.MISSION: MODES[3],
    Mode.RETURN: MODES[4],
    Mode.LAND: MODES[5],
    Mode.OFFBOARD: MODES[6],
}

_BY_MAIN_SUB = {(m.main, m.sub): m for m in MODES}
_BY_STANDARD = {m.standard: m for m in MODES if m.standard}


def mode_info(mode: Mode) -> ModeInfo:
    """The wire description of a commander mode."""
    return _BY_MODE[mode]


def custom_mode_of(mode: Mode) -> int:
    """HEARTBEAT.custom_mode of a commander mode."""
    return _BY_MODE[mode].custom_mode


def mode_name(mode: Mode) -> str:
    """Display name of a commander mode."""
    return _BY_MODE[mode].name


def decode_custom_mode(main: float, sub: float = 0.0) -> ModeInfo | None:
    """The mode a request names, or None if it names no mode this vehicle has.

    Parameters
    ----------
    main : float
        PX4 main mode (MAV_CMD_DO_SET_MODE param2), or, if above 255, a whole PX4-encoded
        ``custom_mode`` (as QGroundControl sends it for modes learnt from AVAILABLE_MODES,
        and as ``mode <number>`` in MAVProxy does).
    sub : float
        PX4 sub mode (param3); ignored when ``main`` is a whole ``custom_mode``.
    """
    try:
        main_i, sub_i = int(main), int(sub)
    except (ValueError, OverflowError):
        return None
    if main_i != main or sub_i != sub or main_i < 0 or sub_i < 0:
        return None
    if main_i > 255:
        main_i, sub_i = (main_i >> 16) & 0xFF, (main_i >> 24) & 0xFF
    if main_i == PX4_MAIN_AUTO and sub_i == 0:
        sub_i = PX4_SUB_MISSION  # PX4: AUTO without a sub mode is the mission
    if main_i == PX4_MAIN_OFFBOARD:
        sub_i = 0
    return _BY_MAIN_SUB.get((main_i, sub_i))


def decode_standard_mode(standard: float) -> ModeInfo | None:
    """The mode of a MAV_STANDARD_MODE value, or None."""
    try:
        return _BY_STANDARD.get(int(standard)) if int(standard) == standard else None
    except (ValueError, OverflowError):
        return None
