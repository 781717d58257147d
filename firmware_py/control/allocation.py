"""Control allocation: collective thrust and body torques -> (Omega1, Omega2, chi, upsilon).

* Rotors: ``T = b (O1^2 + O2^2)`` and ``tau_z = d (O2^2 - O1^2)`` (rotor 1 clockwise seen
  from above), so ``O1^2 = (T/b - tau_z/d) / 2``, ``O2^2 = (T/b + tau_z/d) / 2``. The thrust
  is clipped to the rotor range first; the yaw torque gets only the rotor-speed headroom
  the thrust leaves (thrust and tilt have priority over yaw).
* Moving masses: ``tau_x = 2 mu T upsilon``, ``tau_y = -2 mu T chi``, with ``T`` the thrust
  actually produced, estimated from the rotor-speed feedback (the same displacement gives
  less torque at low thrust); below ``thrust_floor`` the floor is used so that the mass
  command stays bounded. Each displacement is clipped to the travel.

Inputs are validated: any NaN or inf gives the safe output (masses centred, rotors at the
last valid collective speed) and the :data:`INVALID_INPUT` flag, never a NaN command.

The arithmetic is in pure functions (:func:`rotor_speeds`, :func:`allocate_wrench`) in the
subset :mod:`firmware_py.codegen` traces, so that the controller's compiled step runs the same
allocation; :class:`Allocator` calls them on plain floats.
"""

from __future__ import annotations

from typing import NamedTuple

from firmware_py.codegen import FLOAT_OPS

__all__ = [
    "AllocationConstants",
    "Allocator",
    "INVALID_INPUT",
    "LOW_THRUST",
    "NO_COLLECTIVE",
    "SAT_PITCH",
    "SAT_ROLL",
    "SAT_THRUST",
    "SAT_YAW",
    "allocate_wrench",
    "describe_flags",
    "rotor_speeds",
]

SAT_THRUST = 1  #: the collective thrust was clipped to the rotor range
SAT_YAW = 2  #: the yaw torque was reduced to fit the rotor-speed headroom
SAT_ROLL = 4  #: upsilon was clipped to the travel
SAT_PITCH = 8  #: chi was clipped to the travel
LOW_THRUST = 16  #: the thrust estimate was below the floor used for the mass conversion
INVALID_INPUT = 32  #: a non-finite input; the safe output was returned

NO_COLLECTIVE = -1.0
"""The ``last_sum_sq`` of an allocator that has not allocated yet (the safe output then uses hover speed)."""

_FLAG_NAMES = ((SAT_THRUST, "SAT_THRUST"), (SAT_YAW, "SAT_YAW"), (SAT_ROLL, "SAT_ROLL"),
               (SAT_PITCH, "SAT_PITCH"), (LOW_THRUST, "LOW_THRUST"), (INVALID_INPUT, "INVALID_INPUT"))


def describe_flags(flags: int) -> str:
    """Names of the set flags, ``"OK"`` for none."""
    names = [name for bit, name in _FLAG_NAMES if flags & bit]
    return "|".join(names) if names else "OK"


class AllocationConstants(NamedTuple):
    """The nominal constants of one allocation (see :class:`Allocator`)."""

    thrust_min_n: float  #: collective of both rotors at their lowest speed
    thrust_max_n: float  #: collective of both rotors at their highest speed
    thrust_coeff_n_s2: float  #: b (thrust coefficient times rotor efficiency)
    drag_coeff_n_m_s2: float  #: d (drag-torque coefficient times rotor efficiency)
    rotor_speed_min_rad_s: float
    rotor_speed_max_rad_s: float
    mass_ratio: float  #: mu = m / M
    thrust_floor_n: float  #: smallest thrust used to convert torque into mass displacement
    travel_m: float  #: mass travel each side of the centre
    hover_speed_rad_s: float  #: safe-output speed before any valid collective


