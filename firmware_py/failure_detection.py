"""Failure detection in the autopilot: servos, motors and sensors, and what the commander does about them.

:class:`FailureDetector` looks at every frame before the estimator does (docs/faults.md has the
table fault -> detection -> action):

* **servos** -- the feedback against a model of the slowest servo that still counts as healthy
  (first order with ``FD_ACT_SLACK`` times the airframe's time constant and a ``FD_ACT_SLACK``-th
  of its slew, driven by the command actually sent, and moved to the feedback whenever the real
  servo is nearer the command): the feedback ``FD_SRV_ERR`` farther from the command than that
  model for ``FD_SRV_T`` is a lost roll or pitch channel; the commander lands (vertical descent
  on the remaining masses);
* **motors** -- the rotor-speed feedback against the same kind of model of the commanded speed:
  below ``FD_MOT_OFF`` of it for ``FD_MOT_T`` the motor is lost (one rotor cannot fly this
  vehicle: :func:`one_rotor_verdict`), so the vehicle is disarmed and the fall reported;
  below ``FD_MOT_DEG`` it is degraded and the vehicle lands;
* **sensors** -- no data for ``FD_SNS_TOUT`` (off, intermittent), ``FD_STUCK_N`` identical
  samples in a row (stuck: real sensors are noisy), values outside the physical range
  (garbage), the estimator's innovation gates rejecting a sensor's samples ``FD_GATE_N``
  times in a row (wrong, garbage, delayed). A stuck sensor is withheld from the estimator
  (which cannot tell it from a still vehicle; the estimator's own timeouts then switch the
  height to GNSS, the position to the other source); the others the estimator already rejects
  and recovers from. A lost GNSS or pose with no other position source lands the vehicle; a
  failed gyroscope or accelerometer has no second to switch to: the flight is terminated
  (disarmed, reported).

A declared failure is latched for the flight (re-armed by arming) and announced through the
commander (STATUSTEXT, the flight log); :attr:`FailureDetector.failed` feeds SYS_STATUS.
"""

from __future__ import annotations

import logging
import math
from array import array
from collections import deque
from dataclasses import replace

from firmware_py import detection_kernel as dk
from firmware_py.detection_kernel import actuator_check
from firmware_py.interface.messages import ActuatorCommand, SensorFrame
from firmware_py.params import ParamDef

__all__ = ["PARAMS", "FailureDetector", "one_rotor_verdict", "respond"]

log = logging.getLogger(__name__)

PARAMS = (
    ParamDef("FD_ACT_SLACK", 2.5, 1.0, 10.0, "", "The slowest servo or rotor still healthy: this many times the "
             "airframe's time constant and this many times less slew (the real one differs from the model)",
             group="Failure detection"),
    ParamDef("FD_SRV_ERR", 0.02, 0.002, 0.2, "m", "Servo failure: feedback this much farther from the command than "
             "the slowest healthy servo would be...", group="Failure detection"),
    ParamDef("FD_SRV_T", 0.12, 0.004, 5.0, "s", "...for this long", group="Failure detection"),
    ParamDef("FD_MOT_OFF", 0.6, 0.05, 0.95, "", "Motor lost: rotor speed below this share of the model's...",
             group="Failure detection"),
    ParamDef("FD_MOT_DEG", 0.93, 0.5, 0.99, "", "Motor degraded: rotor speed below this share...",
             group="Failure detection"),
    ParamDef("FD_MOT_T", 0.1, 0.004, 5.0, "s", "...for this long (three times this for degraded)",
             group="Failure detection"),
    ParamDef("FD_SNS_TOUT", 0.4, 0.05, 10.0, "s", "Sensor failure: no data for this long (IMU: a tenth of it)",
             group="Failure detection"),
    ParamDef("FD_STUCK_N", 25, 3, 1000, "", "Sensor stuck: this many identical samples in a row (GNSS, pose: a "
             "fifth of it)", kind="int", group="Failure detection"),
    ParamDef("FD_GATE_N", 5, 1, 1000, "", "Sensor failure: this many of the last twice as many samples rejected "
             "by the estimator",
             kind="int", group="Failure detection"),
    ParamDef("FD_SRV_ACT", 3, 0, 3, "", "Servo-failure action: 0 warn, 1 hold, 2 return, 3 land", kind="int",
             group="Failure detection"),
    ParamDef("FD_SRV_LND_V", 1.0, 0.1, 3.0, "m/s", "Descent speed of the landing after a servo failure (the "
             "lost axis diverges: the sooner down the better)", group="Failure detection"),
    ParamDef("FD_GPS_ACT", 3, 0, 3, "", "GNSS-failure action without another position source: 0 warn, 1 hold, "
             "2 return, 3 land", kind="int", group="Failure detection"),
)

