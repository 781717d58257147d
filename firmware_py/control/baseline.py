"""The paper's controller as a selectable baseline (Darvishpoor et al. 2020, sec. 6).

A 3-DOF LQR without feed-forward acting on the tracking error ``X' = X_d - X`` of the
planar state ``X = [y, z, phi, y', z', phi']`` with the authors' published gain
(docs/control.md, airframe-reference.md): ``u = K X'``, ``u1`` the thrust offset about
``M g``, ``u2 = Upsilon``. As in the authors' Simulink model, ``X_d`` carries the reference
position and velocity and zero attitude and rate.

Frames. The paper's plane is (y, z) with z up and its phi positive for a roll to the left
(eq. 58: ``y'' = -(u1 / M) sin phi``; eq. 60: ``phi'' = -2 mu u1 Upsilon / I_xx``). In this
project's NED/FRD frames, with the heading frame (forward, right, down) of the vehicle:

* ``y_paper = right`` (east at zero yaw), ``z_paper = -down`` (altitude),
* ``phi_paper = -roll``, ``phi'_paper = -p`` (body roll rate),
* ``Upsilon_paper = upsilon`` (mass displacement to the right),

which maps eqs. 58-60 onto ``right'' = (T/M) sin roll`` and ``roll'' = 2 mu T upsilon / J_xx``,
this project's equations. The paper's x axis is then backwards (south at zero yaw), its
pitch equals ours and its ``chi`` is minus ours.

Pitch: the authors' 2-DOF PID (parallel form, P 22.715, I 3.4696, D 29.188 with a
first-order derivative filter N 31.678) from pitch to ``chi`` with a zero set-point, i.e.
``chi_paper = -PID(theta)`` and so ``chi = +PID(pitch)`` here. With a first-order mass
servo in the loop this PID is unstable in the linear sense (docs/control.md); the servo's
slew and travel limits bound the resulting oscillation. ``BASE_PITCH_MODE = 1`` replaces
it by the roll row of the LQR gain mirrored onto the longitudinal channel (the paper's
claim that pitch performs like roll). Yaw is held by a PD on the rotor-speed difference.
"""

from __future__ import annotations

import math
from typing import Mapping

from firmware_py.interface.messages import ActuatorCommand

from .allocation import Allocator
from .params import defaults
from .status import ControllerStatus

__all__ = ["PAPER_LQR_GAIN", "PAPER_PITCH_PID", "PaperBaselineController"]

#: The authors' LQR gain on X' = X_d - X, X = [y, z, phi, y', z', phi'] (paper frames).
PAPER_LQR_GAIN = (
    (0.0, 2.58199, 0.0, 0.0, 3.21475, 0.0),
    (0.81650, 0.0, -3.34097, 0.75021, 0.0, -0.86476),
)

#: The authors' pitch PID (parallel form, filtered derivative): P, I, D, N.
PAPER_PITCH_PID = (22.7153635435292, 3.4696232596597, 29.1878113477728, 31.6784346154391)


