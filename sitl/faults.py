"""Faults of the vehicle's hardware: the physics of a failed servo, motor or sensor.

:class:`FaultModel` holds the faults of one vehicle (scheduled by time, or injected at the
current frame by the autopilot's forwarded MAV_CMD_INJECT_FAILURE) and applies them at two
places of the lockstep: :meth:`FaultModel.apply_frame` rewrites the sensor frame (the sensor
faults), and the plant (:class:`sitl.plant.Plant`) asks :meth:`FaultModel.physics_command`
for the actuator set-points of every physics step while an actuator fault is active. The
physics (docs/model.md, "Actuator faults"):

* servo ``stuck``: the masses hold the position they had at the onset;
* servo ``slow``: a first-order servo with ``SIM_SRV_SLOW`` times the time constant and a
  ``SIM_SRV_SLOW``-th of the slew;
* servo ``off`` (limp): the masses are no longer driven: each pair slides under the inertial
  force along its rail, ``2m x'' = -2m f_x(r) - F_c sgn(x') - c x'`` (``f``: the specific force
  of the body point the pair's centre occupies), with the back-drive friction ``F_c =
  SIM_SRV_FRIC`` (Coulomb, with sticking) and ``c = SIM_SRV_DAMP`` (viscous), stopped by the end
  stops and no faster than the gear train's top speed (the servo's slew);
* motor ``off``: no motor torque: the rotor spins down on its inertia against the
  aerodynamic drag torque, ``J_r w' = -d w^2``, so ``w(t) = w0 / (1 + d w0 t / J_r)``;
* motor ``wrong`` (degraded): the rotor reaches ``sqrt(1 - SIM_MOT_DEG)`` of every command, so
  it gives ``1 - SIM_MOT_DEG`` of the thrust;

and for the sensors, as PX4's failure injection defines them: ``off`` no data (the IMU
fields NaN, which the autopilot rejects; no magnetometer/barometer update; no GNSS fix or
pose), ``stuck`` the value at the onset repeated, ``garbage`` uniform random values over the
sensor's range, ``wrong`` a constant error (see :class:`FaultParams`), ``delayed`` the data
``SIM_FLT_DELAY`` seconds old, ``intermittent`` off for the second half of every
``SIM_FLT_INTER`` seconds. Everything is a function of the vehicle time and a seeded random
stream, so the same faults at the same times give a bit-identical flight.
"""

from __future__ import annotations

import logging
import math
import random
from collections import deque
from dataclasses import dataclass, fields, replace

from firmware_py.interface.airframe import Airframe
from firmware_py.interface.faults import VEHICLE_UNITS, Fault, FaultError, check
from firmware_py.interface.messages import GpsFix, PoseFix, SensorFrame

from .actuators import first_order_response

__all__ = ["FaultModel", "FaultParams", "FaultySensors", "install", "parse_sim_params"]

log = logging.getLogger(__name__)

_NAN3 = (math.nan, math.nan, math.nan)
_EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class FaultParams:
    """The SIM_* parameters of the fault physics (``--sim-param NAME=VALUE``)."""

    SIM_SRV_FRIC: float = 0.1  # N: Coulomb back-drive friction of a limp servo's gear train (per mass pair)
    SIM_SRV_DAMP: float = 0.5  # N s/m: viscous back-drive friction of a limp servo
    SIM_SRV_SLOW: float = 5.0  # a slow servo's time constant times this, its slew divided by it
    SIM_MOT_DEG: float = 0.3  # share of the thrust a degraded motor loses
    SIM_FLT_DELAY: float = 0.5  # s: age of a delayed sensor's data
    SIM_FLT_INTER: float = 1.0  # s: period of an intermittent sensor (off for the second half)
    SIM_GYR_WRONG: float = 0.3  # rad/s: bias of a wrong gyroscope (each axis)
    SIM_ACC_WRONG: float = 3.0  # m/s^2: bias of a wrong accelerometer (each axis)
    SIM_BAR_WRONG: float = 50.0  # m: altitude error of a wrong barometer
    SIM_GPS_WRONG: float = 20.0  # m: position error (north and east) of a wrong GNSS fix or pose

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise FaultError(f"{f.name} must be a finite number >= 0, got {value!r}")
        if self.SIM_SRV_SLOW < 1.0:
            raise FaultError(f"SIM_SRV_SLOW must be >= 1, got {self.SIM_SRV_SLOW!r}")
        if self.SIM_MOT_DEG > 1.0:
            raise FaultError(f"SIM_MOT_DEG is a share within [0, 1], got {self.SIM_MOT_DEG!r}")
        if self.SIM_FLT_INTER <= 0.0:
            raise FaultError("SIM_FLT_INTER must be positive")


