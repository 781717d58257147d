"""What the last control step did, for logs and the commander."""

from __future__ import annotations

__all__ = ["ControllerStatus"]


class ControllerStatus:
    """What the last :meth:`Controller.update` did (for logs and the commander).

    Attributes
    ----------
    flags : int
        Allocation flags (:mod:`firmware_py.control.allocation`).
    thrust_cmd_n : float
    torque_cmd_n_m : tuple of float
    position_error_m : tuple of float
        (forward, right, down) error, actual - reference, before clipping.
    invalid_inputs : int
        Count of updates refused for a non-finite estimate, reference or step.
    """

    __slots__ = ("flags", "thrust_cmd_n", "torque_cmd_n_m", "position_error_m", "invalid_inputs")

    def __init__(self) -> None:
        self.flags = 0
        self.thrust_cmd_n = 0.0
        self.torque_cmd_n_m = (0.0, 0.0, 0.0)
        self.position_error_m = (0.0, 0.0, 0.0)
        self.invalid_inputs = 0