_GYRO_MAX = 30.0  # rad/s: beyond any rate this vehicle flies (and the garbage range of PX4's 2000 deg/s)
_ACCEL_MAX = 100.0  # m/s^2
_MAG_RANGE = (0.05, 1.5)  # gauss: the Earth's field is 0.25-0.65
_AXES = ("chi", "upsilon")
#: The sensors watched for silence, in the order their verdicts are declared.
_SENSORS = ("mag", "baro", "gps", "vio")
#: The estimator's counters of a sensor's rejected samples.
_GATE_KEYS = {"gps": ("gps_gated", "gps_invalid", "gps_stale"), "vio": ("pose_gated", "pose_invalid", "pose_stale"),
              "baro": ("baro_gated", "baro_invalid"), "mag": ("mag_gated", "mag_invalid")}


def one_rotor_verdict(airframe) -> tuple[bool, str]:
    """Whether one rotor can make a controlled descent, and why (from the airframe's numbers).

    A controlled descent needs the remaining rotor's thrust near the weight *and* its drag torque
    balanced about the vertical; a coaxial bi-rotor has nothing else to balance it with (the masses
    make no yaw torque), so the answer is no whenever the remaining rotor turns at all.
    """
    af = airframe
    thrust = af.thrust_coeff_n_s2 * af.rotor_efficiency * af.rotor_speed_max_rad_s ** 2
    weight = af.total_mass_kg * af.gravity_m_s2
    w_hover = math.sqrt(weight / (af.thrust_coeff_n_s2 * af.rotor_efficiency))
    torque = af.drag_torque_coeff_n_m_s2 * af.rotor_efficiency * min(w_hover, af.rotor_speed_max_rad_s) ** 2
    why = (f"one rotor gives at most {thrust:.1f} N against a weight of {weight:.1f} N and leaves "
           f"{torque:.2f} N m of yaw torque that nothing balances")
    return False, why


class _Channel:
    """The detection state of one actuator: time the error began, latched verdict (its model: :mod:`.detection_kernel`)."""

    __slots__ = ("failed", "since_us", "start")

    def __init__(self) -> None:
        self.since_us = None
        self.failed = ""
        self.start = None