def parse_sim_params(assignments) -> FaultParams:
    """:class:`FaultParams` from ``NAME=VALUE`` strings (or a mapping)."""
    items = assignments.items() if isinstance(assignments, dict) else []
    if not isinstance(assignments, dict):
        for text in assignments or ():
            name, sep, value = str(text).partition("=")
            if not sep:
                raise FaultError(f"simulator parameter {text!r} is not NAME=VALUE")
            items.append((name.strip().upper(), value.strip()))
    known = {f.name for f in fields(FaultParams)}
    values = {}
    for name, value in items:
        if name not in known:
            raise FaultError(f"unknown simulator parameter {name!r} (known: {', '.join(sorted(known))})")
        try:
            values[name] = float(value)
        except (TypeError, ValueError):
            raise FaultError(f"simulator parameter {name} must be a number, got {value!r}") from None
    return FaultParams(**values)


class _SensorFault:
    """The state of one sensor fault: its type, onset and what it holds (stuck value, delay line)."""

    __slots__ = ("fault", "held", "line", "onset_us")

    def __init__(self, fault: Fault, onset_us: int) -> None:
        self.fault = fault
        self.onset_us = onset_us
        self.held = None
        self.line: deque = deque()


class FaultModel:
    """The active and scheduled faults of one vehicle.

    Parameters
    ----------
    airframe : Airframe
        The plant's airframe (mass travel, servo dynamics, moving masses).
    scheduled : iterable of Fault
        Faults with a ``time_s``: each acts from the first frame at or after its time.
    params : FaultParams, optional
    seed : int
        Seeds the garbage values.
    """

    def __init__(self, airframe: Airframe, scheduled=(), params: FaultParams | None = None, seed: int = 0) -> None:
        self.airframe = airframe
        self.params = params or FaultParams()
        self._pending = sorted(scheduled, key=lambda f: f.time_s)
        for fault in self._pending:
            problem = check(fault.unit, fault.type, fault.instance)
            if problem or fault.unit not in VEHICLE_UNITS or fault.time_s is None:
                raise FaultError(problem or (f"{fault}: the autopilot applies {fault.unit} faults"
                                             if fault.unit not in VEHICLE_UNITS else f"{fault}: no time given"))
        self._rng = random.Random(f"faults/{seed}")
        self._sensors: dict[str, _SensorFault] = {}
        #: Actuator faults by (unit, instance): the fault and its state.
        self._actuators: dict[tuple[str, int], list] = {}
        #: Every change, as (vehicle time s, fault, what happened), for the logs.
        self.events: list[tuple[float, str, str]] = []
        self._time_s = 0.0
        self._pair_mass_kg = 2.0 * airframe.moving_mass_kg
        self._travel_m = airframe.mass_travel_m
        self._plant = None

    def bind(self, plant) -> None:
        """Act on ``plant`` (a :class:`sitl.plant.Plant`): its physics steps ask this model while a motor or
        servo fault is active, and an actuator fault starts from its state."""
        self._plant = plant
        plant.faults = self

    # ------------------------------------------------------------------ scheduling
    @property
    def acts_on_plant(self) -> bool:
        """True while a motor or servo fault is active (the plant then steps through :meth:`physics_command`)."""
        return bool(self._actuators)

    @property
    def active(self) -> tuple[Fault, ...]:
        """The faults now acting."""
        return tuple(s.fault for s in self._sensors.values()) + tuple(a[0] for a in self._actuators.values())

    def update(self, time_s: float) -> None:
        """Activate the scheduled faults due at ``time_s`` (call once per frame, before sampling)."""
        self._time_s = time_s
        pending = self._pending
        while pending and pending[0].time_s <= time_s + 1e-9:
            self.inject(pending.pop(0))

    def inject(self, fault: Fault) -> bool:
        """Apply ``fault`` now (``ok`` clears the unit's faults).

        A repeated fault changes nothing; a new type on the same unit and instance replaces the
        old one. Returns whether anything changed; an invalid fault is logged and ignored.
        """
        problem = check(fault.unit, fault.type, fault.instance)
        if problem or fault.unit not in VEHICLE_UNITS:
            log.warning("fault %s ignored: %s", fault, problem or "applied by the autopilot")
            self.events.append((self._time_s, str(fault), "ignored"))
            return False
        changed = False
        state = self._plant._state if self._plant is not None else None
        for instance in fault.instances():
            one = Fault(fault.unit, fault.type, instance, self._time_s)
            if fault.unit in ("motor", "servo"):
                changed |= self._set_actuator(one, state)
            else:
                changed |= self._set_sensor(one)
        if changed:
            self.events.append((self._time_s, str(fault.at(None)), "cleared" if fault.type == "ok" else "injected"))
            log.info("t = %.3f s: fault %s %s", self._time_s, fault.at(None),
                     "cleared" if fault.type == "ok" else "injected")
        return changed

    def _set_sensor(self, fault: Fault) -> bool:
        current = self._sensors.get(fault.unit)
        if fault.type == "ok":
            return self._sensors.pop(fault.unit, None) is not None
        if current is not None and current.fault.type == fault.type:
            return False
        self._sensors[fault.unit] = _SensorFault(fault, round(self._time_s * 1e6))
        return True

    def _set_actuator(self, fault: Fault, state) -> bool:
        key = fault.key
        current = self._actuators.get(key)
        if fault.type == "ok":
            return self._actuators.pop(key, None) is not None
        if current is not None and current[0].type == fault.type:
            return False
        if fault.unit == "servo":
            axis = fault.instance - 1
            x = state[13 + axis] if state is not None else 0.0
            v = state[17 + 1 + 3 * axis] if state is not None else 0.0  # the driven rate (kinematics row)
            self._actuators[key] = [fault, x, v]
        else:
            self._actuators[key] = [fault]
        return True

    # ------------------------------------------------------------------ actuators
    @property
    def needs_truth(self) -> bool:
        """True while a limp servo acts: :meth:`physics_command` then reads the truth (the masses' inertial force)."""
        return any(unit == "servo" and entry[0].type not in ("stuck", "slow")
                   for (unit, _), entry in self._actuators.items())

    def physics_command(self, command, state, params, step, truth, h: float) -> tuple:
        """The set-points ``(omega1, omega2, chi, ups)`` to hold over the next physics step.

        Parameters
        ----------
        command : tuple
            The sanitised command of the autopilot.
        state : sequence
            The plant's state row (actuator state at 13..16).
        params : sitl.dynamics.DynamicsParams
        step : sitl.actuators.StepConstants
            Of the physics step ``h``.
        truth : TruthState or None
            Now (the limp masses' inertial force): needed only while :attr:`needs_truth`.
        h : float
        """
        om1, om2, chi, ups = command
        out = [om1, om2, chi, ups]
        for (unit, instance), entry in self._actuators.items():
            fault = entry[0]
            if unit == "motor":
                i = instance - 1
                w0 = state[15 + i]
                if fault.type == "off":
                    k = params.drag_torque_coeff / params.rotor_inertia
                    w1 = w0 / (1.0 + k * abs(w0) * h)
                    out[i] = _through_lag(w0, w1, step.rotor_decay_end)
                else:
                    out[i] = out[i] * math.sqrt(1.0 - self.params.SIM_MOT_DEG)
                continue
            axis = instance - 1
            x0 = state[13 + axis]
            if fault.type == "stuck":
                out[2 + axis] = entry[1]
                continue
            if fault.type == "slow":
                factor = self.params.SIM_SRV_SLOW
                x1 = first_order_response(x0, out[2 + axis], step.servo_tau_s * factor,
                                          step.servo_slew_m_s / factor, h)[0]
            else:
                x1 = self._limp_step(entry, axis, x0, params, truth, step, h)
            out[2 + axis] = _through_lag(x0, x1, step.servo_decay_end)
        return tuple(out)

    def _limp_step(self, entry, axis: int, x0: float, p, truth, step, h: float) -> float:
        """One semi-implicit Euler step of a limp mass pair; returns its position at the end."""
        v = entry[2]
        # Specific force of the body point at the pair's centre: the IMU's, carried by the rigid-body terms.
        wx, wy, wz = truth.angular_velocity_frd_rad_s
        ax, ay, az = truth.angular_acceleration_frd_rad_s2
        point = (x0, 0.0, p.mass_plane_z_m) if axis == 0 else (0.0, x0, p.mass_plane_z_m)
        dx, dy, dz = point[0] - p.imu_x, point[1] - p.imu_y, point[2] - p.imu_z
        wd = (wy * dz - wz * dy, wz * dx - wx * dz, wx * dy - wy * dx)
        if axis == 0:
            f = truth.specific_force_imu_frd_m_s2[0] + (ay * dz - az * dy) + (wy * wd[2] - wz * wd[1])
        else:
            f = truth.specific_force_imu_frd_m_s2[1] + (az * dx - ax * dz) + (wz * wd[0] - wx * wd[2])
        m = self._pair_mass_kg
        drive = -m * f
        fc, c = self.params.SIM_SRV_FRIC, self.params.SIM_SRV_DAMP
        if v == 0.0:
            if abs(drive) <= fc:
                return x0  # sticking: the friction holds the masses
            a = (drive - math.copysign(fc, drive)) / m
            v1 = v + a * h
        else:
            a = (drive - math.copysign(fc, v) - c * v) / m
            v1 = v + a * h
            if v1 * v < 0.0 and abs(drive) <= fc:
                v1 = 0.0  # the friction stops the masses within the step
        # The gear train's top speed, which is also the fastest motion the servo lag reproduces in a step.
        vmax = step.servo_knee_m * (1.0 - step.servo_decay_end) / h
        v1 = max(-vmax, min(vmax, v1))
        x1 = x0 + v1 * h
        travel = self._travel_m
        if x1 > travel or x1 < -travel:
            x1, v1 = math.copysign(travel, x1), 0.0
        entry[2] = v1
        return x1

    # ------------------------------------------------------------------ sensors
    def apply_frame(self, frame: SensorFrame) -> SensorFrame:
        """The frame as the faulty sensors deliver it (the same object when no sensor fault is active)."""
        if not self._sensors:
            return frame
        changes = {}
        t_us = frame.time_us
        for unit, s in self._sensors.items():
            kind = s.fault.type
            if kind == "intermittent":
                period_us = round(self.params.SIM_FLT_INTER * 1e6)
                if (t_us - s.onset_us) % period_us < period_us // 2:
                    continue
                kind = "off"
            _APPLY[unit](self, s, kind, frame, changes, t_us)
        return replace(frame, **changes) if changes else frame

    def _delayed(self, s: _SensorFault, t_us: int, value):
        """The value ``SIM_FLT_DELAY`` old (the value at the onset until the delay line fills)."""
        line = s.line
        line.append((t_us, value))
        delay_us = round(self.params.SIM_FLT_DELAY * 1e6)
        out = line[0][1]
        while len(line) > 1 and line[1][0] <= t_us - delay_us:
            line.popleft()
            out = line[0][1]
        return out

    def _imu(self, s, kind, frame, changes, t_us, name: str, limit: float, wrong: float) -> None:
        value = getattr(frame, name)
        if kind == "off":
            changes[name] = _NAN3
        elif kind == "stuck":
            if s.held is None:
                s.held = value
            changes[name] = s.held
        elif kind == "garbage":
            u = self._rng.uniform
            changes[name] = (u(-limit, limit), u(-limit, limit), u(-limit, limit))
        elif kind == "wrong":
            changes[name] = (value[0] + wrong, value[1] + wrong, value[2] + wrong)
        elif kind == "delayed":
            changes[name] = self._delayed(s, t_us, value)

    def _gyro(self, s, kind, frame, changes, t_us) -> None:
        self._imu(s, kind, frame, changes, t_us, "gyro_frd_rad_s", 34.9, self.params.SIM_GYR_WRONG)

    def _accel(self, s, kind, frame, changes, t_us) -> None:
        self._imu(s, kind, frame, changes, t_us, "accel_frd_m_s2", 156.9, self.params.SIM_ACC_WRONG)

    def _mag(self, s, kind, frame, changes, t_us) -> None:
        if kind == "off":
            changes["mag_updated"] = False
            return
        if not frame.mag_updated and kind not in ("stuck", "wrong"):
            return
        value = frame.mag_frd_gauss
        if kind == "stuck":
            if s.held is None:
                s.held = value
            changes["mag_frd_gauss"] = s.held
        elif kind == "garbage":
            u = self._rng.uniform
            changes["mag_frd_gauss"] = (u(-2.0, 2.0), u(-2.0, 2.0), u(-2.0, 2.0))
        elif kind == "wrong":  # the field turned 90 degrees about the body z axis: a heading error of 90 degrees
            changes["mag_frd_gauss"] = (value[1], -value[0], value[2])
        elif kind == "delayed":
            changes["mag_frd_gauss"] = self._delayed(s, t_us, value)

    def _baro(self, s, kind, frame, changes, t_us) -> None:
        if kind == "off":
            changes["baro_updated"] = False
            return
        if not frame.baro_updated and kind not in ("stuck", "wrong"):
            return
        value = (frame.baro_pressure_pa, frame.baro_altitude_m, frame.temperature_c)
        if kind == "stuck":
            if s.held is None:
                s.held = value
            value = s.held
        elif kind == "garbage":
            u = self._rng.uniform
            value = (u(30000.0, 110000.0), u(-500.0, 9000.0), value[2])
        elif kind == "wrong":
            dz = self.params.SIM_BAR_WRONG
            value = (value[0] - 12.0 * dz, value[1] + dz, value[2])  # about 12 Pa per metre near the ground
        elif kind == "delayed":
            value = self._delayed(s, t_us, value)
        changes["baro_pressure_pa"], changes["baro_altitude_m"], changes["temperature_c"] = value

    def _timed(self, s, kind, field: str, fix, changes, t_us) -> bool:
        """The faults of a timed fix (``field`` "gps" or "pose") that do not look into it: off, delayed.

        Returns True if ``kind`` was one of them (or there is no fix for the others to alter).
        """
        if kind == "off":
            if fix is not None:
                changes[field] = None
            return True
        if kind == "delayed":
            if fix is not None:
                s.line.append(fix)
            delay_us = round(self.params.SIM_FLT_DELAY * 1e6)
            if s.line and s.line[0].time_us <= t_us - delay_us:
                changes[field] = s.line.popleft()
            elif fix is not None:
                changes[field] = None
            return True
        return fix is None

    def _gps(self, s, kind, frame, changes, t_us) -> None:
        fix = frame.gps
        if self._timed(s, kind, "gps", fix, changes, t_us):
            return
        if kind == "stuck":
            if s.held is None:
                s.held = fix
            held = s.held
            changes["gps"] = GpsFix(fix.time_us, held.lat_deg, held.lon_deg, held.alt_m, held.vel_ned_m_s, held.eph_m,
                                    held.epv_m, held.fix_type, held.satellites_visible)
        elif kind == "garbage":
            u = self._rng.uniform
            changes["gps"] = GpsFix(fix.time_us, fix.lat_deg + u(-1.0, 1.0), fix.lon_deg + u(-1.0, 1.0),
                                    u(-500.0, 9000.0), (u(-50.0, 50.0), u(-50.0, 50.0), u(-20.0, 20.0)), fix.eph_m,
                                    fix.epv_m, fix.fix_type, fix.satellites_visible)
        elif kind == "wrong":
            d = self.params.SIM_GPS_WRONG
            dlat = math.degrees(d / _EARTH_RADIUS_M)
            dlon = dlat / max(math.cos(math.radians(fix.lat_deg)), 1e-6)
            changes["gps"] = replace(fix, lat_deg=fix.lat_deg + dlat, lon_deg=fix.lon_deg + dlon)

    def _vio(self, s, kind, frame, changes, t_us) -> None:
        pose = frame.pose
        if self._timed(s, kind, "pose", pose, changes, t_us):
            return
        if kind == "stuck":
            if s.held is None:
                s.held = pose
            changes["pose"] = PoseFix(pose.time_us, s.held.position_ned_m, s.held.quaternion_wxyz,
                                      pose.position_std_m, pose.attitude_std_rad)
        elif kind == "garbage":
            u = self._rng.uniform
            q = [u(-1.0, 1.0) for _ in range(4)]
            norm = math.sqrt(sum(v * v for v in q)) or 1.0
            changes["pose"] = PoseFix(pose.time_us, (u(-100.0, 100.0), u(-100.0, 100.0), u(-50.0, 0.0)),
                                      tuple(v / norm for v in q), pose.position_std_m, pose.attitude_std_rad)
        elif kind == "wrong":
            d = self.params.SIM_GPS_WRONG
            n, e, dn = pose.position_ned_m
            changes["pose"] = replace(pose, position_ned_m=(n + d, e + d, dn))