def rotor_speeds(thrust_n, tau_z_n_m, c: AllocationConstants, ops=FLOAT_OPS) -> tuple:
    """Rotor speeds for a collective thrust and a yaw torque, thrust first.

    Parameters
    ----------
    thrust_n, tau_z_n_m : float
        Collective thrust and yaw torque commands.
    c : AllocationConstants
    ops : namespace, optional
        :data:`firmware_py.codegen.FLOAT_OPS` or :data:`firmware_py.codegen.TRACE_OPS`.

    Returns
    -------
    tuple
        ``(omega1, omega2, sum_sq, thrust_clipped, yaw_clipped)``: speeds (rad/s), the
        collective ``O1^2 + O2^2`` after the thrust clip (rad^2/s^2) and two booleans.
    """
    thrust_max, thrust_min = c.thrust_max_n, c.thrust_min_n
    lo, hi = c.rotor_speed_min_rad_s, c.rotor_speed_max_rad_s
    d = c.drag_coeff_n_m_s2
    over, under = thrust_n > thrust_max, thrust_n < thrust_min
    thrust_n = ops.where(over, thrust_max, ops.where(under, thrust_min, thrust_n))
    s = thrust_n / c.thrust_coeff_n_s2
    diff, = ops.cond(d > 0.0, _yaw_difference, _no_yaw_difference, (tau_z_n_m, d))
    head = s - 2.0 * (lo * lo)
    up = 2.0 * (hi * hi) - s
    head = ops.where(up < head, up, head)
    head = ops.where(head < 0.0, 0.0, head)
    yaw_hi, yaw_lo = diff > head, diff < -head
    diff = ops.where(yaw_hi, head, ops.where(yaw_lo, -head, diff))
    o1 = 0.5 * (s - diff)
    o2 = 0.5 * (s + diff)
    om1 = ops.sqrt(ops.where(o1 > 0.0, o1, 0.0))
    om2 = ops.sqrt(ops.where(o2 > 0.0, o2, 0.0))
    om1 = ops.where(om1 < lo, lo, ops.where(om1 > hi, hi, om1))
    om2 = ops.where(om2 < lo, lo, ops.where(om2 > hi, hi, om2))
    return om1, om2, s, over | under, yaw_hi | yaw_lo


def _yaw_difference(tau_z_n_m, d):
    return tau_z_n_m / d,


def _no_yaw_difference(tau_z_n_m, d):
    return 0.0,


def safe_speed(c: AllocationConstants, last_sum_sq, ops=FLOAT_OPS):
    """Rotor speed of the safe output: the last valid collective, or hover speed before any."""
    speed, = ops.cond(last_sum_sq < 0.0, _hover_speed, _collective_speed, (c, last_sum_sq, ops))
    return speed


def _hover_speed(c, last_sum_sq, ops):
    return c.hover_speed_rad_s,


def _collective_speed(c, last_sum_sq, ops):
    return ops.sqrt(0.5 * last_sum_sq),


def allocate_wrench(thrust_n, tau_x_n_m, tau_y_n_m, tau_z_n_m, thrust_est_n, c: AllocationConstants, last_sum_sq,
                    ops=FLOAT_OPS, thrust_clipped=False) -> tuple:
    """Actuator set-points for a wrench (see the module's description).

    Parameters
    ----------
    thrust_n : float
        Collective thrust command (N).
    tau_x_n_m, tau_y_n_m, tau_z_n_m : float
        Body torques (FRD, N m).
    thrust_est_n : float
        Thrust being produced now (from rotor-speed feedback, N); it sets the torque per
        metre of mass displacement.
    c : AllocationConstants
    last_sum_sq : float
        ``O1^2 + O2^2`` of the last valid allocation, :data:`NO_COLLECTIVE` if none.
    ops : namespace, optional
        :data:`firmware_py.codegen.FLOAT_OPS` or :data:`firmware_py.codegen.TRACE_OPS`.
    thrust_clipped : bool, optional
        The caller already clipped the thrust (reported as :data:`SAT_THRUST`).

    Returns
    -------
    tuple
        ``(omega1, omega2, chi, upsilon, last_sum_sq, thrust_clip, yaw_clip, roll_clip,
        pitch_clip, flags)``: set-points, the new ``last_sum_sq``, 1.0/0.0 for the
        saturations the caller's anti-windup needs, and the flag word as a float (an exact
        integer; the module's constants).
    """
    check = thrust_n + tau_x_n_m + tau_y_n_m + tau_z_n_m + thrust_est_n
    diff = check - check  # 0 unless NaN or inf somewhere
    return ops.cond((diff >= 0.0) & (diff <= 0.0), _valid_allocation, _safe_allocation,
                    (thrust_n, tau_x_n_m, tau_y_n_m, tau_z_n_m, thrust_est_n, c, last_sum_sq, ops, thrust_clipped))


