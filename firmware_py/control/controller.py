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
4. Allocation (:class:`firmware_py.control.allocation.Allocator`).
5. Integrals of the position and yaw errors, clamped, frozen while their channel saturates
   (the actuator, or one of the nested saturations of the roll/pitch channels: anti-windup).
   The vertical integral acts as a thrust-scale correction: its term is multiplied by
   ``n / g`` (1 at hover), since the errors it cancels (mass, propeller efficiency, thrust
   tilt) scale with the thrust.

Plain Python floats throughout (gains are tuples), no numpy in the per-step path.
"""

from __future__ import annotations

import logging
import math
from typing import Mapping

from firmware_py.navigation.flatness import flat_state
from sitl.messages import ActuatorCommand

from .allocation import SAT_PITCH, SAT_ROLL, SAT_THRUST, SAT_YAW, Allocator
from .baseline import PaperBaselineController
from .design import DesignError, DesignReport, design
from .params import PARAMS, defaults
from .status import ControllerStatus

__all__ = ["Controller", "ControllerStatus", "PaperBaselineController"]

log = logging.getLogger(__name__)

_DESIGN_PARAMS = frozenset(p.name for p in PARAMS if p.name.startswith("LQR_")) | {"CTL_INT_EN"}
_OWN_PARAMS = frozenset(p.name for p in PARAMS)
_hypot, _cos, _sin = math.hypot, math.cos, math.sin


class Controller:
    """Full-state LQR tracking controller with flatness feed-forward.

    Parameters
    ----------
    airframe : sitl.airframe.Airframe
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
        self._k_roll, self._k_pitch = k_roll, k_pitch
        self._k_thr = tuple(float(k) for k in k_thr)
        self._k_yaw = tuple(float(k) for k in k_yaw)
        # Each tilt channel's nested coefficients followed by the four saturation limits.
        limits = (vel_lim, tilt_lim, rate_lim, trq_lim)
        self._nest_roll, self._nest_pitch = nest_roll + limits, nest_pitch + limits
        self._report = report
        self._mass = airframe.total_mass_kg
        self._g = airframe.gravity_m_s2
        self._mu = airframe.mass_ratio
        self._jxx, self._jyy, self._jzz = airframe.hover_inertia_kg_m2()
        self._b = airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency
        self._d = airframe.drag_torque_coeff_n_m_s2 * airframe.rotor_efficiency
        self._tau_servo = airframe.servo_time_constant_s
        self._tau_rotor = airframe.rotor_time_constant_s
        self._alloc = Allocator(airframe, float(p["CTL_THR_FLOOR"]))
        self._thr_lo = float(p["CTL_THR_MIN"]) * airframe.total_mass_kg * airframe.gravity_m_s2
        self._thr_hi = float(p["CTL_THR_MAX"]) * self._alloc.thrust_max
        self._ff = bool(int(p["CTL_FF_EN"]))
        self._drag_ff = self._ff and bool(int(p["CTL_DRAG_FF"]))
        m = airframe.total_mass_kg
        self._drag_m = (airframe.drag_x_n_s2_m2 / m, airframe.drag_y_n_s2_m2 / m, airframe.drag_z_n_s2_m2 / m)
        self._drag_m2 = tuple(2.0 * d for d in self._drag_m)  # the factor of the drag's derivatives
        self._lag = bool(int(p["CTL_LAG_COMP"]))
        self._int_on = integral
        self._int_lim_xy = float(p["CTL_INT_LIM_XY"])
        self._int_lim_z = float(p["CTL_INT_LIM_Z"])
        self._int_lim_yaw = float(p["CTL_INT_LIM_YAW"])
        self._err_xy = float(p["CTL_ERR_XY_MAX"])
        self._err_z = float(p["CTL_ERR_Z_MAX"])
        self._err_v = float(p["CTL_ERR_V_MAX"])
        hz = float(p["CTL_TRQ_LPF_HZ"])
        self._lpf_tau = 1.0 / (2.0 * math.pi * hz) if hz > 0.0 else 0.0
        # Bundles unpacked once per step (fewer attribute look-ups in the hot path).
        self._phys = (self._mass, self._g, self._mu, self._jxx, self._jyy, self._jzz, self._b, self._d,
                      self._tau_servo, self._tau_rotor)
        self._lims = (self._err_xy, self._err_z, self._err_v, self._lpf_tau)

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
        self._i_fwd = self._i_right = self._i_down = self._i_yaw = 0.0
        self._prev_tau = None
        self._fb_xy = None
        self._alloc.reset()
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
        px, py, pz = est.position_ned_m
        vx, vy, vz = est.velocity_ned_m_s
        qw, qx, qy, qz = est.quaternion_wxyz
        wx, wy, wz = est.angular_velocity_frd_rad_s
        chi_m, ups_m = est.mass_position_m
        om1, om2 = est.rotor_speed_rad_s
        (rpx, rpy, rpz), (rvx, rvy, rvz), (rax, ray, raz), (rjx, rjy, rjz), (rsx, rsy, rsz), \
            ryaw, ryaw_rate, ryaw_acc = ref
        check = (px + py + pz + vx + vy + vz + qw + qx + qy + qz + wx + wy + wz + chi_m + ups_m + om1 + om2
                 + rpx + rpy + rpz + rvx + rvy + rvz + rax + ray + raz + rjx + rjy + rjz + rsx + rsy + rsz
                 + ryaw + ryaw_rate + ryaw_acc)
        if check - check != 0.0:
            return self._invalid()
        dt = dt_s if 0.0 < dt_s < 1.0 else 0.0
        mass, g, mu, jxx, jyy, jzz, b_rot, d_rot, tau_servo, tau_rotor = self._phys
        err_xy, err_z, err_v, lpf_tau = self._lims

        # 1. Feed-forward (flatness), with the nominal quadratic body drag (still air): the
        # thrust must also cancel F_d = -D v|v|, i.e. fly a = a_ref + D v|v| / M (and its
        # derivatives), the drag taken in the reference's heading frame (small tilt).
        if self._drag_ff:
            cy, sy = _cos(ryaw), _sin(ryaw)
            dxm, dym, dzm = self._drag_m
            dxm2, dym2, dzm2 = self._drag_m2
            vf, vr = cy * rvx + sy * rvy, cy * rvy - sy * rvx
            af_, ar_ = cy * rax + sy * ray, cy * ray - sy * rax
            jf_, jr_ = cy * rjx + sy * rjy, cy * rjy - sy * rjx
            avf, avr, avz = abs(vf), abs(vr), abs(rvz)
            df0, dr0, dz0 = dxm * vf * avf, dym * vr * avr, dzm * rvz * avz
            df1, dr1, dz1 = dxm2 * avf * af_, dym2 * avr * ar_, dzm2 * avz * raz
            df2 = dxm2 * ((af_ * af_ if vf >= 0.0 else -af_ * af_) + avf * jf_)
            dr2 = dym2 * ((ar_ * ar_ if vr >= 0.0 else -ar_ * ar_) + avr * jr_)
            dz2 = dzm2 * ((raz * raz if rvz >= 0.0 else -raz * raz) + avz * rjz)
            fax, fay, faz = rax + cy * df0 - sy * dr0, ray + sy * df0 + cy * dr0, raz + dz0
            fjx, fjy, fjz = rjx + cy * df1 - sy * dr1, rjy + sy * df1 + cy * dr1, rjz + dz1
            fsx, fsy, fsz = rsx + cy * df2 - sy * dr2, rsy + sy * df2 + cy * dr2, rsz + dz2
        else:
            fax, fay, faz, fjx, fjy, fjz, fsx, fsy, fsz = rax, ray, raz, rjx, rjy, rjz, rsx, rsy, rsz
        if self._ff:
            (n, n_dot, d00, d01, d02, d10, d11, d12, d20, d21, d22,
             rwx, rwy, rwz, awx, awy, awz) = flat_state(fax, fay, faz, fjx, fjy, fjz, fsx, fsy, fsz,
                                                        ryaw, ryaw_rate, ryaw_acc, g)
        else:
            cy, sy = _cos(ryaw), _sin(ryaw)
            n, n_dot, d00, d01, d02, d10, d11, d12, d20, d21, d22 = g, 0.0, cy, -sy, 0.0, sy, cy, 0.0, 0.0, 0.0, 1.0
            rwx = rwy = awx = awy = awz = 0.0
            rwz = ryaw_rate
        thr_ff = mass * n
        tx_ff = jxx * awx + (jzz - jyy) * rwy * rwz
        ty_ff = jyy * awy + (jxx - jzz) * rwz * rwx
        tz_ff = jzz * awz + (jyy - jxx) * rwx * rwy
        thr_cmd = thr_ff
        tx_cmd, ty_cmd, tz_cmd = tx_ff, ty_ff, tz_ff
        if self._lag:
            thr_cmd += tau_rotor * mass * n_dot
            prev = self._prev_tau
            if prev is not None and dt > 0.0:
                ks, kr = tau_servo / dt, tau_rotor / dt
                tx_cmd += ks * (tx_ff - prev[0])
                ty_cmd += ks * (ty_ff - prev[1])
                tz_cmd += kr * (tz_ff - prev[2])
        self._prev_tau = (tx_ff, ty_ff, tz_ff)

        # 2. Errors.
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        qwx, qwy, qwz = qw * qx, qw * qy, qw * qz
        r00, r01, r02 = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - qwz), 2.0 * (xz + qwy)
        r10, r11, r12 = 2.0 * (xy + qwz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - qwx)
        r20, r21, r22 = 2.0 * (xz - qwy), 2.0 * (yz + qwx), 1.0 - 2.0 * (xx + yy)
        hn = _hypot(r00, r10)
        if hn > 1e-6:
            ch, sh = r00 / hn, r10 / hn
        else:
            ch, sh = _cos(ryaw), _sin(ryaw)
        ex, ey, ez = px - rpx, py - rpy, pz - rpz
        e_fwd = ch * ex + sh * ey
        e_right = ch * ey - sh * ex
        st = self.status
        st.position_error_m = (e_fwd, e_right, ez)
        eh = _hypot(e_fwd, e_right)
        if eh > err_xy:
            s = err_xy / eh
            e_fwd, e_right = e_fwd * s, e_right * s
        ez = err_z if ez > err_z else (-err_z if ez < -err_z else ez)
        evx, evy, evz = vx - rvx, vy - rvy, vz - rvz
        ev_fwd = ch * evx + sh * evy
        ev_right = ch * evy - sh * evx
        evh = _hypot(ev_fwd, ev_right)
        if evh > err_v:
            s = err_v / evh
            ev_fwd, ev_right = ev_fwd * s, ev_right * s
        evz = err_v if evz > err_v else (-err_v if evz < -err_v else evz)
        # E = R_d^T R; e_R = vee(E - E^T) / 2; e_w = w - E^T w_d.
        e00 = d00 * r00 + d10 * r10 + d20 * r20
        e01 = d00 * r01 + d10 * r11 + d20 * r21
        e02 = d00 * r02 + d10 * r12 + d20 * r22
        e10 = d01 * r00 + d11 * r10 + d21 * r20
        e11 = d01 * r01 + d11 * r11 + d21 * r21
        e12 = d01 * r02 + d11 * r12 + d21 * r22
        e20 = d02 * r00 + d12 * r10 + d22 * r20
        e21 = d02 * r01 + d12 * r11 + d22 * r21
        e22 = d02 * r02 + d12 * r12 + d22 * r22
        er_x = 0.5 * (e21 - e12)
        er_y = 0.5 * (e02 - e20)
        er_z = 0.5 * (e10 - e01)
        ew_x = wx - (e00 * rwx + e10 * rwy + e20 * rwz)
        ew_y = wy - (e01 * rwx + e11 * rwy + e21 * rwz)
        ew_z = wz - (e02 * rwx + e12 * rwy + e22 * rwz)
        o1s, o2s = om1 * om1, om2 * om2
        thr_est = b_rot * (o1s + o2s)
        k2 = 2.0 * mu * thr_est
        et_x = k2 * ups_m - tx_ff
        et_y = -k2 * chi_m - ty_ff
        et_z = d_rot * (o2s - o1s) - tz_ff
        et_t = thr_est - thr_ff

        # 3. Feedback.
        # Roll/pitch: the LQR row in nested form, u = -k3 (e_w - w_c) - k4 e_tau with the rate
        # correction w_c = -(k2 / k3) (e_R - a_c), the tilt correction
        # a_c = -(k1 / k2) (e_v - v_c) - (k5 / k2) int and the velocity correction
        # v_c = -(k0 / k1) e_p. Saturating v_c, a_c, w_c and u (nested saturations) keeps a
        # large error from asking more speed, tilt or rate than the slew-limited masses can
        # take back. Unsaturated, this is exactly u = -K x.
        # sat_x / sat_y: a saturation inside the channel (freezes its integral).
        i_fwd, i_right, i_down, i_yaw = self._i_fwd, self._i_right, self._i_down, self._i_yaw
        fb_x, sat_x = _nested_tilt_channel(self._nest_roll, e_right, ev_right, i_right, er_x, ew_x, et_x)
        fb_y, sat_y = _nested_tilt_channel(self._nest_pitch, e_fwd, ev_fwd, i_fwd, er_y, ew_y, et_y)
        if lpf_tau > 0.0:
            prev_fb = self._fb_xy
            if prev_fb is not None and dt > 0.0:
                a = dt / (lpf_tau + dt)
                fx, fy = prev_fb
                fb_x, fb_y = fx + a * (fb_x - fx), fy + a * (fb_y - fy)
            self._fb_xy = (fb_x, fb_y)
        tx_cmd += fb_x
        ty_cmd += fb_y
        kt0, kt1, kt2, kt3 = self._k_thr
        # The vertical integral mostly cancels a thrust-scale error (mass, efficiency, tilt), so it
        # scales with the specific thrust the reference needs (n / g = 1 at hover).
        thr_cmd -= kt0 * ez + kt1 * evz + kt2 * et_t + kt3 * i_down * (n / g)
        ky0, ky1, ky2, ky3 = self._k_yaw
        tz_cmd -= ky0 * er_z + ky1 * ew_z + ky2 * et_z + ky3 * i_yaw

        # 4. Allocation (collective kept where the masses keep their authority and yaw its headroom).
        thr_sat = 0
        lo, hi = self._thr_lo, self._thr_hi
        if thr_cmd < lo:
            thr_cmd, thr_sat = lo, SAT_THRUST
        elif thr_cmd > hi:
            thr_cmd, thr_sat = hi, SAT_THRUST
        o1, o2, chi, ups, flags = self._alloc.allocate(thr_cmd, tx_cmd, ty_cmd, tz_cmd, thr_est)
        flags |= thr_sat
        st.flags = flags
        st.thrust_cmd_n = thr_cmd
        st.torque_cmd_n_m = (tx_cmd, ty_cmd, tz_cmd)

        # 5. Integrals with anti-windup (frozen while the channel saturates).
        if self._int_on and dt > 0.0:
            lim = self._int_lim_xy
            if not (sat_x or flags & SAT_ROLL):
                i = i_right + e_right * dt
                self._i_right = lim if i > lim else (-lim if i < -lim else i)
            if not (sat_y or flags & SAT_PITCH):
                i = i_fwd + e_fwd * dt
                self._i_fwd = lim if i > lim else (-lim if i < -lim else i)
            if not flags & SAT_THRUST:
                lim = self._int_lim_z
                i = i_down + ez * dt
                self._i_down = lim if i > lim else (-lim if i < -lim else i)
            if not flags & SAT_YAW:
                lim = self._int_lim_yaw
                i = i_yaw + er_z * dt
                self._i_yaw = lim if i > lim else (-lim if i < -lim else i)
        return ActuatorCommand((o1, o2), (chi, ups))

    def _invalid(self) -> ActuatorCommand:
        o1, o2, chi, ups, flags = self._alloc.safe_output()
        self.status.flags = flags
        self.status.invalid_inputs += 1
        if self.status.invalid_inputs == 1 or self.status.invalid_inputs % 1000 == 0:
            log.warning("controller: non-finite estimate or reference (%d so far); safe output",
                        self.status.invalid_inputs)
        return ActuatorCommand((o1, o2), (chi, ups))

    @property
    def integrals(self) -> tuple[float, float, float, float]:
        """(forward, right, down, yaw) error integrals."""
        return self._i_fwd, self._i_right, self._i_down, self._i_yaw


