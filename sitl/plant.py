"""The simulated vehicle: dynamics, actuators and environment composed into one object.

>>> from sitl.plant import Plant
>>> from firmware_py.interface.messages import ActuatorCommand
>>> plant = Plant()                       # reference airframe, nominal, resting on the ground
>>> truth = plant.step(ActuatorCommand((200.0, 200.0), (0.0, 0.0)), 0.004)

:class:`Plant` steps one vehicle with plain floats (the fast path); :class:`BatchPlant`
steps many at once with the same equations on numpy arrays. Sensors are separate
(:mod:`sitl.sensors`): they read the :class:`~firmware_py.interface.messages.TruthState` a step returns.
"""

from __future__ import annotations

import logging
import math
from array import array
from typing import Iterable, Sequence

import numpy as np

from firmware_py.interface.airframe import Airframe, reference_airframe
from firmware_py.interface.conditions import apply_conditions, parse_conditions
from firmware_py.interface.messages import ActuatorCommand, TruthState
from . import dynamics as dyn
from . import kernel
from .actuators import (
    ActuatorLimits, CommandError, limits_from_airframe, sanitize_command, step_constants,
)
from .environment import Wind, WindConfig

__all__ = ["BatchPlant", "Plant", "PlantError", "euler_from_quaternion"]

_CMD_AT = kernel.CMD_OFFSET
_KIN_AT = kernel.N_STATE  # the driven coordinates (sitl.dynamics.Kinematics) in a state row

log = logging.getLogger(__name__)


class PlantError(RuntimeError):
    """The plant was asked something impossible (bad step, diverged state)."""


