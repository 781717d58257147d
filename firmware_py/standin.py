"""The stand-in autopilot (test only): a small deterministic hover controller for exercising the sim link.

``mmc-autopilot --autopilot standin`` flies :class:`StandInAutopilot` instead of the
flight software: a complementary filter on motion-capture pose and IMU, cascaded PD loops
and just enough of a commander (:class:`StandInCommander`: arm, take off, land) for the
scripted flights of :mod:`firmware_py.scripts`. It needs a sensor preset with a pose
source (``mocap``, ``mocap_gps``) and has no ground-station links. It lets the link, the
lockstep and the process handling be tested and benchmarked apart from the estimator and
the control law.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from firmware_py.interface.airframe import Airframe, reference_airframe
from firmware_py.interface.messages import ActuatorCommand, SensorFrame

__all__ = ["StandInAutopilot", "StandInCommander"]


class _Mode(enum.Enum):
    DISARMED = "disarmed"
    IDLE = "armed-idle"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    LAND = "land"


@dataclass(frozen=True)
class _Result:
    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


class StandInCommander:
    """Just enough of :class:`firmware_py.commander.Commander` for the scripted flights."""

    CLIMB_M_S = 0.5
    DESCENT_M_S = 0.3

    def __init__(self) -> None:
        self.mode = _Mode.DISARMED
        self.ready = False
        self.landed = True
        self.home_d = 0.0
        self.target = (0.0, 0.0, 0.0)
        self.yaw = 0.0
        self.ramp: tuple[float, float, float, float] | None = None  # t0, d0, d1, speed
        self._landed_since: float | None = None
        self.time_s = 0.0

    @property
    def armed(self) -> bool:
        """True unless disarmed."""
        return self.mode is not _Mode.DISARMED

    def arm(self) -> _Result:
        """Arm once the first pose has arrived (rotors at idle)."""
        if self.armed:
            return _Result(True, "already armed")
        if not self.ready:
            return _Result(False, "arming denied: no pose yet")
        self.mode = _Mode.IDLE
        return _Result(True)

    def takeoff(self, altitude_m: float) -> _Result:
        """Climb at CLIMB_M_S to ``altitude_m`` above home, then hold."""
        if not self.armed:
            return _Result(False, "take-off denied: disarmed")
        self.ramp = (self.time_s, self.target[2], self.home_d - altitude_m, self.CLIMB_M_S)
        self.mode = _Mode.TAKEOFF
        self.landed = False
        return _Result(True)

    def land(self) -> _Result:
        """Descend at DESCENT_M_S; disarm 1 s after touching down."""
        if self.mode not in (_Mode.HOLD, _Mode.TAKEOFF):
            return _Result(False, "land denied: not flying")
        self.ramp = (self.time_s, self.target[2], self.home_d + 0.1, self.DESCENT_M_S)
        self.mode = _Mode.LAND
        return _Result(True)

    def reference(self, t: float, d: float, vd: float) -> tuple[tuple[float, float, float], float]:
        """(reference position, reference down speed) at ``t``; runs the mode logic."""
        self.time_s = t
        ref_vd = 0.0
        if self.ramp is not None and self.mode in (_Mode.TAKEOFF, _Mode.LAND):
            t0, d0, d1, speed = self.ramp
            step = min(speed * (t - t0), abs(d1 - d0))
            sign = 1.0 if d1 > d0 else -1.0
            self.target = (self.target[0], self.target[1], d0 + sign * step)
            if step < abs(d1 - d0):
                ref_vd = sign * speed
            elif self.mode is _Mode.TAKEOFF and abs(d - d1) < 0.05 and abs(vd) < 0.1:
                self.mode = _Mode.HOLD
        if self.mode is _Mode.LAND:
            if d > self.home_d - 0.05 and abs(vd) < 0.1:
                if self._landed_since is None:
                    self._landed_since = t
                elif t - self._landed_since >= 1.0:
                    self.mode = _Mode.DISARMED
                    self.landed = True
            else:
                self._landed_since = None
        return self.target, ref_vd


class StandInAutopilot:
    """Test-only deterministic hover controller on motion-capture pose and IMU.

    A complementary position/velocity filter (accelerometer prediction, pose correction),
    the pose attitude propagated with the gyro, and cascaded PD loops: position to tilt
    and thrust, tilt to the moving-mass displacements (CoG offset = torque / thrust),
    heading to the rotor speed difference. Needs a sensor preset with a pose source
    (``mocap``, ``mocap_gps``).

    Parameters
    ----------
    airframe : Airframe, optional
        Nominal airframe.
    """

    def __init__(self, airframe: Airframe | None = None) -> None:
        self.airframe = af = airframe or reference_airframe()
        self.commander = StandInCommander()
        self.mass_kg = af.total_mass_kg
        self.g = af.gravity_m_s2
        self.inertia = af.hover_inertia_kg_m2()
        self.b = af.thrust_coeff_n_s2 * af.rotor_efficiency
        self.d = af.drag_torque_coeff_n_m_s2 * af.rotor_efficiency
        self.two_mu = 2.0 * af.mass_ratio
        self.travel = af.mass_travel_m
        self.rotor_max = af.rotor_speed_max_rad_s
        self.hover = af.hover_rotor_speed_rad_s
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.alt_integral = 0.0
        self._last_us: int | None = None
        self.command = ActuatorCommand((0.0, 0.0), (0.0, 0.0), armed=False)

    def _estimate(self, frame: SensorFrame, dt: float) -> None:
        w, x, y, z = self.q
        if self.commander.ready:
            gx, gy, gz = frame.gyro_frd_rad_s
            h = 0.5 * dt
            w, x, y, z = (w - h * (x * gx + y * gy + z * gz), x + h * (w * gx + y * gz - z * gy),
                          y + h * (w * gy - x * gz + z * gx), z + h * (w * gz + x * gy - y * gx))
            fx, fy, fz = frame.accel_frd_m_s2
            an = (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - w * z) * fy + 2 * (x * z + w * y) * fz
            ae = 2 * (x * y + w * z) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - w * x) * fz
            ad = 2 * (x * z - w * y) * fx + 2 * (y * z + w * x) * fy + (1 - 2 * (x * x + y * y)) * fz + self.g
            for i, a in enumerate((an, ae, ad)):
                self.pos[i] += self.vel[i] * dt + 0.5 * a * dt * dt
                self.vel[i] += a * dt
        pose = frame.pose
        if pose is not None:
            w, x, y, z = pose.quaternion_wxyz
            if not self.commander.ready:
                self.pos = list(pose.position_ned_m)
                self.commander.ready = True
            else:
                for i, p in enumerate(pose.position_ned_m):
                    r = p - self.pos[i]
                    self.pos[i] += 0.15 * r
                    self.vel[i] += 1.5 * r
        norm = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w * norm, x * norm, y * norm, z * norm)

    def step(self, frame: SensorFrame) -> ActuatorCommand:
        """One frame: estimate, run the mode logic, control."""
        t_us = frame.time_us
        dt = 0.004 if self._last_us is None else max(1e-6, (t_us - self._last_us) * 1e-6)
        self._last_us = t_us
        self._estimate(frame, dt)
        c = self.commander
        if not c.ready:
            return self.command
        w, x, y, z = self.q
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        if c.mode is not _Mode.DISARMED:
            ref, ref_vd = c.reference(t_us * 1e-6, self.pos[2], self.vel[2])
        if c.mode is _Mode.DISARMED:
            c.target = tuple(self.pos)
            c.home_d = self.pos[2]
            c.yaw = yaw
            self.alt_integral = 0.0
            self.command = ActuatorCommand((0.0, 0.0), (0.0, 0.0), armed=False)
            return self.command
        if c.mode is _Mode.IDLE:
            idle = 0.3 * self.hover
            self.command = ActuatorCommand((idle, idle), (0.0, 0.0), armed=True)
            return self.command
        pn, pe, pd = self.pos
        vn, ve, vd = self.vel
        a_n = 1.0 * (ref[0] - pn) - 1.6 * vn
        a_e = 1.0 * (ref[1] - pe) - 1.6 * ve
        err_d = ref[2] - pd
        self.alt_integral = max(-0.5, min(0.5, self.alt_integral + err_d * dt))
        a_d = 3.0 * err_d + 0.6 * self.alt_integral + 3.0 * (ref_vd - vd)
        tilt = max(0.7, math.cos(roll) * math.cos(pitch))
        thrust = max(0.0, min(self.mass_kg * (self.g - a_d) / tilt, 2.0 * self.b * self.rotor_max ** 2))
        cy, sy = math.cos(yaw), math.sin(yaw)
        ax_b = cy * a_n + sy * a_e
        ay_b = -sy * a_n + cy * a_e
        lim = 0.15
        pitch_ref = max(-lim, min(lim, -ax_b / self.g))
        roll_ref = max(-lim, min(lim, ay_b / self.g))
        p_, q_, r_ = frame.gyro_frd_rad_s
        ixx, iyy, izz = self.inertia
        tau_x = ixx * (9.0 * (roll_ref - roll) - 4.5 * p_)
        tau_y = iyy * (9.0 * (pitch_ref - pitch) - 4.5 * q_)
        yaw_err = math.atan2(math.sin(c.yaw - yaw), math.cos(c.yaw - yaw))
        tau_z = izz * (2.0 * yaw_err - 1.5 * r_)
        if c.landed or thrust < 0.3 * self.mass_kg * self.g:
            chi = ups = 0.0
        else:
            ups = max(-self.travel, min(self.travel, tau_x / thrust / self.two_mu))
            chi = max(-self.travel, min(self.travel, -tau_y / thrust / self.two_mu))
        s1 = max(0.0, 0.5 * (thrust / self.b - tau_z / self.d))
        s2 = max(0.0, 0.5 * (thrust / self.b + tau_z / self.d))
        self.command = ActuatorCommand((math.sqrt(s1), math.sqrt(s2)), (chi, ups), armed=True)
        return self.command
