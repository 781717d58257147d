"""The tracking controller: LQR on the error to a flat reference, plus flatness feed-forward.

Per step (:meth:`Controller.update`):

1. Feed-forward from the reference's derivatives by differential flatness
   (:func:`firmware_py.navigation.flatness.flat_state`): acceleration -> thrust vector ->
   attitude; jerk -> body rates; snap -> angular acceleration -> torque
   ``tau = J w' + w x J w``. The servo and rotor lags are compensated by commanding
   ``x + tau_lag x'`` (``x'`` analytic for the thrust, a finite difference for the torques).
2. Errors (actual - reference): position and velocity in the heading frame (forward,
   right, down), clipped; attitude ``e_R = vee(R_d^T R - R^T R_d) / 2`` and rate
   ``e_w = w - R^T R_d w_d`` in the body frame; actuator states: torque ``2 mu T upsilon``,
   ``-2 mu T chi`` and ``d (O2^2 - O1^2)`` and thrust ``b (O1^2 + O2^2)`` from the feedback,
   minus their feed-forward values.
3. ``u = u_ff - K [e, integral]`` per channel (gains of :mod:`firmware_py.control.design`).
4. Allocation (:func:`firmware_py.control.allocation.allocate_wrench`).
5. Integrals of the position and yaw errors, clamped, frozen while their channel saturates
   (the actuator, or one of the nested saturations of the roll/pitch channels: anti-windup).
   The vertical integral acts as a thrust-scale correction: its term is multiplied by
   ``n / g`` (1 at hover), since the errors it cancels (mass, propeller efficiency, thrust
   tilt) scale with the thrust.

The arithmetic of a step is :func:`firmware_py.control.law.control_step`, compiled into
``firmware_py.control._native`` where the build had a C compiler (bit-identical to the
interpreted function); this class designs the gains, packs the constants, the estimate and
the reference into its flat buffers, and keeps the status.
"""

from __future__ import annotations

import logging
import math
from typing import Mapping

from firmware_py.interface.messages import ActuatorCommand

from . import law
from .allocation import NO_COLLECTIVE, Allocator
from .baseline import PaperBaselineController
from .design import DesignError, DesignReport, design
from .params import PARAMS, defaults
from .status import ControllerStatus

__all__ = ["Controller", "ControllerStatus", "PaperBaselineController"]

log = logging.getLogger(__name__)

_DESIGN_PARAMS = frozenset(p.name for p in PARAMS if p.name.startswith("LQR_")) | {"CTL_INT_EN"}
_OWN_PARAMS = frozenset(p.name for p in PARAMS)
_I_FWD, _I_RIGHT, _I_DOWN, _I_YAW, _LAST_SUM_SQ = (
    law.LawState._fields.index(f) for f in ("i_fwd_m_s", "i_right_m_s", "i_down_m_s", "i_yaw_rad_s", "last_sum_sq"))