def euler_from_quaternion(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a body-to-NED quaternion."""
    return kernel.euler_zyx(qw, qx, qy, qz)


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
        self._step_consts = step_constants(self.limits, self.dt_s)
        self._steps_of: dict[float, int] = {}  # frame duration -> physics steps, once validated
        #: Actuator faults (:class:`sitl.faults.FaultModel`), or None: while one acts, each physics
        #: step holds the set-points the model gives.
        self.faults = None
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
        # State holds the CoG: frame centre + R c; then the actuators (chi, ups, omega1, omega2) and
        # the driven coordinates at the current instant (see sitl.kernel).
        y = [n + r[2] * cz, e + r[5] * cz, d + r[8] * cz, 0.0, 0.0, 0.0, qw, qx, qy, qz, 0.0, 0.0, 0.0]
        self._state = array("d", [*y, 0.0, 0.0, rotor, rotor, *(0.0,) * 6, rotor, 0.0, rotor, 0.0])
        self._cmd = (rotor, rotor, 0.0, 0.0)
        self._consts = array("d", kernel.pack_consts(p, self._step_consts, self._cmd, self.dt_s))
        self._winds = array("d", self._wind.at(0.0))
        self._wind_row = 0
        self._truth = None
        return self.truth

    def disturb(self, velocity_ned_m_s: Sequence[float] = (0.0, 0.0, 0.0), roll_rad: float = 0.0,
                pitch_rad: float = 0.0) -> TruthState:
        """An upset: add ``velocity_ned_m_s`` to the velocity and turn the body about its own x axis
        by ``roll_rad``, then its y axis by ``pitch_rad`` (the centre of gravity stays, the angular
        momentum too). For scenarios that disperse the attitude and velocity (``sitl.scenario``)."""
        values = (*velocity_ned_m_s, roll_rad, pitch_rad)
        if len(values) != 5 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise PlantError(f"disturbance must be a velocity 3-vector and two finite angles, got {values!r}")
        s = self._state
        for k in range(3):
            s[3 + k] += float(velocity_ned_m_s[k])
        w, x, y, z = s[6:10]
        for axis, angle in ((1, roll_rad), (2, pitch_rad)):
            c, h = math.cos(angle / 2.0), math.sin(angle / 2.0)
            if axis == 1:  # q * (c, h, 0, 0)
                w, x, y, z = w * c - x * h, x * c + w * h, y * c + z * h, z * c - y * h
            else:  # q * (c, 0, h, 0)
                w, x, y, z = w * c - y * h, x * c - z * h, y * c + w * h, z * c + x * h
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        s[6], s[7], s[8], s[9] = w / norm, x / norm, y / norm, z / norm
        self._truth = None
        return self.truth

    def frame_s(self, imu_rate_hz: float) -> float:
        """The duration of a lockstep frame at ``imu_rate_hz``, checked to be a whole number of physics steps.

        Raises
        ------
        ValueError
            If the rate does not divide the physics rate.
        """
        frame_s = 1.0 / imu_rate_hz
        steps = frame_s / self.dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"IMU rate {imu_rate_hz:g} Hz must divide the physics rate {1 / self.dt_s:g} Hz")
        return frame_s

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
        steps = self._steps_of.get(duration_s)
        if steps is None:
            ok = isinstance(duration_s, (int, float)) and math.isfinite(duration_s)
            steps = round(duration_s / self.dt_s) if ok else 0
            if steps < 1 or abs(steps * self.dt_s - duration_s) > 1e-9:
                raise PlantError(f"duration {duration_s!r} s is not a positive multiple of the {self.dt_s} s "
                                 "physics step")
            self._steps_of[duration_s] = steps
        if command is not None:
            try:
                self._cmd = sanitize_command(command, self.limits)
            except CommandError as exc:
                self.rejected_commands += 1
                log.warning("plant rejected actuator command (%s); holding the previous one", exc)
            else:
                consts = self._consts
                consts[_CMD_AT], consts[_CMD_AT + 1], consts[_CMD_AT + 2], consts[_CMD_AT + 3] = self._cmd
        t, h = self.time_s, self.dt_s
        constant = self._wind.constant_ned_m_s
        if constant is None:
            self._winds, t = self._wind.series(t, h, steps)
        else:
            for _ in range(steps):
                t += h
            if len(self._winds) != 3 * steps:
                self._winds = array("d", constant * steps)
        faults = self.faults
        if faults is not None and faults.acts_on_plant:
            done = self._run_faulty(faults, steps)
        else:
            done = kernel.run(self._consts, self._state, self._winds, steps)
        self._truth = None
        if done < steps:
            for _ in range(done):
                self.time_s += h
            self._wind_row = max(done - 1, 0)
            raise PlantError(f"plant state diverged at t = {self.time_s:.3f} s")
        self.time_s = t
        self._wind_row = row = steps - 1
        self._truth = truth = kernel.truth(self._consts, self._state, self._winds, row, t, TruthState)
        return truth

    def _run_faulty(self, faults, steps: int) -> int:
        """``kernel.run`` one physics step at a time, each with the set-points of the fault model."""
        consts, state, winds = self._consts, self._state, self._winds
        p, sc, h, t = self.params, self._step_consts, self.dt_s, self.time_s
        at = _CMD_AT
        needs_truth = faults.needs_truth
        for i in range(steps):
            row = winds[3 * i:3 * i + 3]
            truth = kernel.truth(consts, state, row, 0, t, TruthState) if needs_truth else None
            cmd = faults.physics_command(self._cmd, state, p, sc, truth, h)
            consts[at], consts[at + 1], consts[at + 2], consts[at + 3] = cmd
            if kernel.run(consts, state, row, 1) < 1:
                return i
            t += h
        consts[at], consts[at + 1], consts[at + 2], consts[at + 3] = self._cmd
        return steps

    # ------------------------------------------------------------------ outputs
    @property
    def state_vector(self) -> tuple[float, ...]:
        """The integrated state: CoG position, velocity, quaternion, angular momentum (NED)."""
        return tuple(self._state[:13])

    @property
    def truth(self) -> TruthState:
        """Ground truth now (computed once per step, on demand)."""
        if self._truth is None:
            self._truth = self._make_truth()
        return self._truth

    def _make_truth(self) -> TruthState:
        return kernel.truth(self._consts, self._state, self._winds, self._wind_row, self.time_s, TruthState)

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
        return system_diagnostics(self.params, self._state[:13], self._state[kernel.N_STATE:])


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
    """Many vehicles stepped together with the same equations.

    Parameters
    ----------
    airframes : sequence of Airframe
        One per vehicle (e.g. Monte Carlo draws, Table 1 conditions).
    physics_rate_hz : float
    altitude_m : float
        Initial hover altitude of every vehicle (they start hovering, masses centred).

    Notes
    -----
    No wind or sensors in the batch. With the compiled kernel (:mod:`sitl.kernel`) each
    vehicle follows exactly the trajectory a :class:`Plant` would; interpreted, the same
    equations run vectorised on numpy arrays (equal to rounding).
    """

    def __init__(self, airframes: Sequence[Airframe], physics_rate_hz: float = 1000.0, altitude_m: float = 1.5):
        if not airframes:
            raise PlantError("BatchPlant needs at least one airframe")
        self.n = len(airframes)
        self.dt_s = 1.0 / physics_rate_hz
        self.limits = [limits_from_airframe(a) for a in airframes]
        self._lo = np.array([l.rotor_min_rad_s for l in self.limits])
        self._hi = np.array([l.rotor_max_rad_s for l in self.limits])
        self._travel = np.array([l.travel_m for l in self.limits])
        rows, states = [], []
        for airframe, lim in zip(airframes, self.limits):
            p = dyn.params_from_airframe(airframe)
            hover = airframe.hover_rotor_speed_rad_s
            cz = dyn.mass_terms(p, (0.0,) * 10)[2]
            rows.append(kernel.pack_consts(p, step_constants(lim, self.dt_s), (hover, hover, 0.0, 0.0), self.dt_s))
            states.append([0.0, 0.0, -altitude_m + cz, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                           0.0, 0.0, hover, hover, *(0.0,) * 6, hover, 0.0, hover, 0.0])
        self._consts = np.array(rows)
        self._state = np.array(states)
        self._calm = np.zeros(3)
        self.time_s = 0.0

    def step(self, rotor_speed_rad_s: np.ndarray, mass_position_m: np.ndarray, duration_s: float) -> None:
        """Hold commands ``(n, 2)`` arrays for ``duration_s`` and advance every vehicle.

        Non-finite commands are replaced by the previous actuator state for that vehicle;
        the others are clamped to the actuator ranges.
        """
        om = np.asarray(rotor_speed_rad_s, dtype=float).reshape(self.n, 2)
        ms = np.asarray(mass_position_m, dtype=float).reshape(self.n, 2)
        act = self._state[:, 13:17]  # chi, ups, omega1, omega2
        cmd = np.concatenate([om, ms], axis=1)
        cmd = np.where(np.isfinite(cmd), cmd, act[:, [2, 3, 0, 1]])
        at = _CMD_AT
        self._consts[:, at] = np.clip(cmd[:, 0], self._lo, self._hi)
        self._consts[:, at + 1] = np.clip(cmd[:, 1], self._lo, self._hi)
        self._consts[:, at + 2] = np.clip(cmd[:, 2], -self._travel, self._travel)
        self._consts[:, at + 3] = np.clip(cmd[:, 3], -self._travel, self._travel)
        steps = max(1, round(duration_s / self.dt_s))
        if kernel.NATIVE is not None:
            done = kernel.NATIVE.run(self._consts, self._state, self._calm, steps)
        else:
            done = self._run_vectorised(steps)
        for _ in range(done):
            self.time_s += self.dt_s
        if done < steps:
            raise PlantError(f"a vehicle's state diverged at t = {self.time_s:.3f} s")

    def _run_vectorised(self, steps: int) -> int:
        p, sc, cmd, _ = kernel.unpack_consts(self._consts.T)
        h = self.dt_s
        s = self._state.T
        y, act = list(s[:13]), tuple(s[13:17])
        for i in range(steps):
            y, act, kin = kernel.substep(p, sc, cmd, h, y, act, (0.0, 0.0, 0.0), dyn.ARRAY_OPS)
            row = np.array([*y, *act, *kin])
            if not np.all(np.isfinite(row)):
                return i
            self._state[:] = row.T
        return steps

    @property
    def cog_position_ned_m(self) -> np.ndarray:
        """CoG positions, shape (n, 3)."""
        return self._state[:, 0:3].copy()

    @property
    def quaternion_wxyz(self) -> np.ndarray:
        """Attitudes, shape (n, 4)."""
        return self._state[:, 6:10].copy()
