"""The simulated vehicle: dynamics, actuators and environment composed into one object.

>>> from sitl.plant import Plant
>>> from sitl.messages import ActuatorCommand
>>> plant = Plant()                       # reference airframe, nominal, resting on the ground
>>> truth = plant.step(ActuatorCommand((200.0, 200.0), (0.0, 0.0)), 0.004)

:class:`Plant` steps one vehicle with plain floats (the fast path); :class:`BatchPlant`
steps many at once with the same equations on numpy arrays. Sensors are separate
(:mod:`sitl.sensors`): they read the :class:`~sitl.messages.TruthState` a step returns.
"""

from __future__ import annotations

import logging
import math
from typing import Iterable, Sequence

import numpy as np

from . import dynamics as dyn
from .actuators import ActuatorLimits, CommandError, first_order_response, limits_from_airframe, sanitize_command
from .airframe import Airframe, reference_airframe
from .conditions import apply_conditions, parse_conditions
from .environment import Wind, WindConfig
from .messages import ActuatorCommand, TruthState

__all__ = ["BatchPlant", "Plant", "PlantError", "euler_from_quaternion"]

log = logging.getLogger(__name__)


class PlantError(RuntimeError):
    """The plant was asked something impossible (bad step, diverged state)."""


def euler_from_quaternion(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a body-to-NED quaternion."""
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    s = 2.0 * (qw * qy - qz * qx)
    pitch = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw


def _quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


class Plant:
    """One simulated moving-mass bi-rotor.

    Parameters
    ----------
    airframe : Airframe, optional
        The vehicle (default: the reference airframe).
    condition : str or iterable of str, optional
        Table 1 perturbations applied to the plant only ("cond1" ... "cond4", combinable).
    wind : WindConfig, optional
    seed : int
        Seeds the turbulence.
    physics_rate_hz : float
        RK4 rate (default 1 kHz).
    position_ned_m : sequence of float
        Initial frame-centre position; with ``on_ground`` only north/east are used.
    yaw_rad : float
        Initial heading.
    on_ground : bool
        Start resting on the ground (rotors stopped), otherwise hovering at ``position_ned_m``
        with the rotors at hover speed.
    """

    def __init__(self, airframe: Airframe | None = None, condition: str | Iterable[str] | None = None,
                 wind: WindConfig | None = None, seed: int = 0, physics_rate_hz: float = 1000.0,
                 position_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0,
                 on_ground: bool = True) -> None:
        if not (isinstance(physics_rate_hz, (int, float)) and math.isfinite(physics_rate_hz)
                and 50.0 <= physics_rate_hz <= 100000.0):
            raise PlantError(f"physics_rate_hz must be within [50, 100000], got {physics_rate_hz!r}")
        self.nominal_airframe = airframe or reference_airframe()
        self.conditions = parse_conditions(condition)
        self.airframe = apply_conditions(self.nominal_airframe, self.conditions)
        self.params = dyn.params_from_airframe(self.airframe)
        self.limits: ActuatorLimits = limits_from_airframe(self.airframe)
        self.wind_config = wind or WindConfig()
        self.seed = seed
        self.dt_s = 1.0 / physics_rate_hz
        self.rejected_commands = 0
        self._wind = Wind(self.wind_config, seed)
        lim = self.limits
        self._servo_decay_mid = math.exp(-0.5 * self.dt_s / lim.servo_tau_s)
        self._servo_decay_end = math.exp(-self.dt_s / lim.servo_tau_s)
        self._rotor_decay_mid = math.exp(-0.5 * self.dt_s / lim.rotor_tau_s)
        self._rotor_decay_end = math.exp(-self.dt_s / lim.rotor_tau_s)
        self._rotor_tau, self._servo_tau = lim.rotor_tau_s, lim.servo_tau_s
        self._servo_knee = lim.servo_tau_s * lim.servo_slew_m_s
        self.reset(position_ned_m, yaw_rad, on_ground)

    # ------------------------------------------------------------------ set-up
    def reset(self, position_ned_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0,
              on_ground: bool = True) -> TruthState:
        """Put the vehicle at rest on the ground, or hovering, at a position."""
        values = (*position_ned_m, yaw_rad)
        if len(values) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise PlantError(f"initial position and yaw must be finite, got {values!r}")
        p = self.params
        n, e, d = (float(v) for v in position_ned_m)
        if on_ground:
            sink = p.total_mass_kg * p.gravity / (4.0 * p.ground_stiffness_n_m)
            d = -p.gear_height_m + sink
            rotor = 0.0
        else:
            rotor = self.airframe.hover_rotor_speed_rad_s
            # A tilted thrust axis (Cond 3) cannot hover level: accept the initial transient.
        cz = dyn.mass_terms(p, (0.0,) * 10)[2]
        self.time_s = 0.0
        qw, qx, qy, qz = _quaternion_from_yaw(yaw_rad)
        r = dyn.rotation_matrix(qw, qx, qy, qz)
        # State holds the CoG: frame centre + R c.
        self._y = [n + r[2] * cz, e + r[5] * cz, d + r[8] * cz, 0.0, 0.0, 0.0, qw, qx, qy, qz, 0.0, 0.0, 0.0]
        self._act = [0.0, 0.0, rotor, rotor]  # chi, upsilon, omega1, omega2
        self._cmd = (rotor, rotor, 0.0, 0.0)
        self._kin_end = (0.0,) * 6 + (rotor, 0.0, rotor, 0.0)
        self._mt_end = dyn.mass_terms(p, self._kin_end)
        self._wind_now = self._wind.at(0.0)
        self._truth = None
        return self.truth

    # ------------------------------------------------------------------ stepping
    def step(self, command: ActuatorCommand | None, duration_s: float) -> TruthState:
        """Hold ``command`` for ``duration_s`` (a whole number of physics steps) and advance.

        A command with NaN or infinite values is rejected (counted in
        ``rejected_commands`` and logged) and the previous command is held; out-of-range
        values are clamped to the actuator limits. ``None`` holds the previous command.

        Returns
        -------
        TruthState
            Ground truth at the end of the interval.
        """
        ok = isinstance(duration_s, (int, float)) and math.isfinite(duration_s)
        steps = round(duration_s / self.dt_s) if ok else 0
        if steps < 1 or abs(steps * self.dt_s - duration_s) > 1e-9:
            raise PlantError(f"duration {duration_s!r} s is not a positive multiple of the {self.dt_s} s physics step")
        if command is not None:
            try:
                self._cmd = sanitize_command(command, self.limits)
            except CommandError as exc:
                self.rejected_commands += 1
                log.warning("plant rejected actuator command (%s); holding the previous one", exc)
        for _ in range(steps):
            self._substep()
        self._truth = None
        return self.truth

    def _substep(self) -> None:
        h = self.dt_s
        kin0, kinm, kin1 = self._stage_kinematics()
        wind = self._wind.at(self.time_s)
        self._wind_now = wind
        pm = self.params
        mt0 = self._mt_end if kin0 == self._kin_end else dyn.mass_terms(pm, kin0)
        mt1 = dyn.mass_terms(pm, kin1)
        y = dyn.rk4_step_terms(pm, self._y, h, mt0, dyn.mass_terms(pm, kinm), mt1, wind)
        if not all(map(math.isfinite, y)):
            raise PlantError(f"plant state diverged at t = {self.time_s:.3f} s")
        self._y = y
        self._kin_end = kin1
        self._mt_end = mt1
        self._act = [kin1[0], kin1[3], kin1[6], kin1[8]]
        self.time_s += h

    def _stage_kinematics(self):
        """Driven coordinates at the start, middle and end of the next physics step."""
        chi0, ups0, om10, om20 = self._act
        om1c, om2c, chic, upsc = self._cmd
        # Rotors: pure exponentials, decay factors precomputed for this step.
        tr = self._rotor_tau
        e1, e2 = om1c - om10, om2c - om20
        r1, r2 = e1 / tr, e2 / tr
        dm, de = self._rotor_decay_mid, self._rotor_decay_end
        ec, eu = chic - chi0, upsc - ups0
        knee = self._servo_knee
        if -knee <= ec <= knee and -knee <= eu <= knee:
            # Both servos inside their slew limit: exponentials with precomputed decays.
            ts = self._servo_tau
            vc, vu = ec / ts, eu / ts
            sm, se = self._servo_decay_mid, self._servo_decay_end
            return (
                (chi0, vc, -vc / ts, ups0, vu, -vu / ts, om10, r1, om20, r2),
                (chic - ec * sm, vc * sm, -vc * sm / ts, upsc - eu * sm, vu * sm, -vu * sm / ts,
                 om1c - e1 * dm, r1 * dm, om2c - e2 * dm, r2 * dm),
                (chic - ec * se, vc * se, -vc * se / ts, upsc - eu * se, vu * se, -vu * se / ts,
                 om1c - e1 * de, r1 * de, om2c - e2 * de, r2 * de),
            )
        lim, h = self.limits, self.dt_s
        out = []
        for t, rotor in ((0.0, (om10, r1, om20, r2)), (0.5 * h, (om1c - e1 * dm, r1 * dm, om2c - e2 * dm, r2 * dm)),
                         (h, (om1c - e1 * de, r1 * de, om2c - e2 * de, r2 * de))):
            c = first_order_response(chi0, chic, lim.servo_tau_s, lim.servo_slew_m_s, t)
            u = first_order_response(ups0, upsc, lim.servo_tau_s, lim.servo_slew_m_s, t)
            out.append((*c, *u, *rotor))
        return tuple(out)

    # ------------------------------------------------------------------ outputs
    @property
    def state_vector(self) -> tuple[float, ...]:
        """The integrated state: CoG position, velocity, quaternion, angular momentum (NED)."""
        return tuple(self._y)

    @property
    def truth(self) -> TruthState:
        """Ground truth now (computed once per step, on demand)."""
        if self._truth is None:
            self._truth = self._make_truth()
        return self._truth

    def _make_truth(self) -> TruthState:
        p, y = self.params, self._y
        # The kinematics at the current instant; at t = 0 the last end-of-step values.
        kin = self._kin_end
        mt = dyn.mass_terms(p, kin)
        wind = self._wind_now
        _, omega, force_b, torque_b, h_b = dyn.derivatives(p, y, mt, wind, want_forces=True)
        alpha = dyn.angular_acceleration(p, kin, mt, omega, torque_b, h_b)
        cx, cy, cz, cdx, cdy = mt[:5]
        wx, wy, wz = omega
        qw, qx, qy, qz = y[6:10]
        r = dyn.rotation_matrix(qw, qx, qy, qz)
        # Frame-centre position and velocity: CoG - R c, v_c - R (omega x c + c').
        ocx = wy * cz - wz * cy + cdx
        ocy = wz * cx - wx * cz + cdy
        ocz = wx * cy - wy * cx
        pos = (y[0] - (r[0] * cx + r[1] * cy + r[2] * cz), y[1] - (r[3] * cx + r[4] * cy + r[5] * cz),
               y[2] - (r[6] * cx + r[7] * cy + r[8] * cz))
        vel = (y[3] - (r[0] * ocx + r[1] * ocy + r[2] * ocz), y[4] - (r[3] * ocx + r[4] * ocy + r[5] * ocz),
               y[5] - (r[6] * ocx + r[7] * ocy + r[8] * ocz))
        # Specific force at the IMU: F/M + alpha x rho + omega x (omega x rho) - 2 omega x c' - c''.
        m_over = 2.0 * p.moving_mass_kg / p.total_mass_kg
        rho = (p.imu_x - cx, p.imu_y - cy, p.imu_z - cz)
        ax, ay, az = alpha
        wr = (wy * rho[2] - wz * rho[1], wz * rho[0] - wx * rho[2], wx * rho[1] - wy * rho[0])
        inv_m = 1.0 / p.total_mass_kg
        sf = (
            force_b[0] * inv_m + (ay * rho[2] - az * rho[1]) + (wy * wr[2] - wz * wr[1])
            - 2.0 * (-wz * cdy) - m_over * kin[2],
            force_b[1] * inv_m + (az * rho[0] - ax * rho[2]) + (wz * wr[0] - wx * wr[2])
            - 2.0 * (wz * cdx) - m_over * kin[5],
            force_b[2] * inv_m + (ax * rho[1] - ay * rho[0]) + (wx * wr[1] - wy * wr[0])
            - 2.0 * (wx * cdy - wy * cdx),
        )
        feet_depth = max(pos[2] + r[6] * sx * p.half_side_m + r[7] * sy * p.half_side_m + r[8] * p.gear_height_m
                         for sx in (1.0, -1.0) for sy in (1.0, -1.0))
        return TruthState(
            time_s=self.time_s,
            position_ned_m=pos,
            velocity_ned_m_s=vel,
            quaternion_wxyz=(qw, qx, qy, qz),
            euler_rad=euler_from_quaternion(qw, qx, qy, qz),
            angular_velocity_frd_rad_s=omega,
            angular_acceleration_frd_rad_s2=alpha,
            specific_force_imu_frd_m_s2=sf,
            cog_position_ned_m=(y[0], y[1], y[2]),
            cog_velocity_ned_m_s=(y[3], y[4], y[5]),
            mass_position_m=(kin[0], kin[3]),
            mass_velocity_m_s=(kin[1], kin[4]),
            rotor_speed_rad_s=(kin[6], kin[8]),
            thrust_n=mt[14],
            wind_ned_m_s=wind,
            on_ground=feet_depth > -1e-3,
        )

    # ------------------------------------------------------------------ diagnostics
    def diagnostics(self) -> dict:
        """Conserved quantities, computed by direct sums over the five bodies.

        Returns
        -------
        dict
            ``linear_momentum_ned`` (kg m/s), ``angular_momentum_cog_ned`` (kg m^2/s, about
            the CoG, inertial frame), ``kinetic_energy_j``, ``potential_energy_j`` (height
            above the NED origin) and ``energy_j``.
        """
        return system_diagnostics(self.params, self._y, self._kin_end)


def system_diagnostics(p: dyn.DynamicsParams, y: Sequence[float], kin: Sequence[float]) -> dict:
    """Momentum and energy of the whole system from its parts (independent of the state form)."""
    mt = dyn.mass_terms(p, kin)
    _, omega, _, _, _ = dyn.derivatives(p, y, mt, (0.0, 0.0, 0.0), want_forces=True)
    r = np.array(dyn.rotation_matrix(*y[6:10])).reshape(3, 3)
    w = np.array(omega)
    chi, chid, _, ups, upsd, _, om1, _, om2, _ = kin
    m, h = p.moving_mass_kg, p.half_side_m
    zm, zb = p.mass_plane_z_m, p.body_cog_z_m
    # Bodies: (mass, position from the frame centre, velocity relative to the body, own inertia diag).
    own = (p.inertia_const_xx, p.inertia_const_yy, p.inertia_const_zz)
    bodies = [
        (p.body_mass_kg, (0.0, 0.0, zb), (0.0, 0.0, 0.0)),
        (m, (chi, h, zm), (chid, 0.0, 0.0)),
        (m, (h, ups, zm), (0.0, upsd, 0.0)),
        (m, (chi, -h, zm), (chid, 0.0, 0.0)),
        (m, (-h, ups, zm), (0.0, upsd, 0.0)),
    ]
    c = np.array(mt[:3])
    v_c = np.array(y[3:6])
    lin = np.zeros(3)
    ang = np.zeros(3)
    kinetic = 0.0
    for mass, pos, rel in bodies:
        rho = np.array(pos) - c
        v_rel_body = np.cross(w, rho) + np.array(rel) - np.array([mt[3], mt[4], 0.0])
        v_inertial = v_c + r @ v_rel_body
        lin += mass * v_inertial
        ang += mass * np.cross(r @ rho, r @ v_rel_body)
        kinetic += 0.5 * mass * float(v_inertial @ v_inertial)
    i_own = np.diag(own)
    ang += r @ (i_own @ w) + r @ np.array([0.0, 0.0, p.rotor_inertia * (om1 - om2)])
    kinetic += 0.5 * float(w @ i_own @ w) + 0.5 * p.rotor_inertia * (om1 * om1 + om2 * om2)
    potential = -p.total_mass_kg * p.gravity * y[2]
    return {
        "linear_momentum_ned": tuple(lin.tolist()),
        "angular_momentum_cog_ned": tuple(ang.tolist()),
        "kinetic_energy_j": kinetic,
        "potential_energy_j": potential,
        "energy_j": kinetic + potential,
    }


class BatchPlant:
    """Many vehicles stepped together with the same equations on numpy arrays.

    Parameters
    ----------
    airframes : sequence of Airframe
        One per vehicle (e.g. Monte Carlo draws, Table 1 conditions).
    physics_rate_hz : float
    altitude_m : float
        Initial hover altitude of every vehicle (they start hovering, masses centred).

    Notes
    -----
    No wind, sensors or rate-limited servos in the batch: mass commands within a step are
    followed with the first-order law, with the slew limit applied through the same
    closed form as :class:`Plant` (:func:`sitl.actuators.first_order_response`).
    """

    def __init__(self, airframes: Sequence[Airframe], physics_rate_hz: float = 1000.0, altitude_m: float = 1.5):
        if not airframes:
            raise PlantError("BatchPlant needs at least one airframe")
        self.n = len(airframes)
        plist = [dyn.params_from_airframe(a) for a in airframes]
        fields = dyn.DynamicsParams.__dataclass_fields__
        self.params = dyn.DynamicsParams(**{k: np.array([getattr(q, k) for q in plist]) for k in fields})
        self.limits = [limits_from_airframe(a) for a in airframes]
        self._lo = np.array([l.rotor_min_rad_s for l in self.limits])
        self._hi = np.array([l.rotor_max_rad_s for l in self.limits])
        self._travel = np.array([l.travel_m for l in self.limits])
        self._ts = np.array([l.servo_tau_s for l in self.limits])
        self._slew = np.array([l.servo_slew_m_s for l in self.limits])
        self._tr = np.array([l.rotor_tau_s for l in self.limits])
        self.dt_s = 1.0 / physics_rate_hz
        hover = np.array([a.hover_rotor_speed_rad_s for a in airframes])
        z = np.zeros(self.n)
        cz = dyn.mass_terms(self.params, (z,) * 10, dyn.ARRAY_OPS)[2]
        self.y = [z.copy(), z.copy(), -altitude_m + cz, z.copy(), z.copy(), z.copy(),
                  z + 1.0, z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy()]
        self.act = [z.copy(), z.copy(), hover.copy(), hover.copy()]
        self.time_s = 0.0

    def step(self, rotor_speed_rad_s: np.ndarray, mass_position_m: np.ndarray, duration_s: float) -> None:
        """Hold commands ``(n, 2)`` arrays for ``duration_s`` and advance every vehicle.

        Non-finite commands are replaced by the previous actuator state for that vehicle.
        """
        om = np.asarray(rotor_speed_rad_s, dtype=float).reshape(self.n, 2)
        ms = np.asarray(mass_position_m, dtype=float).reshape(self.n, 2)
        prev = np.stack(self.act, axis=1)
        cmd = np.concatenate([ms, om], axis=1)
        cmd = np.where(np.isfinite(cmd), cmd, prev)
        chic = np.clip(cmd[:, 0], -self._travel, self._travel)
        upsc = np.clip(cmd[:, 1], -self._travel, self._travel)
        om1c = np.clip(cmd[:, 2], self._lo, self._hi)
        om2c = np.clip(cmd[:, 3], self._lo, self._hi)
        ops = dyn.ARRAY_OPS
        h = self.dt_s
        for _ in range(max(1, round(duration_s / h))):
            chi0, ups0, om10, om20 = self.act
            stages = []
            for t in (0.0, 0.5 * h, h):
                c = first_order_response(chi0, chic, self._ts, self._slew, t, ops)
                u = first_order_response(ups0, upsc, self._ts, self._slew, t, ops)
                o1 = first_order_response(om10, om1c, self._tr, 1e12, t, ops)
                o2 = first_order_response(om20, om2c, self._tr, 1e12, t, ops)
                stages.append((c[0], c[1], c[2], u[0], u[1], u[2], o1[0], o1[1], o2[0], o2[1]))
            self.y = dyn.rk4_step(self.params, self.y, h, stages[0], stages[1], stages[2], (0.0, 0.0, 0.0), ops)
            end = stages[2]
            self.act = [end[0], end[3], end[6], end[8]]
            self.time_s += h

    @property
    def cog_position_ned_m(self) -> np.ndarray:
        """CoG positions, shape (n, 3)."""
        return np.stack(self.y[0:3], axis=1)

    @property
    def quaternion_wxyz(self) -> np.ndarray:
        """Attitudes, shape (n, 4)."""
        return np.stack(self.y[6:10], axis=1)
