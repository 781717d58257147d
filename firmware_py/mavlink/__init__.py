"""The autopilot's MAVLink 2 ground-station interface (QGroundControl, MAVSDK, MAVProxy).

:class:`GcsService` serves one autopilot over UDP links; the autopilot's main loop drives
it with ``service.poll(now_wall_s, frame)`` after every step. See docs/gcs.md for ports,
modes, mission items, parameters and signing.
"""

from .link import LinkConfig, UdpLink
from .mission_items import MAV_CMD_MMC_FIGURE8, MissionError, MissionItem, plan_mission
from .service import API_PORT, GCS_PORT, GcsService, default_links
from .signing import Signing, key_from_passphrase, load_key, save_key

#: Modules whose PARAMS the ground-station side adds to the autopilot's parameters.
PARAM_MODULES = ("firmware_py.battery",)

__all__ = [
    "API_PORT",
    "GCS_PORT",
    "GcsService",
    "LinkConfig",
    "MAV_CMD_MMC_FIGURE8",
    "MissionError",
    "MissionItem",
    "PARAM_MODULES",
    "Signing",
    "UdpLink",
    "default_links",
    "key_from_passphrase",
    "load_key",
    "plan_mission",
    "save_key",
]