class FailureDetector:
    """Failure detection of one autopilot (see the module docstring).

    Parameters
    ----------
    airframe : Airframe
        The nominal airframe (servo and rotor dynamics).
    params : ParamStore
    """

    def __init__(self, airframe, params) -> None:
        self.airframe = airframe
        self.params = params
        self._servo_tau = airframe.servo_time_constant_s
        self._servo_slew_nominal = airframe.servo_slew_m_s if airframe.servo_slew_m_s > 0.0 else math.inf
        self._rotor_tau = airframe.rotor_time_constant_s
        self._travel = airframe.mass_travel_m
        self._act = array("d", bytes(8 * dk.N_STATE))  # the actuator models' state (detection_kernel)
        self._act_dt = None
        self._load_params()
        subscribe = getattr(params, "subscribe", None)
        if callable(subscribe):
            subscribe(lambda name, value: self._load_params() if name.startswith("FD_") else None)
        self.reset()

    def _load_params(self) -> None:
        """Cache the FD_* parameters (read every frame)."""
        p = self.params
        self._srv_err = float(p["FD_SRV_ERR"])
        self._srv_hold_us = float(p["FD_SRV_T"]) * 1e6
        self._mot_off, self._mot_deg = float(p["FD_MOT_OFF"]), float(p["FD_MOT_DEG"])
        self._mot_hold_us = float(p["FD_MOT_T"]) * 1e6
        self._tout_us = float(p["FD_SNS_TOUT"]) * 1e6
        self._stuck_n = int(p["FD_STUCK_N"])
        self._gate_n = int(p["FD_GATE_N"])
        self._imu_bad_n = max(2, round(float(p["FD_SNS_TOUT"]) * 0.1 / 0.004))
        self._slack = float(p["FD_ACT_SLACK"])
        self._servo_slew = self._servo_slew_nominal / self._slack
        st = self._act
        st[dk.TRAVEL], st[dk.SERVO_ERROR] = self._travel, self._srv_err
        st[dk.ROTOR_RATIO] = max(self._mot_off, self._mot_deg)
        self._act_dt = None  # the per-frame constants again at the next frame

    def reset(self) -> None:
        """Forget every verdict (at arming)."""
        #: Declared failures: name ("servo1", "motor2", "gps", ...) -> description.
        self.failed: dict[str, str] = {}
        #: (vehicle time s, name, description) of each declaration, for the logs.
        self.declared: list[tuple[float, str, str]] = []
        self._servos = (_Channel(), _Channel())
        self._motors = (_Channel(), _Channel())
        st = self._act
        for k in range(4):
            st[dk.WATCHED + k] = 1.0
        for k in range(dk.OUTPUTS, dk.N_STATE):
            st[k] = 0.0  # no model yet: each starts from its feedback
        self._act_timing = False  # a channel is being timed (its error began)
        self._last_us = None
        self._seen: dict[str, int] = {}  # sensor -> time of its last sample
        self._oldest_seen_us = -(1 << 62)  # at most the oldest last sample of a watched sensor
        self._same_imu = ([None, 0], [None, 0])  # gyro, accel: [last value, repeats]
        self._same: dict[str, list] = {"gyro": self._same_imu[0], "accel": self._same_imu[1]}  # sensor -> the same
        self._bad: dict[str, int] = {}  # sensor -> consecutive bad samples
        self._window: dict[str, deque] = {}  # IMU sensor -> times of its recent out-of-range samples
        self._imu_alert: set[str] = set()  # IMU sensors with out-of-range samples counted or in their window
        self._gated: dict[str, deque] = {}  # sensor -> the estimator's rejection count at its recent samples
        self._new: list[tuple[str, str]] = []
        self._fresh_now: list[str] = []  # the sensors with a sample in the frame being checked
        self._withheld: set[str] = set()  # sensors whose data the estimator no longer gets (stuck ones)
        self._recoverable: dict[str, int] = {}  # declared on the estimator's rejections -> accepted samples since
        #: Sensors whose rejection-based verdict was withdrawn (the estimator accepts them again), to announce.
        self.recovered: list[str] = []

    @property
    def news(self) -> bool:
        """Whether failures were declared or withdrawn since :func:`respond` last looked."""
        return bool(self._new or self.recovered)

    def pop_new(self) -> list[tuple[str, str]]:
        """Failures declared since the last call, as (name, description)."""
        out, self._new = self._new, []
        return out

    def _declare(self, name: str, text: str, t_us: int) -> None:
        if name in self.failed:
            return
        self.failed[name] = text
        self.declared.append((t_us * 1e-6, name, text))
        self._new.append((name, text))

    # ------------------------------------------------------------------ per frame
    def check(self, frame: SensorFrame, command: ActuatorCommand, counters: dict) -> SensorFrame:
        """Look at one frame (``command``: the set-points held since the previous one, ``counters``: the
        estimator's); return it with the failed sensors' data withheld."""
        t_us = frame.time_us
        last = self._last_us
        self._last_us = t_us
        if last is not None and t_us > last:
            dt = (t_us - last) * 1e-6
            self._actuators(frame, command, dt, t_us)
        self._imu(frame, t_us)
        self._sensors(frame, t_us, counters)
        failed = self._withheld
        if not failed:
            return frame
        changes = {}
        if "gps" in failed and frame.gps is not None:
            changes["gps"] = None
        if "vio" in failed and frame.pose is not None:
            changes["pose"] = None
        if "baro" in failed and frame.baro_updated:
            changes["baro_updated"] = False
        if "mag" in failed and frame.mag_updated:
            changes["mag_updated"] = False
        return replace(frame, **changes) if changes else frame

    def _actuators(self, frame, command, dt: float, t_us: int) -> None:
        st = self._act
        if dt != self._act_dt:  # the frame interval sets the models' per-frame decay and slew
            self._act_dt = dt
            slack = self._slack
            st[dk.SERVO_GAIN] = 1.0 - math.exp(-dt / (self._servo_tau * slack))
            st[dk.ROTOR_DECAY] = math.exp(-dt / (self._rotor_tau * slack))
            st[dk.SLEW_STEP] = self._servo_slew * dt
        # the slowest servo and rotor that still count as healthy (FD_ACT_SLACK), each started from where it was
        # or where the real one is, whichever is nearer the command (detection_kernel): most frames end here
        if actuator_check(st, frame, command) or self._act_timing:
            self._judge_actuators(frame, st, t_us)

    def _judge_actuators(self, frame, st, t_us: int) -> None:
        """Time and declare the actuator failures from the channel values :func:`actuator_check` stored."""
        timing = False
        for axis in (0, 1):
            ch = self._servos[axis]
            fb = frame.servo_position_m[axis]
            if ch.failed or not (-1e3 < fb < 1e3):
                continue
            behind = st[dk.BEHIND + axis]
            if behind > self._srv_err:
                if ch.since_us is None:
                    ch.since_us, ch.start = t_us, fb
                elif t_us - ch.since_us >= self._srv_hold_us:
                    u = st[dk.COMMAND + axis]
                    moved = abs(fb - ch.start)
                    kind = "stuck" if moved < 1e-3 else ("slow" if (u - fb) * (fb - ch.start) > 0 else "limp")
                    ch.failed = kind
                    st[dk.WATCHED + axis] = 0.0
                    self._declare(f"servo{axis + 1}", f"servo {axis + 1} ({_AXES[axis]} masses) not following its "
                                  f"command ({kind}): {behind * 1000:.0f} mm behind", t_us)
            else:
                ch.since_us = None
            timing = timing or ch.since_us is not None
        off, deg = self._mot_off, self._mot_deg
        for i in (0, 1):
            ch = self._motors[i]
            fb = frame.rotor_speed_rad_s[i]
            if ch.failed == "off" or not (-1e6 < fb < 1e6):
                continue
            w = st[dk.ROTOR_NOW + i]
            if not w >= dk.ROTOR_JUDGED_RAD_S:  # too slow to judge (idle, spinning up from rest)
                ch.since_us = None
                continue
            ratio = st[dk.RATIO + i]
            kind = "off" if ratio < off else ("degraded" if ratio < deg and ch.failed != "degraded" else "")
            if kind:
                if ch.since_us is None or ch.start != kind:
                    ch.since_us, ch.start = t_us, kind
                elif t_us - ch.since_us >= self._mot_hold_us * (1.0 if kind == "off" else 3.0):
                    ch.failed = kind
                    if kind == "off":
                        st[dk.WATCHED + 2 + i] = 0.0
                    self._declare(f"motor{i + 1}" + ("" if kind == "off" else "-degraded"),
                                  f"motor {i + 1} {'lost' if kind == 'off' else 'degraded'}: "
                                  f"{fb:.0f} rad/s for {w:.0f} commanded", t_us)
            else:
                ch.since_us = None
            timing = timing or ch.since_us is not None
        self._act_timing = timing

    def _stuck(self, name: str, value, limit: int, t_us: int) -> None:
        same = self._same.get(name)
        if same is None:
            self._same[name] = [value, 1]
            return
        if same[0] != value:
            same[0], same[1] = value, 1
            return
        same[1] += 1
        if same[1] >= limit:
            self._declare(name, f"{name} stuck: {same[1]} identical samples", t_us)
            self._withheld.add(name)  # the estimator cannot tell a stuck sensor from a still vehicle

    def _count_bad(self, name: str, bad: bool, limit: int, why: str, t_us: int) -> None:
        n = self._bad.get(name, 0) + 1 if bad else 0
        self._bad[name] = n
        if n >= limit:
            self._declare(name, f"{name} {why}", t_us)

    def _imu(self, frame, t_us: int) -> None:
        failed = self.failed
        gyro, accel = frame.gyro_frd_rad_s, frame.accel_frd_m_s2
        if not (self._imu_alert or "gyro" in failed or "accel" in failed):  # the usual frame: both in range, moving
            same_g, same_a = self._same_imu
            (gx, gy, gz), (ax, ay, az) = gyro, accel
            if (-_GYRO_MAX < gx < _GYRO_MAX and -_GYRO_MAX < gy < _GYRO_MAX and -_GYRO_MAX < gz < _GYRO_MAX
                    and -_ACCEL_MAX < ax < _ACCEL_MAX and -_ACCEL_MAX < ay < _ACCEL_MAX and -_ACCEL_MAX < az < _ACCEL_MAX
                    and same_g[0] != gyro and same_a[0] != accel):
                same_g[0], same_g[1] = gyro, 1
                same_a[0], same_a[1] = accel, 1
                return
        if "gyro" not in failed:
            self._imu_axis("gyro", frame.gyro_frd_rad_s, _GYRO_MAX, t_us)
        if "accel" not in failed:
            self._imu_axis("accel", frame.accel_frd_m_s2, _ACCEL_MAX, t_us)

    def _imu_axis(self, name: str, value, top: float, t_us: int) -> None:
        a, b, c = value
        if -top < a < top and -top < b < top and -top < c < top and name not in self._imu_alert:
            self._stuck(name, value, self._stuck_n, t_us)  # in range, and nothing out of range lately
            return
        if not (-top < a < top and -top < b < top and -top < c < top):  # NaN or beyond the range: look closer
            finite = -1e30 < a < 1e30 and -1e30 < b < 1e30 and -1e30 < c < 1e30
            self._count_bad(name, not finite, self._imu_bad_n, "off: no valid samples", t_us)
            window = self._window.setdefault(name, deque(maxlen=10))
            window.append(t_us if finite else -1)
        elif self._bad.get(name):
            self._bad[name] = 0
        window = self._window.get(name)
        if window:
            # an impact lasts a sample or two; garbage keeps coming: 5 out-of-range samples within 10 frames
            while window and (window[0] < 0 or t_us - window[0] > 40_000):
                window.popleft()
            if len(window) >= 5:
                self._declare(name, f"{name} garbage: samples beyond the sensor's range", t_us)
        if self._bad.get(name) or window:
            self._imu_alert.add(name)
        else:
            self._imu_alert.discard(name)
        self._stuck(name, value, self._stuck_n, t_us)

    def _sensors(self, frame, t_us: int, counters: dict) -> None:
        stuck_n = self._stuck_n
        failed = self.failed
        gps, pose, mag, baro = frame.gps, frame.pose, frame.mag_updated, frame.baro_updated
        fresh = self._fresh_now  # in the order of _GATE_KEYS: the rejection checks below declare in it
        fresh.clear()
        if gps is not None:
            fresh.append("gps")
        if pose is not None:
            fresh.append("vio")
        if baro:
            fresh.append("baro")
        if mag:
            fresh.append("mag")
        seen = self._seen
        for name in fresh:
            seen[name] = t_us
        tout_us = self._tout_us
        if t_us - self._oldest_seen_us > tout_us:  # a sensor may have been silent too long: which?
            oldest = t_us
            for name in _SENSORS:
                if name in seen and name not in failed:
                    last = seen[name]
                    if t_us - last > tout_us:
                        self._declare(name, f"{name} off: no data for {(t_us - last) * 1e-6:.2f} s", t_us)
                    elif last < oldest:
                        oldest = last
            self._oldest_seen_us = oldest  # a lower bound from now on: the sensors' last samples only get newer
        if not fresh:
            return
        if mag and "mag" not in failed:
            self._stuck("mag", frame.mag_frd_gauss, stuck_n, t_us)
            x, y, z = frame.mag_frd_gauss
            norm = math.sqrt(x * x + y * y + z * z)
            self._count_bad("mag", not (_MAG_RANGE[0] < norm < _MAG_RANGE[1]), self._gate_n,
                            "garbage: field out of range", t_us)
        if baro and "baro" not in failed:
            self._stuck("baro", frame.baro_pressure_pa, stuck_n, t_us)
        if gps is not None and "gps" not in failed:
            self._stuck("gps", (gps.lat_deg, gps.lon_deg, gps.alt_m), max(3, stuck_n // 5), t_us)
        if pose is not None and "vio" not in failed:
            self._stuck("vio", pose.position_ned_m, max(3, stuck_n // 5), t_us)
        gate_n = self._gate_n
        for name in fresh:
            if name in failed:
                continue
            total = 0
            for k in _GATE_KEYS[name]:
                total += counters.get(k, 0)
            window = self._gated.get(name)
            if window is None:
                window = self._gated[name] = deque(maxlen=2 * gate_n + 1)
            window.append(total)
            # over the last 2 FD_GATE_N samples, at least FD_GATE_N rejected (the estimator fuses in batches
            # at its delayed horizon, so the count is compared over a window, not sample by sample)
            if len(window) == window.maxlen and window[-1] - window[0] >= gate_n:
                self._declare(name, f"{name} rejected by the estimator ({window[-1] - window[0]} of the last "
                              f"{len(window) - 1} samples): wrong or garbage", t_us)
                if name == "baro":
                    self._recoverable[name] = 0  # the estimator's own baro fault handling recovers it
                else:
                    self._withheld.add(name)  # kept from the estimator: a wrong heading or position misleads it
        if not self._recoverable:
            return
        for name in [n for n in self._recoverable if n in failed]:  # the estimator accepts it again: recovered
            if name not in fresh:
                continue
            window = self._gated[name]
            window.append(sum(counters.get(k, 0) for k in _GATE_KEYS[name]))
            self._recoverable[name] = 0 if window[-1] > window[-2] else self._recoverable[name] + 1
            if self._recoverable[name] >= 2 * gate_n:
                del failed[name], self._recoverable[name]
                window.clear()
                self.recovered.append(name)

    def has_source(self, name: str) -> bool:
        """Whether sensor ``name`` ("gps", "vio") delivers and is not declared failed."""
        return name in self._seen and name not in self.failed and self._last_us - self._seen[name] <= float(
            self.params["FD_SNS_TOUT"]) * 1e6


_SOURCE = {"gps": "GNSS", "vio": "motion capture / vision"}


def respond(detector: FailureDetector, commander, params, airframe) -> None:
    """The commander's action on each failure ``detector`` declared since the last call, and the failsafes of
    the verdicts it withdrew re-armed (the table of docs/faults.md)."""
    from firmware_py.commander import ACTION_LAND, ACTION_NONE, ACTION_TERMINATE

    c, p = commander, params
    for name, text in detector.pop_new():
        if name.startswith("servo"):
            c.report_failure(name, int(p["FD_SRV_ACT"]), f"{text}: landing on the remaining masses",
                             float(p["FD_SRV_LND_V"]))
        elif name.endswith("-degraded"):
            c.report_failure(name, ACTION_LAND, f"{text}: landing")
        elif name.startswith("motor"):
            possible, why = one_rotor_verdict(airframe)
            c.report_failure(name, ACTION_LAND if possible else ACTION_TERMINATE,
                             f"{text}: {why}: " + ("descending on one rotor" if possible else "disarmed, falling"))
        elif name in ("gyro", "accel"):
            c.report_failure(name, ACTION_TERMINATE, f"{text}: no second IMU: flight terminated (disarmed)")
        elif name in ("gps", "vio"):
            other = "vio" if name == "gps" else "gps"
            if detector.has_source(other):
                c.report_failure(name, ACTION_NONE, f"{text}: position from {_SOURCE[other]} alone")
            else:
                c.report_failure(name, int(p["FD_GPS_ACT"]), f"{text}: no other position source: landing")
        elif name == "baro":
            if detector.has_source("gps") or detector.has_source("vio"):
                c.report_failure(name, ACTION_NONE, "{}: height from {}".format(
                    text, "GNSS" if detector.has_source("gps") else "the pose"))
            else:
                c.report_failure(name, ACTION_LAND, f"{text}: no other height source: landing")
        else:
            c.report_failure(name, ACTION_NONE, f"{text}: heading from the other aiding")
    for name in detector.recovered:
        c.clear_failsafe(name)
    detector.recovered.clear()