class Controller:
    """Full-state LQR tracking controller with flatness feed-forward.

    Parameters
    ----------
    airframe : firmware_py.interface.airframe.Airframe
        The nominal airframe (the autopilot does not know the plant's perturbations).
    params : ParamStore or mapping, optional
        Values of the parameters of :mod:`firmware_py.control.params` (defaults if
        omitted). A ParamStore is observed: changing an ``LQR_*`` weight or ``CTL_INT_EN``
        re-runs the design, and a refused design rolls the change back.

    Raises
    ------
    DesignError
        If the initial design is refused.
    """

    def __init__(self, airframe, params: Mapping | None = None) -> None:
        values = defaults()
        if params is not None:
            for name in _OWN_PARAMS:
                if name in params:
                    values[name] = params[name]
        self._params = values
        if params is not None and hasattr(params, "subscribe"):
            params.subscribe(self._on_param)
        self.status = ControllerStatus()
        self._airframe = airframe
        self._report: DesignReport | None = None
        self._state = law.initial_state()
        self._configure(airframe, values)
        self.reset()

    # -- configuration ------------------------------------------------------------------

    @property
    def airframe(self):
        """The nominal airframe the gains were designed for."""
        return self._airframe

    def set_airframe(self, airframe) -> None:
        """Re-design for another nominal airframe (raises DesignError and keeps the old one if refused)."""
        self._configure(airframe, self._params)
        self._airframe = airframe

    def set_param(self, name: str, value: float) -> None:
        """Change one parameter of this controller (re-designs if it is a weight)."""
        if name not in _OWN_PARAMS:
            raise KeyError(f"{name} is not a control parameter")
        new = dict(self._params)
        new[name] = value
        self._configure(self._airframe, new)
        self._params = new

    def _on_param(self, name: str, value: float) -> None:
        if name in _OWN_PARAMS:
            self.set_param(name, value)

    def design_report(self) -> DesignReport:
        """The current LQR design: gains, closed-loop poles, ranks."""
        return self._report

    def _configure(self, airframe, p: Mapping) -> None:
        report = design(airframe, p) if (self._report is None or airframe is not self._airframe
                                        or any(p[n] != self._params[n] for n in _DESIGN_PARAMS)) else self._report
        gains = report.gains
        integral = report.integral
        k_roll, k_pitch, k_thr, k_yaw = gains["roll"], gains["pitch"], gains["thrust"], gains["yaw"]
        if not integral:
            k_roll, k_pitch, k_thr, k_yaw = k_roll + (0.0,), k_pitch + (0.0,), k_thr + (0.0,), k_yaw + (0.0,)
        k_roll, k_pitch = tuple(float(k) for k in k_roll), tuple(float(k) for k in k_pitch)
        nest_roll, nest_pitch = self._nested(k_roll, "roll"), self._nested(k_pitch, "pitch")  # may refuse
        vel_lim, tilt_lim, rate_lim = float(p["CTL_VEL_MAX"]), float(p["CTL_TILT_MAX"]), float(p["CTL_RATE_MAX"])
        trq_lim = float(p["CTL_TRQ_FB_MAX"]) * 2.0 * airframe.mass_ratio * airframe.total_mass_kg \
            * airframe.gravity_m_s2 * airframe.mass_travel_m
        alloc = Allocator(airframe, float(p["CTL_THR_FLOOR"]))
        m = airframe.total_mass_kg
        jxx, jyy, jzz = airframe.hover_inertia_kg_m2()
        hz = float(p["CTL_TRQ_LPF_HZ"])
        ff = bool(int(p["CTL_FF_EN"]))
        constants = law.LawConstants(
            mass_kg=m, gravity_m_s2=airframe.gravity_m_s2, mass_ratio=airframe.mass_ratio,
            jxx_kg_m2=jxx, jyy_kg_m2=jyy, jzz_kg_m2=jzz,
            thrust_coeff_n_s2=airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency,
            drag_coeff_n_m_s2=airframe.drag_torque_coeff_n_m_s2 * airframe.rotor_efficiency,
            servo_tau_s=airframe.servo_time_constant_s, rotor_tau_s=airframe.rotor_time_constant_s,
            drag_fwd_per_m=airframe.drag_x_n_s2_m2 / m, drag_right_per_m=airframe.drag_y_n_s2_m2 / m,
            drag_down_per_m=airframe.drag_z_n_s2_m2 / m,
            **dict(zip(("roll_c01", "roll_c1", "roll_c5", "roll_c23", "roll_k3", "roll_k4"), nest_roll)),
            **dict(zip(("pitch_c01", "pitch_c1", "pitch_c5", "pitch_c23", "pitch_k3", "pitch_k4"), nest_pitch)),
            vel_max_m_s=vel_lim, tilt_max_rad=tilt_lim, rate_max_rad_s=rate_lim, torque_fb_max_n_m=trq_lim,
            **dict(zip(("thr_k_pos", "thr_k_vel", "thr_k_thrust", "thr_k_int"), (float(k) for k in k_thr))),
            **dict(zip(("yaw_k_att", "yaw_k_rate", "yaw_k_torque", "yaw_k_int"), (float(k) for k in k_yaw))),
            thrust_cmd_min_n=float(p["CTL_THR_MIN"]) * m * airframe.gravity_m_s2,
            thrust_cmd_max_n=float(p["CTL_THR_MAX"]) * alloc.thrust_max,
            err_xy_max_m=float(p["CTL_ERR_XY_MAX"]), err_z_max_m=float(p["CTL_ERR_Z_MAX"]),
            err_v_max_m_s=float(p["CTL_ERR_V_MAX"]),
            lpf_tau_s=1.0 / (2.0 * math.pi * hz) if hz > 0.0 else 0.0,
            int_lim_xy_m_s=float(p["CTL_INT_LIM_XY"]), int_lim_z_m_s=float(p["CTL_INT_LIM_Z"]),
            int_lim_yaw_rad_s=float(p["CTL_INT_LIM_YAW"]),
            ff_on=float(ff), drag_ff_on=float(ff and bool(int(p["CTL_DRAG_FF"]))),
            lag_on=float(bool(int(p["CTL_LAG_COMP"]))), int_on=float(integral),
        )
        self._report = report
        self._consts = law.pack_consts(alloc.constants, constants)
        self._state[_LAST_SUM_SQ] = NO_COLLECTIVE  # a new allocation: the safe output starts from hover again

    @staticmethod
    def _nested(k: tuple, name: str) -> tuple:
        """Coefficients of the nested form of an attitude-channel gain row (see update)."""
        k0, k1, k2, k3, k4, k5 = k
        if k2 <= 0.0 or k3 <= 0.0:
            raise DesignError(f"LQR channel {name!r}: attitude and rate gains must be positive for the nested "
                              f"saturations (got {k2:.4g}, {k3:.4g})")
        if k0 * k1 <= 0.0:
            raise DesignError(f"LQR channel {name!r}: position and velocity gains must have the same sign for the "
                              f"nested saturations (got {k0:.4g}, {k1:.4g})")
        return k0 / k1, k1 / k2, k5 / k2, k2 / k3, k3, k4

    def reset(self) -> None:
        """Zero the integrals and the feed-forward history (e.g. on arming or a mode switch)."""
        self._state[:] = law.INITIAL_STATE  # in place: called every step while the rotors are off
        self.status.flags = 0

    # -- the control step ---------------------------------------------------------------

    def update(self, est, ref, dt_s: float) -> ActuatorCommand:
        """One control step.

        Parameters
        ----------
        est : EstimatorState
        ref : TrajectoryPoint
        dt_s : float
            Time since the previous update (s); used for the integrals and the lag
            compensation (0 or invalid: neither advances).

        Returns
        -------
        ActuatorCommand
            Always finite; a non-finite estimate or reference gives the safe output (masses
            centred, rotors at the last collective) and the ``INVALID_INPUT`` status flag.
        """
        (o1, o2, chi, ups, flags, thr_cmd, tx_cmd, ty_cmd, tz_cmd, e_fwd, e_right, e_down,
         rejected) = law.step(self._consts, self._state, dt_s, est.position_ned_m, est.velocity_ned_m_s,
                              est.quaternion_wxyz, est.angular_velocity_frd_rad_s, est.mass_position_m,
                              est.rotor_speed_rad_s, *ref)
        st = self.status
        st.flags = int(flags)
        if rejected:
            self._count_invalid()
        else:
            st.position_error_m = (e_fwd, e_right, e_down)
            st.thrust_cmd_n = thr_cmd
            st.torque_cmd_n_m = (tx_cmd, ty_cmd, tz_cmd)
        return ActuatorCommand((o1, o2), (chi, ups))

    def _count_invalid(self) -> None:
        self.status.invalid_inputs += 1
        if self.status.invalid_inputs == 1 or self.status.invalid_inputs % 1000 == 0:
            log.warning("controller: non-finite estimate or reference (%d so far); safe output",
                        self.status.invalid_inputs)

    @property
    def integrals(self) -> tuple[float, float, float, float]:
        """(forward, right, down, yaw) error integrals."""
        s = self._state
        return s[_I_FWD], s[_I_RIGHT], s[_I_DOWN], s[_I_YAW]

