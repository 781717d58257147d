"""The autopilot's MAVLink 2 ground-station interface (QGroundControl, MAVSDK, MAVProxy).

:class:`GcsService` serves one autopilot over UDP links; the autopilot's main loop drives
it with ``service.poll(now_wall_s, frame)`` after every step. See docs/gcs.md for ports,
modes, mission items, parameters and signing.

The exports are imported on demand: a ground station that needs only :mod:`.dialect` or
:mod:`.mission_items` (the encoding both sides share) does not load the services.
"""

_EXPORTS = {
    "LinkConfig": ".link",
    "UdpLink": ".link",
    "MAV_CMD_MMC_FIGURE8": ".mission_items",
    "MissionError": ".mission_items",
    "MissionItem": ".mission_items",
    "GcsService": ".service",
    "default_links": ".service",
    "Signing": ".signing",
    "key_from_passphrase": ".signing",
    "load_key": ".signing",
    "save_key": ".signing",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
