"""Pre-flight feasibility check: can the actuators fly this reference?

The reference is sampled over its whole duration and, through differential flatness
(:mod:`firmware_py.navigation.flatness`), turned into what the vehicle must produce:

* collective thrust ``T = M |g e3 - a|``, which must point upwards and stay inside the
  rotor range with a margin (at low thrust the moving masses lose their authority too);
* the tilt of the thrust axis;
* the roll/pitch torque ``tau = J w' + w x J w``, hence the mass displacement
  ``upsilon = tau_x / (2 mu T)``, ``chi = -tau_y / (2 mu T)``, which with the servo lag
  compensation ``x + tau_s x'`` must stay inside the travel, and the mass speed ``x'`` below
  the servo slew, both with margins;
* the yaw torque, which must fit in the rotor-speed range left by the thrust.

A reference that fails raises :class:`InfeasibleTrajectoryError` naming every failed check,
its worst value, the limit and the time of the worst violation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .flatness import flat_state
from .trajectory import Reference, TrajectoryError

__all__ = ["FeasibilityLimits", "FeasibilityReport", "InfeasibleTrajectoryError", "Violation", "check_feasibility"]

#: Longest stretch of a reference that is sampled (an endless hover is checked this long).
MAX_CHECK_S = 600.0


@dataclass(frozen=True)
class FeasibilityLimits:
    """Margins of the check (fractions of the physical limits).

    Attributes
    ----------
    thrust_min_frac : float
        Smallest collective thrust allowed, as a fraction of the weight.
    thrust_max_frac : float
        Largest collective thrust allowed, as a fraction of the rotors' maximum.
    tilt_max_rad : float
        Largest tilt of the thrust axis from the vertical.
    travel_frac : float
        Fraction of the mass travel the reference may use (the rest is for feedback).
    slew_frac : float
        Fraction of the servo slew the reference may use.
    yaw_frac : float
        Fraction of the rotor-speed headroom the yaw torque may use.
    """

    thrust_min_frac: float = 0.3
    thrust_max_frac: float = 0.9
    tilt_max_rad: float = 0.8
    travel_frac: float = 0.8
    slew_frac: float = 0.9
    yaw_frac: float = 0.8

    def __post_init__(self) -> None:
        for name in ("thrust_min_frac", "thrust_max_frac", "tilt_max_rad", "travel_frac", "slew_frac", "yaw_frac"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.0:
                raise ValueError(f"feasibility limit {name} must be a finite number >= 0, got {value!r}")

    @classmethod
    def from_params(cls, params) -> "FeasibilityLimits":
        """Limits from the ``FEAS_*`` parameters (a ParamStore or a name -> value mapping)."""
        return cls(
            thrust_min_frac=float(params["FEAS_THR_MIN"]),
            thrust_max_frac=float(params["FEAS_THR_MAX"]),
            tilt_max_rad=float(params["FEAS_TILT_MAX"]),
            travel_frac=float(params["FEAS_TRAVEL"]),
            slew_frac=float(params["FEAS_SLEW"]),
            yaw_frac=float(params["FEAS_YAW"]),
        )


@dataclass(frozen=True)
class Violation:
    """One failed check: its name, the worst value, the limit and when it happens."""

    check: str
    time_s: float
    value: float
    limit: float
    unit: str
    detail: str

    def __str__(self) -> str:
        return (f"{self.check}: {self.detail} (worst {self.value:.4g} {self.unit} vs limit {self.limit:.4g} "
                f"{self.unit} at t = {self.time_s:.3f} s)")


class InfeasibleTrajectoryError(TrajectoryError):
    """The reference asks more than the actuators can give.

    Attributes
    ----------
    violations : tuple of Violation
        Every failed check, most important first (non-finite, thrust, tilt, travel, slew, yaw).
    reason : str
        Name of the first failed check.
    time_s : float
        Time of its worst violation.
    """

    def __init__(self, violations: tuple[Violation, ...]) -> None:
        self.violations = violations
        self.reason = violations[0].check
        self.time_s = violations[0].time_s
        super().__init__("reference is not flyable: " + "; ".join(str(v) for v in violations))


@dataclass(frozen=True)
class FeasibilityReport:
    """What a feasible reference demands at its worst (all within the limits).

    The ``*_time_s`` fields give when each extreme happens.
    """

    duration_s: float
    samples: int
    thrust_min_n: float
    thrust_min_time_s: float
    thrust_max_n: float
    thrust_max_time_s: float
    tilt_max_rad: float
    tilt_max_time_s: float
    chi_max_m: float
    upsilon_max_m: float
    travel_max_time_s: float
    mass_speed_max_m_s: float
    mass_speed_max_time_s: float
    yaw_use_max: float
    limits: FeasibilityLimits = field(default_factory=FeasibilityLimits)


class _Worst:
    """Running maximum of a quantity with the time it happened."""

    __slots__ = ("value", "time")

    def __init__(self, value: float = -math.inf) -> None:
        self.value = value
        self.time = 0.0

    def update(self, value: float, t: float) -> None:
        if value > self.value:
            self.value = value
            self.time = t

    def update_min(self, value: float, t: float) -> None:
        if value < self.value:
            self.value = value
            self.time = t


def check_feasibility(reference: Reference, airframe, limits: FeasibilityLimits | None = None,
                      dt_s: float = 0.01) -> FeasibilityReport:
    """Refuse, before flight, a reference the actuators cannot fly.

    Parameters
    ----------
    reference : Reference
        Anything with ``sample(t_s)`` and ``duration_s``.
    airframe : firmware_py.interface.airframe.Airframe
        The nominal airframe (mass, inertia, mass ratio, rotor and servo limits).
    limits : FeasibilityLimits, optional
        Margins; the defaults of :class:`FeasibilityLimits` if omitted.
    dt_s : float
        Sampling step (s); mass speeds are finite differences over it.

    Returns
    -------
    FeasibilityReport
        The worst demands, if every check passes.

    Raises
    ------
    InfeasibleTrajectoryError
        Naming each failed check, its worst value, the limit and the time.
    TrajectoryError
        If the duration or step is not a usable number.
    """
    limits = limits or FeasibilityLimits()
    if not isinstance(dt_s, (int, float)) or not math.isfinite(dt_s) or dt_s <= 0.0:
        raise TrajectoryError(f"feasibility step dt_s must be a positive number, got {dt_s!r}")
    duration = reference.duration_s
    if not isinstance(duration, (int, float)) or math.isnan(duration) or duration < 0.0:
        raise InfeasibleTrajectoryError((Violation("non-finite", 0.0, float("nan"), 0.0, "s",
                                                   f"duration_s is {duration!r}"),))
    horizon = min(duration, MAX_CHECK_S)
    steps = max(int(math.ceil(horizon / dt_s)), 1)
    h = horizon / steps if horizon > 0.0 else dt_s

    mass = airframe.total_mass_kg
    g = airframe.gravity_m_s2
    mu = airframe.mass_ratio
    jxx, jyy, jzz = airframe.hover_inertia_kg_m2()
    b = airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency
    d = airframe.drag_torque_coeff_n_m_s2 * airframe.rotor_efficiency
    om_min2 = airframe.rotor_speed_min_rad_s ** 2
    om_max2 = airframe.rotor_speed_max_rad_s ** 2
    thrust_lo = max(limits.thrust_min_frac * mass * g, 2.0 * b * om_min2)
    thrust_hi = limits.thrust_max_frac * 2.0 * b * om_max2
    travel = limits.travel_frac * airframe.mass_travel_m
    slew = limits.slew_frac * airframe.servo_slew_m_s if airframe.servo_slew_m_s > 0.0 else math.inf  # 0: none
    tau_s = airframe.servo_time_constant_s

    non_finite: Violation | None = None
    thr_min, thr_max, tilt, up_min = _Worst(math.inf), _Worst(), _Worst(), _Worst(math.inf)
    travel_w, speed_w, yaw_w = _Worst(), _Worst(), _Worst()
    chi_abs = ups_abs = 0.0
    prev: tuple[float, float] | None = None
    for k in range(steps + 1):
        t = k * h
        p = reference.sample(t)
        values = (*p.position, *p.velocity, *p.acceleration, *p.jerk, *p.snap, p.yaw, p.yaw_rate, p.yaw_accel)
        if not all(math.isfinite(v) for v in values):
            non_finite = Violation("non-finite", t, float("nan"), 0.0, "", "the reference contains NaN or inf")
            break
        (ax, ay, az), (jx, jy, jz), (sx, sy, sz) = p.acceleration, p.jerk, p.snap
        fs = flat_state(ax, ay, az, jx, jy, jz, sx, sy, sz, p.yaw, p.yaw_rate, p.yaw_accel, g)
        n = fs[0]
        thrust = mass * n
        vertical = g - az  # the up component of the specific thrust n z_b
        up_min.update_min(vertical, t)
        thr_min.update_min(thrust, t)
        thr_max.update(thrust, t)
        tilt.update(math.acos(max(-1.0, min(1.0, vertical / n))) if n > 0.0 else math.pi, t)
        wx, wy, wz, wxd, wyd, wzd = fs[11:17]
        tau_x = jxx * wxd + (jzz - jyy) * wy * wz
        tau_y = jyy * wyd + (jxx - jzz) * wz * wx
        tau_z = jzz * wzd + (jyy - jxx) * wx * wy
        authority = 2.0 * mu * max(thrust, 1e-9)
        chi, ups = -tau_y / authority, tau_x / authority
        if prev is not None:
            chi_rate, ups_rate = (chi - prev[0]) / h, (ups - prev[1]) / h
            speed_w.update(max(abs(chi_rate), abs(ups_rate)), t)
            travel_w.update(max(abs(chi + tau_s * chi_rate), abs(ups + tau_s * ups_rate)), t)
        travel_w.update(max(abs(chi), abs(ups)), t)
        chi_abs, ups_abs = max(chi_abs, abs(chi)), max(ups_abs, abs(ups))
        prev = (chi, ups)
        # Yaw: d (O2^2 - O1^2) = tau_z within the rotor range left by the thrust.
        if b > 0.0 and d > 0.0:
            s_sum = thrust / b
            head = min(s_sum - 2.0 * om_min2, 2.0 * om_max2 - s_sum)
            need = abs(tau_z) / d
            yaw_w.update(need / head if head > 0.0 else (math.inf if need > 0.0 else 0.0), t)

    violations: list[Violation] = []
    if non_finite is not None:
        violations.append(non_finite)
    else:
        if up_min.value <= 0.0:
            violations.append(Violation(
                "thrust", up_min.time, mass * up_min.value, 0.0, "N",
                "the vertical thrust component would have to be negative (thrust reaches zero and the vehicle "
                "would have to fly inverted)"))
        elif thr_min.value < thrust_lo:
            violations.append(Violation("thrust", thr_min.time, thr_min.value, thrust_lo, "N",
                                        "collective thrust below the minimum (no attitude authority)"))
        if thr_max.value > thrust_hi:
            violations.append(Violation("thrust", thr_max.time, thr_max.value, thrust_hi, "N",
                                        "collective thrust above the rotors' range"))
        if tilt.value > limits.tilt_max_rad:
            violations.append(Violation("tilt", tilt.time, tilt.value, limits.tilt_max_rad, "rad",
                                        "thrust axis tilted too far"))
        if travel_w.value > travel:
            violations.append(Violation("mass travel", travel_w.time, travel_w.value, travel, "m",
                                        "moving-mass displacement (incl. servo-lag compensation) beyond the travel"))
        if speed_w.value > slew:
            violations.append(Violation("mass slew", speed_w.time, speed_w.value, slew, "m/s",
                                        "moving-mass speed beyond the servo slew"))
        if yaw_w.value > limits.yaw_frac:
            violations.append(Violation("yaw torque", yaw_w.time, yaw_w.value, limits.yaw_frac, "",
                                        "yaw torque needs more rotor-speed difference than the thrust leaves"))
    if violations:
        raise InfeasibleTrajectoryError(tuple(violations))
    return FeasibilityReport(
        duration_s=duration, samples=steps + 1,
        thrust_min_n=thr_min.value, thrust_min_time_s=thr_min.time,
        thrust_max_n=thr_max.value, thrust_max_time_s=thr_max.time,
        tilt_max_rad=max(tilt.value, 0.0), tilt_max_time_s=tilt.time,
        chi_max_m=chi_abs, upsilon_max_m=ups_abs, travel_max_time_s=travel_w.time,
        mass_speed_max_m_s=max(speed_w.value, 0.0), mass_speed_max_time_s=speed_w.time,
        yaw_use_max=max(yaw_w.value, 0.0), limits=limits,
    )
