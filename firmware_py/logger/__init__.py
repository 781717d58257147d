"""The flight logger: ULog files of the autopilot's flights (PX4's logger).

The format and the topics are the vehicle/ground-station contract:
:mod:`firmware_py.interface.ulog` and :mod:`firmware_py.interface.ulog_topics`.
"""

from .service import FlightLogger

__all__ = ["FlightLogger"]