def _valid_allocation(thrust_n, tau_x_n_m, tau_y_n_m, tau_z_n_m, thrust_est_n, c, last_sum_sq, ops, thrust_clipped):
    om1, om2, s, thr_clip, yaw_clip = rotor_speeds(thrust_n, tau_z_n_m, c, ops)
    travel = c.travel_m
    low = thrust_est_n < c.thrust_floor_n
    t_alloc = ops.where(low, c.thrust_floor_n, thrust_est_n)
    k = 1.0 / (2.0 * c.mass_ratio * t_alloc)
    ups = tau_x_n_m * k
    chi = -tau_y_n_m * k
    roll_hi, roll_lo, pitch_hi, pitch_lo = ups > travel, ups < -travel, chi > travel, chi < -travel
    ups = ops.where(roll_hi, travel, ops.where(roll_lo, -travel, ups))
    chi = ops.where(pitch_hi, travel, ops.where(pitch_lo, -travel, chi))
    f_thr, f_yaw = ops.where(thr_clip | thrust_clipped, 1.0, 0.0), ops.where(yaw_clip, 1.0, 0.0)
    f_roll, f_pitch = ops.where(roll_hi | roll_lo, 1.0, 0.0), ops.where(pitch_hi | pitch_lo, 1.0, 0.0)
    f_low = ops.where(low, 1.0, 0.0)
    flags = SAT_THRUST * f_thr + SAT_YAW * f_yaw + SAT_ROLL * f_roll + SAT_PITCH * f_pitch + LOW_THRUST * f_low
    return om1, om2, chi, ups, s, f_thr, f_yaw, f_roll, f_pitch, flags


def _safe_allocation(thrust_n, tau_x_n_m, tau_y_n_m, tau_z_n_m, thrust_est_n, c, last_sum_sq, ops, thrust_clipped):
    speed = safe_speed(c, last_sum_sq, ops)
    f_thr = ops.where(thrust_clipped, 1.0, 0.0)
    return speed, speed, 0.0, 0.0, last_sum_sq, f_thr, 0.0, 0.0, 0.0, SAT_THRUST * f_thr + INVALID_INPUT


class Allocator:
    """Allocation for one airframe (nominal constants the autopilot knows).

    Parameters
    ----------
    airframe : firmware_py.interface.airframe.Airframe
    thrust_floor_frac : float
        Smallest thrust, as a fraction of the weight, used to convert torque into mass
        displacement.
    """

    def __init__(self, airframe, thrust_floor_frac: float = 0.2) -> None:
        self.b = airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency
        self.d = airframe.drag_torque_coeff_n_m_s2 * airframe.rotor_efficiency
        self.mu = airframe.mass_ratio
        self.om_min = airframe.rotor_speed_min_rad_s
        self.om_max = airframe.rotor_speed_max_rad_s
        self.travel = airframe.mass_travel_m
        self.thrust_min = 2.0 * self.b * self.om_min ** 2
        self.thrust_max = 2.0 * self.b * self.om_max ** 2
        self.thrust_floor = max(float(thrust_floor_frac) * airframe.total_mass_kg * airframe.gravity_m_s2, 1e-6)
        self.hover_speed = min(max(airframe.hover_rotor_speed_rad_s, self.om_min), self.om_max)
        self.constants = AllocationConstants(self.thrust_min, self.thrust_max, self.b, self.d, self.om_min,
                                             self.om_max, self.mu, self.thrust_floor, self.travel, self.hover_speed)
        self.reset()

    def reset(self) -> None:
        """Forget the last valid collective (the safe output then uses hover speed)."""
        self.last_sum_sq = NO_COLLECTIVE

    def safe_output(self) -> tuple[float, float, float, float, int]:
        """Masses centred, both rotors at the last valid collective speed."""
        s = safe_speed(self.constants, self.last_sum_sq)
        return s, s, 0.0, 0.0, INVALID_INPUT

    def thrust_from_speeds(self, om1: float, om2: float) -> float:
        """Thrust the nominal model gives for two rotor speeds."""
        return self.b * (om1 * om1 + om2 * om2)

    def rotors(self, thrust: float, tau_z: float) -> tuple[float, float, int]:
        """Rotor speeds for a collective thrust and a yaw torque, thrust first.

        Returns
        -------
        tuple
            ``(omega1, omega2, flags)``.
        """
        om1, om2, self.last_sum_sq, thr_clip, yaw_clip = rotor_speeds(thrust, tau_z, self.constants)
        return om1, om2, (SAT_THRUST if thr_clip else 0) | (SAT_YAW if yaw_clip else 0)

    def allocate(self, thrust: float, tau_x: float, tau_y: float, tau_z: float,
                 thrust_est: float) -> tuple[float, float, float, float, int]:
        """Actuator set-points for a wrench (:func:`allocate_wrench`).

        Parameters
        ----------
        thrust : float
            Collective thrust command (N).
        tau_x, tau_y, tau_z : float
            Body torques (FRD, N m).
        thrust_est : float
            Thrust being produced now (from rotor-speed feedback, N).

        Returns
        -------
        tuple
            ``(omega1, omega2, chi, upsilon, flags)``; see the module's flag constants.
        """
        om1, om2, chi, ups, self.last_sum_sq, *_, flags = allocate_wrench(thrust, tau_x, tau_y, tau_z, thrust_est,
                                                                         self.constants, self.last_sum_sq)
        return om1, om2, chi, ups, int(flags)