class FaultySensors:
    """A :class:`sitl.sensors.SensorSuite` whose frames pass through a :class:`FaultModel` (which it also clocks)."""

    def __init__(self, sensors, model: FaultModel) -> None:
        self.sensors = sensors
        self.model = model

    def sample(self, truth) -> SensorFrame:
        """Activate the faults due, sample, apply the sensor faults."""
        model = self.model
        if model._pending:
            model.update(truth.time_s)
        else:
            model._time_s = truth.time_s  # what update() does with nothing due (the onset of an injection)
        frame = self.sensors.sample(truth)
        return model.apply_frame(frame) if model._sensors else frame

    def __getattr__(self, name):
        return getattr(self.sensors, name)


def install(sim, model: FaultModel) -> FaultModel:
    """Put ``model`` into a :class:`sitl.vehicle_main.VehicleSim` (or :class:`sitl.inprocess.InProcessSim`):
    its plant, its sensors and (for forwarded injections) the peers it runs against."""
    model.bind(sim.plant)
    sim.sensors = FaultySensors(sim.sensors, model)
    sim.faults = model
    return model


_APPLY = {"gyro": FaultModel._gyro, "accel": FaultModel._accel, "mag": FaultModel._mag, "baro": FaultModel._baro,
          "gps": FaultModel._gps, "vio": FaultModel._vio}


def _through_lag(x0: float, x1: float, decay: float) -> float:
    """The set-point that brings a first-order lag (decay ``exp(-h/tau)`` per step) from ``x0`` to ``x1`` in one step."""
    return (x1 - x0 * decay) / (1.0 - decay)
