"""Rotor and mass-servo models: first order with saturation and a rate (slew) limit.

Each actuator follows ``x' = clamp((u - x) / tau, -slew, slew)`` towards its command ``u``,
which is first clamped to the actuator's range. Over a physics step the command is held,
so the response has a closed form (a ramp at the slew rate, then an exponential tail
with continuous rate); :func:`first_order_response` evaluates it exactly at any time in
the step, which the integrator uses at its stages. An airframe without a slew limit
(``servo_slew_m_s`` = 0) gets :data:`NO_SLEW_M_S`: a plain first-order servo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from firmware_py.interface.airframe import Airframe
from firmware_py.interface.messages import ActuatorCommand
from .dynamics import SCALAR_OPS

__all__ = [
    "NO_SLEW_M_S", "ActuatorLimits", "CommandError", "StepConstants", "first_order_response", "limits_from_airframe",
    "sanitize_command", "stage_kinematics", "step_constants",
]


_INF = math.inf
#: The slew rate standing for "no slew limit" (an airframe's ``servo_slew_m_s`` = 0): finite, so
#: that the closed form stays finite arithmetic, and so large that no command reaches it.
NO_SLEW_M_S = 1e9


class CommandError(ValueError):
    """An actuator command is not a finite number (it is rejected, never applied)."""


@dataclass(frozen=True, slots=True)
class ActuatorLimits:
    """Ranges and dynamics of the four actuators."""

    rotor_min_rad_s: float
    rotor_max_rad_s: float
    rotor_tau_s: float
    travel_m: float
    servo_tau_s: float
    servo_slew_m_s: float


def limits_from_airframe(airframe: Airframe) -> ActuatorLimits:
    """The actuator limits an airframe declares."""
    return ActuatorLimits(
        rotor_min_rad_s=airframe.rotor_speed_min_rad_s,
        rotor_max_rad_s=airframe.rotor_speed_max_rad_s,
        rotor_tau_s=airframe.rotor_time_constant_s,
        travel_m=airframe.mass_travel_m,
        servo_tau_s=airframe.servo_time_constant_s,
        servo_slew_m_s=airframe.servo_slew_m_s if airframe.servo_slew_m_s > 0.0 else NO_SLEW_M_S,
    )


def sanitize_command(command: ActuatorCommand, limits: ActuatorLimits) -> tuple[float, float, float, float]:
    """Clamp a command to the actuator ranges: (omega1, omega2, chi, upsilon) set-points.

    Out-of-range values are clamped (the documented behaviour of a real ESC or servo);
    a disarmed command stops the rotors and holds the masses where commanded.

    Raises
    ------
    CommandError
        If any value is NaN or infinite; the caller keeps the previous command.
    """
    values = (*command.rotor_speed_rad_s, *command.mass_position_m)
    if len(values) != 4:
        raise CommandError(f"expected 2 rotor speeds and 2 mass positions, got {values!r}")
    om1, om2, chi, ups = values
    if not (type(om1) is float and type(om2) is float and type(chi) is float and type(ups) is float
            and -_INF < om1 < _INF and -_INF < om2 < _INF and -_INF < chi < _INF and -_INF < ups < _INF):
        # Not four finite Python floats (the common case, checked above without a loop).
        for value in values:
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise CommandError(f"actuator command must be finite numbers, got {values!r}")
        om1, om2, chi, ups = (float(v) for v in values)
    lo, hi, travel = limits.rotor_min_rad_s, limits.rotor_max_rad_s, limits.travel_m
    if command.armed:
        om1 = lo if om1 < lo else (hi if om1 > hi else om1)
        om2 = lo if om2 < lo else (hi if om2 > hi else om2)
    else:
        om1 = om2 = 0.0
    return (om1, om2, -travel if chi < -travel else (travel if chi > travel else chi),
            -travel if ups < -travel else (travel if ups > travel else ups))


def first_order_response(x0, u, tau, slew, t, ops=SCALAR_OPS):
    """Position, rate and acceleration at time ``t`` after starting at ``x0`` with command ``u``.

    Parameters
    ----------
    x0, u : float or array
        Initial value and (held) command.
    tau : float
        Time constant (s).
    slew : float
        Largest rate magnitude (a huge value for none).
    t : float
        Time since the start of the step (s), >= 0.
    ops : namespace
        :data:`sitl.dynamics.SCALAR_OPS` or ``ARRAY_OPS``.

    Returns
    -------
    tuple
        ``(x, x_dot, x_ddot)``.
    """
    err = u - x0
    mag = abs(err)
    sign = ops.where(err >= 0.0, 1.0, -1.0)
    knee = slew * tau  # below this error the linear law is inside the slew limit
    t_ramp = ops.relu(mag - knee) / slew  # time spent at the slew limit
    tail0 = ops.minimum(mag, knee)  # error at the start of the exponential tail
    ramping = t < t_ramp
    decay = ops.exp(-ops.relu(t - t_ramp) / tau)
    tail = tail0 * decay
    x = ops.where(ramping, x0 + sign * slew * t, u - sign * tail)
    rate = ops.where(ramping, sign * slew, sign * tail / tau)
    accel = ops.where(ramping, 0.0 * err, -sign * tail / (tau * tau))
    return x, rate, accel


class StepConstants(NamedTuple):
    """Actuator constants of one physics step of length ``h`` (the decays precomputed)."""

    servo_tau_s: float
    servo_slew_m_s: float
    servo_knee_m: float  # tau * slew: errors up to this follow the linear law
    rotor_tau_s: float
    servo_decay_mid: float  # exp(-h / 2 tau_servo)
    servo_decay_end: float  # exp(-h / tau_servo)
    rotor_decay_mid: float
    rotor_decay_end: float


def step_constants(limits: ActuatorLimits, dt_s: float) -> StepConstants:
    """The :class:`StepConstants` of a physics step of ``dt_s`` seconds."""
    ts, tr = limits.servo_tau_s, limits.rotor_tau_s
    return StepConstants(
        servo_tau_s=ts,
        servo_slew_m_s=limits.servo_slew_m_s,
        servo_knee_m=ts * limits.servo_slew_m_s,
        rotor_tau_s=tr,
        servo_decay_mid=math.exp(-0.5 * dt_s / ts),
        servo_decay_end=math.exp(-dt_s / ts),
        rotor_decay_mid=math.exp(-0.5 * dt_s / tr),
        rotor_decay_end=math.exp(-dt_s / tr),
    )


def stage_kinematics(sc: StepConstants, act: Sequence, cmd: Sequence, h, ops=SCALAR_OPS) -> tuple:
    """Driven coordinates at the start, middle and end of one physics step.

    Parameters
    ----------
    sc : StepConstants
        For this step length ``h``.
    act : sequence
        Actuator state at the start: ``(chi, ups, omega1, omega2)`` (m, m, rad/s, rad/s).
    cmd : sequence
        Held (sanitised) command ``(omega1, omega2, chi, ups)``.
    h : float
        Step (s).

    Returns
    -------
    tuple of three Kinematics
        Each ``(chi, chi', chi'', ups, ups', ups'', omega1, omega1', omega2, omega2')``.
    """
    chi0, ups0, om10, om20 = act
    om1c, om2c, chic, upsc = cmd
    # Rotors: no slew limit, so pure exponentials with precomputed decays.
    tr = sc.rotor_tau_s
    e1, e2 = om1c - om10, om2c - om20
    r1, r2 = e1 / tr, e2 / tr
    dm, de = sc.rotor_decay_mid, sc.rotor_decay_end
    rotors = ((om10, r1, om20, r2), (om1c - e1 * dm, r1 * dm, om2c - e2 * dm, r2 * dm),
              (om1c - e1 * de, r1 * de, om2c - e2 * de, r2 * de))
    ec, eu = chic - chi0, upsc - ups0
    knee = sc.servo_knee_m
    inside = (ec >= -knee) & (ec <= knee) & (eu >= -knee) & (eu <= knee)
    s = ops.cond(ops.all(inside), _servos_linear, _servos_slewing, (sc, chi0, ups0, chic, upsc, ec, eu, h, ops))
    return (*s[0:6], *rotors[0]), (*s[6:12], *rotors[1]), (*s[12:18], *rotors[2])


def _servos_linear(sc, chi0, ups0, chic, upsc, ec, eu, h, ops):
    """Both servos inside their slew limit: exponentials with precomputed decays (3 stages x 6)."""
    ts = sc.servo_tau_s
    vc, vu = ec / ts, eu / ts
    sm, se = sc.servo_decay_mid, sc.servo_decay_end
    return (chi0, vc, -vc / ts, ups0, vu, -vu / ts,
            chic - ec * sm, vc * sm, -vc * sm / ts, upsc - eu * sm, vu * sm, -vu * sm / ts,
            chic - ec * se, vc * se, -vc * se / ts, upsc - eu * se, vu * se, -vu * se / ts)


def _servos_slewing(sc, chi0, ups0, chic, upsc, ec, eu, h, ops):
    """A servo at its slew limit: the general closed form at each stage (3 stages x 6)."""
    out = ()
    for t in (0.0, 0.5 * h, h):
        out += first_order_response(chi0, chic, sc.servo_tau_s, sc.servo_slew_m_s, t, ops)
        out += first_order_response(ups0, upsc, sc.servo_tau_s, sc.servo_slew_m_s, t, ops)
    return out
