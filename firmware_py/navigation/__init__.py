"""Navigation: reference trajectories, their flatness map and the pre-flight feasibility check."""

from .feasibility import (
    FeasibilityLimits,
    FeasibilityReport,
    InfeasibleTrajectoryError,
    Violation,
    check_feasibility,
)
from .flatness import FLAT_FIELDS, flat_state
from .trajectory import (
    Figure8,
    Hover,
    Land,
    Reference,
    TakeOff,
    TrajectoryError,
    TrajectoryPoint,
    WaypointPath,
    paper_figure8,
    smoothstep9,
)

__all__ = [
    "FLAT_FIELDS",
    "FeasibilityLimits",
    "FeasibilityReport",
    "Figure8",
    "Hover",
    "InfeasibleTrajectoryError",
    "Land",
    "Reference",
    "TakeOff",
    "TrajectoryError",
    "TrajectoryPoint",
    "Violation",
    "WaypointPath",
    "check_feasibility",
    "flat_state",
    "paper_figure8",
    "smoothstep9",
]