class PaperBaselineController:
    """The paper's LQR (roll/altitude), PID (pitch) and a yaw hold; same interface as Controller.

    Parameters
    ----------
    airframe : firmware_py.interface.airframe.Airframe
        Nominal airframe (mass and rotor constant for ``Omega = sqrt(T / (2 b))``, limits).
    params : mapping, optional
        ``BASE_PITCH_MODE``, ``BASE_YAW_KP``, ``BASE_YAW_KD`` (defaults if omitted).
    """

    def __init__(self, airframe, params: Mapping | None = None) -> None:
        values = defaults()
        if params is not None:
            for name in ("BASE_PITCH_MODE", "BASE_YAW_KP", "BASE_YAW_KD"):
                if name in params:
                    values[name] = params[name]
        self.airframe = airframe
        self._mass = airframe.total_mass_kg
        self._g = airframe.gravity_m_s2
        self._mu = airframe.mass_ratio
        self._alloc = Allocator(airframe)
        self._travel = airframe.mass_travel_m
        self._pitch_mode = int(values["BASE_PITCH_MODE"])
        self._yaw_kp = float(values["BASE_YAW_KP"])
        self._yaw_kd = float(values["BASE_YAW_KD"])
        self.status = ControllerStatus()
        self.reset()

    def reset(self) -> None:
        """Zero the PID states."""
        self._pid_int = 0.0
        self._pid_filt = 0.0
        self._alloc.reset()

    def design_report(self) -> dict:
        """The fixed gains this baseline uses."""
        return {"lqr_gain": PAPER_LQR_GAIN, "pitch_pid": PAPER_PITCH_PID,
                "pitch_mode": "published PID" if self._pitch_mode == 0 else "roll LQR row mirrored",
                "yaw_pd": (self._yaw_kp, self._yaw_kd)}

    def update(self, est, ref, dt_s: float) -> ActuatorCommand:
        """One control step (see :meth:`firmware_py.control.controller.Controller.update`)."""
        px, py, pz = est.position_ned_m
        vx, vy, vz = est.velocity_ned_m_s
        roll, pitch, yaw = est.euler_rad
        p, q, r = est.angular_velocity_frd_rad_s
        (rpx, rpy, rpz), (rvx, rvy, rvz) = ref.position, ref.velocity
        check = px + py + pz + vx + vy + vz + roll + pitch + yaw + p + q + r + rpx + rpy + rpz + rvx + rvy + rvz \
            + ref.yaw
        if check - check != 0.0:
            o1, o2, chi, ups, self.status.flags = self._alloc.safe_output()
            self.status.invalid_inputs += 1
            return ActuatorCommand((o1, o2), (chi, ups))
        dt = dt_s if 0.0 < dt_s < 1.0 else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        # Tracking error X_d - X in the paper's frame (y = right, z = up, phi = -roll).
        ex, ey = rpx - px, rpy - py
        evx, evy = rvx - vx, rvy - vy
        e_y = c * ey - s * ex
        e_yd = c * evy - s * evx
        e_z = pz - rpz
        e_zd = vz - rvz
        e_phi = roll  # phi_d - phi_paper = 0 - (-roll)
        e_phid = p
        k1, k2 = PAPER_LQR_GAIN
        u1 = k1[0] * e_y + k1[1] * e_z + k1[2] * e_phi + k1[3] * e_yd + k1[4] * e_zd + k1[5] * e_phid
        ups = k2[0] * e_y + k2[1] * e_z + k2[2] * e_phi + k2[3] * e_yd + k2[4] * e_zd + k2[5] * e_phid
        thrust = self._mass * self._g + u1
        # Pitch.
        if self._pitch_mode == 0:
            kp, ki, kd, nf = PAPER_PITCH_PID
            d_out = nf * (kd * pitch - self._pid_filt)
            chi = kp * pitch + ki * self._pid_int + d_out
            self._pid_int += pitch * dt
            self._pid_filt += d_out * dt
        else:
            # Mirror of the roll row: the paper's longitudinal channel (x'' = g theta, theta'' = c chi)
            # is its lateral one under x -> y, theta -> -phi, chi -> Upsilon; here x_paper = -forward,
            # theta_paper = pitch and chi_paper = -chi.
            e_x = -(c * ex + s * ey)
            e_xd = -(c * evx + s * evy)
            chi = -(k2[0] * e_x + k2[2] * pitch + k2[3] * e_xd + k2[5] * q)
        # Yaw hold.
        e_yaw = math.remainder(ref.yaw - yaw, 2.0 * math.pi)
        tau_z = self._yaw_kp * e_yaw - self._yaw_kd * r
        o1, o2, flags = self._alloc.rotors(thrust, tau_z)
        travel = self._travel
        chi = travel if chi > travel else (-travel if chi < -travel else chi)
        ups = travel if ups > travel else (-travel if ups < -travel else ups)
        st = self.status
        st.flags = flags
        st.thrust_cmd_n = thrust
        st.torque_cmd_n_m = (-2.0 * self._mu * thrust * chi, 2.0 * self._mu * thrust * ups, tau_z)
        st.position_error_m = (c * ex + s * ey, -e_y, -e_z)
        return ActuatorCommand((o1, o2), (chi, ups))
