"""Mission files: QGroundControl's ``.plan`` and this project's waypoint file, as mission items.

* A QGroundControl plan (JSON, ``"fileType": "Plan"``): its ``mission.items`` of type
  ``SimpleItem`` (``command``, ``frame``, ``params`` p1..p7 with null for NaN,
  ``autoContinue``) become MISSION_ITEM_INT items as QGroundControl uploads them (x, y in
  1e-7 deg for global frames, 1e-4 m for the local one). Complex items (surveys, corridor
  scans) are refused: QGroundControl expands them only when it uploads. The plan's
  ``plannedHomePosition`` is not used: the SITL's home is the origin, so global positions
  must lie near it (the geofence refuses the rest).
* A waypoint file (TOML, any other extension): ``waypoints = [[north_m, east_m, altitude_m],
  ...]`` about the origin, optional ``speed_m_s``, ``hold_s`` and ``end`` (``land``, ``rtl``,
  ``hold``), built with :func:`gcs.missions.waypoint_items`.

Errors name the file, the item and the field (:class:`gcs.missions.MissionOptionError`).
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any, Mapping

from firmware_py.mavlink.mission_items import (
    GLOBAL_AMSL_FRAMES, GLOBAL_RELATIVE_FRAMES, INT32_MAX, LOCAL_FRAMES, MissionItem,
)

from .missions import MissionOptionError, waypoint_items

__all__ = ["WAYPOINT_KEYS", "load_mission_file", "plan_items", "waypoint_file_items"]

#: Keys of a waypoint file (and of a campaign spec's ``kind = "waypoints"`` mission).
WAYPOINT_KEYS = ("waypoints", "speed_m_s", "hold_s", "end")


def load_mission_file(path: str | Path) -> list[MissionItem]:
    """The items of a mission file: QGroundControl ``.plan``, else a TOML waypoint file.

    Raises
    ------
    MissionOptionError
        If the file cannot be read or holds a bad mission (the message names the file).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionOptionError(f"cannot read mission file {path}: {exc}") from None
    try:
        if path.suffix.lower() == ".plan":
            try:
                document = json.loads(text)
            except json.JSONDecodeError as exc:
                raise MissionOptionError(f"not valid JSON: {exc}") from None
            return plan_items(document)
        try:
            document = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise MissionOptionError(f"not valid TOML: {exc}") from None
        return waypoint_file_items(document)
    except MissionOptionError as exc:
        raise MissionOptionError(f"{path}: {exc}") from None


def waypoint_file_items(document: Mapping[str, Any]) -> list[MissionItem]:
    """The items of a waypoint file's (or a spec's) ``waypoints``, ``speed_m_s``, ``hold_s``, ``end``."""
    unknown = sorted(set(document) - set(WAYPOINT_KEYS))
    if unknown:
        raise MissionOptionError(f"unknown key(s) {', '.join(unknown)}; known: {', '.join(WAYPOINT_KEYS)}")
    if "waypoints" not in document:
        raise MissionOptionError("waypoints is missing: [[north_m, east_m, altitude_m], ...]")
    return waypoint_items(document["waypoints"], document.get("speed_m_s"), document.get("hold_s", 0.0),
                          document.get("end", "land"))


def _param(where: str, value: Any) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isinf(value):
        raise MissionOptionError(f"{where}: expected a number or null, got {value!r}")
    return float(value)


def plan_items(document: Mapping[str, Any]) -> list[MissionItem]:
    """The mission items of a QGroundControl plan document (see the module docstring)."""
    if not isinstance(document, Mapping) or document.get("fileType") != "Plan":
        raise MissionOptionError('not a QGroundControl plan (no "fileType": "Plan")')
    mission = document.get("mission")
    items = mission.get("items") if isinstance(mission, Mapping) else None
    if not isinstance(items, list) or not items:
        raise MissionOptionError("the plan has no mission items")
    out = []
    for k, entry in enumerate(items):
        where = f"mission item {k + 1}"
        if not isinstance(entry, Mapping):
            raise MissionOptionError(f"{where}: expected an object, got {entry!r}")
        if entry.get("type") != "SimpleItem":
            raise MissionOptionError(f"{where}: {entry.get('type', 'untyped')!r} items are not supported (only "
                                     "SimpleItem: QGroundControl expands surveys and scans when it uploads)")
        params = entry.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionOptionError(f"{where}: params must be a list of 7 values")
        command, frame = entry.get("command"), entry.get("frame")
        if not isinstance(command, int) or not isinstance(frame, int):
            raise MissionOptionError(f"{where}: command and frame must be whole numbers")
        p = [_param(f"{where} params[{i}]", v) for i, v in enumerate(params)]
        scale = 1e7 if frame in GLOBAL_AMSL_FRAMES + GLOBAL_RELATIVE_FRAMES else (1e4 if frame in LOCAL_FRAMES else 1.0)
        x, y = (_coordinate(v * scale) for v in (p[4], p[5]))
        out.append(MissionItem(k, frame, command, 1 if k == 0 else 0, 1 if entry.get("autoContinue", True) else 0,
                               p[0], p[1], p[2], p[3], x, y, p[6]))
    return out


def _coordinate(value: float) -> int:
    if not math.isfinite(value):
        return 0
    return max(min(int(round(value)), INT32_MAX), -INT32_MAX - 1)
