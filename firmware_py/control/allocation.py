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
"""

from __future__ import annotations

import math

__all__ = [
    "Allocator",
    "INVALID_INPUT",
    "LOW_THRUST",
    "SAT_PITCH",
    "SAT_ROLL",
    "SAT_THRUST",
    "SAT_YAW",
    "describe_flags",
]

SAT_THRUST = 1  #: the collective thrust was clipped to the rotor range
SAT_YAW = 2  #: the yaw torque was reduced to fit the rotor-speed headroom
SAT_ROLL = 4  #: upsilon was clipped to the travel
SAT_PITCH = 8  #: chi was clipped to the travel
LOW_THRUST = 16  #: the thrust estimate was below the floor used for the mass conversion
INVALID_INPUT = 32  #: a non-finite input; the safe output was returned

_sqrt = math.sqrt

_FLAG_NAMES = ((SAT_THRUST, "SAT_THRUST"), (SAT_YAW, "SAT_YAW"), (SAT_ROLL, "SAT_ROLL"),
               (SAT_PITCH, "SAT_PITCH"), (LOW_THRUST, "LOW_THRUST"), (INVALID_INPUT, "INVALID_INPUT"))


def describe_flags(flags: int) -> str:
    """Names of the set flags, ``"OK"`` for none."""
    names = [name for bit, name in _FLAG_NAMES if flags & bit]
    return "|".join(names) if names else "OK"


class Allocator:
    """Allocation for one airframe (nominal constants the autopilot knows).

    Parameters
    ----------
    airframe : sitl.airframe.Airframe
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
        # The constants of one allocation, unpacked once per call.
        self._rotor_consts = (self.thrust_min, self.thrust_max, self.b, self.d, self.om_min, self.om_max,
                              self.om_min * self.om_min, self.om_max * self.om_max)
        self._mass_consts = (self.thrust_floor, 2.0 * self.mu, self.travel)
        self.reset()

    def reset(self) -> None:
        """Forget the last valid collective (the safe output then uses hover speed)."""
        self._safe_sum_sq: float | None = None

    def safe_output(self) -> tuple[float, float, float, float, int]:
        """Masses centred, both rotors at the last valid collective speed."""
        s = self.hover_speed if self._safe_sum_sq is None else math.sqrt(0.5 * self._safe_sum_sq)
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
        thrust_min, thrust_max, b, d, lo, hi, lo2, hi2 = self._rotor_consts
        flags = 0
        if thrust > thrust_max:
            thrust, flags = thrust_max, SAT_THRUST
        elif thrust < thrust_min:
            thrust, flags = thrust_min, SAT_THRUST
        s = thrust / b
        diff = tau_z / d if d > 0.0 else 0.0
        head = s - 2.0 * lo2
        up = 2.0 * hi2 - s
        if up < head:
            head = up
        if head < 0.0:
            head = 0.0
        if diff > head:
            diff, flags = head, flags | SAT_YAW
        elif diff < -head:
            diff, flags = -head, flags | SAT_YAW
        o1 = 0.5 * (s - diff)
        o2 = 0.5 * (s + diff)
        om1 = _sqrt(o1) if o1 > 0.0 else 0.0
        om2 = _sqrt(o2) if o2 > 0.0 else 0.0
        om1 = lo if om1 < lo else (hi if om1 > hi else om1)
        om2 = lo if om2 < lo else (hi if om2 > hi else om2)
        self._safe_sum_sq = s
        return om1, om2, flags

    def allocate(self, thrust: float, tau_x: float, tau_y: float, tau_z: float,
                 thrust_est: float) -> tuple[float, float, float, float, int]:
        """Actuator set-points for a wrench.

        Parameters
        ----------
        thrust : float
            Collective thrust command (N).
        tau_x, tau_y, tau_z : float
            Body torques (FRD, N m).
        thrust_est : float
            Thrust being produced now (from rotor-speed feedback, N); it sets the torque
            per metre of mass displacement.

        Returns
        -------
        tuple
            ``(omega1, omega2, chi, upsilon, flags)``; see the module's flag constants.
        """
        check = thrust + tau_x + tau_y + tau_z + thrust_est
        if check - check != 0.0:  # NaN or inf somewhere
            return self.safe_output()
        om1, om2, flags = self.rotors(thrust, tau_z)
        floor, two_mu, travel = self._mass_consts
        t_alloc = thrust_est
        if t_alloc < floor:
            t_alloc, flags = floor, flags | LOW_THRUST
        k = 1.0 / (two_mu * t_alloc)
        ups = tau_x * k
        chi = -tau_y * k
        if ups > travel:
            ups, flags = travel, flags | SAT_ROLL
        elif ups < -travel:
            ups, flags = -travel, flags | SAT_ROLL
        if chi > travel:
            chi, flags = travel, flags | SAT_PITCH
        elif chi < -travel:
            chi, flags = -travel, flags | SAT_PITCH
        return om1, om2, chi, ups, flags