def _nested_tilt_channel(gains, e_pos, e_vel, integral, e_att, e_rate, e_torque):
    """One horizontal channel (roll or pitch) of the nested LQR law; returns (torque, saturated).

    ``gains`` holds the channel's nested coefficients (:meth:`Controller._nested`) followed by
    the velocity, tilt, rate and torque limits. Those four commands are clamped in turn; the
    channel counts as saturated (its integral freezes) when the tilt or the torque clamp is
    active.
    """
    c01, c1, c5, c23, k3, k4, vel_lim, tilt_lim, rate_lim, trq_lim = gains
    v_c = -c01 * e_pos
    v_c = vel_lim if v_c > vel_lim else (-vel_lim if v_c < -vel_lim else v_c)
    a_c = -c1 * (e_vel - v_c) - c5 * integral
    saturated = a_c > tilt_lim or a_c < -tilt_lim
    a_c = tilt_lim if a_c > tilt_lim else (-tilt_lim if a_c < -tilt_lim else a_c)
    w_c = -c23 * (e_att - a_c)
    w_c = rate_lim if w_c > rate_lim else (-rate_lim if w_c < -rate_lim else w_c)
    torque = -k3 * (e_rate - w_c) - k4 * e_torque
    if torque > trq_lim or torque < -trq_lim:
        torque, saturated = (trq_lim if torque > 0.0 else -trq_lim), True
    return torque, saturated
