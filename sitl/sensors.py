"""Sensors as the flight controller sees them: noise, bias, rates and latency.

A :class:`SensorSuite` turns the plant's :class:`~firmware_py.interface.messages.TruthState` into the
:class:`~firmware_py.interface.messages.SensorFrame` of one IMU period. The caller decides the IMU rate
(one :meth:`SensorSuite.sample` per IMU frame, 250 Hz by default); the suite decides from
``truth.time_s`` when the slower sensors are due:

* IMU, every frame: accelerometer = the mean specific force at the IMU over the interval
  since the previous frame (:func:`sitl.sensor_kernel.interval_specific_force`: the change of the IMU point's
  velocity, as a delta-velocity IMU integrates it; the first frame takes the plant's
  instantaneous ``truth.specific_force_imu_frd_m_s2``) and gyroscope =
  ``truth.angular_velocity_frd_rad_s``, each plus white noise (a noise density, so the
  per-sample standard deviation is ``density / sqrt(dt)``), a turn-on bias and a bias
  random walk. The interval mean matters because the first-order mass servos change speed
  abruptly whenever their command steps: the frame recoils with a velocity step (an
  impulse) that a point sample of the acceleration never sees (docs/sensors-estimation.md).
* Magnetometer: the home location's earth field, a fixed NED vector, rotated into the
  body, plus a turn-on (hard-iron residual) bias and white noise.
* Barometer: ISA pressure (:mod:`sitl.atmosphere`) at the true altitude AMSL plus a turn-on
  offset, a slow random-walk drift and white noise; ``baro_altitude_m`` is the pressure
  altitude of the reading (standard sea-level pressure).
* GNSS (:class:`GnssConfig`): white noise plus a first-order Gauss-Markov error per axis
  (time-correlated, as a real receiver's multipath and atmosphere errors are), position
  converted to WGS-84 around ``home``, velocity with white noise.
* External pose (:class:`PoseConfig`, motion capture): position and attitude with white
  noise, as :class:`~firmware_py.interface.messages.PoseFix`.
* Servo potentiometers and ESC rotor-speed telemetry, every frame, with white noise.

GNSS and pose solutions are delayed by their latency through a queue: a solution sampled
in the frame at time ``t`` is delivered in the first frame at or after ``t + latency``,
and its ``time_us`` is ``t``, its time of validity (as a mocap system or a receiver with
a synchronised clock stamps it).

Random numbers come from :class:`numpy.random.Generator` streams spawned from the seed
(one for turn-on values, one for the per-frame noise, drawn in blocks, one for the slower
sensors): the same seed gives bit-identical frames, and adding a sensor does not change
the others' noise. The arithmetic of the IMU, servo, ESC, magnetometer and pose readings
is :mod:`sitl.sensor_kernel` (compiled where a C compiler was available at install, with
bit-identical results); the scheduling, barometer and GNSS are here.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from array import array
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_py.interface.airframe import Airframe, reference_airframe
from firmware_py.interface.geodesy import Home, ned_to_geodetic
from firmware_py.interface.messages import GpsFix, PoseFix, SensorFrame, TruthState
from sitl import atmosphere, sensor_kernel

__all__ = ["GnssConfig", "PoseConfig", "PRESETS", "SensorConfig", "SensorSuite", "preset"]

log = logging.getLogger(__name__)

# normals per IMU frame: gyro 3, gyro walk 3, accel 3, accel walk 3, servo 2, ESC 2, mag 3, baro 2
# (the mag and baro ones are used only in frames where those sensors are due)
_FRAME_DRAWS = sensor_kernel.FRAME_DRAWS
_BARO_DRAW = 19
_FRAME_BLOCK_ROWS = 1024
_EVENT_BLOCK = 4096
_BARO_ALT_MIN_M = -4900.0  # the barometer saturates outside the modelled troposphere
_BARO_ALT_MAX_M = 10900.0
_NEVER_US = 1 << 62


def _check_nonnegative(owner: str, obj: object) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if not math.isfinite(value) or value < 0.0:
            raise ValueError(f"{owner}.{f.name} must be finite and non-negative, got {value!r}")


@dataclass(frozen=True)
class GnssConfig:
    """A GNSS receiver. Position errors are per axis, one sigma.

    Attributes
    ----------
    rate_hz : float
        Solution rate.
    latency_s : float
        Delay from the time of validity to delivery.
    noise_h_m, noise_v_m : float
        White position noise, horizontal (each of N, E) and vertical.
    walk_h_m, walk_v_m : float
        Stationary standard deviation of the Gauss-Markov (time-correlated) error.
    walk_tau_s : float
        Correlation time of the Gauss-Markov error.
    vel_noise_m_s : float
        White velocity noise per axis.
    fix_type : int
        GPS_FIX_TYPE reported: 3 = 3D fix, 6 = RTK fixed.
    satellites : int
        Satellites reported visible.
    """

    rate_hz: float = 5.0
    latency_s: float = 0.1
    noise_h_m: float = 0.2
    noise_v_m: float = 0.3
    walk_h_m: float = 0.7
    walk_v_m: float = 1.5
    walk_tau_s: float = 30.0
    vel_noise_m_s: float = 0.1
    fix_type: int = 3
    satellites: int = 14

    def __post_init__(self) -> None:
        _check_nonnegative("GnssConfig", self)
        if self.rate_hz <= 0.0 or self.walk_tau_s <= 0.0:
            raise ValueError("GnssConfig.rate_hz and walk_tau_s must be positive")
        if self.fix_type not in (2, 3, 4, 5, 6, 8):
            raise ValueError(f"GnssConfig.fix_type must be a GPS_FIX_TYPE with a position, got {self.fix_type!r}")

    @property
    def position_std_h_m(self) -> float:
        """Total horizontal one-sigma error per axis (reported as ``eph_m``)."""
        return math.hypot(self.noise_h_m, self.walk_h_m)

    @property
    def position_std_v_m(self) -> float:
        """Total vertical one-sigma error (reported as ``epv_m``)."""
        return math.hypot(self.noise_v_m, self.walk_v_m)


@dataclass(frozen=True)
class PoseConfig:
    """An external pose source (motion capture), delivered as PoseFix.

    Attributes
    ----------
    rate_hz : float
    latency_s : float
    position_noise_m : float
        White noise per axis.
    attitude_noise_rad : float
        White noise of each component of the small body-frame rotation error.
    """

    rate_hz: float = 100.0
    latency_s: float = 0.007
    position_noise_m: float = 0.003
    attitude_noise_rad: float = math.radians(0.5)

    def __post_init__(self) -> None:
        _check_nonnegative("PoseConfig", self)
        if self.rate_hz <= 0.0:
            raise ValueError("PoseConfig.rate_hz must be positive")


@dataclass(frozen=True)
class SensorConfig:
    """Noise, bias, rate and latency of every sensor (independent of the seed).

    Noise densities are of white noise (per-sample standard deviation
    ``density * sqrt(rate)``); random walks are the rate of growth of the bias standard
    deviation (``walk * sqrt(t)``); ``*_bias_std_*`` are standard deviations of the
    turn-on bias drawn per axis from the seed. Defaults describe a calibrated MEMS IMU
    (gyro figures of the ADIS16448 as used by the PX4 Gazebo models).

    Attributes
    ----------
    name : str
        Preset name recorded by :meth:`SensorSuite.describe`.
    perfect : bool
        No noise, no bias, no latency (rates are kept).
    imu_rate_hz : float
        Nominal IMU rate, used for the first frame's sample period only.
    mag_field_ned_gauss : tuple of float
        Earth field at home (NED). The default has a declination of 4.09 deg east and an
        inclination of 64 deg, as in central Europe.
    gnss : GnssConfig or None
        The GNSS receiver, or None for none.
    pose : PoseConfig or None
        The external pose source, or None for none.
    """

    name: str = "gps"
    perfect: bool = False
    imu_rate_hz: float = 250.0
    gyro_noise_rad_s_rthz: float = 1.8665e-4
    gyro_bias_std_rad_s: float = 0.0087
    gyro_bias_walk_rad_s2_rthz: float = 3.8785e-5
    accel_noise_m_s2_rthz: float = 2.0e-3
    accel_bias_std_m_s2: float = 0.02
    accel_bias_walk_m_s3_rthz: float = 5.0e-4
    mag_rate_hz: float = 100.0
    mag_field_ned_gauss: tuple[float, float, float] = (0.21, 0.015, 0.43)
    mag_noise_gauss: float = 0.003
    mag_bias_std_gauss: float = 0.0
    baro_rate_hz: float = 50.0
    baro_noise_pa: float = 1.2
    baro_bias_std_pa: float = 10.0
    baro_drift_pa_rts: float = 0.3
    temperature_offset_c: float = 0.0
    servo_noise_m: float = 2.0e-4
    rotor_speed_noise_rad_s: float = 1.0
    gnss: GnssConfig | None = field(default_factory=GnssConfig)
    pose: PoseConfig | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            name = f.name
            if name in ("name", "perfect", "gnss", "pose", "mag_field_ned_gauss", "temperature_offset_c"):
                continue
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"SensorConfig.{name} must be finite and non-negative, got {value!r}")
        for name in ("imu_rate_hz", "mag_rate_hz", "baro_rate_hz"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"SensorConfig.{name} must be positive")
        field_ned = tuple(float(v) for v in self.mag_field_ned_gauss)
        if len(field_ned) != 3 or not all(math.isfinite(v) for v in field_ned) or math.hypot(*field_ned) <= 0.0:
            raise ValueError(f"SensorConfig.mag_field_ned_gauss must be a finite non-zero 3-vector, got {field_ned!r}")
        object.__setattr__(self, "mag_field_ned_gauss", field_ned)
        if not math.isfinite(self.temperature_offset_c):
            raise ValueError("SensorConfig.temperature_offset_c must be finite")
        if self.gnss is not None and not isinstance(self.gnss, GnssConfig):
            raise ValueError("SensorConfig.gnss must be a GnssConfig or None")
        if self.pose is not None and not isinstance(self.pose, PoseConfig):
            raise ValueError("SensorConfig.pose must be a PoseConfig or None")

    @property
    def mag_declination_deg(self) -> float:
        """Declination of the configured earth field (east positive)."""
        return math.degrees(math.atan2(self.mag_field_ned_gauss[1], self.mag_field_ned_gauss[0]))


def _presets() -> dict[str, SensorConfig]:
    rtk = GnssConfig(
        rate_hz=10.0, latency_s=0.1, noise_h_m=0.015, noise_v_m=0.02, walk_h_m=0.01, walk_v_m=0.015,
        walk_tau_s=60.0, vel_noise_m_s=0.03, fix_type=6, satellites=20,
    )
    return {
        "gps": SensorConfig(name="gps", gnss=GnssConfig(), pose=None),
        "rtk": SensorConfig(name="rtk", gnss=rtk, pose=None),
        "mocap": SensorConfig(name="mocap", gnss=None, pose=PoseConfig()),
        "mocap_gps": SensorConfig(name="mocap_gps", gnss=GnssConfig(), pose=PoseConfig()),
    }


_PRESET_TABLE = _presets()  # frozen configurations: built once, shared
#: Names of the position-source presets: ordinary GNSS, RTK GNSS, motion capture alone,
#: motion capture with an ordinary GNSS receiver also present.
PRESETS: tuple[str, ...] = tuple(_PRESET_TABLE)


def preset(name: str, *, perfect: bool = False, **changes: object) -> SensorConfig:
    """The named sensor configuration, optionally perfect or with fields replaced.

    Parameters
    ----------
    name : str
        One of :data:`PRESETS`.
    perfect : bool, optional
        No noise, bias or latency.
    **changes
        Fields of :class:`SensorConfig` to replace (e.g. ``gnss=GnssConfig(...)``).

    Raises
    ------
    ValueError
        If the name is unknown or a changed value is invalid.
    """
    table = _PRESET_TABLE
    if name not in table:
        raise ValueError(f"unknown sensor preset {name!r}; choose one of {', '.join(PRESETS)}")
    return dataclasses.replace(table[name], perfect=perfect, **changes)


class SensorSuite:
    """All sensors of the vehicle, sampled once per IMU frame.

    Parameters
    ----------
    config : SensorConfig or str, optional
        Configuration, or the name of a preset.
    airframe : Airframe, optional
        The vehicle (its name and IMU position are recorded; the IMU position and gravity
        give the accelerometer's interval mean, so they must be the plant's). Default: the
        reference airframe.
    home : Home, optional
        NED origin for the GNSS conversion and the altitude AMSL.
    seed : int, optional
        Seed of every random stream; the same seed gives bit-identical frames.
    """

    def __init__(
        self,
        config: SensorConfig | str = "gps",
        airframe: Airframe | None = None,
        home: Home | None = None,
        seed: int = 0,
    ) -> None:
        self.config = preset(config) if isinstance(config, str) else config
        if not isinstance(self.config, SensorConfig):
            raise TypeError("config must be a SensorConfig or a preset name")
        self.airframe = airframe if airframe is not None else reference_airframe()
        self.home = home if home is not None else Home()
        self.seed = int(seed)
        self.reset()
        log.debug("sensor suite %r (perfect %s), seed %d", self.config.name, self.config.perfect, self.seed)

    def reset(self) -> None:
        """Start over: same seed, same turn-on biases, same noise sequence."""
        c = self.config
        k = 0.0 if c.perfect else 1.0
        children = np.random.SeedSequence(self.seed).spawn(3)
        init_rng, frame_rng, event_rng = (np.random.Generator(np.random.PCG64(s)) for s in children)
        self._frame_rng = frame_rng
        self._event_rng = event_rng
        self._block = array("d", bytes(8 * _FRAME_BLOCK_ROWS * _FRAME_DRAWS))
        self._block_view = np.frombuffer(self._block, dtype=np.float64).reshape(_FRAME_BLOCK_ROWS, _FRAME_DRAWS)
        self._row_i = _FRAME_BLOCK_ROWS
        self._rows_before = -_FRAME_BLOCK_ROWS  # frames sampled before the current block
        self._events = array("d", bytes(8 * _EVENT_BLOCK))
        self._events_view = np.frombuffer(self._events, dtype=np.float64)
        self._event_i = _EVENT_BLOCK

        turn_on = init_rng.standard_normal(16).tolist()
        gyro_bias = tuple(k * c.gyro_bias_std_rad_s * v for v in turn_on[0:3])
        accel_bias = tuple(k * c.accel_bias_std_m_s2 * v for v in turn_on[3:6])
        mag_bias = tuple(k * c.mag_bias_std_gauss * v for v in turn_on[6:9])
        self._baro_bias_pa = k * c.baro_bias_std_pa * turn_on[9]
        self._baro_drift_pa = 0.0
        self._turn_on = {
            "gyro_bias_rad_s": gyro_bias,
            "accel_bias_m_s2": accel_bias,
            "mag_bias_gauss": mag_bias,
            "baro_bias_pa": self._baro_bias_pa,
        }
        p = c.pose
        self._state = array("d", [  # laid out as sensor_kernel.STATE_FIELDS
            *gyro_bias, *accel_bias,
            k * c.gyro_noise_rad_s_rthz, k * c.gyro_bias_walk_rad_s2_rthz,
            k * c.accel_noise_m_s2_rthz, k * c.accel_bias_walk_m_s3_rthz,
            k * c.servo_noise_m, k * c.rotor_speed_noise_rad_s,
            *c.mag_field_ned_gauss, *mag_bias, k * c.mag_noise_gauss,
            k * p.position_noise_m if p is not None else 0.0, k * p.attitude_noise_rad if p is not None else 0.0,
            0.0, 0.0, 0.0,
            *self.airframe.imu_position_m, self.airframe.gravity_m_s2, *(0.0,) * 9,  # no frame before the first
        ])
        self._frame = sensor_kernel.frame
        self._pose_sample = sensor_kernel.pose_sample

        self._baro_sigma = k * c.baro_noise_pa
        self._baro_walk = k * c.baro_drift_pa_rts
        self._last_us: int | None = None
        self._nominal_dt = 1.0 / c.imu_rate_hz

        self._mag_period_us = max(1, round(1e6 / c.mag_rate_hz))
        self._baro_period_us = max(1, round(1e6 / c.baro_rate_hz))
        self._mag_due_us = -1  # negative: due in the first frame
        self._baro_due_us = -1
        self._last_baro_us: int | None = None
        self._baro = (atmosphere.SEA_LEVEL_PRESSURE_PA, 0.0, 15.0)

        g = c.gnss
        if g is not None:
            self._gps_period_us = max(1, round(1e6 / g.rate_hz))
            self._gps_latency_us = 0 if c.perfect else round(g.latency_s * 1e6)
            walk = (g.walk_h_m, g.walk_h_m, g.walk_v_m)
            self._gps_walk_sigma = tuple(k * w for w in walk)
            self._gps_white_sigma = (k * g.noise_h_m, k * g.noise_h_m, k * g.noise_v_m)
            self._gps_vel_sigma = k * g.vel_noise_m_s
            self._gps_walk = [s * v for s, v in zip(self._gps_walk_sigma, turn_on[10:13])]
            self._gps_eph = k * g.position_std_h_m
            self._gps_epv = k * g.position_std_v_m
        self._gps_due_us = -1
        self._gps_next_us = -1 if g is not None else _NEVER_US  # next sampling or delivery
        self._last_gps_us: int | None = None
        if p is not None:
            self._pose_period_us = max(1, round(1e6 / p.rate_hz))
            self._pose_latency_us = 0 if c.perfect else round(p.latency_s * 1e6)
        self._pose_due_us = -1
        self._pose_next_us = -1 if p is not None else _NEVER_US
        self._gps_queue: deque[tuple[int, GpsFix]] = deque()
        self._pose_queue: deque[tuple[int, PoseFix]] = deque()

    # ------------------------------------------------------------------ random streams
    def _refill_rows(self) -> None:
        self._frame_rng.standard_normal(out=self._block_view)
        self._rows_before += _FRAME_BLOCK_ROWS
        self._row_i = 0

    def _next_normals(self, n: int) -> int:
        """Index in ``self._events`` of the next ``n`` normals of the event stream."""
        i = self._event_i
        if i + n > _EVENT_BLOCK:
            self._event_rng.standard_normal(out=self._events_view)
            i = 0
        self._event_i = i + n
        return i

    # ------------------------------------------------------------------ sampling
    def sample(self, truth: TruthState) -> SensorFrame:
        """The sensor readings of the IMU frame at ``truth.time_s``.

        Parameters
        ----------
        truth : TruthState
            Plant state at the frame's instant; successive calls must not go back in time
            (a call that does restarts the accelerometer's interval: it reads the truth's
            instantaneous specific force, as in the first frame).

        Returns
        -------
        SensorFrame
        """
        t_us = round(truth.time_s * 1e6)
        last = self._last_us
        self._last_us = t_us
        dt = self._nominal_dt if last is None or t_us <= last else (t_us - last) * 1e-6
        i = self._row_i
        if i >= _FRAME_BLOCK_ROWS:
            self._refill_rows()
            i = 0
        self._row_i = i + 1

        mag_updated = t_us >= self._mag_due_us
        if mag_updated:
            self._mag_due_us = _next_due(self._mag_due_us, t_us, self._mag_period_us)
        gps = self._gps_event(truth, t_us) if t_us >= self._gps_next_us else None
        pose = self._pose_event(truth, t_us) if t_us >= self._pose_next_us else None
        baro_updated = t_us >= self._baro_due_us
        if baro_updated:
            self._sample_baro(truth, t_us, i)
        return self._frame(self._state, self._block, i, truth, dt, t_us, mag_updated, baro_updated, self._baro, gps,
                           pose)

    @property
    def frames(self) -> int:
        """Frames sampled since the last reset."""
        return self._rows_before + self._row_i

    def _gps_event(self, truth: TruthState, t_us: int) -> GpsFix | None:
        """Sample the receiver if due, deliver the latest solution whose latency has passed."""
        if t_us >= self._gps_due_us:
            self._sample_gps(truth, t_us)
        q = self._gps_queue
        fix = None
        while q and q[0][0] <= t_us:
            fix = q.popleft()[1]
        due = self._gps_due_us
        self._gps_next_us = q[0][0] if q and q[0][0] < due else due
        return fix

    def _pose_event(self, truth: TruthState, t_us: int) -> PoseFix | None:
        """Sample the pose if due, deliver the latest whose latency has passed."""
        q = self._pose_queue
        due = self._pose_due_us
        if t_us >= due:
            due = self._pose_due_us = _next_due(due, t_us, self._pose_period_us)
            i = self._event_i
            if i + 6 > _EVENT_BLOCK:
                i = self._next_normals(6)
            else:
                self._event_i = i + 6
            q.append((t_us + self._pose_latency_us, self._pose_sample(self._state, truth, self._events, i, t_us)))
        fix = None
        while q and q[0][0] <= t_us:
            fix = q.popleft()[1]
        self._pose_next_us = q[0][0] if q and q[0][0] < due else due
        return fix

    def _sample_baro(self, truth: TruthState, t_us: int, row: int) -> None:
        self._baro_due_us = _next_due(self._baro_due_us, t_us, self._baro_period_us)
        j = row * _FRAME_DRAWS + _BARO_DRAW
        last = self._last_baro_us
        self._last_baro_us = t_us
        if last is not None:
            self._baro_drift_pa += self._baro_walk * math.sqrt((t_us - last) * 1e-6) * self._block[j + 1]
        alt = self.home.alt_m - truth.position_ned_m[2]
        if alt != alt:
            nan = float("nan")
            self._baro = (nan, nan, nan)
            return
        if alt < _BARO_ALT_MIN_M:  # as min(max(alt, MIN), MAX), without the builtins' cost
            alt = _BARO_ALT_MIN_M
        elif alt > _BARO_ALT_MAX_M:
            alt = _BARO_ALT_MAX_M
        noise = self._baro_sigma * self._block[j]
        pressure = atmosphere.pressure_pa(alt) + self._baro_bias_pa + self._baro_drift_pa + noise
        try:
            altitude = atmosphere.altitude_from_pressure(pressure)
        except ValueError:
            altitude = _BARO_ALT_MAX_M if pressure < atmosphere.pressure_pa(_BARO_ALT_MAX_M) else _BARO_ALT_MIN_M
        temperature = atmosphere.temperature_k(alt) - 273.15 + self.config.temperature_offset_c
        self._baro = (pressure, altitude, temperature)

    def _sample_gps(self, truth: TruthState, t_us: int) -> None:
        g = self.config.gnss
        self._gps_due_us = _next_due(self._gps_due_us, t_us, self._gps_period_us)
        i = self._next_normals(9)
        n = self._events[i:i + 9]
        if self._last_gps_us is not None:
            phi = math.exp(-(t_us - self._last_gps_us) * 1e-6 / g.walk_tau_s)
            drive = math.sqrt(max(0.0, 1.0 - phi * phi))
            walk = self._gps_walk
            for axis in range(3):
                walk[axis] = phi * walk[axis] + self._gps_walk_sigma[axis] * drive * n[axis]
        self._last_gps_us = t_us
        walk = self._gps_walk
        white = self._gps_white_sigma
        pn, pe, pd = truth.position_ned_m
        lat, lon, alt = ned_to_geodetic(
            self.home,
            pn + walk[0] + white[0] * n[3],
            pe + walk[1] + white[1] * n[4],
            pd + walk[2] + white[2] * n[5],
        )
        vn, ve, vd = truth.velocity_ned_m_s
        sv = self._gps_vel_sigma
        fix = GpsFix(
            t_us, lat, lon, alt, (vn + sv * n[6], ve + sv * n[7], vd + sv * n[8]),
            self._gps_eph, self._gps_epv, g.fix_type, g.satellites,
        )
        self._gps_queue.append((t_us + self._gps_latency_us, fix))

    # ------------------------------------------------------------------ introspection
    @property
    def gyro_bias_rad_s(self) -> tuple[float, float, float]:
        """Current true gyro bias (FRD), turn-on value plus random walk."""
        return tuple(self._state[0:3])

    @property
    def accel_bias_m_s2(self) -> tuple[float, float, float]:
        """Current true accelerometer bias (FRD)."""
        return tuple(self._state[3:6])

    @property
    def baro_error_pa(self) -> float:
        """Current baro offset: turn-on bias plus drift (without the white noise)."""
        return self._baro_bias_pa + self._baro_drift_pa

    @property
    def gnss_walk_ned_m(self) -> tuple[float, float, float]:
        """Current Gauss-Markov part of the GNSS position error (NED)."""
        return tuple(self._gps_walk) if self.config.gnss is not None else (0.0, 0.0, 0.0)

    def describe(self) -> dict:
        """What this run's sensors were: preset, every noise value, seed, turn-on biases.

        Returns
        -------
        dict
            JSON-serialisable.
        """
        c = self.config
        sources = []
        if c.gnss is not None:
            sources.append("rtk" if c.gnss.fix_type == 6 else "gnss")
        if c.pose is not None:
            sources.append("mocap")
        return {
            "suite": "sitl.sensors.SensorSuite",
            "preset": c.name,
            "perfect": c.perfect,
            "seed": self.seed,
            "position_sources": sources,
            "airframe": self.airframe.name,
            "imu_position_m": list(self.airframe.imu_position_m),
            "home": {"lat_deg": self.home.lat_deg, "lon_deg": self.home.lon_deg, "alt_m": self.home.alt_m},
            "config": _jsonable(dataclasses.asdict(c)),
            "turn_on": _jsonable(self._turn_on),
            "timestamps": "GpsFix/PoseFix time_us is the time of validity; delivery is latency_s later",
        }


def _next_due(due: int, now: int, period: int) -> int:
    """The next due time of a schedule of ``period`` that was due at ``due`` (negative: never yet)."""
    if due < 0:
        return now + period
    due += period
    if due <= now:
        due += ((now - due) // period + 1) * period
    return due


def _jsonable(value: object) -> object:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
